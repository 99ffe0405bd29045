"""Selection: how each generation is picked from the archive and who trains in which role.

- :func:`selection_scores`: each member's two criteria, quality (its return) and novelty (the
  mean squared distance of its final outcome to its k nearest neighbours among the other
  members, :meth:`qdray.archive.Archive.member_novelty`);
- :func:`nondominated_fronts` and :func:`select_generation`: N members from the Pareto fronts of
  those scores, as Appendix B of the paper describes;
- :func:`deal_roles`: which selected member trains for quality and which for diversity.

Every score column is maximised. q dominates p when q is at least as good in every column and
better in one; equal points therefore share a front.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from qdray.td3 import DIVERSITY, QUALITY

if TYPE_CHECKING:
    from qdray.archive import Archive

# The general path compares this many candidates at a time, holding at most this many pairs.
_CANDIDATES_PER_CHUNK = 256
_PAIRS_PER_CHUNK = 1_000_000


def _first_front_2d(first: np.ndarray, second: np.ndarray) -> np.ndarray:
    """Mask of the non-dominated points among points sorted by (first, second) descending.

    In that order only an earlier point can dominate a later one, and an earlier point that is not
    equal to p dominates p exactly when its second score is >= p's. So a run of equal points is
    non-dominated when every point before the run has a smaller second score.

    Args:
        first: `(r,)` first scores, non-increasing.
        second: `(r,)` second scores, non-increasing where `first` ties.

    Returns:
        `(r,)` bool.
    """
    run_start = np.ones(len(first), dtype=bool)
    run_start[1:] = (first[1:] != first[:-1]) | (second[1:] != second[:-1])
    best_before = np.empty(len(second))
    best_before[0] = -np.inf
    np.maximum.accumulate(second[:-1], out=best_before[1:])
    starts = np.flatnonzero(run_start)
    run_of = np.cumsum(run_start) - 1
    return (best_before[starts] < second[starts])[run_of]


def _dominated_by(points: np.ndarray, others: np.ndarray) -> np.ndarray:
    """Whether some row of `others` `(f, m)` dominates each row of `points` `(c, m)`.

    Columns are compared one at a time on `(c, f)` arrays, and `others` in chunks, so at most
    `_PAIRS_PER_CHUNK` pairs are held at once.

    Returns:
        `(c,)` bool.
    """
    dominated = np.zeros(len(points), dtype=bool)
    step = max(1, _PAIRS_PER_CHUNK // max(len(points), 1))
    for begin in range(0, len(others), step):
        chunk = others[begin : begin + step]
        at_least = np.ones((len(points), len(chunk)), dtype=bool)
        better = np.zeros((len(points), len(chunk)), dtype=bool)
        for j in range(points.shape[1]):
            at_least &= chunk[None, :, j] >= points[:, j, None]
            better |= chunk[None, :, j] > points[:, j, None]
        dominated |= np.any(at_least & better, axis=1)
    return dominated


def _first_front_general(scores: np.ndarray) -> np.ndarray:
    """Mask of the non-dominated points among points sorted lexicographically, descending.

    In that order a dominating point comes first, and whoever dominates p is itself dominated by,
    or is, a non-dominated point. So the points are taken a chunk at a time in order: a chunk's
    survivors of the comparison within the chunk are front members, and they strike out every
    later point they dominate. The cost is (points x front size), not points squared, and a long
    chain of fronts costs a few vectorised passes per front.

    Args:
        scores: `(r, m)`, rows in descending lexicographic order.

    Returns:
        `(r,)` bool.
    """
    front = np.zeros(len(scores), dtype=bool)
    # Not yet taken as a candidate and not known to be dominated.
    open_ = np.ones(len(scores), dtype=bool)
    while True:
        waiting = np.flatnonzero(open_)
        if len(waiting) == 0:
            return front
        chunk, later = waiting[:_CANDIDATES_PER_CHUNK], waiting[_CANDIDATES_PER_CHUNK:]
        members = chunk[~_dominated_by(scores[chunk], scores[chunk])]
        front[members] = True
        open_[chunk] = False
        open_[later[_dominated_by(scores[later], scores[members])]] = False


def nondominated_fronts(scores: np.ndarray, max_count: int | None = None) -> list[np.ndarray]:
    """Splits points into successive non-dominated fronts, every column maximised.

    Args:
        scores: `(n, m)`, finite.
        max_count: stop once the fronts returned hold at least this many points (all fronts when
            None).

    Returns:
        The fronts, best first, each an int64 array of row indices sorted ascending.
    """
    scores = np.asarray(scores, dtype=np.float64)
    if scores.ndim != 2 or scores.shape[1] < 1:
        raise ValueError(f"scores must have shape (n, m) with m >= 1, got {scores.shape}")
    if not np.all(np.isfinite(scores)):
        raise ValueError("scores must be finite")
    if max_count is not None and max_count < 0:
        raise ValueError(f"max_count must be >= 0 or None, got {max_count}")
    n, m = scores.shape
    target = n if max_count is None else min(max_count, n)
    # Sorted once, descending lexicographically (column 0 first); removing a front keeps the rest
    # sorted, and in this order no point is dominated by a later one.
    remaining = np.lexsort(-scores[:, ::-1].T)
    fronts: list[np.ndarray] = []
    covered = 0
    while covered < target:
        if m == 2:
            # A single sweep with a running maximum.
            front_mask = _first_front_2d(scores[remaining, 0], scores[remaining, 1])
        else:
            front_mask = _first_front_general(scores[remaining])
        fronts.append(np.sort(remaining[front_mask]).astype(np.int64))
        covered += len(fronts[-1])
        remaining = remaining[~front_mask]
    return fronts


def _take_by_fronts(fronts: list[np.ndarray], count: int, rng: np.random.Generator) -> np.ndarray:
    """Whole fronts, best first, until `count` are taken; the last front needed is sampled."""
    taken = []
    for front in fronts:
        if count <= 0:
            break
        if len(front) <= count:
            taken.append(front)
        else:
            taken.append(rng.choice(front, size=count, replace=False))
        count -= len(taken[-1])
    return np.concatenate(taken) if taken else np.zeros(0, dtype=np.int64)


def select_generation(scores: np.ndarray, n_select: int, rng: np.random.Generator) -> np.ndarray:
    """Picks `n_select` rows by Pareto fronts, in a random order.

    Whole fronts are taken, best first, until `n_select` rows are chosen, sampling uniformly
    without replacement inside the last front needed. With fewer rows than `n_select`, every row
    is taken, then the selection starts again from the best front, as often as needed. The result
    is shuffled, so that roles dealt by position do not always go to the best front.

    Args:
        scores: `(n, m)`, every column maximised, n >= 1.
        n_select: number of rows to choose.
        rng: the generator for the sampling and the shuffle.

    Returns:
        `(n_select,)` int64 row indices.
    """
    scores = np.asarray(scores)
    if n_select < 0:
        raise ValueError(f"n_select must be >= 0, got {n_select}")
    if n_select == 0:
        return np.zeros(0, dtype=np.int64)
    n = len(scores)
    if n == 0:
        raise ValueError("cannot select from an empty set of scores")
    fronts = nondominated_fronts(scores, max_count=None if n_select >= n else n_select)
    repeats, rest = divmod(n_select, n)
    chosen = [np.concatenate(fronts)] * repeats + [_take_by_fronts(fronts, rest, rng)]
    return rng.permutation(np.concatenate(chosen).astype(np.int64))


def selection_scores(archive: Archive) -> np.ndarray:
    """``(n, 2)``: each member's (quality, novelty), the two criteria of the Pareto selection."""
    return np.stack([archive.quality, archive.member_novelty()], axis=1)


def deal_roles(
    how: str,
    chosen: np.ndarray,
    scores: np.ndarray,
    roles: np.ndarray,
    rng: np.random.Generator,
) -> np.ndarray:
    """The selected members in the order that gives position ``j`` the member training in role
    ``roles[j]`` (``qdrl.role_assignment``).

    The paper trains one half of the selection for quality and the other half for diversity, so
    the rules that are partitions (``PARTITION_RULES``: every selected member trains in exactly
    one role) are the paper's; which member goes to which half it leaves open:

    - ``"random"``: ``chosen`` as the selection shuffled it;
    - ``"novelty_half"``: the DIVERSITY positions get the most novel members, the QUALITY
      positions the rest, in ``chosen``'s order.

    qdray's extensions, not partitions (a member may train in both roles, another in none):

    - ``"by_novelty"``: the DIVERSITY positions get the most novel members, the QUALITY positions
      members drawn at random from all of the chosen;
    - ``"by_score"``: each role's positions get the members best at it, quality or novelty; a
      member best at both trains in both, and a member best at neither is then left out.

    Dealt at random, a member at the edge of the explored region goes to a quality actor half
    the time, whose gradient takes it back to the reward's dead end, and a diversity actor often
    starts from a quality-trained policy that heads there (docs/results-history.md, "Which
    member gets which role"). Ties go to the first in ``chosen``'s order.

    Args:
        how: one of ``ROLE_ASSIGNMENTS``.
        chosen: ``(n,)`` archive rows.
        scores: ``(n, 2)`` their (quality, novelty).
        roles: ``(n,)`` the role of each position.
        rng: draws the quality actors' members for ``"by_novelty"``.
    """
    if how == "random":
        return chosen

    def best(column: int, count: int) -> np.ndarray:
        return chosen[np.argsort(-scores[:, column], kind="stable")[:count]]

    dealt = np.empty_like(chosen)
    quality, diversity = roles == QUALITY, roles == DIVERSITY
    dealt[diversity] = best(1, int(diversity.sum()))
    if how == "novelty_half":
        rest = np.argsort(-scores[:, 1], kind="stable")[int(diversity.sum()) :]
        dealt[quality] = chosen[np.sort(rest)]
    elif how == "by_score":
        dealt[quality] = best(0, int(quality.sum()))
    else:
        dealt[quality] = chosen[rng.permutation(len(chosen))[: int(quality.sum())]]
    return dealt
