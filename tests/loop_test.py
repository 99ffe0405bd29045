"""The loop: every variant runs, the same seed gives the same run, the roles and selection hold."""

import dataclasses

import numpy as np
import pytest
from conftest import SMOKE

from qdray.archive import novelty
from qdray.config import PARTITION_RULES, ROLE_ASSIGNMENTS, load_config
from qdray.envs import ant_maze
from qdray.loop import (
    QDRL,
    Generation,
    _unique_rows,
    drawn_rows,
    potential_shaping,
    shaped_novelty,
    shaped_rewards,
    train,
)
from qdray.replay import Batch
from qdray.report import score_mark_key
from qdray.selection import deal_roles
from qdray.td3 import DIVERSITY, QUALITY, BatchedActors, PopulationLearner

VARIANTS = ["qd-td3", "d-td3-pareto", "d-td3", "q-td3-pareto", "q-td3"]


def run(*overrides, steps=2_400):
    cfg = load_config(SMOKE, [f"qdrl.max_env_steps={steps}", *overrides])
    reports = []
    algo = train(QDRL(cfg), cfg.qdrl.max_env_steps, reports.append)
    return algo, reports


@pytest.mark.parametrize("variant", VARIANTS)
def test_every_variant_runs(variant):
    algo, reports = run(f"qdrl.variant={variant}")
    assert algo.env_steps >= 2_400
    assert algo.gradient_steps > 0
    assert len(algo.archive) >= 1
    assert len(algo.parts.learner.buffer) == algo.env_steps  # every transition stored, none twice
    expected_roles = {"qd-td3": [0, 0, 1, 1], "q-td3": [0] * 4, "q-td3-pareto": [0] * 4}.get(
        variant, [1] * 4
    )
    assert sorted(algo.generation.roles.tolist()) == expected_roles
    last = reports[-1].metrics
    assert np.isfinite([v for k, v in last.items()]).all()
    # Only the critics of the roles that the variant trains exist.
    assert ("critic_loss/quality" in last) == (variant != "d-td3" and variant != "d-td3-pareto")
    assert ("critic_loss/diversity" in last) == (variant in ("qd-td3", "d-td3", "d-td3-pareto"))


def _metrics_without_time(reports):
    return [{k: v for k, v in r.metrics.items() if not k.startswith("time/")} for r in reports]


def test_same_seed_same_run():
    a, ra = run("seed=3")
    b, rb = run("seed=3")
    assert _metrics_without_time(ra) == _metrics_without_time(rb)
    np.testing.assert_array_equal(a.archive.outcomes, b.archive.outcomes)
    np.testing.assert_array_equal(a.generation.params, b.generation.params)


def test_other_seed_other_run():
    _, ra = run("seed=3")
    _, rb = run("seed=4")
    assert _metrics_without_time(ra) != _metrics_without_time(rb)


def test_gradient_steps_follow_the_ratio():
    # smoke.toml: ratio 0.25. Each iteration trains int(previous evaluation's steps * 0.25).
    algo, reports = run()
    steps = [r.env_steps for r in reports]
    played = np.diff([0, *steps])
    expected = sum(int(p * 0.25) for p in played[:-1])
    assert algo.gradient_steps == expected


def test_pareto_variants_select_from_the_archive():
    algo, _ = run("qdrl.variant=qd-td3")
    generation = algo.select()
    assert set(generation.parents.tolist()) <= set(algo.archive.ids.tolist())
    np.testing.assert_array_equal(
        generation.params[0],
        algo.archive.params(np.flatnonzero(algo.archive.ids == generation.parents[0]))[0],
    )


def _best_at_their_role(parents, roles, quality_of, novelty_of) -> bool:
    """Each role's members score at least as well at it as any member of the other role that
    does not hold both roles."""
    for role, score in ((QUALITY, quality_of), (DIVERSITY, novelty_of)):
        mine = {int(p) for p, r in zip(parents, roles, strict=True) if r == role}
        others = {int(p) for p, r in zip(parents, roles, strict=True) if r != role} - mine
        if others and min(score[p] for p in mine) < max(score[p] for p in others):
            return False
    return True


@pytest.mark.parametrize("assignment", ROLE_ASSIGNMENTS)
def test_partition_rules_give_every_selected_member_exactly_one_role(assignment):
    """A rule in PARTITION_RULES deals the N selected positions to N/2 quality and N/2
    diversity actors, each selected position to exactly one actor; by_novelty and by_score,
    qdray's extensions, are the only rules allowed to repeat a member (and they do)."""
    algo, _ = run("qdrl.variant=qd-td3", "qdrl.n_actors=6", steps=4_000)
    keeper, rng = algo.parts.archive, np.random.default_rng(1)
    scores = keeper._scores()
    roles = np.array([QUALITY, DIVERSITY] * 3)
    repeated = []
    for _ in range(20):
        chosen = rng.choice(len(scores), size=6, replace=False)  # distinct, as a selection is
        dealt = deal_roles(assignment, chosen, scores[chosen], roles, rng)
        assert dealt.shape == (6,) and set(dealt.tolist()) <= set(chosen.tolist())
        repeated.append(len(set(dealt.tolist())) < 6)
        if assignment in PARTITION_RULES:
            assert sorted(dealt.tolist()) == sorted(chosen.tolist())
    assert any(repeated) == (assignment not in PARTITION_RULES)


def test_per_actor_batches_give_every_actor_its_own_indices():
    """Each gradient step, each of the N actors gets its own batch: N index sets of batch_size
    drawn from the buffer, none two alike; with td3.batch_mode = "shared", one set a step."""
    for mode, shape in (("per_actor", (4, 64)), ("shared", (64,))):
        algo, _ = run(f"td3.batch_mode={mode}", steps=1_600)
        learner, seen = algo.parts.learner, []
        get = learner.buffer.get
        learner.buffer.get = lambda idx, seen=seen, get=get, **kw: (
            seen.append(idx) or get(idx, **kw)
        )
        algo.update(algo.select())
        (idx,) = seen
        assert idx.shape[1:] == shape and idx.shape[0] == int(algo.last_eval_steps * 0.25)
        if mode == "per_actor":
            for step in idx:
                assert len({tuple(row) for row in step.tolist()}) == 4


@pytest.mark.parametrize(
    "reference, transform",
    [("archive", "linear"), ("visited", "linear"), ("buffer", "linear"), ("buffer", "log")],
)
def test_novelty_rewards_are_scored_against_the_chosen_reference(reference, transform):
    """The diversity critic's reward is novelty_scale x the k-NN novelty of each sampled outcome
    (or log(1 + that) with the 'log' transform), against the archive's final outcomes (the
    paper), one outcome per visited cell, or a sample of the replay buffer's outcomes drawn
    without replacement."""
    scale, size = 7.0, 500
    algo, _ = run(
        f"qdrl.novelty_reference={reference}",
        f"qdrl.novelty_scale={scale}",
        f"qdrl.reference_size={size}",
        f"qdrl.novelty_transform={transform}",
        steps=1_600,
    )
    learner, seen = algo.parts.learner, {}
    get, update, score = learner.buffer.get, learner.learner.update, learner._novelty_at

    def record(name, function, value_of):
        def wrapped(*args, **kwargs):
            seen.setdefault(name, value_of(args))
            return function(*args, **kwargs)

        return wrapped

    learner.buffer.get = record("indices", get, lambda args: args[0])
    learner.learner.update = record("novelty", update, lambda args: args[3])
    learner._novelty_at = record("reference", score, lambda args: args[1])
    archive_outcomes = algo.parts.archive.outcomes()
    algo.update(algo.select())
    # The sampled rows' outcomes, which the learner scores by row without gathering them.
    outcomes = learner.buffer.outcomes(seen["indices"]).reshape(-1, 2)
    stored = get(np.arange(len(learner.buffer))).outcomes
    if reference == "visited":
        cells = np.unique(np.floor(stored / 0.02).astype(np.int64), axis=0)
        points = learner.visited.points
        # One point per visited cell, each inside its own cell: every stored outcome's cell.
        assert len(points) == len(cells) > len(archive_outcomes)
        np.testing.assert_array_equal(
            np.unique(np.floor(points / 0.02).astype(np.int64), axis=0), cells
        )
    elif reference == "buffer":
        points = seen["reference"]
        assert len(stored) > size and points.shape == (size, 2) and learner.visited is None
        # Each of them a stored outcome, and no row drawn twice more often than it is stored.
        rows, counts = np.unique(points, axis=0, return_counts=True)
        stored_rows, stored_counts = np.unique(stored, axis=0, return_counts=True)
        where = {tuple(r): c for r, c in zip(stored_rows.tolist(), stored_counts, strict=True)}
        assert all(c <= where[tuple(r)] for r, c in zip(rows.tolist(), counts, strict=True))
    else:
        assert learner.visited is None
        points = archive_outcomes
    np.testing.assert_array_equal(seen["reference"], points)
    expected = scale * novelty(outcomes, points, 10)
    if transform == "log":
        expected = np.log1p(expected)
    np.testing.assert_allclose(seen["novelty"].reshape(-1), expected, rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("assignment", ["by_score", "by_novelty", "random", "novelty_half"])
def test_roles_go_to_the_selected_members_by_score_or_at_random(assignment):
    algo, _ = run("qdrl.variant=qd-td3", f"qdrl.role_assignment={assignment}", steps=4_000)
    ids = algo.archive.ids.tolist()
    quality_of = dict(zip(ids, algo.archive.quality.tolist(), strict=True))
    novelty_of = dict(zip(ids, algo.archive.member_novelty().tolist(), strict=True))
    dealt_by_score, most_novel_to_diversity, shared = [], [], []
    for _ in range(20):
        generation = algo.select()
        parents, roles = generation.parents.tolist(), generation.roles
        assert sorted(roles.tolist()) == [QUALITY, QUALITY, DIVERSITY, DIVERSITY]
        dealt_by_score.append(_best_at_their_role(parents, roles, quality_of, novelty_of))
        diversity = [p for p, r in zip(parents, roles, strict=True) if r == DIVERSITY]
        quality = [p for p, r in zip(parents, roles, strict=True) if r == QUALITY]
        others = set(quality) - set(diversity)
        least_novel = min(novelty_of[p] for p in diversity)
        most_novel_to_diversity.append(
            not others or least_novel >= max(novelty_of[p] for p in others)
        )
        shared.append(bool(set(diversity) & set(quality)))
    if assignment == "by_score":
        assert all(dealt_by_score)
    elif assignment == "novelty_half":
        assert all(most_novel_to_diversity)
        assert not any(shared)
    elif assignment == "by_novelty":
        # The diversity actors hold the most novel; the quality actors, drawn at random from
        # all the selected, sometimes hold the same members and then not the best in quality.
        assert all(most_novel_to_diversity)
        assert any(shared)
        assert not all(dealt_by_score)
    else:
        assert not all(dealt_by_score)
        assert not any(shared)


def test_no_selection_variants_carry_the_generation_on():
    algo, _ = run("qdrl.variant=d-td3")
    assert algo.select() is algo.generation


def test_noiseless_archive_episode_counts_both_episodes():
    algo, _ = run("rollout.archive_episode=noiseless", steps=1_600)
    assert (
        len(algo.parts.learner.buffer) == algo.env_steps
    )  # both episodes of every actor are stored
    [transitions], [scored], _ = algo.evaluate(algo.generation)
    assert len(transitions.lengths) == 8 and len(scored.lengths) == 4
    # The archive's episodes are the noiseless ones: their actions are the policies' own.
    actors = BatchedActors(algo.generation.params, 2, 2, algo.cfg.td3.actor_hidden)
    first_steps = np.concatenate([[0], np.cumsum(scored.lengths)[:-1]])
    np.testing.assert_allclose(
        actors.act(scored.obs[first_steps]), scored.actions[first_steps], atol=1e-6
    )
    noisy_first = np.concatenate([[0], np.cumsum(transitions.lengths)[:3]])
    assert not np.allclose(
        actors.act(transitions.obs[noisy_first]), transitions.actions[noisy_first]
    )
    assert QUALITY in algo.generation.roles and DIVERSITY in algo.generation.roles


def test_best_return_is_the_archives_episodes_not_the_noisy_ones():
    algo, _ = run("rollout.archive_episode=noiseless", steps=1_600)
    before = algo.best_return
    transitions, scored, stats = algo.evaluate(algo.generation)
    for part in algo.parts.get(transitions):
        part.returns[:] = 1e6  # the buffer's (noisy) episodes far better than anything scored
    _, stats = algo.store(algo.generation, transitions, scored, stats)
    assert algo.best_return == max(before, float(stats.scored_returns.max()))
    assert algo.best_return < 1e6


def _store_with_goals(algo, scored_in_goal: bool, buffer_in_goal: bool):
    """Evaluates the generation and stores it as if its episodes had ended (or not) in the goal:
    the archive's episodes ``scored_in_goal``, the buffer's ``buffer_in_goal``."""
    transitions, scored, stats = algo.evaluate(algo.generation)
    for part in algo.parts.get(stats):
        part.scored_reached_goal[:] = scored_in_goal
        part.reached_goal[:] = buffer_in_goal
    algo.store(algo.generation, transitions, scored, stats)
    return algo.env_steps


def test_a_policy_reaches_the_goal_when_an_archive_episode_does_not_a_noisy_one():
    algo, _ = run("rollout.archive_episode=noiseless", steps=1_600)
    assert algo.goal_reached_at is None and algo.exploration_goal_reached_at is None
    # A noisy buffer episode in the goal is exploration's, not a policy's.
    noisy_at = _store_with_goals(algo, scored_in_goal=False, buffer_in_goal=True)
    assert algo.goal_reached_at is None and algo.exploration_goal_reached_at == noisy_at
    # The archive's (noiseless) episode in the goal: a policy reached it; the first step stays.
    scored_at = _store_with_goals(algo, scored_in_goal=True, buffer_in_goal=True)
    assert algo.goal_reached_at == scored_at > noisy_at
    assert algo.exploration_goal_reached_at == noisy_at
    _store_with_goals(algo, scored_in_goal=True, buffer_in_goal=True)
    assert algo.goal_reached_at == scored_at  # the first one, not the latest


def test_with_the_noisy_episode_scored_both_goal_steps_are_the_same():
    algo, _ = run(steps=800)
    at = _store_with_goals(algo, scored_in_goal=True, buffer_in_goal=True)
    assert algo.goal_reached_at == algo.exploration_goal_reached_at == at
    # A real rollout: the scored stats are the buffer's own episodes.
    [transitions], [scored], [stats] = algo.evaluate(algo.generation)
    assert transitions is scored
    np.testing.assert_array_equal(stats.reached_goal, stats.scored_reached_goal)


@pytest.mark.parametrize("archive_episode", ["noisy", "noiseless"])
def test_a_checkpoint_with_one_goal_step_loads_it_as_what_it_counted(archive_episode, capsys):
    algo, _ = run(f"rollout.archive_episode={archive_episode}", steps=800)
    state = algo.state_dict()
    state["counters"].pop("exploration_goal_reached_at")
    state["counters"]["goal_reached_at"] = 1_234  # counted any episode then
    again = QDRL(algo.cfg)
    again.load_state_dict(state)
    assert again.exploration_goal_reached_at == 1_234
    if archive_episode == "noisy":  # the scored episode was the buffer's: the same count
        assert again.goal_reached_at == 1_234
    else:  # which policy reached it was not kept: counted from here on, and the run says so
        assert again.goal_reached_at is None
        assert "counted any episode" in capsys.readouterr().err


def test_train_stops_when_the_callback_says_so():
    cfg = load_config(SMOKE)
    seen = []

    def stop_after_two(report):
        seen.append(report.iteration)
        return report.iteration == 2

    algo = train(QDRL(cfg), cfg.qdrl.max_env_steps, stop_after_two)
    assert seen == [0, 1, 2] and algo.iteration == 2


def test_score_is_minus_the_final_distance_to_the_goal():
    import dataclasses

    cfg = load_config(SMOKE, ["qdrl.max_env_steps=2400"])
    algo = QDRL(cfg)
    goal = np.asarray(algo.env_info.goal[:2])
    reports = []
    train(algo, cfg.qdrl.max_env_steps, reports.append)
    best = [r.metrics["score/best"] for r in reports]
    assert all(-3.0 < b <= 0.0 for b in best)
    np.testing.assert_allclose(
        [r.metrics["score/best_so_far"] for r in reports], np.maximum.accumulate(best)
    )
    assert all(r.metrics["score/mean"] <= r.metrics["score/best"] for r in reports)
    # The archive keeps scored outcomes only, so its best score cannot beat the run's.
    archive_scores = -np.linalg.norm(algo.archive.outcomes - goal, axis=1)
    assert archive_scores.max() <= algo.best_score + 1e-12
    assert algo.threshold_reached_at is None  # POINT-MAZE has no threshold

    # A threshold that the same run crosses part-way.
    threshold = float(np.median(best))
    crossing = next(r.env_steps for r in reports if r.metrics["score/best"] >= threshold)
    again = QDRL(cfg)
    marks = (threshold, 0.5)  # one crossed part-way, one above any score (minus a distance)
    again.env_info = dataclasses.replace(
        again.env_info, score_threshold=threshold, score_marks=marks
    )
    again.score_reached_at = {score_mark_key(m): None for m in marks}
    train(again, cfg.qdrl.max_env_steps)
    assert again.threshold_reached_at == crossing
    assert again.score_reached_at == {
        score_mark_key(threshold): crossing,
        "steps_to_score_0.5": None,
    }
    # Kept by a checkpoint; a checkpoint from before the marks counts them from the resume on.
    state = again.state_dict()
    resumed = QDRL(cfg)
    resumed.load_state_dict(state)
    assert resumed.score_reached_at == again.score_reached_at
    del state["counters"]["score_reached_at"]
    older = QDRL(cfg)
    older.load_state_dict(state)
    assert older.score_reached_at == {}  # POINT-MAZE has no marks
    # One from before the marks with a threshold step: that step is kept.
    state["counters"]["threshold_reached_at"] = crossing
    oldest = QDRL(cfg)
    oldest.env_info = again.env_info
    oldest.load_state_dict(state)
    assert oldest.threshold_reached_at == crossing
    assert oldest.score_reached_at[score_mark_key(threshold)] == crossing


ANT_QUICK = SMOKE.parents[1] / "ant_maze" / "quick.toml"


def run_tiny_ant(steps: int, *overrides):
    """ANT-MAZE's quick config shrunk to seconds: 2 actors, 50-step episodes, ratio 0.05,
    batches of 32, ``steps`` env steps."""
    cfg = load_config(
        ANT_QUICK,
        [
            "qdrl.n_actors=2",
            "env.max_episode_steps=50",
            f"qdrl.max_env_steps={steps}",
            "qdrl.gradient_steps_ratio=0.05",
            "td3.batch_size=32",
            *overrides,
        ],
    )
    reports = []
    return train(QDRL(cfg), cfg.qdrl.max_env_steps, reports.append), reports


@pytest.mark.parametrize("quality", ["discounted", "final"])
def test_ant_maze_runs_with_short_episodes(quality):
    algo, reports = run_tiny_ant(300, f"qdrl.selection_quality={quality}")
    assert algo.env_steps == 300 and [r.env_steps for r in reports] == [100, 200, 300]
    assert algo.gradient_steps == 2 * int(100 * 0.05)
    last = reports[-1].metrics
    # A random ant stays near its start, 60 from the goal.
    assert -62 < last["score/best"] < -58 and algo.threshold_reached_at is None
    final_scores = -np.linalg.norm(algo.archive.outcomes - algo.env_info.goal[:2], axis=1)
    # With 'final' the archive's quality is minus the final distance; the discounted return of
    # 50 steps of about -60 is far below it.
    if quality == "final":
        np.testing.assert_allclose(algo.archive.quality, final_scores, rtol=1e-5)
    else:
        assert (algo.archive.quality < 10 * final_scores).all()


@pytest.mark.parametrize("variant", ["qd-td3", "q-td3"])
def test_a_short_run_of_the_qdray_ant_preset_learns_and_fills_its_archive(variant):
    # The one-machine preset's path: its sizes (4 actors, 128/128, ratio 0.05), short episodes.
    path = ANT_QUICK.parent / f"qdray-ant-{variant}.toml"
    cfg = load_config(path, ["env.max_episode_steps=50", "qdrl.max_env_steps=800"])
    assert (cfg.preset, cfg.qdrl.n_actors, cfg.td3.critic_hidden) == ("qdray-ant", 4, (128, 128))
    reports = []
    algo = train(QDRL(cfg), cfg.qdrl.max_env_steps, reports.append)
    assert [r.env_steps for r in reports] == [200, 400, 600, 800]
    assert algo.gradient_steps == 3 * int(200 * cfg.qdrl.gradient_steps_ratio) > 0
    sizes = [r.metrics["archive/size"] for r in reports]
    assert sizes[-1] > sizes[0] and sizes == sorted(sizes)  # a growing archive
    assert np.isfinite(algo.best_score) and -65 < algo.best_score < 0
    assert all(np.isfinite(r.metrics["critic_loss/quality"]) for r in reports[1:])


def test_drawn_rows_are_each_drawn_row_once():
    """The update phase queries novelty once for each buffer row its batches drew: the distinct
    indices, in order, whatever the indices' shape and however often a row was drawn."""
    rng = np.random.default_rng(0)
    for size, shape in ((50, (40, 4, 25)), (5_000, (3, 7)), (1, (2, 2))):
        indices = rng.integers(0, size, shape)
        np.testing.assert_array_equal(drawn_rows(indices, size), np.unique(indices))
    assert drawn_rows(np.array([3, 3, 0]), 10).tolist() == [0, 3]


@pytest.mark.parametrize("dim", [2, 3])
def test_unique_rows_give_every_row_its_own_novelty(dim):
    rng = np.random.default_rng(0)
    episodes = rng.uniform(-1, 1, (50, dim)).astype(np.float32)
    rows = episodes[rng.integers(0, 50, 4000)]  # many copies of few rows, as in a batch
    first, inverse = _unique_rows(np.ascontiguousarray(rows))
    assert len(first) == len(np.unique(rows, axis=0))
    np.testing.assert_array_equal(rows[first][inverse], rows)
    reference = rng.uniform(-1, 1, (30, dim))
    np.testing.assert_array_equal(
        novelty(rows[first], reference, 10)[inverse], novelty(rows, reference, 10)
    )


def test_phase_novelty_is_each_drawn_outcome_scored_alone():
    """Scoring each distinct drawn row, then each distinct outcome among them, gives every draw
    the novelty a query of its own outcome gives, bit for bit, with repeated rows and repeated
    outcomes at different rows (episodes pinned on a wall)."""
    algo, _ = run(steps=1_600)
    learner = algo.parts.learner
    rng = np.random.default_rng(1)
    size = len(learner.buffer)
    # A buffer whose rows repeat a few outcomes, as pinned episodes make them.
    outcomes = learner.buffer._data["outcomes"]
    outcomes[: size // 2] = outcomes[rng.integers(0, 5, size // 2)]
    idx = rng.integers(0, size, (30, 4, 16))
    reference = rng.uniform(-1, 1, (40, 2))
    expected = novelty(learner.buffer.outcomes(idx).reshape(-1, 2), reference, 10)
    scores = learner._novelty_at(idx, reference)
    assert scores.shape == idx.shape and scores.dtype == np.float32
    np.testing.assert_array_equal(scores.reshape(-1), expected.astype(np.float32))


@pytest.mark.slow
def test_a_run_with_the_default_backend_compiles_once_and_logs_it():
    # runtime.learner_backend = auto: compiled here (g++ and a supported torch), timed once.
    settings = ("runtime.learner_backend=auto", "td3.actor_hidden=[8, 8]", "seed=5")
    algo, reports = run(*settings)
    runner = algo.parts.learner.learner.runner
    assert runner.backend == "compile" and runner.graphs == 2
    trained = [r.metrics for r in reports if "learner/compiled" in r.metrics]  # not the first
    assert len(trained) == len(reports) - 1
    compiled = [m["learner/compiled"] for m in trained]
    compile_s = [m["time/compile_s"] for m in trained]
    assert compiled == [1.0] * len(trained)
    assert compile_s[0] > 0 and len(set(compile_s)) == 1  # paid in the first phase, never again
    # The same seed on the compiled step gives the same run, metric for metric.
    again, reports_again = run(*settings)
    assert _metrics_without_time(reports) == _metrics_without_time(reports_again)
    np.testing.assert_array_equal(algo.generation.params, again.generation.params)


def test_an_iteration_reports_how_far_its_policies_moved_and_how_often_at_the_bound():
    algo, reports = run("rollout.archive_episode=noiseless", steps=1_600)
    for r in reports:
        assert 0.0 <= r.metrics["policy/at_bound"] <= 1.0
        assert 0.0 <= r.metrics["policy/moved_mean"] <= r.metrics["policy/moved_max"]
    # The last iteration's numbers are those of its archive (noiseless) episodes.
    [_], [scored], [stats] = algo.evaluate(algo.generation)
    np.testing.assert_allclose(stats.scored_moved, scored.moved)
    assert stats.scored_at_bound == scored.actions_at_bound
    assert stats.scored_action_coords == scored.actions.size
    # Actors pinned at the bound (a saturated tanh): every coordinate counts.
    pinned = algo.generation.params.copy()
    pinned[:, -2:] = 50.0  # the output layer's biases
    unselected = np.full(len(pinned), -1)
    [_], [_], [stats] = algo.evaluate(Generation(pinned, algo.roles.copy(), unselected))
    assert stats.scored_at_bound == stats.scored_action_coords


@pytest.mark.parametrize("kind", ["held", "uniform", "sine"])
def test_a_warm_up_fills_the_buffer_with_random_actions_and_earns_no_gradient_steps(kind):
    algo, reports = run_tiny_ant(400, "rollout.warmup_rounds=2", f"rollout.warmup_actions={kind}")
    # Two rounds of two 50-step random episodes, then the initial population's and iteration 1's.
    assert [r.env_steps for r in reports] == [300, 400]
    assert algo.gradient_steps == int(100 * 0.05)  # the warm-up's 200 steps earn none
    buffer = algo.parts.learner.buffer
    assert len(buffer) == algo.env_steps == 400
    actions = buffer.state_dict()["actions"]
    warm, policies = actions[:200], actions[200:]
    if kind == "held":
        assert (np.abs(warm) == 1).all()
        episode = warm[:50]  # held 20 steps, then drawn again
        assert (episode[:20] == episode[0]).all() and (episode[20:40] == episode[20]).all()
        assert (episode[19] != episode[20]).any()
    elif kind == "sine":
        episode = warm[:50].astype(float)  # per torque a * sin(omega t + phase), a = 1
        t = np.arange(50)
        for j in range(episode.shape[1]):
            # The period lies in 20-80 steps: fit omega on a grid, the residual is rounding.
            omegas = 2 * np.pi / np.linspace(20, 80, 2001)
            basis = [np.c_[np.sin(w * t), np.cos(w * t)] for w in omegas]
            fits = [np.linalg.lstsq(b, episode[:, j], rcond=None) for b in basis]
            best = min(
                range(len(omegas)),
                key=lambda i: np.sum((basis[i] @ fits[i][0] - episode[:, j]) ** 2),
            )
            amplitude = np.hypot(*fits[best][0])
            assert amplitude == pytest.approx(1.0, abs=0.02)
        assert not np.allclose(warm[:50], warm[50:100])  # each episode draws its own
    else:
        assert np.abs(warm).max() <= 1 and 0.4 < np.abs(warm).mean() < 0.6
    assert np.abs(policies).mean() < 0.3  # untrained actors, near 0, plus noise of std 0.1


def test_the_paper_s_run_has_no_warm_up():
    assert load_config(SMOKE).rollout.warmup_rounds == 0
    assert load_config(ANT_QUICK.parent / "qd-td3.toml").rollout.warmup_rounds == 0


# --- qdray's reward shaping (td3.reward_shaping = "potential") -----------------------------------


def _ant_obs(xy: np.ndarray) -> np.ndarray:
    """ANT-MAZE observations whose torso is at ``xy (n, 2)`` (the rest zeros)."""
    obs = np.zeros((len(xy), 29), np.float32)
    obs[:, :2] = (xy - ant_maze.OBS_XY_SHIFT) / ant_maze.OBS_XY_SCALE
    return obs


def test_potential_shaping_on_ant_maze_is_the_progress_toward_the_goal_by_hand():
    cfg = load_config(ANT_QUICK, ["td3.reward_shaping=potential", "td3.gamma=0.99"])
    goal = ant_maze.GOAL
    # From 60 to 59.9 from the goal (progress 0.1), from 20 to 20.05 (back 0.05), and a step
    # that ends in a terminal state at distance 3 (its potential counts as 0).
    s = np.array([goal + [-60.0, 0.0], goal + [0.0, 20.0], goal + [4.0, 0.0]])
    s_next = np.array([goal + [-59.9, 0.0], goal + [0.0, 20.05], goal + [3.0, 0.0]])
    rewards = -np.linalg.norm(s_next - goal, axis=1).astype(np.float32)  # the env's: -d(s')
    batch = Batch(
        obs=_ant_obs(s),
        actions=np.zeros((3, 8), np.float32),
        outcomes=None,
        rewards=rewards,
        next_obs=_ant_obs(s_next),
        terminated=np.array([False, False, True]),
    )
    shaped = shaped_rewards(cfg, batch)
    assert shaped.dtype == np.float32 and shaped.shape == (3,)
    # (d(s) - d(s')) / (1 - gamma), and r - Phi(s) = -3 + 4 / 0.01 into the terminal state;
    # the torso's x, y come back from float32 observations to about 4e-6 (times 100 here).
    np.testing.assert_allclose(shaped, [10.0, -5.0, -3.0 + 400.0], atol=2e-3)


def test_potential_shaping_keeps_the_greedy_actions_of_a_tabular_maze():
    """Q* by value iteration on a grid with a wall, the env's reward against the shaped one:
    the same greedy action in every state, though the values differ."""
    size, gamma = 7, 0.9
    goal = np.array([6.0, 0.0])
    wall = {(3, y) for y in range(0, 6)}  # the straight way is walled: the route goes round
    states = [(x, y) for x in range(size) for y in range(size) if (x, y) not in wall]
    index = {s: i for i, s in enumerate(states)}
    moves = [(1, 0), (-1, 0), (0, 1), (0, -1), (0, 0)]

    def after(s, m):
        t = (s[0] + m[0], s[1] + m[1])
        return t if t in index else s

    def distance(s):
        return np.linalg.norm(np.asarray(s, float) - goal)

    terminal = {tuple(goal.astype(int))}
    nxt = np.array([[index[after(s, m)] for m in moves] for s in states])
    env_reward = np.array([[-distance(after(s, m)) for m in moves] for s in states])
    done = np.array([[after(s, m) in terminal for m in moves] for s in states])
    # The env's potential, R(s) / (1 - gamma), with noise: any potential keeps the greedy
    # actions, and an arbitrary one shows a wrong discount or terminal state where R's would not.
    noise = np.random.default_rng(0).normal(0.0, 20.0, len(states))
    phi = np.array([-distance(s) / (1 - gamma) for s in states]) + noise
    shaped = potential_shaping(env_reward, phi[:, None], phi[nxt], done, gamma).astype(float)

    def q_star(reward):
        q = np.zeros(reward.shape)
        for _ in range(2_000):
            q = reward + gamma * np.where(done, 0.0, q.max(axis=1)[nxt])
        return q

    q_env, q_shaped = q_star(env_reward), q_star(shaped)
    live = [i for i, s in enumerate(states) if s not in terminal]
    assert not np.allclose(q_env[live], q_shaped[live])
    # The same greedy actions: each one's greedy choice is optimal for the other (ties, as
    # between two equally short ways round, may fall either way).
    for i in live:
        assert q_env[i, q_shaped[i].argmax()] == pytest.approx(q_env[i].max(), abs=1e-6)
        assert q_shaped[i, q_env[i].argmax()] == pytest.approx(q_shaped[i].max(), abs=1e-6)
    # The wall matters: from (2, 0) the greedy move is not the one straight toward the goal.
    assert moves[q_env[index[(2, 0)]].argmax()] != (1, 0)


def test_with_shaping_the_quality_critic_learns_progress_and_the_archive_the_envs_return(
    monkeypatch,
):
    seen = []
    update = PopulationLearner.update

    def spy(self, obs, actions, rewards, *rest):
        seen.append(np.array(rewards))
        return update(self, obs, actions, rewards, *rest)

    monkeypatch.setattr(PopulationLearner, "update", spy)
    algo, _ = run_tiny_ant(300, "qdrl.variant=q-td3", "td3.reward_shaping=potential")
    buffer = algo.parts.learner.buffer
    stored = buffer.get(np.arange(len(buffer)))
    # The buffer keeps the env's reward, minus the distance after each step (about -60)...
    np.testing.assert_allclose(
        stored.rewards, -np.linalg.norm(stored.outcomes - ant_maze.GOAL, axis=1), rtol=1e-5
    )
    # ...and the archive the returns of it: 50 steps of about -60, discounted (Appendix B).
    assert (algo.archive.quality < -2_000).all()
    # The critic learns progress: a resting ant moves thousandths a step, times 100.
    assert seen and all(np.abs(r).mean() < 5.0 for r in seen)


def test_shaping_refuses_an_env_without_a_state_reward(monkeypatch):
    from qdray.config import ConfigError
    from qdray.envs import ENVS

    info = ENVS["qdray/AntMaze-v0"]
    monkeypatch.setitem(ENVS, "qdray/AntMaze-v0", dataclasses.replace(info, state_reward=None))
    with pytest.raises(ConfigError, match="td3.reward_shaping"):
        load_config(ANT_QUICK, ["td3.reward_shaping=potential"])


# --- qdray's novelty shaping (td3.novelty_shaping = "potential") ---------------------------------


def test_novelty_shaping_on_ant_maze_is_the_gain_in_novelty_by_hand():
    cfg = load_config(ANT_QUICK, ["td3.novelty_shaping=potential", "td3.gamma=0.9"])
    reference = np.array([[0.0, 0.0], [10.0, 0.0]])
    cfg.archive.k = 1  # the squared distance to the nearest reference point
    # From 1 to 2 away from (0, 0) (novelty 1 -> 4), from 4 to 3 away from (10, 0) (16 -> 9),
    # and a step into a terminal state 5 from (0, 0) (its potential counts as 0).
    s = np.array([[1.0, 0.0], [6.0, 0.0], [0.0, 4.0]])
    s_next = np.array([[2.0, 0.0], [7.0, 0.0], [0.0, 5.0]])
    rewards_d = novelty(s_next, reference, 1).astype(np.float32)  # r_D at each step's outcome
    np.testing.assert_allclose(rewards_d, [4.0, 9.0, 25.0])
    batch = Batch(
        obs=_ant_obs(s),
        actions=np.zeros((3, 8), np.float32),
        outcomes=s_next.astype(np.float32),
        rewards=np.zeros(3, np.float32),
        next_obs=_ant_obs(s_next),
        terminated=np.array([False, False, True]),
    )
    shaped = shaped_novelty(cfg, batch, rewards_d, reference)
    assert shaped.dtype == np.float32 and shaped.shape == (3,)
    # (r_D(s') - r_D(s)) / (1 - gamma), and r_D(s') - Phi(s) = 25 - 16 / 0.1 into the terminal
    # state; the x, y come back from float32 observations to about 4e-6.
    np.testing.assert_allclose(shaped, [30.0, -70.0, 25.0 - 160.0], atol=2e-3)
    # The transform of the reward is the potential's too: times novelty_scale.
    cfg.qdrl.novelty_scale = 2.0
    np.testing.assert_allclose(
        shaped_novelty(cfg, batch, 2.0 * rewards_d, reference), 2.0 * shaped, rtol=1e-5
    )


def test_the_outcome_read_from_an_observation_is_the_one_stored_for_the_step_before():
    """state_outcome(next_obs) is the step's outcome on both mazes, so that the shaping's
    r_D(s') is the novelty of the stored outcome the paper's reward uses."""
    from qdray.envs import ENVS

    ant, _ = run_tiny_ant(200, "qdrl.variant=qd-td3")
    point, _ = run()
    for algo in (ant, point):
        buffer = algo.parts.learner.buffer
        stored = buffer.get(np.arange(len(buffer)))
        read = ENVS[algo.cfg.env.id].state_outcome(stored.next_obs)
        np.testing.assert_allclose(read, stored.outcomes, atol=1e-4)
        assert np.ptp(stored.outcomes, axis=0).min() > 0  # the outcomes move


def test_with_novelty_shaping_the_diversity_critic_learns_gains_and_the_archive_novelty(
    monkeypatch,
):
    seen = []
    update = PopulationLearner.update

    def spy(self, obs, actions, rewards_q, rewards_d, *rest):
        seen.append((np.array(rewards_q), np.array(rewards_d)))
        return update(self, obs, actions, rewards_q, rewards_d, *rest)

    monkeypatch.setattr(PopulationLearner, "update", spy)
    run_tiny_ant(300, "qdrl.variant=qd-td3")
    plain_seen, seen[:] = list(seen), []
    shaped, _ = run_tiny_ant(300, "qdrl.variant=qd-td3", "td3.novelty_shaping=potential")
    assert len(seen) == len(plain_seen) > 1
    # The same run up to its first update; then the quality rewards agree, the diversity ones
    # do not: the novelty of a step is about its outcome's distance squared from the archive's
    # (never negative), its gain a small number of either sign.
    (q0, d0), (q1, d1) = plain_seen[0], seen[0]
    np.testing.assert_array_equal(q0, q1)
    assert (d0 >= 0).all() and (d1 < 0).any() and np.abs(d1).mean() != np.abs(d0).mean()
    # The same batch: the shaped rewards are the plain ones' gains, r_D(s') over 1 - gamma
    # less Phi(s), with Phi(s) >= 0: never above r_D(s') / (1 - gamma).
    assert (d1 <= d0 / (1 - shaped.cfg.td3.gamma) + 1e-3).all()


def test_novelty_shaping_refuses_an_env_without_a_state_outcome(monkeypatch):
    from qdray.config import ConfigError
    from qdray.envs import ENVS

    info = ENVS["qdray/AntMaze-v0"]
    monkeypatch.setitem(ENVS, "qdray/AntMaze-v0", dataclasses.replace(info, state_outcome=None))
    with pytest.raises(ConfigError, match="td3.novelty_shaping"):
        load_config(ANT_QUICK, ["td3.novelty_shaping=potential"])


def test_running_stats_are_the_mean_and_std_of_every_observation_floored():
    from qdray.loop import RunningStats

    rng = np.random.default_rng(0)
    chunks = [rng.normal([1.0, -2.0, 0.0], [2.0, 0.5, 0.01], (n, 3)) for n in (5, 1, 40, 7)]
    stats = RunningStats(3)
    assert [x.tolist() for x in stats.mean_std()] == [[0.0] * 3, [1.0] * 3]  # the identity
    for c in chunks:
        stats.add(c)
    everything = np.concatenate(chunks)
    mean, std = stats.mean_std()
    np.testing.assert_allclose(mean, everything.mean(0), rtol=1e-6)
    expected = np.maximum(everything.std(0), RunningStats.MIN_STD)
    np.testing.assert_allclose(std, expected, rtol=1e-6)
    assert std[2] == pytest.approx(RunningStats.MIN_STD)  # the floor, not 0.01


def test_a_run_with_normalised_observations_resumes_as_it_ran():
    algo, _ = run_tiny_ant(200, "qdrl.variant=q-td3", "td3.obs_normalization=true")
    stats = algo.parts.learner.obs_stats
    buffer = algo.parts.learner.buffer
    assert stats.count == len(buffer) == 200
    state = algo.state_dict()
    again, _ = run_tiny_ant(200, "qdrl.variant=q-td3", "td3.obs_normalization=true")
    again.load_state_dict(state)
    for run in (algo, again):
        train(run, 300)
    np.testing.assert_array_equal(algo.generation_params(), again.generation_params())
