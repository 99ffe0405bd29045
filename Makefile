# qdray: `make run` runs the main job, `make test` the tests; both install what they need first.
PYTHON ?= python3
VENV ?= .venv
# The CPU wheel of torch that these machines keep on disk; a GPU machine overrides it, e.g.
# `make install TORCH_SPEC=torch` (or any pip requirement for the build you want).
TORCH_SPEC ?= torch==2.13.0
BIN := $(VENV)/bin
CONFIG ?= experiments/point_maze/qd-td3.toml
SEED ?= 0
# `make run`'s preset: qdray-fast (qdray's choices where the paper is silent, with half the
# gradient steps), whose QD-TD3 on POINT-MAZE ended at 200,000 env steps with a best return of -40
# or better (the paper: -29 ± 1) on 9 of the 10 seeds measured, in about 5-8 minutes on 2 cores.
# PRESET=paper runs the paper's algorithm (what the config files and `make submit` run), which
# at that budget mostly stays at the dead end (about -126; README, "Results so far"). qdray's
# presets were measured on POINT-MAZE only.
PRESET ?= qdray-fast

.PHONY: help install run smoke test test-fast lint format bench point-maze-seeds point-maze-es ant-maze-seeds ant-maze-es ant-maze-probe \
  ant-maze-floor check-docs results-table ray-start ray-stop submit \
  submit-sweep reproduce-point-maze reproduce-point-maze-quick reproduce-ant-maze \
  reproduce-ant-maze-quick tables mlflow-ui mlflow-server gpu-check gpu-wheels clean

help:  ## list the targets
	@grep -E '^[a-z-]+:.*## ' $(MAKEFILE_LIST) | awk -F':.*## ' '{printf "  %-28s %s\n", $$1, $$2}'

install: $(BIN)/.installed  ## create .venv and install qdray with its dependencies

# setuptools tells every editable install how it found the package (a note, not a warning of a
# fault): the filter keeps `make install` to pip's own progress.
$(BIN)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q "$(TORCH_SPEC)"
	PYTHONWARNINGS="ignore:Editable installation" $(BIN)/pip install -q -e ".[dev,analysis]"
	touch $@

run: install  ## the main job: QD-TD3 on POINT-MAZE, one seed, 200,000 steps, preset qdray-fast (PRESET=paper: the paper's algorithm; CONFIG=, SEED=)
	$(BIN)/qdray run $(CONFIG) --seed $(SEED) --preset $(PRESET)

smoke: install  ## a QD-TD3 run of a few seconds
	$(BIN)/qdray run experiments/point_maze/smoke.toml

# The test files run side by side in TEST_WORKERS processes (pytest-xdist), each file whole in one
# of them (its module fixtures, a Ray cluster or a sweep, made once): a slow test alone leaves part
# of a 2-core machine idle while it waits on Ray, MLflow and its subprocesses (one sweep test keeps
# 1.3 cores busy), and the other file fills it. TEST_WORKERS=0 runs them in one process.
TEST_WORKERS ?= 2
PYTEST_PARALLEL = -n $(TEST_WORKERS) --dist loadfile

test: install  ## the test suite (no test collected counts as a failure; TEST_WORKERS=, PYTEST_ARGS=)
	@$(BIN)/pytest -q $(PYTEST_PARALLEL) $(PYTEST_ARGS); rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "make test: pytest collected no tests" >&2; exit 1; fi; exit $$rc

test-fast: install  ## the tests without the slow ones (those that start Ray or run sweeps end to end)
	@$(BIN)/pytest -q -m "not slow" $(PYTEST_PARALLEL) $(PYTEST_ARGS); rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "make test-fast: pytest collected no tests" >&2; exit 1; fi; exit $$rc

LINTED = qdray tests analysis

lint: install  ## ruff check and format check (the package, the tests, the notebooks' scripts)
	$(BIN)/ruff check $(LINTED)
	$(BIN)/ruff format --check $(LINTED)

format: install  ## ruff format
	$(BIN)/ruff format $(LINTED)

bench: install  ## the learner benchmark against Stable-Baselines3 (installs the bench extra)
	$(BIN)/pip install -q -e ".[bench]"
	$(BIN)/qdray bench learner

# A local Ray head, the way a cluster's head is started; servers listen on 127.0.0.1 and Ray's
# token authentication (~/.ray/auth_token) stays on.
RAY_PORT ?= 6379
RAY_DASHBOARD_PORT ?= 8265
RAY_JOBS ?= http://127.0.0.1:$(RAY_DASHBOARD_PORT)

ray-start: install  ## start a local Ray head (then: make submit, or ray job submit)
	$(BIN)/ray start --head --port=$(RAY_PORT) --node-ip-address=127.0.0.1 \
	  --dashboard-host=127.0.0.1 --dashboard-port=$(RAY_DASHBOARD_PORT) --disable-usage-stats \
	  $(RAY_START_ARGS)

ray-stop: install  ## stop the Ray head that ray-start started (by its port, RAY_PORT); no other Ray of this machine
	$(BIN)/qdray ray-stop --port $(RAY_PORT)

# Jobs for a Ray cluster (RAY_JOBS, its dashboard's address), the way Ray runs jobs: the entrypoint
# is `python -m qdray.cli ...` in the cluster's Python, which has qdray's dependencies (an image,
# a conda env, or RUNTIME_ENV_JSON's "pip"); qdray itself travels in the job's working dir (this
# checkout, as git would see it: .gitignore'd files stay here). The runs log to TRACKING_URI, a
# tracking server the cluster reaches: `make mlflow-server` on the head, MLflow's default
# http://127.0.0.1:5000 there. SUBMIT_ARGS: more flags of the run or sweep.
TRACKING_URI ?= http://127.0.0.1:$(MLFLOW_PORT)
RUNTIME_ENV_JSON ?= {"env_vars": {"MLFLOW_TRACKING_URI": "$(TRACKING_URI)"}}
SUBMIT = $(BIN)/ray job submit --address $(RAY_JOBS) --working-dir . --runtime-env-json '$(RUNTIME_ENV_JSON)' --
submit: install  ## the main job through `ray job submit` to RAY_JOBS, logged to TRACKING_URI (CONFIG=, SEED=)
	$(SUBMIT) python -m qdray.cli run $(CONFIG) --seed $(SEED) $(SUBMIT_ARGS)

SWEEP ?= experiments/point_maze/table1-quick.toml
submit-sweep: install  ## a sweep through `ray job submit` to RAY_JOBS, logged to TRACKING_URI (SWEEP=, default the quick Table 1)
	$(SUBMIT) python -m qdray.cli sweep $(SWEEP) $(SWEEP_ARGS) $(SUBMIT_ARGS)

# The GPU learner, measured, on the GPU machine qdray is measured on (one H100 or H200, 16 cores,
# no network): in that machine's own Python (GPU_PYTHON, which has torch's CUDA build, numpy,
# scipy and pytest) with PYTHONPATH=. -- no install, no venv, and neither Ray nor MLflow, which
# nothing on the check's path imports. MuJoCo and gymnasium travel as wheels: `make gpu-wheels`
# here (where PyPI is reachable) downloads them and their dependencies for CPython 3.12,
# manylinux x86_64, numpy left out (the machine has its own), into GPU_WHEELS (ignored by git,
# about 25 MiB); carry that folder with the working tree (the device tool carries an ignored path
# that its call names: carry ["gpu-wheels"]), and gpu-check installs the wheels with pip
# --no-index into GPU_WHEELS/site (or unpacks them there as pip would, where that Python has no
# pip) and puts that on PYTHONPATH. The check is one command,
# `python3 -m qdray.bench.gpu_check run` (its steps: qdray/bench/gpu_check.py), for one call of
# at most GPU_BUDGET_S seconds, cold: each step a subprocess with its own limit, the whole within
# the budget, and `timeout` around it should the check itself hang. Its steps: torch must see a
# CUDA GPU, the wheels must fit GPU_WHEELS_MAX_MIB and install, every module must import (else
# it stops with a "gpu-check: ..." line a reason and exit status 1); then the GPU tests
# (QDRAY_REQUIRE_GPU=1: they fail instead of skipping), GPU_ITERATIONS ANT-MAZE QD-TD3
# iterations (N=20) in process with the learner on the GPU (runtime.backend=local: the
# rollouts on one core, and the busiest worker's slice of GPU_CORES cores timed on one thread),
# the learner benchmark on CUDA (both network shapes, both batch modes), and the paper's Table 2
# budget projected from those onto GPU_CORES cores. A step that fails or runs out of time is
# recorded and the next runs. GPU_OUT gets each step's output, progress.json and report.md,
# written after every step, so a cut run keeps what it measured. GPU_DRY_RUN=1: the whole
# script on a machine without a GPU, the GPU steps skipped or at toy sizes on the CPU.
GPU_PYTHON ?= python3
GPU_OUT ?= outputs/gpu-check
GPU_BUDGET_S ?= 480
GPU_ITERATIONS ?= 2
GPU_CORES ?= 16
GPU_DRY_RUN ?=
# More flags of the two benchmarks (e.g. GPU_LEARNER_ARGS="--steps 100").
GPU_LEARNER_ARGS ?=
GPU_ITERATION_ARGS ?=
GPU_WHEELS ?= gpu-wheels
GPU_WHEELS_MAX_MIB ?= 60
gpu-check:  ## on the CUDA machine, in its own python3 (no install), within GPU_BUDGET_S: GPU tests, ANT-MAZE iterations, learner speed, the Table 2 projection (GPU_OUT=, GPU_DRY_RUN=1)
	@mkdir -p $(GPU_OUT)
	timeout -k 10 $$(($(GPU_BUDGET_S) + 30)) env PYTHONPATH=$(CURDIR)$${PYTHONPATH:+:$$PYTHONPATH} \
	  $(GPU_PYTHON) -m qdray.bench.gpu_check run $(GPU_OUT) --budget-s $(GPU_BUDGET_S) \
	  --wheels $(GPU_WHEELS) --max-mib $(GPU_WHEELS_MAX_MIB) --iterations $(GPU_ITERATIONS) \
	  --cores $(GPU_CORES) --learner-args '$(GPU_LEARNER_ARGS)' \
	  --iteration-args '$(GPU_ITERATION_ARGS)'$(if $(GPU_DRY_RUN), --dry-run)

# The wheels that gpu-check carries (above): MuJoCo and gymnasium with their dependencies, for
# the GPU machine's CPython (GPU_WHEEL_PYTHON) on manylinux x86_64, at the versions this venv
# has where there is one (else the newest), without GPU_WHEELS_EXCLUDE (the machine's own).
GPU_WHEEL_PYTHON ?= 3.12
GPU_WHEEL_PLATFORMS ?= manylinux_2_28_x86_64 manylinux_2_27_x86_64 manylinux_2_17_x86_64 \
  manylinux2014_x86_64 manylinux1_x86_64
GPU_WHEELS_SPEC ?= $(or $(shell $(BIN)/pip freeze 2>/dev/null | grep -i -E '^(mujoco|gymnasium)=='),mujoco gymnasium)
GPU_WHEELS_EXCLUDE ?= numpy
gpu-wheels:  ## download the MuJoCo and gymnasium wheels that gpu-check carries to the GPU machine (GPU_WHEELS=)
	@mkdir -p $(GPU_WHEELS) && rm -rf $(GPU_SITE) && rm -f $(GPU_WHEELS)/*.whl
	$(PYTHON) -m pip download -q --only-binary=:all: --python-version $(GPU_WHEEL_PYTHON) \
	  --implementation cp $(addprefix --platform ,$(GPU_WHEEL_PLATFORMS)) -d $(GPU_WHEELS) \
	  $(GPU_WHEELS_SPEC)
	rm -f $(foreach name,$(GPU_WHEELS_EXCLUDE),$(GPU_WHEELS)/$(name)-*.whl)
	@ls -1 $(GPU_WHEELS)/*.whl; kib=$$(du -ck $(GPU_WHEELS)/*.whl | tail -n 1 | cut -f1); \
	echo "gpu-wheels: $$(((kib + 1023) / 1024)) MiB of wheels in $(GPU_WHEELS)/: carry it with the working tree"; \
	if [ $$kib -gt $$(($(GPU_WHEELS_MAX_MIB) * 1024)) ]; then \
	  echo "gpu-wheels: over $(GPU_WHEELS_MAX_MIB) MiB: too much to carry" >&2; exit 1; fi

# The paper's tables and figures: a sweep (its runs go to MLflow: MLFLOW_TRACKING_URI, else
# mlflow.db here), then the notebooks on that sweep's runs, written to analysis/output/ (the
# executed notebooks too; QDRAY_ANALYSIS_OUT=DIR writes them elsewhere). A sweep started again skips the members that finished and resumes the
# stopped ones. RAY_ADDRESS=... runs the sweep on that cluster; SWEEP_ARGS="--set key=value"
# changes every member.
ANALYSIS := $(BIN)/python -m qdray.analysis run-notebooks
SWEEP_CMD = $(BIN)/qdray sweep $(1) $(if $(RAY_ADDRESS),--address $(RAY_ADDRESS)) $(SWEEP_ARGS)

# TABLE1 picks the sweep file: table1 (the paper's algorithm, tuning seeds 0-4), table1-confirmation
# (seeds 100-104), table1-qdray-tuning and table1-qdray (qdray's preset on 0-4 and 100-104),
# table1-qdray-fast-tuning and table1-qdray-fast (the qdray-fast preset, the same seeds).
TABLE1 ?= table1
TABLE1_SWEEP = $(shell sed -n 's/^name = "\(.*\)"/\1/p' experiments/point_maze/$(TABLE1).toml)
reproduce-point-maze: install  ## Table 1 + Figures 3/5: the five variants x 5 seeds at 300,000 steps (TABLE1= picks the sweep)
	$(call SWEEP_CMD,experiments/point_maze/$(TABLE1).toml)
	$(ANALYSIS) table1_point_maze figures --sweep $(TABLE1_SWEEP)

reproduce-point-maze-quick: install  ## the same path in about a minute (3,000 steps a run; numbers mean nothing)
	$(call SWEEP_CMD,experiments/point_maze/table1-quick.toml)
	$(ANALYSIS) table1_point_maze figures --sweep table1-point-maze-quick

reproduce-ant-maze: install  ## Table 2 + figures: QD-TD3, Q-TD3 x 5 seeds at 6e8 steps, for a cluster (RAY_ADDRESS=)
	$(call SWEEP_CMD,experiments/ant_maze/table2.toml)
	$(ANALYSIS) table2_ant_maze figures --sweep table2-ant-maze

reproduce-ant-maze-quick: install  ## the same path in 1-2 minutes (24,000 steps a run; numbers mean nothing)
	$(call SWEEP_CMD,experiments/ant_maze/table2-quick.toml)
	$(ANALYSIS) table2_ant_maze figures --sweep table2-ant-maze-quick

# Each notebook is its own run-notebooks call, so one that fails does not stop the others. A
# table whose experiment (qdray-point-maze for Table 1, qdray-ant-maze for Table 2) has no finished
# run in the store is skipped, with a line saying so: a store with POINT-MAZE runs only gets Table 1
# and the figures, and make succeeds. The figures are drawn from both experiments (those with
# runs). Exit status: non-zero when a notebook that ran failed (the last line names it) or when
# neither experiment has a run. The store: MLFLOW_TRACKING_URI, else mlflow.db here (a tracking
# server that does not answer fails the check at once: no HTTP retries for it).
HAS_RUNS = MLFLOW_HTTP_REQUEST_MAX_RETRIES=$${MLFLOW_HTTP_REQUEST_MAX_RETRIES:-0} $(BIN)/python -c "import sys; from mlflow.tracking import MlflowClient; \
  from qdray.analysis import default_tracking_uri as uri; c = MlflowClient(uri()); \
  e = c.get_experiment_by_name('$(1)'); sys.exit(0 if e and c.search_runs([e.experiment_id], \
  \"attributes.status = 'FINISHED'\", max_results=1) else 3)"
tables: install  ## Tables 1, 2 and the figures from the store's runs (a table without runs is skipped)
	@failed=""; have=""; \
	for pair in table1_point_maze:qdray-point-maze table2_ant_maze:qdray-ant-maze \
	  table2_point_maze:qdray-point-maze-es; do \
	  nb=$${pair%%:*}; exp=$${pair#*:}; \
	  if $(call HAS_RUNS,$$exp); then \
	    have="$$have,$$exp"; echo "$(ANALYSIS) $$nb --experiment $$exp"; \
	    $(ANALYSIS) $$nb --experiment $$exp || failed="$$failed $$nb"; \
	  elif [ $$? -eq 3 ]; then \
	    echo "make tables: $$nb skipped: no finished run in MLflow experiment $$exp"; \
	  else failed="$$failed $$nb"; fi; \
	done; \
	if [ -n "$$have" ]; then \
	  echo "$(ANALYSIS) figures --experiment $${have#,}"; \
	  $(ANALYSIS) figures --experiment $${have#,} || failed="$$failed figures"; fi; \
	if [ -n "$$failed" ]; then echo "make tables: FAILED:$$failed" >&2; exit 1; fi; \
	if [ -z "$$have" ]; then \
	  echo "make tables: no finished run in qdray-point-maze or qdray-ant-maze" >&2; exit 1; fi; \
	echo "make tables: done"

MLFLOW_PORT ?= 5000
MLFLOW_WORKERS ?= 1
MLFLOW_HOST ?= 127.0.0.1
MLFLOW_STORE = --backend-store-uri sqlite:///$(CURDIR)/mlflow.db --artifacts-destination $(CURDIR)/mlruns
mlflow-ui: install  ## the MLflow UI on this folder's store (mlflow.db, mlruns/) at 127.0.0.1:MLFLOW_PORT
	@echo "qdray's runs: http://127.0.0.1:$(MLFLOW_PORT) (press \"Model training\" at the top left once, or follow the runs-table link a run ends with)"
	$(BIN)/mlflow ui $(MLFLOW_STORE) --default-artifact-root $(CURDIR)/mlruns \
	  --host 127.0.0.1 --port $(MLFLOW_PORT) --workers $(MLFLOW_WORKERS)

mlflow-server: install  ## a tracking server for a cluster's runs (this folder's store; MLFLOW_HOST=127.0.0.1: on a head, its jobs reach it; 0.0.0.0 only on a network you trust)
	@echo "runs log to http://$(MLFLOW_HOST):$(MLFLOW_PORT) (TRACKING_URI for make submit); the UI: http://$(MLFLOW_HOST):$(MLFLOW_PORT) (press \"Model training\" at the top left once, or follow the runs-table link a run ends with)"
	$(BIN)/mlflow server $(MLFLOW_STORE) --serve-artifacts \
	  --host $(MLFLOW_HOST) --port $(MLFLOW_PORT) --workers $(MLFLOW_WORKERS)

SEEDS ?= 0 1 2 3 4
VARIANTS ?= qd-td3 d-td3-pareto d-td3 q-td3-pareto q-td3
JOBS ?= 2
OUT ?= outputs/point_maze
# More flags for every run, e.g. RUN_ARGS="--preset qdray --max-env-steps 300000".
RUN_ARGS ?=
# Runs already summarised in $(OUT) are skipped, and a run stopped part-way (the session ended,
# the machine rebooted) continues from its last checkpoint, kept in
# $(OUT)/<variant>-seed<seed>/checkpoints: an interrupted sweep picks up where it stopped.
# Each run is in-process (--local), JOBS at a time, its learner on THREADS torch threads: the
# machine's cores shared between the jobs, at least one (runs that each take every core wait on
# each other's threads, 6x slower on two cores).
THREADS ?= $(shell n=$$(( $$(nproc) / $(JOBS) )); [ $$n -ge 1 ] && echo $$n || echo 1)
point-maze-seeds: install  ## every variant x SEEDS at the default budget, JOBS at a time; table in $(OUT)/results.md
	@mkdir -p $(OUT)
	@for s in $(SEEDS); do for v in $(VARIANTS); do echo "$$v $$s"; done; done | \
	  xargs -P $(JOBS) -n 2 sh -c 'run=$(OUT)/$$0-seed$$1; test -f $$run.json && exit 0; \
	    saved=$$(ls -t $$run/checkpoints/*/checkpoint.pt 2>/dev/null | head -n 1); \
	    if [ -n "$$saved" ]; then \
	      echo "$$0 seed $$1: continuing from $$saved"; \
	      $(BIN)/qdray resume $$(dirname $$saved) --quiet --summary $$run.json --out $$run; \
	    else \
	      $(BIN)/qdray run experiments/point_maze/$$0.toml --seed $$1 --quiet --local \
	        --set runtime.torch_threads=$(THREADS) $(RUN_ARGS) --set checkpoint.dir=$$run/checkpoints --summary $$run.json --out $$run; \
	    fi'
	$(BIN)/python analysis/point_maze_seeds.py $(OUT) | tee $(OUT)/results.md

# ANT-MAZE on one machine (the qdray-ant preset: experiments/ant_maze/qdray-ant-*.toml), every
# variant x ANT_SEEDS (tuning seeds 0-2, then confirmation seeds 100-102), one run at a time on an
# embedded Ray (two policy workers; the learner on both cores' threads), at most 90 minutes a
# run alone on two cores. Logged to MLflow experiment qdray-ant-maze-one-machine; a run stopped
# part-way continues from its last checkpoint (every 10 iterations), a run summarised in
# $(ANT_OUT) is skipped. Then Table 2's notebook on that experiment.
ANT_SEEDS ?= 0 1 2 100 101 102
ANT_VARIANTS ?= q-td3 qd-td3
ANT_OUT ?= outputs/ant_maze
ANT_RUN_ARGS ?=
# The MLflow experiment the runs log to and the notebook reads (another preset's rows: their own).
ANT_EXPERIMENT ?= qdray-ant-maze-one-machine
# The config files, ANT_CONFIGS<variant>.toml: experiments/ant_maze/ for the paper's sizes (with
# ANT_RUN_ARGS="--preset paper-walk --max-env-steps 4000000", say).
ANT_CONFIGS ?= experiments/ant_maze/qdray-ant-
# What a run continued from its checkpoint may change: runtime.* only (--set runtime.torch_threads=1
# for two runs side by side).
ANT_RESUME_ARGS ?=
ant-maze-seeds: install  ## ANT-MAZE Table 2 on one machine: the qdray-ant preset, ANT_VARIANTS x ANT_SEEDS, resumable; then the notebook
	@mkdir -p $(ANT_OUT)
	@for s in $(ANT_SEEDS); do for v in $(ANT_VARIANTS); do \
	  run=$(ANT_OUT)/$$v-seed$$s; test -f $$run.json && continue; \
	  saved=$$(ls -t $$run/checkpoints/*/checkpoint.pt 2>/dev/null | head -n 1); \
	  if [ -n "$$saved" ]; then \
	    echo "$$v seed $$s: continuing from $$saved"; \
	    $(BIN)/qdray resume $$(dirname $$saved) --quiet $(ANT_RESUME_ARGS) --summary $$run.json --out $$run || exit 1; \
	  else \
	    echo "$$v seed $$s"; \
	    $(BIN)/qdray run $(ANT_CONFIGS)$$v.toml --seed $$s --quiet $(ANT_RUN_ARGS) \
	      --set tracking.experiment=$(ANT_EXPERIMENT) \
	      --set checkpoint.dir=$$run/checkpoints --summary $$run.json --out $$run || exit 1; \
	  fi; done; done
	$(ANALYSIS) table2_ant_maze --experiment $(ANT_EXPERIMENT) --out $(ANT_OUT)/analysis

# ANT-MAZE's ES family at qdray-ant's budget, 4e6 env steps (the qdray-ant-es preset:
# experiments/ant_maze/qdray-ant-<variant>.toml, the ME-ES code's settings with 24 pairs a
# generation): every ANT_ES_VARIANTS on ANT_ES_SEEDS (tuning seed 0, confirmation seed 100), one
# run at a time on an embedded Ray (two ES workers), into ANT_EXPERIMENT beside QD-TD3's and
# Q-TD3's rows; resumable as ant-maze-seeds is (a checkpoint every generation).
ANT_ES_SEEDS ?= 0 100
ANT_ES_VARIANTS ?= es ns-es nsr-es nsra-es me-es-explore me-es-exploit me-es-explore-exploit
ANT_ES_OUT ?= outputs/ant_maze_es
ant-maze-es: install  ## ANT-MAZE's ES family at qdray-ant's 4e6 env steps: ANT_ES_VARIANTS x ANT_ES_SEEDS, resumable; then the notebook
	@$(MAKE) --no-print-directory ant-maze-seeds ANT_SEEDS="$(ANT_ES_SEEDS)" \
	  ANT_VARIANTS="$(ANT_ES_VARIANTS)" ANT_OUT=$(ANT_ES_OUT)

# A probe of a learning change on ANT-MAZE (docs/results.md, "The ant walks"): the qdray-ant
# preset's PROBE_VARIANTS on PROBE_SEEDS (the tuning seeds 0-2) for PROBE_STEPS env steps
# (1,020,000: 85 evaluations of 12,000 env steps, 84 update phases of 1,200 gradient steps, so
# 100,800 gradient steps, no fewer than 1e5) with PROBE_ARGS on top, one run at a time as the
# preset runs (two policy workers, the learner on both cores), resumable from each run's last
# checkpoint; a run summarised at a smaller budget is resumed to this one. Summaries:
# $(PROBE_OUT)/$(PROBE)-<variant>-seed<s>.json; metrics: MLflow experiment qdray-ant-probes;
# then the probe table of every probe there (analysis/ant_probes.py).
PROBE ?= baseline
PROBE_ARGS ?=
PROBE_SEEDS ?= 0 1 2
PROBE_VARIANTS ?= q-td3
PROBE_STEPS ?= 1020000
PROBE_OUT ?= results/ant_maze/probes
ant-maze-probe: install  ## probe an ANT-MAZE learning change: PROBE=name PROBE_ARGS="--set k=v ..." on PROBE_SEEDS at PROBE_STEPS, resumable; then the probe table
	@mkdir -p $(PROBE_OUT)
	@for s in $(PROBE_SEEDS); do for v in $(PROBE_VARIANTS); do \
	  name=$(PROBE)-$$v-seed$$s; run=$(PROBE_OUT)/$$name; budget=""; \
	  if [ -f $$run.json ]; then \
	    played=$$($(BIN)/python -c "import json, sys; print(json.load(open(sys.argv[1]))['env_steps'])" $$run.json); \
	    [ $$played -ge $(PROBE_STEPS) ] && continue; budget="--max-env-steps $(PROBE_STEPS)"; \
	  fi; \
	  saved=$$(ls -t $$run/checkpoints/*/checkpoint.pt 2>/dev/null | head -n 1); \
	  if [ -n "$$saved" ]; then \
	    echo "probe $$name: continuing from $$saved $$budget"; \
	    $(BIN)/qdray resume $$(dirname $$saved) --quiet $$budget $(ANT_RESUME_ARGS) --summary $$run.json --out $$run || exit 1; \
	  else \
	    echo "probe $$name"; \
	    $(BIN)/qdray run $(ANT_CONFIGS)$$v.toml --seed $$s --quiet \
	      --max-env-steps $(PROBE_STEPS) $(PROBE_ARGS) --set tracking.experiment=qdray-ant-probes \
	      --set tracking.run_name=$$name --set checkpoint.dir=$$run/checkpoints \
	      --summary $$run.json --out $$run || exit 1; \
	  fi; done; done
	$(BIN)/python analysis/ant_probes.py --dir $(PROBE_OUT)

# Table 2 on POINT-MAZE: QD-TD3 (the qdray preset, 200,000 env steps) and the ES family
# (ES_VARIANTS, experiments/point_maze/<variant>.toml, 1e8 env steps) on ES_SEEDS (tuning seeds
# 0-2, confirmation seeds 100-102), JOBS runs at a time in process, resumable as
# point-maze-seeds is; all logged to MLflow experiment qdray-point-maze-es; then the notebook
# analysis/table2_point_maze into $(ES_OUT)/analysis.
ES_SEEDS ?= 0 1 2 100 101 102
ES_VARIANTS ?= ns-es nsr-es nsra-es me-es-explore me-es-exploit me-es-explore-exploit es
ES_OUT ?= outputs/point_maze_es
# ES_PAIRS: mirrored pairs an iteration (empty: the configs' 500); ES_RUN_ARGS: more --set
# arguments for the ES runs alone. A run in process steps all pairs of an iteration together (one
# chunk): fewer, larger batches cost less a step than the configs' two chunks, which two Ray
# workers split.
ES_PAIRS ?=
ES_BATCH_PAIRS ?= $(or $(ES_PAIRS),500)
ES_RUN_ARGS ?=
point-maze-es: install  ## Table 2 on POINT-MAZE: QD-TD3 (preset qdray) against the ES family on ES_SEEDS, resumable; then its notebook
	@$(MAKE) --no-print-directory point-maze-seeds VARIANTS=qd-td3 SEEDS="$(ES_SEEDS)" OUT=$(ES_OUT) \
	  RUN_ARGS="--preset qdray --set tracking.experiment=qdray-point-maze-es $(RUN_ARGS)"
	@$(MAKE) --no-print-directory point-maze-seeds VARIANTS="$(ES_VARIANTS)" SEEDS="$(ES_SEEDS)" \
	  OUT=$(ES_OUT) RUN_ARGS="$(if $(ES_PAIRS),--set es.pairs=$(ES_PAIRS)) \
	  --set es.batch_pairs=$(ES_BATCH_PAIRS) $(ES_RUN_ARGS) $(RUN_ARGS)"
	$(ANALYSIS) table2_point_maze --experiment qdray-point-maze-es --out $(ES_OUT)/analysis

# The results table of README.md and docs/results.md, from the summaries committed under results/
# (analysis/results_table.py): results-table writes it, check-docs fails where a doc differs.
results-table: install  ## rewrite the results table in README.md and docs/results.md from results/
	$(BIN)/python analysis/results_table.py --write

check-docs: install  ## fail where the docs' results table differs from the committed summaries
	$(BIN)/python analysis/results_table.py --check

# The floor that "learned" is measured against: the qdray-ant preset's QD-TD3 with no gradient
# step (untrained policies, the archive's selection alone) for FLOOR_STEPS env steps (20
# iterations of 4 episodes) on every ANT_SEEDS, into the same experiment: about a minute a seed.
FLOOR_STEPS ?= 240000
ant-maze-floor: install  ## the floor of untrained policies on ANT-MAZE (qdray-ant's sizes, no gradient step) on ANT_SEEDS
	@mkdir -p $(ANT_OUT)
	@for s in $(ANT_SEEDS); do run=$(ANT_OUT)/floor-seed$$s; test -f $$run.json && continue; \
	  echo "floor seed $$s"; \
	  $(BIN)/qdray run experiments/ant_maze/qdray-ant-qd-td3.toml --seed $$s --quiet \
	    --max-env-steps $(FLOOR_STEPS) --set qdrl.gradient_steps_ratio=0 --set checkpoint.every=0 \
	    --set tracking.run_name=floor-seed$$s --set checkpoint.dir=$$run/checkpoints \
	    --summary $$run.json --out $$run || exit 1; done

clean:  ## remove the virtual environment and caches (keeps mlflow.db and mlruns/)
	rm -rf $(VENV) .pytest_cache .ruff_cache *.egg-info
