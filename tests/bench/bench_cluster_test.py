"""The budget projection's arithmetic (the benchmarks themselves run in distributed_test)."""

import pytest

from qdray.bench.cluster import RAY_OVERHEAD_S, project_budget

ITERATION = {
    "n_actors": 20,
    "env_steps_per_iteration": 60_000,
    "gradient_steps_per_iteration": 300.0,
    "update_ms_per_gradient_step": 50.0,
    "rollout_core_s_per_env_step": 1 / 3000,  # 3000 env steps per second per core
    "archive_s": 0.5,
    "overhead_s": 1.5,
}


def test_rollouts_last_as_long_as_the_busiest_workers_slice():
    p = project_budget(ITERATION, cores=16)
    # 15 workers for 20 actors: five play two, so the phase is two episodes of 3,000 steps (at
    # the generation's speed: no worker's was timed), not 60,000 steps spread over 15.
    assert p["workers"] == 15 and p["busiest_worker_actors"] == 2
    assert p["rollout_s"] == pytest.approx(2.0)
    assert p["update_s"] == pytest.approx(15.0)
    # Measured in process: Ray's overhead in place of the driver's own.
    assert p["overhead_s"] == RAY_OVERHEAD_S
    iteration_s = 2.0 + 15 + 0.5 + RAY_OVERHEAD_S
    assert p["iteration_s"] == pytest.approx(iteration_s, abs=1e-3)
    assert p["iterations"] == 10_000  # 6e8 / 60,000
    assert p["total_hours"] == pytest.approx(10_000 * iteration_s / 3600, abs=0.1)
    assert project_budget(ITERATION, cores=64)["workers"] == 20  # no more workers than actors
    assert project_budget(ITERATION, cores=1)["workers"] == 1


def test_a_gpu_replaces_the_update_time():
    cpu = project_budget(ITERATION, cores=16)
    gpu = project_budget(ITERATION, cores=16, gpu_ms_per_gradient_step=5.0)
    assert gpu["update_s"] == pytest.approx(1.5)
    assert cpu["iteration_s"] - gpu["iteration_s"] == pytest.approx(13.5, abs=1e-3)


#: `bench iteration` at toy sizes in process (what gpu-check's command line runs, smaller)
TOY = [
    "runtime.backend=local",
    "runtime.device=cpu",
    "env.max_episode_steps=20",
    "qdrl.gradient_steps_ratio=0.5",
    "td3.batch_size=8",
    "td3.actor_hidden=[8, 8]",
    "td3.critic_hidden=[8, 8]",
    "replay.capacity=1000",
    "archive.max_size=10",
]


def test_the_iteration_bench_records_what_ran_the_learners_step(monkeypatch, capsys):
    """iteration.json's learner_backend is the step that ran, and its fallback reason why:
    here "auto" without a compiler, the eager step."""
    from qdray import step
    from qdray.bench.cluster import bench_iteration

    reason = "no C++ compiler for torch.compile (test)"
    monkeypatch.setattr(step, "compile_unavailable", lambda device="cpu": reason)
    overrides = [*TOY, "runtime.learner_backend=auto"]
    result = bench_iteration(workers=1, iterations=1, n_actors=2, overrides=overrides)
    assert (result["learner_backend"], result["learner_fallback_reason"]) == ("eager", reason)
    assert f"qdray: the learner runs eagerly: {reason}" in capsys.readouterr().err
    eager = bench_iteration(workers=1, iterations=1, n_actors=2, overrides=TOY)  # the tests' own
    assert (eager["learner_backend"], eager["learner_fallback_reason"]) == ("eager", None)
