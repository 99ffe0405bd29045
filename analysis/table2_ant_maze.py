# ---
# jupyter:
#   jupytext:
#     cell_metadata_filter: -all
#     formats: ipynb,py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#       format_version: '1.3'
#       jupytext_version: 1.19.8
#   kernelspec:
#     display_name: Python 3 (ipykernel)
#     language: python
#     name: python3
# ---

# %% [markdown]
# # Table 2: ANT-MAZE
#
# qdray's ANT-MAZE runs against the paper's Table 2 (Cideron et al. 2020): final score (minus the
# population's smallest final distance to the goal at the end of the run, the last `score/best`),
# sampled env steps, the env steps at which the mean over seeds of the `score/best` curves first
# reaches -10, and the ratio of those steps to QD-TD3's. The paper's rows (its QD-TD3 and Q-TD3,
# and the evolutionary methods it quotes from the ME-ES paper) are listed as quoted. Each of
# qdray's rows names its preset and budget: the paper's budget is 6e8 env steps, and the
# `qdray-ant` preset's runs (experiment `qdray-ant-maze-one-machine`, `make ant-maze-seeds`) are
# what one machine affords, with the floor of untrained policies (`make ant-maze-floor`) beside
# them. Then the same runs per seed set (tuning seeds 0-2, confirmation seeds 100-102) and seed
# by seed, Figure 3b's curves, a coverage map of each variant's archive and the best member's
# episode; each run logs its own curves (`score/best`), coverage maps (`coverage.png`) and
# episode (`episode.gif`) to MLflow. Runs read from summaries (`QDRAY_SUMMARIES`) take their
# curves from the store when it holds them.
#
# Parameters, from the environment: `QDRAY_SWEEP` (a sweep id) or else `QDRAY_EXPERIMENT`
# (default `qdray-ant-maze,qdray-ant-maze-one-machine,qdray-ant-maze-es`, the ones that exist;
# the last holds the ES family's ANT-MAZE runs, shown beside the ME-ES paper's rows);
# `MLFLOW_TRACKING_URI` (default the `mlflow.db` of the working folder or the nearest one above
# it, as `qdray run` writes it); `QDRAY_ANALYSIS_OUT` (default `analysis/output/`). Writes
# `table2.md`, `table2.csv`, `table2_seed_sets.md`, `table2_seed_sets.csv`, `table2_per_seed.md`,
# `table2_per_seed.csv`, `figure3b.png`, `coverage_ant_maze.png` and `best_episode.gif`.

# %%
from IPython.display import Image, display

from qdray import analysis as qa

source = qa.source_from_env(
    default_experiment=["qdray-ant-maze", "qdray-ant-maze-one-machine", "qdray-ant-maze-es"]
)
uri = qa.default_tracking_uri()
out = qa.output_dir()
print(f"runs of {qa.describe_source(**source)} in {uri}; outputs in {out}")

# %%
# Runs read from summaries get the store that holds them, where there is one: their curves.
runs = qa.with_budget_labels(qa.with_store(qa.load_runs(**source, tracking_uri=uri), uri))
ant = runs[runs["env"] == qa.ANT_MAZE]
columns = ["variant", "setting", "seed", "status", "score/best", "summary/env_steps"]
ant[[c for c in columns if c in ant]]

# %%
steps = ant["summary/env_steps"] if "summary/env_steps" in ant else ant["env_steps"]
quick = int((steps.fillna(0) < qa.QUICK_BELOW_ENV_STEPS).sum())
if quick == len(ant):
    print(
        f"QUICK RUNS ONLY: every run here has fewer than {qa.QUICK_BELOW_ENV_STEPS:,} env steps. "
        "They check the path (runs, MLflow, this notebook); their numbers mean nothing."
    )
elif quick:
    print(f"{quick} of {len(ant)} runs are quick runs: their numbers mean nothing.")

# %%
table = qa.table2(runs)
for path in table.write(out):
    print("wrote", path)
display(table)

# %% [markdown]
# The same runs per seed set: a preset chosen on the tuning seeds is reported on the
# confirmation seeds, which no choice was made on.

# %%
per_set = qa.table2_seed_sets(runs)
for path in per_set.write(out):
    print("wrote", path)
display(per_set)

# %% [markdown]
# The same runs seed by seed, with what only their metric histories hold: how many iterations'
# best passed -30, how many never left the start, how the coverage grew, and how much of the
# archive episodes' torques sat at their bound (an ant that holds one pose).

# %%
per_seed = qa.table2_per_seed(runs)
for path in per_seed.write(out):
    print("wrote", path)
display(per_seed)

# %% [markdown]
# Figure 3b: the best score (minus the smallest final distance to the goal) against env steps,
# mean ± std over seeds, per variant, preset and budget.

# %%
path = qa.figure3(ant, out / "figure3b.png")
display(Image(str(path)))

# %% [markdown]
# A coverage map of each variant's archive (the seed nearest the median score), final positions
# coloured by the iteration that added them.

# %%
path = qa.figure5(ant, qa.ANT_MAZE, out / "coverage_ant_maze.png")
display(Image(str(path)))

# %% [markdown]
# The best member's episode: the run with the best final distance, its `episode.gif` (the
# archive member of the best score, played without noise).

# %%
score = "summary/best_score" if "summary/best_score" in ant else qa.SCORE_METRIC
best = ant.sort_values(score, ascending=False).iloc[0]
gif = qa.run_artifact(best, "episode.gif", out / "best_episode")
if gif is None:
    print(f"run {best['run_id']} logged no episode.gif (offscreen OpenGL missing, or off)")
else:
    final = out / "best_episode.gif"
    final.write_bytes(gif.read_bytes())
    print(f"{qa.label(best['variant'], best['setting'])}, seed {best['seed']}: {final}")
    display(Image(str(final)))
