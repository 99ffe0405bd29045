"""The learner benchmark counts the learner's matrix work as TD3's, reports every learner it
times, and loads an earlier commit's learner to time beside today's (the times themselves are
not asserted)."""

import sys

import numpy as np
import pytest

from qdray import td3
from qdray.bench import learner as learner_bench
from qdray.bench.learner import Shape, _matmul_gflop, _ours_call


def test_td3_at_loads_an_earlier_learner_that_trains():
    # The learner before the formulas of qdray/step.py (autograd, torch's Adam objects).
    old = learner_bench.td3_at("9a7dca4")
    assert old is not td3 and hasattr(old, "_ValueHead")
    call = _ours_call(Shape(4, 3, 2, (5, 7), batch_size=11), module=old)
    losses = call()
    assert np.isfinite(list(losses.values())).all()
    with pytest.raises(ValueError, match="--against nosuchcommit"):
        learner_bench.td3_at("nosuchcommit")


def _td3_multiply_adds(n, o, a, h1, h2, batch):
    """Multiply-adds of one critic step and half an actor step (policy delay 2) of ``n`` TD3
    actors, each on its own batch, with twin critics (o + a -> h1 -> h2 -> 1) and actors
    (o -> h1 -> h2 -> a), counted by hand. What it leaves out: gradients nobody needs (the
    inputs' at the first layers, and the critic's weights' in the actor step)."""
    rows = n * batch  # each actor's batch
    actor_fwd = rows * (o * h1 + h1 * h2 + h2 * a)
    critic_fwd = rows * (o * h1 + a * h1 + h1 * h2 + h2)  # one twin
    # Backward of one twin: the last two layers' input and weight gradients, the first's weights.
    critic_bwd = rows * (2 * h2 + 2 * h1 * h2 + (o + a) * h1)
    # Target actor; both target twins; both twins forward and backward.
    critic_step = actor_fwd + 2 * critic_fwd + 2 * critic_fwd + 2 * critic_bwd
    # Policy forward, Q1 forward, Q1 backward to the actions only, policy backward.
    q1_bwd = rows * (h2 + h1 * h2 + a * h1)
    actor_bwd = rows * (2 * h2 * a + 2 * h1 * h2 + o * h1)
    actor_step = actor_fwd + critic_fwd + q1_bwd + actor_bwd
    return critic_step + actor_step / 2


def test_bench_counts_the_learners_matrix_work_as_td3_by_hand():
    # Per-actor batches do N TD3 agents' matrix work, no more: what the speedup bound rests on.
    shape = Shape(n_actors=4, obs_dim=3, action_dim=2, hidden=(5, 7), batch_size=11)
    # One call is two gradient steps.
    gflop = _matmul_gflop(_ours_call(shape, batch_mode="per_actor")) / 2
    expected = 2 * _td3_multiply_adds(4, 3, 2, 5, 7, 11)
    assert gflop * 1e9 == pytest.approx(expected, rel=1e-12)
    gflop_shared = _matmul_gflop(_ours_call(shape, batch_mode="shared")) / 2
    assert gflop_shared * 1e9 < expected  # a shared batch lets the critics share their work


def test_bench_learner_reports_both_batch_modes_and_the_work(monkeypatch):
    monkeypatch.setattr(learner_bench, "SHAPES", {"tiny": Shape(4, 3, 2, (5, 7), batch_size=11)})
    row = learner_bench.bench_learner(
        steps=4, warmup=2, baseline=False, rounds=2, backend="eager", against="9a7dca4"
    )["tiny"]
    assert row["ms_per_step"] > 0 and row["ms_per_step_shared"] > 0
    assert row["backend"] == "eager" and "ms_per_step_eager" not in row  # eager is the one timed
    assert row["fallback_reason"] is None  # asked for, not fallen back to
    assert row["ms_per_step_against"] > 0 and row["against"] == "9a7dca4"
    assert row["gflop_per_step"] * 1e9 == pytest.approx(2 * _td3_multiply_adds(4, 3, 2, 5, 7, 11))
    assert row["sgemm_gflops"] > 0 and "speedup" not in row  # no baseline asked for
    # Timed under the learner's malloc settings, as a run's learner is (glibc on Linux).
    assert row["keep_freed_memory"] is sys.platform.startswith("linux")


def test_bench_learner_reports_the_step_that_ran_not_the_one_asked_for(monkeypatch):
    """A compile that fails at the first step under "auto" runs the eager step: learner.json's
    row says so, read after the timing, with the reason."""
    from qdray import step

    def broken(self, part, flags):
        def compiled(*args):
            raise RuntimeError("no kernels (test)")

        return compiled

    monkeypatch.setattr(step, "compile_unavailable", lambda device="cpu": None)
    monkeypatch.setattr(step.CompiledRunner, "_compiled_part", broken)
    monkeypatch.setattr(learner_bench, "SHAPES", {"tiny": Shape(4, 3, 2, (5, 7), batch_size=11)})
    row = learner_bench.bench_learner(steps=4, warmup=2, baseline=False, rounds=2)["tiny"]
    assert row["backend"] == "eager"
    assert row["fallback_reason"] == "torch.compile failed: RuntimeError: no kernels (test)"


def test_the_sb3_baseline_trains_and_leaves_no_log_folder(tmp_path, monkeypatch):
    pytest.importorskip("stable_baselines3")  # the bench extra
    import tempfile

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))  # where SB3 puts a default log folder
    monkeypatch.delenv("SB3_LOGDIR", raising=False)
    train = learner_bench._sb3_call(Shape(1, 3, 2, (5, 7), batch_size=11))
    train()
    assert not list(tmp_path.glob("SB3-*"))
