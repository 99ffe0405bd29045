"""QD-RL on Ray: one cluster for the module, the same run as in one process, resources that fit."""

import numpy as np
import pytest
import ray
from conftest import SMOKE

from qdray.config import ConfigError, load_config
from qdray.distributed import RayParts
from qdray.distributed.runtime import (
    actor_placements,
    actor_requests,
    parameter_server_gpus,
    plan_resources,
)
from qdray.loop import QDRL, RunSeeds, train

# Starts a Ray cluster or runs experiments end to end: `make test-fast` skips it.
pytestmark = pytest.mark.slow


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


def test_one_worker_on_ray_computes_what_one_process_computes():
    cfg = load_config(SMOKE, ["qdrl.max_env_steps=4000", "seed=5"])
    local, local_reports = _run(cfg)
    parts = RayParts(cfg, RunSeeds(cfg.seed))
    on_ray, ray_reports = _run(cfg, parts)
    assert len(ray_reports) == len(local_reports) >= 3
    assert _metrics(ray_reports) == _metrics(local_reports)
    np.testing.assert_array_equal(on_ray.generation_params(), local.generation_params())
    np.testing.assert_array_equal(on_ray.archive.outcomes, local.archive.outcomes)
    parts.shutdown()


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
    parts.shutdown()


@pytest.mark.parametrize("cpus, workers", [(2, 1), (2, 3), (1, 1), (16, 8)])
def test_resources_fit_the_cluster(cpus, workers):
    plan = plan_resources(cpus, workers)
    total = plan["parameter_server"] + plan["archive"] + workers * plan["worker"]
    assert total <= cpus + 1e-9
    assert min(plan.values()) > 0


def test_the_parameter_server_asks_for_a_gpu_when_there_is_one():
    assert parameter_server_gpus("auto", 0.0) == 0.0
    assert parameter_server_gpus("auto", 4.0) == 1.0
    assert parameter_server_gpus("cuda", 1.0) == 1.0
    assert parameter_server_gpus("cpu", 4.0) == 0.0
    with pytest.raises(ConfigError, match="has no GPU"):
        parameter_server_gpus("cuda", 0.0)


def test_in_a_member_s_placement_group_each_actor_starts_in_its_own_bundle(monkeypatch):
    cfg = load_config(SMOKE, ["runtime.workers=3", "runtime.cpus=4.75"])
    requests = actor_requests(cfg, {"CPU": 16.0})
    assert requests == [{"CPU": 1.0}, {"CPU": 0.25}, *[{"CPU": 1.0}] * 3]
    assert actor_requests(cfg, {"CPU": 16.0, "GPU": 2.0})[0] == {"CPU": 1.0, "GPU": 1.0}

    class Group:  # what ray.util.get_current_placement_group returns in a sweep's trial
        bundle_specs = [{"CPU": 0.25}, *requests]

    group = Group()
    monkeypatch.setattr("ray.util.get_current_placement_group", lambda: group)
    placed = [p["scheduling_strategy"] for p in actor_placements(requests)]
    assert [s.placement_group for s in placed] == [group] * 5
    assert [s.placement_group_bundle_index for s in placed] == [1, 2, 3, 4, 5]
    # A group of another shape: Ray puts each actor in any bundle with room.
    group.bundle_specs = [{"CPU": 0.25}, {"CPU": 4.75}]
    assert actor_placements(requests) == [{}] * 5
    # No group: the workers spread over the nodes.
    monkeypatch.setattr("ray.util.get_current_placement_group", lambda: None)
    assert actor_placements(requests) == [{}, {}, *[{"scheduling_strategy": "SPREAD"}] * 3]


def test_the_rollout_scaling_benchmark_times_both_worker_counts():
    from qdray.bench.cluster import bench_workers

    result = bench_workers(n_actors=4, horizon=20, repeats=1)
    assert result["env_steps"] == 4 * 20  # both worker counts played the whole generation
    assert len(result["one_worker_all_s"]) == len(result["two_workers_all_s"]) == 1
    assert result["one_worker_s"] == min(result["one_worker_all_s"])  # the best repeat
    assert ray.is_initialized()  # it used the module's cluster and left it running


def _kill_mid_iteration(cfg, kill_at: int):
    """Trains ``cfg`` on Ray; in iteration ``kill_at``, between the update and the evaluation,
    policy worker 0 is killed: its episodes of that phase run on the restarted worker. Returns
    the run, its reports, the parts and the workers found restarted after each phase."""
    parts = RayParts(cfg, RunSeeds(cfg.seed))
    algo = QDRL(cfg, parts)
    reports, restarted = [], []
    try:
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
    except BaseException:
        parts.shutdown()  # its actors would hold the module's CPUs
        raise
    return algo, reports, parts, restarted


def test_a_killed_policy_worker_changes_no_result_and_loses_no_episode():
    cfg = load_config(SMOKE, ["qdrl.max_env_steps=6000", "runtime.workers=2"])
    straight_parts = RayParts(cfg, RunSeeds(cfg.seed))
    straight, straight_reports = _run(cfg, straight_parts)
    straight_params, straight_outcomes = straight.generation_params(), straight.archive.outcomes
    straight_states = straight_parts.get(straight_parts.state_dict()["evaluators"])
    straight_parts.shutdown()  # the module's 2 CPUs hold one run's actors at a time
    killed, killed_reports, parts, restarted = _kill_mid_iteration(cfg, kill_at=2)
    assert restarted[1] == [0] and parts.worker_restarts == 1  # found in its phase, once
    assert _metrics(killed_reports) == _metrics(straight_reports)
    np.testing.assert_array_equal(killed.generation_params(), straight_params)
    np.testing.assert_array_equal(killed.archive.outcomes, straight_outcomes)
    buffer_size = ray.get(parts.learner.add.remote())  # adding nothing returns the size
    assert buffer_size == killed.env_steps == straight.env_steps  # nothing lost or doubled
    # A checkpoint taken after the restart holds the worker's state, not its seed's.
    assert parts.get(parts.state_dict()["evaluators"]) == straight_states
    parts.shutdown()


def test_a_worker_past_its_restarts_ends_the_run_naming_it():
    from qdray.loop import PartDied

    cfg = load_config(
        SMOKE, ["qdrl.max_env_steps=4000", "runtime.workers=2", "runtime.max_worker_restarts=0"]
    )
    with pytest.raises(PartDied, match=r"^policy worker 0 died and has no restart left") as err:
        _kill_mid_iteration(cfg, kill_at=1)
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

    def kill_once(self, worker, params, start, stop):
        calls.append(worker)
        if len(calls) == 5:  # worker 0 in iteration 2: a phase in flight on a dead worker
            ray.kill(self.evaluators[worker], no_restart=False)
        return evaluate(self, worker, params, start, stop)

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
def test_a_dead_archive_actor_ends_the_run_with_the_resume_command(tmp_path, monkeypatch, capsys):
    import re

    import qdray.distributed.runtime as runtime
    from qdray.cli import main

    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    select = runtime.RayParts.select
    calls = []

    def doomed(self, n):
        calls.append(n)
        if len(calls) == 3:  # iteration 3, after the checkpoint of iteration 2
            ray.kill(self.archive, no_restart=True)
        return select(self, n)

    monkeypatch.setattr(runtime.RayParts, "select", doomed)
    run = ["run", str(SMOKE), "--quiet", "--set", "checkpoint.every=2", "--summary", "s.json"]
    assert main(run) == 1
    (line,) = _qdray_lines(capsys.readouterr().err)
    found = re.fullmatch(
        r"qdray: error: the archive actor died; resume from its last checkpoint: "
        r"qdray resume (\S+)",
        line,
    )
    assert found, line
    monkeypatch.undo()
    monkeypatch.chdir(tmp_path)
    assert main(["resume", found.group(1), "--quiet", "--summary", "r.json"]) == 0
