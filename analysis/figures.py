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
# # Figures 3 and 5
#
# Figure 3: learning curves of each variant, mean ± std over seeds, one panel per maze present
# (POINT-MAZE: the highest episode return in the archive; ANT-MAZE: `score/best`, minus the
# population's smallest final distance to the goal). Figure 5: coverage maps, for each variant,
# of one representative seed's final archive (the seed whose final number is nearest the median),
# final positions coloured by the iteration that added them, the maze drawn in.
#
# Parameters, from the environment: `QDRAY_SWEEP` (a sweep id) or else `QDRAY_EXPERIMENT`
# (comma-separated names; default `qdray-point-maze,qdray-ant-maze`, the ones that exist);
# `MLFLOW_TRACKING_URI` (default the `mlflow.db` of the working folder or the nearest folder
# above it, as `qdray run` writes it); `QDRAY_ANALYSIS_OUT` (default `analysis/output/`). Writes
# `figure3.png` and `figure5_<env>.png` (e.g. `figure5_point_maze.png`).

# %%
from IPython.display import Image, display

from qdray import analysis as qa

source = qa.source_from_env(default_experiment=["qdray-point-maze", "qdray-ant-maze"])
uri = qa.default_tracking_uri()
out = qa.output_dir()
print(f"runs of {qa.describe_source(**source)} in {uri}; outputs in {out}")

# %%
runs = qa.load_runs(**source, tracking_uri=uri)
runs.groupby(["env", "variant"]).size().rename("runs").to_frame()

# %%
path = qa.figure3(runs, out / "figure3.png")
print("wrote", path)
display(Image(str(path)))

# %%
for env in runs["env"].dropna().unique():
    path = qa.figure5(runs, env, out / f"figure5_{qa.env_slug(env)}.png")
    print("wrote", path)
    display(Image(str(path)))
