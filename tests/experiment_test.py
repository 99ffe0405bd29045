"""Running an experiment from Python, as the README shows it, and resuming by run id."""

import pytest
from conftest import SMOKE, mlflow_client

from qdray.config import ConfigError, load_config
from qdray.experiment import RunOptions, load_resume, run_experiment
from qdray.tracking import TrackingError


def test_an_experiment_runs_from_python_and_is_logged(workdir_with_store):
    workdir = workdir_with_store
    cfg = load_config(SMOKE, ["runtime.backend=local", "qdrl.max_env_steps=2000"], seed=3)
    client = mlflow_client(workdir)
    client.create_experiment(cfg.tracking.experiment)  # as an older qdray made it: no kind
    summary = run_experiment(cfg, RunOptions(quiet=True))
    assert summary["seed"] == 3 and summary["env_steps"] >= 2000
    run = client.get_run(summary["mlflow_run_id"])
    assert run.info.status == "FINISHED"
    assert run.data.metrics["summary/env_steps"] == summary["env_steps"]
    # The MLflow 3 UI opens the experiment on its runs table.
    tags = client.get_experiment(run.info.experiment_id).tags
    assert tags["mlflow.experimentKind"] == "custom_model_development"
    # Its run id finds its checkpoint again.
    resumed_cfg, state = load_resume(summary["mlflow_run_id"])
    assert resumed_cfg.seed == 3 and state["mlflow_run_id"] == summary["mlflow_run_id"]


def test_resume_tells_an_unknown_run_id_from_an_unreachable_store(workdir, monkeypatch):
    with pytest.raises(ConfigError, match="neither a checkpoint folder nor an MLflow run id"):
        load_resume("0123456789abcdef0123456789abcdef")
    monkeypatch.setenv("MLFLOW_HTTP_REQUEST_MAX_RETRIES", "0")
    monkeypatch.setenv("MLFLOW_HTTP_REQUEST_TIMEOUT", "5")
    with pytest.raises(TrackingError, match="127.0.0.1:9"):
        load_resume("0123456789abcdef0123456789abcdef", tracking_uri="http://127.0.0.1:9")
