"""QD-RL on Ray: one cluster for the module, the same run as in one process; a policy worker
killed, before its phase or in the middle of it, changes nothing; a dead archive actor's run
resumed ends where the straight run ends. (The runtime's arithmetic without Ray:
tests/distributed_pure_test.py.)"""

import json
import os
from types import SimpleNamespace

import numpy as np
import pytest
import ray
from conftest import SMOKE, assert_same_run, with_store

from qdray.config import load_config
from qdray.distributed import RayParts
from qdray.loop import QDRL, RunSeeds, train

# Starts a Ray cluster or runs experiments end to end: `make test-fast` skips it. Every test's
# actors are killed when it ends, passed or failed (they would hold the module's 2 CPUs, and the
# next test would wait for them for ever), and a test that hangs fails after 10 minutes.
pytestmark = [
    pytest.mark.slow,
    pytest.mark.time_limit(600),
    pytest.mark.usefixtures("shut_down_parts"),
]


@pytest.fixture(scope="module", autouse=True)
def cluster():
    if ray.is_initialized():
        ray.shutdown()
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


def _metrics(reports):
    return [{k: v for k, v in r.metrics.items() if not k.startswith("time/")} for r in reports]


def _run(cfg, parts=None):
    reports = []
    algo = train(QDRL(cfg, parts), cfg.qdrl.max_env_steps, reports.append)
    return algo, reports


@pytest.mark.parametrize("warm_up", [[], ["rollout.warmup_rounds=2"]], ids=["", "warm-up"])
def test_one_worker_on_ray_computes_what_one_process_computes(warm_up):
    cfg = load_config(SMOKE, ["qdrl.max_env_steps=4000", "seed=5", *warm_up])
    local, local_reports = _run(cfg)
    parts = RayParts(cfg, RunSeeds(cfg.seed))
    on_ray, ray_reports = _run(cfg, parts)
    assert len(ray_reports) == len(local_reports) >= 3
    assert _metrics(ray_reports) == _metrics(local_reports)
    np.testing.assert_array_equal(on_ray.generation_params(), local.generation_params())
    np.testing.assert_array_equal(on_ray.archive.outcomes, local.archive.outcomes)


def test_two_workers_split_the_generation():
    cfg = load_config(SMOKE, ["qdrl.max_env_steps=2400", "runtime.workers=2"])
    parts = RayParts(cfg, RunSeeds(cfg.seed))
    algo, reports = _run(cfg, parts)
    assert algo.env_steps >= 2400
    assert reports[-1].metrics["archive/size"] >= 1
    # Both workers played: each returns its own slice's episodes.
    transitions, scored, stats = algo.evaluate(algo.generation)
    lengths = [len(s.lengths) for s in ray.get(scored)]
    assert lengths == [2, 2]


def test_the_rollout_scaling_benchmark_times_both_worker_counts():
    from qdray.bench.cluster import bench_workers

    result = bench_workers(n_actors=4, horizon=20, repeats=1)
    assert result["env_steps"] == 4 * 20  # both worker counts played the whole generation
    assert len(result["one_worker_all_s"]) == len(result["two_workers_all_s"]) == 1
    assert result["one_worker_s"] == min(result["one_worker_all_s"])  # the best repeat
    assert ray.is_initialized()  # it used the module's cluster and left it running


#: The run whose policy worker 0 is killed in iteration 2, and that run without the kill.
KILL_CFG = ["qdrl.max_env_steps=6000", "runtime.workers=2"]


@pytest.fixture(scope="module")
def straight_run():
    """:data:`KILL_CFG`'s run on Ray, no worker killed: its metrics, its last generation's
    parameters, its archive's outcomes, its env steps and its workers' random states."""
    cfg = load_config(SMOKE, KILL_CFG)
    parts = RayParts(cfg, RunSeeds(cfg.seed))
    try:
        algo, reports = _run(cfg, parts)
        return SimpleNamespace(
            metrics=_metrics(reports),
            params=algo.generation_params(),
            outcomes=algo.archive.outcomes,
            env_steps=algo.env_steps,
            worker_states=parts.get(parts.state_dict()["evaluators"]),
        )
    finally:
        parts.shutdown()  # the module's 2 CPUs hold one run's actors at a time


def _train_watching_restarts(cfg, kill_at: int | None = None):
    """Trains ``cfg`` on Ray; in iteration ``kill_at``, between the update and the evaluation,
    policy worker 0 is killed: its episodes of that phase run on the restarted worker. Returns
    the run, its reports, the parts and the workers found restarted after each phase."""
    parts = RayParts(cfg, RunSeeds(cfg.seed))
    algo = QDRL(cfg, parts)
    reports, restarted = [], []
    train(algo, 1, reports.append)  # the initial episodes
    while algo.env_steps < cfg.qdrl.max_env_steps:
        algo.iteration += 1
        generation, losses = algo.update(algo.select())
        if algo.iteration == kill_at:
            ray.kill(parts.evaluators[0], no_restart=False)
        transitions, scored, stats = algo.evaluate(generation)
        statuses, stats = algo.store(generation, transitions, scored, stats)
        reports.append(algo.report(statuses, stats, losses, 0.0))
        restarted.append(parts.restarts())
    return algo, reports, parts, restarted


def _assert_the_straight_run(straight, killed, reports, parts):
    """The killed run computed what the straight run computed, and played each episode once."""
    assert _metrics(reports) == straight.metrics
    np.testing.assert_array_equal(killed.generation_params(), straight.params)
    np.testing.assert_array_equal(killed.archive.outcomes, straight.outcomes)
    buffer_size = ray.get(parts.learner.add.remote())  # adding nothing returns the size
    assert buffer_size == killed.env_steps == straight.env_steps  # nothing lost or doubled
    # A checkpoint taken after the restart holds the worker's state, not its seed's.
    assert parts.get(parts.state_dict()["evaluators"]) == straight.worker_states


def test_a_killed_policy_worker_changes_no_result_and_loses_no_episode(straight_run):
    cfg = load_config(SMOKE, KILL_CFG)
    killed, reports, parts, restarted = _train_watching_restarts(cfg, kill_at=2)
    assert restarted[1] == [0] and parts.worker_restarts == 1  # found in its phase, once
    _assert_the_straight_run(straight_run, killed, reports, parts)


def _worker_that_dies_in_its_phase(phase: int, seed: np.random.SeedSequence, marker: str):
    """A policy worker class whose incarnation with rollout seed ``seed`` kills its own process
    (SIGKILL) in its ``phase``-th phase (1: the initial episodes), after playing that phase's
    episodes and before returning them: the task is running when the worker dies. Once: the
    worker that creates ``marker`` (holding its process id) dies; the restarted worker plays
    the phase again and lives. Defined here, it travels to the workers by value."""
    import signal

    from qdray.distributed.runtime import _PolicyWorker

    doomed_seed = (seed.entropy, seed.spawn_key)

    class DiesInItsPhase(_PolicyWorker):
        def __init__(self, cfg, num_envs, seed):
            super().__init__(cfg, num_envs, seed)
            self._doomed = (seed.entropy, seed.spawn_key) == doomed_seed
            self._phases = 0

        def evaluate(self, params, start, stop, random_actions=None):
            played = super().evaluate(params, start, stop, random_actions)
            self._phases += 1
            if self._doomed and self._phases == phase:
                try:
                    fd = os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
                except FileExistsError:  # an incarnation of this worker died here already
                    return played
                os.write(fd, str(os.getpid()).encode())
                os.close(fd)
                os.kill(os.getpid(), signal.SIGKILL)
            return played

    return ray.remote(DiesInItsPhase)


def test_a_policy_worker_killed_in_the_middle_of_its_phase_changes_no_result(
    straight_run, tmp_path, monkeypatch
):
    import qdray.distributed.runtime as runtime

    cfg = load_config(SMOKE, KILL_CFG)
    marker = tmp_path / "killed"
    worker_0 = RunSeeds(cfg.seed).rollout(2)[0]
    # Worker 0 dies in iteration 2's phase (its third: the initial episodes, iterations 1, 2).
    monkeypatch.setattr(
        runtime, "PolicyWorker", _worker_that_dies_in_its_phase(3, worker_0, str(marker))
    )
    killed, reports, parts, restarted = _train_watching_restarts(cfg)
    assert marker.is_file(), "worker 0 never reached its third phase"
    # Iteration 2's episodes of worker 0 came from another process than the one killed.
    assert restarted[1] == [0] and parts.worker_restarts == 1
    assert parts._where[0][1] != int(marker.read_text())
    _assert_the_straight_run(straight_run, killed, reports, parts)


def test_a_worker_past_its_restarts_ends_the_run_naming_it():
    from qdray.report import PartDied

    cfg = load_config(
        SMOKE, ["qdrl.max_env_steps=4000", "runtime.workers=2", "runtime.max_worker_restarts=0"]
    )
    with pytest.raises(PartDied, match=r"^policy worker 0 died and has no restart left") as err:
        _train_watching_restarts(cfg, kill_at=1)
    assert "runtime.max_worker_restarts = 0" in str(err.value) and "\n" not in str(err.value)


@pytest.mark.usefixtures("tmp_store")
def test_a_restart_is_a_line_and_a_metric_of_the_run(tmp_path, monkeypatch, capsys):
    from conftest import mlflow_client

    import qdray.distributed.runtime as runtime
    from qdray.cli import main

    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    evaluate = runtime.RayParts.evaluate
    calls = []

    def kill_once(self, worker, params, start, stop, random_actions=None):
        calls.append(worker)
        if len(calls) == 5:  # worker 0 in iteration 2: a phase in flight on a dead worker
            ray.kill(self.evaluators[worker], no_restart=False)
        return evaluate(self, worker, params, start, stop, random_actions)

    monkeypatch.setattr(runtime.RayParts, "evaluate", kill_once)
    args = ["run", str(SMOKE), "--quiet", "--set", "runtime.workers=2", "--summary", "s.json"]
    assert main(args) == 0
    err = capsys.readouterr().err
    assert err.count("policy worker 0 died and was restarted (1 of") == 1, err
    client = mlflow_client(tmp_path)
    (run,) = client.search_runs([client.get_experiment_by_name("qdray-smoke").experiment_id])
    restarts = client.get_metric_history(run.info.run_id, "runtime/worker_restarts")
    assert [m.value for m in sorted(restarts, key=lambda m: m.step)][:2] == [0.0, 0.0]
    assert run.data.metrics["runtime/worker_restarts"] == 1.0


def _qdray_lines(err: str) -> list[str]:
    """What qdray itself printed (not MLflow's or Ray's log lines)."""
    return [line for line in err.splitlines() if line.startswith("qdray:")]


@pytest.mark.usefixtures("tmp_store")
def test_a_dead_parameter_server_ends_the_run_with_a_clear_error(tmp_path, monkeypatch, capsys):
    from qdray.cli import main

    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    import qdray.distributed.runtime as runtime

    original = runtime.RayParts.__init__

    def doomed(self, cfg, seeds):
        original(self, cfg, seeds)
        ray.kill(self.learner, no_restart=True)

    monkeypatch.setattr(runtime.RayParts, "__init__", doomed)
    rc = main(["run", str(SMOKE), "--max-env-steps", "2400", "--quiet"])
    assert rc == 1
    err = capsys.readouterr().err
    assert _qdray_lines(err) == ["qdray: error: the parameter server died"], err


@pytest.mark.usefixtures("tmp_store")
def test_a_dead_archive_actor_s_run_resumes_to_the_straight_run(
    tmp_path, _empty_store, monkeypatch, capsys
):
    import re

    import qdray.distributed.runtime as runtime
    from qdray.cli import main

    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    run = ["run", str(SMOKE), "--quiet", "--set", "checkpoint.every=2", "--summary", "s.json"]
    straight_dir = tmp_path / "straight"
    straight_dir.mkdir()
    monkeypatch.chdir(with_store(straight_dir, _empty_store))
    assert main(run) == 0
    capsys.readouterr()

    monkeypatch.chdir(tmp_path)
    select = runtime.RayParts.select
    calls = []

    def doomed(self, n):
        calls.append(n)
        if len(calls) == 3:  # iteration 3, after the checkpoint of iteration 2
            ray.kill(self.archive, no_restart=True)
        return select(self, n)

    with monkeypatch.context() as patch:
        patch.setattr(runtime.RayParts, "select", doomed)
        assert main(run) == 1
    (line,) = _qdray_lines(capsys.readouterr().err)
    found = re.fullmatch(
        r"qdray: error: the archive actor died; resume from its last checkpoint: "
        r"qdray resume (\S+)",
        line,
    )
    assert found, line
    assert main(["resume", found.group(1), "--quiet", "--summary", "r.json"]) == 0
    straight = json.loads((straight_dir / "s.json").read_text())
    resumed = json.loads((tmp_path / "r.json").read_text())
    # The same summary, the same metrics at the same steps (iteration 3 logged once).
    assert_same_run((straight_dir, straight), (tmp_path, resumed))
