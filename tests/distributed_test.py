"""QD-RL on Ray: one cluster for the module, the same run as in one process, resources that fit."""

import numpy as np
import pytest
import ray
from conftest import SMOKE

from qdray.config import ConfigError, load_config
from qdray.distributed import RayParts
from qdray.distributed.runtime import parameter_server_gpus, plan_resources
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


def test_the_rollout_scaling_benchmark_times_both_worker_counts():
    from qdray.bench.cluster import bench_workers

    result = bench_workers(n_actors=4, horizon=20, repeats=1)
    assert result["env_steps"] == 4 * 20  # both worker counts played the whole generation
    assert len(result["one_worker_all_s"]) == len(result["two_workers_all_s"]) == 1
    assert result["one_worker_s"] == min(result["one_worker_all_s"])  # the best repeat
    assert ray.is_initialized()  # it used the module's cluster and left it running


def test_a_killed_policy_worker_is_restarted_and_its_episodes_played_again():
    cfg = load_config(SMOKE, ["qdrl.max_env_steps=4000", "runtime.workers=2"])
    parts = RayParts(cfg, RunSeeds(cfg.seed))
    algo = QDRL(cfg, parts)
    train(algo, 1600)  # the initial episodes and an iteration
    before = algo.env_steps
    generation = algo.select()
    generation, losses = algo.update(generation)
    transitions, scored, stats = algo.evaluate(generation)
    victim = parts.evaluators[0]
    ray.kill(victim, no_restart=False)  # mid-iteration: its rollout is in flight or queued
    statuses, stats = algo.store(generation, transitions, scored, stats)
    assert len(stats.scored_returns) == cfg.qdrl.n_actors  # every actor's episode came back
    assert algo.env_steps > before
    algo.iteration += 1
    train(algo, 4000)
    assert algo.env_steps >= 4000
    buffer_size = ray.get(parts.learner.add.remote())  # adding nothing returns the size
    assert buffer_size == algo.env_steps  # nothing lost, nothing stored twice
    parts.shutdown()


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
    assert "a Ray actor of the run failed" in err
