"""The paper's tables and figures from qdray's MLflow runs; the library of the notebooks in
``analysis/``.

Runs are read from an MLflow store (:func:`load_runs`): the runs of one or more experiments, or
the member runs of one sweep, as a pandas DataFrame, one row a run, with its tags (``variant``,
``env``, ``seed``, ...) and the last value of each of its metrics (``summary/best_return``,
``archive/best_return``, ``score/best``, ...). Curves are read from the metric histories
(:func:`metric_history`, :func:`learning_curves`). Or runs are read from the summary files that
``qdray run --summary`` writes (:func:`load_summaries`, ``load_runs(summaries=...)``), where no
store travelled with them: the tables, without curves.

- :func:`table1`: POINT-MAZE ablations (the paper's Table 1), our episode returns next to the
  paper's.
- :func:`table2`: ANT-MAZE (the paper's Table 2): final score, sampled steps, steps to -10 and the
  ratio to QD-TD3 of our runs, with the paper's rows quoted.
- :func:`table2_point_maze`: Table 2's comparison on POINT-MAZE, QD-TD3 against the ES family,
  one column per seed set; :func:`table2_point_maze_ratios`, its ratios to each QD-TD3 setting
  (:func:`bootstrap_ratio_interval`, their 95% intervals);
- :func:`table2_seed_sets`: qdray's ANT-MAZE rows on one machine, one column per seed set
  (tuning, confirmation): best final distance, env steps to -30/-20/-10, archive coverage, wall
  time; :func:`with_budget_labels` tells runs of other presets or budgets apart.
- :func:`table2_per_seed`: the same runs one seed a column, with what only their metric
  histories hold (iterations past -30, coverage over the run, torques at their bound);
  :func:`with_store` gives rows of summaries the store that holds their runs.
- :func:`figure3`: learning curves, one panel per maze (the paper's Figure 3).
- :func:`figure5`: coverage maps of each variant from the runs' ``archive.csv`` (Figure 5).
- :func:`run_notebooks`: executes the notebooks headless (``python -m qdray.analysis
  run-notebooks``).

The package's modules: :mod:`~qdray.analysis.runs` (reading runs), :mod:`~qdray.analysis.curves`,
:mod:`~qdray.analysis.tables`, :mod:`~qdray.analysis.figures`, :mod:`~qdray.paper` (the
paper's published numbers, written nowhere else) and :mod:`~qdray.analysis.notebooks`. Every
public name is importable from ``qdray.analysis`` itself (``from qdray import analysis as qa``).

Conventions: mean ± std are over seeds, the std with ``ddof=0`` (:data:`STD_DDOF`); when an
experiment holds several finished runs of one (env, variant, seed), only the latest counts. The
members of a sweep over more than seeds (``qdray.member`` = ``qd-td3,seed=0,lr=0.001``) are told
apart by their setting (``lr=0.001``, :func:`member_setting`): each setting is a row of its own.
Metric histories are cached per (store, run, metric): runs are expected to be finished.
"""

from qdray.analysis.curves import first_step_at, learning_curves, mean_curve
from qdray.analysis.figures import FIGURE3_METRICS, env_slug, figure3, figure5
from qdray.analysis.notebooks import NOTEBOOKS, run_notebooks
from qdray.analysis.runs import (
    ANT_MAZE,
    DASH,
    DEFAULT_EXPERIMENTS,
    ENV_LABELS,
    POINT_MAZE,
    REPO,
    SCORE_METRIC,
    STD_DDOF,
    TABLE1_METRIC,
    THRESHOLD,
    VARIANTS,
    AnalysisError,
    archive_table,
    default_tracking_uri,
    describe_source,
    groups,
    label,
    latest_per_seed,
    load_runs,
    load_summaries,
    member_setting,
    metric_history,
    output_dir,
    representative_run,
    run_artifact,
    source_from_env,
    with_budget_labels,
    with_store,
)
from qdray.analysis.tables import (
    ANT_START_SCORE,
    CONFIRMATION_SEEDS,
    INTERVAL_MIN_SEEDS,
    QUICK_BELOW_ENV_STEPS,
    TUNING_SEEDS,
    Table,
    bootstrap_ratio_interval,
    table1,
    table2,
    table2_per_seed,
    table2_point_maze,
    table2_point_maze_ratios,
    table2_seed_sets,
)
from qdray.config import ES_VARIANTS
from qdray.paper import LABELS, PAPER_SEEDS, PAPER_TABLE1, PAPER_TABLE2

__all__ = [
    "ANT_START_SCORE",
    "ES_VARIANTS",
    "ANT_MAZE",
    "CONFIRMATION_SEEDS",
    "DASH",
    "DEFAULT_EXPERIMENTS",
    "ENV_LABELS",
    "FIGURE3_METRICS",
    "LABELS",
    "NOTEBOOKS",
    "PAPER_SEEDS",
    "PAPER_TABLE1",
    "PAPER_TABLE2",
    "POINT_MAZE",
    "QUICK_BELOW_ENV_STEPS",
    "REPO",
    "SCORE_METRIC",
    "STD_DDOF",
    "TABLE1_METRIC",
    "INTERVAL_MIN_SEEDS",
    "THRESHOLD",
    "TUNING_SEEDS",
    "VARIANTS",
    "AnalysisError",
    "Table",
    "archive_table",
    "bootstrap_ratio_interval",
    "default_tracking_uri",
    "describe_source",
    "env_slug",
    "figure3",
    "figure5",
    "first_step_at",
    "groups",
    "label",
    "latest_per_seed",
    "learning_curves",
    "load_runs",
    "load_summaries",
    "mean_curve",
    "member_setting",
    "metric_history",
    "output_dir",
    "representative_run",
    "run_artifact",
    "run_notebooks",
    "source_from_env",
    "table1",
    "table2",
    "table2_point_maze",
    "table2_point_maze_ratios",
    "table2_per_seed",
    "table2_seed_sets",
    "with_budget_labels",
    "with_store",
]
