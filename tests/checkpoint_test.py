"""Checkpoints: a run stopped and resumed ends where the same run without a stop ends."""

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import SMOKE, assert_same_run, mlflow_client, with_store

from qdray.checkpoint import load_checkpoint, save_checkpoint
from qdray.cli import main
from qdray.summary import curves_path, read_curves, read_summary

LOCAL = ["--local", "--set", "checkpoint.every=2"]
# A test here whose run hangs fails after 10 minutes instead of holding up the ones after it.
pytestmark = pytest.mark.time_limit(600)


@pytest.mark.slow  # three runs end to end
def test_resumed_run_matches_the_uninterrupted_one(workdir_with_store):
    workdir = workdir_with_store
    assert (
        main(
            [
                "run",
                str(SMOKE),
                *LOCAL,
                "--max-env-steps",
                "8000",
                "--summary",
                "full.json",
                "--quiet",
            ]
        )
        == 0
    )
    assert (
        main(
            [
                "run",
                str(SMOKE),
                *LOCAL,
                "--max-env-steps",
                "4000",
                "--summary",
                "part.json",
                "--quiet",
            ]
        )
        == 0
    )
    part = json.loads((workdir / "part.json").read_text())
    full = read_summary(workdir / "full.json")  # its checkpoint as this machine's path
    # Resume by MLflow run id: the checkpoint folder is found through the run's tag.
    assert (
        main(
            [
                "resume",
                part["mlflow_run_id"],
                "--max-env-steps",
                "8000",
                "--summary",
                "resumed.json",
                "--quiet",
            ]
        )
        == 0
    )
    resumed = read_summary(workdir / "resumed.json")
    assert resumed["mlflow_run_id"] == part["mlflow_run_id"]  # logged into the same run
    for key in (
        "env_steps",
        "best_return",
        "goal_reached_at",
        "exploration_goal_reached_at",
        "iterations",
        "gradient_steps",
        "archive_size",
    ):
        assert resumed[key] == full[key], key
    a = load_checkpoint(Path(full["checkpoint"]).parent)["state"]
    b = load_checkpoint(Path(resumed["checkpoint"]).parent)["state"]
    np.testing.assert_array_equal(a["generation"]["params"], b["generation"]["params"])
    np.testing.assert_array_equal(
        a["archive"]["archive"]["outcomes"], b["archive"]["archive"]["outcomes"]
    )

    client = mlflow_client(workdir)
    steps = [m.step for m in client.get_metric_history(part["mlflow_run_id"], "archive/size")]
    assert max(steps) == resumed["env_steps"] and min(steps) < part["env_steps"]
    assert client.get_run(part["mlflow_run_id"]).info.status == "FINISHED"


def assert_same_curves(straight: Path, other: Path) -> None:
    """The curves file beside the summary ``other`` (a run stopped and resumed) holds the rows
    of the one beside ``straight`` (the same run without a stop): the same iterations, each
    once, the same metrics, the same values but the clock's (``time/*``)."""
    a, b = read_curves(straight), read_curves(other)
    assert list(b) == list(a)  # the same columns, in the same order
    assert b["iteration"] == list(range(len(b["iteration"])))  # from 0, each once
    for key in a:
        if not key.startswith("time/"):
            assert b[key] == pytest.approx(a[key], nan_ok=True), key


class _Stop(Exception):
    """Ends a run in process after an iteration it reported, as a kill would."""


def test_a_run_stopped_between_checkpoints_resumes_to_the_straight_runs_curves(workdir, capsys):
    """Its curves file has the whole history: the iterations up to the checkpoint from the
    checkpoint, the one played after it and before the stop once, played again. A checkpoint
    from before curves files gives the iterations from the resume on, and says so."""
    from qdray.config import load_config
    from qdray.experiment import RunOptions, run_experiment

    run = ["--local", "--quiet", "--set", "tracking.enabled=false", "--set", "checkpoint.every=2"]
    assert main(["run", str(SMOKE), *run, "--summary", "straight.json"]) == 0
    straight = read_curves(workdir / "straight.json")
    assert straight["iteration"] == [0, 1, 2, 3, 4]  # 4,000 steps of 800

    cfg = load_config(
        SMOKE, ["runtime.backend=local", "tracking.enabled=false", "checkpoint.every=2"]
    )
    cfg.checkpoint.dir = "stopped"

    def stop_after_3(report):
        if report.iteration == 3:  # reported, and its checkpoint (at 4) not yet written
            raise _Stop

    with pytest.raises(_Stop):
        run_experiment(cfg, RunOptions(quiet=True, on_report=stop_after_3))
    (folder,) = (workdir / "stopped").iterdir()
    assert load_checkpoint(folder)["state"]["counters"]["iteration"] == 2
    assert main(["resume", str(folder), "--quiet", "--summary", "resumed.json"]) == 0
    assert_same_curves(workdir / "straight.json", workdir / "resumed.json")
    assert curves_path(workdir / "resumed.json").read_text().count("\n") == 6  # header, 5 rows

    # A checkpoint that an older qdray wrote (at iteration 4), with no history in it, resumed
    # for one more iteration: a copy for each resume, which writes its checkpoints there.
    saved = load_checkpoint(folder)
    saved.pop("curves")
    for name in ("alone", "beside", "exported"):
        save_checkpoint(workdir / "older" / name, saved)

    def resume_older(name: str, summary: str) -> str:
        capsys.readouterr()
        older = ["resume", str(workdir / "older" / name), "--quiet", "--max-env-steps", "4800"]
        assert main([*older, "--summary", summary]) == 0
        return capsys.readouterr().err

    # No curves file beside its summary: the iterations from the resume on, and a line.
    assert "starts at iteration 5" in resume_older("alone", "alone.json")
    alone = read_curves(workdir / "alone.json")
    assert alone["iteration"] == [5]
    # The run's own curves file beside it: its rows up to the checkpoint, then the new ones.
    assert "keeps its rows up to" in resume_older("beside", "resumed.json")
    beside = read_curves(workdir / "resumed.json")
    assert beside["iteration"] == [0, 1, 2, 3, 4, 5]
    assert beside["score/best"] == straight["score/best"] + alone["score/best"]
    # One exported from MLflow (analysis/ant_probes.py): env steps first, no iteration column,
    # and rows past the checkpoint (a later run's), which are left out.
    import pandas as pd

    exported = pd.read_csv(curves_path(workdir / "straight.json")).drop(columns="iteration")
    extra = exported.tail(1).assign(env_steps=4800, **{"score/best": 99.0})
    pd.concat([exported, extra]).to_csv(workdir / "exported.curves.csv", index=False)
    assert "keeps its rows up to" in resume_older("exported", "exported.json")
    assert_same_curves(workdir / "resumed.json", workdir / "exported.json")


def test_a_checkpoint_is_written_whole_or_not_at_all(tmp_path, monkeypatch):
    save_checkpoint(tmp_path, {"a": 1})
    import torch

    def broken_save(obj, path):
        Path(path).write_bytes(b"half")
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", broken_save)
    with pytest.raises(OSError):
        save_checkpoint(tmp_path, {"a": 2})
    assert load_checkpoint(tmp_path) == {"a": 1}  # the previous checkpoint is intact


def test_a_resume_may_change_where_it_runs_and_nothing_else(workdir, capsys):
    """``qdray resume --set runtime.*`` goes on with the new value (a line says so, and the
    checkpoints from then on carry it); any other key is refused before anything runs."""
    run = ["--local", "--quiet", "--set", "tracking.enabled=false", "--set", "checkpoint.every=2"]
    run += ["--set", "checkpoint.dir=saved", "--set", "runtime.max_worker_restarts=3"]
    assert main(["run", str(SMOKE), *run]) == 0
    (folder,) = (workdir / "saved").iterdir()
    before = load_checkpoint(folder)
    capsys.readouterr()

    refused = ["resume", str(folder), "--set", "td3.lr=1e-2", "--summary", "refused.json"]
    assert main(refused) == 2
    assert "a resumed run may change only runtime.*" in capsys.readouterr().err
    assert not (workdir / "refused.json").exists()
    untouched = load_checkpoint(folder)
    assert untouched["config"] == before["config"]
    assert untouched["state"]["counters"] == before["state"]["counters"]

    more = ["--max-env-steps", "4800", "--set", "runtime.max_worker_restarts=5"]
    assert main(["resume", str(folder), *more, "--summary", "more.json"]) == 0
    assert "qdray: resumed with runtime.max_worker_restarts 3 -> 5" in capsys.readouterr().out
    after = load_checkpoint(folder)
    assert "max_worker_restarts = 5" in after["config"]
    assert "max_worker_restarts = 3" in before["config"]
    assert after["state"]["counters"]["iteration"] > before["state"]["counters"]["iteration"]


def test_resume_of_nothing_is_a_clear_error(workdir, capsys):
    assert main(["resume", "no-such-run"]) == 2
    assert "neither a checkpoint folder nor an MLflow run id" in capsys.readouterr().err


# The driver killed with SIGKILL after it logged iteration KILL_AT (flushed to the store) and
# before its next checkpoint: a deterministic point, not a race with a rollout.
KILL_AT = 5
_DIE_AFTER_LOGGING = f"""
import os, signal, sys
from qdray import tracking

log_iteration = tracking.Tracker.log_iteration

def log_then_die(self, env_steps, metrics, iteration):
    log_iteration(self, env_steps, metrics, iteration)
    if iteration == {KILL_AT}:
        self.flush()
        os.kill(os.getpid(), signal.SIGKILL)

tracking.Tracker.log_iteration = log_then_die
from qdray.cli import main
sys.exit(main(sys.argv[1:]))
"""


def _subprocess(args: list, cwd: Path, timeout: int = 300):
    """``args`` run in ``cwd`` with the tests' scrubbed environment, output captured."""
    import subprocess

    from conftest import scrubbed_environ

    return subprocess.run(
        [str(a) for a in args],
        cwd=cwd,
        env=scrubbed_environ(),
        capture_output=True,
        text=True,
        timeout=timeout,
    )


@pytest.mark.slow
def test_a_driver_killed_between_checkpoints_resumes_to_the_straight_run(tmp_path, _empty_store):
    import sys

    from conftest import BIN

    def call(cwd, *args):
        done = _subprocess(args, cwd)
        return done.returncode, done.stderr[-3000:]

    run = [str(SMOKE), "--local", "--quiet", "--max-env-steps", "8000", *LOCAL[1:]]
    straight_dir, killed_dir = tmp_path / "straight", tmp_path / "killed"
    for d in (straight_dir, killed_dir):
        d.mkdir()
        with_store(d, _empty_store)
    rc, err = call(straight_dir, BIN / "qdray", "run", *run, "--summary", "s.json")
    assert rc == 0, err
    rc, err = call(killed_dir, sys.executable, "-c", _DIE_AFTER_LOGGING, "run", *run)
    assert rc == -9, err
    (stopped,) = mlflow_client(killed_dir).search_runs(
        [mlflow_client(killed_dir).get_experiment_by_name("qdray-smoke").experiment_id]
    )
    assert stopped.info.status == "RUNNING"  # nobody ended it
    # Logged past the checkpoint it will resume from (iteration 4): iteration 5 is played again.
    assert stopped.data.metrics["iteration"] == KILL_AT

    resume = ["resume", stopped.info.run_id, "--quiet", "--summary", "r.json"]
    rc, err = call(killed_dir, BIN / "qdray", *resume)
    assert rc == 0, err
    a = json.loads((straight_dir / "s.json").read_text())
    b = json.loads((killed_dir / "r.json").read_text())
    assert b["mlflow_run_id"] == stopped.info.run_id
    assert_same_run((straight_dir, a), (killed_dir, b))
    assert_same_curves(straight_dir / "s.json", killed_dir / "r.json")  # with tracking on


_TERMINATE_AFTER_LOGGING = _DIE_AFTER_LOGGING.replace("signal.SIGKILL", "signal.SIGTERM")


@pytest.mark.slow
@pytest.mark.usefixtures("tmp_store")
@pytest.mark.parametrize(
    "where",
    [["--local"], ["--address", "local", "--set", "runtime.workers=1"]],
    ids=["in process", "on Ray"],
)
def test_a_driver_sent_sigterm_ends_its_mlflow_run_as_killed_and_names_its_checkpoint(
    tmp_path, where
):
    """``kill`` (SIGTERM) ends a run as Ctrl-C does: the MLflow run KILLED, not left RUNNING,
    and the line that says where its last checkpoint is; exit status 128 + 15. On an embedded
    Ray too, where ``ray.init`` sets a SIGTERM handler of its own (and Ray's C++ failure handler
    would abort the process 3 s into a graceful end): qdray's is the one that runs."""
    import subprocess
    import sys

    from conftest import scrubbed_environ

    run = ["run", str(SMOKE), *where, "--quiet", "--max-env-steps", "8000", *LOCAL[1:]]
    done = subprocess.run(
        [sys.executable, "-c", _TERMINATE_AFTER_LOGGING, *run],
        cwd=tmp_path,
        env=scrubbed_environ(),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 143, done.stderr[-3000:]
    assert "qdray: terminated (SIGTERM)" in done.stderr
    assert "its last checkpoint is in" in done.stderr
    assert "Aborted" not in done.stderr and "SIGTERM received" not in done.stderr
    client = mlflow_client(tmp_path)
    (stopped,) = client.search_runs([client.get_experiment_by_name("qdray-smoke").experiment_id])
    assert stopped.info.status == "KILLED"
    assert stopped.data.metrics["iteration"] == KILL_AT


@pytest.mark.slow  # runs through make, in subprocesses
@pytest.mark.time_limit(1200)  # its own calls may take 300 + 600 s
def test_make_point_maze_seeds_continues_a_killed_run_from_its_checkpoint(tmp_store):
    """``make point-maze-seeds`` run again after a run of it was killed: that run continues
    from its last checkpoint, in the same MLflow run, and the seeds not started start fresh."""
    import sys

    from conftest import BIN, ROOT

    for name in ("experiments", "analysis"):  # what the target reads, relative to its folder
        (tmp_store / name).symlink_to(ROOT / name)
    quick = ["--set", "qdrl.gradient_steps_ratio=0.1", "--set", "checkpoint.every=2"]
    # Seed 0 as the target starts it, killed after iteration 5: its last checkpoint is at 4.
    killed = _subprocess(
        [sys.executable, "-c", _DIE_AFTER_LOGGING, "run", "experiments/point_maze/qd-td3.toml"]
        + ["--seed", "0", "--quiet", "--local", "--max-env-steps", "6400", *quick]
        + ["--set", "checkpoint.dir=out/qd-td3-seed0/checkpoints"]
        + ["--summary", "out/qd-td3-seed0.json", "--out", "out/qd-td3-seed0"],
        tmp_store,
    )
    assert killed.returncode == -9, killed.stderr[-3000:]
    (stopped,) = mlflow_client(tmp_store).search_runs(
        [mlflow_client(tmp_store).get_experiment_by_name("qdray-point-maze").experiment_id]
    )
    assert not (tmp_store / "out" / "qd-td3-seed0.json").exists()

    make = ["make", "-s", "-f", ROOT / "Makefile", "-o", BIN / ".installed", "point-maze-seeds"]
    make += [f"VENV={BIN.parent}", "VARIANTS=qd-td3", "SEEDS=0 1", "JOBS=1", "OUT=out"]
    make += ["RUN_ARGS=--max-env-steps 800 " + " ".join(quick)]
    done = _subprocess(make, tmp_store, timeout=600)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    assert "qd-td3 seed 0: continuing from" in done.stdout
    out = tmp_store / "out"
    resumed = json.loads((out / "qd-td3-seed0.json").read_text())
    assert resumed["mlflow_run_id"] == stopped.info.run_id  # the killed run, continued
    assert resumed["env_steps"] >= 6400 and (out / "qd-td3-seed0" / "archive.csv").is_file()
    fresh = read_summary(out / "qd-td3-seed1.json")  # its checkpoint from out/
    assert fresh["mlflow_run_id"] != stopped.info.run_id and 800 <= fresh["env_steps"] < 6400
    # The fresh run keeps its checkpoints where a second call of the target looks for them.
    checkpoints = (out / "qd-td3-seed1" / "checkpoints").resolve()
    assert Path(fresh["checkpoint"]).resolve().parent.parent == checkpoints
    assert "qd-td3" in (out / "results.md").read_text()
