"""Checkpoints: a run stopped and resumed ends where the same run without a stop ends."""

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import SMOKE, mlflow_client

from qdray.checkpoint import load_checkpoint, save_checkpoint
from qdray.cli import main

LOCAL = ["--local", "--set", "checkpoint.every=2"]


def test_resumed_run_matches_the_uninterrupted_one(workdir):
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
    full = json.loads((workdir / "full.json").read_text())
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
    resumed = json.loads((workdir / "resumed.json").read_text())
    assert resumed["mlflow_run_id"] == part["mlflow_run_id"]  # logged into the same run
    for key in (
        "env_steps",
        "best_return",
        "goal_reached_at",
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


def test_resume_of_nothing_is_a_clear_error(workdir, capsys):
    assert main(["resume", "no-such-run"]) == 2
    assert "neither a checkpoint folder nor an MLflow run id" in capsys.readouterr().err
