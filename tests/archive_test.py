import numpy as np
import pytest

from qdray.archive import AddStatus, Archive, ArchiveConfig, VisitedCells, novelty


def brute_novelty(points, reference, k):
    squared = np.sum((points[:, None, :] - reference[None, :, :]) ** 2, axis=2)
    return np.mean(np.sort(squared, axis=1)[:, : min(k, len(reference))], axis=1)


@pytest.mark.parametrize("k", [1, 3, 10, 50])
def test_novelty_matches_brute_force(k):
    rng = np.random.default_rng(k)
    points = rng.normal(size=(40, 3))
    reference = rng.normal(size=(25, 3))  # k = 50 > m = 25: clipped to 25
    np.testing.assert_allclose(novelty(points, reference, k), brute_novelty(points, reference, k))


def test_novelty_by_hand():
    # Reference 0, 1, 3 on a line; point 0: k=2 -> (0 + 1) / 2 = 0.5; point 2: (1 + 1) / 2 = 1.
    reference = np.array([[0.0], [1.0], [3.0]])
    np.testing.assert_allclose(novelty(np.array([[0.0], [2.0]]), reference, 2), [0.5, 1.0])


def test_novelty_of_empty_reference_is_zero():
    np.testing.assert_array_equal(novelty(np.ones((4, 2)), np.zeros((0, 2)), 10), np.zeros(4))


def make_archive(max_size=10, threshold=0.1, k=2):
    return Archive(ArchiveConfig(max_size=max_size, threshold=threshold, k=k), 2, 3)


def params(value):
    return np.full(3, value, dtype=np.float32)


def test_add_rules():
    archive = make_archive()
    assert archive.add(params(0), 1.0, 10.0, np.array([0.0, 0.0]), iteration=0) == AddStatus.NEW
    # 0.5 away > threshold 0.1: new.
    assert archive.add(params(1), 0.0, 11.0, np.array([0.5, 0.0]), iteration=0) == AddStatus.NEW
    # 0.05 from member 0 with lower quality (0.5 < 1): refused.
    status = archive.add(params(2), 0.5, 12.0, np.array([0.05, 0.0]), iteration=1)
    assert status == AddStatus.NOT_ADDED
    # Equal quality is not an improvement either.
    status = archive.add(params(2), 1.0, 12.0, np.array([0.05, 0.0]), iteration=1)
    assert status == AddStatus.NOT_ADDED
    # Exactly at the threshold (distance 0.1 is not > 0.1) with higher quality: replaces member 0.
    status = archive.add(params(3), 2.0, 13.0, np.array([0.0, 0.1]), iteration=2)
    assert status == AddStatus.IMPROVE_EXISTING
    assert len(archive) == 2
    # Member 0 now carries everything of the newcomer, with the next id (2).
    np.testing.assert_array_equal(archive.outcomes, [[0.0, 0.1], [0.5, 0.0]])
    np.testing.assert_array_equal(archive.quality, [2.0, 0.0])
    np.testing.assert_array_equal(archive.episode_returns, [13.0, 11.0])
    np.testing.assert_array_equal(archive.iterations, [2, 0])
    np.testing.assert_array_equal(archive.ids, [2, 1])
    np.testing.assert_array_equal(archive.params([0, 1]), [params(3), params(1)])
    assert archive.params([1]).dtype == np.float32


def test_fifo_drops_the_oldest_when_full():
    archive = make_archive(max_size=3)
    for i in range(3):
        archive.add(params(i), 0.0, 0.0, np.array([float(i), 0.0]), iteration=i)
    # Improve member at x=0: it gets id 3, so the oldest is now the one at x=1 (id 1).
    assert archive.add(params(9), 5.0, 0.0, np.array([0.0, 0.0]), 3) == AddStatus.IMPROVE_EXISTING
    assert archive.add(params(5), 0.0, 0.0, np.array([5.0, 0.0]), 4) == AddStatus.NEW
    assert len(archive) == 3
    # Members by id: x=2 (id 2), x=0 (id 3), x=5 (id 4).
    order = np.argsort(archive.ids)
    np.testing.assert_array_equal(archive.ids[order], [2, 3, 4])
    np.testing.assert_array_equal(archive.outcomes[order, 0], [2.0, 0.0, 5.0])
    # Next new one drops x=2.
    assert archive.add(params(6), 0.0, 0.0, np.array([6.0, 0.0]), 5) == AddStatus.NEW
    assert sorted(archive.outcomes[:, 0]) == [0.0, 5.0, 6.0]


def test_add_batch_is_sequential():
    archive = make_archive()
    outcomes = np.array([[0.0, 0.0], [0.01, 0.0], [0.02, 0.0]])
    # The second sees the first (too close, better quality: improves); the third sees the second.
    statuses = archive.add_batch(
        np.stack([params(i) for i in range(3)]), np.array([0.0, 1.0, 0.5]), np.zeros(3), outcomes, 0
    )
    assert statuses == [AddStatus.NEW, AddStatus.IMPROVE_EXISTING, AddStatus.NOT_ADDED]
    np.testing.assert_array_equal(archive.outcomes, [[0.01, 0.0]])


def test_storage_grows_past_initial_capacity():
    archive = Archive(ArchiveConfig(max_size=1000, threshold=0.0), outcome_dim=1, param_dim=2)
    for i in range(200):
        archive.add(np.full(2, i), float(i), 0.0, np.array([float(i)]), i)
    assert len(archive) == 200
    np.testing.assert_array_equal(archive.params([0, 199]), [[0, 0], [199, 199]])


def test_member_novelty_excludes_self():
    rng = np.random.default_rng(0)
    archive = Archive(ArchiveConfig(threshold=0.0, k=4), outcome_dim=2, param_dim=1)
    outcomes = rng.uniform(size=(30, 2))
    archive.add_batch(np.zeros((30, 1)), np.zeros(30), np.zeros(30), outcomes, 0)
    expected = []
    for i in range(30):
        others = np.delete(outcomes, i, axis=0)
        expected.append(brute_novelty(outcomes[i : i + 1], others, 4)[0])
    np.testing.assert_allclose(archive.member_novelty(), expected)


def test_member_novelty_small_archives():
    archive = make_archive(k=10)
    assert archive.member_novelty().shape == (0,)
    archive.add(params(0), 0.0, 0.0, np.array([0.0, 0.0]), 0)
    np.testing.assert_array_equal(archive.member_novelty(), [0.0])
    archive.add(params(0), 0.0, 0.0, np.array([3.0, 4.0]), 0)
    # k clipped to the one other member, 5 away: 25 each.
    np.testing.assert_allclose(archive.member_novelty(), [25.0, 25.0])


def test_views_are_read_only():
    archive = make_archive()
    archive.add(params(0), 0.0, 0.0, np.array([0.0, 0.0]), 0)
    with pytest.raises(ValueError):
        archive.outcomes[0, 0] = 1.0


def test_state_dict_round_trip():
    rng = np.random.default_rng(1)
    archive = make_archive(max_size=8, threshold=0.05)
    for it in range(5):
        archive.add_batch(
            rng.normal(size=(4, 3)),
            rng.normal(size=4),
            rng.normal(size=4),
            rng.uniform(size=(4, 2)),
            it,
        )
    state = archive.state_dict()
    restored = make_archive(max_size=8, threshold=0.05)
    restored.load_state_dict(state)
    for key, value in restored.state_dict().items():
        np.testing.assert_array_equal(value, state[key])
    # Both go on identically, FIFO and ids included.
    batch = (
        rng.normal(size=(6, 3)),
        rng.normal(size=6),
        rng.normal(size=6),
        rng.uniform(size=(6, 2)),
        5,
    )
    assert archive.add_batch(*batch) == restored.add_batch(*batch)
    for key, value in restored.state_dict().items():
        np.testing.assert_array_equal(value, archive.state_dict()[key])


def test_bad_shapes_fail_loudly():
    archive = make_archive()
    with pytest.raises(ValueError, match="params"):
        archive.add(np.zeros(4), 0.0, 0.0, np.zeros(2), 0)
    with pytest.raises(ValueError, match="outcome"):
        archive.add(np.zeros(3), 0.0, 0.0, np.zeros(3), 0)


def test_visited_cells_keep_the_first_outcome_of_each_new_cell():
    cells = VisitedCells(0.1, 2)
    # (0.05, 0.05) and (0.06, 0.01) share cell (0, 0); (0.15, 0) is cell (1, 0).
    assert cells.add(np.array([[0.05, 0.05], [0.06, 0.01], [0.15, 0.0]])) == 2
    np.testing.assert_allclose(cells.points, [[0.05, 0.05], [0.15, 0.0]])
    # Only (-0.01, 0), in cell (-1, 0), is new; the points keep their order of arrival.
    assert cells.add(np.array([[0.07, 0.05], [-0.01, 0.0], [0.15, 0.0]])) == 1
    np.testing.assert_allclose(cells.points, [[0.05, 0.05], [0.15, 0.0], [-0.01, 0.0]])
    assert cells.add(np.array([[0.09, 0.09]])) == 0
    assert len(cells) == 3
    with pytest.raises(ValueError):
        cells.points[0, 0] = 1.0


def test_visited_cells_state_round_trip_and_bad_input():
    cells = VisitedCells(0.5, 2)
    cells.add(np.random.default_rng(0).uniform(-1, 1, (50, 2)))
    copy = VisitedCells(0.5, 2)
    copy.load_state_dict(cells.state_dict())
    np.testing.assert_array_equal(copy.points, cells.points)
    # The copy goes on exactly as the original: the same cells are new to both.
    more = np.random.default_rng(1).uniform(-2, 2, (50, 2))
    assert copy.add(more) == cells.add(more) > 0
    with pytest.raises(ValueError, match="cells of"):
        VisitedCells(0.25, 2).load_state_dict(cells.state_dict())
    with pytest.raises(ValueError, match="shape"):
        cells.add(np.zeros((3, 3)))
    with pytest.raises(ValueError, match="> 0"):
        VisitedCells(0.0, 2)
