"""The ANT-MAZE probe table: what each learning change does to TD3 on the ant, seed by seed.

A probe is ``make ant-maze-probe PROBE=<name> PROBE_ARGS="--set ..."``: the qdray-ant preset's
Q-TD3 (or QD-TD3) on the tuning seeds 0-2 for 1,020,000 env steps (100,800 gradient steps),
with the change on top. This script turns each probe run into committed data beside its
summary, then the table:

- ``<run>.curves.csv``: the run's metric history, an iteration a row (the one the run wrote
  beside its summary; for a run from before qdray wrote it, read from its MLflow run);
- ``<run>.probe.json``: the critic's slope at the final generation's actions, read from the
  run's last checkpoint (which is not committed: its replay buffer is 140 MB);
- ``probes.md``: one row per probe, each measure as the mean over seeds and each seed's value;
  ``probes-seed0.md`` the same on tuning seed 0 alone;
- ``probes-roles.md``: for the runs with both roles (QD-TD3), the final generation played
  without noise, its quality and its diversity members apart;
- ``probes.png``: each probe's curves, one line a seed.

The measures (docs/results.md, "The ant walks"):

- at the bound: the share of the archive episodes' torque coordinates with |a| > 0.99, the
  median over the last 10 iterations (the final generations; those episodes carry the
  exploration noise, clipped at the bound); noiseless: the final generation's members each
  played once without noise from the checkpoint (``qdray policies``), the median member;
- moved: how far an archive episode's ant went from its first step to its last, the mean over
  the last 10 iterations' episodes; noiseless, the mean over the final generation played so;
  and the most any episode of the run moved;
- slope agreement: |mean over 2,048 buffer states of sign(dQ_1/da)|, averaged over the action
  coordinates and the final generation's actors (1: the critic pushes every torque the same way
  at every state, which drives an actor to the bound; about 0: a push that depends on the state);
- best final distance: the run's best score (minus the final distance to the goal, one episode),
  the first env step it reached -30 (the dead end), and the archive's coverage (10 x 10 grid).

    .venv/bin/python analysis/ant_probes.py                      # export new runs, write the table
    .venv/bin/python analysis/ant_probes.py --table-only         # the table from committed data
    .venv/bin/python analysis/ant_probes.py --dir results/ant_maze/qdray-ant-walk  # its rows
    .venv/bin/python analysis/ant_probes.py --at-env-steps 1020000 \
        --with results/ant_maze/qdray-ant-walk      # every run at one budget, from its curves

A preset's rows (``make ant-maze-seeds``, summaries ``<variant>-seed<s>.json``) take the same
measures, labelled by their folder's name, with ``probes-tuning.md`` and
``probes-confirmation.md`` beside the table: each seed set apart.

The export reads the MLflow store of the runs (MLFLOW_TRACKING_URI, else ./mlflow.db); a run
already exported at its summary's env steps is not read again. A summary an older qdray wrote
(this machine's paths, the run's page in the MLflow UI) is first rewritten as qdray writes one
now, its paths from its own folder (:func:`normalise`).
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

import numpy as np
import pandas as pd

from qdray.config import VARIANTS
from qdray.loop import generation_roles
from qdray.summary import from_file, is_older, read_summary, write_summary
from qdray.td3 import QUALITY

ROOT = Path(__file__).resolve().parents[1]
PROBES = ROOT / "results" / "ant_maze" / "probes"
# A probe's run is <probe>-<variant>-seed<s>; a row of `make ant-maze-seeds` (its folder's
# preset, tuning and confirmation seeds) is <variant>-seed<s>, labelled by its folder's name.
NAME = re.compile(r"^(?:(?P<probe>.+)-)?(?P<variant>q-td3|qd-td3)-seed(?P<seed>\d+)$")
TUNING, CONFIRMATION = {0, 1, 2}, {100, 101, 102}
LAST = 10  # the final iterations whose medians and means the table gives


def export(summary_path: Path, tracking_uri: str | None = None) -> bool:
    """Writes ``<run>.curves.csv`` and ``<run>.probe.json`` beside a probe's summary, unless they
    are there. Returns whether it wrote them."""
    from qdray.analysis.runs import run_curves

    curves_path = summary_path.with_suffix(".curves.csv")
    probe_path = summary_path.with_suffix(".probe.json")
    normalise(summary_path)
    summary = read_summary(summary_path)  # its checkpoint as this machine's path
    if curves_path.exists() and probe_path.exists():
        exported = json.loads(probe_path.read_text())["checkpoint_env_steps"]
        if exported == summary["env_steps"]:  # else the run went on since
            return False
    if _written_by_the_run(curves_path, summary["env_steps"]):
        # qdray wrote the run's whole history beside its summary (every metric, an iteration a
        # row): it stays, and only the checkpoint's measures are added.
        probe_path.write_text(json.dumps(slope_of(summary), indent=2) + "\n")
        return True
    from qdray.tracking import tracking_uri as current_uri

    run_id = summary["mlflow_run_id"]
    curves = run_curves(tracking_uri or current_uri(), run_id)
    if not any("score/best" in row for row in curves.rows):
        raise SystemExit(f"{summary_path}: its MLflow run {run_id} has no history here")
    curves.write(curves_path)  # as the run would have written it beside its summary
    probe_path.write_text(json.dumps(slope_of(summary), indent=2) + "\n")
    return True


def _written_by_the_run(curves_path: Path, env_steps: int) -> bool:
    """Whether ``curves_path`` is the history qdray writes beside a summary (it has an
    ``iteration`` column, which this script's MLflow export does not) up to ``env_steps``."""
    if not curves_path.exists():
        return False
    curves = pd.read_csv(curves_path)
    return "iteration" in curves and len(curves) and int(curves["env_steps"].iloc[-1]) == env_steps


def normalise(summary_path: Path) -> bool:
    """Rewrites a probe's summary that an older qdray wrote as qdray writes one now
    (:mod:`qdray.summary`): its paths from its own folder, not this machine's root (the older
    summaries' checkpoint) or the repository's (their coverage map, under the Makefile's relative
    ``--out``; and the checkpoint of those this script rewrote before), without the run's page
    in an MLflow store that is not committed. Returns whether it rewrote the file."""
    summary = json.loads(summary_path.read_text())
    if not is_older(summary):
        return False
    # An older summary's relative paths are from the root, where the Makefile runs the probes.
    write_summary(from_file(summary, summary_path.parent, older_from=ROOT), summary_path)
    return True


def slope_of(summary: dict) -> dict:
    """From the run's last checkpoint: the final generation's critic slope agreement, and each
    member played once without noise (``qdray policies``: how far it moved, its torques at the
    bound, its final distance)."""
    from qdray.policies import SLOPE_STATES, report

    rep = report(summary["checkpoint"])  # read_summary's: this machine's path
    members = [e for e in rep["episodes"] if e["who"].startswith("generation member")]
    return {
        "slope_agreement": rep["slope_agreement"],
        "slope_states": SLOPE_STATES,
        "noiseless": [
            {k: e[k] for k in ("who", "moved", "saturated", "score", "action_spread")}
            for e in members
        ],
        "checkpoint_env_steps": rep["env_steps"],
        "checkpoint_gradient_steps": rep["gradient_steps"],
    }


def _curve_measures(curves: pd.DataFrame) -> dict:
    """The measures a run's curves give up to their last row: the torques at the bound (the
    last iterations' median), how far the ants moved (their mean) and the most any moved."""
    last = curves.tail(LAST)
    return {
        "at_bound": float(last["policy/at_bound"].median()),
        "moved": float(last["policy/moved_mean"].mean()),
        "moved_max": float(curves["policy/moved_max"].max()),
    }


def measures(summary_path: Path) -> dict:
    """One probe run's measures, from its committed summary, curves and probe files."""
    summary = json.loads(summary_path.read_text())
    curves = pd.read_csv(summary_path.with_suffix(".curves.csv"), index_col="env_steps")
    probe = json.loads(summary_path.with_suffix(".probe.json").read_text())
    agreement = probe["slope_agreement"]
    noiseless = probe.get("noiseless") or [{"saturated": np.nan, "moved": np.nan}]
    return {
        **_curve_measures(curves),
        "at_bound_noiseless": float(np.median([e["saturated"] for e in noiseless])),
        "moved_noiseless": float(np.mean([e["moved"] for e in noiseless])),
        "slope_agreement": float(np.mean(agreement)) if agreement else float("nan"),
        "best": float(summary["best_score"]),
        "to_30": summary.get("steps_to_score_-30"),
        "coverage": float(summary["archive_coverage"]),
        "env_steps": int(summary["env_steps"]),
        "gradient_steps": int(summary["gradient_steps"]),
        "wall_min": float(summary["wall_s"]) / 60,
    }


def _cell(values: list[float], digits: int, percent: bool = False) -> str:
    fmt = (lambda x: f"{100 * x:.0f}%") if percent else (lambda x: f"{x:.{digits}f}")
    return f"{fmt(float(np.mean(values)))} ({', '.join(fmt(v) for v in values)})"


def _steps(values: list[int | None]) -> str:
    reached = [v for v in values if v is not None]
    cells = ", ".join("never" if v is None else f"{v / 1e6:.2f}e6" for v in values)
    return f"{len(reached)}/{len(values)}: {cells}"


def table(directory: Path = PROBES, seeds: set[int] | None = None) -> str:
    """``probes.md``'s table: one row per probe and variant, in the order first exported; with
    ``seeds``, those seeds' runs alone (``probes-seed0.md``: every probe on the one seed that all
    have run, the leave-one-out's comparison)."""
    rows: dict[tuple[str, str], list[tuple[int, dict]]] = {}
    for path in sorted(directory.glob("*.json")):
        match = NAME.match(path.stem)
        if match is None or not path.with_suffix(".curves.csv").exists():
            continue
        if seeds is not None and int(match["seed"]) not in seeds:
            continue
        key = (match["probe"] or directory.name, match["variant"])
        rows.setdefault(key, []).append((int(match["seed"]), measures(path)))
    header = (
        "| probe | variant | seeds | at the bound | at the bound, noiseless | moved (last 10 its.) "
        "| moved, noiseless | moved, run's max | slope agreement | best final distance | "
        "reached -30 | coverage | env steps | wall, min |"
    )
    lines = [header, "|" + "---|" * 14]
    for (probe, variant), runs in rows.items():
        runs.sort(key=lambda item: item[0])
        seeds = [s for s, _ in runs]
        m = {k: [r[k] for _, r in runs] for k in runs[0][1]}
        lines.append(
            f"| {probe} | {variant} | {', '.join(map(str, seeds))} | "
            f"{_cell(m['at_bound'], 0, percent=True)} | "
            f"{_cell(m['at_bound_noiseless'], 0, percent=True)} | {_cell(m['moved'], 1)} | "
            f"{_cell(m['moved_noiseless'], 1)} | "
            f"{_cell(m['moved_max'], 1)} | {_cell(m['slope_agreement'], 2)} | "
            f"{_cell(m['best'], 1)} | {_steps(m['to_30'])} | {_cell(m['coverage'], 2)} | "
            f"{_cell([x / 1e6 for x in m['env_steps']], 2)}e6 | {_cell(m['wall_min'], 0)} |"
        )
    return "\n".join(lines) + "\n"


def roles(variant: str, members: int) -> list[str]:
    """Each final-generation member's role, in the order the loop gives them
    (:func:`qdray.loop.generation_roles`)."""
    split = generation_roles(members, VARIANTS[variant].quality_fraction)
    return ["quality" if role == QUALITY else "diversity" for role in split]


def roles_table(directory: Path = PROBES) -> str:
    """``probes-roles.md``: each run whose final generation has both roles, its members played
    once without noise (the probe file's), the quality and the diversity members apart: the
    median member's torques at the bound and the members' mean distance moved."""
    lines = [
        "The final generation played once without noise, by role (median member's torques at "
        "the bound; mean distance moved):",
        "",
        "| probe | variant | seed | quality: at the bound | quality: moved | "
        "diversity: at the bound | diversity: moved |",
        "|" + "---|" * 7,
    ]
    for path in sorted(directory.glob("*.probe.json")):
        match = NAME.match(path.name[: -len(".probe.json")])
        members = [] if match is None else json.loads(path.read_text()).get("noiseless") or []
        of = roles(match["variant"], len(members)) if members else []
        if set(of) != {"quality", "diversity"}:
            continue
        cells = []
        for role in ("quality", "diversity"):
            mine = [m for m, r in zip(members, of, strict=True) if r == role]
            cells.append(f"{100 * float(np.median([m['saturated'] for m in mine])):.0f}%")
            cells.append(f"{float(np.mean([m['moved'] for m in mine])):.1f}")
        lines.append(
            f"| {match['probe'] or directory.name} | {match['variant']} | {match['seed']} | "
            + " | ".join(cells)
            + " |"
        )
    return "\n".join(lines) + "\n"


def measures_at(curves_path: Path, env_steps: int) -> dict | None:
    """One run's measures at ``env_steps``, from its curves alone (the checkpoint's measures are
    of the run's end): its history up to that step, or None where the run ended before it."""
    curves = pd.read_csv(curves_path)
    if int(curves["env_steps"].iloc[-1]) < env_steps:
        return None
    upto = curves[curves["env_steps"] <= env_steps]
    best = upto["score/best_so_far"]
    hit = upto.loc[best >= -30, "env_steps"]
    return {
        **_curve_measures(upto),
        "best": float(best.iloc[-1]),
        "to_30": int(hit.iloc[0]) if len(hit) else None,
        "coverage": float(upto["archive/coverage"].iloc[-1]),
        "env_steps": int(upto["env_steps"].iloc[-1]),
    }


def table_at(directories: list[Path], env_steps: int) -> str:
    """``probes-at-<env_steps>.md``: every run of ``directories`` (probes, a preset's rows) at
    the same env step, the measures its curves give; a run that ended before it is left out."""
    rows: dict[tuple[str, str], list[tuple[int, dict]]] = {}
    for directory in directories:
        for path in sorted(directory.glob("*.curves.csv")):
            match = NAME.match(path.name[: -len(".curves.csv")])
            at = None if match is None else measures_at(path, env_steps)
            if at is not None:
                key = (match["probe"] or directory.name, match["variant"])
                rows.setdefault(key, []).append((int(match["seed"]), at))
    lines = [
        f"At {env_steps:,} env steps, from each run's curves (a run that ended before is left "
        "out):",
        "",
        "| probe | variant | seeds | at the bound (last 10 its.) | moved (last 10 its.) | "
        "moved, run's max | best final distance | reached -30 | coverage |",
        "|" + "---|" * 9,
    ]
    for (probe, variant), runs in rows.items():
        runs.sort(key=lambda item: item[0])
        m = {k: [r[k] for _, r in runs] for k in runs[0][1]}
        lines.append(
            f"| {probe} | {variant} | {', '.join(str(s) for s, _ in runs)} | "
            f"{_cell(m['at_bound'], 0, percent=True)} | {_cell(m['moved'], 1)} | "
            f"{_cell(m['moved_max'], 1)} | {_cell(m['best'], 1)} | {_steps(m['to_30'])} | "
            f"{_cell(m['coverage'], 2)} |"
        )
    return "\n".join(lines) + "\n"


#: the panels of probes.png: (column of curves.csv, title)
PANELS = (
    ("score/best", "the iteration's best final distance"),
    ("policy/moved_mean", "how far its ants moved, mean"),
    ("policy/at_bound", "torques at the bound"),
    ("archive/coverage", "archive coverage"),
)


def figure(directory: Path = PROBES) -> Path:
    """``probes.png``: each probe's curves against env steps, one colour a probe, one line a
    seed, from the committed curves."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = []
    for path in sorted(directory.glob("*.curves.csv")):
        match = NAME.match(path.name[: -len(".curves.csv")])
        if match is not None:
            probe = match["probe"] or directory.name
            runs.append((probe, match["variant"], match["seed"], pd.read_csv(path)))
    probes = list(dict.fromkeys((p, v) for p, v, _, _ in runs))
    colours = dict(zip(probes, plt.rcParams["axes.prop_cycle"].by_key()["color"], strict=False))
    fig, axes = plt.subplots(1, len(PANELS), figsize=(4.2 * len(PANELS), 3.4))
    for ax, (column, title) in zip(axes, PANELS, strict=True):
        labelled = set()
        for probe, variant, _, curves in runs:
            label = None if (probe, variant) in labelled else f"{probe} ({variant})"
            labelled.add((probe, variant))
            ax.plot(
                curves["env_steps"] / 1e6,
                curves[column],
                color=colours[(probe, variant)],
                lw=0.9,
                alpha=0.8,
                label=label,
            )
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("env steps (millions)")
        ax.grid(alpha=0.3)
    axes[0].axhline(-30, color="grey", lw=0.6, ls="--")
    axes[0].legend(fontsize=7, loc="lower right")
    fig.suptitle("ANT-MAZE probes: the qdray-ant preset with each change, one line a seed")
    fig.tight_layout()
    out = directory / "probes.png"
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--dir", type=Path, default=PROBES)
    parser.add_argument("--table-only", action="store_true", help="no export: committed data")
    parser.add_argument(
        "--at-env-steps",
        type=int,
        help="only the table of every run at this env step, from the curves "
        "(probes-at-<N>.md in --dir), the runs of --with too",
    )
    parser.add_argument("--with", dest="others", type=Path, nargs="*", default=[])
    args = parser.parse_args()
    if args.at_env_steps is not None:
        text = table_at([args.dir, *args.others], args.at_env_steps)
        (args.dir / f"probes-at-{args.at_env_steps}.md").write_text(text)
        print(text, end="")
        return
    if not args.table_only:
        for path in sorted(args.dir.glob("*.json")):
            if NAME.match(path.stem) and normalise(path):
                print(f"normalised {path.stem}: its paths from its folder")
            if NAME.match(path.stem) and export(path):
                print(f"exported {path.stem}")
    text = table(args.dir)
    (args.dir / "probes.md").write_text(text)
    print(text, end="")
    (args.dir / "probes-seed0.md").write_text(table(args.dir, seeds={0}))
    # A preset's rows: the tuning and the confirmation seeds apart, each set its own table; a
    # table with no run (no confirmation seed among the probes, no QD-TD3) is not written.
    written = {
        f"probes-{name}.md": table(args.dir, seeds=seeds)
        for name, seeds in (("tuning", TUNING), ("confirmation", CONFIRMATION))
    }
    written["probes-roles.md"] = roles_table(args.dir)
    for name, text in written.items():
        if text.rstrip().endswith("---|"):  # its header and rule alone
            (args.dir / name).unlink(missing_ok=True)
        else:
            (args.dir / name).write_text(text)
    print(f"figure: {figure(args.dir)}")


if __name__ == "__main__":
    main()
