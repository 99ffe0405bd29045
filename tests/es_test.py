"""The ES family: its math against hand-computed or brute-force references, each variant on a
problem small enough to state its answer, and determinism (twice the same seed; a checkpoint
resumed). The Ray runs are in tests/es_ray_test.py."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import ROOT

from qdray.config import ES_VARIANTS, ConfigError, load_config
from qdray.es.algorithms import ESRun, exploit_choice, explore_probabilities, train_es
from qdray.es.core import (
    Adam,
    Grid,
    NoiseTable,
    NSRAWeight,
    ascent_update,
    centered_ranks,
    es_gradient,
    meta_population_probabilities,
    novelty,
)


def test_centered_ranks_by_hand():
    # ranks 2, 0, 1 of 3 -> r / 2 - 0.5
    assert centered_ranks(np.array([3.0, 1.0, 2.0])).tolist() == [0.5, -0.5, 0.0]
    # Over the whole (n, 2) array, ravelled: 4 entries, ranks / 3 - 0.5.
    got = centered_ranks(np.array([[10.0, -1.0], [0.0, 5.0]]))
    np.testing.assert_allclose(got, [[0.5, -0.5], [-1 / 6, 1 / 6]])
    assert centered_ranks(np.array([7.0])).tolist() == [0.0]


def test_es_gradient_is_the_brute_force_sum():
    table = NoiseTable(seed=3, size=1000)
    rng = np.random.default_rng(0)
    dim, n = 7, 9
    offsets = table.sample_offsets(rng, dim, n)
    weights = rng.normal(size=(n, 2))
    want = np.zeros(dim)
    for i in range(n):
        want += (weights[i, 0] - weights[i, 1]) * table.noise[offsets[i] : offsets[i] + dim]
    want /= 2 * n
    np.testing.assert_allclose(es_gradient(weights, offsets, table, dim, chunk=4), want, rtol=1e-5)


def test_noise_offsets_leave_room_and_tables_agree():
    a, b = NoiseTable(5, 100), NoiseTable(5, 100)
    np.testing.assert_array_equal(a.noise, b.noise)
    offsets = a.sample_offsets(np.random.default_rng(1), 90, 1000)
    assert offsets.min() >= 0 and offsets.max() <= 10 and len(set(offsets.tolist())) == 11
    with pytest.raises(ValueError, match="does not fit"):
        a.sample_offsets(np.random.default_rng(1), 101, 1)


def test_adam_is_the_es_codes_formula():
    opt = Adam(2, stepsize=0.1)
    g1, g2 = np.array([1.0, -2.0]), np.array([0.5, 0.5])
    s1 = opt.step(g1)
    m = 0.1 * g1
    v = 0.001 * g1**2
    a = 0.1 * np.sqrt(1 - 0.999) / (1 - 0.9)
    np.testing.assert_allclose(s1, -a * m / (np.sqrt(v) + 1e-8))
    s2 = opt.step(g2)
    m = 0.9 * m + 0.1 * g2
    v = 0.999 * v + 0.001 * g2**2
    a = 0.1 * np.sqrt(1 - 0.999**2) / (1 - 0.9**2)
    np.testing.assert_allclose(s2, -a * m / (np.sqrt(v) + 1e-8))


def test_weight_decay_by_hand_at_a_step_where_its_coefficient_shows():
    """The optimiser descends ``d = -g + l2coeff theta`` (the ES code). Adam's first step is
    about ``stepsize sign(d)`` whatever d's size, so one step shows the decay's sign only; the
    second step's size depends on the ratio of its d to the first's, so on the coefficient.
    Two steps worked by hand, the second with no gradient (the decay alone, which pulls theta
    toward zero)."""
    lr, l2, b1, b2, eps = 0.1, 0.5, 0.9, 0.999, 1e-8
    theta0 = np.array([1.0, -0.5])
    g1, g2 = np.array([0.3, 0.4]), np.zeros(2)
    opt = Adam(2, stepsize=lr)
    theta1 = ascent_update(theta0, g1, opt, l2coeff=l2)
    theta2 = ascent_update(theta1, g2, opt, l2coeff=l2)

    d1 = -g1 + l2 * theta0  # (0.2, -0.65)
    m, v = (1 - b1) * d1, (1 - b2) * d1**2
    want1 = theta0 - lr * np.sqrt(1 - b2) / (1 - b1) * m / (np.sqrt(v) + eps)
    d2 = -g2 + l2 * want1  # the decay of the moved theta
    m, v = b1 * m + (1 - b1) * d2, b2 * v + (1 - b2) * d2**2
    want2 = want1 - lr * np.sqrt(1 - b2**2) / (1 - b1**2) * m / (np.sqrt(v) + eps)
    np.testing.assert_allclose(theta1, want1, rtol=1e-12)
    np.testing.assert_allclose(theta2, want2, rtol=1e-12)
    assert np.all(np.abs(theta2) < np.abs(theta1))  # the decay alone: toward zero
    # The coefficient shows: twice it gives the same first step but another second one.
    doubled = Adam(2, stepsize=lr)
    first = ascent_update(theta0, g1, doubled, l2coeff=2 * l2)
    np.testing.assert_allclose(first, theta1, atol=1e-6)
    assert np.abs(ascent_update(first, g2, doubled, l2coeff=2 * l2) - theta2).min() > 1e-3


def test_es_climbs_a_quadratic():
    """The whole estimate (mirrored pairs, centred ranks, Adam, decay) on f = -|theta - c|^2."""
    dim, sigma = 10, 0.05
    table = NoiseTable(0, 100_000)
    rng = np.random.default_rng(0)
    target = np.linspace(-1, 1, dim)
    theta = np.zeros(dim, dtype=np.float32)
    opt = Adam(dim, stepsize=0.05)
    start = np.linalg.norm(theta - target)
    for _ in range(300):
        offsets = table.sample_offsets(rng, dim, 50)
        eps = table.rows(offsets, dim)
        f = np.stack(
            [
                -(((theta + sigma * eps) - target) ** 2).sum(1),
                -(((theta - sigma * eps) - target) ** 2).sum(1),
            ],
            axis=1,
        )
        theta = ascent_update(theta, es_gradient(centered_ranks(f), offsets, table, dim), opt, 0.0)
    assert np.linalg.norm(theta - target) < 0.1 * start


def test_novelty_by_hand():
    archive = np.array([[0.0, 0.0], [3.0, 0.0], [0.0, 4.0]])
    # From (0, 0): distances 0, 3, 4; k = 2 -> mean of 0 and 3.
    assert novelty(np.array([[0.0, 0.0]]), archive, k=2).tolist() == [1.5]
    assert novelty(np.array([[0.0, 0.0]]), archive, k=2, squared=True).tolist() == [4.5]
    assert novelty(np.array([[0.0, 0.0]]), archive, k=10).tolist() == [7 / 3]
    np.testing.assert_allclose(meta_population_probabilities(np.array([1.0, 3.0])), [0.25, 0.75])
    np.testing.assert_allclose(meta_population_probabilities(np.zeros(4)), [0.25] * 4)


def test_nsra_weight_schedule_by_hand():
    w = NSRAWeight(initial=0.5, delta=0.05, patience=3, increase_ratio=0.1)
    # -100 beats -1e6: up to 0.55. -95 is not > -100 + 10: no improvement (1). -89 > -90: up.
    # Then three without improvement: down by one delta at the third.
    got = [round(w.update(s), 4) for s in (-100, -95, -89, -89, -88, -87)]
    assert got == [0.55, 0.55, 0.6, 0.6, 0.6, 0.55]
    assert w.stagnation == 0
    top = NSRAWeight(initial=1.0, delta=0.05, patience=1, increase_ratio=0.0)
    assert top.update(1.0) == 1.0  # capped at 1
    low = NSRAWeight(initial=0.02, delta=0.05, patience=1, increase_ratio=0.0)
    low.update(-1e7)
    assert low.w == 0.0  # floored at 0


def test_grid_cells_and_insertion_by_hand():
    grid = Grid(((-1.0, 1.0), (-1.0, 1.0)), bins=4)  # cells of side 0.5
    assert grid.cell([-1.0, -1.0]) == 0
    assert grid.cell([0.1, -0.9]) == 2 * 4 + 0  # row-major: x bin 2, y bin 0
    assert grid.cell([5.0, 5.0]) == 15  # outside: clipped into the edge cell
    p = np.zeros(3)
    assert grid.insert([0.1, -0.9], 1.0, p)  # an empty cell fills
    assert not grid.insert([0.2, -0.8], 1.0, p)  # the same fitness does not replace
    assert grid.insert([0.2, -0.8], 2.0, p + 1)  # a fitter one does
    assert len(grid) == 1 and grid.elites[8]["fitness"] == 2.0
    np.testing.assert_array_equal(grid.elites[8]["outcome"], [0.2, -0.8])


def test_me_es_cell_choice_by_hand():
    p = explore_probabilities(np.array([5.0, 1.0, 4.0, 0.0, 3.0, 2.0, 9.0]), top=5)
    # The top 5 (9, 5, 4, 3, 2) keep their novelty; 1 and 0 get only the 0.1 / n floor.
    assert p[1] == pytest.approx(0.1 / 7) and p[3] == pytest.approx(0.1 / 7)
    assert p[6] == pytest.approx(0.1 / 7 + 0.9 * 9 / 23)
    assert p.sum() == pytest.approx(1.0)
    rng = np.random.default_rng(0)
    assert exploit_choice(rng, np.array([1.0, 3.0, 2.0])) == 1  # fewer than 5: the best
    values = np.array([10.0, 0.0, 1.0, 2.0, 3.0, 4.0, 7.0, 5.0])
    picks = [exploit_choice(rng, values) for _ in range(4000)]
    # Half the time the best (0); else the two best of the last five discovered (3..7): 6 and 7,
    # in proportion to their shifted values 8 and 6.
    share = {i: picks.count(i) / len(picks) for i in set(picks)}
    assert set(share) == {0, 6, 7}
    assert share[0] == pytest.approx(0.5, abs=0.03)
    assert share[6] == pytest.approx(0.5 * 8 / 14, abs=0.03)


def _cfg(variant: str, *extra: str, env: str = "point_maze"):
    return load_config(
        ROOT / "experiments" / env / f"{variant}.toml",
        [
            "runtime.backend=local",
            "tracking.enabled=false",
            "es.pairs=40",
            "es.batch_pairs=20",
            "es.eval_episodes=4",
            "es.meta_population=3",
            *extra,
        ],
    )


def _run(cfg, iterations: int) -> ESRun:
    algo = ESRun(cfg)
    train_es(algo, 10**12, lambda r: r.iteration >= iterations)
    return algo


def _spread(outcomes: np.ndarray) -> float:
    """Mean pairwise distance between outcomes."""
    d = np.linalg.norm(outcomes[:, None] - outcomes[None], axis=-1)
    return float(d.sum() / (len(outcomes) * (len(outcomes) - 1)))


def test_ns_es_spreads_outcomes_more_than_es():
    def outcomes(algo):
        t = algo.archive_table()
        return np.stack([t["outcome_0"], t["outcome_1"]], axis=1)

    es = _run(_cfg("es", "es.sigma=0.1"), 20)
    ns = _run(_cfg("ns-es", "es.sigma=0.1"), 20)
    assert _spread(outcomes(ns)) > 1.5 * _spread(outcomes(es))


def test_me_es_fills_more_cells_than_es():
    cfg = _cfg("es", "es.sigma=0.1")
    es = _run(cfg, 30)
    t = es.archive_table()
    from qdray.es.core import Grid

    grid = Grid(es.env_info.outcome_bounds, cfg.es.grid_bins)
    es_cells = {grid.cell(o) for o in zip(t["outcome_0"], t["outcome_1"], strict=True)}
    me = _run(_cfg("me-es-explore", "es.sigma=0.1", "es.cell_generations=3"), 30)
    assert len(me.grid) > len(es_cells)


@pytest.mark.parametrize("variant", ES_VARIANTS)
def test_every_variant_runs_and_the_same_seed_gives_the_same_run(variant):
    a, b = _run(_cfg(variant), 4), _run(_cfg(variant), 4)
    assert a.env_steps == b.env_steps > 0
    np.testing.assert_array_equal(np.stack(a.members), np.stack(b.members))
    np.testing.assert_array_equal(a._archive(), b._archive())
    assert np.isfinite(a.best_score)
    other = _run(_cfg(variant, "seed=1"), 4)
    assert not np.array_equal(np.stack(other.members), np.stack(a.members))


@pytest.mark.parametrize("variant", ["es", "nsra-es", "me-es-explore-exploit"])
def test_a_resumed_state_goes_on_as_the_straight_run(variant):
    straight = _run(_cfg(variant, "es.cell_generations=2"), 6)
    first = _run(_cfg(variant, "es.cell_generations=2"), 3)
    state = first.state_dict()
    resumed = ESRun(_cfg(variant, "es.cell_generations=2"))
    resumed.load_state_dict(state)
    train_es(resumed, 10**12, lambda r: r.iteration >= 6)
    np.testing.assert_array_equal(np.stack(resumed.members), np.stack(straight.members))
    np.testing.assert_array_equal(resumed._archive(), straight._archive())
    assert resumed.env_steps == straight.env_steps
    assert resumed.nsra.w == straight.nsra.w
    assert sorted(resumed.grid.elites) == sorted(straight.grid.elites)


def test_chunks_do_not_depend_on_how_they_are_dealt():
    from qdray.es.evaluate import ESEvaluator

    cfg = _cfg("es")
    ev = ESEvaluator(cfg)
    theta = np.zeros(ev.dim, np.float32) + 0.01
    offsets = ev.table.sample_offsets(np.random.default_rng(0), ev.dim, cfg.es.pairs)
    both, _ = ev.perturbed(theta, offsets, 1, [0, 1])
    alone, _ = ESEvaluator(cfg).perturbed(theta, offsets, 1, [1])
    np.testing.assert_array_equal(both[1].returns, alone[0].returns)
    np.testing.assert_array_equal(both[1].final_outcomes, alone[0].final_outcomes)
    assert not np.array_equal(both[0].returns, both[1].returns)


@pytest.mark.parametrize("env", ["point_maze", "ant_maze"])
def test_a_centre_played_with_a_chunk_is_the_centre_played_alone(env):
    from qdray.es.evaluate import ESEvaluator

    extra = ("td3.actor_hidden=[16,16]", "env.max_episode_steps=30") if env == "ant_maze" else ()
    cfg = _cfg("es", *extra, env=env)
    ev = ESEvaluator(cfg)
    theta = np.full(ev.dim, 0.01, np.float32)
    mean = theta + 0.05
    offsets = ev.table.sample_offsets(np.random.default_rng(0), ev.dim, cfg.es.pairs)
    fused, centre = ev.perturbed(theta, offsets, 3, [0, 1], centre=(mean, 5, 2))
    chunks, none = ESEvaluator(cfg).perturbed(theta, offsets, 3, [0, 1])
    alone = ESEvaluator(cfg).centre(mean, 5, 2)
    assert none is None and len(centre.returns) == 5
    for f in ("returns", "final_outcomes", "lengths", "reached_goal"):
        np.testing.assert_array_equal(getattr(centre, f), getattr(alone, f))
        for a, b in zip(fused, chunks, strict=True):
            np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
    # Only chunk 0 carries the centre.
    _, elsewhere = ev.perturbed(theta, offsets, 3, [1], centre=(mean, 5, 2))
    assert elsewhere is None


@pytest.mark.parametrize("variant", ["es", "me-es-explore-exploit", "ns-es"])
def test_the_overlapped_evaluation_changes_no_number(variant):
    """es.overlap_eval plays the mean's evaluation with the next iteration's perturbations; the
    run is the same as with every evaluation played alone, and fewer evaluations are alone."""

    def run(overlap: bool):
        cfg = _cfg(variant, "es.cell_generations=3", f"es.overlap_eval={str(overlap).lower()}")
        algo = ESRun(cfg)
        alone = []
        centre = algo.parts.centre
        algo.parts.centre = lambda *a: alone.append(a) or centre(*a)
        history = []
        train_es(algo, 10**12, lambda r: history.append(r.metrics) or r.iteration >= 8)
        return algo, history, len(alone)

    (on, on_hist, on_alone), (off, off_hist, off_alone) = run(True), run(False)
    np.testing.assert_array_equal(np.stack(on.members), np.stack(off.members))
    np.testing.assert_array_equal(on._archive(), off._archive())
    assert on.env_steps == off.env_steps and on.best_score == off.best_score
    assert sorted(on.grid.elites) == sorted(off.grid.elites)

    def numbers(metrics):
        return {k: v for k, v in metrics.items() if not k.startswith(("time/", "es/overlapped"))}

    for a, b in zip(on_hist, off_hist, strict=True):
        assert numbers(a) == numbers(b)
    assert off_alone == len(off.members) + 8
    if variant == "ns-es":  # three members: the next member is drawn after the evaluation
        assert on_alone == off_alone
    else:
        assert on_alone < off_alone


def test_bad_es_settings_are_refused_naming_the_key():
    with pytest.raises(ConfigError, match="es.pairs: must be a multiple of es.batch_pairs"):
        _cfg("es", "es.pairs=45")
    with pytest.raises(ConfigError, match="es.fitness"):
        _cfg("es", "es.fitness=best")
    with pytest.raises(ConfigError, match="runtime.workers"):
        _cfg("es", "runtime.workers=3", "runtime.backend=ray")  # 40 pairs in chunks of 20
    assert _cfg("es", "runtime.workers=3").runtime.workers == 3  # in process: one evaluator
    with pytest.raises(ConfigError, match="es.sigma"):
        _cfg("es", "es.sigma=0")


def test_every_es_config_loads_on_both_mazes():
    for env in ("point_maze", "ant_maze"):
        for variant in ES_VARIANTS:
            cfg = load_config(ROOT / "experiments" / env / f"{variant}.toml")
            assert cfg.qdrl.variant == variant and cfg.is_es


@pytest.mark.parametrize("variant", ["nsra-es", "me-es-explore-exploit"])
def test_an_ant_maze_es_run_goes_through_the_same_path(variant, tmp_path):
    """A quick ANT-MAZE run (short episodes, a handful of pairs) through run_experiment: it
    checks the path (MuJoCo chunks, the grid over the maze's bounds, the record), not numbers."""
    from qdray.experiment import RunOptions, run_experiment

    cfg = load_config(
        ROOT / "experiments" / "ant_maze" / f"{variant}.toml",
        [
            "runtime.backend=local",
            "runtime.workers=1",
            "tracking.enabled=false",
            "env.max_episode_steps=20",
            "es.pairs=4",
            "es.batch_pairs=2",
            "es.eval_episodes=2",
            "es.meta_population=2",
            "es.cell_generations=2",
            "qdrl.max_env_steps=1000",
            f"checkpoint.dir={tmp_path / 'checkpoints'}",
        ],
    )
    summary = run_experiment(cfg, RunOptions(quiet=True, output_dir=tmp_path / "out"))
    assert summary["env_steps"] >= 1000 and summary["iterations"] >= 5
    assert np.isfinite(summary["best_score"]) and -70 < summary["best_score"] < -50
    assert summary["archive_size"] >= 1
    assert (tmp_path / "out" / "archive.csv").exists()


def test_me_es_explore_exploit_alternates_blocks_starting_with_exploit():
    algo = ESRun(_cfg("me-es-explore-exploit", "es.cell_generations=2"))
    modes = []
    train_es(algo, 10**12, lambda r: modes.append(algo.explore) or r.iteration >= 6)
    # The initial evaluation's report, then blocks of two generations: exploit, explore, exploit.
    assert modes[1:] == [False, False, True, True, False, False]
