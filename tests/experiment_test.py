"""Running an experiment from Python, as the README shows it, and resuming by run id; the
summary file it writes names the run's files from its own folder, its curves file beside it."""

import io
import json
import shutil
from pathlib import Path

import pytest
from conftest import SMOKE, mlflow_client

from qdray.analysis import archive_table, load_summaries
from qdray.config import ConfigError, load_config
from qdray.experiment import Progress, RunOptions, load_resume, run_experiment
from qdray.report import IterationReport
from qdray.summary import read_curves, read_summary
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


def _progress_line(start_steps: int, steps: int, elapsed: float, total: int = 200_000) -> str:
    now = [0.0]
    out = io.StringIO()
    progress = Progress(total, out, start_steps=start_steps, clock=lambda: now[0])
    now[0] = elapsed
    metrics = {"return/best_so_far": -30.0, "archive/size": 100.0}
    progress(IterationReport(7, steps, 0, metrics))
    return out.getvalue()


def test_progress_counts_only_the_steps_this_process_played():
    # A run resumed at 178,376 steps that played 125 steps/s for 1 s: the steps before the
    # resume were another process's, and the time left is at this process's speed.
    line = _progress_line(start_steps=178_376, steps=178_501, elapsed=1.0)
    assert "125 steps/s" in line and "left 2m51s" in line  # 21,499 steps at 125 a second
    assert "178,501/200,000" in line
    # A fresh run counts all its steps.
    assert "4000 steps/s" in _progress_line(start_steps=0, steps=8_000, elapsed=2.0)


def test_a_resumed_runs_progress_starts_from_its_checkpoints_steps(workdir_with_store, monkeypatch):
    import qdray.experiment

    made = []

    class Recorded(Progress):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            made.append(self)

    monkeypatch.setattr(qdray.experiment, "Progress", Recorded)
    cfg = load_config(SMOKE, ["runtime.backend=local", "qdrl.max_env_steps=800"], seed=2)
    first = run_experiment(cfg, RunOptions())
    cfg.qdrl.max_env_steps = 1_600
    _, resume = load_resume(first["mlflow_run_id"])
    resumed = run_experiment(cfg, RunOptions(), resume)
    assert resumed["env_steps"] >= 1_600
    # The fresh run counts from 0, the resumed one from its checkpoint's steps.
    assert [p.start_steps for p in made] == [0, first["env_steps"]]


def test_stop_at_goal_is_a_setting_that_a_resume_keeps(workdir_with_store, monkeypatch):
    import numpy as np

    from qdray.envs import point_maze

    overrides = ["runtime.backend=local", "qdrl.max_env_steps=800", "qdrl.stop_at_goal=true"]
    cfg = load_config(SMOKE, overrides, seed=2)
    first = run_experiment(cfg, RunOptions(quiet=True))
    assert first["goal_reached_at"] is None and first["env_steps"] >= 800
    # From here on every position is in the goal: the resumed run's first iteration reaches it.
    monkeypatch.setattr(point_maze, "in_goal", lambda pos: np.ones(len(pos), dtype=bool))
    resumed_cfg, state = load_resume(first["mlflow_run_id"])
    assert resumed_cfg.qdrl.stop_at_goal  # saved with the run's config
    resumed_cfg.qdrl.max_env_steps = first["env_steps"] + 400
    resumed = run_experiment(resumed_cfg, RunOptions(quiet=True), state)
    # It ends with the iteration that reached the goal, short of its budget.
    assert resumed["goal_reached_at"] == resumed["env_steps"] < resumed_cfg.qdrl.max_env_steps
    assert resumed["settings"]["stop_at_goal"] is True
    # The analysis labels the run so, from its MLflow params as from its summary.
    from qdray import analysis as qa

    runs = qa.with_budget_labels(qa.load_runs(cfg.tracking.experiment))
    assert runs["setting"].str.endswith("stopped at the goal").all()


def test_the_summary_file_names_the_runs_files_from_its_own_folder(
    workdir, tmp_path_factory, monkeypatch
):
    # As the Makefile runs: the summary, --out and the checkpoints given relative to the folder
    # the run starts in, the run's folder beside its summary.
    cfg = load_config(
        SMOKE,
        ["runtime.backend=local", "qdrl.max_env_steps=800", "tracking.enabled=false"]
        + ["checkpoint.dir=results/run/checkpoints"],
    )
    file = Path("results/run.json")
    options = RunOptions(quiet=True, summary_path=file, output_dir=Path("results/run"))
    summary = run_experiment(cfg, options)
    # In process: this machine's paths.
    assert Path(summary["checkpoint"]).is_absolute() and Path(summary["checkpoint"]).is_file()
    assert summary["coverage_map"] == str(workdir / "results" / "run" / "coverage.png")

    written = json.loads(file.read_text())
    assert written["coverage_map"] == "run/coverage.png"
    saved = Path(written["checkpoint"])
    assert not saved.is_absolute() and saved.parts[:2] == ("run", "checkpoints")
    assert saved.name == "checkpoint.pt"
    assert "mlflow_run_url" not in written and "mlflow_run_id" in written
    # Beside it, with tracking off too, its metric history: numbers and metric names alone,
    # nothing the committed results' check refuses.
    from results_test import machine_paths

    curves = Path("results/run.curves.csv")
    assert read_curves(file)["env_steps"] == [800]
    assert str(workdir) not in curves.read_text()
    assert not machine_paths("results/run.curves.csv", curves.read_text())

    # Read from another working folder, and after the results moved: the paths follow the file.
    elsewhere = tmp_path_factory.mktemp("elsewhere")
    monkeypatch.chdir(elsewhere)
    read = read_summary(workdir / file)
    assert read["checkpoint"] == summary["checkpoint"]
    assert read["coverage_map"] == summary["coverage_map"]
    moved = Path(shutil.move(workdir / "results", elsewhere / "moved"))
    read = read_summary(moved / "run.json")
    assert Path(read["checkpoint"]).is_file()
    assert read["coverage_map"] == str(moved / "run" / "coverage.png")
    assert read_curves(moved / "run.json")["env_steps"] == [800]  # it travels with its summary
    runs = load_summaries(moved)  # the analysis: the run's archive beside its coverage map
    assert runs.loc[0, "out_dir"] == str(moved / "run")
    assert len(archive_table(runs.iloc[0])) == summary["archive_size"]
