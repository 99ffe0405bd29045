import pytest
import torch

from qdray.bench.rollout import bench_rollout


def test_bench_rollout_reports_rates_and_split():
    threads = torch.get_num_threads()
    result = bench_rollout(n_envs=2, horizon=5, repeats=2)
    assert torch.get_num_threads() == threads  # restored
    assert (result["n_envs"], result["horizon"], result["repeats"]) == (2, 5, 2)
    for key in ("raw_steps_per_s_all", "worker_steps_per_s_all", "ratio_all"):
        assert len(result[key]) == 2  # one value per repeat
    assert result["raw_steps_per_s"] == max(result["raw_steps_per_s_all"])  # the best repeat
    # The split accounts for the worker's time: the policy and the env take a part each, and
    # the rest (the driver's bookkeeping) is not negative.
    assert 0 < result["policy_fraction"] < 1 and 0 < result["env_fraction"] < 1
    assert result["other_ms_per_step"] >= 0


def test_bench_rollout_rejects_bad_sizes():
    with pytest.raises(ValueError, match="horizon"):
        bench_rollout(horizon=0)
