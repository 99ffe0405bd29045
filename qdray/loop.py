"""The QD-RL loop (Algorithm 2 of the paper), over the algorithm's parts.

:func:`train` is the loop itself and reads like the pseudo-code: select, update, evaluate, store,
report. :class:`QDRL` holds the parts (archive, replay buffer, population learner, evaluator) in
one process and gives each step of the loop one method; the Ray runtime implements the same
methods with the parts in Ray actors.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch

from qdray.archive import AddStatus, Archive, novelty
from qdray.config import ExperimentConfig
from qdray.envs import ENVS, make_vec
from qdray.pareto import nondominated_fronts, select_generation
from qdray.replay import ReplayBuffer
from qdray.rollout import Episodes, rollout
from qdray.td3 import DIVERSITY, QUALITY, BatchedActors, PopulationLearner, init_actor_params


@dataclass
class Generation:
    """The actors being trained or evaluated: flat parameters ``(n, p)`` and a role each."""

    params: np.ndarray
    roles: np.ndarray  # (n,) QUALITY or DIVERSITY
    parents: np.ndarray  # (n,) archive ids of the members they were selected from; -1: none


@dataclass
class IterationReport:
    """What one iteration did, for progress, MLflow and tests."""

    iteration: int
    env_steps: int
    gradient_steps: int
    metrics: dict[str, float] = field(default_factory=dict)


def _roles_for(cfg: ExperimentConfig) -> np.ndarray:
    n = cfg.qdrl.n_actors
    n_quality = int(round(n * cfg.variant.quality_fraction))
    return np.array([QUALITY] * n_quality + [DIVERSITY] * (n - n_quality), dtype=np.int64)


class QDRL:
    """QD-RL in one process: the archive, the replay buffer, the learner and the evaluator.

    Args:
        cfg: a validated experiment config.
    """

    def __init__(self, cfg: ExperimentConfig):
        self.cfg = cfg
        info = ENVS[cfg.env.id]
        self.env_info = info
        seeds = np.random.SeedSequence(cfg.seed).spawn(5)
        init_seed, learner_seed = (int(s.generate_state(1)[0]) for s in seeds[:2])
        self.rollout_rng = np.random.default_rng(seeds[2])
        self.selection_rng = np.random.default_rng(seeds[3])
        self.replay_rng = np.random.default_rng(seeds[4])

        self.roles = _roles_for(cfg)
        kinds = tuple(sorted(set(self.roles.tolist())))
        self.learner = PopulationLearner(
            cfg.td3, info.obs_dim, info.action_dim, cfg.qdrl.n_actors, kinds, learner_seed
        )
        self.buffer = ReplayBuffer(
            cfg.replay.capacity, info.obs_dim, info.action_dim, info.outcome_dim
        )
        init = init_actor_params(
            cfg.qdrl.n_actors,
            info.obs_dim,
            info.action_dim,
            cfg.td3.actor_hidden,
            torch.Generator().manual_seed(init_seed),
        )
        self.archive = Archive(cfg.archive, info.outcome_dim, init.shape[1])
        self.env = make_vec(cfg.env.id, cfg.qdrl.n_actors, **self._env_kwargs())
        self.generation = Generation(init, self.roles.copy(), np.full(len(init), -1))

        self.iteration = 0
        self.env_steps = 0
        self.gradient_steps = 0
        self.last_eval_steps = 0
        self.best_return = -np.inf
        self.goal_reached_at: int | None = None

    def _env_kwargs(self) -> dict:
        return (
            {"reward_type": self.cfg.env.reward} if self.cfg.env.id == "qdray/PointMaze-v0" else {}
        )

    # --- the five steps ---------------------------------------------------------------------

    def select(self) -> Generation:
        """Step 1: N actors from the archive's Pareto fronts of (quality, novelty), or, for the
        variants without selection, the generation that was just evaluated."""
        if not self.cfg.variant.pareto:
            return self.generation
        scores = np.stack([self.archive.quality, self.archive.member_novelty()], axis=1)
        chosen = select_generation(scores, self.cfg.qdrl.n_actors, self.selection_rng)
        # select_generation shuffles, so dealing roles by position gives each role random members.
        return Generation(self.archive.params(chosen), self.roles.copy(), self.archive.ids[chosen])

    def update(self, generation: Generation) -> tuple[Generation, dict[str, float]]:
        """Step 2: ``int(last evaluation's env steps × ratio)`` population gradient steps; the
        novelty rewards of all of them in one k-NN query against the frozen archive."""
        n_steps = int(self.last_eval_steps * self.cfg.qdrl.gradient_steps_ratio)
        if n_steps == 0:
            return generation, {}
        idx = self.buffer.sample_indices(self.replay_rng, n_steps, self.cfg.td3.batch_size)
        batch = self.buffer.get(idx)
        novelty = self._novelty_of_outcomes(batch.outcomes)
        self.learner.set_generation(generation.params, generation.roles)
        losses = self.learner.update(
            batch.obs, batch.actions, batch.rewards, novelty, batch.next_obs, batch.terminated
        )
        self.gradient_steps += n_steps
        return Generation(self.learner.actor_params(), generation.roles, generation.parents), losses

    def evaluate(self, generation: Generation) -> tuple[Episodes, Episodes]:
        """Step 3: every actor plays one episode. Returns (episodes for the replay buffer,
        episodes whose return and outcome go to the archive); they are the same unless
        ``rollout.archive_episode = "noiseless"``."""
        actors = BatchedActors(
            generation.params,
            self.env_info.obs_dim,
            self.env_info.action_dim,
            self.cfg.td3.actor_hidden,
        )
        gamma = self.cfg.td3.gamma
        r = self.cfg.rollout
        noisy = rollout(
            self.env, actors, self.rollout_rng, r.action_noise, gamma, r.noise_correlation
        )
        if self.cfg.rollout.archive_episode == "noisy":
            return noisy, noisy
        clean = rollout(self.env, actors, self.rollout_rng, 0.0, gamma)
        return Episodes.concatenate([noisy, clean]), clean

    def store(
        self, generation: Generation, transitions: Episodes, scored: Episodes
    ) -> list[AddStatus]:
        """Step 4: transitions into the replay buffer; (params, return, outcome) to the archive."""
        self.buffer.add(
            transitions.obs,
            transitions.actions,
            transitions.outcomes,
            transitions.rewards,
            transitions.next_obs,
            transitions.terminated,
        )
        quality = (
            scored.discounted_returns
            if self.cfg.qdrl.selection_quality == "discounted"
            else scored.returns
        )
        statuses = self.archive.add_batch(
            generation.params, quality, scored.returns, scored.final_outcomes, self.iteration
        )
        self.generation = generation
        self.last_eval_steps = transitions.env_steps
        self.env_steps += transitions.env_steps
        all_returns = transitions.returns
        self.best_return = max(self.best_return, float(all_returns.max()))
        if self.goal_reached_at is None and transitions.reached_goal.any():
            self.goal_reached_at = self.env_steps
        return statuses

    # --- helpers ----------------------------------------------------------------------------

    def _novelty_of_outcomes(self, outcomes: np.ndarray) -> np.ndarray:
        """Novelty of ``(G, B, d)`` outcomes against the archive, each distinct row queried once."""
        flat = outcomes.reshape(-1, outcomes.shape[-1])
        unique, inverse = np.unique(flat, axis=0, return_inverse=True)
        scores = novelty(unique, self.archive.outcomes, self.cfg.archive.k)
        return scores[inverse.reshape(-1)].reshape(outcomes.shape[:-1]).astype(np.float32)

    def coverage(self, bins: int = 10) -> float:
        """Share of the cells of a ``bins × bins`` grid over the outcome space that hold an
        archive outcome (first two outcome dimensions)."""
        if len(self.archive) == 0:
            return 0.0
        (x0, x1), (y0, y1) = self.env_info.outcome_bounds[:2]
        o = self.archive.outcomes
        ix = np.clip(((o[:, 0] - x0) / (x1 - x0) * bins).astype(int), 0, bins - 1)
        iy = np.clip(((o[:, 1] - y0) / (y1 - y0) * bins).astype(int), 0, bins - 1)
        return len(np.unique(ix * bins + iy)) / bins**2

    def report(
        self,
        episodes: Episodes,
        statuses: list[AddStatus],
        losses: dict[str, float],
        times: dict[str, float],
    ) -> IterationReport:
        """Step 5: the iteration's metrics."""
        statuses = np.asarray(statuses)
        metrics = {
            "return/best": float(episodes.returns.max()),
            "return/mean": float(episodes.returns.mean()),
            "return/best_so_far": self.best_return,
            "goal/episodes_in_goal": float(episodes.reached_goal.sum()),
            "archive/size": float(len(self.archive)),
            "archive/coverage": self.coverage(),
            "archive/added_new": float((statuses == AddStatus.NEW).sum()),
            "archive/improved": float((statuses == AddStatus.IMPROVE_EXISTING).sum()),
            "archive/best_return": float(self.archive.episode_returns.max()),
            "gradient_steps": float(self.gradient_steps),
            **losses,
            **{f"time/{k}_s": v for k, v in times.items()},
        }
        if self.cfg.variant.pareto and len(self.archive):
            scores = np.stack([self.archive.quality, self.archive.member_novelty()], axis=1)
            metrics["pareto/front_size"] = float(len(nondominated_fronts(scores, max_count=1)[0]))
        return IterationReport(self.iteration, self.env_steps, self.gradient_steps, metrics)


def train(
    algo: QDRL,
    max_env_steps: int,
    on_iteration: Callable[[IterationReport], bool | None] = lambda report: None,
) -> QDRL:
    """Algorithm 2: evaluate the initial population, then select, update, evaluate, store, report
    until ``max_env_steps`` env steps have been played, or until ``on_iteration`` returns True."""
    clock = _Clock()
    if algo.iteration == 0:
        with clock("rollout"):
            transitions, scored = algo.evaluate(algo.generation)
        with clock("archive"):
            statuses = algo.store(algo.generation, transitions, scored)
        if on_iteration(algo.report(scored, statuses, {}, clock.pop())):
            return algo
    while algo.env_steps < max_env_steps:
        algo.iteration += 1
        with clock("archive"):
            generation = algo.select()  # 1. select
        with clock("update"):
            generation, losses = algo.update(generation)  # 2. update
        with clock("rollout"):
            transitions, scored = algo.evaluate(generation)  # 3. evaluate
        with clock("archive"):
            statuses = algo.store(generation, transitions, scored)  # 4. store
        if on_iteration(algo.report(scored, statuses, losses, clock.pop())):  # 5. report
            break
    return algo


class _Clock:
    """Wall time per phase of an iteration."""

    def __init__(self):
        self.times: dict[str, float] = {}
        self._start = time.perf_counter()
        self._phase = ""

    def __call__(self, phase: str) -> _Clock:
        self._phase = phase
        return self

    def __enter__(self) -> None:
        self._t0 = time.perf_counter()

    def __exit__(self, *exc) -> None:
        self.times[self._phase] = self.times.get(self._phase, 0.0) + time.perf_counter() - self._t0

    def pop(self) -> dict[str, float]:
        times = {"update": 0.0, "rollout": 0.0, "archive": 0.0, **self.times}
        now = time.perf_counter()
        times["iteration"] = now - self._start
        self._start, self.times = now, {}
        return times
