"""The ES family's weights of a generation's pairs (``ESRun._weights``), each variant against
centred ranks and their mixes worked out by hand on three mirrored pairs.

The numbers below are computed here, not by qdray's ``centered_ranks``: a fitness or a novelty
of six episodes ranks 0..5 by value, and rank r becomes ``r / 5 - 0.5``. ES and ME-ES exploit
weigh the pairs by the fitness's ranks F, NS-ES and ME-ES explore by the novelty's N, NSR-ES by
their mean, NSRA-ES by ``w F + (1 - w) N`` with w its adaptive weight on the reward (Conti et
al. 2018; the ME-ES code's ``w * fitness + (1 - w) * novelty``). The weight is 0.8 there, so
that ``w`` and ``1 - w`` swapped give other weights.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import ROOT

from qdray.config import load_config
from qdray.es.algorithms import ESRun

#: The novelty archive: two outcomes, and the novelty is the squared distance to the nearest
#: (k = 1; the mean squared distance to the k nearest, the ME-ES code's, for every variant).
ARCHIVE = [np.array([0.0, 0.0]), np.array([10.0, 0.0])]
#: Three pairs' final outcomes, ``(pair, +/-, 2)``. Their distances to the nearest archive point:
#: (1, 0): 1; (0, 6): 6; (4, 0): 4; (8, 0): 2 (to (10, 0)); (5, 0): 5; (10, 3): 3, so the
#: squared distances are 1, 36, 16, 4, 25, 9: the same order, the same ranks. (The Euclidean
#: distance of es.novelty_distance = "euclidean" ranks them alike.)
OUTCOMES = np.array([[[1.0, 0.0], [0.0, 6.0]], [[4.0, 0.0], [8.0, 0.0]], [[5.0, 0.0], [10.0, 3.0]]])
#: Novelty 1, 6, 4, 2, 5, 3: ranks 0, 5, 3, 1, 4, 2, centred r / 5 - 0.5.
N = np.array([[-0.5, 0.5], [0.1, -0.3], [0.3, -0.1]])
#: The pairs' fitness, ``(pair, +/-)``: 5, 1, 0, 3, 2, 4 rank 5, 1, 0, 3, 2, 4.
FITNESS = np.array([[5.0, 1.0], [0.0, 3.0], [2.0, 4.0]])
F = np.array([[0.5, -0.3], [-0.5, 0.1], [-0.1, 0.3]])
#: NSR-ES: (F + N) / 2.
NSR = np.array([[0.0, 0.1], [-0.2, -0.1], [0.1, 0.1]])
#: NSRA-ES at w = 0.8: 0.8 F + 0.2 N, e.g. 0.8 * 0.5 + 0.2 * -0.5 = 0.3.
W = 0.8
NSRA = np.array([[0.3, -0.14], [-0.38, 0.02], [-0.02, 0.22]])


def _run(variant: str) -> ESRun:
    cfg = load_config(
        ROOT / "experiments" / "point_maze" / f"{variant}.toml",
        [
            "runtime.backend=local",
            "tracking.enabled=false",
            "es.pairs=40",
            "es.batch_pairs=20",
            "es.noise_table_size=10000",
            "es.k=1",
        ],
    )
    algo = ESRun(cfg)
    algo.history["outcome"] = list(ARCHIVE)
    return algo


@pytest.mark.parametrize(
    ("variant", "explore", "expected"),
    [
        ("es", None, F),
        ("ns-es", None, N),
        ("nsr-es", None, NSR),
        ("nsra-es", None, NSRA),
        ("me-es-explore", None, N),
        ("me-es-exploit", None, F),
        ("me-es-explore-exploit", True, N),
        ("me-es-explore-exploit", False, F),
    ],
)
def test_weights_are_the_hand_computed_ranks_and_mixes(variant, explore, expected):
    algo = _run(variant)
    algo.nsra.w = W
    if explore is not None:  # explore-exploit's mode of the current block
        algo.explore = explore
    got = algo._weights({"outcomes": OUTCOMES}, FITNESS)
    assert got.shape == (3, 2)
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-12)


def test_the_hand_computed_weights_tell_the_variants_apart():
    """The expected weights of the test above differ from each other, and from NSRA-ES's with
    w and 1 - w swapped: a variant given another's rule, or the swap, fails there."""
    swapped = (1 - W) * F + W * N
    tables = [F, N, NSR, NSRA, swapped]
    for i, a in enumerate(tables):
        for b in tables[i + 1 :]:
            assert np.abs(a - b).max() > 0.1
