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
# # Table 1: POINT-MAZE ablations
#
# The five variants of the paper's ablation (Cideron et al. 2020, Table 1) from qdray's MLflow
# runs: which parts each optimises, and the final episode return, mean ± std over seeds, next
# to the paper's. The final episode return is the last `archive/best_return` of a run (the best
# return among the policies of the final archive); `qdray.analysis.table1` explains the choice.
#
# Parameters, from the environment: `QDRAY_SWEEP` (a sweep id) or else `QDRAY_EXPERIMENT`
# (default `qdray-point-maze`); `MLFLOW_TRACKING_URI` (default the
# `mlflow.db` of the working folder or the nearest one above it, as `qdray run` writes it);
# `QDRAY_ANALYSIS_OUT` (default `analysis/output/`). Writes `table1.md` and `table1.csv`.

# %%
from IPython.display import display

from qdray import analysis as qa

source = qa.source_from_env(default_experiment="qdray-point-maze")
uri = qa.default_tracking_uri()
out = qa.output_dir()
print(f"runs of {qa.describe_source(**source)} in {uri}; outputs in {out}")

# %%
runs = qa.load_runs(**source, tracking_uri=uri)
runs[["variant", "env", "seed", "status", "archive/best_return", "summary/best_return"]]

# %%
table = qa.table1(runs)
for path in table.write(out):
    print("wrote", path)
display(table)
