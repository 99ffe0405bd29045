"""A summary file names the run's files from its own folder and holds no link into the MLflow
store; reading it gives this machine's paths back, from any working folder. Beside it lies the
run's metric history, its curves file."""

import json
import os
from pathlib import Path

from qdray.summary import (
    MAX_ROWS,
    Curves,
    curves_path,
    from_file,
    read_curves,
    read_summary,
    relative_path,
    to_file,
    write_summary,
)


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


def _qd_rows():
    """Three QD-RL reports' (iteration, env steps, metrics): the first without the learner's
    losses, as the warm-up's; counters beyond %.6g's digits; a value of many digits."""
    return [
        (0, 800, {"gradient_steps": 0.0, "score/best": -0.781025123, "archive/size": 3.0}),
        (1, 1600, {"gradient_steps": 200.0, "score/best": -0.5, "q_mean/quality": 1 / 3}),
        (2, 123_456_789, {"gradient_steps": 1_234_567.0, "score/best": float("nan")}),
    ]


def test_the_curves_file_lies_beside_the_summary_a_row_an_iteration(tmp_path):
    curves = Curves()
    for iteration, steps, metrics in _qd_rows():
        curves.add(iteration, steps, metrics)
    summary = _summary(checkpoint=str(tmp_path / "out" / "run" / "c.pt"))
    write_summary(summary, tmp_path / "out" / "qd-td3-seed0.json", curves)
    path = tmp_path / "out" / "qd-td3-seed0.curves.csv"
    assert curves_path(tmp_path / "out" / "qd-td3-seed0.json") == path
    # The counters first, the metrics sorted; a whole number exact, others to 6 digits, a
    # metric an iteration did not log empty.
    assert path.read_text().splitlines() == [
        "iteration,env_steps,gradient_steps,archive/size,q_mean/quality,score/best",
        "0,800,0,3,,-0.781025",
        "1,1600,200,,0.333333,-0.5",
        "2,123456789,1234567,,,nan",
    ]
    read = read_curves(tmp_path / "out" / "qd-td3-seed0.json")  # found beside its summary
    assert read["env_steps"] == [800, 1600, 123_456_789]
    assert read["q_mean/quality"] == [None, 0.333333, None]
    # Numbers and metric names alone: no path of this machine, whatever the summary names.
    assert str(tmp_path) not in path.read_text() and "/tmp/" not in path.read_text()
    # A summary written without a history leaves the file beside it alone.
    write_summary(summary, tmp_path / "out" / "qd-td3-seed0.json")
    assert read_curves(path)["env_steps"] == [800, 1600, 123_456_789]


def test_an_es_runs_curves_have_no_gradient_steps(tmp_path):
    curves = Curves()
    curves.add(0, 30_000, {"return/best_so_far": -291.79, "archive/coverage": 0.04})
    curves.add(1, 40_000, {"es/theta_norm": 6.59172, "return/best_so_far": -291.79})
    header = curves.write(tmp_path / "es.curves.csv").read_text().splitlines()[0]
    assert header == "iteration,env_steps,archive/coverage,es/theta_norm,return/best_so_far"


def test_a_checkpointed_history_goes_on_as_the_straight_one(tmp_path):
    import torch

    straight, first = Curves(), Curves()
    for iteration, steps, metrics in _qd_rows():
        straight.add(iteration, steps, metrics)
    for iteration, steps, metrics in _qd_rows()[:2]:
        first.add(iteration, steps, metrics)
    torch.save({"curves": first.state_dict()}, tmp_path / "c.pt")  # as a checkpoint keeps it
    resumed = Curves()
    resumed.load_state_dict(torch.load(tmp_path / "c.pt", weights_only=False)["curves"])
    resumed.add(*_qd_rows()[2])
    a = straight.write(tmp_path / "a.csv").read_text()
    assert resumed.write(tmp_path / "b.csv").read_text() == a


def test_a_long_runs_file_keeps_every_kth_iteration_and_its_last(tmp_path):
    curves = Curves()
    for i in range(10_000):  # the paper's ANT-MAZE budget: 6e8 env steps, 60,000 an iteration
        curves.add(i, 60_000 * (i + 1), {"score/best": -i / 7})
    kept = [int(r["iteration"]) for r in curves.kept()]
    assert len(kept) <= MAX_ROWS and kept[0] == 0 and kept[-1] == 9_999
    assert set(kept[:-1]) == set(range(0, 10_000, 4))  # the least k that fits: 4
    read = read_curves(curves.write(tmp_path / "c.csv"))
    assert read["iteration"] == kept
    # Up to MAX_ROWS iterations, every one.
    curves.rows = curves.rows[:MAX_ROWS]
    assert len(curves.kept()) == MAX_ROWS
