import numpy as np
import pytest

from qdray.selection import deal_roles, nondominated_fronts, select_generation
from qdray.td3 import DIVERSITY, QUALITY


def brute_fronts(scores):
    """O(n^2) per front: peel off the points no remaining point dominates."""
    remaining = list(range(len(scores)))
    fronts = []
    while remaining:
        front = [
            p
            for p in remaining
            if not any(
                np.all(scores[q] >= scores[p]) and np.any(scores[q] > scores[p]) for q in remaining
            )
        ]
        fronts.append(front)
        remaining = [p for p in remaining if p not in front]
    return fronts


def as_lists(fronts):
    return [front.tolist() for front in fronts]


def test_fronts_by_hand():
    scores = np.array([[3, 3], [1, 2], [2, 1], [0, 0], [3, 3], [3, 0]])
    # Front 0: {0, 4} (equal, both best). Front 1: {1, 2, 5} ((3, 0) is beaten only by (3, 3)).
    # Front 2: {3}.
    assert as_lists(nondominated_fronts(scores)) == [[0, 4], [1, 2, 5], [3]]
    assert all(front.dtype == np.int64 for front in nondominated_fronts(scores))


def test_fronts_by_hand_three_columns():
    scores = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [0, 0, 0], [1, 1, 1]])
    # Front 0: {4}. Front 1: {0, 1, 2}. Front 2: {3}.
    assert as_lists(nondominated_fronts(scores)) == [[4], [0, 1, 2], [3]]


@pytest.mark.parametrize("m", [2, 3])
@pytest.mark.parametrize("seed", range(4))
def test_fronts_match_brute_force_with_ties(m, seed):
    rng = np.random.default_rng(seed)
    scores = rng.integers(0, 5, size=(60, m)).astype(float)  # many ties and duplicates
    assert as_lists(nondominated_fronts(scores)) == brute_fronts(scores)


def test_general_path_chunks(monkeypatch):
    import qdray.selection

    # Chunks of 7 candidates against fronts in chunks of 2 rows: same fronts as the brute force.
    monkeypatch.setattr(qdray.selection, "_CANDIDATES_PER_CHUNK", 7)
    monkeypatch.setattr(qdray.selection, "_PAIRS_PER_CHUNK", 14)
    scores = np.random.default_rng(9).integers(0, 4, size=(80, 3)).astype(float)
    assert as_lists(nondominated_fronts(scores)) == brute_fronts(scores)


def test_max_count_stops_early():
    # A chain: each point dominates the next, so every front is one point.
    scores = np.array([[5, 5], [4, 4], [3, 3], [2, 2], [1, 1]])
    assert as_lists(nondominated_fronts(scores, max_count=3)) == [[0], [1], [2]]
    # Fronts of sizes 2, 2, 1: covering 3 needs the first two fronts.
    scores = np.array([[2, 0], [0, 2], [1, 0], [0, 1], [0, 0]])
    assert as_lists(nondominated_fronts(scores, max_count=3)) == [[0, 1], [2, 3]]
    assert nondominated_fronts(scores, max_count=0) == []


def test_large_two_column_is_fast():
    scores = np.random.default_rng(0).normal(size=(10_000, 2))
    fronts = nondominated_fronts(scores)
    # Every point in exactly one front.
    assert np.array_equal(np.sort(np.concatenate(fronts)), np.arange(10_000))


def test_select_takes_whole_fronts_and_samples_the_last():
    # Front 0: {0}. Front 1: {1, 2}. Front 2: {3, 4, 5}. Front 3: {6}.
    scores = np.array([[9, 9], [5, 6], [6, 5], [1, 3], [2, 2], [3, 1], [0, 0]])
    seen = set()
    for seed in range(30):
        chosen = select_generation(scores, 5, np.random.default_rng(seed))
        assert chosen.dtype == np.int64 and len(chosen) == 5 and len(set(chosen)) == 5
        assert {0, 1, 2} <= set(chosen)
        last = set(chosen) - {0, 1, 2}
        assert len(last) == 2 and last <= {3, 4, 5}
        seen.add(frozenset(last))
    # All three pairs of the last front turn up: sampled, not always the same.
    assert len(seen) == 3


def test_select_repeats_when_too_few():
    # Front 0: {1}. Front 1: {0, 2}.
    scores = np.array([[1, 1], [2, 2], [0, 1]])
    chosen = select_generation(scores, 7, np.random.default_rng(0))
    # Twice everything (0, 1, 2 twice), then the best front again: 1.
    assert sorted(chosen.tolist()) == [0, 0, 1, 1, 1, 2, 2]
    # One extra: taken from the best front.
    chosen = select_generation(scores, 4, np.random.default_rng(0))
    assert sorted(chosen.tolist()) == [0, 1, 1, 2]
    # A single member fills the whole generation.
    np.testing.assert_array_equal(
        select_generation(np.array([[0.0, 0.0]]), 4, np.random.default_rng(0)), [0] * 4
    )


def test_select_is_deterministic_and_shuffled():
    scores = np.random.default_rng(3).normal(size=(50, 2))
    first = select_generation(scores, 20, np.random.default_rng(42))
    np.testing.assert_array_equal(first, select_generation(scores, 20, np.random.default_rng(42)))
    # A chain of 4 fronts of one point each, all taken: only the shuffle changes the order, so
    # the best (row 0) does not always come first and roles dealt by position are random.
    chain = np.array([[4, 4], [3, 3], [2, 2], [1, 1]])
    orders = [select_generation(chain, 4, np.random.default_rng(s)).tolist() for s in range(10)]
    assert all(sorted(order) == [0, 1, 2, 3] for order in orders)
    assert len({order[0] for order in orders}) > 1


def test_novelty_half_gives_the_most_novel_half_to_diversity_and_the_rest_to_quality():
    chosen = np.array([10, 11, 12, 13])
    scores = np.array([[-5.0, 0.1], [-1.0, 0.9], [-3.0, 0.5], [-2.0, 0.2]])
    roles = np.array([QUALITY, DIVERSITY, QUALITY, DIVERSITY])
    dealt = deal_roles("novelty_half", chosen, scores, roles, np.random.default_rng(0))
    np.testing.assert_array_equal(dealt, [10, 11, 13, 12])


def test_deal_roles_by_hand():
    chosen = np.array([10, 11, 12, 13])
    scores = np.array([[-5.0, 0.1], [-1.0, 0.9], [-3.0, 0.5], [-2.0, 0.2]])  # 11 is best at both
    roles = np.array([QUALITY, DIVERSITY, QUALITY, DIVERSITY])
    rng = np.random.default_rng(0)
    np.testing.assert_array_equal(
        deal_roles("by_score", chosen, scores, roles, rng), [11, 11, 13, 12]
    )
    np.testing.assert_array_equal(deal_roles("random", chosen, scores, roles, rng), chosen)
    quality_members = set()
    for _ in range(30):
        dealt = deal_roles("by_novelty", chosen, scores, roles, rng)
        np.testing.assert_array_equal(dealt[roles == DIVERSITY], [11, 12])
        quality = dealt[roles == QUALITY]
        assert len(set(quality)) == 2  # two distinct members, drawn from all four
        quality_members |= set(quality.tolist())
    assert quality_members == {10, 11, 12, 13}
