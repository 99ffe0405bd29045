"""The ES family against the ME-ES code's formulas (uber-research/Map-Elites-Evolutionary,
``es_modular/``), each written out in words beside its test and worked by hand: the centred
ranks, the gradient and its weight decay, the novelty, an NS-ES member's stored novelty, an
ME-ES explore cell's novelty, ME-ES exploit's cell value, the observation statistics and the
policy. Each test's numbers are computed here, not by the qdray function under test, and each
is chosen so that the formula qdray had before (or an obvious slip) gives other numbers.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import ROOT

from qdray.config import load_config
from qdray.es.algorithms import ESRun, explore_probabilities, train_es
from qdray.es.core import (
    Adam,
    NoiseTable,
    ObsStats,
    ascent_update,
    centered_ranks,
    es_gradient,
    novelty,
)
from qdray.mlp import TanhPolicies, fold_normalisation, normc_params
from qdray.td3 import actor_param_dim


def _table(values: list[float]) -> NoiseTable:
    table = NoiseTable(0, len(values))
    table.noise = np.asarray(values, dtype=np.float32)
    return table


# --- ranks ------------------------------------------------------------------------------------


def test_centered_ranks_are_the_codes():
    """stats.py, compute_centered_ranks: the ranks 0..size-1 of the (n, 2) fitness ravelled
    (``ranks[x.argsort()] = arange``), divided by size - 1, minus 0.5; the same shape back.

    Fitness of two pairs ((3, -1), (7, 0)): ravelled 3, -1, 7, 0 rank 2, 0, 3, 1, over 3,
    minus 0.5."""
    got = centered_ranks(np.array([[3.0, -1.0], [7.0, 0.0]]))
    np.testing.assert_allclose(got, [[2 / 3 - 0.5, -0.5], [0.5, 1 / 3 - 0.5]], atol=1e-12)
    # Ranked over the whole array, not per column (a per-column rank gives 0, 0.5 ... here).
    x = np.random.default_rng(0).normal(size=(6, 2))
    brute = np.array([[(x < v).sum() for v in row] for row in x]) / (x.size - 1) - 0.5
    np.testing.assert_allclose(centered_ranks(x), brute, atol=1e-12)


# --- the gradient and the decay ---------------------------------------------------------------


def test_the_gradient_is_the_weighted_noise_over_the_pairs():
    """es.py, compute_grads: ``sum_i (w_i+ - w_i-) eps_i``, divided by ``len(fitness)``, the
    number of pairs n (fitness is (n, 2)), not by 2n; sigma is not divided out
    (divide_gradient_by_noise_std is False).

    Two pairs of a 3-parameter policy, the table 1..6, offsets 0 and 2: eps_1 = (1, 2, 3),
    eps_2 = (3, 4, 5); weights (0.5, -0.5) and (-0.1, 0.3): differences 1.0 and -0.4;
    sum = (1 - 1.2, 2 - 1.6, 3 - 2.0) = (-0.2, 0.4, 1.0); over n = 2: (-0.1, 0.2, 0.5)."""
    table = _table([1, 2, 3, 4, 5, 6])
    weights = np.array([[0.5, -0.5], [-0.1, 0.3]])
    offsets = np.array([0, 2])
    np.testing.assert_allclose(es_gradient(weights, offsets, table, 3), [-0.1, 0.2, 0.5], rtol=1e-6)
    # The NS-ES code's 2n is the knob, half as large.
    np.testing.assert_allclose(
        es_gradient(weights, offsets, table, 3, divisor="episodes"), [-0.05, 0.1, 0.25], rtol=1e-6
    )


def test_the_decay_beside_a_gradient_over_n_by_hand():
    """es.py, get_step: the optimiser is given ``-grad + l2_coeff theta`` (optimizers.py's Adam
    descends it). With the gradient over n, the decay is half as large beside it as with 2n,
    and Adam does not cancel that: its second step's size depends on the ratio of its two
    inputs. Two generations worked by hand from theta = (1, -0.5) on the table of the gradient
    test, the second's weights all zero (its gradient 0, the decay alone)."""
    lr, l2, b1, b2, eps = 0.1, 0.5, 0.9, 0.999, 1e-8
    table = _table([1, 2, 3, 4, 5, 6])
    offsets = np.array([0, 2])
    theta0 = np.array([1.0, -0.5, 0.25])
    g1 = es_gradient(np.array([[0.5, -0.5], [-0.1, 0.3]]), offsets, table, 3)
    g2 = es_gradient(np.zeros((2, 2)), offsets, table, 3)
    opt = Adam(3, stepsize=lr)
    theta2 = ascent_update(ascent_update(theta0, g1, opt, l2), g2, opt, l2)

    d1 = -np.array([-0.1, 0.2, 0.5]) + l2 * theta0  # (0.6, -0.45, -0.375)
    m, v = (1 - b1) * d1, (1 - b2) * d1**2
    want1 = theta0 - lr * np.sqrt(1 - b2) / (1 - b1) * m / (np.sqrt(v) + eps)
    d2 = l2 * want1
    m, v = b1 * m + (1 - b1) * d2, b2 * v + (1 - b2) * d2**2
    want2 = want1 - lr * np.sqrt(1 - b2**2) / (1 - b1**2) * m / (np.sqrt(v) + eps)
    np.testing.assert_allclose(theta2, want2, rtol=1e-6)  # the noise table is float32
    # Over 2n the first gradient is halved and the decay weighs twice as much: another step.
    opt = Adam(3, stepsize=lr)
    g1_2n = es_gradient(np.array([[0.5, -0.5], [-0.1, 0.3]]), offsets, table, 3, divisor="episodes")
    other = ascent_update(ascent_update(theta0, g1_2n, opt, l2), g2, opt, l2)
    assert np.abs(other - want2).max() > 1e-3


# --- novelty ----------------------------------------------------------------------------------


#: An archive of five outcomes on a line, for the novelty by hand.
LINE = np.array([[0.0, 0.0], [1.0, 0.0], [3.0, 0.0], [6.0, 0.0], [10.0, 0.0]])


def test_novelty_is_the_mean_squared_distance_to_the_k_nearest():
    """bc_archive.py, compute_novelty: the k nearest archive points by Euclidean distance
    (``min(k, size)`` of them), and the mean of their squared distances.

    From (2, 0), k = 3: the nearest are 1, 3 and 0 at distances 1, 1, 2: (1 + 1 + 4) / 3 = 2
    (the mean distance, the NS-ES code's, is 4 / 3). From (2, 0) with k = 10, all five:
    (4 + 1 + 1 + 16 + 64) / 5 = 17.2."""
    point = np.array([[2.0, 0.0]])
    assert novelty(point, LINE, k=3, squared=True).tolist() == [2.0]
    assert novelty(point, LINE, k=3).tolist() == [pytest.approx(4 / 3)]
    assert novelty(point, LINE, k=10, squared=True).tolist() == [pytest.approx(17.2)]


def test_an_archive_point_leaves_its_own_zero_distance_out():
    """compute_novelty: for a single point whose nearest archive point is at distance 0 (an ME-ES
    cell's elite, whose outcome is in the archive), that neighbour is dropped and the mean is
    over the other ``min(k, size) - 1``. From (3, 0), k = 3: neighbours 3 (0), 1 (2) and 6 (3):
    without the zero, (4 + 9) / 2 = 6.5; counting it, (0 + 4 + 9) / 3 = 13 / 3. A point not in
    the archive keeps all k."""
    own = np.array([[3.0, 0.0]])
    assert novelty(own, LINE, k=3, squared=True, skip_own=True).tolist() == [6.5]
    assert novelty(own, LINE, k=3, squared=True).tolist() == [pytest.approx(13 / 3)]
    assert novelty(np.array([[2.0, 0.0]]), LINE, k=3, squared=True, skip_own=True).tolist() == [2.0]
    # Nothing else in the archive: no novelty (the code's NaN), and a uniform draw of cells.
    assert np.isnan(novelty(own, own, k=3, squared=True, skip_own=True)[0])
    np.testing.assert_allclose(explore_probabilities(np.array([np.nan, 1.0])), [0.5, 0.5])


def _algo(variant: str, *extra: str) -> ESRun:
    cfg = load_config(
        ROOT / "experiments" / "point_maze" / f"{variant}.toml",
        [
            "runtime.backend=local",
            "tracking.enabled=false",
            "es.pairs=20",
            "es.batch_pairs=10",
            "es.eval_episodes=3",
            "es.meta_population=3",
            "es.noise_table_size=100000",
            *extra,
        ],
    )
    return ESRun(cfg)


def test_an_ns_members_novelty_is_stored_when_it_is_evaluated():
    """bc_archive.py, add: an NS member's novelty (``nses_population_novelties``) is the mean over
    its evaluation's episodes of their novelty against the archive before the member's outcome
    joins it (es.py, get_theta_eval), 10 for a starting member; the member is drawn in
    proportion to these (``nov_prob``) and the others' stay as they were stored.

    Checked against the episodes the evaluation played, their novelty recomputed here by brute
    force: squared distances to all archive points, the k = 10 smallest averaged."""
    algo = _algo("ns-es")
    evaluations = []
    evaluate = algo._evaluate_mean
    algo._evaluate_mean = lambda *a, **kw: evaluations.append(evaluate(*a, **kw)) or evaluations[-1]
    picked = []
    pick = algo._pick
    algo._pick = lambda: picked.append(pick()) or picked[-1]
    train_es(algo, 10**12, lambda r: r.iteration >= 3)
    assert picked  # the starting members were all at 10: any could be drawn first
    novelties = [10.0] * 3
    for it, i in enumerate(picked, start=1):
        before = np.stack(algo.history["outcome"][: 3 + it - 1])
        played = evaluations[3 + it - 1][0]
        sq = ((played.final_outcomes[:, None, :] - before[None]) ** 2).sum(-1)
        novelties[i] = float(np.sort(sq, axis=1)[:, :10].mean(axis=1).mean())
    np.testing.assert_allclose(algo.member_novelty, novelties, rtol=1e-9)
    assert sum(n == 10.0 for n in novelties) == 3 - len(set(picked))


def test_an_explore_cells_novelty_is_the_codes():
    """bc_archive.py, update_novelty, run in add after the grid changed and before the
    generation's outcome joins the archive: each elite's novelty against the archive without
    the last evaluated outcome, its own zero distance dropped when its outcome is in it.

    The archive (evaluation order): 0, 1, 3, 6, 10 on a line; the elites at 3 and at 10, the
    last evaluated. k = 2. The elite at 3, in the archive less 10: its k = 2 nearest are 3 and
    1, and the zero is dropped: 2^2 / 1 = 4. The elite at 10, not in it: 6 and 3,
    (16 + 49) / 2 = 32.5. Against the whole archive, the elite's zero counted (qdray's
    "current"): 3's are 3 and 1, (0 + 4) / 2 = 2; 10's are 10 and 6, 8."""
    algo = _algo("me-es-explore", "es.k=2", "es.grid_bins=5", "es.grid_bounds=[[0, 10], [-1, 1]]")
    algo.history["outcome"] = list(LINE)
    algo.iteration = 5
    for outcome in (LINE[2], LINE[4]):
        algo._insert(outcome, 0.0, np.zeros(algo.dim))
    cells = algo.cell_order
    np.testing.assert_allclose(algo._cell_novelties(cells), [4.0, 32.5])
    algo.es.selection_novelty = "current"
    np.testing.assert_allclose(algo._cell_novelties(cells), [2.0, 8.0])


# --- ME-ES exploit's cell value ---------------------------------------------------------------


def test_an_exploit_cells_value_is_the_codes_best_train():
    """bc_archive.py, add, ``stats_best_train`` (the values best2inlast5_or_best draws from):

    1. the cell of the policy the generation moved from (``previous_bc``: the block's elite, then
       each generation's mean) takes the generation's best perturbation fitness
       (``po_returns_max``), if that policy is still its cell's elite (the same outcome);
    2. then the cell the generation's mean enters (new, or a fitter elite) takes it too;
    3. a starting cell's value is its elite's fitness (add at iteration -1).
    Each is overwritten, not a maximum.

    A grid of cells of 0.5 on [-1, 1]. Start: elite A at (-0.9, -0.9), fitness -5: A = -5. The
    block launches from A. Generation 1 (best perturbation -1) puts its mean at (0.1, -0.9),
    a new cell B: A = -1 (moved from A's elite), B = -1. Generation 2 (best -3) moves from that
    mean, still B's elite: B = -3; its mean (0.2, -0.8), fitness -9, is worse than B's elite
    (fitness -2): no cell. Generation 3 (best -7) moves from that mean, which is no elite: no
    cell changes; its mean enters A (fitness -4 beats -5): A = -7. qdray's earlier value, the
    larger of the elite's fitness and the block's best perturbation, gives A max(-4, -1) = -1."""
    algo = _algo("me-es-exploit", "es.grid_bins=4")
    theta = np.zeros(algo.dim)
    a, b = np.array([-0.9, -0.9]), np.array([0.1, -0.9])
    assert algo._insert(a, -5.0, theta)
    algo.cell_value[algo.grid.cell(a)] = -5.0  # what start() sets
    algo.previous_outcome, algo.cell = a.copy(), algo.grid.cell(a)
    algo._grid_generation(b, -2.0, theta, -1.0, None)
    cell_a, cell_b = algo.grid.cell(a), algo.grid.cell(b)
    assert algo.cell_value == {cell_a: -1.0, cell_b: -1.0}
    algo._grid_generation(np.array([0.2, -0.8]), -9.0, theta, -3.0, None)
    assert algo.cell_value == {cell_a: -1.0, cell_b: -3.0}
    algo._grid_generation(np.array([-0.8, -0.8]), -4.0, theta, -7.0, None)
    assert algo.cell_value == {cell_a: -7.0, cell_b: -3.0}


# --- the policy -------------------------------------------------------------------------------


def test_obs_stats_are_the_codes_running_stat():
    """stats.py, RunningStat(eps=1e-2): sum 0, sumsq and count 0.01 at first (mean 0, std 1);
    increment adds sums and counts; std = sqrt(max(sumsq / count - mean^2, 1e-2)).

    After 1,000 observations, the first coordinate 1 or 3 half the time each (sum 2,000, sumsq
    5,000), the second always 5 (sum 5,000, sumsq 25,000): count 1,000.01, means 2,000 /
    1,000.01 and 5,000 / 1,000.01, the first's variance (5,000.01 / 1,000.01) - mean^2, about
    1; the second's about 0 (2.5e-5), floored: std 0.1."""
    stats = ObsStats(2)
    np.testing.assert_allclose(stats.mean, [0, 0])
    np.testing.assert_allclose(stats.std, [1, 1])
    stats.increment(np.array([2000.0, 5000.0]), np.array([5000.0, 25000.0]), 1000)
    mean = np.array([2000, 5000]) / 1000.01
    np.testing.assert_allclose(stats.mean, mean, rtol=1e-12)
    var = np.array([5000.01, 25000.01]) / 1000.01 - mean**2
    assert var[0] == pytest.approx(1.0, abs=0.01) and 0 < var[1] < 1e-2
    np.testing.assert_allclose(stats.std, [np.sqrt(var[0]), 0.1], rtol=1e-9)


def test_the_policy_is_the_codes_network():
    """interaction/model.py: ``h = tanh(h @ W + b)`` for every layer, the output too;
    get_normc_model_params: each weight matrix drawn standard normal, each column rescaled to
    the norm 0.01 (``out *= stdev / sqrt(sum(out^2, axis=0))``), biases 0. And the observation
    normalisation folded into the first layer is the network on ``(s - mean) / std``."""
    obs_dim, action_dim, hidden = 3, 2, (4, 5)
    params = normc_params(2, obs_dim, action_dim, hidden, np.random.default_rng(0))
    assert params.shape == (2, actor_param_dim(obs_dim, action_dim, hidden))
    at = 0
    for fan_in, fan_out in ((3, 4), (4, 5), (5, 2)):
        w = params[:, at : at + fan_in * fan_out].reshape(2, fan_in, fan_out)
        np.testing.assert_allclose(np.linalg.norm(w, axis=1), 0.01, rtol=1e-5)
        at += fan_in * fan_out
        assert not params[:, at : at + fan_out].any()  # zero biases
        at += fan_out
    # The forward pass by hand, on non-trivial parameters.
    rng = np.random.default_rng(1)
    theta = rng.normal(size=(2, params.shape[1])).astype(np.float32)
    obs = rng.normal(size=(2, obs_dim)).astype(np.float32)

    def by_hand(p, s):
        h, at = s.astype(np.float64), 0
        for fan_in, fan_out in ((3, 4), (4, 5), (5, 2)):
            w = p[at : at + fan_in * fan_out].reshape(fan_in, fan_out)
            at += fan_in * fan_out
            h = np.tanh(h @ w + p[at : at + fan_out])
            at += fan_out
        return h

    got = TanhPolicies(theta, obs_dim, action_dim, hidden).act(obs)
    np.testing.assert_allclose(got, [by_hand(theta[i], obs[i]) for i in range(2)], atol=1e-5)
    mean, std = np.array([0.5, -2.0, 3.0]), np.array([0.1, 2.0, 5.0])
    folded = fold_normalisation(theta, mean, std, obs_dim, action_dim, hidden)
    np.testing.assert_allclose(
        TanhPolicies(folded, obs_dim, action_dim, hidden).act(obs),
        [by_hand(theta[i], (obs[i] - mean) / std) for i in range(2)],
        atol=1e-5,
    )
