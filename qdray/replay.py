"""The replay buffer shared by the whole population: (s, a, o, r, s', terminated).

It stores outcomes rather than novelties, since novelty is computed afresh against the archive
whenever a batch is used. Only termination is stored: a truncated episode's last transition
bootstraps like any other.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np


class Batch(NamedTuple):
    """Transitions; every field's leading dims are the shape of the indices that chose them.

    Attributes:
        obs: `(..., obs_dim)` float32.
        actions: `(..., action_dim)` float32.
        outcomes: `(..., outcome_dim)` float32, the outcome after the transition (None from
            `ReplayBuffer.get(..., outcomes=False)`).
        rewards: `(...,)` float32.
        next_obs: `(..., obs_dim)` float32.
        terminated: `(...,)` bool.
    """

    obs: np.ndarray
    actions: np.ndarray
    outcomes: np.ndarray
    rewards: np.ndarray
    next_obs: np.ndarray
    terminated: np.ndarray


class ReplayBuffer:
    """A ring buffer of transitions: once full, new rows overwrite the oldest.

    Args:
        capacity: rows kept.
        obs_dim: observation size.
        action_dim: action size.
        outcome_dim: outcome size.
    """

    def __init__(self, capacity: int, obs_dim: int, action_dim: int, outcome_dim: int) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self.capacity = capacity
        self._shapes = {
            "obs": ((obs_dim,), np.float32),
            "actions": ((action_dim,), np.float32),
            "outcomes": ((outcome_dim,), np.float32),
            "rewards": ((), np.float32),
            "next_obs": ((obs_dim,), np.float32),
            "terminated": ((), np.bool_),
        }
        self._data = {
            name: np.zeros((capacity, *shape), dtype=dtype)
            for name, (shape, dtype) in self._shapes.items()
        }
        self._size = 0
        self._pos = 0

    def add(
        self,
        obs: np.ndarray,
        actions: np.ndarray,
        outcomes: np.ndarray,
        rewards: np.ndarray,
        next_obs: np.ndarray,
        terminated: np.ndarray,
    ) -> None:
        """Appends t transitions, overwriting the oldest rows when full.

        The result is the same as adding the rows one at a time: with t > capacity only the last
        capacity rows remain.

        Args:
            obs: `(t, obs_dim)`.
            actions: `(t, action_dim)`.
            outcomes: `(t, outcome_dim)`.
            rewards: `(t,)`.
            next_obs: `(t, obs_dim)`.
            terminated: `(t,)`.
        """
        fields = dict(
            obs=obs,
            actions=actions,
            outcomes=outcomes,
            rewards=rewards,
            next_obs=next_obs,
            terminated=terminated,
        )
        t = len(obs)
        for name, value in fields.items():
            expected = (t, *self._shapes[name][0])
            if np.shape(value) != expected:
                raise ValueError(f"{name} must have shape {expected}, got {np.shape(value)}")
        # Rows overwritten within this same call are skipped: numpy does not promise which of
        # repeated indices wins an assignment.
        skip = max(0, t - self.capacity)
        rows = (self._pos + np.arange(skip, t)) % self.capacity
        for name, value in fields.items():
            self._data[name][rows] = np.asarray(value)[skip:]
        self._pos = (self._pos + t) % self.capacity
        self._size = min(self._size + t, self.capacity)

    def __len__(self) -> int:
        return self._size

    def sample_indices(
        self, rng: np.random.Generator, n_batches: int, batch_size: int
    ) -> np.ndarray:
        """Draws row indices uniformly, with replacement, for several batches at once.

        Args:
            rng: the generator to draw from.
            n_batches: number of batches.
            batch_size: rows per batch.

        Returns:
            `(n_batches, batch_size)` int64, each in [0, len).
        """
        if self._size == 0:
            raise ValueError("cannot sample from an empty replay buffer")
        return rng.integers(0, self._size, size=(n_batches, batch_size), dtype=np.int64)

    def get(self, indices: np.ndarray, outcomes: bool = True) -> Batch:
        """The transitions at `indices` (any shape, each in [0, len)), as copies; with
        ``outcomes=False`` the batch's `outcomes` is None (the learner scores novelty by row,
        :meth:`outcomes`, and does not gather them)."""
        indices = np.asarray(indices, dtype=np.int64)
        return Batch(
            **{
                name: data[: self._size][indices] if outcomes or name != "outcomes" else None
                for name, data in self._data.items()
            }
        )

    def outcomes(self, indices: np.ndarray) -> np.ndarray:
        """The outcomes at `indices` alone (a copy), without gathering the other fields."""
        return self._data["outcomes"][: self._size][np.asarray(indices, dtype=np.int64)]

    def state_dict(self) -> dict[str, Any]:
        """The stored rows (copies) and the write position."""
        state: dict[str, Any] = {
            name: data[: self._size].copy() for name, data in self._data.items()
        }
        state["pos"] = self._pos
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restores what `state_dict` returned into a buffer of the same capacity and dims."""
        size = len(state["obs"])
        if size > self.capacity:
            raise ValueError(f"state holds {size} rows, capacity is {self.capacity}")
        for name, (shape, _) in self._shapes.items():
            if np.shape(state[name]) != (size, *shape):
                raise ValueError(
                    f"state[{name!r}] must have shape {(size, *shape)}, got {np.shape(state[name])}"
                )
        pos = int(state["pos"])
        # Rows fill from 0, so a buffer that is not full writes right after its last row.
        if not (0 <= pos < self.capacity) or (size < self.capacity and pos != size):
            raise ValueError(f"state['pos'] = {pos} does not fit {size} rows of {self.capacity}")
        for name, data in self._data.items():
            data[:size] = state[name]
        self._size = size
        self._pos = pos
