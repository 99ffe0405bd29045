"""The ES family's driver: ES, NS-ES, NSR-ES, NSRA-ES and ME-ES (explore, exploit,
explore-exploit), one iteration at a time over the workers that play the episodes.

An iteration, for every variant:

1. pick the policy to move (``theta``): the one mean of ES; a member of NS-ES's meta-population,
   drawn with probability proportional to its novelty; ME-ES's current grid cell's policy;
2. draw ``es.pairs`` noise offsets and have the workers play every mirrored pair;
3. turn the pairs' episodes into weights: centred ranks of the fitness (ES, ME-ES exploit), of the
   novelty of their outcomes against the archive (NS-ES, ME-ES explore), their mean (NSR-ES) or
   NSRA-ES's adaptive mix;
4. one Adam step of ``theta`` up the estimated gradient, with weight decay;
5. play ``es.eval_episodes`` episodes of the new ``theta``; its mean outcome joins the novelty
   archive (and ME-ES's grid, when it beats the cell's elite), and NSRA-ES adapts its weight;
6. with ``es.obs_norm``, the observations the perturbations' episodes recorded join the running
   statistics that the next generation reads (the evaluation read this generation's).

The reference is the ME-ES code (uber-research/Map-Elites-Evolutionary, ``es_modular/``:
``es_manager.py``'s ``optimize`` and ``next_generation``, ``es.py``, ``bc_archive.py``), the code
behind the ES rows of the paper's Table 2; docs/design.md lists where qdray differs and why.

The env steps are counted apart: the perturbations' (``perturbation_steps``, the ME-ES code's
count of sampled steps) and the mean's evaluations' (``evaluation_steps``); ``env_steps`` is
their sum, and ``es.budget_count`` says which one ``qdrl.max_env_steps`` counts.

The driver holds all the state (the workers are stateless), so a checkpoint is the driver's
state, and a worker that dies is replaced and given its chunks again.

The object offers what :mod:`qdray.experiment` reads of a QD-TD3 run (:class:`qdray.loop.QDRL`):
counters, ``archive_table``, ``scores``, ``member_params``, ``state_dict``.
"""

from __future__ import annotations

import copy
import time
from collections.abc import Callable

import numpy as np
import torch
from threadpoolctl import threadpool_limits

from qdray.config import (
    ES_VARIANTS,
    ME_ES_EXPLORE,
    ME_ES_EXPLORE_EXPLOIT,
    ME_ES_VARIANTS,
    NS_ES,
    NSR_ES,
    NSRA_ES,
    ExperimentConfig,
)
from qdray.envs import ENVS
from qdray.es.core import (
    Adam,
    Grid,
    NoiseTable,
    NSRAWeight,
    ObsStats,
    ascent_update,
    centered_ranks,
    es_gradient,
    meta_population_probabilities,
    novelty,
)
from qdray.es.evaluate import ESEvaluator, Played, chunk_count, pairs_of
from qdray.mlp import fold_normalisation, normc_params
from qdray.report import IterationReport, ScoreMarks, coverage, score_mark_key
from qdray.td3 import actor_param_dim, init_actor_params

#: The starting members' stored novelty: the ME-ES code's "optimistic evaluation" of each
#: starting population (es.py, ``get_theta_eval(start=True)``: ``10 * np.ones``).
START_NOVELTY = 10.0
#: The ME-ES code's novelty of the starting cells (bc_archive.py, ``add`` at iteration -1).
START_CELL_NOVELTY = 1e6
#: The counts an event is kept at, beside ``env_steps``: ``<key>_in_perturbation_steps``.
EVENT_KEYS = ("goal_reached_at", "exploration_goal_reached_at", "mean_goal_reached_at")


def explore_probabilities(novelties: np.ndarray, top: int = 5) -> np.ndarray:
    """ME-ES explore's draw of a cell: the ``top`` most novel cells keep their novelty, the others
    get 0, then ``p = 0.1 / n + 0.9 novelty / sum`` (every cell keeps a small chance). A
    novelty that is not finite (an elite with no other archive point) makes the draw uniform:
    the ME-ES code's probabilities then fail its check (``fix_probas``) and it draws so."""
    nov = np.asarray(novelties, dtype=np.float64)
    n = len(nov)
    if not np.isfinite(nov).all():
        return np.full(n, 1.0 / n)
    kept = np.zeros(n)
    best = np.argsort(-nov, kind="stable")[:top]
    kept[best] = nov[best]
    total = kept.sum()
    share = kept / total if total > 0 else np.full(n, 1.0 / n)
    return 0.1 / n + 0.9 * share


def exploit_choice(rng: np.random.Generator, values: np.ndarray) -> int:
    """ME-ES exploit's draw of a cell; ``values`` in the order the cells were discovered.

    With probability 0.5, or when fewer than 5 cells exist, the best cell. Otherwise one of the
    two best among the last five discovered (from index ``max(n // 2, n - 5)`` on), drawn in
    proportion to their values shifted to be positive (``v + 1 - min v``)."""
    v = np.asarray(values, dtype=np.float64)
    n = len(v)
    if n < 5 or rng.random() < 0.5:
        return int(np.argmax(v))
    recent = np.arange(max(n // 2, n - 5), n)
    shifted = v[recent] + 1.0 - v.min()
    top2 = recent[np.argsort(-shifted, kind="stable")[:2]]
    w = shifted[np.argsort(-shifted, kind="stable")[:2]]
    return int(rng.choice(top2, p=w / w.sum()))


class ESRun(ScoreMarks):
    """One run of a variant of the ES family.

    Args:
        cfg: a validated config whose ``qdrl.variant`` is one of ``ES_VARIANTS``.
        parts: where episodes are played (:class:`ESLocalParts` or the Ray runtime's
            ``ESRayParts``); default: in this process.
    """

    def __init__(self, cfg: ExperimentConfig, parts=None):
        if cfg.qdrl.variant not in ES_VARIANTS:
            raise ValueError(f"{cfg.qdrl.variant} is not an ES variant ({', '.join(ES_VARIANTS)})")
        self.cfg, self.es = cfg, cfg.es
        self.variant = cfg.qdrl.variant
        self.env_info = ENVS[cfg.env.id]
        info = self.env_info
        self.hidden = tuple(cfg.td3.actor_hidden)
        self.dim = actor_param_dim(info.obs_dim, info.action_dim, self.hidden)
        # The driver's matrix products (the gradient, the novelty) are small. A BLAS pool of
        # several threads keeps its idle threads spinning for about 0.1 s after each, which on
        # a machine whose cores all play episodes takes one of them from the workers (measured:
        # the driver's CPU a 500-pair POINT-MAZE iteration fell from 117 ms to 10-13 ms).
        threadpool_limits(limits=1, user_api="blas")
        self.parts = parts or ESLocalParts(cfg)
        self.table = NoiseTable(cfg.es.noise_seed, cfg.es.noise_table_size)
        self.n_chunks = chunk_count(cfg.es.pairs, cfg.es.batch_pairs)
        init_seed, run_seed = np.random.SeedSequence(cfg.seed).spawn(2)
        self.rng = np.random.default_rng(run_seed)
        n_members = cfg.es.meta_population if self.variant in (NS_ES, NSR_ES, NSRA_ES) else 1
        if cfg.es.policy == "me-es":
            init = normc_params(
                n_members,
                info.obs_dim,
                info.action_dim,
                self.hidden,
                np.random.default_rng(init_seed),
                cfg.es.init_scale,
            )
        else:
            generator = torch.Generator().manual_seed(int(init_seed.generate_state(1)[0]))
            init = init_actor_params(
                n_members, info.obs_dim, info.action_dim, self.hidden, generator
            )
        self.members = [m.copy() for m in init]
        # The run's observation statistics, which every policy it plays reads (the ME-ES code's
        # one RunningStat for the whole run); each archived policy keeps those it was
        # evaluated with.
        self.obs_stats = ObsStats(info.obs_dim) if cfg.es.obs_norm else None
        # The stored novelty of each NS member (es.selection_novelty = "stored").
        self.member_novelty = [START_NOVELTY] * n_members
        self.optimizers = [self._adam() for _ in self.members]
        self.member_outcomes: list[np.ndarray | None] = [None] * n_members
        self.nsra = NSRAWeight(
            cfg.es.nsra_initial_weight,
            cfg.es.nsra_delta,
            cfg.es.nsra_patience,
            cfg.es.nsra_increase_ratio,
        )
        self.grid = Grid(
            cfg.es.grid_bounds or info.grid_bounds or info.outcome_bounds, cfg.es.grid_bins
        )
        # ME-ES: the cell being followed, the generations left in its block, and the mode.
        self.cell: int | None = None
        self.block_left = 0
        # Explore-exploit flips the mode before each new cell, from True: its first block
        # exploits, as in the ME-ES code.
        self.explore = self.variant in (ME_ES_EXPLORE, ME_ES_EXPLORE_EXPLOIT)
        self.cell_launch_best: dict[int, float] = {}
        self.cell_order: list[int] = []
        # es.exploit_value = "best_train": each cell's value, and the outcome of the policy the
        # current generation moves from (whether it is still its cell's elite decides whether
        # that cell's value is this generation's).
        self.cell_value: dict[int, float] = {}
        self.previous_outcome: np.ndarray | None = None
        # The novelty archive: the mean outcome of every evaluated mean, with its numbers.
        self.history: dict[str, list] = {
            "outcome": [],
            "fitness": [],
            "return": [],
            "iteration": [],
            "params": [],
            "obs": [],  # the (mean, std) it read, or None
        }
        self.iteration = 0
        # Env steps: the perturbations', the mean's evaluations', and their sum.
        self.perturbation_steps = 0
        self.evaluation_steps = 0
        self.env_steps = 0
        self.gradient_steps = 0  # ES takes no gradient steps of a network (Table 2's columns)
        self.best_return = -np.inf
        self.best_score = -np.inf
        self.best_fitness = -np.inf
        # Any evaluated policy (a perturbation or a mean) ended an episode in the goal; and the
        # search distribution's mean itself did.
        self.goal_reached_at: int | None = None
        self.exploration_goal_reached_at: int | None = None
        self.mean_goal_reached_at: int | None = None
        self.score_reached_at: dict[str, int | None] = {
            score_mark_key(m): None for m in self._score_marks()
        }
        # The same events at the perturbations' count (None: not yet, or not known: a run
        # resumed from a checkpoint that did not count them apart).
        self.perturbation_steps_at: dict[str, int | None] = {
            k: None for k in (*EVENT_KEYS, *self.score_reached_at)
        }
        self.last_scores: np.ndarray | None = None
        self.restored = False
        # es.overlap_eval: the next iteration's (offsets, chunks' episodes, the policy they
        # perturb), played with this iteration's evaluation, and the generator's state before
        # their offsets were drawn (what a checkpoint keeps: a resumed run plays them again).
        # train_es sets max_env_steps, so that no evaluation that may end the run overlaps.
        self._prefetched: tuple | None = None
        self._rng_before_prefetch: dict | None = None
        self.max_env_steps: int | None = None

    # --- pieces ----------------------------------------------------------------------------

    def _adam(self) -> Adam:
        return Adam(self.dim, stepsize=self.es.lr)

    def _squared(self) -> bool:
        distance = self.es.novelty_distance
        if distance == "auto":
            return self.variant in ME_ES_VARIANTS
        return distance == "squared"

    def _archive(self) -> np.ndarray:
        if not self.history["outcome"]:
            return np.zeros((0, self.env_info.outcome_dim))
        return np.stack(self.history["outcome"])

    def _novelty(self, points: np.ndarray, archive: np.ndarray | None = None, **kw) -> np.ndarray:
        archive = self._archive() if archive is None else archive
        return novelty(points, archive, self.es.k, squared=self._squared(), **kw)

    def _obs(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The observation statistics the policies read now, ``(mean, std)``; None: raw."""
        return None if self.obs_stats is None else (self.obs_stats.mean, self.obs_stats.std)

    def budget_steps(self) -> int:
        """The env steps ``qdrl.max_env_steps`` counts (``es.budget_count``)."""
        return (
            self.perturbation_steps if self.es.budget_count == "perturbations" else self.env_steps
        )

    def _split_known(self) -> bool:
        """Whether every env step so far is counted as a perturbation's or an evaluation's (not
        so after a resume from a checkpoint of a qdray that did not count them apart)."""
        return self.env_steps == self.perturbation_steps + self.evaluation_steps

    def fitness(self, played: Played) -> np.ndarray:
        """Each episode's fitness: its return, or (``es.fitness = "final"``) its last reward,
        minus the final distance to the goal on the mazes."""
        if self.es.fitness == "final":
            return self.scores(played.final_outcomes)
        return played.returns

    # --- the iteration ---------------------------------------------------------------------

    def _overlappable(self) -> bool:
        """Whether the next iteration will move the policy just updated, with no draw of
        ``self.rng`` before its offsets, and will run at all: then the updated mean's evaluation
        can be played with the next iteration's perturbations (``es.overlap_eval``)."""
        if not self.es.overlap_eval or self.max_env_steps is None:
            return False
        if self.es.budget_count == "perturbations":
            if self.perturbation_steps >= self.max_env_steps:
                return False  # this generation ends the run: no next one to play
        else:
            horizon = self.cfg.env.max_episode_steps or self.env_info.max_episode_steps
            if self.env_steps + self.es.eval_episodes * horizon >= self.max_env_steps:
                return False  # the evaluation may end the run: play it alone
        if self.variant in ME_ES_VARIANTS:
            return self.block_left > 0
        return len(self.members) == 1

    def _evaluate_mean(
        self,
        theta: np.ndarray,
        overlap: bool = False,
        obs: tuple[np.ndarray, np.ndarray] | None = None,
        next_obs: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> tuple[Played, np.ndarray, float]:
        """Plays ``es.eval_episodes`` of ``theta``, reading the statistics ``obs``. With
        ``overlap``, they ride in the batch of the next iteration's first chunk, whose offsets
        are drawn now, in the order they would be drawn next iteration, and whose perturbations
        read ``next_obs`` (the statistics with this generation's observations); its
        perturbations' episodes wait in ``self._prefetched``."""
        episodes = self.es.eval_episodes
        if overlap:
            self._rng_before_prefetch = copy.deepcopy(self.rng.bit_generator.state)
            offsets = self.table.sample_offsets(self.rng, self.dim, self.es.pairs)
            centre = (theta, episodes, self.iteration, obs)
            chunks, played = self.parts.get(
                self.parts.perturbed(
                    theta, offsets, self.iteration + 1, self.n_chunks, centre, next_obs
                )
            )
            self._prefetched = (offsets, chunks, theta)
        elif obs is None:  # the call of a run without statistics, as it always was
            played = self.parts.get(self.parts.centre(theta, episodes, self.iteration))
        else:
            played = self.parts.get(self.parts.centre(theta, episodes, self.iteration, obs))
        self._count(played, mean=True)
        outcome = played.final_outcomes.mean(axis=0)
        return played, outcome, float(self.fitness(played).mean())

    def _record(self, theta, outcome, fitness, played: Played, obs=None) -> None:
        h = self.history
        h["outcome"].append(outcome)
        h["fitness"].append(fitness)
        h["return"].append(float(played.returns.mean()))
        h["iteration"].append(self.iteration)
        h["params"].append(np.asarray(theta, dtype=np.float32).copy())
        h["obs"].append(obs)

    def _count(self, played: Played, mean: bool = False) -> None:
        steps = int(played.lengths.sum())
        if mean:
            self.evaluation_steps += steps
        else:
            self.perturbation_steps += steps
        self.env_steps += steps
        at_perturbations = self.perturbation_steps if self._split_known() else None
        self.best_return = max(self.best_return, float(played.returns.max()))
        scores = self.scores(played.final_outcomes)
        if played.reached_goal.any():
            for key in EVENT_KEYS:
                if getattr(self, key) is None and (mean or key != "mean_goal_reached_at"):
                    setattr(self, key, self.env_steps)
                    self.perturbation_steps_at[key] = at_perturbations
        if scores is not None:
            self.last_scores = scores
            self.best_score = max(self.best_score, float(scores.max()))
            for mark in self._score_marks():
                key = score_mark_key(mark)
                if self.score_reached_at.get(key) is None and scores.max() >= mark:
                    self.score_reached_at[key] = self.env_steps
                    self.perturbation_steps_at[key] = at_perturbations

    def start(self) -> None:
        """Evaluates the initial members: their outcomes start the archive (and ME-ES's grid,
        where a cell's first value is its elite's fitness, as the ME-ES code's iteration -1
        has it). Their stored novelty is :data:`START_NOVELTY`."""
        obs = self._obs()
        for i, theta in enumerate(self.members):
            played, outcome, fit = self._evaluate_mean(theta, obs=obs)
            self.member_outcomes[i] = outcome
            self._record(theta, outcome, fit, played, obs)
            if self.variant in ME_ES_VARIANTS and self._insert(outcome, fit, theta, obs):
                self.cell_value[self.grid.cell(outcome)] = fit
            self.best_fitness = max(self.best_fitness, fit)

    def _insert(self, outcome, fit: float, theta, obs=None) -> bool:
        """Offers the evaluated mean to the grid; whether it became its cell's elite."""
        cell = self.grid.cell(outcome)
        extra = {} if obs is None else {"obs": obs}
        entered = self.grid.insert(outcome, fit, theta, iteration=self.iteration, **extra)
        if entered and cell not in self.cell_order:
            self.cell_order.append(cell)
        return entered

    def _cell_novelties(self, cells: list[int]) -> np.ndarray:
        """ME-ES explore's novelty of each cell (its elite's outcome's). ``stored``: as the ME-ES
        code keeps them (bc_archive.py, ``update_novelty``, run in ``add`` after the grid is
        updated and before the generation's outcome joins the archive): against the archive
        without the last evaluated outcome, an elite's own zero distance left out; before any
        generation, :data:`START_CELL_NOVELTY`. ``current``: against the whole archive, the
        elite's own outcome counted at distance 0."""
        outcomes = np.stack([self.grid.elites[c]["outcome"] for c in cells])
        if self.es.selection_novelty == "current":
            return self._novelty(outcomes)
        if self.iteration <= 1:  # no generation was evaluated yet
            return np.full(len(cells), START_CELL_NOVELTY)
        return self._novelty(outcomes, self._archive()[:-1], skip_own=True)

    def _pick(self) -> int:
        """The member (ES, NS-ES family) to move this iteration; ME-ES moves ``members[0]``,
        its current cell's policy, and picks a new cell when the block of
        ``es.cell_generations`` generations is over."""
        if self.variant in ME_ES_VARIANTS:
            if self.block_left == 0:
                if self.variant == ME_ES_EXPLORE_EXPLOIT:
                    self.explore = not self.explore
                cells = self.cell_order
                if self.explore:
                    p = explore_probabilities(self._cell_novelties(cells))
                    self.cell = cells[int(self.rng.choice(len(cells), p=p))]
                else:
                    if self.es.exploit_value == "best_train":
                        values = [self.cell_value[c] for c in cells]
                    else:
                        values = [
                            max(
                                self.grid.elites[c]["fitness"],
                                self.cell_launch_best.get(c, -np.inf),
                            )
                            for c in cells
                        ]
                    self.cell = cells[exploit_choice(self.rng, np.asarray(values))]
                self.members[0] = self.grid.elites[self.cell]["params"].copy()
                self.previous_outcome = self.grid.elites[self.cell]["outcome"].copy()
                self.optimizers[0] = self._adam()  # a fresh optimiser for each block
                self.block_left = self.es.cell_generations
            self.block_left -= 1
            return 0
        if len(self.members) == 1:
            return 0
        if self.es.selection_novelty == "stored":
            nov = np.asarray(self.member_novelty)
        else:
            nov = self._novelty(np.stack(self.member_outcomes))
        p = meta_population_probabilities(nov)
        return int(self.rng.choice(len(self.members), p=p))

    def _weights(self, pairs: dict[str, np.ndarray], fit: np.ndarray) -> np.ndarray:
        """The pairs' ``(n, 2)`` weights: centred ranks of fitness, novelty, or their mix."""
        uses_novelty = self.variant in (NS_ES, NSR_ES, NSRA_ES) or (
            self.variant in (ME_ES_EXPLORE, ME_ES_EXPLORE_EXPLOIT) and self.explore
        )
        if not uses_novelty:
            return centered_ranks(fit)
        n, two, d = pairs["outcomes"].shape
        nov = self._novelty(pairs["outcomes"].reshape(n * two, d)).reshape(n, two)
        if self.variant == NSR_ES:
            return (centered_ranks(fit) + centered_ranks(nov)) / 2.0
        if self.variant == NSRA_ES:
            w = self.nsra.w
            return w * centered_ranks(fit) + (1.0 - w) * centered_ranks(nov)
        return centered_ranks(nov)

    def _grid_generation(self, outcome, mean_fit: float, theta, best_train: float, obs) -> None:
        """ME-ES after a generation: the evaluated mean is offered to the grid, and the cells'
        exploit values follow (``es.exploit_value``). ``best_train``: the generation's best
        perturbation fitness.

        ``best_train``, as the ME-ES code's ``bc_archive.py`` keeps ``stats_best_train`` in
        ``add``: first, the cell of the policy this generation moved from (the block's elite,
        then each generation's mean) takes ``best_train`` if that policy is still its cell's
        elite (the same outcome); then the cell the new mean enters, if it enters one (a new
        cell, or a fitter elite), takes it too. A cell's first value at the start is its
        elite's fitness (:meth:`start`). ``launch_max``: every block's best perturbation
        fitness, kept per launching cell as a maximum, beside the elite's fitness
        (:meth:`_pick`)."""
        if self.es.exploit_value == "best_train":
            moved_from = self.grid.cell(self.previous_outcome)
            elite = self.grid.elites.get(moved_from)
            if elite is not None and np.array_equal(elite["outcome"], self.previous_outcome):
                self.cell_value[moved_from] = best_train
            if self._insert(outcome, mean_fit, theta, obs):
                self.cell_value[self.grid.cell(outcome)] = best_train
            self.previous_outcome = np.asarray(outcome, dtype=np.float64).copy()
        else:
            self.cell_launch_best[self.cell] = max(
                self.cell_launch_best.get(self.cell, -np.inf), best_train
            )
            self._insert(outcome, mean_fit, theta, obs)

    def step(self) -> dict[str, float]:
        """One iteration; returns its metrics."""
        times: dict[str, float] = {}
        self.iteration += 1
        i = self._pick()
        theta = self.members[i]
        obs = self._obs()  # this generation's statistics: its perturbations' and evaluation's
        t0 = time.perf_counter()
        if self._prefetched is not None:  # played with the last iteration's evaluation
            offsets, chunks, moved = self._prefetched
            if moved is not theta:
                raise RuntimeError("ES: prefetched perturbations of another policy")
            self._prefetched = self._rng_before_prefetch = None
        else:
            offsets = self.table.sample_offsets(self.rng, self.dim, self.es.pairs)
            chunks, _ = self.parts.get(
                self.parts.perturbed(theta, offsets, self.iteration, self.n_chunks, None, obs)
            )
        times["time/rollout_s"] = time.perf_counter() - t0
        for played in chunks:
            self._count(played)
        # The statistics the next generation reads: these with this generation's recorded
        # observations (the ME-ES code adds them at the end of next_generation).
        next_stats = None
        if self.obs_stats is not None:
            next_stats = self.obs_stats.copy()
            for played in chunks:
                recorded = played.observations()
                if recorded is not None:
                    next_stats.increment(*recorded)
        pairs = pairs_of(chunks, self.es.batch_pairs)
        flat = Played(
            pairs["returns"].ravel(),
            pairs["outcomes"].reshape(-1, pairs["outcomes"].shape[-1]),
            pairs["lengths"].ravel(),
            pairs["reached"].ravel(),
        )
        fit = self.fitness(flat).reshape(-1, 2)
        t0 = time.perf_counter()
        weights = self._weights(pairs, fit)
        g = es_gradient(weights, offsets, self.table, self.dim, divisor=self.es.gradient_divisor)
        theta = ascent_update(theta, g, self.optimizers[i], self.es.l2coeff)
        self.members[i] = theta
        times["time/update_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        overlap = self._overlappable()
        next_obs = None if next_stats is None else (next_stats.mean, next_stats.std)
        played, outcome, mean_fit = self._evaluate_mean(theta, overlap, obs, next_obs)
        # With the overlap this is the next iteration's rollout phase, the evaluation in it.
        times["time/eval_s"] = time.perf_counter() - t0
        self.member_outcomes[i] = outcome
        if self.es.selection_novelty == "stored" and len(self.members) > 1:
            # The ME-ES code's stored novelty of the member: its evaluation's episodes' mean
            # novelty, against the archive before its outcome joins it.
            self.member_novelty[i] = float(self._novelty(played.final_outcomes).mean())
        self._record(theta, outcome, mean_fit, played, obs)
        if self.variant in ME_ES_VARIANTS:
            self._grid_generation(outcome, mean_fit, theta, float(fit.max()), obs)
        if next_stats is not None:
            self.obs_stats = next_stats
        if self.variant == NSRA_ES:
            self.nsra.update(mean_fit)
        self.best_fitness = max(self.best_fitness, mean_fit)
        mean_scores = self.scores(played.final_outcomes)
        metrics = {
            "return/best": float(flat.returns.max()),
            "return/mean": float(flat.returns.mean()),
            "return/best_so_far": self.best_return,
            "es/mean_return": float(played.returns.mean()),
            "es/mean_fitness": mean_fit,
            "es/best_mean_fitness": self.best_fitness,
            "es/gradient_norm": float(np.linalg.norm(g)),
            "es/perturbed_steps": float(flat.lengths.sum()),
            "es/evaluation_steps": float(played.lengths.sum()),
            **self.step_counts(),
            "es/theta_norm": float(np.linalg.norm(theta)),
            "es/member": float(i),
            # 1: the evaluation was played with the next iteration's perturbations.
            "es/overlapped_eval": float(overlap),
            "goal/episodes_in_goal": float(flat.reached_goal.sum() + played.reached_goal.sum()),
            "archive/size": float(len(self.history["outcome"])),
            "archive/coverage": self.coverage(),
            **times,
        }
        if self.variant == NSRA_ES:
            metrics["es/nsra_weight"] = self.nsra.w
        if self.variant in ME_ES_VARIANTS:
            metrics["es/grid_cells"] = float(len(self.grid))
            metrics["es/explore"] = float(self.explore)
        if self.obs_stats is not None:
            metrics["es/obs_count"] = float(self.obs_stats.count)
        if mean_scores is not None:
            metrics["score/best"] = float(
                max(self.scores(flat.final_outcomes).max(), mean_scores.max())
            )
            metrics["score/mean_policy"] = float(mean_scores.mean())
            metrics["score/best_so_far"] = self.best_score
        return metrics

    def step_summary(self) -> dict[str, int | None]:
        """The run summary's step counts (qdray.experiment): ``perturbation_env_steps`` (the
        ME-ES code's count of sampled steps) and ``evaluation_env_steps``, whose sum is
        ``env_steps``; ``budget_env_steps``, the count ``qdrl.max_env_steps`` is of; and each
        event of the summary (the goal, a score mark) at the perturbations' count,
        ``<key>_in_perturbation_steps``. None where the count is not known (a run resumed from
        a checkpoint that did not count them apart) or the event did not happen."""
        known = self._split_known()
        return {
            "perturbation_env_steps": self.perturbation_steps if known else None,
            "evaluation_env_steps": self.evaluation_steps if known else None,
            "budget_env_steps": self.budget_steps(),
            **{f"{k}_in_perturbation_steps": v for k, v in self.perturbation_steps_at.items()},
        }

    def step_counts(self) -> dict[str, float]:
        """The run's env steps so far, the perturbations' and the evaluations' apart, as
        metrics (absent after a resume from a checkpoint that did not count them apart)."""
        if not self._split_known():
            return {}
        return {
            "es/perturbation_env_steps": float(self.perturbation_steps),
            "es/evaluation_env_steps": float(self.evaluation_steps),
        }

    def coverage(self) -> float:
        table = self.archive_table()
        outcomes = np.stack([table["outcome_0"], table["outcome_1"]], axis=1)
        # qdray.report's coverage (a method's body sees the module's names, not its class's)
        return coverage(outcomes, self.env_info.outcome_bounds)

    # --- what a run's record reads ---------------------------------------------------------

    def _is_me_es(self) -> bool:
        return self.variant in ME_ES_VARIANTS

    def archive_table(self) -> dict[str, np.ndarray]:
        """ME-ES: the grid's elites; the others: every evaluated mean (the novelty archive)."""
        if self._is_me_es():
            cells = sorted(self.grid.elites)
            elites = [self.grid.elites[c] for c in cells]
            outcomes = np.array([e["outcome"] for e in elites]).reshape(len(elites), -1)
            table = {
                "id": np.asarray(cells, dtype=np.int64),
                "fitness": np.array([e["fitness"] for e in elites]),
                "iteration": np.array([e["iteration"] for e in elites], dtype=np.int64),
            }
        else:
            outcomes = self._archive()
            table = {
                "id": np.arange(len(outcomes), dtype=np.int64),
                "fitness": np.asarray(self.history["fitness"]),
                "return": np.asarray(self.history["return"]),
                "iteration": np.asarray(self.history["iteration"], dtype=np.int64),
            }
        for j in range(outcomes.shape[1] if outcomes.size else self.env_info.outcome_dim):
            table[f"outcome_{j}"] = outcomes[:, j] if outcomes.size else np.zeros(0)
        return table

    def member_params(self, index: int) -> np.ndarray:
        """The parameters of row ``index`` of :meth:`archive_table`, as a policy of
        ``es.policy``'s network that reads raw observations: the statistics the member was
        evaluated with are folded into its first layer (:func:`qdray.mlp.fold_normalisation`),
        so that it plays as it was evaluated."""
        if self._is_me_es():
            elite = self.grid.elites[sorted(self.grid.elites)[index]]
            params, obs = elite["params"], elite.get("obs")
        else:
            params, obs = self.history["params"][index], self.history["obs"][index]
        if obs is None:
            return params
        info = self.env_info
        return fold_normalisation(params, *obs, info.obs_dim, info.action_dim, self.hidden)

    _COUNTERS = (
        "iteration",
        "env_steps",
        "perturbation_steps",
        "evaluation_steps",
        "perturbation_steps_at",
        "best_return",
        "best_score",
        "best_fitness",
        "goal_reached_at",
        "exploration_goal_reached_at",
        "mean_goal_reached_at",
        "score_reached_at",
        "cell",
        "block_left",
        "explore",
        "cell_launch_best",
        "cell_order",
        "cell_value",
        "previous_outcome",
        "member_novelty",
    )

    def state_dict(self) -> dict:
        return {
            "counters": {k: getattr(self, k) for k in self._COUNTERS},
            # Prefetched perturbations are not kept: a resumed run draws their offsets again.
            "rng": self._rng_before_prefetch or self.rng.bit_generator.state,
            "members": [m.copy() for m in self.members],
            "member_outcomes": list(self.member_outcomes),
            "optimizers": [o.state_dict() for o in self.optimizers],
            "nsra": self.nsra.state_dict(),
            "grid": self.grid.state_dict(),
            "history": {k: list(v) for k, v in self.history.items()},
            "obs_stats": None if self.obs_stats is None else self.obs_stats.state_dict(),
        }

    def load_state_dict(self, state: dict) -> None:
        """A checkpoint's state. One of a qdray that did not count the perturbations' and the
        evaluations' steps apart (nor kept observation statistics, stored novelties or cell
        values: its config runs without them, qdray.config.load_config_text) goes on with
        ``perturbation_steps`` and ``evaluation_steps`` counting from the resume and
        ``env_steps`` their sum with the steps before."""
        for k, v in state["counters"].items():
            setattr(self, k, v)
        self.rng.bit_generator.state = state["rng"]
        self._prefetched = self._rng_before_prefetch = None
        self.members = [np.asarray(m).copy() for m in state["members"]]
        self.member_outcomes = list(state["member_outcomes"])
        self.optimizers = [self._adam() for _ in self.members]
        for o, s in zip(self.optimizers, state["optimizers"], strict=True):
            o.load_state_dict(s)
        self.nsra.load_state_dict(state["nsra"])
        self.grid.load_state_dict(state["grid"])
        self.history = {k: list(v) for k, v in state["history"].items()}
        self.history.setdefault("obs", [None] * len(self.history["outcome"]))
        if state.get("obs_stats") is not None and self.obs_stats is not None:
            self.obs_stats.load_state_dict(state["obs_stats"])
        self.restored = True


def train_es(
    algo: ESRun,
    max_env_steps: int,
    on_iteration: Callable[[IterationReport], bool | None] = lambda report: None,
) -> ESRun:
    """Evaluates the initial members, then iterates until ``max_env_steps`` env steps of the
    budget's count (``es.budget_count``: the perturbations', or all) have been played, or until
    ``on_iteration`` returns True (the same contract as :func:`qdray.loop.train`). Each report's
    ``env_steps`` is every env step played, its ``budget_steps`` the budget's count."""
    algo.max_env_steps = max_env_steps
    if algo.env_steps == 0:
        t0 = time.perf_counter()
        algo.start()
        metrics = {
            "archive/size": float(len(algo.history["outcome"])),
            "archive/coverage": algo.coverage(),
            "return/best_so_far": algo.best_return,
            **algo.step_counts(),
            "time/iteration_s": time.perf_counter() - t0,
        }
        if algo.last_scores is not None:
            metrics["score/best_so_far"] = algo.best_score
        if on_iteration(IterationReport(0, algo.env_steps, 0, metrics, algo.budget_steps())):
            return algo
    while algo.budget_steps() < max_env_steps:
        t0 = time.perf_counter()
        metrics = algo.step()
        metrics["time/iteration_s"] = time.perf_counter() - t0
        metrics["time/overhead_s"] = max(
            0.0,
            metrics["time/iteration_s"]
            - metrics["time/rollout_s"]
            - metrics["time/update_s"]
            - metrics["time/eval_s"],
        )
        report = IterationReport(algo.iteration, algo.env_steps, 0, metrics, algo.budget_steps())
        if on_iteration(report):
            break
    return algo


class ESLocalParts:
    """The ES workers' work in this process: one evaluator plays every chunk."""

    n_evaluators = 1
    worker_restarts = 0

    def __init__(self, cfg: ExperimentConfig):
        self.evaluator = ESEvaluator(cfg)

    def perturbed(
        self, theta, offsets, iteration: int, n_chunks: int, centre=None, obs=None
    ) -> tuple[list[Played], Played | None]:
        chunks = list(range(n_chunks))
        return self.evaluator.perturbed(theta, offsets, iteration, chunks, centre, obs)

    def centre(self, theta, episodes: int, iteration: int, obs=None) -> Played:
        return self.evaluator.centre(theta, episodes, iteration, obs)

    def restarts(self) -> list[int]:
        return []

    def get(self, value):
        return value
