import numpy as np
import pytest

from qdray.replay import Batch, ReplayBuffer


def rows(start, t):
    """t transitions whose every field encodes its row number start, start + 1, ..."""
    ids = np.arange(start, start + t, dtype=np.float32)
    return dict(
        obs=np.stack([ids, ids + 0.5], axis=1),
        actions=np.stack([-ids], axis=1),
        outcomes=np.stack([ids, 2 * ids], axis=1),
        rewards=ids * 10,
        next_obs=np.stack([ids + 1, ids + 1.5], axis=1),
        terminated=ids % 2 == 1,
    )


def stored_ids(buffer):
    return buffer.get(np.arange(len(buffer))).obs[:, 0].tolist()


def make(capacity=5):
    return ReplayBuffer(capacity, obs_dim=2, action_dim=1, outcome_dim=2)


def test_wrap_around_overwrites_oldest_first():
    buffer = make()
    buffer.add(**rows(0, 3))
    assert len(buffer) == 3 and stored_ids(buffer) == [0, 1, 2]
    # 4 more: rows 3, 4 fill slots 3, 4; rows 5, 6 overwrite slots 0, 1 (the oldest).
    buffer.add(**rows(3, 4))
    assert len(buffer) == 5 and stored_ids(buffer) == [5, 6, 2, 3, 4]
    # Next write goes to slot 2.
    buffer.add(**rows(7, 1))
    assert stored_ids(buffer) == [5, 6, 7, 3, 4]


def test_add_more_than_capacity_keeps_the_last_rows():
    buffer = make()
    buffer.add(**rows(0, 2))
    # 12 rows into 5 slots from slot 2: as if added one by one, rows 9..13 remain, row 13 written
    # last at slot (2 + 11) % 5 = 3, so slots hold [10, 11, 12, 13, 9].
    buffer.add(**rows(2, 12))
    assert len(buffer) == 5 and stored_ids(buffer) == [10, 11, 12, 13, 9]
    # The write position moved on by 12: slot (2 + 12) % 5 = 4 is next.
    buffer.add(**rows(14, 1))
    assert stored_ids(buffer) == [10, 11, 12, 13, 14]


def test_get_shapes_and_dtypes():
    buffer = make()
    buffer.add(**rows(0, 4))
    batch = buffer.get(np.array([[0, 1, 2], [3, 3, 0]]))
    assert isinstance(batch, Batch)
    assert batch.obs.shape == (2, 3, 2) and batch.next_obs.shape == (2, 3, 2)
    assert batch.actions.shape == (2, 3, 1) and batch.outcomes.shape == (2, 3, 2)
    assert batch.rewards.shape == (2, 3) and batch.terminated.shape == (2, 3)
    assert batch.obs.dtype == np.float32 and batch.outcomes.dtype == np.float32
    assert batch.rewards.dtype == np.float32 and batch.terminated.dtype == bool
    # Row 3: reward 30, terminated (odd), outcome (3, 6).
    assert batch.rewards[1, 0] == 30 and batch.terminated[1, 0]
    np.testing.assert_array_equal(batch.outcomes[1, 0], [3, 6])
    with pytest.raises(IndexError):
        buffer.get(np.array([4]))  # slot 4 holds nothing yet
    # Without outcomes: the same rows, outcomes left out (the learner scores them by row).
    lean = buffer.get(np.array([[0, 1, 2], [3, 3, 0]]), outcomes=False)
    assert lean.outcomes is None
    for name in ("obs", "actions", "rewards", "next_obs", "terminated"):
        np.testing.assert_array_equal(getattr(lean, name), getattr(batch, name))


def test_sample_indices_cover_only_stored_rows():
    buffer = make(capacity=100)
    with pytest.raises(ValueError, match="empty"):
        buffer.sample_indices(np.random.default_rng(0), 2, 4)
    buffer.add(**rows(0, 7))
    indices = buffer.sample_indices(np.random.default_rng(0), 50, 64)
    assert indices.shape == (50, 64) and indices.dtype == np.int64
    # All of 0..6 drawn, nothing else.
    assert set(indices.ravel().tolist()) == set(range(7))


def test_bad_shapes_fail_loudly():
    buffer = make()
    bad = rows(0, 3)
    bad["rewards"] = bad["rewards"][:2]
    with pytest.raises(ValueError, match="rewards"):
        buffer.add(**bad)


@pytest.mark.parametrize("added", [3, 8])
def test_state_dict_round_trip(added):
    buffer = make()
    buffer.add(**rows(0, added))
    state = buffer.state_dict()
    # Only the stored part travels.
    assert len(state["obs"]) == min(added, 5)
    restored = make()
    restored.load_state_dict(state)
    for key, value in restored.state_dict().items():
        np.testing.assert_array_equal(value, state[key])
    # Both continue identically (same write position).
    buffer.add(**rows(100, 4))
    restored.add(**rows(100, 4))
    for key, value in restored.state_dict().items():
        np.testing.assert_array_equal(value, buffer.state_dict()[key])
