"""The paper's tables and figures from qdray's MLflow runs; the library of the notebooks in
``analysis/``.

Runs are read from an MLflow store (:func:`load_runs`): the runs of one or more experiments, or
the member runs of one sweep, as a pandas DataFrame, one row a run, with its tags (``variant``,
``env``, ``seed``, ...) and the last value of each of its metrics (``summary/best_return``,
``archive/best_return``, ``score/best``, ...). Curves are read from the metric histories
(:func:`metric_history`, :func:`learning_curves`).

- :func:`table1`: POINT-MAZE ablations (the paper's Table 1), our episode returns next to the
  paper's.
- :func:`table2`: ANT-MAZE (the paper's Table 2): final score, sampled steps, steps to -10 and the
  ratio to QD-TD3 of our runs, with the paper's rows quoted.
- :func:`figure3`: learning curves, one panel per maze (the paper's Figure 3).
- :func:`figure5`: coverage maps of each variant from the runs' ``archive.csv`` (Figure 5).
- :func:`run_notebooks`: executes the notebooks headless (``python -m qdray.analysis
  run-notebooks``).

Conventions: mean ± std are over seeds, the std with ``ddof=0`` (:data:`STD_DDOF`); when an
experiment holds several finished runs of one (env, variant, seed), only the latest counts. The
members of a sweep over more than seeds (``qdray.member`` = ``qd-td3,seed=0,lr=0.001``) are told
apart by their setting (``lr=0.001``, :func:`member_setting`): each setting is a row of its own.
Metric histories are cached per (store, run, metric): runs are expected to be finished.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import math
import os
import re
import sys
import tempfile
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

POINT_MAZE = "qdray/PointMaze-v0"
ANT_MAZE = "qdray/AntMaze-v0"
VARIANTS = ("qd-td3", "d-td3-pareto", "d-td3", "q-td3-pareto", "q-td3")
LABELS = {
    "qd-td3": "QD-TD3",
    "d-td3-pareto": "D-TD3 + PARETO",
    "d-td3": "D-TD3",
    "q-td3-pareto": "Q-TD3 + PARETO",
    "q-td3": "Q-TD3",
}
ENV_LABELS = {POINT_MAZE: "POINT-MAZE", ANT_MAZE: "ANT-MAZE"}
DEFAULT_EXPERIMENTS = {POINT_MAZE: "qdray-point-maze", ANT_MAZE: "qdray-ant-maze"}

#: The recorded number that Table 1 reports as the final episode return (see :func:`table1`).
TABLE1_METRIC = "archive/best_return"
#: The score of ANT-MAZE's Table 2 and Figure 3b: minus the smallest final distance to the goal
#: over the generation.
SCORE_METRIC = "score/best"
#: Table 2's "steps to -10".
THRESHOLD = -10.0
#: Standard deviations over seeds are population ones (numpy's default).
STD_DDOF = 0

#: The paper's Table 1: (optimises quality, optimises diversity, Pareto selection, episode return
#: mean, std). The text version of the paper lost Q-TD3's first tick; Q-TD3 is the quality-only
#: agent ("training the 4 actors to maximize quality only").
PAPER_TABLE1 = {
    "qd-td3": (True, True, True, -29.0, 1.0),
    "d-td3-pareto": (False, True, True, -35.0, 3.0),
    "d-td3": (False, True, False, -111.0, 59.0),
    "q-td3-pareto": (True, False, True, -128.0, 0.0),
    "q-td3": (True, False, False, -128.0, 0.0),
}

#: The paper's Table 2: (name, variant or None, final perf. mean, std, sampled steps, steps to
#: -10, ratio to QD-TD3); ``inf`` where the paper writes ∞. The evolutionary rows are the ME-ES
#: paper's results, as the QD-RL paper quotes them; every row had 5 seeds.
PAPER_TABLE2 = (
    ("QD-TD3", "qd-td3", -10.0, 10.1, 6e8, 5e8, 1.0),
    ("NS-ES", None, -9.0, 5.6, 1e10, 8e9, 16.0),
    ("NSR-ES", None, -27.0, 0.0, 1e10, math.inf, math.inf),
    ("NSRA-ES", None, -10.0, 11.0, 1e10, 8e9, 16.0),
    ("ME-ES-EXPLORE-EXPLOIT", None, -10.0, 6.0, 1e10, 9e9, 18.0),
    ("ME-ES-EXPLORE", None, -11.7, 6.9, 1e10, 9e9, 18.0),
    ("ME-ES-EXPLOIT", None, -25.8, 0.0, 1e10, math.inf, math.inf),
    ("Q-TD3", "q-td3", -26.0, 2.0, 3e8, math.inf, math.inf),
)
PAPER_SEEDS = 5

DASH = "–"
REPO = Path(__file__).resolve().parents[1]
NOTEBOOKS = ("table1_point_maze", "table2_ant_maze", "figures")


class AnalysisError(RuntimeError):
    """The runs asked for cannot be analysed (no such experiment, no runs)."""


# --- where the runs are ------------------------------------------------------------------------


def default_tracking_uri() -> str:
    """``MLFLOW_TRACKING_URI`` (local paths made absolute) when set, else the repository's
    ``mlflow.db`` (the store that ``qdray run`` writes when started from the repository root)."""
    if os.environ.get("MLFLOW_TRACKING_URI"):
        from qdray.tracking import tracking_uri

        return tracking_uri()
    return f"sqlite:///{REPO / 'mlflow.db'}"


def source_from_env(default_experiment: str | Sequence[str]) -> dict:
    """The runs a notebook analyses: ``{"sweep": QDRAY_SWEEP}`` when that is set, else
    ``{"experiment": QDRAY_EXPERIMENT or default_experiment}``; a comma-separated
    ``QDRAY_EXPERIMENT`` names several experiments."""
    sweep = os.environ.get("QDRAY_SWEEP", "").strip()
    if sweep:
        return {"sweep": sweep}
    names = os.environ.get("QDRAY_EXPERIMENT", "").strip()
    if not names:
        return {"experiment": default_experiment}
    parts = [n.strip() for n in names.split(",") if n.strip()]
    return {"experiment": parts[0] if len(parts) == 1 else parts}


def output_dir() -> Path:
    """Where the notebooks write: ``QDRAY_ANALYSIS_OUT``, else ``analysis/output/``."""
    out = Path(os.environ.get("QDRAY_ANALYSIS_OUT") or REPO / "analysis" / "output")
    out.mkdir(parents=True, exist_ok=True)
    return out


def describe_source(experiment=None, sweep=None) -> str:
    if sweep is not None:
        return f"sweep {sweep!r}"
    names = [experiment] if isinstance(experiment, str) else list(experiment or [])
    return "experiment " + ", ".join(repr(n) for n in names)


def _client(uri: str):
    from mlflow.tracking import MlflowClient

    return MlflowClient(tracking_uri=uri)


def _search(client, experiment_ids: list[str], filter_string: str = "") -> list:
    runs, token = [], None
    while True:
        page = client.search_runs(
            experiment_ids, filter_string=filter_string, max_results=1000, page_token=token
        )
        runs.extend(page)
        token = page.token
        if not token:
            return runs


_TAGS = {
    "variant": "variant",
    "env": "env",
    "seed": "seed",
    "sweep_id": "sweep_id",
    "qdray.role": "role",
    "mlflow.parentRunId": "parent_run_id",
    "qdray.member": "member",
    "qdray_version": "qdray_version",
    "git_commit": "git_commit",
}


def load_runs(
    experiment: str | Sequence[str] | None = None,
    sweep: str | None = None,
    tracking_uri: str | None = None,
    statuses: Iterable[str] | None = ("FINISHED",),
) -> pd.DataFrame:
    """The runs of one or more experiments (by name), or the member runs of a sweep (tag
    ``sweep_id``; the sweep's parent run is left out), one row a run.

    Columns: ``run_id``, ``run_name``, ``experiment``, ``status``, ``start_time``, the tags
    ``variant``, ``env``, ``seed`` (an integer), ``sweep_id``, ``role``, ``parent_run_id``,
    ``qdray_version``, ``git_commit``, ``member`` (a sweep member's key), ``setting`` (see
    :func:`member_setting`), ``tracking_uri``, the params ``archive_episode`` (which episode gave
    the archive its returns: ``noisy`` or ``noiseless``) and ``role_assignment`` (how QD-TD3's
    roles were dealt; ``random`` for runs older than the knob), ``batch_mode`` (``per_actor`` or
    ``shared``; ``shared`` for runs older than the knob), ``preset`` (``paper``, ``qdray``; none
    for runs older than presets), and one column per metric holding
    its last value (``summary/best_return``, ``archive/best_return``, ``score/best``, ...).

    Args:
        experiment: an experiment name, or several; names that do not exist are skipped as long as
            one exists.
        sweep: a sweep id instead (searched in every experiment of the store).
        tracking_uri: the store; default :func:`default_tracking_uri`.
        statuses: the run statuses kept (default finished runs only); None keeps every run.

    Raises:
        AnalysisError: no experiment of that name, or no run of the wanted statuses.
    """
    if (experiment is None) == (sweep is None):
        raise ValueError("load_runs: give an experiment name or a sweep id")
    uri = tracking_uri or default_tracking_uri()
    client = _client(uri)
    what = describe_source(experiment, sweep)
    experiments = {e.experiment_id: e.name for e in client.search_experiments()}
    if sweep is not None:
        found = _search(client, list(experiments), f"tags.sweep_id = '{sweep}'")
    else:
        names = [experiment] if isinstance(experiment, str) else list(experiment)
        ids = [i for i, n in experiments.items() if n in names]
        if not ids:
            raise AnalysisError(
                f"no MLflow experiment named {', '.join(map(repr, names))} in {uri} "
                f"(experiments there: {', '.join(sorted(experiments.values())) or 'none'})"
            )
        found = _search(client, ids)
    rows = []
    for run in found:
        tags = run.data.tags
        if tags.get("qdray.role") == "sweep":
            continue
        row = {
            "run_id": run.info.run_id,
            "run_name": run.info.run_name,
            "experiment": experiments.get(run.info.experiment_id, run.info.experiment_id),
            "status": run.info.status,
            "start_time": pd.to_datetime(run.info.start_time, unit="ms"),
        }
        row.update({col: tags.get(tag) for tag, col in _TAGS.items()})
        row["tracking_uri"] = uri
        row["archive_episode"] = run.data.params.get("rollout.archive_episode")
        # Runs from before the knob dealt QD-TD3's roles at random.
        row["role_assignment"] = run.data.params.get("qdrl.role_assignment", "random")
        # Runs from before per-actor batches shared one batch a step; before presets, none.
        row["batch_mode"] = run.data.params.get("td3.batch_mode", "shared")
        row["preset"] = run.data.params.get("preset")
        row.update(run.data.metrics)
        rows.append(row)
    if not rows:
        raise AnalysisError(f"no runs in {what} of {uri}")
    runs = pd.DataFrame(rows)
    if statuses is not None:
        keep = set(statuses)
        kept = runs[runs["status"].isin(keep)]
        if kept.empty:
            found_statuses = ", ".join(sorted(runs["status"].unique()))
            raise AnalysisError(
                f"no {'/'.join(sorted(keep))} runs in {what} of {uri} "
                f"({len(runs)} runs there: {found_statuses})"
            )
        runs = kept
    runs = runs.copy()
    runs["seed"] = pd.to_numeric(runs["seed"], errors="coerce").astype("Int64")
    runs["setting"] = [member_setting(m) for m in runs["member"]]
    runs = runs.sort_values(["env", "variant", "seed", "start_time"], na_position="last")
    runs = runs.reset_index(drop=True)
    runs.attrs["source"] = what
    runs.attrs["tracking_uri"] = uri
    return runs


def member_setting(member: str | None) -> str:
    """What sets a sweep member apart besides its config and seed: its key (tag
    ``qdray.member``, e.g. ``qd-td3,seed=0,lr=0.001``) without the config file's name, the seed and
    the variant (``lr=0.001``); ``""`` for a run outside a sweep or a sweep over seeds only."""
    if not isinstance(member, str):
        return ""
    parts = [p for p in member.split(",") if "=" in p]
    return ",".join(p for p in parts if p.split("=", 1)[0] not in ("seed", "variant"))


def _with_setting(runs: pd.DataFrame) -> pd.DataFrame:
    if "setting" in runs:
        return runs.assign(setting=runs["setting"].fillna(""))
    return runs.assign(setting="")


def latest_per_seed(runs: pd.DataFrame) -> tuple[pd.DataFrame, list[str]]:
    """One run per (env, variant, setting, seed), the latest started; and a note when any were
    dropped."""
    runs = _with_setting(runs).sort_values("start_time")
    key = ["env", "variant", "setting", "seed"]
    kept = runs.drop_duplicates(key, keep="last")
    notes = []
    if len(kept) < len(runs):
        notes.append(
            f"{len(runs) - len(kept)} older run(s) of an (env, variant, setting, seed) already "
            "present were left out; the latest run of each counts."
        )
    return kept.sort_values(key), notes


def label(variant: str, setting: str = "") -> str:
    """The paper's name of a variant, with the sweep setting when there is one."""
    name = LABELS.get(variant, variant)
    return f"{name} ({setting})" if setting else name


def groups(runs: pd.DataFrame, required: Iterable[str] = ()) -> list[tuple[str, str]]:
    """The (variant, setting) pairs of ``runs`` in the paper's order (then other variants by
    name; settings by name, none first); each ``required`` variant is there, as ``(variant, "")``
    when it has no runs."""
    runs = _with_setting(runs)
    present = set(zip(runs["variant"], runs["setting"], strict=True))
    present = {(v, s) for v, s in present if isinstance(v, str)}
    present |= {(v, "") for v in required if not any(p[0] == v for p in present)}
    order = {v: i for i, v in enumerate(VARIANTS)}
    return sorted(present, key=lambda p: (order.get(p[0], len(order)), p[0], p[1]))


# --- metric histories and learning curves ----------------------------------------------------


@functools.lru_cache(maxsize=4096)
def _history(uri: str, run_id: str, key: str) -> tuple[np.ndarray, np.ndarray]:
    metrics = _client(uri).get_metric_history(run_id, key)
    if not metrics:
        return np.zeros(0), np.zeros(0)
    # A resumed run may log a step twice: the later value counts.
    last: dict[int, tuple[int, float]] = {}
    for m in metrics:
        if m.step not in last or m.timestamp >= last[m.step][0]:
            last[m.step] = (m.timestamp, m.value)
    steps = np.array(sorted(last), dtype=float)
    return steps, np.array([last[int(s)][1] for s in steps], dtype=float)


def metric_history(run: pd.Series | dict, key: str) -> pd.DataFrame:
    """The history of one metric of one run (a row of :func:`load_runs`): columns ``step``
    (env steps) and ``value``, sorted by step."""
    steps, values = _history(run["tracking_uri"], run["run_id"], key)
    return pd.DataFrame({"step": steps, "value": values})


def _on_grid(steps: np.ndarray, values: np.ndarray, grid: np.ndarray, how: str) -> np.ndarray:
    if how == "linear":
        return np.interp(grid, steps, values)
    if how == "previous":
        idx = np.searchsorted(steps, grid, side="right") - 1
        return values[np.clip(idx, 0, len(values) - 1)]
    raise ValueError(f"interpolation {how!r}: 'previous' or 'linear'")


def mean_curve(
    histories: Sequence[tuple[np.ndarray, np.ndarray]],
    span: str = "common",
    interpolation: str = "previous",
) -> pd.DataFrame:
    """Mean and std over seeds of curves recorded at different steps.

    The grid is the union of the seeds' recorded steps, from the latest first step to the
    earliest last step (``span="common"``, no seed extrapolated) or to the latest last step
    (``span="all"``: a seed that ended earlier keeps its last value). A seed's value at a grid
    step is its last recorded value at or before it (``interpolation="previous"``: exact at the
    recorded steps, nothing invented between them) or the linear interpolation (``"linear"``).

    Returns columns ``step``, ``mean``, ``std``, ``seeds`` (empty when no history has points).
    """
    hs = [(s, v) for s, v in histories if len(s)]
    if not hs:
        return pd.DataFrame({"step": [], "mean": [], "std": [], "seeds": []})
    lo = max(s[0] for s, _ in hs)
    hi = min(s[-1] for s, _ in hs) if span == "common" else max(s[-1] for s, _ in hs)
    if span not in ("common", "all"):
        raise ValueError(f"span {span!r}: 'common' or 'all'")
    grid = np.unique(np.concatenate([s for s, _ in hs]))
    grid = grid[(grid >= lo) & (grid <= hi)]
    values = np.stack([_on_grid(s, v, grid, interpolation) for s, v in hs])
    return pd.DataFrame(
        {
            "step": grid,
            "mean": values.mean(axis=0),
            "std": values.std(axis=0, ddof=STD_DDOF),
            "seeds": len(hs),
        }
    )


def learning_curves(
    runs: pd.DataFrame,
    metric: str,
    span: str = "common",
    interpolation: str = "previous",
) -> pd.DataFrame:
    """Mean ± std over seeds of ``metric`` against env steps, per (env, variant), each on the
    common grid of its seeds (see :func:`mean_curve`).

    Returns columns ``env``, ``variant``, ``setting`` (a sweep member's setting, see
    :func:`member_setting`), ``step``, ``mean``, ``std``, ``seeds``; a group whose runs never
    logged ``metric`` has no rows.
    """
    runs, _ = latest_per_seed(runs)
    parts = []
    for (env, variant, setting), group in runs.groupby(["env", "variant", "setting"], sort=False):
        histories = [_history(r.tracking_uri, r.run_id, metric) for r in group.itertuples()]
        curve = mean_curve(histories, span=span, interpolation=interpolation)
        if len(curve):
            parts.append(curve.assign(env=env, variant=variant, setting=setting))
    columns = ["env", "variant", "setting", "step", "mean", "std", "seeds"]
    if not parts:
        return pd.DataFrame(columns=columns)
    return pd.concat(parts, ignore_index=True)[columns]


def first_step_at(curve: pd.DataFrame, threshold: float, column: str = "mean") -> float:
    """The first step at which ``curve[column]`` is at least ``threshold``; ``inf`` when it never
    is, NaN when the curve is empty."""
    if curve.empty:
        return math.nan
    hit = curve.loc[curve[column] >= threshold, "step"]
    return float(hit.iloc[0]) if len(hit) else math.inf


# --- tables ------------------------------------------------------------------------------------


@dataclass
class Table:
    """A table: ``data`` (numbers, written as CSV), ``display`` (formatted, written as Markdown)
    and notes (written under the Markdown table)."""

    name: str
    title: str
    data: pd.DataFrame
    display: pd.DataFrame
    notes: list[str] = field(default_factory=list)

    def markdown(self) -> str:
        cols = list(self.display.columns)
        lines = [f"**{self.title}**", "", "| " + " | ".join(cols) + " |"]
        lines.append("|" + "|".join("---" for _ in cols) + "|")
        for row in self.display.itertuples(index=False):
            lines.append("| " + " | ".join(str(x) for x in row) + " |")
        if self.notes:
            lines.append("")
            lines.extend(f"- {n}" for n in self.notes)
        return "\n".join(lines) + "\n"

    def _repr_markdown_(self) -> str:
        return self.markdown()

    def write(self, directory: str | Path, stem: str | None = None) -> list[Path]:
        """Writes ``<stem>.md`` and ``<stem>.csv`` into ``directory``; returns their paths."""
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        stem = stem or self.name
        md, csv = directory / f"{stem}.md", directory / f"{stem}.csv"
        md.write_text(self.markdown())
        self.data.to_csv(csv, index=False)
        return [md, csv]


def _pm(mean: float, std: float, digits: int = 1) -> str:
    if mean is None or (isinstance(mean, float) and math.isnan(mean)):
        return DASH
    return f"{mean:.{digits}f} ± {std:.{digits}f}"


def _steps(x: float) -> str:
    """Steps as the paper writes them (6e8, 5.6e5); ∞ for never, – for unknown."""
    if x is None or math.isnan(x):
        return DASH
    if math.isinf(x):
        return "∞"
    text = f"{x:.2g}"
    if "e" not in text:
        return f"{x:,.0f}"
    mantissa, exponent = text.split("e")
    return f"{mantissa}e{int(exponent)}"


def _ratio(x: float) -> str:
    if x is None or math.isnan(x):
        return DASH
    return "∞" if math.isinf(x) else f"{x:.3g}"


def _tick(flag: bool) -> str:
    return "✓" if flag else "X"


def _env_runs(runs: pd.DataFrame, env: str) -> tuple[pd.DataFrame, list[str]]:
    notes = []
    others = sorted(set(runs["env"].dropna()) - {env})
    if others:
        notes.append(f"runs of other environments left out: {', '.join(others)}.")
    picked, dropped = latest_per_seed(runs[runs["env"] == env])
    return picked, notes + dropped


def _mean_std(values: pd.Series) -> tuple[float, float]:
    v = values.dropna().to_numpy(dtype=float)
    if not len(v):
        return math.nan, math.nan
    return float(v.mean()), float(v.std(ddof=STD_DDOF))


def _metric(runs: pd.DataFrame, key: str) -> pd.Series:
    return runs[key] if key in runs else pd.Series(np.nan, index=runs.index)


def _distinct(runs: pd.DataFrame, column: str) -> list[str]:
    """The distinct values of a column of :func:`load_runs`, sorted (none if it is missing)."""
    return sorted(runs.get(column, pd.Series(dtype=object)).dropna().unique())


def _archive_episodes(runs: pd.DataFrame) -> str:
    """Which episodes gave the runs' archives their returns, for a table's notes."""
    kinds = _distinct(runs, "archive_episode")
    return " and ".join(f"{k} episodes" for k in kinds) if kinds else "episodes of unknown kind"


def _role_assignments(runs: pd.DataFrame) -> str | None:
    """How the QD-TD3 runs dealt their roles, for a table's notes (None: no QD-TD3 run)."""
    mine = runs[runs["variant"] == "qd-td3"] if "variant" in runs else runs.iloc[:0]
    return " and ".join(_distinct(mine, "role_assignment")) or None


def table1(
    runs: pd.DataFrame, metric: str = TABLE1_METRIC, env: str = POINT_MAZE, source: str = ""
) -> Table:
    """The paper's Table 1 (POINT-MAZE ablations) with our final episode return.

    "Final episode return" is the last value of ``archive/best_return``: the highest undiscounted
    return among the archive's members at the end of the run. The paper's Figure 3a plots "the
    highest return" of the population over training and Table 1 reports where it ends; in the
    paper every episode is an actor's evaluation episode, whose return goes to the archive with
    the actor. That is qdray's default too (``rollout.archive_episode = "noisy"``): the episode
    that feeds the replay buffer, with its correlated action noise, gives the archive the actor's
    return and outcome. With ``"noiseless"`` a separate noiseless episode does, and the best
    return of the exploration episodes (``summary/best_return``) may then be no kept policy's:
    a lucky noisy episode can get past a dead end that no policy gets past. That number is shown
    as a second column ("any episode") for comparison with the
    per-seed summaries. A run without ``metric`` falls back to ``summary/best_return`` (noted).

    Args:
        runs: from :func:`load_runs`.
        metric: the recorded number used as the final episode return.
        env: the environment of the table; runs of others are left out (noted).
        source: what the runs are (for the notes); default the runs' ``attrs["source"]``.
    """
    source = source or runs.attrs.get("source", "the runs")
    picked, notes = _env_runs(runs, env)
    rows, shown = [], []
    fallback = 0
    for variant, setting in groups(picked, required=VARIANTS):
        mine = picked[(picked["variant"] == variant) & (picked["setting"] == setting)]
        values = _metric(mine, metric)
        if metric != "summary/best_return":
            backup = _metric(mine, "summary/best_return")
            fallback += int((values.isna() & backup.notna()).sum())
            values = values.fillna(backup)
        mean, std = _mean_std(values)
        any_mean, any_std = _mean_std(_metric(mine, "summary/best_return"))
        paper = PAPER_TABLE1.get(variant, (None, None, None, math.nan, math.nan))
        name = label(variant, setting)
        if mine.empty:
            notes.append(f"{name}: no runs in {source}.")
        seeds = ", ".join(str(s) for s in mine["seed"].dropna())
        rows.append(
            {
                "variant": variant,
                "setting": setting,
                "algorithm": name,
                "opt_quality": paper[0],
                "opt_diversity": paper[1],
                "pareto_selection": paper[2],
                "seeds": len(mine),
                "seed_list": seeds,
                "return_mean": mean,
                "return_std": std,
                "any_episode_return_mean": any_mean,
                "any_episode_return_std": any_std,
                "paper_return_mean": paper[3],
                "paper_return_std": paper[4],
            }
        )
        shown.append(
            {
                "Algorithm": name,
                "Opt. Quality": DASH if paper[0] is None else _tick(paper[0]),
                "Opt. Diversity": DASH if paper[1] is None else _tick(paper[1]),
                "Pareto selection": DASH if paper[2] is None else _tick(paper[2]),
                "Seeds": len(mine) if len(mine) else DASH,
                "Episode return (± std)": _pm(mean, std),
                "Any episode (± std)": _pm(any_mean, any_std),
                "Paper (± std)": _pm(paper[3], paper[4], 0),
            }
        )
    if fallback:
        notes.append(f"{fallback} run(s) without {metric}: their summary/best_return is used.")
    budget = _metric(picked, "summary/env_steps").dropna()
    if len(budget):
        low, high = budget.min(), budget.max()
        span = f"{low:,.0f}" if low == high else f"{low:,.0f} to {high:,.0f}"
        notes.append(f"Env steps a run: {span}.")
    roles = _role_assignments(picked)
    if roles:
        notes.append(f"QD-TD3's roles dealt: {roles} (qdrl.role_assignment).")
    presets = " and ".join(_distinct(picked, "preset")) or "none (runs older than presets)"
    modes = " and ".join(_distinct(picked, "batch_mode"))
    notes.append(f"Preset: {presets}; batches: {modes} (td3.batch_mode).")
    notes.insert(
        0,
        f"{ENV_LABELS.get(env, env)}, {source}. Episode return: the last {metric} (the best "
        f"undiscounted return in the final archive, {_archive_episodes(picked)}); any episode: "
        f"summary/best_return (exploration episodes included); mean ± std over seeds "
        f"(ddof={STD_DDOF}). Paper: Cideron et al. 2020, Table 1.",
    )
    return Table(
        "table1", "Table 1: POINT-MAZE ablations", pd.DataFrame(rows), pd.DataFrame(shown), notes
    )


def table2(
    runs: pd.DataFrame,
    env: str = ANT_MAZE,
    metric: str = SCORE_METRIC,
    threshold: float = THRESHOLD,
    source: str = "",
) -> Table:
    """The paper's Table 2 (ANT-MAZE): our rows, then the paper's rows quoted.

    For our runs, per variant (QD-TD3 and Q-TD3 always, the other variants when they have runs):

    - final perf.: the last ``score/best`` of each seed (minus the smallest final distance to the
      goal among the population's episodes of the last iteration), mean ± std over seeds;
    - sampled steps: ``summary/env_steps``, mean over seeds;
    - steps to -10: the first env step at which the mean over seeds of the ``score/best`` curves
      reaches ``threshold`` (the paper: "the number of steps to reach an average performance of
      -10"); the seeds' curves are put on a common grid by :func:`learning_curves` (each seed's last
      recorded value at each step, up to the shortest seed's end); ∞ when the mean never gets
      there. The number of seeds whose own curve gets there is shown too;
    - ratio to QD-TD3: steps to -10 over our QD-TD3's.

    The paper's rows (source "paper") are copied from its Table 2, their ratio is the paper's (to
    the paper's QD-TD3).
    """
    source = source or runs.attrs.get("source", "the runs")
    picked, notes = _env_runs(runs, env)
    curves = learning_curves(picked, metric) if len(picked) else pd.DataFrame()
    ours = []
    for variant, setting in groups(picked, required=("qd-td3", "q-td3")):
        mine = picked[(picked["variant"] == variant) & (picked["setting"] == setting)]
        name = label(variant, setting)
        final_mean, final_std = _mean_std(_metric(mine, metric))
        steps = _metric(mine, "summary/env_steps").fillna(_metric(mine, "env_steps"))
        sampled = float(steps.mean()) if steps.notna().any() else math.nan
        curve = (
            curves[(curves["variant"] == variant) & (curves["setting"] == setting)]
            if len(curves)
            else pd.DataFrame(columns=["step", "mean"])
        )
        to_threshold = first_step_at(curve, threshold)
        reaching = 0
        for r in mine.itertuples():
            s, v = _history(r.tracking_uri, r.run_id, metric)
            reaching += bool(len(v) and (v >= threshold).any())
        if mine.empty:
            notes.append(f"{name}: no runs in {source}.")
        elif math.isnan(final_mean):
            notes.append(f"{name}: its runs carry no {metric} metric.")
        ours.append(
            {
                "algorithm": name,
                "variant": variant,
                "setting": setting,
                "source": "qdray",
                "seeds": len(mine),
                "final_mean": final_mean,
                "final_std": final_std,
                "sampled_steps": sampled,
                "steps_to_threshold": to_threshold,
                "seeds_reaching_threshold": reaching if len(mine) else math.nan,
            }
        )
    qd_rows = [r for r in ours if r["variant"] == "qd-td3"]
    qd = qd_rows[0]["steps_to_threshold"]
    if len(qd_rows) > 1:
        notes.append(f"Ratio to QD-TD3: to {qd_rows[0]['algorithm']}.")
    for r in ours:
        r["ratio_to_qd_td3"] = _ratio_of(r["steps_to_threshold"], qd)
    quoted = [
        {
            "algorithm": name,
            "variant": variant or "",
            "setting": "",
            "source": "paper",
            "seeds": PAPER_SEEDS,
            "final_mean": mean,
            "final_std": std,
            "sampled_steps": sampled,
            "steps_to_threshold": to,
            "seeds_reaching_threshold": math.nan,
            "ratio_to_qd_td3": ratio,
        }
        for name, variant, mean, std, sampled, to, ratio in PAPER_TABLE2
    ]
    data = pd.DataFrame(ours + quoted)
    shown = pd.DataFrame(
        {
            "Algorithm": [
                r.algorithm + (" (paper)" if r.source == "paper" else "") for r in data.itertuples()
            ],
            "Source": [
                "quoted from the paper" if s == "paper" else "qdray" for s in data["source"]
            ],
            "Seeds": [int(s) if s else DASH for s in data["seeds"]],
            "Final Perf. (± std)": [
                _pm(m, s) for m, s in zip(data.final_mean, data.final_std, strict=True)
            ],
            "Sampled steps": [_steps(x) for x in data["sampled_steps"]],
            f"Steps to {threshold:g}": [_steps(x) for x in data["steps_to_threshold"]],
            f"Seeds reaching {threshold:g}": [
                DASH if math.isnan(k) else f"{int(k)}/{int(n)}"
                for k, n in zip(data.seeds_reaching_threshold, data.seeds, strict=True)
            ],
            "Ratio to QD-TD3": [_ratio(x) for x in data["ratio_to_qd_td3"]],
        }
    )
    notes.insert(
        0,
        f"{ENV_LABELS.get(env, env)}, {source}. Final perf.: the last {metric} (minus the smallest "
        f"final distance to the goal in the last iteration's population), mean ± std over seeds "
        f"(ddof={STD_DDOF}). Steps to {threshold:g}: first env step at which the mean over seeds "
        f"of the {metric} curves reaches {threshold:g}; ∞: never. "
        "Ratio: to our QD-TD3 for our rows. Rows marked 'quoted from the paper' are "
        "Cideron et al. 2020, Table 2 (the evolutionary rows are the ME-ES paper's results; "
        "their ratio is to the paper's QD-TD3).",
    )
    return Table("table2", "Table 2: ANT-MAZE", data, shown, notes)


def _ratio_of(steps: float, qd_steps: float) -> float:
    if math.isnan(steps) or math.isnan(qd_steps) or math.isinf(qd_steps) or qd_steps <= 0:
        return math.nan
    return math.inf if math.isinf(steps) else steps / qd_steps


# --- figures -----------------------------------------------------------------------------------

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
                zorder=3 if variant == "qd-td3" else 2,  # QD-TD3 on top of curves it ties with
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


def archive_table(run: pd.Series | dict) -> pd.DataFrame | None:
    """The ``archive.csv`` artifact of a run (a row of :func:`load_runs`), None when it has none."""
    client = _client(run["tracking_uri"])
    with tempfile.TemporaryDirectory() as tmp:
        try:
            local = client.download_artifacts(run["run_id"], "archive.csv", tmp)
        except Exception:
            return None
        return pd.read_csv(local)


def representative_run(runs: pd.DataFrame, metric: str) -> pd.Series:
    """The run whose ``metric`` is nearest the median over the runs (the lowest seed on ties or
    when no run has the metric): the paper shows "the most representative" seed."""
    runs = runs.sort_values("seed")
    values = _metric(runs, metric)
    if values.notna().any():
        distance = (values - values.median()).abs()
        return runs.loc[distance.idxmin()]
    return runs.iloc[0]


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


# --- running the notebooks ---------------------------------------------------------------------


@contextlib.contextmanager
def _environ(values: dict[str, str | None]):
    saved = {k: os.environ.get(k) for k in values}
    try:
        for k, v in values.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def run_notebooks(
    names: Sequence[str] | None = None,
    out: str | Path | None = None,
    experiment: str | None = None,
    sweep: str | None = None,
    tracking_uri: str | None = None,
    notebooks_dir: str | Path | None = None,
    timeout_s: int = 600,
) -> dict[str, str | None]:
    """Executes the analysis notebooks (the jupytext scripts ``analysis/<name>.py``) headless, in
    a fresh kernel each, from the repository root; each executed notebook is saved next to its
    outputs as ``<out>/<name>.ipynb``. The arguments given are passed as the notebooks' environment
    (``QDRAY_EXPERIMENT``, ``QDRAY_SWEEP``, ``MLFLOW_TRACKING_URI``, ``QDRAY_ANALYSIS_OUT``); the
    others are left as they are.

    Returns ``{name: None}`` for a notebook that ran, ``{name: error}`` for one that failed (the
    others still run).
    """
    import jupytext
    import nbformat
    from nbclient import NotebookClient
    from nbclient.exceptions import CellExecutionError

    directory = Path(notebooks_dir or REPO / "analysis")
    overrides: dict[str, str | None] = {}
    if experiment is not None:
        overrides["QDRAY_EXPERIMENT"] = experiment
        overrides["QDRAY_SWEEP"] = sweep  # an experiment asked for: no sweep from the environment
    elif sweep is not None:
        overrides["QDRAY_SWEEP"] = sweep
    if tracking_uri is not None:
        overrides["MLFLOW_TRACKING_URI"] = tracking_uri
    if out is not None:
        overrides["QDRAY_ANALYSIS_OUT"] = str(Path(out).resolve())
    overrides.setdefault("MPLBACKEND", "Agg")
    results: dict[str, str | None] = {}
    with _environ(overrides):
        target = output_dir()
        for name in names or NOTEBOOKS:
            nb = jupytext.read(directory / f"{name}.py")
            client = NotebookClient(
                nb,
                timeout=timeout_s,
                kernel_name="python3",
                resources={"metadata": {"path": str(REPO)}},
            )
            try:
                client.execute()
                results[name] = None
            except CellExecutionError as err:
                results[name] = _short_error(err)
            except Exception as err:  # the kernel could not start, a timeout
                results[name] = f"{type(err).__name__}: {err}"
            nbformat.write(nb, target / f"{name}.ipynb")
    return results


def _short_error(err: Exception) -> str:
    """The last line of a cell's traceback (the exception), without terminal colours."""
    text = re.sub(r"\x1b\[[0-9;]*m", "", str(err))
    lines = [line for line in text.splitlines() if line.strip()]
    return lines[-1] if lines else type(err).__name__


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m qdray.analysis", description=__doc__.split("\n")[0]
    )
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run-notebooks", help="execute the analysis notebooks headless")
    run.add_argument("names", nargs="*", help=f"notebooks (default all: {', '.join(NOTEBOOKS)})")
    run.add_argument("--experiment", help="experiment name(s), comma-separated (QDRAY_EXPERIMENT)")
    run.add_argument("--sweep", help="a sweep id (QDRAY_SWEEP)")
    run.add_argument("--tracking-uri", help="MLflow store (MLFLOW_TRACKING_URI)")
    run.add_argument("--out", help="output folder (QDRAY_ANALYSIS_OUT; default analysis/output)")
    run.add_argument("--timeout", type=int, default=600, help="seconds per cell")
    args = parser.parse_args(argv)
    results = run_notebooks(
        args.names or None,
        out=args.out,
        experiment=args.experiment,
        sweep=args.sweep,
        tracking_uri=args.tracking_uri,
        timeout_s=args.timeout,
    )
    where = args.out or os.environ.get("QDRAY_ANALYSIS_OUT") or REPO / "analysis" / "output"
    for name, error in results.items():
        print(f"{name}: {'ok' if error is None else 'FAILED: ' + error}", file=sys.stderr)
    print(f"outputs in {where}", file=sys.stderr)
    return 0 if all(e is None for e in results.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
