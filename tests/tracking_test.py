"""The experiment qdray makes in an MLflow store, and the links to it in the MLflow UI: the
experiment's kind on record, and each run's experiment's runs table named in the UI's Model
training view, which the 3.18 UI opens an experiment on only when it is asked to."""

from pathlib import Path

import pytest
from conftest import SMOKE, mlflow_client

from qdray.cli import closing_lines
from qdray.config import load_config
from qdray.tracking import (
    EXPERIMENT_KIND,
    EXPERIMENT_KIND_TAG,
    ML_VIEW,
    Tracker,
    client_for,
    experiment_id,
    runs_table_url,
)


def test_the_experiment_qdray_makes_is_a_machine_learning_one(tmp_store):
    uri = f"sqlite:///{tmp_store / 'mlflow.db'}"
    exp_id = experiment_id(client_for(uri), uri, "qdray-made")
    tags = mlflow_client(tmp_store).get_experiment(exp_id).tags
    assert tags[EXPERIMENT_KIND_TAG] == EXPERIMENT_KIND == "custom_model_development"
    # One made before qdray set the kind gets it when a run reuses it.
    older = mlflow_client(tmp_store).create_experiment("qdray-older")
    assert experiment_id(client_for(uri), uri, "qdray-older") == older
    assert mlflow_client(tmp_store).get_experiment(older).tags[EXPERIMENT_KIND_TAG] == (
        "custom_model_development"
    )


def test_a_runs_experiment_has_its_runs_table_in_the_model_training_view():
    server = Tracker(load_config(SMOKE), uri="http://mlflow.example:5000/")
    server.run_id, server.experiment_id = "abc", "7"
    table = "http://mlflow.example:5000/#/experiments/7/runs?workflowType=machine_learning"
    assert server.runs_table_url() == table
    assert runs_table_url(server.run_url()) == table
    local = Tracker(load_config(SMOKE), uri="sqlite:////tmp/x/mlflow.db")
    local.run_id, local.experiment_id = "abc", "7"
    assert local.runs_table_url() == (
        "http://127.0.0.1:5000/#/experiments/7/runs?workflowType=machine_learning"
    )
    # A store without a UI page has no table either.
    assert Tracker(load_config(SMOKE), uri="file:///tmp/x/mlruns").runs_table_url() is None


def test_a_run_ends_with_its_experiments_runs_table(workdir):
    summary = {
        "env_steps": 800,
        "best_return": -40.0,
        "goal_reached_at": None,
        "exploration_goal_reached_at": None,
        "best_score": -0.4,
        "steps_to_threshold": None,
        "coverage_map": "/runs/coverage.png",
        "mlflow_run_url": "http://127.0.0.1:5000/#/experiments/3/runs/abc",
        "mlflow_run_id": "abc",
    }
    lines = closing_lines(summary, load_config(SMOKE))
    run = lines.index(next(line for line in lines if line.startswith("qdray: MLflow run: ")))
    assert lines[run + 1] == (
        "qdray: MLflow runs table: "
        "http://127.0.0.1:5000/#/experiments/3/runs?workflowType=machine_learning"
    )


def test_the_installed_mlflow_ui_reads_the_model_training_view_from_the_address():
    """The query is the 3.18 UI's (its ``WorkflowType`` values and the ``workflowType`` search
    parameter, literals of its bundle): an MLflow whose UI no longer reads it fails here, not in
    the browser of whoever follows the printed link."""
    import mlflow

    bundle = Path(mlflow.__file__).parent / "server" / "js" / "build" / "static" / "js"
    main = sorted(bundle.glob("main.*.js"))
    if not main or int(mlflow.__version__.split(".")[0]) < 3:
        pytest.skip("an MLflow without the MLflow 3 UI bundle")
    js = main[0].read_text(encoding="utf-8", errors="replace")
    key, value = ML_VIEW.split("=")
    assert f'MACHINE_LEARNING="{value}"' in js
    assert f'.get("{key}")' in js
