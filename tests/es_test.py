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
from qdray.es.evaluate import Played


def test_centered_ranks_by_hand():
    # ranks 2, 0, 1 of 3 -> r / 2 - 0.5
    assert centered_ranks(np.array([3.0, 1.0, 2.0])).tolist() == [0.5, -0.5, 0.0]
    # Over the whole (n, 2) array, ravelled: 4 entries, ranks / 3 - 0.5.
    got = centered_ranks(np.array([[10.0, -1.0], [0.0, 5.0]]))
    np.testing.assert_allclose(got, [[0.5, -0.5], [-1 / 6, 1 / 6]])
    assert centered_ranks(np.array([7.0])).tolist() == [0.0]


def test_es_gradient_is_the_brute_force_sum():
    """Over the n pairs, as the ME-ES code divides it (tests/es_reference_test.py has it by
    hand); over the 2n episodes with es.gradient_divisor = "episodes"."""
    table = NoiseTable(seed=3, size=1000)
    rng = np.random.default_rng(0)
    dim, n = 7, 9
    offsets = table.sample_offsets(rng, dim, n)
    weights = rng.normal(size=(n, 2))
    want = np.zeros(dim)
    for i in range(n):
        want += (weights[i, 0] - weights[i, 1]) * table.noise[offsets[i] : offsets[i] + dim]
    got = es_gradient(weights, offsets, table, dim, chunk=4)
    np.testing.assert_allclose(got, want / n, rtol=1e-5)
    got = es_gradient(weights, offsets, table, dim, chunk=4, divisor="episodes")
    np.testing.assert_allclose(got, want / (2 * n), rtol=1e-5)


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
    toward zero). ``g`` is the gradient as es_gradient gives it, over the n pairs (the ME-ES
    code's), so the decay weighs half as much beside it as over the 2n episodes: that
    composition is worked by hand in tests/es_reference_test.py."""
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
    # Shares of the evaluation, as two workers play them (with their first chunk, or alone):
    # together, the episodes of the whole, each from the start it has there.
    (_, first), (_, second) = (
        ESEvaluator(cfg).perturbed(theta, offsets, 3, chunks, centre=(mean, 5, 2, None, rows))
        for chunks, rows in (([1], (0, 2)), ([], (2, 5)))
    )
    shares = [ESEvaluator(cfg).centre(mean, 5, 2, None, rows) for rows in ((0, 3), (3, 4), (4, 5))]
    for parts in ([first, second], shares):
        whole = Played.concatenate(parts)
        for f in ("returns", "final_outcomes", "lengths", "reached_goal"):
            np.testing.assert_array_equal(getattr(whole, f), getattr(alone, f))
    assert len(set(alone.returns.tolist())) == 5  # each episode from a start of its own
    with pytest.raises(ValueError, match="rows"):
        ev.centre(mean, 5, 2, None, (3, 6))


def test_shares_of_rows_are_contiguous_and_cover_them():
    from qdray.es.evaluate import share_rows

    assert share_rows(30, 2) == [(0, 15), (15, 30)]
    assert share_rows(5, 3) == [(0, 1), (1, 3), (3, 5)]
    assert share_rows(2, 4) == [(0, 1), (1, 2)]  # never an empty share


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
    # The budget counts the perturbations' steps; the summary gives both counts.
    assert summary["budget_env_steps"] == summary["perturbation_env_steps"] >= 1000
    assert (
        summary["perturbation_env_steps"] + summary["evaluation_env_steps"]
        == (summary["env_steps"])
    )
    assert summary["settings"]["es_policy"] == "me-es"
    assert np.isfinite(summary["best_score"]) and -70 < summary["best_score"] < -50
    assert summary["archive_size"] >= 1
    assert (tmp_path / "out" / "archive.csv").exists()


def test_me_es_explore_exploit_alternates_blocks_starting_with_exploit():
    algo = ESRun(_cfg("me-es-explore-exploit", "es.cell_generations=2"))
    modes = []
    train_es(algo, 10**12, lambda r: modes.append(algo.explore) or r.iteration >= 6)
    # The initial evaluation's report, then blocks of two generations: exploit, explore, exploit.
    assert modes[1:] == [False, False, True, True, False, False]


class _LineEnv:
    """Two episodes on a line: observation = position, a step adds the action's first
    coordinate; episode 0 ends (terminated) at its second step, episode 1 runs the horizon."""

    num_envs, max_episode_steps, outcome_dim = 2, 3, 1

    def reset(self, rng):
        self.pos, self.t = np.array([[1.0], [10.0]]), 0
        return self.pos.copy()

    def step(self, actions):
        self.t += 1
        self.pos = self.pos + actions[:, :1]
        terminated = np.array([self.t >= 2, False])
        return self.pos.copy(), np.ones(2), terminated, self.pos.copy()


class _Ones:
    n_actors = 2

    def act(self, obs):
        return np.ones((2, 1), np.float32)


def test_a_recording_episode_sums_its_first_observation_and_each_one_it_steps_to():
    """The ME-ES code's training rollout records the reset observation, then the observation
    every step returns, the terminal one included, and nothing after the episode ends
    (``simulate``: count = steps + 1). Episode 0: 1, 2, 3 (ends at its second step); episode 1
    is not recording. With noise, the noise reaches the env."""
    from qdray.es.evaluate import play

    played = play(_LineEnv(), _Ones(), None, record=np.array([True, False]))
    assert played.lengths.tolist() == [2, 3]
    assert played.obs_count.tolist() == [3, 0]
    assert played.obs_sum[:, 0].tolist() == [6.0, 0.0]
    assert played.obs_sumsq[:, 0].tolist() == [14.0, 0.0]
    # The ended episode is frozen: its return, outcome and goal flag are those of its last step.
    assert played.returns.tolist() == [2.0, 3.0]
    assert played.final_outcomes[:, 0].tolist() == [3.0, 13.0]
    assert played.reached_goal.tolist() == [True, False]
    noisy = play(_LineEnv(), _Ones(), None, noise=lambda: np.full((2, 1), 0.5))
    np.testing.assert_allclose(noisy.final_outcomes[:, 0], [1 + 2 * 1.5, 10 + 3 * 1.5])
    assert noisy.obs_sum is None  # nothing recorded, nothing kept


def test_perturbations_are_training_rollouts_and_the_mean_plays_without_noise():
    """es.action_noise perturbs the perturbations' actions alone; with es.obs_stats_prob = 1
    every perturbation's episode records its observations (its steps + 1 of them), and the
    mean's evaluation records none, played alone or in a chunk's batch."""
    from qdray.es.evaluate import ESEvaluator

    cfg = _cfg("es", "es.obs_stats_prob=1")
    ev = ESEvaluator(cfg)
    theta = np.full(ev.dim, 0.05, np.float32)
    offsets = ev.table.sample_offsets(np.random.default_rng(0), ev.dim, cfg.es.pairs)
    noisy, centre = ev.perturbed(theta, offsets, 1, [0, 1], centre=(theta, 3, 0))
    quiet, _ = ESEvaluator(_cfg("es", "es.action_noise=0")).perturbed(theta, offsets, 1, [0, 1])
    assert not np.array_equal(noisy[0].returns, quiet[0].returns)
    alone = ESEvaluator(_cfg("es", "es.action_noise=0")).centre(theta, 3, 0)
    np.testing.assert_array_equal(centre.returns, alone.returns)
    for chunk in noisy:
        np.testing.assert_array_equal(chunk.obs_count, chunk.lengths + 1)
    assert not centre.obs_count.any() and alone.obs_sum is None
    none, _ = ESEvaluator(_cfg("es", "es.obs_stats_prob=0")).perturbed(theta, offsets, 1, [0])
    assert not none[0].obs_count.any()


def test_the_statistics_grow_from_each_generations_recorded_observations():
    """After each generation the run's statistics are the last ones plus what its perturbations
    recorded (the evaluation read the old ones); an archived member, its statistics folded in,
    plays on raw observations as its network did on normalised ones."""
    from qdray.mlp import TanhPolicies

    algo = ESRun(_cfg("es", "es.obs_stats_prob=0.5"))
    grown = []
    perturbed = algo.parts.perturbed

    def recorded(*args):
        chunks, centre = perturbed(*args)
        grown.append(sum(int(c.obs_count.sum()) for c in chunks))
        return chunks, centre

    algo.parts.perturbed = recorded
    counts = []
    train_es(algo, 10**12, lambda r: counts.append(algo.obs_stats.count) or r.iteration >= 3)
    # The start evaluates and records nothing; then each generation adds its own recordings
    # (with the evaluation overlapped, the last generation's perturbations are played early).
    np.testing.assert_allclose(np.diff(counts), grown[:3])
    assert algo.history["obs"][0][1].tolist() == [1.0, 1.0]  # the start read mean 0, std 1
    mean, std = algo.history["obs"][-1]
    assert not np.allclose(std, 1.0)
    info = algo.env_info
    obs = np.random.default_rng(0).uniform(-1, 1, size=(1, info.obs_dim)).astype(np.float32)
    raw = TanhPolicies(algo.member_params(len(algo.history["obs"]) - 1)[None], 2, 2, algo.hidden)
    normed = TanhPolicies(algo.history["params"][-1][None], 2, 2, algo.hidden)
    np.testing.assert_allclose(raw.act(obs), normed.act((obs - mean) / std), atol=1e-5)


@pytest.mark.parametrize("count", ["perturbations", "total"])
def test_the_budget_counts_the_perturbations_or_every_step(count):
    """env_steps is the perturbations' steps plus the evaluations'; es.budget_count says which
    the budget is of: the run stops at the first iteration that reaches it, and each report
    says the count (budget_steps) beside env_steps. An iteration plays 16,000 perturbation
    steps and 800 evaluation ones (the start 800 too): at 33,000 the perturbations' count
    stops after 3 iterations (48,000), the total after 2 (32,000 + 2,400)."""
    algo = ESRun(_cfg("es", f"es.budget_count={count}"))
    reports = []
    train_es(algo, 33_000, reports.append)
    assert algo.iteration == (3 if count == "perturbations" else 2)
    assert algo.env_steps == algo.perturbation_steps + algo.evaluation_steps
    assert algo.evaluation_steps == 4 * 200 * (algo.iteration + 1)  # 4 episodes an iteration
    counted = [r.budget_steps for r in reports]
    assert counted[-1] >= 33_000 > counted[-2]
    assert counted[-1] == (algo.perturbation_steps if count == "perturbations" else algo.env_steps)
    assert reports[-1].metrics["es/perturbation_env_steps"] == algo.perturbation_steps
    summary = algo.step_summary()
    assert summary["budget_env_steps"] == counted[-1]
    assert summary["perturbation_env_steps"] + summary["evaluation_env_steps"] == algo.env_steps


def test_the_progress_line_gives_both_counts():
    import io

    from qdray.experiment import Progress
    from qdray.report import IterationReport

    out = io.StringIO()
    now = [0.0]
    progress = Progress(100_000, out, clock=lambda: now[0])
    now[0] = 2.0
    metrics = {
        "return/best_so_far": -3.0,
        "archive/size": 5.0,
        "es/perturbation_env_steps": 8_000.0,
        "es/evaluation_env_steps": 2_000.0,
    }
    progress(IterationReport(3, 10_000, 0, metrics, budget_steps=8_000))
    line = out.getvalue()
    assert "8,000/100,000 perturbations (+2,000 eval = 10,000)" in line
    assert "5000 steps/s" in line  # every env step played, over 2 s
    assert "left 23s" in line  # 92,000 perturbation steps at 4,000 a second


def test_a_checkpoint_config_from_before_the_me_es_code_keeps_its_old_es():
    """A checkpoint's config names every key of the qdray that wrote it: an ES run's without
    es.policy was written before the ME-ES code's ES, and resumes with the values it ran."""
    from qdray.config import ES_BEFORE_ME_ES_CODE, load_config_text, to_toml

    for env in ("point_maze", "ant_maze"):
        text = to_toml(load_config(ROOT / "experiments" / env / "nsra-es.toml"))
        new = set(ES_BEFORE_ME_ES_CODE) | {"grid_bounds", "init_scale", "obs_stats_prob"}
        old = "\n".join(line for line in text.splitlines() if line.split(" = ")[0] not in new)
        cfg = load_config_text(old)
        assert {k: getattr(cfg.es, k) for k in ES_BEFORE_ME_ES_CODE} == ES_BEFORE_ME_ES_CODE
        from qdray.envs import ENVS

        assert cfg.es.grid_bounds == ENVS[cfg.env.id].outcome_bounds
        assert load_config_text(text).es.policy == "me-es"  # a config of now stays as it is
