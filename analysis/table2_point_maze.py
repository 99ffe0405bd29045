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
# # Table 2 on POINT-MAZE: QD-TD3 against the ES family
#
# The paper's Table 2 claims that QD-TD3 needs about 15 times fewer env steps than the
# evolutionary methods it quotes (NS-ES, NSR-ES, NSRA-ES, ME-ES), on ANT-MAZE. This notebook
# measures the same claim on POINT-MAZE, where every method runs on one machine: qdray's QD-TD3
# runs (experiment `qdray-point-maze`) against qdray's ES family (experiment
# `qdray-point-maze-es`, `make point-maze-es`), with Table 2's columns (final performance at the
# budget, sampled steps, steps to the goal, the ratio of those to QD-TD3's), one column per seed
# set: tuning seeds 0-2 and confirmation seeds 100-102. An ES run's env steps are its
# perturbations' and its mean's evaluations': the sampled steps, the steps to the goal and the
# ratio are given on every env step and on the perturbations' alone, the ME-ES code's count (the
# one Table 2's ES rows give; runs from before qdray kept it have the first only). ES runs of
# QD-TD3's actor (every one before the ME-ES code's network was the default) are rows of their
# own. Then the best-score curves against env steps, and a coverage map of each variant's
# archive.
#
# Parameters, from the environment: `QDRAY_SUMMARIES` (summary files or folders, comma-separated,
# as `make point-maze-es` leaves them: the table without the curves, no store needed), or else
# `QDRAY_SWEEP` (a sweep id) or else `QDRAY_EXPERIMENT`
# (default `qdray-point-maze,qdray-point-maze-es`, the ones that exist); `MLFLOW_TRACKING_URI`
# (default the `mlflow.db` of the working folder or the nearest one above it);
# `QDRAY_ANALYSIS_OUT` (default `analysis/output/`). Writes `table2_point_maze.md` and `.csv`,
# `table2_point_maze_ratios.md` and `.csv`, `figure_point_maze_es.png` and
# `coverage_point_maze_es.png`.

# %%
from IPython.display import Image, display
from matplotlib.figure import Figure

from qdray import analysis as qa

source = qa.source_from_env(default_experiment=["qdray-point-maze", "qdray-point-maze-es"])
uri = qa.default_tracking_uri()
out = qa.output_dir()
print(f"runs of {qa.describe_source(**source)} in {uri}; outputs in {out}")

# %%
runs = qa.with_budget_labels(qa.load_runs(**source, tracking_uri=uri))
point = runs[runs["env"] == qa.POINT_MAZE]
columns = ["variant", "setting", "seed", "summary/best_score", "summary/goal_reached_at"]
point[[c for c in columns if c in point]]

# %%
table = qa.table2_point_maze(runs)
for path in table.write(out):
    print("wrote", path)
display(table)

# %% [markdown]
# The table's ratios are to one QD-TD3 row, qdray's `qdray` preset when the runs hold it. The
# same ratios to each QD-TD3 setting in turn (the paper's preset too, where its runs are there):

# %%
ratios = qa.table2_point_maze_ratios(runs)
for path in ratios.write(out):
    print("wrote", path)
display(ratios)

# %% [markdown]
# The best score (minus the final distance to the goal of the best episode) against env steps,
# mean ± std over seeds, per variant, preset and budget; env steps on a log scale, since the ES
# family's budgets are hundreds of times QD-TD3's.

# %%
fig = Figure(figsize=(10, 4.5))
ax = fig.add_subplot()
picked = point[point["variant"].isin(["qd-td3", *qa.ES_VARIANTS])]
# One colour a variant, one line style a setting (an ES population, a budget).
variants = ["qd-td3", *qa.ES_VARIANTS]
settings = sorted(picked["setting"].unique())
styles = ["-", "--", ":", "-."]
for (variant, setting), _ in picked.groupby(["variant", "setting"]):
    mine = picked[(picked["variant"] == variant) & (picked["setting"] == setting)]
    curves = qa.learning_curves(mine, "score/best_so_far")
    if len(curves):
        ax.plot(
            curves["step"],
            curves["mean"],
            color=f"C{variants.index(variant)}",
            linestyle=styles[settings.index(setting) % len(styles)],
            label=qa.label(variant, setting),
        )
if not ax.lines:  # runs read from summaries (QDRAY_SUMMARIES) carry no metric history
    ax.text(0.5, 0.5, "no metric histories in these runs", ha="center", transform=ax.transAxes)
ax.set_xscale("log")
ax.set_xlabel("env steps")
ax.set_ylabel("best score so far (mean over seeds)")
ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
path = out / "figure_point_maze_es.png"
fig.savefig(path, dpi=100, bbox_inches="tight")
display(Image(str(path)))

# %% [markdown]
# A coverage map of each variant's archive (the seed nearest the median score): ME-ES's grid
# elites, the other ES variants' evaluated means, QD-TD3's archive.

# %%
path = qa.figure5(picked, qa.POINT_MAZE, out / "coverage_point_maze_es.png")
display(Image(str(path)))
