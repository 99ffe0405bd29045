"""Evaluation episodes: bookkeeping of lengths, returns and outcomes, and the exploration noise."""

import numpy as np

from qdray.envs import make_vec
from qdray.envs.point_maze import GOAL, move, step_reward
from qdray.rollout import Episodes, rollout


class ConstantActors:
    """Actor i always outputs actions[i]."""

    def __init__(self, actions):
        self.actions = np.asarray(actions, np.float32)

    def act(self, obs):
        return self.actions.copy()


def test_returns_lengths_and_outcomes_match_a_replay_of_the_episode():
    env = make_vec("qdray/PointMaze-v0", 2)
    # Actor 0 pushes right (never terminates), actor 1 pushes up-left.
    actors = ConstantActors([[1.0, 0.0], [-1.0, 1.0]])
    ep = rollout(env, actors, np.random.default_rng(0), action_noise=0.0, gamma=0.9)
    assert ep.lengths.tolist() == [200, 200]  # neither reaches the goal: truncated at 200
    assert not ep.terminated.any() and not ep.reached_goal.any()
    # Replay actor 0 by hand from its recorded start.
    pos = ep.obs[0].astype(np.float64)[None]
    rewards = []
    for _ in range(200):
        pos = move(pos, np.array([[1.0, 0.0]]))
        rewards.append(step_reward(pos)[0])
    np.testing.assert_allclose(ep.rewards[:200], rewards, rtol=1e-6)
    np.testing.assert_allclose(ep.returns[0], sum(rewards), rtol=1e-6)
    np.testing.assert_allclose(
        ep.discounted_returns[0], sum(r * 0.9**t for t, r in enumerate(rewards)), rtol=1e-6
    )
    np.testing.assert_allclose(ep.final_outcomes[0], pos[0], atol=1e-6)
    np.testing.assert_allclose(ep.final_rewards[0], rewards[-1], rtol=1e-6)
    np.testing.assert_allclose(ep.final_rewards[1], ep.rewards[399], rtol=1e-6)
    # Transitions are contiguous per episode, and next_obs of step t is obs of step t + 1.
    np.testing.assert_array_equal(ep.next_obs[:199], ep.obs[1:200])
    np.testing.assert_allclose(ep.outcomes[:200], ep.next_obs[:200], atol=1e-6)


class GoalSeeker:
    """Drives each point through waypoints left of the lower gap and right of the upper gap to
    the goal, at full speed."""

    WAYPOINTS = np.array([(-0.6, -0.6), (-0.6, -0.3), (0.6, 0.0), (0.6, 0.4), tuple(GOAL)])

    def __init__(self, n):
        self.stage = np.zeros(n, int)

    def act(self, obs):
        d = self.WAYPOINTS[self.stage] - obs
        near = np.linalg.norm(d, axis=1) < 0.12
        self.stage = np.minimum(self.stage + near, len(self.WAYPOINTS) - 1)
        d = self.WAYPOINTS[self.stage] - obs
        return np.clip(d * 10, -1, 1).astype(np.float32)


def test_an_episode_that_reaches_the_goal_stops_there():
    env = make_vec("qdray/PointMaze-v0", 3)
    ep = rollout(env, GoalSeeker(3), np.random.default_rng(1), action_noise=0.0, gamma=0.99)
    assert ep.reached_goal.all()
    assert (ep.lengths < 60).all()
    assert len(ep.obs) == ep.lengths.sum() == ep.env_steps
    ends = np.cumsum(ep.lengths) - 1
    assert ep.terminated[ends].all() and ep.terminated.sum() == 3  # only the last step of each
    assert (ep.returns > -40).all()  # the spec's corner-to-corner route: about -27 to -31
    # Episodes of unequal lengths: each final reward is its own last step's.
    np.testing.assert_array_equal(ep.final_rewards, ep.rewards[ends])
    assert (ep.final_rewards > -0.08).all()  # in the goal square


def test_noise_has_the_asked_std_and_correlation():
    env = make_vec("qdray/PointMaze-v0", 400)
    zero = ConstantActors(np.zeros((400, 2)))
    for rho in (0.0, 0.9):
        ep = rollout(
            env, zero, np.random.default_rng(2), action_noise=0.1, gamma=0.99, noise_correlation=rho
        )
        noise = ep.actions.reshape(400, 200, 2)  # the policy outputs 0, so actions are the noise
        assert abs(noise.std() - 0.1) < 0.005
        lag1 = np.mean(noise[:, 1:] * noise[:, :-1]) / noise.var()
        assert abs(lag1 - rho) < 0.03


def test_coloured_noise_has_the_asked_std_and_power_law():
    """rollout.noise_exponent: each coordinate's noise over an episode has the std asked and a
    power spectrum falling as 1 / f^beta (the log-log slope of the mean periodogram)."""
    env = make_vec("qdray/PointMaze-v0", 400)
    zero = ConstantActors(np.zeros((400, 2)))
    for beta in (1.0, 2.0):
        ep = rollout(
            env, zero, np.random.default_rng(3), action_noise=0.1, gamma=0.99, noise_exponent=beta
        )
        noise = ep.actions.reshape(400, 200, 2).transpose(0, 2, 1).reshape(800, 200)
        assert abs(noise.std() - 0.1) < 0.1 * (0.1 if beta == 1 else 0.3)
        power = (np.abs(np.fft.rfft(noise, axis=1)) ** 2).mean(axis=0)[1:]
        freqs = np.fft.rfftfreq(200)[1:]
        slope = np.polyfit(np.log(freqs), np.log(power), 1)[0]
        assert abs(slope + beta) < 0.2, (beta, slope)
        # The same seed, the same noise; coloured noise is not white (its lag-1 correlation).
        again = rollout(
            env, zero, np.random.default_rng(3), action_noise=0.1, gamma=0.99, noise_exponent=beta
        )
        np.testing.assert_array_equal(again.actions, ep.actions)
        assert np.mean(noise[:, 1:] * noise[:, :-1]) / noise.var() > 0.3


def test_concatenate_keeps_episode_order():
    env = make_vec("qdray/PointMaze-v0", 2)
    a = rollout(env, ConstantActors([[1, 0], [0, 1]]), np.random.default_rng(3), 0.0, 0.99)
    b = rollout(env, ConstantActors([[-1, 0], [0, -1]]), np.random.default_rng(4), 0.0, 0.99)
    both = Episodes.concatenate([a, b])
    assert both.lengths.tolist() == a.lengths.tolist() + b.lengths.tolist()
    np.testing.assert_array_equal(both.obs[: a.env_steps], a.obs)
    np.testing.assert_array_equal(both.final_outcomes[2:], b.final_outcomes)


def test_moved_and_actions_at_bound_count_what_each_episode_did():
    env = make_vec("qdray/PointMaze-v0", 3)
    # Actor 0 pushes right at the bound, actor 1 at half its speed, actor 2 stands still.
    actors = ConstantActors([[1.0, 0.0], [0.5, 0.0], [0.0, 0.0]])
    ep = rollout(env, actors, np.random.default_rng(0), action_noise=0.0, gamma=0.99)
    ends = np.cumsum(ep.lengths) - 1
    starts = ends - ep.lengths + 1
    by_hand = [
        np.linalg.norm(ep.outcomes[e] - ep.outcomes[s]) for s, e in zip(starts, ends, strict=True)
    ]
    np.testing.assert_allclose(ep.moved, by_hand)
    assert ep.moved[0] > 0.5 and ep.moved[1] > 0.5 and ep.moved[2] == 0.0  # 0 stops at a wall
    # Only actor 0's first coordinate is at the bound, on every one of its steps.
    assert ep.actions_at_bound == ep.lengths[0]
