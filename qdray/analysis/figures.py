"""The paper's figures from qdray's runs: learning curves (Figure 3) and coverage maps
(Figure 5)."""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from qdray.analysis.curves import learning_curves
from qdray.analysis.runs import (
    ANT_MAZE,
    ENV_LABELS,
    POINT_MAZE,
    SCORE_METRIC,
    TABLE1_METRIC,
    THRESHOLD,
    VARIANTS,
    AnalysisError,
    archive_table,
    groups,
    label,
    latest_per_seed,
    representative_run,
)
from qdray.config import QD_TD3
from qdray.paper import LABELS

#: The curve of each maze in Figure 3: the highest return on POINT-MAZE, the score on ANT-MAZE.
FIGURE3_METRICS = {POINT_MAZE: TABLE1_METRIC, ANT_MAZE: SCORE_METRIC}
_METRIC_LABELS = {
    "archive/best_return": "highest episode return (archive)",
    "return/best_so_far": "highest episode return so far",
    "score/best": "score: minus the smallest final distance to goal",
}
_COLOURS = dict(
    zip(VARIANTS, ["tab:red", "tab:orange", "tab:green", "tab:blue", "tab:purple"], strict=True)
)


def _envs_in(runs: pd.DataFrame) -> list[str]:
    present = list(dict.fromkeys(runs["env"].dropna()))
    known = [e for e in (POINT_MAZE, ANT_MAZE) if e in present]
    return known + sorted(set(present) - set(known))


def figure3(
    runs: pd.DataFrame,
    path: str | Path,
    metrics: dict[str, str] | None = None,
    threshold: float | None = THRESHOLD,
) -> Path:
    """Learning curves, one panel per environment present in ``runs``: for each variant the
    mean over seeds (line) ± std (band) of the environment's metric (:data:`FIGURE3_METRICS`,
    ``score/best`` for an environment not listed) against env steps. The ANT-MAZE panel shows the
    ``threshold`` of Table 2. Writes a PNG; returns its path."""
    from matplotlib.figure import Figure

    metrics = {**FIGURE3_METRICS, **(metrics or {})}
    envs = _envs_in(runs)
    if not envs:
        raise AnalysisError("figure3: the runs have no env tag")
    fig = Figure(figsize=(6 * len(envs), 4.5), dpi=100, layout="constrained")
    axes = fig.subplots(1, len(envs), squeeze=False)[0]
    for ax, env in zip(axes, envs, strict=True):
        metric = metrics.get(env, SCORE_METRIC)
        curves = learning_curves(runs[runs["env"] == env], metric)
        if curves.empty:
            ax.text(
                0.5, 0.5, f"no {metric} recorded", ha="center", va="center", transform=ax.transAxes
            )
        pairs = groups(curves) if len(curves) else []
        for variant, setting in pairs:
            c = curves[(curves["variant"] == variant) & (curves["setting"] == setting)]
            # A variant's colour, unless a sweep gives it several settings.
            single = sum(p[0] == variant for p in pairs) == 1
            colour = _COLOURS.get(variant) if single else None
            ax.plot(
                c["step"],
                c["mean"],
                color=colour,
                label=f"{label(variant, setting)} ({int(c['seeds'].iloc[0])} seeds)",
                zorder=3 if variant == QD_TD3 else 2,  # QD-TD3 on top of curves it ties with
            )
            ax.fill_between(
                c["step"],
                c["mean"] - c["std"],
                c["mean"] + c["std"],
                color=colour,
                alpha=0.2,
                linewidth=0,
            )
        if env == ANT_MAZE and threshold is not None:
            ax.axhline(
                threshold,
                color="0.4",
                linestyle="--",
                linewidth=1,
                label=f"{threshold:g} (Table 2)",
            )
        ax.set_title(ENV_LABELS.get(env, env))
        ax.set_xlabel("env steps")
        ax.set_ylabel(_METRIC_LABELS.get(metric, metric))
        ax.ticklabel_format(axis="x", style="sci", scilimits=(0, 0))
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize="small")
    fig.suptitle("Figure 3: learning curves, mean ± std over seeds")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, bbox_inches="tight")
    return path


def figure5(
    runs: pd.DataFrame,
    env: str,
    path: str | Path,
    metric: str | None = None,
    seeds: dict[str, int] | None = None,
) -> Path:
    """Coverage maps of ``env``: one panel per variant (and sweep setting) with runs, the final
    outcomes of one run's archive (``archive.csv``) coloured by the iteration that added them,
    over the maze.

    Args:
        runs: from :func:`load_runs`.
        env: the environment.
        path: the PNG to write.
        metric: which seed is shown: the one whose final ``metric`` is nearest the variants'
            median (default the environment's Figure 3 metric).
        seeds: a seed per variant instead, e.g. ``{"d-td3": 3}`` (for all its settings).
    """
    from matplotlib.figure import Figure

    from qdray.envs import ENVS
    from qdray.plots import draw_coverage

    picked, _ = latest_per_seed(runs[runs["env"] == env])
    if picked.empty:
        raise AnalysisError(f"figure5: no runs of {env}")
    metric = metric or FIGURE3_METRICS.get(env, SCORE_METRIC)
    pairs = groups(picked)
    missing = [LABELS[v] for v in VARIANTS if v not in {p[0] for p in pairs}]
    info = ENVS.get(env)
    fig = Figure(figsize=(4.4 * len(pairs), 4.6), dpi=100, layout="constrained")
    axes = fig.subplots(1, len(pairs), squeeze=False)[0]
    for ax, (variant, setting) in zip(axes, pairs, strict=True):
        mine = picked[(picked["variant"] == variant) & (picked["setting"] == setting)]
        if seeds and variant in seeds:
            chosen = mine[mine["seed"] == seeds[variant]]
            if chosen.empty:
                raise AnalysisError(f"figure5: no run of {variant} seed {seeds[variant]} on {env}")
            run = chosen.iloc[0]
        else:
            run = representative_run(mine, metric)
        table = archive_table(run)
        title = f"{label(variant, setting)}, seed {run['seed']}"
        if table is None:
            ax.text(0.5, 0.5, "no archive.csv", ha="center", va="center", transform=ax.transAxes)
            ax.set_title(title)
            continue
        outcomes = table[["outcome_0", "outcome_1"]].to_numpy(dtype=float)
        draw_coverage(
            ax, info, outcomes, table["iteration"].to_numpy(), f"{title}\n{len(table)} members"
        )
    heading = f"Figure 5: coverage of {ENV_LABELS.get(env, env)}"
    if missing:
        heading += f" (no runs: {', '.join(missing)})"
    if info is None:
        heading += " (maze geometry unknown: not drawn)"
    fig.suptitle(heading)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, bbox_inches="tight")
    return path


def env_slug(env: str) -> str:
    """``qdray/PointMaze-v0`` -> ``point_maze`` (for file names)."""
    name = env.split("/")[-1].split("-v")[0]
    return "".join("_" + c.lower() if c.isupper() else c for c in name).lstrip("_")
