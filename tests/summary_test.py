"""A summary file names the run's files from its own folder and holds no link into the MLflow
store; reading it gives this machine's paths back, from any working folder."""

import json
import os
from pathlib import Path

from qdray.summary import from_file, read_summary, relative_path, to_file, write_summary


def _summary(**values):
    return {
        "env_steps": 800,
        "mlflow_run_id": "abc",
        "mlflow_run_url": "http://127.0.0.1:5000/#/experiments/1/runs/abc",
        "coverage_map": None,
        "checkpoint": None,
        **values,
    }


def test_a_path_is_written_from_the_summarys_folder(tmp_path):
    folder = tmp_path / "results" / "sweep"
    assert relative_path(folder / "run" / "coverage.png", folder) == "run/coverage.png"
    # Elsewhere under a shared folder: up, then down.
    assert relative_path(tmp_path / "checkpoints" / "a.pt", folder) == "../../checkpoints/a.pt"
    # Sharing the root alone: absolute, as bound to this machine either way.
    assert relative_path("/nowhere-else/a.pt", folder) == "/nowhere-else/a.pt"
    # An artifact on a tracking server is no path.
    uri = "mlflow-artifacts:/1/abc/artifacts/coverage.png"
    assert relative_path(uri, folder) == uri


def test_a_relative_path_given_is_from_the_working_folder(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert relative_path("out/run/coverage.png", "out") == "run/coverage.png"
    assert relative_path("out/run/coverage.png", tmp_path / "out") == "run/coverage.png"


def test_the_file_holds_relative_paths_and_no_run_page(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    run = tmp_path / "out" / "qd-td3-seed0"
    summary = _summary(
        coverage_map=str(run / "coverage.png"), checkpoint="out/qd-td3-seed0/checkpoints/c.pt"
    )
    written = write_summary(summary, Path("out") / "qd-td3-seed0.json")
    assert json.loads((tmp_path / "out" / "qd-td3-seed0.json").read_text()) == written
    assert written["coverage_map"] == "qd-td3-seed0/coverage.png"
    assert written["checkpoint"] == "qd-td3-seed0/checkpoints/c.pt"
    assert "mlflow_run_url" not in written and written["mlflow_run_id"] == "abc"
    assert summary["mlflow_run_url"]  # the summary given is left as it was
    # No path: none written.
    assert to_file(_summary(), tmp_path)["checkpoint"] is None


def test_a_reader_elsewhere_gets_this_machines_paths(tmp_path, monkeypatch):
    folder = tmp_path / "results"
    (folder / "run").mkdir(parents=True)
    file = folder / "s.json"
    file.write_text(json.dumps({"coverage_map": "run/coverage.png", "checkpoint": "../c/x.pt"}))
    for where in (tmp_path, folder / "run", Path("/")):
        monkeypatch.chdir(where)
        read = read_summary(file)
        assert read["coverage_map"] == str(folder / "run" / "coverage.png")
        assert read["checkpoint"] == str(tmp_path / "c" / "x.pt")
    # Read through a relative name of the file too.
    monkeypatch.chdir(tmp_path)
    assert read_summary(Path("results/s.json"))["checkpoint"] == str(tmp_path / "c" / "x.pt")


def test_an_older_summarys_paths_read_as_before(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    uri = "mlflow-artifacts:/1/abc/artifacts/coverage.png"
    # Absolute paths stay absolute, a URI as it is, in any summary.
    for summary in (
        {"checkpoint": "/machine/c.pt", "coverage_map": uri},
        _summary(checkpoint="/machine/c.pt", coverage_map=uri),
    ):
        read = from_file(summary, tmp_path / "results")
        assert (read["checkpoint"], read["coverage_map"]) == ("/machine/c.pt", uri)
    # An older qdray's (it wrote mlflow_run_url) relative paths are from where its run ran: the
    # working folder, or the folder given.
    older = _summary(coverage_map="results/run/coverage.png")
    assert from_file(older, tmp_path / "results")["coverage_map"] == str(
        tmp_path / "results" / "run" / "coverage.png"
    )
    root = tmp_path / "repo"
    read = from_file(older, root / "results", older_from=root)
    assert read["coverage_map"] == os.path.join(root, "results", "run", "coverage.png")
