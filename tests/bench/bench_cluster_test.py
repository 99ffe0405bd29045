"""The budget projection's arithmetic (the benchmarks themselves run in distributed_test)."""

import pytest

from qdray.bench.cluster import project_budget

ITERATION = {
    "n_actors": 20,
    "env_steps_per_iteration": 60_000,
    "gradient_steps_per_iteration": 300.0,
    "update_ms_per_gradient_step": 50.0,
    "rollout_core_s_per_env_step": 1 / 3000,  # 3000 env steps per second per core
    "archive_s": 0.5,
    "overhead_s": 1.5,
}


def test_rollouts_spread_over_all_cores_but_one_up_to_n():
    p = project_budget(ITERATION, cores=16)
    assert p["workers"] == 15
    assert p["rollout_s"] == pytest.approx(20.0 / 15, abs=1e-3)  # 60,000 steps = 20 core-seconds
    assert p["update_s"] == pytest.approx(15.0)
    assert p["iteration_s"] == pytest.approx(20 / 15 + 15 + 2, abs=1e-3)
    assert p["iterations"] == 10_000  # 6e8 / 60,000
    assert p["total_hours"] == pytest.approx(10_000 * (20 / 15 + 17) / 3600, abs=0.1)
    assert project_budget(ITERATION, cores=64)["workers"] == 20  # no more workers than actors
    assert project_budget(ITERATION, cores=1)["workers"] == 1


def test_a_gpu_replaces_the_update_time():
    cpu = project_budget(ITERATION, cores=16)
    gpu = project_budget(ITERATION, cores=16, gpu_ms_per_gradient_step=5.0)
    assert gpu["update_s"] == pytest.approx(1.5)
    assert cpu["iteration_s"] - gpu["iteration_s"] == pytest.approx(13.5, abs=1e-3)
