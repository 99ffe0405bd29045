"""The paper's tables from qdray's runs: Table 1 (POINT-MAZE ablations) and Table 2
(ANT-MAZE), each beside the paper's numbers."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from qdray.analysis.curves import _on_grid, first_step_at, learning_curves
from qdray.analysis.runs import (
    ANT_MAZE,
    DASH,
    ENV_LABELS,
    POINT_MAZE,
    SCORE_METRIC,
    STD_DDOF,
    TABLE1_METRIC,
    THRESHOLD,
    VARIANTS,
    AnalysisError,
    _history,
    _metric,
    groups,
    label,
    latest_per_seed,
    metric_history,
    short_steps,
    with_budget_labels,
)
from qdray.config import Q_TD3, QD_TD3
from qdray.envs import ENVS
from qdray.paper import PAPER_SEEDS, PAPER_TABLE1, PAPER_TABLE2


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
    return "∞" if math.isinf(x) else short_steps(x)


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


def _distinct(runs: pd.DataFrame, column: str) -> list[str]:
    """The distinct values of a column of :func:`load_runs`, sorted (none if it is missing)."""
    return sorted(runs.get(column, pd.Series(dtype=object)).dropna().unique())


def _archive_episodes(runs: pd.DataFrame) -> str:
    """Which episodes gave the runs' archives their returns, for a table's notes."""
    kinds = _distinct(runs, "archive_episode")
    return " and ".join(f"{k} episodes" for k in kinds) if kinds else "episodes of unknown kind"


def _role_assignments(runs: pd.DataFrame) -> str | None:
    """How the QD-TD3 runs dealt their roles, for a table's notes (None: no QD-TD3 run)."""
    mine = runs[runs["variant"] == QD_TD3] if "variant" in runs else runs.iloc[:0]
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
      goal among the population's episodes of the last iteration), mean ± std over seeds (rows
      of summaries carry it where :func:`~qdray.analysis.runs.with_store` attached a store);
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
    for variant, setting in groups(picked, required=(QD_TD3, Q_TD3)):
        mine = picked[(picked["variant"] == variant) & (picked["setting"] == setting)]
        name = label(variant, setting)
        finals = _metric(mine, metric)
        final_mean, final_std = _mean_std(finals)
        if 0 < finals.notna().sum() < len(finals):
            notes.append(
                f"{name}: final perf. over {finals.notna().sum()} of its {len(finals)} seeds "
                f"(the others carry no {metric})."
            )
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
            s, v = _history(r.tracking_uri, r.run_id, metric, getattr(r, "curves_file", None))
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
    qd_rows = [r for r in ours if r["variant"] == QD_TD3]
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


#: A ratio of means gets a bootstrap interval where both sides have at least this many seeds
#: at the goal in the set: with fewer, resampling two or three numbers says little.
INTERVAL_MIN_SEEDS = 3
#: The interval's level, resamples and generator seed (fixed, so a table is the same each time).
INTERVAL_LEVEL = 0.95
INTERVAL_RESAMPLES = 10_000
INTERVAL_SEED = 0


def bootstrap_ratio_interval(
    mine: list[float],
    reference: list[float],
    level: float = INTERVAL_LEVEL,
    resamples: int = INTERVAL_RESAMPLES,
    seed: int = INTERVAL_SEED,
) -> tuple[float, float]:
    """The percentile bootstrap interval of ``mean(mine) / mean(reference)``: each side's seeds
    resampled with replacement on their own (the two sides' seeds are unpaired: seed k of one
    algorithm shares nothing with seed k of another), the ratio of the two means each time, and
    the ``(1 - level) / 2`` and ``(1 + level) / 2`` quantiles of those ratios."""
    a, b = np.asarray(mine, dtype=float), np.asarray(reference, dtype=float)
    if a.size == 0 or b.size == 0 or np.isnan(a).any() or np.isnan(b).any():
        return math.nan, math.nan
    rng = np.random.default_rng(seed)
    ma = a[rng.integers(0, a.size, size=(resamples, a.size))].mean(axis=1)
    mb = b[rng.integers(0, b.size, size=(resamples, b.size))].mean(axis=1)
    ratios = ma / mb
    lo, hi = np.quantile(ratios, [(1 - level) / 2, (1 + level) / 2])
    return float(lo), float(hi)


#: The tuning seeds and the confirmation seeds of a preset chosen by measurement: the choice is
#: made on the first, reported on the second (seeds nothing was tuned on).
TUNING_SEEDS = (0, 1, 2)
CONFIRMATION_SEEDS = (100, 101, 102)
#: Runs shorter than this are quick runs, which check the path: their numbers mean nothing.
QUICK_BELOW_ENV_STEPS = 1_000_000


def _cells_of(values: list[float], digits: int = 1) -> str:
    """``mean ± std (v1, v2, v3)`` of one seed set; – for none."""
    v = [x for x in values if x is not None and not math.isnan(x)]
    if not v:
        return DASH
    each = ", ".join(f"{x:.{digits}f}" for x in values)
    mean, std = _mean_std(pd.Series(v))
    return f"{_pm(mean, std, digits)} ({each})" if len(values) > 1 else f"{v[0]:.{digits}f}"


def _reached_cell(steps: list[float]) -> str:
    """``2/3: 1.2e6, 3.4e6, never``: how many seeds reached a mark, and at which env step."""
    if not steps:
        return DASH
    hit = sum(not math.isnan(s) for s in steps)
    each = ", ".join("never" if math.isnan(s) else _steps(s) for s in steps)
    return f"{hit}/{len(steps)}: {each}"


def table2_seed_sets(
    runs: pd.DataFrame,
    env: str = ANT_MAZE,
    sets: dict[str, tuple[int, ...]] | None = None,
) -> Table:
    """qdray's ANT-MAZE rows per seed set. For each variant and setting (its preset and budget,
    and ``untrained`` for the floor's runs of no gradient step: :func:`with_budget_labels`), the
    best final distance to the goal (``summary/best_score``, the paper's measure as a negative
    number), the env step at which it first reached each of the environment's score marks
    (-30, -20, -10: ``summary/steps_to_score_<mark>``), the archive's coverage
    (``summary/archive_coverage``) and the wall time (``summary/wall_s``), one column per seed
    set (default :data:`TUNING_SEEDS` and :data:`CONFIRMATION_SEEDS`), and the paper's number
    where it has one. Runs of other seeds are left out with a note; runs shorter than
    :data:`QUICK_BELOW_ENV_STEPS` env steps are flagged as quick runs."""
    sets = sets or {"tuning": TUNING_SEEDS, "confirmation": CONFIRMATION_SEEDS}
    picked, notes = _env_runs(with_budget_labels(runs), env)
    wanted = {s for seeds in sets.values() for s in seeds}
    others = sorted({int(s) for s in picked["seed"].dropna()} - wanted)
    if others:
        notes.append(f"runs of seeds outside the sets left out: {', '.join(map(str, others))}.")
    picked = picked[picked["seed"].isin(wanted)]
    columns = {name: f"{name} seeds {', '.join(map(str, seeds))}" for name, seeds in sets.items()}
    paper = {v: (m, sd) for _, v, m, sd, *_ in PAPER_TABLE2 if v}
    rows, data = [], []
    for variant, setting in groups(picked) if len(picked) else []:
        mine = picked[(picked["variant"] == variant) & (picked["setting"] == setting)]
        name = label(variant, setting)
        per_set = {
            k: mine[mine["seed"].isin(seeds)].sort_values("seed") for k, seeds in sets.items()
        }

        def values(key, per_set=per_set):
            return {k: [float(x) for x in _metric(r, key)] for k, r in per_set.items()}

        measures = [("best final distance", values("summary/best_score"), _cells_of)]
        for mark in ENVS[env].score_marks:
            steps = values(f"summary/steps_to_score_{mark:g}")
            measures.append((f"first reached {mark:g}", steps, _reached_cell))
        measures.append(("archive coverage", values("summary/archive_coverage"), _cells_with(2)))
        wall = {k: [x / 60 for x in v] for k, v in values("summary/wall_s").items()}
        measures.append(("wall time, min", wall, _cells_with(0)))
        untrained = setting.startswith("untrained")
        for measure, by_set, cell in measures:
            shown = {"Algorithm": name, "Measure": measure}
            for k, col in columns.items():
                shown[col] = cell(by_set[k]) if by_set[k] else DASH
            quoted = paper.get(variant) if measure == "best final distance" else None
            shown["Paper"] = _pm(*quoted, digits=0) if quoted and not untrained else DASH
            rows.append(shown)
            for k in sets:
                for seed, value in zip(per_set[k]["seed"], by_set[k], strict=True):
                    data.append(
                        {
                            "algorithm": name,
                            "variant": variant,
                            "setting": setting,
                            "measure": measure,
                            "seed_set": k,
                            "seed": int(seed),
                            "value": value,
                        }
                    )
    steps = _metric(picked, "summary/env_steps")
    quick = int((steps.fillna(0) < QUICK_BELOW_ENV_STEPS).sum())
    if quick:
        notes.append(
            f"{quick} of these runs are quick runs (under {QUICK_BELOW_ENV_STEPS:,} env steps): "
            "they check the path, and their numbers mean nothing."
        )
    if not rows:
        notes.append(f"no runs of {ENV_LABELS.get(env, env)} with seeds in the sets.")
    notes.insert(
        0,
        "Best final distance: minus the smallest distance to the goal at the end of an archive "
        "episode of the population, the best over the run (the paper's measure), mean ± std "
        f"over the set (ddof={STD_DDOF}) and each seed's value. First reached: how many seeds' "
        "best score reached the mark, and at which env step. Archive coverage: the share of a "
        "10 × 10 grid over the arena that holds an archive outcome. Paper: Table 2 (5 seeds; "
        "6e8 env steps for QD-TD3, 3e8 for Q-TD3).",
    )
    title = f"Table 2 per seed set: {ENV_LABELS.get(env, env)}"
    return _measures_table("table2_seed_sets", title, rows, data, notes)


def _measures_table(
    name: str, title: str, rows: list[dict], data: list[dict], notes: list[str]
) -> Table:
    """A table of (Algorithm, Measure) rows; those two columns alone when no run made a row."""
    shown = pd.DataFrame(rows) if rows else pd.DataFrame(columns=["Algorithm", "Measure"])
    return Table(name, title, pd.DataFrame(data), shown, notes)


#: Where an ANT-MAZE episode has not left the start: untrained policies end 59.5 to 59.6 from
#: the goal (the floor's runs), in the start's cell of the coverage grid.
ANT_START_SCORE = -59.0


def _seed_set(seed: int, sets: dict[str, tuple[int, ...]]) -> str:
    return next((name for name, seeds in sets.items() if seed in seeds), "other")


def table2_per_seed(
    runs: pd.DataFrame,
    env: str = ANT_MAZE,
    sets: dict[str, tuple[int, ...]] | None = None,
    start_score: float = ANT_START_SCORE,
) -> Table:
    """qdray's ANT-MAZE runs one seed a column, with what :func:`table2_seed_sets` sums up and
    what only a run's metric histories hold: for each variant and setting (the floor's untrained
    runs left out), each seed's best final distance and the env step of the iteration that
    scored it, the env steps at which it first reached -30, -20 and -10, how many iterations'
    best (``score/best``) passed -30 and what share stayed below ``start_score`` (an ant that
    never left the start, :data:`ANT_START_SCORE`), the archive's coverage at the end and at each
    quarter of the run (``archive/coverage``), the archive's size, and the median over
    iterations of the share of the archive episodes' torques at their bound
    (``policy/at_bound``). Cells that need a history read "–" for runs without a store (rows of
    :func:`load_summaries`; :func:`with_store` attaches one)."""
    sets = sets or {"tuning": TUNING_SEEDS, "confirmation": CONFIRMATION_SEEDS}
    picked, notes = _env_runs(with_budget_labels(runs), env)
    untrained = picked["setting"].str.startswith("untrained")
    if untrained.any():
        notes.append("the floor's untrained runs are left out (Table 2 per seed set has them).")
    picked = picked[~untrained]
    seeds = sorted({int(s) for s in picked["seed"].dropna()})
    columns = {s: f"seed {s} ({_seed_set(s, sets)})" for s in seeds}
    marks = ENVS[env].score_marks
    rows, data = [], []
    for variant, setting in groups(picked) if len(picked) else []:
        mine = picked[(picked["variant"] == variant) & (picked["setting"] == setting)]
        name = label(variant, setting)
        cells: dict[str, dict[int, str]] = {}
        for _, run in mine.iterrows():
            seed = int(run["seed"])
            best_curve = metric_history(run, SCORE_METRIC)
            coverage = metric_history(run, "archive/coverage")
            at_bound = metric_history(run, "policy/at_bound")["value"].to_numpy()
            # a history to read: the run's store, or the curves file beside its summary
            stored = isinstance(run["tracking_uri"], str) or isinstance(run.get("curves_file"), str)
            best = float(run.get("summary/best_score", math.nan))
            if math.isnan(best) and len(best_curve):
                best = float(best_curve["value"].max())
            values: dict[str, tuple[float, str]] = {}
            cell = DASH if math.isnan(best) else f"{best:.2f}"
            if len(best_curve) and not math.isnan(best):
                at = best_curve[best_curve["value"] >= best - 1e-6]["step"]
                cell += f", at {_steps(float(at.iloc[0]))}" if len(at) else ""
            values["best final distance (the run's best, one episode)"] = (best, cell)
            reached = [float(run.get(f"summary/steps_to_score_{m:g}", math.nan)) for m in marks]
            values[f"first reached {' / '.join(f'{m:g}' for m in marks)}"] = (
                reached[0],
                " / ".join("never" if math.isnan(x) else _steps(x) for x in reached),
            )
            n = len(best_curve)
            past = int((best_curve["value"] > marks[0]).sum()) if n else 0
            values[f"iterations whose best passed {marks[0]:g}"] = (
                past if n else math.nan,
                f"{past} of {n}" if n else DASH,
            )
            below = float((best_curve["value"] < start_score).mean()) if n else math.nan
            values[f"iterations whose best is below {start_score:g} (at the start)"] = (
                below,
                DASH if math.isnan(below) else f"{100 * below:.0f}%",
            )
            final = float(run.get("summary/archive_coverage", math.nan))
            budget = float(run.get("summary/env_steps", math.nan))
            cell = DASH if math.isnan(final) else f"{final:.2f}"
            if len(coverage) and not math.isnan(budget):
                first = coverage["step"].iloc[0]
                quarters = np.array([budget * k / 4 for k in (1, 2, 3) if budget * k / 4 >= first])
                at = _on_grid(
                    coverage["step"].to_numpy(), coverage["value"].to_numpy(), quarters, "previous"
                )
                shown = [f"{v:.2f} at {_steps(q)}" for q, v in zip(quarters, at, strict=True)]
                cell += f" ({', '.join(shown)})" if shown else ""
            values["archive coverage (10 × 10 grid), and at each quarter"] = (final, cell)
            size = float(run.get("summary/archive_size", math.nan))
            values["archive size"] = (size, DASH if math.isnan(size) else f"{size:.0f}")
            bound = float(np.median(at_bound)) if len(at_bound) else math.nan
            values["archive episodes' torques at the bound, median over iterations"] = (
                bound,
                f"{100 * bound:.0f}%" if len(at_bound) else "not logged" if stored else DASH,
            )
            wall = float(run.get("summary/wall_s", math.nan)) / 60
            values["wall time, min"] = (wall, DASH if math.isnan(wall) else f"{wall:.0f}")
            for measure, (value, shown_cell) in values.items():
                cells.setdefault(measure, {})[seed] = shown_cell
                data.append(
                    {
                        "algorithm": name,
                        "variant": variant,
                        "setting": setting,
                        "measure": measure,
                        "seed_set": _seed_set(seed, sets),
                        "seed": seed,
                        "value": value,
                    }
                )
        for measure, by_seed in cells.items():
            rows.append(
                {
                    "Algorithm": name,
                    "Measure": measure,
                    **{col: by_seed.get(s, DASH) for s, col in columns.items()},
                }
            )
    no_store = int(
        sum(
            not isinstance(r.get("tracking_uri"), str) and not isinstance(r.get("curves_file"), str)
            for _, r in picked.iterrows()
        )
    )
    if no_store:
        notes.append(
            f"{no_store} of these runs {'has' if no_store == 1 else 'have'} no metric history (a "
            "summary alone, no store, no curves file): the cells that need one read –."
        )
    if not rows:
        notes.append(f"no trained runs of {ENV_LABELS.get(env, env)}.")
    notes.insert(
        0,
        "Best final distance: minus the smallest distance to the goal at the end of an archive "
        f"episode, the run's best (one episode) and the env step of its iteration. Iterations: "
        f"an iteration's best is its `{SCORE_METRIC}`, and the count includes the initial "
        "population's evaluation (iteration 0, one more than the summary's `iterations`); below "
        f"{start_score:g}, the ant ended in the start's cell. Coverage: the share of a 10 × 10 "
        "grid over the arena that holds an archive outcome, at the end and at a quarter, half "
        "and three quarters of the run's env steps.",
    )
    title = f"Table 2 seed by seed: {ENV_LABELS.get(env, env)}"
    return _measures_table("table2_per_seed", title, rows, data, notes)


def _cells_with(digits: int):
    return lambda values: _cells_of(values, digits)


def _bound_mark(mine_done: bool, qd_done: bool) -> str:
    """How a ratio of steps to the goal is bounded when a side counted its budget instead:
    "" measured, "≥ " a lower bound, "≤ " an upper bound, "? " both bounded (no order)."""
    if mine_done and qd_done:
        return ""
    return "≥ " if qd_done else "≤ " if mine_done else "? "


def table2_point_maze(
    runs: pd.DataFrame,
    sets: dict[str, tuple[int, ...]] | None = None,
    reference: str | None = None,
) -> Table:
    """Table 2's comparison on POINT-MAZE: QD-TD3 against the ES family, per seed set.

    For each variant and setting (preset and budget, :func:`with_budget_labels`), one column per
    seed set (default :data:`TUNING_SEEDS` and :data:`CONFIRMATION_SEEDS`):

    - final performance: the best final distance to the goal (``summary/best_score``, minus the
      distance from the end of the best episode to the goal's centre; the goal square's edge is
      0.1 from it), mean ± std and each seed's;
    - sampled steps: ``summary/env_steps``, mean over the set: every env step (an ES run's
      perturbations' and its mean's evaluations');
    - sampled steps, perturbations: an ES run's perturbations' alone
      (``summary/perturbation_env_steps``), the ME-ES code's count of sampled steps, which
      Table 2's ES rows give; – for QD-TD3, which has one count, and for an ES run from
      before qdray counted them apart;
    - steps to the goal: how many seeds had a policy end an episode in the goal, and the env step
      at which each first did (``summary/goal_reached_at``: for QD-TD3 an archive episode, for
      the ES family any evaluated policy, a perturbation or the mean); and the same at an ES
      run's perturbations' count (``summary/goal_reached_at_in_perturbation_steps``);
    - archive coverage: the share of a 10 x 10 grid over the arena that the final archive's
      outcomes reach (``summary/archive_coverage``; ME-ES's grid elites, the other ES variants'
      evaluated means);
    - ratio to QD-TD3: the mean over the set of the steps to the goal, over QD-TD3's. A seed
      that never reached the goal counts its whole budget, so the ratio is a lower bound, written
      ``≥``, when one of the variant's seeds did not get there, and an upper bound (``≤``) when
      one of QD-TD3's did not. Given on both counts: ``ratio to QD-TD3`` on every env step,
      ``ratio to QD-TD3, perturbation steps`` on an ES run's perturbations' (the ME-ES code's
      count), each over QD-TD3's env steps. Each has a 95% bootstrap interval
      (:func:`bootstrap_ratio_interval`, each side's seeds resampled on their own) where both
      sides have at least :data:`INTERVAL_MIN_SEEDS` seeds at the goal in the set, – elsewhere.
      There is no seed-by-seed ratio: QD-TD3's seed k and an ES's seed k share nothing, so only
      the sets' means are compared.

    The ratios are to one QD-TD3 setting: ``reference`` (a ``setting`` label, such as
    ``"preset qdray, 2e5 steps"``); by default the first of qdray's own ``qdray`` preset, or
    the first QD-TD3 setting when no run has that preset. Other QD-TD3 settings (the paper's
    preset) are rows of their own, their ratios to it too.

    Raises:
        AnalysisError: ``reference`` names no QD-TD3 setting of ``runs``.
    """
    from qdray.config import ES_VARIANTS

    sets = sets or {"tuning": TUNING_SEEDS, "confirmation": CONFIRMATION_SEEDS}
    picked, notes = _env_runs(with_budget_labels(runs), POINT_MAZE)
    wanted = {s for seeds in sets.values() for s in seeds}
    picked = picked[picked["variant"].isin((QD_TD3, *ES_VARIANTS))]
    others = sorted({int(s) for s in picked["seed"].dropna()} - wanted)
    if others:
        notes.append(f"runs of seeds outside the sets left out: {', '.join(map(str, others))}.")
    picked = picked[picked["seed"].isin(wanted)]
    columns = {name: f"{name} seeds {', '.join(map(str, seeds))}" for name, seeds in sets.items()}

    def per_set(mine: pd.DataFrame) -> dict[str, pd.DataFrame]:
        return {k: mine[mine["seed"].isin(seeds)].sort_values("seed") for k, seeds in sets.items()}

    def goal_steps(r: pd.DataFrame, perturbations: bool = False) -> tuple[list[float], list[float]]:
        """Each seed's env step at the goal (NaN: never) and its env steps; with
        ``perturbations``, an ES run's at its perturbations' count (both NaN where the run did
        not count them apart); QD-TD3's are its env steps either way."""
        if perturbations and len(r) and r["variant"].iloc[0] in ES_VARIANTS:
            budget = [float(x) for x in _metric(r, "summary/perturbation_env_steps")]
            at = _metric(r, "summary/goal_reached_at_in_perturbation_steps")
            reached = [
                math.nan if math.isnan(b) else float(x) for x, b in zip(at, budget, strict=True)
            ]
            return reached, budget
        reached = [float(x) for x in _metric(r, "summary/goal_reached_at")]
        budget = [float(x) for x in _metric(r, "summary/env_steps")]
        return reached, budget

    def to_goal_values(r: pd.DataFrame, perturbations: bool = False) -> tuple[list[float], int]:
        """Each seed's steps to the goal (its budget where it never got there) and how many
        got there; the values are NaN where a seed's count is not known."""
        reached, budget = goal_steps(r, perturbations)
        vals = [b if math.isnan(x) else x for x, b in zip(reached, budget, strict=True)]
        return vals, sum(not math.isnan(x) for x in reached)

    def mean_to_goal(r: pd.DataFrame, perturbations: bool = False) -> tuple[float, bool]:
        """The mean over seeds of the steps to the goal (the budget for a seed that never got
        there), and whether every seed got there; NaN where a seed's count is not known."""
        vals, at_goal = to_goal_values(r, perturbations)
        if not vals or any(math.isnan(v) for v in vals):
            return math.nan, False
        return sum(vals) / len(vals), at_goal == len(vals)

    def interval_cell(mine: tuple[list[float], int], ref: tuple[list[float], int]) -> str:
        if min(mine[1], ref[1]) < INTERVAL_MIN_SEEDS:
            return DASH
        lo, hi = bootstrap_ratio_interval(mine[0], ref[0])
        return DASH if math.isnan(lo) else f"{_ratio(lo)} to {_ratio(hi)}"

    group_list = groups(picked, required=(QD_TD3,)) if len(picked) else []
    qd_settings = [g for g in group_list if g[0] == QD_TD3]
    if reference is not None:
        qd = next((g for g in qd_settings if g[1] == reference), None)
        if qd is None:
            raise AnalysisError(
                f"table2_point_maze: no QD-TD3 runs with setting {reference!r} (there are: "
                f"{', '.join(repr(g[1]) for g in qd_settings) or 'none'})"
            )
    else:
        # "preset qdray" as a whole part of the label (not "preset qdray-ant", "qdray-fast").
        preset = [g for g in qd_settings if "preset qdray," in f"{g[1]},"]
        qd = (preset or qd_settings or [None])[0]
    qd_mean, qd_values = {}, {}
    if qd is not None:
        mine = picked[(picked["variant"] == qd[0]) & (picked["setting"] == qd[1])]
        # QD-TD3 has one count of env steps: both ratios are over it.
        qd_mean = {k: mean_to_goal(r) for k, r in per_set(mine).items()}
        qd_values = {k: to_goal_values(r) for k, r in per_set(mine).items()}

    rows, data = [], []
    for variant, setting in group_list:
        mine = picked[(picked["variant"] == variant) & (picked["setting"] == setting)]
        name = label(variant, setting)
        by_set = per_set(mine)
        measures: dict[str, dict[str, str]] = {m: {} for m in MEASURES_POINT_MAZE_TABLE2}
        for k, r in by_set.items():
            col = columns[k]
            if r.empty:
                for m in measures:
                    measures[m][col] = DASH
                continue
            scores = [float(x) for x in _metric(r, "summary/best_score")]
            measures["final performance"][col] = _cells_of(scores, 3)
            measures["sampled steps"][col] = _steps(float(_metric(r, "summary/env_steps").mean()))
            is_es = variant in ES_VARIANTS
            counted, counted_budget = goal_steps(r, perturbations=True)
            measures["sampled steps, perturbations"][col] = (
                _steps(sum(counted_budget) / len(counted_budget)) if is_es else DASH
            )
            reached, _ = goal_steps(r)
            measures["steps to the goal"][col] = _reached_cell(reached)
            measures["steps to the goal, perturbations"][col] = (
                DASH
                if not is_es or any(math.isnan(b) for b in counted_budget)
                else _reached_cell(counted)
            )
            cover = [float(x) for x in _metric(r, "summary/archive_coverage")]
            measures["archive coverage"][col] = _cells_of(cover, 2)
            mean, complete = mean_to_goal(r)
            qd_steps, qd_complete = qd_mean.get(k, (math.nan, False))
            ratio = _ratio_of(mean, qd_steps)
            # QD-TD3's own row: 1 by definition.
            bound = "" if (variant, setting) == qd else _bound_mark(complete, qd_complete)
            measures["ratio to QD-TD3"][col] = (
                DASH if math.isnan(ratio) else f"{bound}{_ratio(ratio)}".strip()
            )
            mean_p, complete_p = mean_to_goal(r, perturbations=True)
            ratio_p = _ratio_of(mean_p, qd_steps)
            bound_p = "" if (variant, setting) == qd else _bound_mark(complete_p, qd_complete)
            measures["ratio to QD-TD3, perturbation steps"][col] = (
                DASH if math.isnan(ratio_p) else f"{bound_p}{_ratio(ratio_p)}".strip()
            )
            own = (variant, setting) == qd
            ref = qd_values.get(k, ([], 0))
            measures["ratio to QD-TD3, 95% interval"][col] = (
                DASH if own else interval_cell(to_goal_values(r), ref)
            )
            measures["ratio to QD-TD3, perturbation steps, 95% interval"][col] = (
                DASH if own else interval_cell(to_goal_values(r, perturbations=True), ref)
            )
            for seed, score, at in zip(r["seed"], scores, reached, strict=True):
                data.append(
                    {
                        "algorithm": name,
                        "variant": variant,
                        "setting": setting,
                        "seed_set": k,
                        "seed": int(seed),
                        "best_score": score,
                        "goal_reached_at": at,
                        "mean_steps_to_goal": mean,
                        "ratio_to_qd_td3": ratio,
                        "mean_perturbation_steps_to_goal": mean_p,
                        "ratio_to_qd_td3_perturbation_steps": ratio_p,
                    }
                )
        for measure, cells in measures.items():
            rows.append({"Algorithm": name, "Measure": measure, **cells})
    if qd is not None:
        notes.append(f"Ratio to QD-TD3: to {label(*qd)}.")
    steps = _metric(picked, "summary/env_steps") if len(picked) else pd.Series(dtype=float)
    notes.insert(
        0,
        "POINT-MAZE. Final performance: minus the distance from the end of the run's best "
        "episode to the goal's centre (the goal square's edge is 0.1 away), mean ± std over the "
        f"set (ddof={STD_DDOF}) and each seed's. Steps to the goal: seeds whose run had a policy "
        "end an episode in the goal, and the env step of the first. Ratio: mean steps to the goal "
        "over QD-TD3's, a seed that never got there counting its whole budget (≥: a lower bound, "
        "≤: an upper bound, ?: both bounded); its 95% interval: a percentile bootstrap, each "
        f"side's seeds resampled on their own, where both have {INTERVAL_MIN_SEEDS} or more seeds "
        "at the goal in the set. An ES run's env steps are its "
        "perturbations' and its mean's evaluations'; the rows marked perturbations count the "
        "first alone, the ME-ES code's count of sampled steps (– for a run from before qdray "
        "counted them apart); QD-TD3 has one count.",
    )
    if not rows:
        notes.append("no POINT-MAZE runs of QD-TD3 or the ES family with seeds in the sets.")
    quick = int((steps.fillna(0) < 100_000).sum())
    if quick:
        notes.append(
            f"{quick} of these runs are quick runs (under 100,000 env steps): they check the "
            "path, and their numbers mean nothing."
        )
    shown = pd.DataFrame(rows) if rows else pd.DataFrame(columns=["Algorithm", "Measure"])
    return Table(
        "table2_point_maze",
        "Table 2 on POINT-MAZE: QD-TD3 against the ES family",
        pd.DataFrame(data),
        shown,
        notes,
    )


def table2_point_maze_ratios(
    runs: pd.DataFrame, sets: dict[str, tuple[int, ...]] | None = None
) -> Table:
    """The ratios of :func:`table2_point_maze` to each QD-TD3 setting in turn: a table of
    ``reference`` (the QD-TD3 row the ratios are to), ``Algorithm``, ``Measure`` (the two ratio
    measures) and one column per seed set, with every other row of the table under each
    reference. With the paper's preset and qdray's in one table, the first table's ratios are to
    qdray's; this one gives the paper's too. Empty when the runs hold no QD-TD3 setting."""
    labelled = with_budget_labels(runs)
    # The QD-TD3 settings with a run in the table (its env, seed sets, latest run per seed).
    shown_runs = table2_point_maze(labelled, sets).data
    qd = shown_runs[shown_runs["variant"] == QD_TD3] if len(shown_runs) else shown_runs
    measures = (
        "ratio to QD-TD3",
        "ratio to QD-TD3, 95% interval",
        "ratio to QD-TD3, perturbation steps",
        "ratio to QD-TD3, perturbation steps, 95% interval",
    )
    parts, data, notes = [], [], []
    for setting in sorted(set(qd.get("setting", ()))):
        table = table2_point_maze(labelled, sets, reference=setting)
        name = label(QD_TD3, setting)
        shown = table.display
        shown = shown[shown["Measure"].isin(measures) & (shown["Algorithm"] != name)]
        parts.append(shown.assign(reference=name))
        data.append(table.data.assign(reference=name))
        notes = notes or [n for n in table.notes if not n.startswith("Ratio to QD-TD3: to ")]
    if parts:
        shown = pd.concat(parts, ignore_index=True)
        shown = shown[["reference", *[c for c in shown.columns if c != "reference"]]]
    else:
        shown = pd.DataFrame(columns=["reference", "Algorithm", "Measure"])
    return Table(
        "table2_point_maze_ratios",
        "Table 2 on POINT-MAZE: the ratios to each QD-TD3 setting",
        pd.concat(data, ignore_index=True) if data else pd.DataFrame(),
        shown,
        notes,
    )


MEASURES_POINT_MAZE_TABLE2 = (
    "final performance",
    "sampled steps",
    "sampled steps, perturbations",
    "steps to the goal",
    "steps to the goal, perturbations",
    "ratio to QD-TD3",
    "ratio to QD-TD3, 95% interval",
    "ratio to QD-TD3, perturbation steps",
    "ratio to QD-TD3, perturbation steps, 95% interval",
    "archive coverage",
)
