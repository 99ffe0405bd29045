# ---
# jupyter:
#   jupytext:
#     cell_metadata_filter: -all
#     formats: ipynb,py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#       format_version: '1.3'
#       jupytext_version: 1.19.7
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
# and the evolutionary methods it quotes from the ME-ES paper) are listed as quoted.
#
# Parameters, from the environment: `QDRAY_SWEEP` (a sweep id) or else `QDRAY_EXPERIMENT`
# (default `qdray-ant-maze`); `MLFLOW_TRACKING_URI` (default the
# `mlflow.db` of the working folder or the nearest one above it, as `qdray run` writes it);
# `QDRAY_ANALYSIS_OUT` (default `analysis/output/`). Writes `table2.md` and `table2.csv`.

# %%
from IPython.display import display

from qdray import analysis as qa

source = qa.source_from_env(default_experiment="qdray-ant-maze")
uri = qa.default_tracking_uri()
out = qa.output_dir()
print(f"runs of {qa.describe_source(**source)} in {uri}; outputs in {out}")

# %%
runs = qa.load_runs(**source, tracking_uri=uri)
columns = ["variant", "env", "seed", "status", "score/best", "summary/env_steps"]
runs[[c for c in columns if c in runs]]

# %%
table = qa.table2(runs)
for path in table.write(out):
    print("wrote", path)
display(table)

# %% [markdown]
# The mean `score/best` curve of each variant, from which "steps to -10" is read:

# %%
curves = qa.learning_curves(runs[runs["env"] == qa.ANT_MAZE], qa.SCORE_METRIC)
curves.groupby("variant").tail(1) if len(curves) else "no score/best curves"
