"""The ES family on Ray: one worker and two give the run of the process itself, a worker killed in
the middle of its task gives the same run, and a whole run goes through the command line with its
MLflow record."""

from __future__ import annotations

import json
import os
import subprocess

import numpy as np
import pytest
from conftest import BIN, ROOT, mlflow_client, scrubbed_environ

from qdray.config import load_config
from qdray.es.algorithms import ESRun, train_es
from qdray.summary import read_summary

pytestmark = [pytest.mark.slow, pytest.mark.time_limit(600)]


@pytest.fixture(scope="module")
def kill_marker(tmp_path_factory):
    """A Ray cluster whose workers read QDRAY_TEST_KILL_ES_WORKER: a worker dies once in its next
    task when the marker file is missing (the restarted one finds it and lives)."""
    import ray

    marker = tmp_path_factory.mktemp("es-kill") / "killed"
    marker.touch()
    os.environ["QDRAY_TEST_KILL_ES_WORKER"] = str(marker)
    ray.init(num_cpus=2, include_dashboard=False)
    try:
        yield marker
    finally:
        ray.shutdown()
        del os.environ["QDRAY_TEST_KILL_ES_WORKER"]


def _cfg(variant: str, workers: int, backend: str = "ray"):
    return load_config(
        ROOT / "experiments" / "point_maze" / f"{variant}.toml",
        [
            f"runtime.backend={backend}",
            f"runtime.workers={workers}",
            "runtime.cpus=2",
            "tracking.enabled=false",
            "es.pairs=60",
            "es.batch_pairs=20",
            "es.eval_episodes=4",
            "es.meta_population=3",
        ],
    )


def _run(cfg, iterations: int = 3):
    from qdray.es.distributed import ESRayParts

    parts = ESRayParts(cfg) if cfg.runtime.backend == "ray" else None
    try:
        algo = ESRun(cfg, parts)
        train_es(algo, 10**12, lambda r: r.iteration >= iterations)
        restarts = parts.restarts() if parts else []
        return algo, restarts
    finally:
        if parts:
            parts.shutdown()


@pytest.mark.parametrize("variant", ["ns-es", "me-es-explore-exploit"])
def test_one_worker_two_workers_and_the_process_give_the_same_run(kill_marker, variant):
    here, _ = _run(_cfg(variant, 1, backend="local"))
    for workers in (1, 2):
        there, restarts = _run(_cfg(variant, workers))
        assert restarts == []
        np.testing.assert_array_equal(np.stack(there.members), np.stack(here.members))
        np.testing.assert_array_equal(there._archive(), here._archive())
        assert there.env_steps == here.env_steps


def test_a_worker_killed_in_the_middle_of_its_task_gives_the_same_run(kill_marker):
    straight, _ = _run(_cfg("nsr-es", 2))
    kill_marker.unlink()  # armed: the next worker to get a task dies inside it
    killed, restarts = _run(_cfg("nsr-es", 2))
    assert kill_marker.exists(), "no worker died"
    assert len(restarts) == 1
    np.testing.assert_array_equal(np.stack(killed.members), np.stack(straight.members))
    np.testing.assert_array_equal(killed._archive(), straight._archive())


def test_an_es_run_from_the_command_line_records_like_qd_td3(workdir_with_store, tmp_path):
    summary = tmp_path / "summary.json"
    out = subprocess.run(
        [
            str(BIN / "qdray"),
            "run",
            str(ROOT / "experiments" / "point_maze" / "me-es-explore.toml"),
            "--local",
            "--max-env-steps",
            "200000",
            "--set",
            "es.pairs=100",
            "--set",
            "es.batch_pairs=50",
            "--set",
            "checkpoint.every=2",
            "--summary",
            str(summary),
        ],
        cwd=workdir_with_store,
        env=scrubbed_environ(),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    s = json.loads(summary.read_text())
    assert s["variant"] == "me-es-explore" and s["env_steps"] >= 200_000
    assert s["gradient_steps"] == 0 and s["archive_size"] >= 1
    assert 0 < s["archive_coverage"] <= 1 and np.isfinite(s["best_score"])
    client = mlflow_client(workdir_with_store)
    run = client.get_run(s["mlflow_run_id"])
    assert run.info.status == "FINISHED"
    keys = set(run.data.metrics)
    assert {"score/best_so_far", "es/grid_cells", "time/rollout_s", "archive/coverage"} <= keys
    artifacts = {a.path for a in client.list_artifacts(s["mlflow_run_id"])}
    assert {"archive.csv", "coverage.png"} <= artifacts
    # Resumed once finished, the run plays no more and says what it said, in every number.
    again = tmp_path / "again.json"
    finished = read_summary(summary)
    resumed = subprocess.run(
        [str(BIN / "qdray"), "resume", os.path.dirname(finished["checkpoint"])]
        + ["--quiet", "--summary", str(again)],
        cwd=workdir_with_store,
        env=scrubbed_environ(),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    after = read_summary(again)
    assert after["mlflow_run_id"] == finished["mlflow_run_id"]  # the same run, not a new one
    assert after["wall_s"] >= finished["wall_s"]
    assert {k: v for k, v in after.items() if k != "wall_s"} == {
        k: v for k, v in finished.items() if k != "wall_s"
    }


def test_the_kill_hook_lets_exactly_one_of_many_callers_die(tmp_path):
    # Two workers that take their tasks at the same moment once both found the marker missing
    # and both died; creating it with O_EXCL lets one caller, and only one, through.
    from concurrent.futures import ThreadPoolExecutor

    from qdray.es.distributed import _first_to_create

    marker = str(tmp_path / "killed")
    with ThreadPoolExecutor(8) as pool:
        firsts = list(pool.map(lambda _: _first_to_create(marker), range(64)))
    assert firsts.count(True) == 1 and os.path.exists(marker)
