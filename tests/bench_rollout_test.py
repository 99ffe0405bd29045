import pytest
import torch

from qdray.bench.rollout import bench_rollout


def test_bench_rollout_reports_rates_and_split():
    threads = torch.get_num_threads()
    result = bench_rollout(n_envs=2, horizon=5, repeats=2)
    assert torch.get_num_threads() == threads  # restored
    assert (result["n_envs"], result["horizon"], result["repeats"]) == (2, 5, 2)
    for key in ("raw_steps_per_s_all", "worker_steps_per_s_all", "ratio_all"):
        assert len(result[key]) == 2 and all(x > 0 for x in result[key])
    assert result["raw_steps_per_s"] == max(result["raw_steps_per_s_all"])
    assert result["ratio"] == pytest.approx(
        result["worker_steps_per_s"] / result["raw_steps_per_s"]
    )
    assert 0 < result["policy_fraction"] + result["env_fraction"] <= 1


def test_bench_rollout_rejects_bad_sizes():
    with pytest.raises(ValueError, match="horizon"):
        bench_rollout(horizon=0)
