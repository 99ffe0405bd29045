"""The math of the evolution-strategy family, with no Ray and no environment in it.

- :func:`centered_ranks` and :func:`es_gradient`: the gradient estimate of Salimans et al. (2017),
  mirrored pairs and centred ranks, as the ME-ES code computes it (uber-research/
  Map-Elites-Evolutionary, ``es_modular/stats.py`` and ``es_modular/es.py``).
- :class:`NoiseTable`: one block of Gaussian noise that every worker builds from the same seed, so
  that a perturbation travels as one integer (its offset in the table).
- :class:`Adam`: the optimiser on the search distribution's mean, with the L2 term of the
  ES code added to the estimated gradient.
- :func:`novelty`: NS-ES's novelty (Conti et al. 2018): the mean distance of a behaviour to its
  k nearest neighbours in the archive, squared as the ME-ES code's ``bc_archive.py`` has it or
  Euclidean as the NS-ES code's.
- :class:`ObsStats`: the ME-ES code's running observation statistics (``RunningStat``).
- :class:`NSRAWeight`: NSRA-ES's adaptive weight between reward and novelty.
- :class:`Grid`: ME-ES's MAP-Elites grid over the outcome space (Colas et al. 2020).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree


def centered_ranks(x: np.ndarray) -> np.ndarray:
    """Ranks of every entry of ``x`` over the whole array, mapped linearly onto [-0.5, 0.5].

    The smallest entry gets -0.5 and the largest +0.5; ties are broken by position (as
    ``argsort`` orders them), as the ES code does. Shape and order are those of ``x``.
    """
    x = np.asarray(x)
    if x.size < 2:
        return np.zeros(x.shape)
    ranks = np.empty(x.size, dtype=np.float64)
    ranks[x.ravel().argsort(kind="stable")] = np.arange(x.size)
    return (ranks / (x.size - 1) - 0.5).reshape(x.shape)


class NoiseTable:
    """``size`` standard normal float32 numbers drawn from ``seed``; the perturbation at offset
    ``i`` of a ``dim``-parameter policy is ``table[i : i + dim]``.

    Every worker that builds a table from the same seed holds the same numbers, so only offsets
    travel between the driver and the workers.
    """

    def __init__(self, seed: int, size: int):
        if size < 1:
            raise ValueError(f"noise table size must be >= 1, got {size}")
        self.seed, self.size = int(seed), int(size)
        self.noise = np.random.default_rng(self.seed).standard_normal(self.size, dtype=np.float32)

    def get(self, offset: int, dim: int) -> np.ndarray:
        return self.noise[offset : offset + dim]

    def sample_offsets(self, rng: np.random.Generator, dim: int, n: int) -> np.ndarray:
        """``n`` offsets drawn uniformly among those that leave room for ``dim`` numbers."""
        if dim > self.size:
            raise ValueError(
                f"a policy of {dim} parameters does not fit a noise table of {self.size} numbers"
            )
        return rng.integers(0, self.size - dim + 1, size=n)

    def rows(self, offsets: np.ndarray, dim: int) -> np.ndarray:
        """``(len(offsets), dim)``: the perturbations at ``offsets``."""
        idx = np.asarray(offsets, dtype=np.int64)[:, None] + np.arange(dim)
        return self.noise[idx]


def es_gradient(
    weights: np.ndarray,
    offsets: np.ndarray,
    table: NoiseTable,
    dim: int,
    chunk: int = 500,
    divisor: str = "pairs",
) -> np.ndarray:
    """The ES estimate of the gradient of the expected (rank-transformed) fitness.

    Args:
        weights: ``(n, 2)`` the rank-transformed fitness of each mirrored pair, ``[:, 0]`` for
            ``theta + sigma eps`` and ``[:, 1]`` for ``theta - sigma eps``.
        offsets: ``(n,)`` each pair's offset in ``table``.
        table: the noise table.
        dim: number of parameters.
        chunk: pairs summed at a time (memory).
        divisor: ``"pairs"``, the sum over ``n`` (the ME-ES code's ``compute_grads``:
            ``grads /= len(fitness)``, ``fitness`` being ``(n, 2)``), or ``"episodes"``, over
            ``2 n`` (the NS-ES code's, the number of episodes).

    Returns:
        ``sum_i (w_i+ - w_i-) eps_i / n`` (or ``/ (2 n)``); sigma is left to the step size, as in
        both codes (the ME-ES code's ``divide_gradient_by_noise_std`` is False). The weight
        decay is added to this before Adam (:func:`ascent_update`), so the divisor sets how
        large the decay is beside the gradient: Adam's step does not cancel it.
    """
    if divisor not in ("pairs", "episodes"):
        raise ValueError(f"divisor: 'pairs' or 'episodes', got {divisor!r}")
    weights = np.asarray(weights, dtype=np.float64)
    if weights.ndim != 2 or weights.shape[1] != 2 or len(weights) != len(offsets):
        raise ValueError(f"weights: expected ({len(offsets)}, 2), got {weights.shape}")
    diff = (weights[:, 0] - weights[:, 1]).astype(np.float32)
    g = np.zeros(dim, dtype=np.float64)
    for a in range(0, len(offsets), chunk):
        g += diff[a : a + chunk] @ table.rows(offsets[a : a + chunk], dim)
    return g / (len(weights) if divisor == "pairs" else weights.size)


@dataclass
class Adam:
    """Adam on a flat parameter vector, as the ES code writes it: the step size carries both bias
    corrections, ``a = stepsize sqrt(1 - beta2^t) / (1 - beta1^t)``, and the step is
    ``-a m / (sqrt(v) + epsilon)`` for a gradient to descend."""

    dim: int
    stepsize: float = 0.01
    beta1: float = 0.9
    beta2: float = 0.999
    epsilon: float = 1e-8
    t: int = 0
    m: np.ndarray = field(default=None)  # type: ignore[assignment]
    v: np.ndarray = field(default=None)  # type: ignore[assignment]

    def __post_init__(self) -> None:
        if self.m is None:
            self.m = np.zeros(self.dim, dtype=np.float64)
        if self.v is None:
            self.v = np.zeros(self.dim, dtype=np.float64)

    def step(self, descent_grad: np.ndarray) -> np.ndarray:
        """The change to add to the parameters for ``descent_grad`` (a gradient to descend)."""
        self.t += 1
        a = self.stepsize * np.sqrt(1 - self.beta2**self.t) / (1 - self.beta1**self.t)
        self.m = self.beta1 * self.m + (1 - self.beta1) * descent_grad
        self.v = self.beta2 * self.v + (1 - self.beta2) * descent_grad * descent_grad
        return -a * self.m / (np.sqrt(self.v) + self.epsilon)

    def state_dict(self) -> dict:
        return {"t": self.t, "m": self.m.copy(), "v": self.v.copy()}

    def load_state_dict(self, state: dict) -> None:
        self.t, self.m, self.v = int(state["t"]), state["m"].copy(), state["v"].copy()


def ascent_update(
    theta: np.ndarray, gradient: np.ndarray, optimizer: Adam, l2coeff: float
) -> np.ndarray:
    """``theta`` after one step up ``gradient`` with weight decay: the optimiser descends
    ``-gradient + l2coeff theta``, as the ES code does."""
    return (theta + optimizer.step(-gradient + l2coeff * theta)).astype(theta.dtype)


def novelty(
    points: np.ndarray,
    archive: np.ndarray,
    k: int,
    squared: bool = False,
    skip_own: bool = False,
) -> np.ndarray:
    """Mean distance of each point to its ``k`` nearest archive points (``k`` clipped to the
    archive's size): Euclidean, as the NS-ES code computes it, or ``squared``, as the ME-ES code
    does (``bc_archive.py``'s ``compute_novelty``: ``(distances ** 2).mean(axis=1)`` over the
    ``min(k, size)`` nearest by Euclidean distance). ``(n, d)``, ``(m, d)`` -> ``(n,)``.

    ``skip_own``: a point whose nearest archive point is at distance 0 is the archive's own
    point, and that neighbour is left out (the mean is over the other ``min(k, size) - 1``),
    as ``compute_novelty`` does for a single point already in the archive (an ME-ES cell's
    elite). A point with no other neighbour left has no novelty: NaN."""
    points, archive = np.atleast_2d(points), np.atleast_2d(archive)
    if len(archive) == 0:
        return np.zeros(len(points))
    k = min(k, len(archive))
    dist, _ = cKDTree(archive).query(points, k=k)
    dist = np.asarray(dist, dtype=np.float64).reshape(len(points), k)
    dist = dist**2 if squared else dist
    if not skip_own:
        return dist.mean(axis=1)
    own = dist[:, 0] == 0
    with np.errstate(invalid="ignore", divide="ignore"):
        others = dist[:, 1:].sum(axis=1) / (k - 1)
    return np.where(own, others, dist.mean(axis=1))


class ObsStats:
    """Running observation statistics, as the ME-ES code keeps them (``es_modular/stats.py``,
    ``RunningStat`` with ``eps = 1e-2``): sums of the observations and of their squares and
    their count, starting from ``sum = 0``, ``sumsq = eps``, ``count = eps``, so that the
    first statistics are mean 0 and std 1; ``std = sqrt(max(sumsq / count - mean^2, 1e-2))``,
    at least 0.1. qdray sums in float64 (the code's float32 sums lose digits over millions of
    observations)."""

    def __init__(self, dim: int, eps: float = 1e-2):
        self.sum = np.zeros(dim, dtype=np.float64)
        self.sumsq = np.full(dim, eps, dtype=np.float64)
        self.count = float(eps)

    @property
    def mean(self) -> np.ndarray:
        return self.sum / self.count

    @property
    def std(self) -> np.ndarray:
        return np.sqrt(np.maximum(self.sumsq / self.count - np.square(self.mean), 1e-2))

    def increment(self, total: np.ndarray, total_sq: np.ndarray, count: float) -> None:
        """Adds observations' sum, sum of squares and count (``RunningStat.increment``)."""
        self.sum = self.sum + total
        self.sumsq = self.sumsq + total_sq
        self.count = self.count + float(count)

    def copy(self) -> ObsStats:
        out = ObsStats(len(self.sum))
        out.sum, out.sumsq, out.count = self.sum.copy(), self.sumsq.copy(), self.count
        return out

    def state_dict(self) -> dict:
        return {"sum": self.sum.copy(), "sumsq": self.sumsq.copy(), "count": self.count}

    def load_state_dict(self, state: dict) -> None:
        self.sum, self.sumsq = state["sum"].copy(), state["sumsq"].copy()
        self.count = float(state["count"])


def meta_population_probabilities(novelties: np.ndarray) -> np.ndarray:
    """NS-ES picks the meta-population member to update with probability proportional to its
    novelty; uniform when every novelty is zero."""
    n = np.asarray(novelties, dtype=np.float64)
    total = n.sum()
    return np.full(len(n), 1.0 / len(n)) if total <= 0 else n / total


@dataclass
class NSRAWeight:
    """NSRA-ES's weight ``w`` on the reward rank (``1 - w`` on the novelty rank), as the ME-ES
    code adapts it (the code that produced Table 2's NSRA-ES row; the NS-ES code has none).

    ``w`` starts at ``initial``. After each iteration, the updated mean's evaluation score is an
    improvement when it beats the best so far by more than ``increase_ratio`` of its magnitude
    (``score > best + |best| increase_ratio``): then ``best`` becomes that score, ``w`` goes up
    by ``delta`` and the count of iterations without improvement restarts. Otherwise the count
    goes up; once it reaches ``patience``, ``w`` goes down by ``delta`` and the count restarts.
    ``w`` stays in [0, 1].
    """

    initial: float = 0.5
    delta: float = 0.05
    patience: int = 20
    increase_ratio: float = 0.1
    w: float = field(default=None)  # type: ignore[assignment]
    best: float = -1e6  # the code's starting "last best performance"
    stagnation: int = 0

    def __post_init__(self) -> None:
        if self.w is None:
            self.w = self.initial

    def update(self, score: float) -> float:
        """Takes this iteration's score (the updated mean's evaluation); returns the new weight."""
        if score > self.best + abs(self.best) * self.increase_ratio:
            self.best = float(score)
            self.stagnation = 0
            self.w = min(1.0, self.w + self.delta)
        else:
            self.stagnation += 1
            if self.stagnation >= self.patience:
                self.w = max(0.0, self.w - self.delta)
                self.stagnation = 0
        return self.w

    def state_dict(self) -> dict:
        return {"w": self.w, "best": self.best, "stagnation": self.stagnation}

    def load_state_dict(self, state: dict) -> None:
        self.w, self.best, self.stagnation = state["w"], state["best"], state["stagnation"]


class Grid:
    """ME-ES's MAP-Elites grid: ``bins`` cells per outcome dimension over ``bounds``; each cell
    keeps its best policy (its elite) by fitness.

    Args:
        bounds: ``((low, high), ...)`` per outcome dimension; outcomes outside are clipped in.
        bins: cells per dimension.
    """

    def __init__(self, bounds, bins: int):
        self.low = np.array([b[0] for b in bounds], dtype=np.float64)
        self.high = np.array([b[1] for b in bounds], dtype=np.float64)
        self.bins = int(bins)
        self.elites: dict[int, dict] = {}

    def cell(self, outcome: np.ndarray) -> int:
        """The flat index of the cell holding ``outcome`` (row-major over the dimensions)."""
        rel = (np.asarray(outcome, dtype=np.float64) - self.low) / (self.high - self.low)
        idx = np.clip((rel * self.bins).astype(np.int64), 0, self.bins - 1)
        return int(np.ravel_multi_index(tuple(idx), (self.bins,) * len(idx)))

    def insert(self, outcome, fitness: float, params: np.ndarray, **extra) -> bool:
        """Puts the policy in its cell if the cell is empty or its elite is less fit; returns
        whether it went in."""
        c = self.cell(outcome)
        old = self.elites.get(c)
        if old is not None and old["fitness"] >= fitness:
            return False
        self.elites[c] = {
            "outcome": np.asarray(outcome, dtype=np.float64).copy(),
            "fitness": float(fitness),
            "params": np.asarray(params).copy(),
            **extra,
        }
        return True

    def __len__(self) -> int:
        return len(self.elites)

    def state_dict(self) -> dict:
        return {"elites": {c: dict(e) for c, e in self.elites.items()}}

    def load_state_dict(self, state: dict) -> None:
        self.elites = {int(c): dict(e) for c, e in state["elites"].items()}
