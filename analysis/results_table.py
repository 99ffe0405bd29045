"""qdray's results table: each of the paper's rows against qdray's, from the committed summaries.

The README's results table and the summary at the top of docs/results.md (every row, and each
row's command) are this script's output, written between the markers ``<!-- results-table -->``
and ``<!-- /results-table -->``, so that every number in them comes from a run summary
committed under ``results/``:

    .venv/bin/python analysis/results_table.py           # print both tables
    .venv/bin/python analysis/results_table.py --write   # rewrite them in the two docs
    .venv/bin/python analysis/results_table.py --check   # exit 1 where one differs

Each row names the summaries it reads (a folder and the seeds), for the tuning seeds (those any
choice was made on) and the confirmation seeds (those no choice was made on) apart. A cell gives
each seed's value in seed order:

- POINT-MAZE, Table 1: the final archive's best return per seed, and how many seeds had a
  policy at the goal where the summary can tell (a summary with ``exploration_goal_reached_at``
  counts the archive's episodes; an older one counts a policy's only where the archive scored the
  noisy episode, as the paper's preset does: ``policy_goal`` in the row);
- POINT-MAZE, Table 2: how many seeds had an episode at the goal, and the env steps it took;
- ANT-MAZE: the best score per seed (minus the final distance to the goal) and the archive's
  coverage of the maze.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from qdray.paper import LABELS, PAPER_TABLE1, PAPER_TABLE2  # noqa: E402

BEGIN, END = "<!-- results-table -->", "<!-- /results-table -->"
RESULTS = "docs/results.md"
DOCS = ("README.md", RESULTS)
TUNING3, CONFIRM3 = (0, 1, 2), (100, 101, 102)
TUNING5, CONFIRM5 = (0, 1, 2, 3, 4), (100, 101, 102, 103, 104)


@dataclass(frozen=True)
class Seeds:
    """The summaries of one cell: ``<folder>/<variant>-seed<s>.json`` for each seed."""

    folder: str
    seeds: tuple[int, ...]
    variant: str = ""  # the row's variant where empty
    #: seeds whose summary lies in another folder (a run made apart, e.g. timed alone)
    elsewhere: dict[int, str] = field(default_factory=dict)


@dataclass(frozen=True)
class Row:
    table: str  # "Table 1", "Table 2"
    maze: str  # "POINT-MAZE", "ANT-MAZE"
    variant: str
    budget: str  # qdray's budget and preset, as written in the table
    tuning: Seeds | None
    confirmation: Seeds | None
    section: str  # the anchor of its section in docs/results.md
    command: str  # the command that makes the row's runs
    kind: str = "return"  # "return", "goal" (Table 2, POINT-MAZE) or "ant"
    #: the archive scored the noisy episode, so an older summary's goal count is a policy's
    policy_goal: bool = False
    label: str = ""  # the row's name where not the paper's name of its variant
    readme: bool = True  # False: in docs/results.md's table only (the README's stays short)


PM = "results/point_maze"
AM = "results/ant_maze"
TIMED_ALONE = "qdray-200k-compiled-timing-alone/qd-td3-seed100-compiled.json"
S_PAPER = "table-1-with-the-papers-algorithm-at-300000-env-steps"
WALK_ROWS_CMD = (
    "make ant-maze-seeds ANT_OUT=results/ant_maze/qdray-ant-walk ANT_EXPERIMENT=qdray-ant-walk "
    'ANT_RUN_ARGS="--preset qdray-ant-walk"'
)
S_QDRAY = "the-rest-of-table-1-with-the-preset-on-the-confirmation-seeds"
S_COMPILED = "the-compiled-learner-a-run-alone-and-the-confirmation-seeds-again"
S_ES = "a-population-of-50-pairs-es-reaches-the-goal-qd-td3-is-still-hundreds-of-times-cheaper"
S_ANT = "the-rows-q-td3-and-qd-td3-under-qdray-ant-all-twelve-run"
S_WALK = "the-ant-walks-probes-of-td3s-learning-on-ant-maze"
S_ANT_ES = "the-es-family-at-the-same-4e6-env-steps-qdray-ant-es"
#: the ES variants whose qdray-ant-es run on seed 0, and on seed 100, is committed (the sweep
#: goes on)
ANT_ES_DONE = (
    "es",
    "ns-es",
    "nsr-es",
    "nsra-es",
    "me-es-explore",
    "me-es-exploit",
    "me-es-explore-exploit",
)
ANT_ES_CONFIRMED: tuple[str, ...] = ("es", "ns-es", "nsr-es", "nsra-es")
QDRAY_CMD = 'make point-maze-seeds RUN_ARGS="--preset qdray --max-env-steps 200000"'
PAPER_CMD = 'make point-maze-seeds RUN_ARGS="--max-env-steps 300000"'
PAPER_2M_CMD = 'make point-maze-seeds VARIANTS=qd-td3 RUN_ARGS="--max-env-steps 2000000"'
ES_CMD = "make point-maze-es ES_PAIRS=50"
WALK_ARGS = (
    "--set td3.reward_shaping=potential --set rollout.noise_exponent=1 "
    "--set rollout.action_noise=0.5"
)

ROWS = (
    # Table 1 under the qdray preset (200,000 env steps): QD-TD3 on the compiled learner, the other
    # rows on the learner before it (the same algorithm, timed apart).
    Row(
        "Table 1",
        "POINT-MAZE",
        "qd-td3",
        "2e5, `qdray`",
        Seeds(f"{PM}/table2-es", TUNING3),
        Seeds(
            f"{PM}/qdray-200k-compiled-confirmation",
            CONFIRM5,
            elsewhere={100: f"{PM}/{TIMED_ALONE}"},
        ),
        S_COMPILED,
        QDRAY_CMD,
    ),
    Row(
        "Table 1",
        "POINT-MAZE",
        "d-td3-pareto",
        "2e5, `qdray`",
        Seeds(f"{PM}/qdray-200k-preset-S-tuning-rerun", TUNING5),
        Seeds(f"{PM}/qdray-200k-preset-S-confirmation-rerun", CONFIRM5),
        S_QDRAY,
        QDRAY_CMD,
    ),
    *(
        Row(
            "Table 1",
            "POINT-MAZE",
            v,
            "2e5, `qdray`",
            None,
            Seeds(f"{PM}/qdray-200k-preset-S-confirmation-others", CONFIRM5),
            S_QDRAY,
            QDRAY_CMD,
        )
        for v in ("d-td3", "q-td3-pareto", "q-td3")
    ),
    # Table 1 under the paper's own preset (300,000 env steps), then QD-TD3 run longer.
    Row(
        "Table 1",
        "POINT-MAZE",
        "qd-td3",
        "3e5, `paper`",
        Seeds(f"{PM}/paper-300k-novelty_half", TUNING5),
        Seeds(f"{PM}/paper-300k-confirmation", CONFIRM5),
        S_PAPER,
        PAPER_CMD,
        policy_goal=True,
    ),
    *(
        Row(
            "Table 1",
            "POINT-MAZE",
            v,
            "3e5, `paper`",
            Seeds(f"{PM}/paper-300k-others", TUNING5),
            None,
            S_PAPER,
            PAPER_CMD,
            policy_goal=True,
            readme=False,
        )
        for v in ("d-td3-pareto", "d-td3", "q-td3-pareto", "q-td3")
    ),
    Row(
        "Table 1",
        "POINT-MAZE",
        "qd-td3",
        "2e6, `paper`",
        Seeds(f"{PM}/table2-qd-td3-paper", TUNING3),
        Seeds(f"{PM}/table2-qd-td3-paper", CONFIRM3),
        S_PAPER,
        PAPER_2M_CMD,
        policy_goal=True,
    ),
    # Table 2's rows on POINT-MAZE, at equal budgets: QD-TD3 (qdray, 2e5) and the ES family
    # (50 mirrored pairs an iteration, 1e8 env steps).
    Row(
        "Table 2",
        "POINT-MAZE",
        "qd-td3",
        "2e5, `qdray`",
        Seeds(f"{PM}/table2-es-p50", TUNING3),
        Seeds(f"{PM}/table2-es-p50", CONFIRM3),
        S_ES,
        ES_CMD,
        kind="goal",
    ),
    *(
        Row(
            "Table 2",
            "POINT-MAZE",
            v,
            # These runs predate the ES's ME-ES rules (es.policy = "me-es" and the rest): their
            # policy is QD-TD3's actor and their budget counts the mean's evaluation steps too.
            "1e8, 50 pairs, ES before the ME-ES rules",
            Seeds(f"{PM}/table2-es-p50", TUNING3),
            Seeds(f"{PM}/table2-es-p50", CONFIRM3),
            S_ES,
            ES_CMD,
            kind="goal",
        )
        for v in (
            "ns-es",
            "nsr-es",
            "nsra-es",
            "me-es-explore-exploit",
            "me-es-explore",
            "me-es-exploit",
        )
    ),
    # Table 2 on ANT-MAZE, one machine: the qdray-ant preset (4e6 env steps), then the probe of
    # the shaped reward with pink noise (1,020,000 env steps, tuning seeds only).
    *(
        Row(
            "Table 2",
            "ANT-MAZE",
            v,
            "4e6, `qdray-ant`",
            Seeds(f"{AM}/qdray-ant", TUNING3),
            Seeds(f"{AM}/qdray-ant", CONFIRM3),
            S_ANT,
            "make ant-maze-seeds",
            kind="ant",
        )
        for v in ("qd-td3", "q-td3")
    ),
    Row(
        "Table 2",
        "ANT-MAZE",
        "q-td3",
        "1.02e6, `qdray-ant-walk`",
        Seeds(f"{AM}/probes", TUNING3, variant="shape-pink05-q-td3"),
        None,
        S_WALK,
        f'make ant-maze-probe PROBE=shape-pink05 PROBE_ARGS="{WALK_ARGS}"',
        kind="ant",
    ),
    # QD-TD3's probes at 1,020,000 env steps: qdray-ant-walk alone (seeds 1 and 2; seed 0 is its
    # 4e6 row's) and with the novelty shaped too, the qdray-ant-walk-novelty preset.
    Row(
        "Table 2",
        "ANT-MAZE",
        "qd-td3",
        "1.02e6, `qdray-ant-walk-novelty`",
        Seeds(f"{AM}/probes", TUNING3, variant="walk-novshape-qd-td3"),
        None,
        S_WALK,
        "make ant-maze-probe PROBE=walk-novshape PROBE_VARIANTS=qd-td3 "
        'PROBE_ARGS="--preset qdray-ant-walk --set td3.novelty_shaping=potential"',
        kind="ant",
        readme=False,
    ),
    # The qdray-ant-walk preset's rows at 4e6, as they finish (the tuning seeds first).
    Row(
        "Table 2",
        "ANT-MAZE",
        "qd-td3",
        "4e6, `qdray-ant-walk`",
        Seeds(f"{AM}/qdray-ant-walk", (0,)),
        None,
        S_WALK,
        WALK_ROWS_CMD,
        kind="ant",
        readme=False,
    ),
    # qdray-ant-walk-novelty's rows at 4e6: tuning seeds 0-2 are their probes resumed from 1.02e6
    # (`qdray resume <its checkpoint> --max-env-steps 4000000`), the preset's settings.
    Row(
        "Table 2",
        "ANT-MAZE",
        "qd-td3",
        "4e6, `qdray-ant-walk-novelty`",
        Seeds(f"{AM}/qdray-ant-walk-novelty", TUNING3),
        None,
        S_WALK,
        WALK_ROWS_CMD.replace("qdray-ant-walk", "qdray-ant-walk-novelty"),
        kind="ant",
    ),
    # ANT-MAZE's ES family at the same 4e6 env steps (the perturbations' count), one seed a set.
    *(
        Row(
            "Table 2",
            "ANT-MAZE",
            v,
            "4e6, `qdray-ant-es`",
            Seeds(f"{AM}/qdray-ant-es", (0,)),
            Seeds(f"{AM}/qdray-ant-es", (100,)) if v in ANT_ES_CONFIRMED else None,
            S_ANT_ES,
            "make ant-maze-es ANT_ES_OUT=results/ant_maze/qdray-ant-es",
            kind="ant",
            readme=False,
        )
        for v in ANT_ES_DONE
    ),
)


def _summary(cell: Seeds, variant: str, seed: int) -> dict:
    rel = cell.elsewhere.get(seed) or f"{cell.folder}/{cell.variant or variant}-seed{seed}.json"
    path = ROOT / rel
    if not path.is_file():
        raise SystemExit(f"results_table: {rel} is missing (a row of analysis/results_table.py)")
    return json.loads(path.read_text())


def _steps(x: float) -> str:
    mantissa, exponent = f"{x:.1e}".split("e")
    return f"{mantissa}e{int(exponent)}"


def _goal(s: dict, policy_goal: bool) -> bool | None:
    """Whether a policy (an archive episode) reached the goal, None where the summary can't tell."""
    if "exploration_goal_reached_at" in s or policy_goal:
        return s.get("goal_reached_at") is not None
    return None


def cell(row: Row, cell_seeds: Seeds | None) -> str:
    if cell_seeds is None:
        return "not run"
    runs = [_summary(cell_seeds, row.variant, s) for s in cell_seeds.seeds]
    n = len(runs)
    if row.kind == "ant":
        best = ", ".join(f"{s['best_score']:.1f}" for s in runs)
        cover = ", ".join(f"{s['archive_coverage']:.2f}" for s in runs)
        return f"{best} (coverage {cover})"
    if row.kind == "goal":
        at = [s["goal_reached_at"] for s in runs if s.get("goal_reached_at") is not None]
        steps = f" ({', '.join(_steps(x) for x in at)})" if at else ""
        return f"{len(at)} of {n}{steps}"
    best = ", ".join(f"{s['best_return']:.1f}" for s in runs)
    goals = [_goal(s, row.policy_goal) for s in runs]
    if any(g is None for g in goals):
        return best
    return f"{best} ({sum(goals)} of {n} at the goal)"


def paper(row: Row) -> str:
    if row.maze == "POINT-MAZE":
        if row.table == "Table 1":
            *_, mean, std = PAPER_TABLE1[row.variant]
            return f"{mean:.0f} ± {std:.0f}"
        return "not in the paper"
    for _, variant, mean, std, _, to_goal, _ in PAPER_TABLE2:
        if variant == row.variant:
            reach = "never at -10" if math.isinf(to_goal) else f"-10 at {_steps(to_goal)}"
            return f"{mean:g} ± {std:g} ({reach})"
    return "not in the paper"


def _measure(row: Row) -> str:
    return {"return": "best return", "goal": "at the goal", "ant": "best score"}[row.kind]


def render(with_command: bool) -> str:
    head = [
        "table",
        "row",
        "budget, preset",
        "measure",
        "tuning seeds",
        "confirmation seeds",
        "the paper",
    ]
    if with_command:
        head.append("command")
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    link = "#" if with_command else f"{RESULTS}#"
    for row in ROWS:
        if not (with_command or row.readme):
            continue
        name = row.label or LABELS[row.variant]
        values = [
            f"[{row.table}, {row.maze}]({link}{row.section})",
            name,
            row.budget,
            _measure(row),
            cell(row, row.tuning),
            cell(row, row.confirmation),
            paper(row),
        ]
        if with_command:
            values.append(f"`{row.command}`")
        lines.append("| " + " | ".join(values) + " |")
    return "\n".join(lines)


def tables() -> dict[str, str]:
    return {"README.md": render(with_command=False), RESULTS: render(with_command=True)}


def embedded(text: str) -> str | None:
    """The table between the markers of a doc, None where it has none."""
    if BEGIN not in text or END not in text:
        return None
    return text.split(BEGIN, 1)[1].split(END, 1)[0].strip("\n")


def write(doc: str, table: str) -> bool:
    """Put ``table`` between the markers of ``doc``; True where it changed."""
    path = ROOT / doc
    text = path.read_text()
    if embedded(text) is None:
        raise SystemExit(f"results_table: {doc} has no {BEGIN} ... {END} markers")
    before, rest = text.split(BEGIN, 1)
    after = rest.split(END, 1)[1]
    new = f"{before}{BEGIN}\n{table}\n{END}{after}"
    if new != text:
        path.write_text(new)
    return new != text


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--write", action="store_true", help="rewrite the tables in the docs")
    group.add_argument("--check", action="store_true", help="exit 1 where a doc's table differs")
    args = parser.parse_args(argv)
    stale = []
    for doc, table in tables().items():
        if args.write:
            print(f"{doc}: {'rewritten' if write(doc, table) else 'unchanged'}")
        elif args.check:
            if embedded((ROOT / doc).read_text()) != table:
                stale.append(doc)
        else:
            print(f"{doc}:\n{table}\n")
    if stale:
        print(
            f"results table out of date in {', '.join(stale)}: "
            "python analysis/results_table.py --write",
            file=sys.stderr,
        )
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
