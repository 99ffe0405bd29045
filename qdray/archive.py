"""The archive of actors and the novelty of outcomes (paper Appendix B).

The archive keeps, per member, the actor's flat parameters, its quality (the discounted return the
selection ranks), its undiscounted episode return, its final outcome, the iteration that wrote it
and a unique id. An outcome farther than `threshold` from every member is added; a closer one
replaces its nearest member only when its quality is higher. When full, the oldest member goes.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

# Rows allocated on first use; storage then doubles, so a small archive of a large actor stays
# small (an ANT-MAZE actor has about 75k parameters).
_INITIAL_CAPACITY = 64


def novelty(points: np.ndarray, reference: np.ndarray, k: int) -> np.ndarray:
    """Mean squared Euclidean distance of each point to its k nearest reference points.

    Args:
        points: `(n, d)`.
        reference: `(m, d)`, e.g. the archive's outcomes.
        k: number of neighbours; clipped to m.

    Returns:
        `(n,)` float64; zeros when the reference is empty.
    """
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    points = np.asarray(points, dtype=np.float64)
    reference = np.asarray(reference, dtype=np.float64)
    if points.ndim != 2 or reference.ndim != 2 or points.shape[1] != reference.shape[1]:
        raise ValueError(
            f"points (n, d) and reference (m, d) must share d, got {points.shape} and "
            f"{reference.shape}"
        )
    if len(reference) == 0:
        return np.zeros(len(points))
    k = min(k, len(reference))
    # A list k always gives (n, k) distances, also for k == 1.
    distances, _ = cKDTree(reference).query(points, k=list(range(1, k + 1)), workers=-1)
    return np.mean(np.square(distances), axis=1)


class AddStatus(enum.IntEnum):
    """What `Archive.add` did with a candidate."""

    NOT_ADDED = 0
    NEW = 1
    IMPROVE_EXISTING = 2


@dataclass
class ArchiveConfig:
    """Archive settings; defaults are the paper's POINT-MAZE values (Table 3)."""

    max_size: int = field(
        default=10000,
        metadata={"help": "members kept; when full, adding a new one drops the oldest"},
    )
    threshold: float = field(
        default=1e-4, metadata={"help": "an outcome farther than this from every member is new"}
    )
    k: int = field(default=10, metadata={"help": "neighbours in the novelty of a member"})


class Archive:
    """Stores actors by outcome; see the module docstring for the rules.

    Members live in rows 0..len-1 of the storage, in no particular order; `ids` tells their age.

    Args:
        config: size, acceptance threshold and novelty k.
        outcome_dim: size of an outcome.
        param_dim: size of an actor's flat parameter vector.
    """

    def __init__(self, config: ArchiveConfig, outcome_dim: int, param_dim: int) -> None:
        if config.max_size < 1:
            raise ValueError(f"ArchiveConfig.max_size must be >= 1, got {config.max_size}")
        if config.threshold < 0:
            raise ValueError(f"ArchiveConfig.threshold must be >= 0, got {config.threshold}")
        if config.k < 1:
            raise ValueError(f"ArchiveConfig.k must be >= 1, got {config.k}")
        if outcome_dim < 1 or param_dim < 1:
            raise ValueError(
                f"outcome_dim and param_dim must be >= 1, got {outcome_dim} and {param_dim}"
            )
        self.config = config
        self.outcome_dim = outcome_dim
        self.param_dim = param_dim
        self._size = 0
        self._next_id = 0
        self._allocate(0)

    def _allocate(self, capacity: int) -> None:
        """Sets the storage to `capacity` rows, keeping the members."""
        old = getattr(self, "_params", None)
        fields = {
            "_params": ((self.param_dim,), np.float32),
            "_outcomes": ((self.outcome_dim,), np.float64),
            "_quality": ((), np.float64),
            "_returns": ((), np.float64),
            "_iterations": ((), np.int64),
            "_ids": ((), np.int64),
        }
        for name, (shape, dtype) in fields.items():
            array = np.empty((capacity, *shape), dtype=dtype)
            if old is not None:
                array[: self._size] = getattr(self, name)[: self._size]
            setattr(self, name, array)

    def _write(
        self,
        row: int,
        params: np.ndarray,
        quality: float,
        episode_return: float,
        outcome: np.ndarray,
        iteration: int,
    ) -> None:
        self._params[row] = params
        self._outcomes[row] = outcome
        self._quality[row] = quality
        self._returns[row] = episode_return
        self._iterations[row] = iteration
        self._ids[row] = self._next_id
        self._next_id += 1

    def add(
        self,
        params: np.ndarray,
        quality: float,
        episode_return: float,
        outcome: np.ndarray,
        iteration: int,
    ) -> AddStatus:
        """Offers one actor to the archive.

        Args:
            params: flat actor parameters, `(param_dim,)`.
            quality: the value selection ranks (the discounted return); decides replacements.
            episode_return: undiscounted return, kept for reporting.
            outcome: final outcome, `(outcome_dim,)`.
            iteration: the iteration that produced the actor.

        Returns:
            NEW (added; the oldest member was dropped if the archive was full), IMPROVE_EXISTING
            (replaced its nearest member, whose quality was lower) or NOT_ADDED.
        """
        params = np.asarray(params)
        outcome = np.asarray(outcome, dtype=np.float64)
        if params.shape != (self.param_dim,):
            raise ValueError(f"params must have shape {(self.param_dim,)}, got {params.shape}")
        if outcome.shape != (self.outcome_dim,):
            raise ValueError(f"outcome must have shape {(self.outcome_dim,)}, got {outcome.shape}")
        if self._size > 0:
            diff = self._outcomes[: self._size] - outcome
            squared = np.einsum("ij,ij->i", diff, diff)
            nearest = int(np.argmin(squared))
            if np.sqrt(squared[nearest]) <= self.config.threshold:
                if quality > self._quality[nearest]:
                    self._write(nearest, params, quality, episode_return, outcome, iteration)
                    return AddStatus.IMPROVE_EXISTING
                return AddStatus.NOT_ADDED
        if self._size == self.config.max_size:
            # FIFO: the new member takes the row of the one written longest ago.
            row = int(np.argmin(self._ids[: self._size]))
        else:
            if self._size == len(self._params):
                self._allocate(min(max(2 * self._size, _INITIAL_CAPACITY), self.config.max_size))
            row = self._size
            self._size += 1
        self._write(row, params, quality, episode_return, outcome, iteration)
        return AddStatus.NEW

    def add_batch(
        self,
        params: np.ndarray,
        quality: np.ndarray,
        episode_return: np.ndarray,
        outcomes: np.ndarray,
        iteration: int,
    ) -> list[AddStatus]:
        """Offers several actors in turn; each sees the archive the previous ones left.

        Args:
            params: `(n, param_dim)`.
            quality: `(n,)`.
            episode_return: `(n,)`.
            outcomes: `(n, outcome_dim)`.
            iteration: the iteration that produced them.

        Returns:
            One status per actor, in order.
        """
        n = len(params)
        if not len(quality) == len(episode_return) == len(outcomes) == n:
            raise ValueError(
                "params, quality, episode_return and outcomes must have the same length, got "
                f"{n}, {len(quality)}, {len(episode_return)} and {len(outcomes)}"
            )
        return [
            self.add(params[i], float(quality[i]), float(episode_return[i]), outcomes[i], iteration)
            for i in range(n)
        ]

    def __len__(self) -> int:
        return self._size

    def _view(self, array: np.ndarray) -> np.ndarray:
        """The members' rows of `array`, read-only so that callers cannot corrupt the archive."""
        view = array[: self._size]
        view.flags.writeable = False
        return view

    @property
    def outcomes(self) -> np.ndarray:
        """`(len, outcome_dim)` float64, read-only."""
        return self._view(self._outcomes)

    @property
    def quality(self) -> np.ndarray:
        """`(len,)` float64, read-only."""
        return self._view(self._quality)

    @property
    def episode_returns(self) -> np.ndarray:
        """`(len,)` float64, read-only."""
        return self._view(self._returns)

    @property
    def iterations(self) -> np.ndarray:
        """`(len,)` int64, read-only."""
        return self._view(self._iterations)

    @property
    def ids(self) -> np.ndarray:
        """`(len,)` int64, read-only; larger means written later."""
        return self._view(self._ids)

    def params(self, indices: np.ndarray) -> np.ndarray:
        """Copies of the members' flat parameters.

        Args:
            indices: rows, `(len(indices),)`, each in [0, len).

        Returns:
            `(len(indices), param_dim)` float32.
        """
        return self._params[: self._size][np.asarray(indices, dtype=np.int64)]

    def member_novelty(self) -> np.ndarray:
        """Novelty of each member against the others: mean squared distance to its k nearest.

        Returns:
            `(len,)` float64; zeros for a single member.
        """
        if self._size <= 1:
            return np.zeros(self._size)
        k = min(self.config.k, self._size - 1)
        outcomes = self._outcomes[: self._size]
        # Neighbour 1 is the member itself (or a duplicate at distance 0, which is the same).
        distances, _ = cKDTree(outcomes).query(outcomes, k=list(range(2, k + 2)), workers=-1)
        return np.mean(np.square(distances), axis=1)

    def state_dict(self) -> dict[str, Any]:
        """The archive as plain numpy arrays and ints (copies)."""
        return {
            "params": self._params[: self._size].copy(),
            "outcomes": self._outcomes[: self._size].copy(),
            "quality": self._quality[: self._size].copy(),
            "episode_returns": self._returns[: self._size].copy(),
            "iterations": self._iterations[: self._size].copy(),
            "ids": self._ids[: self._size].copy(),
            "next_id": self._next_id,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restores what `state_dict` returned; the config stays this archive's own."""
        size = len(state["ids"])
        expected = {
            "params": (size, self.param_dim),
            "outcomes": (size, self.outcome_dim),
            "quality": (size,),
            "episode_returns": (size,),
            "iterations": (size,),
            "ids": (size,),
        }
        for key, shape in expected.items():
            if np.shape(state[key]) != shape:
                raise ValueError(
                    f"state[{key!r}] must have shape {shape}, got {np.shape(state[key])}"
                )
        if size > self.config.max_size:
            raise ValueError(f"state holds {size} members, max_size is {self.config.max_size}")
        self._size = 0
        self._allocate(max(size, min(_INITIAL_CAPACITY, self.config.max_size)))
        self._size = size
        self._params[:size] = state["params"]
        self._outcomes[:size] = state["outcomes"]
        self._quality[:size] = state["quality"]
        self._returns[:size] = state["episode_returns"]
        self._iterations[:size] = state["iterations"]
        self._ids[:size] = state["ids"]
        self._next_id = int(state["next_id"])


class VisitedCells:
    """Outcomes seen in the evaluation episodes, one per cell of a grid: a reference set for the
    novelty reward of visited states (qdray's ``qdrl.novelty_reference = "visited"``).

    The paper scores a transition's outcome against the archive's final outcomes. Against this
    set instead, a state's novelty is how far it lies from everywhere the population has been, so
    the heavily trodden start corridor earns little and the frontier of the explored region
    earns most (QD-PG, the paper's successor, keeps a comparable archive of visited states). The
    first outcome seen in each cell of side ``cell`` represents it; the set only grows. A cell
    counts once however often it is visited, so a policy parked in a cell of its own is paid for
    every step there (the replay-buffer reference, ``"buffer"``, counts every visit).

    Args:
        cell: side of a grid cell, in outcome units (> 0).
        outcome_dim: outcome size.
    """

    def __init__(self, cell: float, outcome_dim: int) -> None:
        if not cell > 0:
            raise ValueError(f"cell must be > 0, got {cell}")
        self.cell = float(cell)
        self._keys = np.zeros((0, outcome_dim), np.int64)  # one row per visited cell
        self._points = np.zeros((0, outcome_dim), np.float32)

    def __len__(self) -> int:
        return len(self._points)

    @property
    def points(self) -> np.ndarray:
        """``(m, d)`` one outcome per visited cell (a read-only view)."""
        view = self._points.view()
        view.flags.writeable = False
        return view

    def add(self, outcomes: np.ndarray) -> int:
        """Adds the outcomes whose cells are new (the first of each); returns how many."""
        outcomes = np.asarray(outcomes, dtype=np.float32)
        if outcomes.ndim != 2 or outcomes.shape[1] != self._keys.shape[1]:
            raise ValueError(
                f"outcomes must have shape (t, {self._keys.shape[1]}), got {outcomes.shape}"
            )
        keys = np.floor(outcomes / self.cell).astype(np.int64)
        keys, first = np.unique(keys, axis=0, return_index=True)
        if len(self._keys):
            merged = np.concatenate([self._keys, keys])
            _, index, counts = np.unique(merged, axis=0, return_index=True, return_counts=True)
            fresh = index[(counts == 1) & (index >= len(self._keys))] - len(self._keys)
            keys, first = keys[fresh], first[fresh]
        if len(keys) == 0:
            return 0
        order = np.argsort(first, kind="stable")  # keep the points in the order they came
        self._points = np.concatenate([self._points, outcomes[first[order]]])
        self._keys = np.concatenate([self._keys, keys[order]])
        return len(keys)

    def state_dict(self) -> dict[str, Any]:
        """The points (a copy) and the cell side; the cells' keys follow from the points."""
        return {"cell": self.cell, "points": self._points.copy()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if float(state["cell"]) != self.cell:
            raise ValueError(f"state has cells of {state['cell']}, this set {self.cell}")
        self._points = np.asarray(state["points"], np.float32).copy()
        self._keys = np.floor(self._points / self.cell).astype(np.int64)
