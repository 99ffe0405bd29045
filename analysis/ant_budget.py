"""ANT-MAZE at equal env steps: QD-TD3, Q-TD3 and the ES family at one machine's budget.

Table 2 asks how far each method gets for the env steps it spends. The paper answers at 6e8
(QD-TD3) and 1e10 (the ES family) env steps; this script answers at the budgets one machine
runs, from the committed summaries ``<variant>-seed<s>.json`` and their curves files of each
folder given (a preset's runs: ``make ant-maze-seeds``, ``make ant-maze-es``), and writes:

- ``budget.md``: at each budget (1e6, 4e6 and 2e7 env steps, those some run reached), each
  row's best final distance so far (minus the smallest final distance to the goal of any episode
  it scored, as Table 2's final performance) and its archive's coverage (10 x 10 grid), the
  tuning seeds (0-2) and the confirmation seeds (100-102) each in its own column, the mean and
  each seed's value; first on every env step played (the ES's evaluations of the mean included),
  then the ES rows on their perturbations' steps alone (the ME-ES code's count, on which their
  budget stops); the paper's Table 2 rows below, as it gives them, at its own budgets;
- ``budget.png``: the best final distance so far and the coverage against env steps, one colour
  a row, one line a seed (dashed: the confirmation seeds).

A row at budget B is read at the first iteration that had played B env steps. A run without a
curves file (from before qdray wrote one) gives only its end, at the budget it ended on.

    .venv/bin/python analysis/ant_budget.py             # the default folders, into qdray-ant-es/
    .venv/bin/python analysis/ant_budget.py --out DIR DIR1 DIR2 ...
    .venv/bin/python analysis/ant_budget.py --write-docs  # and docs/results.md's 4e6 table
"""

from __future__ import annotations

import argparse
import json
import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from qdray.analysis import CONFIRMATION_SEEDS, TUNING_SEEDS
from qdray.analysis.runs import short_steps
from qdray.config import ES_VARIANTS, VARIANTS
from qdray.paper import LABELS, PAPER_SEEDS, PAPER_TABLE2

ROOT = Path(__file__).resolve().parents[1]
ANT = ROOT / "results" / "ant_maze"
FOLDERS = ("qdray-ant-es", "qdray-ant-walk-novelty", "qdray-ant-walk", "qdray-ant")
BUDGETS = (1_000_000, 4_000_000, 20_000_000)
TUNING, CONFIRMATION = frozenset(TUNING_SEEDS), frozenset(CONFIRMATION_SEEDS)
#: a run without curves stands at budget B when it ended within this share past B
END_SLACK = 0.02
NAME = re.compile(
    rf"^(?P<variant>{'|'.join(map(re.escape, (*VARIANTS, *ES_VARIANTS)))})-seed(?P<seed>\d+)$"
)


@dataclass
class Run:
    """One committed run: its row's label, seed, summary and curves (None: none committed)."""

    folder: str
    variant: str
    seed: int
    summary: dict
    curves: pd.DataFrame | None

    @property
    def row(self) -> tuple[str, str]:
        return self.folder, self.variant


def load_runs(directories: list[Path]) -> list[Run]:
    """The runs of each folder: every ``<variant>-seed<s>.json`` beside the curves it has."""
    runs = []
    for directory in directories:
        for path in sorted(directory.glob("*.json")):
            match = NAME.match(path.stem)
            if match is None:
                continue
            curves_path = path.with_suffix(".curves.csv")
            curves = pd.read_csv(curves_path) if curves_path.is_file() else None
            summary = json.loads(path.read_text())
            runs.append(Run(directory.name, match["variant"], int(match["seed"]), summary, curves))
    return runs


def _count(run: Run, count: str) -> pd.Series:
    """The curves' env steps on ``count``: 'total' (every step) or 'perturbations' (an ES run's
    perturbations alone; QD-RL's runs have no such split and keep their total)."""
    assert run.curves is not None
    if count == "perturbations" and "es/perturbation_env_steps" in run.curves:
        return run.curves["es/perturbation_env_steps"]
    return run.curves["env_steps"]


def best_so_far(curves: pd.DataFrame) -> pd.Series:
    """The best final distance up to each iteration: the running max of the iteration's best
    and of the run's own best-so-far column (an ES run's first row has only the latter)."""
    best = curves["score/best"]
    if "score/best_so_far" in curves:
        best = best.combine(curves["score/best_so_far"], np.fmax)
    return best.cummax()


def at_budget(run: Run, budget: int, count: str = "total") -> dict | None:
    """The run at ``budget`` env steps (on ``count``): its best final distance so far and its
    archive's coverage at the first iteration that had played them; None where it did not."""
    if run.curves is None:
        key = "budget_env_steps" if count == "perturbations" else "env_steps"
        played = int(run.summary.get(key, run.summary["env_steps"]))
        if not budget <= played <= budget * (1 + END_SLACK):
            return None
        return {
            "best": float(run.summary["best_score"]),
            "coverage": run.summary["archive_coverage"],
        }
    steps = _count(run, count)
    reached = np.flatnonzero(steps.to_numpy() >= budget)
    if not len(reached):
        return None
    row = reached[0]
    return {
        "best": float(best_so_far(run.curves).iloc[row]),
        "coverage": float(run.curves["archive/coverage"].iloc[row]),
    }


def _cell(values: list[float], digits: int) -> str:
    if not values:
        return "not run"
    each = ", ".join(f"{v:.{digits}f}" for v in values)
    return each if len(values) == 1 else f"{np.mean(values):.{digits}f} ({each})"


def _label(folder: str, variant: str) -> str:
    return f"{LABELS.get(variant, variant)}, `{folder}`"


def table(runs: list[Run], budget: int, count: str = "total") -> list[str]:
    """The rows of one budget: each (folder, variant) with a run at it, both seed sets."""
    rows: dict[tuple[str, str], dict[str, list[tuple[int, dict]]]] = {}
    for run in runs:
        if count == "perturbations" and run.variant not in ES_VARIANTS:
            continue
        at = at_budget(run, budget, count)
        seeds = (
            "tuning" if run.seed in TUNING else "confirmation" if run.seed in CONFIRMATION else None
        )
        if at is not None and seeds is not None:
            rows.setdefault(run.row, {"tuning": [], "confirmation": []})[seeds].append(
                (run.seed, at)
            )
    lines = []
    for (folder, variant), sets in rows.items():
        cells = []
        for measure, digits in (("best", 1), ("coverage", 2)):
            for name in ("tuning", "confirmation"):
                got = sorted(sets[name], key=lambda item: item[0])
                cells.append(_cell([at[measure] for _, at in got], digits))
        seeds = ", ".join(
            str(s)
            for name in ("tuning", "confirmation")
            for s, _ in sorted(sets[name], key=lambda i: i[0])
        )
        lines.append(f"| {_label(folder, variant)} | {seeds} | " + " | ".join(cells) + " |")
    return lines


HEADER = (
    "| row | seeds | best final distance, tuning seeds | confirmation seeds | coverage, tuning "
    "seeds | confirmation seeds |",
    "|---|---|---|---|---|---|",
)


def paper_rows() -> list[str]:
    """The paper's Table 2 (its QD-TD3 and Q-TD3, and the ME-ES paper's rows it quotes)."""
    lines = [
        f"The paper's Table 2, at its own budgets ({PAPER_SEEDS} seeds a row; final performance, "
        "the evolutionary rows quoted from the ME-ES paper; coverage not given):",
        "",
        "| row | sampled env steps | final performance | env steps to -10 |",
        "|---|---|---|---|",
    ]
    for name, _, mean, std, steps, to_10, _ in PAPER_TABLE2:
        reached = "never" if math.isinf(to_10) else short_steps(to_10)
        row = f"{short_steps(steps)} | {mean:g} ± {std:g} | {reached}"
        lines.append(f"| {name} (the paper's) | {row} |")
    return lines


def report(runs: list[Run], budgets: tuple[int, ...] = BUDGETS) -> str:
    """``budget.md``: a table per budget some run reached, on both counts, then the paper's."""
    lines = [
        "# ANT-MAZE at equal env steps",
        "",
        "Each row's best final distance so far and its archive's coverage at the first iteration "
        "that had played the budget, from the committed summaries and curves "
        "(`analysis/ant_budget.py`); the mean over a seed set, then each seed's value.",
        "",
    ]
    for count, words in (
        ("total", "every env step played, the ES's evaluations of the mean included"),
        (
            "perturbations",
            "the ES rows on their perturbations' env steps alone (the ME-ES code's count)",
        ),
    ):
        for budget in budgets:
            rows = table(runs, budget, count)
            if rows:
                lines += [f"## At {budget:,} env steps: {words}", "", *HEADER, *rows, ""]
    return "\n".join([*lines, *paper_rows()]) + "\n"


def figure(runs: list[Run], out: Path) -> Path:
    """``budget.png``: best final distance so far and coverage against env steps (log scale)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    drawn = [run for run in runs if run.curves is not None]
    # A run without curves (from before qdray wrote them) is its end alone: a marker.
    ends = [run for run in runs if run.curves is None and "env_steps" in run.summary]
    rows = list(dict.fromkeys(run.row for run in (*drawn, *ends)))
    palette = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    colours = {row: palette[i % len(palette)] for i, row in enumerate(rows)}
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    labelled = set()
    for run in drawn:
        steps = run.curves["env_steps"]
        best = best_so_far(run.curves)
        cover = run.curves["archive/coverage"]
        label = None if run.row in labelled else _label(*run.row).replace("`", "")
        labelled.add(run.row)
        style = "--" if run.seed in CONFIRMATION else "-"
        for ax, values in zip(axes, (best, cover), strict=True):
            ax.plot(steps, values, style, color=colours[run.row], lw=1, alpha=0.85, label=label)
    for run in ends:
        label = None if run.row in labelled else _label(*run.row).replace("`", "") + " (end)"
        labelled.add(run.row)
        marker = "o" if run.seed in CONFIRMATION else "s"
        values = (run.summary.get("best_score"), run.summary.get("archive_coverage"))
        for ax, value in zip(axes, values, strict=True):
            if value is not None:
                ax.plot(
                    run.summary["env_steps"],
                    value,
                    marker,
                    color=colours[run.row],
                    ms=4,
                    fillstyle="none",
                    label=label,
                )
    for ax, title in zip(axes, ("best final distance so far", "archive coverage"), strict=True):
        ax.set_xscale("log")
        ax.set_xlabel("env steps (all played)")
        ax.set_title(title, fontsize=10)
        ax.grid(alpha=0.3)
    axes[0].axhline(-10, color="grey", lw=0.6, ls=":")
    axes[0].legend(fontsize=7, loc="upper left")
    fig.suptitle(
        "ANT-MAZE at one machine's budget: one line a seed (dashed: confirmation seeds; "
        "markers: a run's end alone, o confirmation)"
    )
    fig.tight_layout()
    path = out / "budget.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


#: docs/results.md's copy of budget.md's 4e6 table on every env step, between these markers
DOCS = ROOT / "docs" / "results.md"
DOCS_BEGIN, DOCS_END = "<!-- ANT-ES-TABLE -->", "<!-- /ANT-ES-TABLE -->"
DOCS_BUDGET = 4_000_000


def docs_table(budget_md: str, budget: int = DOCS_BUDGET) -> str:
    """The table of ``budget`` on every env step played, as ``budget.md`` has it."""
    title = f"## At {budget:,} env steps: every env step played"
    sections = [part for part in budget_md.split("\n## ") if ("## " + part).startswith(title)]
    if not sections:
        raise SystemExit(f"ant_budget: budget.md has no table at {budget:,} env steps")
    return "\n".join(line for line in sections[0].splitlines() if line.startswith("|"))


def docs_embedded(text: str) -> str | None:
    """The table between the markers of docs/results.md, None where it has none."""
    if DOCS_BEGIN not in text or DOCS_END not in text:
        return None
    return text.split(DOCS_BEGIN, 1)[1].split(DOCS_END, 1)[0].strip("\n")


def write_docs(table_text: str, path: Path = DOCS) -> None:
    text = path.read_text()
    if docs_embedded(text) is None:
        raise SystemExit(f"ant_budget: {path} has no {DOCS_BEGIN} ... {DOCS_END} markers")
    before, rest = text.split(DOCS_BEGIN, 1)
    path.write_text(f"{before}{DOCS_BEGIN}\n{table_text}\n{DOCS_END}{rest.split(DOCS_END, 1)[1]}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("folders", type=Path, nargs="*", default=[ANT / f for f in FOLDERS])
    parser.add_argument("--out", type=Path, default=ANT / "qdray-ant-es")
    parser.add_argument(
        "--write-docs",
        action="store_true",
        help="also copy the 4e6 table into docs/results.md (its ANT-ES-TABLE markers)",
    )
    args = parser.parse_args()
    runs = load_runs([f for f in args.folders if f.is_dir()])
    if not runs:
        raise SystemExit(f"ant_budget: no run summaries in {', '.join(map(str, args.folders))}")
    args.out.mkdir(parents=True, exist_ok=True)
    text = report(runs)
    (args.out / "budget.md").write_text(text)
    print(text, end="")
    if args.write_docs:
        write_docs(docs_table(text))
        print(f"docs: {DOCS.relative_to(ROOT)}'s 4e6 table rewritten")
    print(f"figure: {figure(runs, args.out)}")


if __name__ == "__main__":
    main()
