"""Evaluation episodes: every actor of a generation plays one episode, all of them stepped together.

One batched policy inference per env step for the whole generation (`BatchedActors`)
and one vectorised env step; transitions are written into preallocated ``(max_steps, n, ...)``
arrays and only the steps of episodes still running are kept.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from colorednoise import powerlaw_psd_gaussian

from qdray.td3 import BatchedActors

#: ``|a|`` above this counts as at the bound of [-1, 1] (a saturated tanh).
SATURATED = 0.99

#: Steps the bang-bang random actions hold each draw at ±1 (temporally correlated torques).
HOLD = 20
#: What :class:`RandomActions` plays: each torque at ±1 held ``HOLD`` steps, U(-1, 1), or a
#: slow sinusoid of its own.
RANDOM_KINDS = ("held", "uniform", "sine")
#: The sinusoids' periods, in env steps, drawn log-uniformly: 20 to 80 steps, 0.5-2 Hz at
#: ANT-MAZE's 0.025 s a step (a walking gait's band).
SINE_PERIODS = (20.0, 80.0)


@dataclass
class Episodes:
    """One episode per actor of a generation, and all their transitions.

    Transition arrays are concatenated over episodes, episode by episode: ``obs`` is
    ``(sum(lengths), obs_dim)``. Per-episode arrays have one row per actor, in generation order.
    """

    obs: np.ndarray
    actions: np.ndarray
    outcomes: np.ndarray  # outcome after the transition, b(s_{t+1})
    rewards: np.ndarray
    next_obs: np.ndarray
    terminated: np.ndarray
    lengths: np.ndarray  # (n,) int
    returns: np.ndarray  # (n,) undiscounted episode return
    discounted_returns: np.ndarray  # (n,) sum_t gamma^t r_t, Appendix B
    final_outcomes: np.ndarray  # (n, outcome_dim): o_T
    reached_goal: np.ndarray  # (n,) bool: the episode ended by termination

    @property
    def env_steps(self) -> int:
        return int(self.lengths.sum())

    @property
    def final_rewards(self) -> np.ndarray:
        """``(n,)`` the reward of each episode's last step (on the mazes: minus the final
        distance to the goal)."""
        return self.rewards[np.cumsum(self.lengths) - 1]

    @property
    def moved(self) -> np.ndarray:
        """``(n,)`` how far each episode's outcome went: from the outcome after its first step to
        its final outcome (on ANT-MAZE an ant that holds one posture moves less than 0.5)."""
        first = self.outcomes[np.cumsum(self.lengths) - self.lengths]
        return np.linalg.norm(self.final_outcomes - first, axis=1)

    @property
    def actions_at_bound(self) -> int:
        """How many action coordinates of all the transitions are at the bound
        (``|a| > SATURATED``): the actors' tanh saturated, or the noise clipped there."""
        return int(np.count_nonzero(np.abs(self.actions) > SATURATED))

    @staticmethod
    def concatenate(parts: list[Episodes]) -> Episodes:
        """Joins the episodes of several rollouts (e.g. a noisy and a noiseless one)."""
        return Episodes(
            **{
                name: np.concatenate([getattr(p, name) for p in parts])
                for name in Episodes.__dataclass_fields__
            }
        )


def rollout(
    env,
    actors: BatchedActors,
    rng: np.random.Generator,
    action_noise: float,
    gamma: float,
    noise_correlation: float = 0.0,
    noise_exponent: float = 0.0,
) -> Episodes:
    """Plays one episode per actor, ``env.num_envs == n`` environments stepped together.

    Args:
        env: a vectorised environment (``qdray.envs.make_vec``) with one environment per actor.
        actors: the generation's policies, one per environment.
        rng: draws the start states and the exploration noise.
        action_noise: std of the Gaussian noise on the policy's [-1, 1] output (then clipped).
        gamma: discount of the returned ``discounted_returns``.
        noise_correlation: the noise is an AR(1) (discrete Ornstein-Uhlenbeck) process
            ``e_t = rho e_{t-1} + sqrt(1 - rho^2) action_noise z_t`` with this ``rho``; 0 gives
            independent noise at every step. Its std is ``action_noise`` whatever ``rho``.
        noise_exponent: beta > 0 draws each episode's noise instead as coloured Gaussian noise,
            power spectrum proportional to 1 / f^beta along the episode's steps, independently
            per actor and action coordinate, std ``action_noise`` (``colorednoise``'s
            ``powerlaw_psd_gaussian``): 1 is pink noise (Eberhard et al. 2023), 2 red (Brownian).
            0 keeps the AR(1) noise above; the two are not combined.
    """
    n, horizon = env.num_envs, env.max_episode_steps
    obs_buf = np.empty((horizon + 1, n, env.obs_dim), np.float32)
    act_buf = np.empty((horizon, n, env.action_dim), np.float32)
    out_buf = np.empty((horizon, n, env.outcome_dim), np.float64)
    rew_buf = np.empty((horizon, n), np.float64)
    term_buf = np.zeros((horizon, n), bool)
    running = np.ones(n, bool)
    lengths = np.zeros(n, np.int64)

    obs_buf[0] = env.reset(rng)
    noise = np.zeros((n, env.action_dim))
    coloured = action_noise > 0 and noise_exponent > 0
    if coloured:
        # (horizon, n, a): the whole episode's noise, each coordinate's series over the steps.
        series = powerlaw_psd_gaussian(
            noise_exponent, (n, env.action_dim, horizon), random_state=rng
        )
        episode_noise = np.moveaxis(series, -1, 0) * action_noise
    elif action_noise > 0:
        noise = rng.normal(0.0, action_noise, noise.shape)
        innovation = np.sqrt(1.0 - noise_correlation**2) * action_noise
    t = 0
    while t < horizon and running.any():
        action = actors.act(obs_buf[t])
        if coloured:
            action = np.clip(action + episode_noise[t], -1.0, 1.0)
        elif action_noise > 0:
            if t > 0:
                noise *= noise_correlation
                noise += rng.normal(0.0, innovation, noise.shape)
            action = np.clip(action + noise, -1.0, 1.0)
        act_buf[t] = action
        obs_buf[t + 1], rew_buf[t], term_buf[t], out_buf[t] = env.step(act_buf[t])
        lengths += running
        # An episode that ended keeps being stepped (cheaper than compacting), but it is frozen:
        # its later steps are masked out below and its last outcome is kept.
        running &= ~term_buf[t]
        t += 1

    steps = np.arange(t)[:, None]
    valid = steps < lengths[None, :]  # (t, n)
    # Episode-major order, so each episode's transitions are contiguous.
    keep = valid.T
    last = lengths - 1
    cols = np.arange(n)
    rewards = np.where(valid, rew_buf[:t], 0.0)
    discount = gamma ** np.arange(t, dtype=np.float64)
    return Episodes(
        obs=obs_buf[:t].transpose(1, 0, 2)[keep],
        actions=act_buf[:t].transpose(1, 0, 2)[keep],
        outcomes=out_buf[:t].transpose(1, 0, 2)[keep],
        rewards=rew_buf[:t].T[keep],
        next_obs=obs_buf[1 : t + 1].transpose(1, 0, 2)[keep],
        terminated=term_buf[:t].T[keep],
        lengths=lengths,
        returns=rewards.sum(axis=0),
        discounted_returns=(rewards * discount[:, None]).sum(axis=0),
        final_outcomes=out_buf[last, cols].copy(),
        reached_goal=term_buf[last, cols].copy(),
    )


class RandomActions:
    """``n`` policies that ignore the observation: ``"uniform"`` draws every action from U(-1, 1);
    ``"held"`` draws each coordinate at ±1 and holds it ``HOLD`` steps (torques that move the
    ant, where independent ones cancel); ``"sine"`` gives each coordinate a sinusoid of
    amplitude 1, its own period (log-uniform in ``SINE_PERIODS`` steps) and phase, drawn once
    per episode: periodic torques, as a gait has. ``act`` as :class:`qdray.td3.BatchedActors`'s."""

    def __init__(self, kind: str, rng: np.random.Generator, n: int, action_dim: int):
        if kind not in RANDOM_KINDS:
            raise ValueError(f"kind: expected one of {RANDOM_KINDS}, got {kind!r}")
        self.kind, self.rng, self.shape, self.age = kind, rng, (n, action_dim), HOLD
        self.held = np.zeros(self.shape, np.float32)
        if kind == "sine":
            low, high = np.log(SINE_PERIODS)
            self.omega = 2 * np.pi / np.exp(rng.uniform(low, high, self.shape))
            self.phase = rng.uniform(0.0, 2 * np.pi, self.shape)
            self.t = 0

    def act(self, obs: np.ndarray) -> np.ndarray:
        if self.kind == "uniform":
            return self.rng.uniform(-1.0, 1.0, self.shape).astype(np.float32)
        if self.kind == "sine":
            self.t += 1
            return np.sin(self.omega * (self.t - 1) + self.phase).astype(np.float32)
        if self.age >= HOLD:
            self.held, self.age = self.rng.choice([-1.0, 1.0], self.shape).astype(np.float32), 0
        self.age += 1
        return self.held
