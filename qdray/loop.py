"""The QD-RL loop (Algorithm 2 of the paper), over the algorithm's three parts.

:func:`train` is the loop itself and reads like the pseudo-code: select, update, evaluate, store,
report. The parts are plain classes: :class:`Learner` (replay buffer and population learner),
:class:`Evaluator` (environments and rollouts) and :class:`ArchiveKeeper` (archive and
selection). :class:`QDRL`, the driver, gives each step of the loop one method and reaches the
parts through the typed :class:`Parts` interface: :class:`LocalParts` runs them in this process,
the Ray runtime (``qdray.distributed.RayParts``) in Ray actors.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import torch

from qdray.archive import AddStatus, Archive, VisitedCells, novelty
from qdray.config import ConfigError, ExperimentConfig, QDRLConfig
from qdray.envs import ENVS, make_vec
from qdray.memory import keep_freed_memory
from qdray.replay import ReplayBuffer
from qdray.report import IterationReport, ScoreMarks, coverage, score_mark_key
from qdray.rollout import Episodes, RandomActions, rollout
from qdray.selection import deal_roles, nondominated_fronts, select_generation, selection_scores
from qdray.td3 import (
    DIVERSITY,
    QUALITY,
    BatchedActors,
    PopulationLearner,
    actor_param_dim,
    init_actor_params,
)


@dataclass
class Generation:
    """The actors being trained or evaluated: flat parameters ``(n, p)`` and a role each."""

    params: np.ndarray
    roles: np.ndarray  # (n,) QUALITY or DIVERSITY
    parents: np.ndarray  # (n,) archive ids of the members they were selected from; -1: none


def _policy_metrics(stats: EpisodeStats) -> dict[str, float]:
    """What the archive's episodes of an iteration did: ``policy/moved_mean`` and
    ``policy/moved_max``, how far their outcomes went (Episodes.moved), and ``policy/at_bound``,
    the share of their action coordinates at the bound. An actor whose tanh is saturated holds
    one posture: at_bound near 1 and moved near 0 (docs/results.md, ANT-MAZE)."""
    if not stats.scored_action_coords:
        return {}
    return {
        "policy/moved_mean": float(stats.scored_moved.mean()),
        "policy/moved_max": float(stats.scored_moved.max()),
        "policy/at_bound": stats.scored_at_bound / stats.scored_action_coords,
    }


def generation_roles(n_actors: int, quality_fraction: float) -> np.ndarray:
    """Each generation member's role (QUALITY or DIVERSITY), in the order the loop trains them:
    the first ``round(n_actors * quality_fraction)`` for quality, the rest for diversity."""
    n_quality = int(round(n_actors * quality_fraction))
    return np.array([QUALITY] * n_quality + [DIVERSITY] * (n_actors - n_quality), dtype=np.int64)


def _roles_for(cfg: ExperimentConfig) -> np.ndarray:
    return generation_roles(cfg.qdrl.n_actors, cfg.variant.quality_fraction)


@dataclass
class EpisodeStats:
    """The few numbers of a rollout that the driver needs (the transitions stay where they are)."""

    reached_goal: np.ndarray  # (n,) bool, of the episodes that fed the replay buffer
    env_steps: int  # all steps played, noiseless archive episodes included
    scored_returns: np.ndarray  # (n_actors,) the returns that went to the archive
    scored_reached_goal: np.ndarray  # (n_actors,) bool
    scored_final_outcomes: np.ndarray  # (n_actors, outcome_dim): the archive's outcomes
    rollout_s: float = 0.0  # wall time of the rollout (the slowest evaluator's)
    # What the archive's episodes did (qdray.rollout.Episodes.moved and .actions_at_bound):
    # how far each went, and how many of their action coordinates sat at the bound, of how many.
    scored_moved: np.ndarray = field(default_factory=lambda: np.zeros(0))
    scored_at_bound: int = 0
    scored_action_coords: int = 0

    @staticmethod
    def concatenate(parts: list[EpisodeStats]) -> EpisodeStats:
        return EpisodeStats(
            reached_goal=np.concatenate([p.reached_goal for p in parts]),
            env_steps=sum(p.env_steps for p in parts),
            scored_returns=np.concatenate([p.scored_returns for p in parts]),
            scored_reached_goal=np.concatenate([p.scored_reached_goal for p in parts]),
            scored_final_outcomes=np.concatenate([p.scored_final_outcomes for p in parts]),
            rollout_s=max(p.rollout_s for p in parts),
            scored_moved=np.concatenate([p.scored_moved for p in parts]),
            scored_at_bound=sum(p.scored_at_bound for p in parts),
            scored_action_coords=sum(p.scored_action_coords for p in parts),
        )


class RunSeeds:
    """One root seed split into a child per component (SeedSequence.spawn)."""

    def __init__(self, seed: int):
        init, learner, rollout_, selection, replay = np.random.SeedSequence(seed).spawn(5)
        self.init = int(init.generate_state(1)[0])
        self.learner = int(learner.generate_state(1)[0])
        self.selection = selection
        self.replay = replay
        self._rollout = rollout_

    def rollout(self, n_workers: int) -> list[np.random.SeedSequence]:
        """One seed per evaluator; the first is the run's own, so one worker draws exactly what
        the in-process run draws."""
        return [self._rollout, *self._rollout.spawn(n_workers - 1)]


def learner_device(setting: str) -> str:
    """The torch device of ``runtime.device`` in this process ('auto': a GPU if it has one)."""
    if setting == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if setting.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"runtime.device = {setting!r}, but this process sees no GPU")
    return setting


class Learner:
    """The replay buffer and the population learner: step 2 of the loop, and the buffer's half of
    step 4. The Ray runtime hosts it in the ``ParameterServer`` actor."""

    def __init__(self, cfg: ExperimentConfig, seeds: RunSeeds):
        info = ENVS[cfg.env.id]
        self.cfg = cfg
        if cfg.runtime.keep_freed_memory:
            keep_freed_memory()  # this process's malloc: the learner's blocks stay for reuse
        kinds = tuple(sorted(set(_roles_for(cfg).tolist())))
        self.learner = PopulationLearner(
            cfg.td3,
            info.obs_dim,
            info.action_dim,
            cfg.qdrl.n_actors,
            kinds,
            seeds.learner,
            device=learner_device(cfg.runtime.device),
            backend=cfg.runtime.learner_backend,
        )
        self.buffer = ReplayBuffer(
            cfg.replay.capacity, info.obs_dim, info.action_dim, info.outcome_dim
        )
        self.rng = np.random.default_rng(seeds.replay)
        # td3.obs_normalization's running statistics of every observation stored; None: off
        self.obs_stats = RunningStats(info.obs_dim) if cfg.td3.obs_normalization else None
        # qdray's novelty reference of visited states; None: the archive's outcomes (the paper)
        self.visited = (
            VisitedCells(cfg.qdrl.visited_cell, info.outcome_dim)
            if cfg.qdrl.novelty_reference == "visited"
            else None
        )

    def update(
        self, params: np.ndarray, roles: np.ndarray, n_steps: int, archive_outcomes: np.ndarray
    ) -> tuple[np.ndarray, dict[str, float]]:
        """``n_steps`` population gradient steps; the novelty rewards of all of them in one k-NN
        query against the archive's outcomes, frozen for the phase.

        With ``td3.batch_mode = "per_actor"`` (Algorithm 2) each step draws one batch per actor,
        ``(n_steps, n, B)`` indices in one draw; with ``"shared"`` one batch per step."""
        started = time.perf_counter()
        b = self.cfg.td3.batch_size
        if self.cfg.td3.batch_mode == "per_actor":
            n = len(roles)
            idx = self.buffer.sample_indices(self.rng, n_steps, n * b).reshape(n_steps, n, b)
        else:
            idx = self.buffer.sample_indices(self.rng, n_steps, b)
        batch = self.buffer.get(idx, outcomes=False)
        reference = self._novelty_reference(archive_outcomes)
        rewards_d = diversity_reward(self._novelty_at(idx, reference), self.cfg.qdrl)
        if self.cfg.td3.novelty_shaping == "potential":
            rewards_d = shaped_novelty(self.cfg, batch, rewards_d, reference)
        rewards_q = batch.rewards
        if self.cfg.td3.reward_shaping == "potential":
            rewards_q = shaped_rewards(self.cfg, batch)
        if self.obs_stats is not None:  # frozen for the phase; the generation folds them in
            self.learner.set_normalizer(*self.obs_stats.mean_std())
        self.learner.set_generation(params, roles)
        losses = self.learner.update(
            batch.obs, batch.actions, rewards_q, rewards_d, batch.next_obs, batch.terminated
        )
        losses["time/update_s"] = time.perf_counter() - started
        # The step's compile time (paid once, in the first phase; 0 eagerly) and how it runs.
        runner = self.learner.runner
        losses["time/compile_s"] = float(runner.compile_seconds)
        losses["learner/compiled"] = float(runner.compiled)  # not a captured eager step
        return self.learner.actor_params(), losses

    def step_backend(self) -> dict[str, str | None]:
        """What runs the population step (``backend``: "eager", "compile", "cuda_graph" or
        "cuda_graph(eager)") and why it fell back (``fallback_reason``, None if it did not), as
        the benchmarks record it: a run's metrics are numbers (``learner/compiled``)."""
        runner = self.learner.runner
        return {"backend": runner.backend, "fallback_reason": runner.fallback_reason}

    def _novelty_reference(self, archive_outcomes: np.ndarray) -> np.ndarray:
        """What this phase's novelty rewards are measured against (``qdrl.novelty_reference``)."""
        how = self.cfg.qdrl.novelty_reference
        if how == "visited":
            return self.visited.points
        if how == "buffer":
            rows = reference_rows(self.rng, len(self.buffer), self.cfg.qdrl.reference_size)
            return self.buffer.outcomes(rows)
        return archive_outcomes

    def state_dict(self) -> dict:
        state = {
            "learner": self.learner.state_dict(),
            "buffer": self.buffer.state_dict(),
            "rng": self.rng.bit_generator.state,
        }
        if self.visited is not None:
            state["visited"] = self.visited.state_dict()
        if self.obs_stats is not None:
            state["obs_stats"] = self.obs_stats.state_dict()
        return state

    def load_state_dict(self, state: dict) -> None:
        self.learner.load_state_dict(state["learner"])
        self.buffer.load_state_dict(state["buffer"])
        self.rng.bit_generator.state = state["rng"]
        if self.visited is not None:
            if "visited" in state:
                self.visited.load_state_dict(state["visited"])
            else:  # a checkpoint of a run without the set: every outcome it kept is a visit
                self.visited.add(state["buffer"]["outcomes"])
        if self.obs_stats is not None:
            if "obs_stats" in state:
                self.obs_stats.load_state_dict(state["obs_stats"])
            else:  # a checkpoint of a run without them: the observations its buffer kept
                self.obs_stats.add(state["buffer"]["obs"])

    def add(self, *parts: Episodes) -> int:
        """Stores the transitions of the given rollouts; returns the buffer's size."""
        for ep in parts:
            self.buffer.add(ep.obs, ep.actions, ep.outcomes, ep.rewards, ep.next_obs, ep.terminated)
            if self.visited is not None:
                self.visited.add(ep.outcomes)
            if self.obs_stats is not None:
                self.obs_stats.add(ep.obs)
        return len(self.buffer)

    def _novelty_at(self, idx: np.ndarray, reference: np.ndarray) -> np.ndarray:
        """float32 novelty of the outcomes stored at buffer rows ``idx`` (any shape), each
        distinct outcome queried once: first the distinct rows drawn, then the distinct
        outcomes among them (many episodes end on the same point of a wall)."""
        rows = drawn_rows(idx, len(self.buffer))
        outcomes = self.buffer.outcomes(rows)  # a fresh C-contiguous copy, as _unique_rows needs
        first, inverse = _unique_rows(outcomes)
        scores = np.empty(len(self.buffer), np.float32)  # filled at the drawn rows only
        scores[rows] = novelty(outcomes[first], reference, self.cfg.archive.k)[inverse]
        return scores[idx]


class RunningStats:
    """The running mean and variance of every observation stored (``td3.obs_normalization``),
    merged batch by batch in float64 (Chan et al.'s parallel update), as the ME-ES code keeps its
    policies' observation statistics; its std is floored at ``MIN_STD``."""

    #: the smallest std a coordinate is divided by: the ME-ES code's variance floor of 1e-2, so
    #: a coordinate that barely varies (the torso's x, y while the ant stands) is not blown up
    MIN_STD = 0.1

    def __init__(self, dim: int) -> None:
        self.count = 0
        self.mean = np.zeros(dim)
        self.m2 = np.zeros(dim)  # the sum of squared deviations from the mean

    def add(self, x: np.ndarray) -> None:
        x = np.asarray(x, np.float64)
        if not len(x):
            return
        n, mean = len(x), x.mean(axis=0)
        delta, total = mean - self.mean, self.count + len(x)
        self.m2 += ((x - mean) ** 2).sum(axis=0) + delta**2 * self.count * n / total
        self.mean += delta * n / total
        self.count = total

    def mean_std(self) -> tuple[np.ndarray, np.ndarray]:
        """float32 mean and std (the identity's 0 and 1 before any observation)."""
        if self.count == 0:
            return np.zeros_like(self.mean, np.float32), np.ones_like(self.mean, np.float32)
        std = np.sqrt(np.maximum(self.m2 / self.count, self.MIN_STD**2))
        return self.mean.astype(np.float32), std.astype(np.float32)

    def state_dict(self) -> dict[str, Any]:
        return {"count": self.count, "mean": self.mean.copy(), "m2": self.m2.copy()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.count = int(state["count"])
        self.mean, self.m2 = np.array(state["mean"]), np.array(state["m2"])


def shaped_rewards(cfg: ExperimentConfig, batch) -> np.ndarray:
    """The quality critic's potential-shaped rewards (``td3.reward_shaping = "potential"``):
    ``r + gamma (1 - terminated) Phi(s') - Phi(s)`` with ``Phi(s) = R(s) / (1 - gamma)``, R the
    env's reward of being at s (``EnvInfo.state_reward``), as float32 of the batch's shape.

    Where the env's reward is R(s') itself (both mazes), this is ``(R(s') - R(s)) / (1 - gamma)``
    along an episode: on ANT-MAZE the progress toward the goal, a few units a step, in place of
    a reward of about -60. A shaping by a potential keeps the optimal policy and the ordering of
    policies from a start state (Ng, Harada and Russell 1999); the terminal state's potential is
    0, so an episode that ends in the goal keeps it too. Truncated episodes bootstrap as before.
    Computed in float64: the two terms are about 6,000 each on ANT-MAZE, their difference a few.
    """
    info = ENVS[cfg.env.id]  # the config refused shaping for an env without a state reward
    scale = 1.0 / (1.0 - cfg.td3.gamma)
    phi = info.state_reward(batch.obs, cfg.env) * scale
    phi_next = info.state_reward(batch.next_obs, cfg.env) * scale
    return potential_shaping(batch.rewards, phi, phi_next, batch.terminated, cfg.td3.gamma)


def shaped_novelty(
    cfg: ExperimentConfig, batch, rewards_d: np.ndarray, reference: np.ndarray
) -> np.ndarray:
    """The diversity critic's potential-shaped rewards (``td3.novelty_shaping = "potential"``):
    with ``Phi(s) = r_D(s) / (1 - gamma)``, r_D(s) the novelty reward of the outcome of state s
    (``EnvInfo.state_outcome`` of its observation) against the phase's ``reference``,
    ``r_D(s') + gamma (1 - terminated) Phi(s') - Phi(s)``: along an episode the gain in novelty
    a step makes, over ``1 - gamma``. ``rewards_d`` is r_D at each step's outcome, the state it
    arrives in (as float32 of the batch's shape); the novelty of the state it leaves is queried
    here, each distinct outcome once. The reference is fixed for the phase, so for it the
    shaping keeps the optimal policy, as the quality critic's does (:func:`shaped_rewards`)."""
    info = ENVS[cfg.env.id]  # the config refused the shaping without a state outcome
    before = np.ascontiguousarray(info.state_outcome(batch.obs), np.float32)  # as stored
    flat = before.reshape(-1, before.shape[-1])
    first, inverse = _unique_rows(flat)
    scores = novelty(flat[first], reference, cfg.archive.k)[inverse].astype(np.float32)
    r_before = diversity_reward(scores, cfg.qdrl).reshape(before.shape[:-1])
    scale = 1.0 / (1.0 - cfg.td3.gamma)
    phi = r_before.astype(np.float64) * scale
    phi_next = np.asarray(rewards_d, np.float64) * scale
    return potential_shaping(rewards_d, phi, phi_next, batch.terminated, cfg.td3.gamma)


def potential_shaping(
    rewards: np.ndarray,
    phi: np.ndarray,
    phi_next: np.ndarray,
    terminated: np.ndarray,
    gamma: float,
) -> np.ndarray:
    """``r + gamma (1 - terminated) Phi(s') - Phi(s)`` as float32, from float64 potentials: a
    terminal state's potential counts as 0, as its value does in the critic's target."""
    shaped = np.asarray(rewards, np.float64) - phi
    shaped += gamma * np.where(terminated, 0.0, phi_next)
    return shaped.astype(np.float32)


def reference_rows(rng: np.random.Generator, size: int, wanted: int) -> np.ndarray:
    """The buffer rows of a 'buffer' novelty reference: ``wanted`` of ``size`` drawn uniformly
    without replacement, in order (all of them when the buffer holds no more)."""
    return np.sort(rng.choice(size, wanted, replace=False)) if size > wanted else np.arange(size)


def diversity_reward(novelty_scores: np.ndarray, qdrl: QDRLConfig) -> np.ndarray:
    """The diversity critic's reward from float32 novelty scores, in place: times
    ``qdrl.novelty_scale``, then ``log(1 + .)`` with ``qdrl.novelty_transform = "log"``."""
    if qdrl.novelty_scale != 1.0:
        novelty_scores *= np.float32(qdrl.novelty_scale)
    if qdrl.novelty_transform == "log":
        np.log1p(novelty_scores, out=novelty_scores)
    return novelty_scores


def drawn_rows(indices: np.ndarray, size: int) -> np.ndarray:
    """The distinct values of ``indices`` (any shape, each in [0, size)), in order.

    A mask over the ``size`` rows rather than a sort of the indices: an update phase draws
    several times more indices than the buffer holds (POINT-MAZE: up to 1.6 M for at most
    200,000 rows), and sorting every drawn outcome, as the phase did before, took longer than
    the novelty query itself (docs/benchmarks.md).
    """
    drawn = np.zeros(size, bool)
    drawn[indices.reshape(-1)] = True
    return np.flatnonzero(drawn)


def _unique_rows(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Indices of one copy of each distinct row of a C-contiguous ``(n, d)`` array, and for each
    row the position of its copy: ``rows[first][inverse] == rows``.

    Rows are compared as raw bytes, each row one scalar (an int64 when a row is 8 bytes, as two
    float32 outcomes are), which sorts about 14 times faster than ``np.unique(axis=0)``. The
    novelty of each row is the same: only the order of the distinct rows differs, and 0.0 and
    -0.0 count as two rows.
    """
    width = rows.dtype.itemsize * rows.shape[1]
    as_scalar = np.int64 if width == 8 else np.dtype((np.void, width))
    _, first, inverse = np.unique(
        rows.view(as_scalar).reshape(-1), return_index=True, return_inverse=True
    )
    return first, inverse.reshape(-1)


class Evaluator:
    """Environments and rollouts for a slice of the generation: step 3 of the loop. The Ray
    runtime hosts one in each ``PolicyWorker``."""

    def __init__(self, cfg: ExperimentConfig, num_envs: int, seed: np.random.SeedSequence):
        self.cfg = cfg
        self.info = ENVS[cfg.env.id]
        self.env = make_vec(cfg.env.id, num_envs, **self.info.make_kwargs(cfg.env))
        self.rng = np.random.default_rng(seed)

    def state_dict(self) -> dict:
        return {"rng": self.rng.bit_generator.state}

    def load_state_dict(self, state: dict) -> None:
        self.rng.bit_generator.state = state["rng"]

    def evaluate(
        self,
        params: np.ndarray,
        start: int = 0,
        stop: int | None = None,
        random_actions: str | None = None,
    ) -> tuple[Episodes, Episodes, EpisodeStats]:
        """Actors ``params[start:stop]`` play one episode each. Returns (episodes for the replay
        buffer, episodes whose return and outcome go to the archive, their stats); the two are
        the same unless ``rollout.archive_episode = "noiseless"``. With ``random_actions`` (a
        :class:`~qdray.rollout.RandomActions` kind: the warm-up) random actions play in the
        actors' places, one episode each, without exploration noise or a second episode."""
        started = time.perf_counter()
        info, r = self.info, self.cfg.rollout
        params = params[start:stop]
        gamma = self.cfg.td3.gamma
        if random_actions is not None:
            actors = RandomActions(random_actions, self.rng, len(params), info.action_dim)
            noisy = rollout(self.env, actors, self.rng, 0.0, gamma)
        else:
            actors = BatchedActors(params, info.obs_dim, info.action_dim, self.cfg.td3.actor_hidden)
            noisy = rollout(
                self.env,
                actors,
                self.rng,
                r.action_noise,
                gamma,
                r.noise_correlation,
                r.noise_exponent,
            )
        if r.archive_episode == "noisy" or random_actions is not None:
            transitions, scored = noisy, noisy
        else:
            scored = rollout(self.env, actors, self.rng, 0.0, gamma)
            transitions = Episodes.concatenate([noisy, scored])
        stats = EpisodeStats(
            transitions.reached_goal,
            transitions.env_steps,
            scored.returns,
            scored.reached_goal,
            scored.final_outcomes,
            time.perf_counter() - started,
            scored_moved=scored.moved,
            scored_at_bound=scored.actions_at_bound,
            scored_action_coords=int(scored.actions.size),
        )
        return transitions, scored, stats


class ArchiveKeeper:
    """The archive and the selection: step 1 of the loop, and the archive's half of step 4. The
    Ray runtime hosts it in the ``ArchiveActor``."""

    def __init__(self, cfg: ExperimentConfig, seeds: RunSeeds):
        info = ENVS[cfg.env.id]
        self.cfg = cfg
        self.info = info
        param_dim = actor_param_dim(info.obs_dim, info.action_dim, cfg.td3.actor_hidden)
        self.archive = Archive(cfg.archive, info.outcome_dim, param_dim)
        self.rng = np.random.default_rng(seeds.selection)
        self._busy_s = 0.0  # time spent in select and add since the last stats()

    def _scores(self) -> np.ndarray:
        return selection_scores(self.archive)

    def select(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """N members from the Pareto fronts of (quality, novelty): their params and ids."""
        started = time.perf_counter()
        scores = self._scores()
        chosen = select_generation(scores, n, self.rng)
        roles = _roles_for(self.cfg)
        if len(np.unique(roles)) > 1:  # one role: the dealing changes nothing
            how = self.cfg.qdrl.role_assignment
            chosen = deal_roles(how, chosen, scores[chosen], roles, self.rng)
        out = self.archive.params(chosen), self.archive.ids[chosen].copy()
        self._busy_s += time.perf_counter() - started
        return out

    def outcomes(self) -> np.ndarray:
        return self.archive.outcomes.copy()

    def snapshot(self) -> Archive:
        return self.archive

    def member_params(self, index: int) -> np.ndarray:
        """The flat parameters of the member in row ``index`` of :meth:`table`."""
        return self.archive.params(np.array([index]))[0]

    def table(self) -> dict[str, np.ndarray]:
        """The members without their parameters: one column per outcome dimension, quality,
        episode return, novelty, iteration added, id."""
        a = self.archive
        columns = {f"outcome_{i}": a.outcomes[:, i].copy() for i in range(a.outcomes.shape[1])}
        columns.update(
            quality=a.quality.copy(),
            episode_return=a.episode_returns.copy(),
            novelty=a.member_novelty(),
            iteration=a.iterations.copy(),
            id=a.ids.copy(),
        )
        return columns

    def state_dict(self) -> dict:
        return {"archive": self.archive.state_dict(), "rng": self.rng.bit_generator.state}

    def load_state_dict(self, state: dict) -> None:
        self.archive.load_state_dict(state["archive"])
        self.rng.bit_generator.state = state["rng"]

    def add(self, params: np.ndarray, iteration: int, *scored: Episodes) -> list[AddStatus]:
        """(params, quality, return, final outcome) of each actor; ``scored`` are the rollouts of
        consecutive slices of the generation, in order."""
        ep = Episodes.concatenate(list(scored)) if len(scored) > 1 else scored[0]
        quality = {
            "discounted": ep.discounted_returns,
            "undiscounted": ep.returns,
            "final": ep.final_rewards,
        }[self.cfg.qdrl.selection_quality]
        return self.archive.add_batch(params, quality, ep.returns, ep.final_outcomes, iteration)

    def stats(self) -> dict[str, float]:
        """Archive metrics of the iteration, and the time spent in select and add since the
        last call (``time/archive_s``)."""
        started = time.perf_counter()
        out = {
            "archive/size": float(len(self.archive)),
            "archive/coverage": coverage(self.archive.outcomes, self.info.outcome_bounds),
            "archive/best_return": float(self.archive.episode_returns.max()),
        }
        if self.cfg.variant.pareto:
            out["pareto/front_size"] = float(
                len(nondominated_fronts(self._scores(), max_count=1)[0])
            )
        out["time/archive_s"] = self._busy_s + time.perf_counter() - started
        self._busy_s = 0.0
        return out


def slice_bounds(n_actors: int, n_evaluators: int) -> np.ndarray:
    """Evaluator ``w`` plays actors ``bounds[w]:bounds[w + 1]``."""
    if not 1 <= n_evaluators <= n_actors:
        raise ValueError(f"{n_evaluators} evaluators for {n_actors} actors: need 1..{n_actors}")
    return np.linspace(0, n_actors, n_evaluators + 1).astype(int)


class Parts(Protocol):
    """Where the loop's three parts run, one method per thing the driver asks of them.

    :class:`LocalParts` runs them in this process and returns the results themselves; the Ray
    runtime (``qdray.distributed.RayParts``) runs them in Ray actors and returns object refs,
    which the driver passes on to the next call unopened and fetches with :meth:`get` only where
    it needs the numbers. So a return value here is "a value, or a Ray object ref of it".
    """

    n_evaluators: int

    def select(self, n: int) -> tuple[Any, Any]:
        """N actors from the archive's Pareto fronts: their parameters ``(n, P)`` and rows."""

    def archive_outcomes(self) -> Any:
        """The archive's final outcomes ``(n, D)``, the paper's novelty reference."""

    def update(
        self, params: Any, roles: np.ndarray, n_steps: int, outcomes: Any
    ) -> tuple[Any, Any]:
        """``n_steps`` population gradient steps from ``params``: new parameters and losses."""

    def evaluate(
        self, worker: int, params: Any, start: int, stop: int, random_actions: str | None = None
    ) -> tuple[Any, Any, Any]:
        """Evaluator ``worker`` plays actors ``start:stop``: transitions, scored episodes, stats."""

    def add_transitions(self, transitions: list) -> Any:
        """Into the replay buffer; returns its size."""

    def add_to_archive(self, params: Any, iteration: int, scored: list) -> Any:
        """The evaluated generation into the archive; returns each actor's ``AddStatus``."""

    def archive_stats(self) -> Any:
        """The archive's metrics (``archive/*``, its time)."""

    def archive_table(self) -> Any:
        """The members as columns, without their parameters."""

    def archive_snapshot(self) -> Any:
        """The archive itself, parameters included."""

    def member_params(self, index: int) -> Any:
        """One member's parameters."""

    def state_dict(self) -> dict[str, Any]:
        """``{"learner", "archive", "evaluators": [...]}``: the parts' states."""

    def load_state_dict(self, state: dict[str, Any]) -> Any:
        """Sets the parts' states from :meth:`state_dict`'s (fetched) output."""

    def get(self, value: Any) -> Any:
        """The value of a result (or a list of them): fetched if it is a ref, else itself."""


class LocalParts:
    """The parts in this process (:class:`Parts`): every method returns the result itself."""

    def __init__(self, cfg: ExperimentConfig, seeds: RunSeeds):
        self.learner = Learner(cfg, seeds)
        self.archive = ArchiveKeeper(cfg, seeds)
        self.evaluators = [Evaluator(cfg, cfg.qdrl.n_actors, seeds.rollout(1)[0])]
        self.n_evaluators = 1

    def select(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        return self.archive.select(n)

    def archive_outcomes(self) -> np.ndarray:
        return self.archive.outcomes()

    def update(self, params, roles, n_steps, outcomes) -> tuple[np.ndarray, dict[str, float]]:
        return self.learner.update(params, roles, n_steps, outcomes)

    def evaluate(
        self, worker, params, start, stop, random_actions=None
    ) -> tuple[Episodes, Episodes, EpisodeStats]:
        return self.evaluators[worker].evaluate(params, start, stop, random_actions)

    def add_transitions(self, transitions: list) -> int:
        return self.learner.add(*transitions)

    def add_to_archive(self, params, iteration, scored: list) -> list[AddStatus]:
        return self.archive.add(params, iteration, *scored)

    def archive_stats(self) -> dict[str, float]:
        return self.archive.stats()

    def archive_table(self) -> dict[str, np.ndarray]:
        return self.archive.table()

    def archive_snapshot(self) -> Archive:
        return self.archive.snapshot()

    def member_params(self, index: int) -> np.ndarray:
        return self.archive.member_params(index)

    def state_dict(self) -> dict[str, Any]:
        return {
            "learner": self.learner.state_dict(),
            "archive": self.archive.state_dict(),
            "evaluators": [w.state_dict() for w in self.evaluators],
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.learner.load_state_dict(state["learner"])
        self.archive.load_state_dict(state["archive"])
        for w, s in zip(self.evaluators, state["evaluators"], strict=True):
            w.load_state_dict(s)

    def get(self, value):
        return value


class QDRL(ScoreMarks):
    """The driver of QD-RL: the five steps over the three parts (learner, evaluators, archive).

    The parts live in this process by default; the Ray runtime passes ``parts`` whose methods
    run in Ray actors and return object refs, so data flows between actors as refs, and the
    driver fetches only the few numbers it reports (:class:`Parts`).

    Args:
        cfg: a validated experiment config.
        parts: where the parts run; default: this process.
    """

    def __init__(self, cfg: ExperimentConfig, parts: Parts | None = None):
        self.cfg = cfg
        self.env_info = ENVS[cfg.env.id]
        seeds = RunSeeds(cfg.seed)
        self.parts: Parts = parts or LocalParts(cfg, seeds)
        self.roles = _roles_for(cfg)
        info = self.env_info
        init = init_actor_params(
            cfg.qdrl.n_actors,
            info.obs_dim,
            info.action_dim,
            cfg.td3.actor_hidden,
            torch.Generator().manual_seed(seeds.init),
        )
        self.generation = Generation(init, self.roles.copy(), np.full(len(init), -1))
        self.iteration = 0
        self.env_steps = 0
        self.gradient_steps = 0
        self.last_eval_steps = 0
        self.best_return = -np.inf
        # The first env step at which a policy reached the goal: an archive (scored) episode
        # ended in it. With rollout.archive_episode = "noiseless" that is the noiseless episode.
        self.goal_reached_at: int | None = None
        # Exploration's: the first env step at which any episode that fed the replay buffer
        # (noisy ones included) ended in the goal; noise alone may have carried it there.
        self.exploration_goal_reached_at: int | None = None
        self.best_score = -np.inf
        # The env step at which the population's best score first reached each of the env's
        # score marks and its score threshold (keys as formatted by score_mark_key).
        self.score_reached_at: dict[str, int | None] = {
            score_mark_key(m): None for m in self._score_marks()
        }
        self.last_scores: np.ndarray | None = None

    @property
    def archive(self) -> Archive:
        """The archive itself, parameters included (a Ray run fetches it from its actor)."""
        return self.parts.get(self.parts.archive_snapshot())

    def archive_table(self) -> dict[str, np.ndarray]:
        """The archive's members as columns, without their parameters (cheap to fetch)."""
        return self.parts.get(self.parts.archive_table())

    # --- the five steps ---------------------------------------------------------------------

    def select(self) -> Generation:
        """Step 1: N actors from the archive's Pareto fronts of (quality, novelty), or, for the
        variants without selection, the generation that was just evaluated."""
        if not self.cfg.variant.pareto:
            return self.generation
        params, parents = self.parts.select(self.cfg.qdrl.n_actors)
        return Generation(params, self.roles.copy(), parents)

    def update(self, generation: Generation) -> tuple[Generation, dict[str, float]]:
        """Step 2: ``int(last evaluation's env steps × ratio)`` population gradient steps."""
        n_steps = int(self.last_eval_steps * self.cfg.qdrl.gradient_steps_ratio)
        if n_steps == 0:
            return generation, {}
        p = self.parts
        outcomes = p.archive_outcomes()
        params, losses = p.update(generation.params, generation.roles, n_steps, outcomes)
        self.gradient_steps += n_steps
        return Generation(params, generation.roles, generation.parents), losses

    def evaluate(
        self, generation: Generation, random_actions: str | None = None
    ) -> tuple[list, list, list]:
        """Step 3: every actor plays one episode, each evaluator a consecutive slice (with
        ``random_actions``, random actions play in their places: :meth:`warm_up`)."""
        p = self.parts
        bounds = slice_bounds(self.cfg.qdrl.n_actors, p.n_evaluators)
        results = [
            p.evaluate(w, generation.params, int(bounds[w]), int(bounds[w + 1]), random_actions)
            for w in range(p.n_evaluators)
        ]
        transitions, scored, stats = (list(x) for x in zip(*results, strict=True))
        return transitions, scored, stats

    def warm_up(self) -> int:
        """Before the initial population plays: ``rollout.warmup_rounds`` rounds of one
        random-action episode per actor, into the replay buffer alone (the archive never sees
        them). Their env steps count in ``env_steps`` but not in ``last_eval_steps``, so they
        earn no gradient steps: the buffer starts with experience of an ant in motion, as TD3's
        random start gives it. The paper has no warm-up (``warmup_rounds = 0``). Returns the
        env steps played."""
        r, p, played = self.cfg.rollout, self.parts, 0
        for _ in range(r.warmup_rounds):
            transitions, _, stats = self.evaluate(self.generation, r.warmup_actions)
            p.add_transitions(transitions)
            played += EpisodeStats.concatenate(p.get(stats)).env_steps
        self.env_steps += played
        return played

    def store(self, generation: Generation, transitions: list, scored: list, stats: list):
        """Step 4: transitions into the replay buffer; (params, return, outcome) to the archive.
        Returns the archive's verdicts and the episodes' stats."""
        p = self.parts
        p.add_transitions(transitions)
        statuses = p.add_to_archive(generation.params, self.iteration, scored)
        stats = EpisodeStats.concatenate(p.get(stats))
        self.generation = generation
        self.last_eval_steps = stats.env_steps
        self.env_steps += stats.env_steps
        # The archive's episodes only: with a separate noiseless archive episode, the noisy
        # episodes that fill the buffer are exploration, not what the population can do (so
        # EpisodeStats carries no returns of theirs).
        self.best_return = max(self.best_return, float(stats.scored_returns.max()))
        if self.goal_reached_at is None and stats.scored_reached_goal.any():
            self.goal_reached_at = self.env_steps
        if self.exploration_goal_reached_at is None and stats.reached_goal.any():
            self.exploration_goal_reached_at = self.env_steps
        self.last_scores = self.scores(stats.scored_final_outcomes)
        if self.last_scores is not None:
            self.best_score = max(self.best_score, float(self.last_scores.max()))
            for mark in self._score_marks():
                key = score_mark_key(mark)
                if self.score_reached_at.get(key) is None and self.last_scores.max() >= mark:
                    self.score_reached_at[key] = self.env_steps
        return statuses, stats

    def report(self, statuses, stats: EpisodeStats, losses, iteration_s: float):
        """Step 5: the iteration's metrics. Phase times are measured where the phases run;
        ``time/overhead_s`` is the rest of the iteration's wall time (transfers, the driver)."""
        p = self.parts
        statuses = np.asarray(p.get(statuses))
        losses = dict(p.get(losses))
        archive = p.get(p.archive_stats())
        times = {
            "time/update_s": losses.pop("time/update_s", 0.0),
            "time/rollout_s": stats.rollout_s,
            "time/archive_s": archive.pop("time/archive_s"),
        }
        times["time/overhead_s"] = max(0.0, iteration_s - sum(times.values()))
        times["time/iteration_s"] = iteration_s
        metrics = {
            "return/best": float(stats.scored_returns.max()),
            "return/mean": float(stats.scored_returns.mean()),
            "return/best_so_far": self.best_return,
            "goal/episodes_in_goal": float(stats.scored_reached_goal.sum()),
            **_policy_metrics(stats),
            **self._score_metrics(),
            **archive,
            "archive/added_new": float((statuses == AddStatus.NEW).sum()),
            "archive/improved": float((statuses == AddStatus.IMPROVE_EXISTING).sum()),
            "gradient_steps": float(self.gradient_steps),
            **losses,
            **times,
        }
        return IterationReport(self.iteration, self.env_steps, self.gradient_steps, metrics)

    def _score_metrics(self) -> dict[str, float]:
        scores = self.last_scores
        if scores is None:
            return {}
        return {
            "score/best": float(scores.max()),
            "score/mean": float(scores.mean()),
            "score/best_so_far": self.best_score,
        }

    # --- checkpoints -------------------------------------------------------------------------

    _COUNTERS = (
        "iteration",
        "env_steps",
        "gradient_steps",
        "last_eval_steps",
        "best_return",
        "goal_reached_at",
        "exploration_goal_reached_at",
        "best_score",
        "score_reached_at",
    )

    def state_dict(self) -> dict:
        """Everything the run needs to go on: counters, the generation, and the state of every
        part (archive, replay buffer, critics and their optimiser, RNG states)."""
        p = self.parts
        parts = p.state_dict()
        return {
            "counters": {k: getattr(self, k) for k in self._COUNTERS},
            "generation": {
                "params": self.generation_params(),
                "roles": self.generation.roles,
                "parents": np.asarray(p.get(self.generation.parents)),
            },
            "learner": p.get(parts["learner"]),
            "archive": p.get(parts["archive"]),
            "evaluators": p.get(parts["evaluators"]),
        }

    def load_state_dict(self, state: dict) -> None:
        p = self.parts
        if len(state["evaluators"]) != p.n_evaluators:
            raise ValueError(
                f"the checkpoint has {len(state['evaluators'])} policy workers, this run "
                f"{p.n_evaluators}: resume with the same runtime.workers"
            )
        counters = dict(state["counters"])
        # A checkpoint from before the score marks kept the threshold's step alone: the other
        # marks are counted from the resume on.
        threshold_at = counters.pop("threshold_reached_at", None)
        if "score_reached_at" not in counters:
            marks = dict(self.score_reached_at)
            if self.env_info.score_threshold is not None:
                marks[score_mark_key(self.env_info.score_threshold)] = threshold_at
            counters["score_reached_at"] = marks
        if "exploration_goal_reached_at" not in counters:
            counters.update(self._goal_counters_of_old(counters["goal_reached_at"]))
        for k, v in counters.items():
            setattr(self, k, v)
        g = state["generation"]
        self.generation = Generation(g["params"], g["roles"], g["parents"])
        p.get(p.load_state_dict(state))

    def _goal_counters_of_old(self, any_episode_at: int | None) -> dict[str, int | None]:
        """The goal counters of a checkpoint from before they were two, whose
        ``goal_reached_at`` counted any episode that fed the buffer. With the noisy episode
        scored the two are the same; with a noiseless archive episode the step a policy reached
        the goal was not kept: it is counted from the resume on, and the run says so."""
        if self.cfg.rollout.archive_episode == "noisy" or any_episode_at is None:
            return {
                "goal_reached_at": any_episode_at,
                "exploration_goal_reached_at": any_episode_at,
            }
        print(
            "qdray: this checkpoint's goal step counted any episode, noisy ones included "
            f"({any_episode_at:,} env steps): kept as exploration_goal_reached_at; a policy's "
            "first goal is counted from the resume on",
            file=sys.stderr,
        )
        return {"goal_reached_at": None, "exploration_goal_reached_at": any_episode_at}

    def member_params(self, index: int) -> np.ndarray:
        """The parameters of the archive member at row ``index`` of :meth:`archive_table`."""
        return self.parts.get(self.parts.member_params(index))

    def generation_params(self) -> np.ndarray:
        """The current generation's parameters, fetched if they live in an actor."""
        return self.parts.get(self.generation.params)


def train(
    algo: QDRL,
    max_env_steps: int,
    on_iteration: Callable[[IterationReport], bool | None] = lambda report: None,
) -> QDRL:
    """Algorithm 2: evaluate the initial population, then select, update, evaluate, store, report
    until ``max_env_steps`` env steps have been played, or until ``on_iteration`` returns True."""
    if algo.env_steps == 0:  # a resumed run has played its initial episodes already
        started = time.perf_counter()
        algo.warm_up()
        transitions, scored, stats = algo.evaluate(algo.generation)
        statuses, stats = algo.store(algo.generation, transitions, scored, stats)
        if on_iteration(algo.report(statuses, stats, {}, time.perf_counter() - started)):
            return algo
    while algo.env_steps < max_env_steps:
        started = time.perf_counter()
        algo.iteration += 1
        generation = algo.select()  # 1. select
        generation, losses = algo.update(generation)  # 2. update
        transitions, scored, stats = algo.evaluate(generation)  # 3. evaluate
        statuses, stats = algo.store(generation, transitions, scored, stats)  # 4. store
        report = algo.report(statuses, stats, losses, time.perf_counter() - started)  # 5. report
        if on_iteration(report):
            break
    return algo
