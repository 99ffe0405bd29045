import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from qdray import envs
from qdray.envs import point_maze
from qdray.envs.point_maze import GOAL, PointMazeEnv, PointMazeVec, move


def toward(target, pos):
    """Full-speed action at `target`, slowed on the last step to land on it exactly."""
    diff = np.asarray(target, dtype=np.float64) - pos
    distance = np.linalg.norm(diff)
    return diff / max(distance, 1e-12) * min(1.0, distance * 10)


def follow(start, waypoints, steps=200):
    """Plays one PointMazeEnv episode heading for each waypoint in turn, then at the last one.

    Returns:
        (final position, undiscounted return, number of steps, terminated).
    """
    env = PointMazeEnv()
    env.reset(seed=0, options={"start": start})
    pos = np.asarray(start, dtype=np.float64)
    target = 0
    episode_return = 0.0
    for step in range(1, steps + 1):
        while target < len(waypoints) - 1 and np.allclose(pos, waypoints[target], atol=1e-9):
            target += 1
        _, reward, terminated, truncated, info = env.step(toward(waypoints[target], pos))
        pos = info["outcome"]
        episode_return += reward
        if terminated or truncated:
            return pos, episode_return, step, terminated
    raise AssertionError("the episode did not end after 200 steps")


def test_straight_at_goal_stops_at_lower_wall_end():
    # The lower wall blocks y at -0.5 while x creeps towards -0.5 and never gets past it:
    # stuck at (-0.5, -0.5), 1.3 from the goal, for most of 200 steps -> return about -261.
    pos, episode_return, steps, terminated = follow((0.0, -0.85), [GOAL])
    np.testing.assert_allclose(pos, [-0.5, -0.5], atol=1e-6)
    assert steps == 200 and not terminated
    assert -265 < episode_return < -255


def test_left_through_lower_gap_then_goal_ends_in_dead_end():
    # Through the lower gap, then at the goal: blocked under the upper wall at (-0.5, 0.2), 0.6
    # from the goal -> return about -128 (Table 1's Q-TD3: -128).
    pos, episode_return, steps, terminated = follow((0.0, -0.85), [(-0.6, -0.44), GOAL])
    np.testing.assert_allclose(pos, [-0.5, 0.2], atol=1e-6)
    assert steps == 200 and not terminated
    assert -132 < episode_return < -124


def test_corner_to_corner_path_reaches_goal():
    # From the start nearest the lower gap, via the gaps' corners: path length about 2.85, so 30
    # steps, return -27.9 (Table 1's QD-TD3: -29).
    pos, episode_return, steps, terminated = follow(
        (-0.1, -0.7), [(-0.51, -0.5), (0.51, 0.2), GOAL]
    )
    assert terminated
    assert point_maze.in_goal(pos[None])[0]
    assert 28 <= steps <= 31
    assert -30 < episode_return < -26


def test_no_move_passes_through_a_wall_interior():
    rng = np.random.default_rng(0)
    n = 200_000
    # Starts within a move's reach of the walls, with x so far inside a wall's span that every
    # move of length <= 0.1 stays over the wall.
    lower = np.stack([rng.uniform(-0.4, 1.0, n), rng.uniform(-0.65, -0.35, n)], axis=1)
    upper = np.stack([rng.uniform(-1.0, 0.4, n), rng.uniform(0.05, 0.35, n)], axis=1)
    actions = rng.uniform(-1.5, 1.5, (n, 2))
    for pos, bottom, top in ((lower, -0.5, -0.49), (upper, 0.2, 0.21)):
        new = move(pos, actions)
        below, above = pos[:, 1] <= bottom, pos[:, 1] >= top
        # Sanity: the sample holds many moves that would cross the wall if nothing stopped them.
        assert np.sum(below & (pos[:, 1] + np.clip(actions[:, 1], -1, 1) / 10 > top)) > 1000
        assert np.all(new[below, 1] <= bottom)
        assert np.all(new[above, 1] >= top)


def test_blocked_move_keeps_x_and_sets_y_to_face():
    # From (0, -0.55) pushing (0.5, 1): x moves to 0.05, y would reach -0.45 but stops at -0.5.
    np.testing.assert_allclose(
        move(np.array([[0.0, -0.55]]), np.array([[0.5, 1.0]])), [[0.05, -0.5]]
    )
    # The same push left of the lower wall's end crosses its face at x = -0.6 + 0.025 < -0.5: free.
    np.testing.assert_allclose(
        move(np.array([[-0.6, -0.55]]), np.array([[0.5, 1.0]])), [[-0.55, -0.45]]
    )
    # Arena clip: (0.95, 0.95) pushed (1, 1) ends at (1, 1); actions beyond 1 are clipped first.
    np.testing.assert_allclose(move(np.array([[0.95, 0.95]]), np.array([[3.0, 3.0]])), [[1.0, 1.0]])


def test_original_quirks_are_kept():
    # Quirk 1: from (-0.52, -0.501) pushing (1, 0.2) crosses the face y = -0.5 at x = -0.515, in
    # the gap, so the move is free although it ends over the wall: (-0.42, -0.481).
    np.testing.assert_allclose(
        move(np.array([[-0.52, -0.501]]), np.array([[1.0, 0.2]])), [[-0.42, -0.481]]
    )
    # Quirk 2: from the gap at y = -0.495, a sideways push slides into the wall's band, and from
    # there the point leaves through either face: (-0.41, -0.495), then (-0.41, -0.395) up or
    # (-0.41, -0.595) down.
    in_band = move(np.array([[-0.51, -0.495]]), np.array([[1.0, 0.0]]))
    np.testing.assert_allclose(in_band, [[-0.41, -0.495]])
    np.testing.assert_allclose(move(in_band, np.array([[0.0, 1.0]])), [[-0.41, -0.395]])
    np.testing.assert_allclose(move(in_band, np.array([[0.0, -1.0]])), [[-0.41, -0.595]])
    # The upper wall the same way, mirrored: from (0.52, 0.211) pushing (-1, -0.2) crosses
    # y = 0.21 at x = 0.515 > 0.5, free: (0.42, 0.191).
    np.testing.assert_allclose(
        move(np.array([[0.52, 0.211]]), np.array([[-1.0, -0.2]])), [[0.42, 0.191]]
    )


def test_registered_env_passes_check_env():
    env = gymnasium.make("qdray/PointMaze-v0")
    # No TimeLimit: the env truncates itself.
    assert env.spec.max_episode_steps is None
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env.unwrapped)
    with warnings.catch_warnings():
        # The only warning on the wrapped env is check_env's advice to pass the unwrapped one.
        warnings.simplefilter("error")
        warnings.filterwarnings("ignore", message=".*different from the unwrapped version")
        check_env(env)


def test_env_truncates_after_200_steps():
    env = gymnasium.make("qdray/PointMaze-v0")
    env.reset(seed=3)
    # Pushing down keeps the point in the bottom corridor: 199 plain steps, then truncated.
    for _ in range(199):
        _, _, terminated, truncated, _ = env.step(np.array([0.0, -1.0], dtype=np.float32))
        assert not terminated and not truncated
    _, _, terminated, truncated, _ = env.step(np.array([0.0, -1.0], dtype=np.float32))
    assert truncated and not terminated


def test_squared_reward_option():
    # At (0.5, 0.8) the goal is 1.0 away; at (-0.5, 0.2), 0.6 away: -0.6 or -0.36 when squared.
    pos = np.array([[0.5, 0.8], [-0.5, 0.2]])
    np.testing.assert_allclose(point_maze.step_reward(pos), [-1.0, -0.6])
    np.testing.assert_allclose(point_maze.step_reward(pos, squared=True), [-1.0, -0.36])
    env = PointMazeEnv(reward_type="squared")
    env.reset(options={"start": (-0.5, 0.1)})
    # One step up ends blocked at (-0.5, 0.2): reward -0.36.
    _, reward, _, _, _ = env.step(np.array([0.0, 1.0], dtype=np.float32))
    assert reward == pytest.approx(-0.36)


def test_bad_reward_type_names_allowed_values():
    with pytest.raises(ValueError, match="distance.*squared"):
        PointMazeEnv(reward_type="sparse")
    with pytest.raises(ValueError, match="distance.*squared"):
        PointMazeVec(2, reward_type="sparse")


def test_in_goal_is_the_square():
    # Centre, just inside a corner, just outside in x, just outside in y.
    pos = np.array([[-0.5, 0.8], [-0.4501, 0.8499], [-0.4499, 0.8], [-0.5, 0.7499]])
    np.testing.assert_array_equal(point_maze.in_goal(pos), [True, True, False, False])


def test_sample_start_ranges():
    starts = point_maze.sample_start(np.random.default_rng(0), 10_000)
    assert starts.shape == (10_000, 2)
    assert np.all(np.abs(starts[:, 0]) <= 0.1)
    assert np.all((starts[:, 1] >= -1.0) & (starts[:, 1] <= -0.7))


@pytest.mark.parametrize("reward_type", ["distance", "squared"])
def test_vec_agrees_with_env_step_by_step(reward_type):
    n, steps = 5, 60
    starts = point_maze.sample_start(np.random.default_rng(7), n)
    vec = PointMazeVec(n, reward_type=reward_type)
    # reset draws the starts the same way sample_start does.
    np.testing.assert_array_equal(vec.reset(np.random.default_rng(7)), starts.astype(np.float32))
    single = [PointMazeEnv(reward_type=reward_type) for _ in range(n)]
    for env, start in zip(single, starts, strict=True):
        env.reset(options={"start": start})
    # Mostly up and to the left, so that several points meet the walls.
    actions = np.random.default_rng(8).uniform(-1.2, 1.2, (steps, n, 2)) + [-0.3, 0.6]
    for t in range(steps):
        obs, reward, terminated, outcome = vec.step(actions[t])
        assert obs.dtype == np.float32 and outcome.dtype == np.float64
        assert reward.shape == (n,) and terminated.dtype == bool
        for i, env in enumerate(single):
            env_obs, env_reward, env_terminated, _, info = env.step(actions[t, i])
            np.testing.assert_array_equal(obs[i], env_obs)
            np.testing.assert_array_equal(outcome[i], info["outcome"])
            assert reward[i] == env_reward and terminated[i] == env_terminated
        np.testing.assert_array_equal(obs, outcome.astype(np.float32))


def test_registry_and_make_vec():
    info = envs.ENVS["qdray/PointMaze-v0"]
    assert (info.obs_dim, info.action_dim, info.outcome_dim) == (2, 2, 2)
    assert info.max_episode_steps == 200
    assert info.outcome_bounds == ((-1.0, 1.0), (-1.0, 1.0))
    vec = envs.make_vec("qdray/PointMaze-v0", 3, reward_type="squared")
    assert isinstance(vec, PointMazeVec) and vec.num_envs == 3 and vec.reward_type == "squared"
    with pytest.raises(ValueError, match="qdray/PointMaze-v0"):
        envs.make_vec("qdray/Nope-v0", 3)


def test_region_shares_by_hand():
    pos = np.array(
        [
            [0.0, -0.9],  # bottom corridor
            [0.3, -0.5],  # bottom corridor, against the lower wall's underside
            [-0.7, 0.0],  # middle, left half
            [0.7, 0.0],  # middle, right half
            [-0.5, 0.2],  # middle, left half: the dead end under the upper wall
            [0.0, 0.6],  # top corridor
            [-0.5, 0.8],  # the goal
            [1.0, 0.0],  # middle, right half, on the arena's edge
        ]
    )
    shares = point_maze.region_shares(pos)
    assert shares == {
        "bottom corridor": 2 / 8,
        "middle corridor, left half": 2 / 8,
        "middle corridor, right half": 2 / 8,
        "top corridor": 1 / 8,
        "goal": 1 / 8,
        "on a wall or the arena's edge": 3 / 8,
    }
    # In a gap there is no wall: (-0.7, -0.5) lies under the lower wall's gap.
    assert point_maze.region_shares(np.array([[-0.7, -0.5]]))["on a wall or the arena's edge"] == 0
    with pytest.raises(ValueError, match="n >= 1"):
        point_maze.region_shares(np.zeros((0, 2)))
