# qdray: `make run` runs the main job, `make test` the tests; both install what they need first.
PYTHON ?= python3
VENV ?= .venv
# The CPU wheel of torch that these machines keep on disk; a GPU machine overrides it, e.g.
# `make install TORCH_SPEC=torch` (or any pip requirement for the build you want).
TORCH_SPEC ?= torch==2.13.0
BIN := $(VENV)/bin
CONFIG ?= experiments/point_maze/qd-td3.toml
SEED ?= 0

.PHONY: help install run smoke test lint format bench point-maze-seeds ray-start ray-stop submit clean

help:  ## list the targets
	@grep -E '^[a-z-]+:.*## ' $(MAKEFILE_LIST) | awk -F':.*## ' '{printf "  %-22s %s\n", $$1, $$2}'

install: $(BIN)/.installed  ## create .venv and install qdray with its dependencies

$(BIN)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q "$(TORCH_SPEC)"
	$(BIN)/pip install -q -e ".[dev,analysis]"
	touch $@

run: install  ## the main job: QD-TD3 on POINT-MAZE, one seed, default budget (CONFIG=, SEED=)
	$(BIN)/qdray run $(CONFIG) --seed $(SEED)

smoke: install  ## a QD-TD3 run of a few seconds
	$(BIN)/qdray run experiments/point_maze/smoke.toml

test: install  ## the test suite (no test collected counts as a failure)
	@$(BIN)/pytest -q $(PYTEST_ARGS); rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "make test: pytest collected no tests" >&2; exit 1; fi; exit $$rc

lint: install  ## ruff check and format check
	$(BIN)/ruff check qdray tests
	$(BIN)/ruff format --check qdray tests

format: install  ## ruff format
	$(BIN)/ruff format qdray tests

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
	  --dashboard-host=127.0.0.1 --dashboard-port=$(RAY_DASHBOARD_PORT) --disable-usage-stats

ray-stop: install  ## stop the local Ray head
	$(BIN)/ray stop

submit: install  ## the main job through `ray job submit` to RAY_JOBS (CONFIG=, SEED=)
	$(BIN)/ray job submit --address $(RAY_JOBS) --working-dir . \
	  --runtime-env-json '{"env_vars": {"MLFLOW_TRACKING_URI": "sqlite:///$(CURDIR)/mlflow.db"}}' \
	  -- $(CURDIR)/$(BIN)/python -m qdray.cli run $(CONFIG) --seed $(SEED)

SEEDS ?= 0 1 2 3 4
VARIANTS ?= qd-td3 d-td3-pareto d-td3 q-td3-pareto q-td3
JOBS ?= 2
OUT ?= outputs/point_maze
# Runs already summarised in $(OUT) are skipped, so an interrupted sweep picks up where it stopped.
point-maze-seeds: install  ## every variant x SEEDS at the default budget, JOBS at a time; table in $(OUT)/results.md
	@mkdir -p $(OUT)
	@for s in $(SEEDS); do for v in $(VARIANTS); do echo "$$v $$s"; done; done | \
	  xargs -P $(JOBS) -n 2 sh -c 'test -f $(OUT)/$$0-seed$$1.json || \
	    $(BIN)/qdray run experiments/point_maze/$$0.toml --seed $$1 --quiet \
	      --summary $(OUT)/$$0-seed$$1.json --out $(OUT)/$$0-seed$$1'
	$(BIN)/python analysis/point_maze_seeds.py $(OUT) | tee $(OUT)/results.md

clean:  ## remove the virtual environment and caches (keeps mlflow.db and mlruns/)
	rm -rf $(VENV) .pytest_cache .ruff_cache *.egg-info
