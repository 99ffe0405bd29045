"""Episodes of perturbed policies, many stepped together: what an ES worker does.

An iteration's mirrored pairs are cut into fixed *chunks* of ``es.batch_pairs`` pairs. A chunk is
the unit of work: its ``2 x batch_pairs`` episodes (``theta + sigma eps`` then ``theta - sigma eps``
for each pair) step together, one batched policy inference and one vectorised env step a step,
and its start states come from a generator seeded by (run seed, iteration, chunk). So a chunk's
result depends on nothing but its arguments: the same on one worker or on two, and the same when a
killed worker plays it again.

The policy is ``es.policy``'s: the ME-ES code's network (:mod:`qdray.mlp`) or QD-TD3's actor. A
perturbation's episode is a training rollout as the ME-ES code plays one
(``es_modular/interaction/model.py``, ``simulate`` with ``train_mode``): Gaussian noise of std
``es.action_noise`` on every action, and, with ``es.obs_norm``, a chance ``es.obs_stats_prob``
that the episode's raw observations (its first and every one after a step, as that code records
them) are summed for the run's statistics. The noise and those draws come from a generator of
the chunk's own, so the chunk's result still depends on its arguments alone. The mean's
evaluation plays without noise and records nothing. Normalised observations are folded into
the first layer (:func:`qdray.mlp.fold_normalisation`): each batch's rows may carry statistics
of their own (a mean's evaluation played with the next generation's perturbations uses the
statistics before that generation's observations were added, the perturbations those after).
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np
import torch

from qdray.envs import ENVS, make_vec
from qdray.envs.starts import Starts
from qdray.es.core import NoiseTable
from qdray.mlp import TanhPolicies, fold_normalisation
from qdray.td3 import BatchedActors, actor_param_dim

# Keys of the start-state generators, so that the perturbations' and the mean's episodes of an
# iteration never share starts; _TRAINING keys a chunk's action noise and observation draws.
_PERTURBED, _CENTRE, _TRAINING = 0, 1, 2


@dataclass
class Played:
    """Episodes' results, one row per episode. The observation sums are those of the episodes
    that recorded their observations for the statistics (zero elsewhere); None where no
    episode of the batch could (the mean's evaluation, ``es.obs_norm`` off)."""

    returns: np.ndarray  # (n,) undiscounted
    final_outcomes: np.ndarray  # (n, outcome_dim)
    lengths: np.ndarray  # (n,) int
    reached_goal: np.ndarray  # (n,) bool
    obs_sum: np.ndarray | None = None  # (n, obs_dim)
    obs_sumsq: np.ndarray | None = None  # (n, obs_dim)
    obs_count: np.ndarray | None = None  # (n,) int

    def rows(self, a: int, b: int) -> Played:
        return Played(
            *(None if (v := getattr(self, f.name)) is None else v[a:b] for f in fields(Played))
        )

    @staticmethod
    def concatenate(parts: list[Played]) -> Played:
        def joined(name: str) -> np.ndarray | None:
            values = [getattr(p, name) for p in parts]
            return None if any(v is None for v in values) else np.concatenate(values)

        return Played(*(joined(f.name) for f in fields(Played)))

    def observations(self) -> tuple[np.ndarray, np.ndarray, int] | None:
        """The recorded observations' sum, sum of squares and count, over the rows."""
        if self.obs_sum is None:
            return None
        return self.obs_sum.sum(axis=0), self.obs_sumsq.sum(axis=0), int(self.obs_count.sum())


@dataclass
class Segment:
    """Rows of one batch: their parameters (as they read normalised observations, when
    ``obs`` is given), the key of their starts' generator, the observation statistics they
    read (``(mean, std)``, None: raw observations) and, for a chunk's perturbations, the key of
    the generator of their action noise and observation draws (None: an evaluation)."""

    params: np.ndarray
    key: tuple[int, ...]
    obs: tuple[np.ndarray, np.ndarray] | None = None
    training: tuple[int, ...] | None = None
    #: a share of the mean's evaluation: ``(first, total)``, the rows' place among the
    #: generator's ``total`` starts (None: the rows are the whole)
    share: tuple[int, int] | None = None


def play(env, actors, rng: Starts, noise=None, record: np.ndarray | None = None) -> Played:
    """One episode per policy (``env.num_envs == actors.n_actors``); only the returns, final
    outcomes, lengths and goal flags are kept. An episode that ended is stepped on but frozen,
    as in :func:`qdray.rollout.rollout`. ``rng``: the starts' generator, or ``(generator,
    count)`` segments of rows (:mod:`qdray.envs.starts`).

    ``noise``: None (deterministic episodes), or a function of no argument giving the next
    step's ``(n, action_dim)`` noise to add to the actions (the env clips them to its box).
    ``record``: ``(n,)`` which episodes sum their raw observations (the first, then every one
    a step returns while the episode runs), their squares and their count; None: none do."""
    n, horizon = env.num_envs, env.max_episode_steps
    obs = env.reset(rng)
    returns = np.zeros(n)
    lengths = np.zeros(n, np.int64)
    running = np.ones(n, bool)
    final = np.zeros((n, env.outcome_dim))
    reached = np.zeros(n, bool)
    sums = None
    if record is not None:
        obs_sum, obs_sumsq = np.zeros((n, obs.shape[1])), np.zeros((n, obs.shape[1]))
        obs_count = np.zeros(n, np.int64)
        sums = (obs_sum, obs_sumsq, obs_count)
        if record.any():
            seen = np.where(record[:, None], obs, 0.0)
            obs_sum += seen
            obs_sumsq += seen * seen
            obs_count += record
    recording = sums is not None and bool(record.any())
    # While every episode runs (most steps: an episode ends early only at the goal), a step's
    # bookkeeping needs no mask; the values are those the masked updates give.
    everyone = True
    t = 0
    while t < horizon and (everyone or running.any()):
        actions = actors.act(obs)
        if noise is not None:
            actions = actions + noise()
        obs, reward, terminated, outcome = env.step(actions)
        if everyone:
            returns += reward
            final[:] = outcome
            lengths += 1
        else:
            returns += np.where(running, reward, 0.0)
            final[running] = outcome[running]
            lengths += running
        if recording:
            counted = record & running
            seen = np.where(counted[:, None], obs, 0.0)
            obs_sum += seen
            obs_sumsq += seen * seen
            obs_count += counted
        if terminated.any():
            reached |= running & terminated
            running &= ~terminated
            everyone = False
        t += 1
    return Played(returns, final, lengths, reached, *(sums or (None, None, None)))


class ESEvaluator:
    """Plays chunks of an iteration's perturbations, and episodes of the mean itself.

    Args:
        cfg: the experiment config (env, ``td3.actor_hidden`` for the policy, ``es.*``).
    """

    def __init__(self, cfg):
        torch.set_num_threads(1)
        self.cfg = cfg
        info = ENVS[cfg.env.id]
        self.info = info
        self.hidden = tuple(cfg.td3.actor_hidden)
        self.dim = actor_param_dim(info.obs_dim, info.action_dim, self.hidden)
        self.table = NoiseTable(cfg.es.noise_seed, cfg.es.noise_table_size)
        self._envs: dict[int, object] = {}
        self._policies = TanhPolicies if cfg.es.policy == "me-es" else BatchedActors

    def _env(self, n: int):
        if n not in self._envs:
            self._envs[n] = make_vec(self.cfg.env.id, n, **self.info.make_kwargs(self.cfg.env))
        return self._envs[n]

    def _rng(self, key: tuple[int, ...]) -> np.random.Generator:
        return np.random.default_rng([self.cfg.seed, *key])

    def _play(self, segments: list[Segment]) -> list[Played]:
        """Plays the segments' policies as one batch; one :class:`Played` per segment."""
        info, es = self.info, self.cfg.es
        rows = [
            s.params
            if s.obs is None
            else fold_normalisation(s.params, *s.obs, info.obs_dim, info.action_dim, self.hidden)
            for s in segments
        ]
        actors = self._policies(np.concatenate(rows), info.obs_dim, info.action_dim, self.hidden)
        env = self._env(sum(len(r) for r in rows))
        starts = [(self._rng(s.key), len(s.params), *(s.share or ())) for s in segments]
        # A training segment's generator draws its episodes' recording first, then every
        # step's action noise: the same draws whatever else shares the batch.
        training = [None if s.training is None else self._rng(s.training) for s in segments]
        record = None
        if es.obs_norm and any(g is not None for g in training):
            record = np.concatenate(
                [
                    np.zeros(len(s.params), bool)
                    if g is None
                    else g.random(len(s.params)) < es.obs_stats_prob
                    for s, g in zip(segments, training, strict=True)
                ]
            )
        noise = None
        if es.action_noise > 0 and any(g is not None for g in training):
            # Every step's noise drawn at once, the horizon's rows of each training segment's
            # generator: the values a draw a step gives, in the same order (a generator fills
            # an array in C order), for one call of numpy a batch instead of one a step.
            horizon = env.max_episode_steps
            drawn = np.concatenate(
                [
                    np.zeros((horizon, len(s.params), info.action_dim))
                    if g is None
                    else es.action_noise
                    * g.standard_normal((horizon, len(s.params), info.action_dim))
                    for s, g in zip(segments, training, strict=True)
                ],
                axis=1,
            )
            steps = iter(drawn)

            def noise() -> np.ndarray:
                return next(steps)

        played = play(env, actors, starts, noise, record)
        bounds = np.cumsum([0] + [len(s.params) for s in segments])
        return [played.rows(a, b) for a, b in zip(bounds[:-1], bounds[1:], strict=True)]

    def _centre_params(self, theta: np.ndarray, episodes: int) -> np.ndarray:
        return np.repeat(np.asarray(theta, dtype=np.float32)[None], episodes, axis=0)

    def perturbed(
        self,
        theta: np.ndarray,
        offsets: np.ndarray,
        iteration: int,
        chunks: list[int],
        centre: tuple | None = None,
        obs: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> tuple[list[Played], Played | None]:
        """The episodes of ``chunks`` of the iteration's pairs (``offsets``: every pair's noise
        offset). Each chunk's rows are its pairs' ``+`` episodes then their ``-`` episodes,
        training rollouts (the module's docstring) that read the observation statistics
        ``obs``, ``(mean, std)`` (None: raw observations).

        ``centre``, ``(theta, episodes, iteration)``, ``(theta, episodes, iteration, obs)`` or
        ``(theta, episodes, iteration, obs, (a, b))`` (episodes ``a`` to ``b`` of the
        ``episodes``: a worker's share), is a mean's evaluation (:meth:`centre`) played in the
        same batch as the first of ``chunks`` (alone when ``chunks`` is empty): its episodes
        cost little there, since a step's cost grows slowly with the batch. Each episode keeps
        the starts and the result it has when played alone.

        Returns:
            The chunks' episodes, and the centre's (None when not played here).
        """
        sigma, size = self.cfg.es.sigma, self.cfg.es.batch_pairs
        theta = np.asarray(theta, dtype=np.float32)
        out, centre_played = [], None
        mean_segment = None if centre is None else self._centre_segment(*centre)
        if mean_segment is not None and not chunks:
            return out, self._play([mean_segment])[0]
        for c in chunks:
            eps = self.table.rows(offsets[c * size : (c + 1) * size], self.dim)
            segments = [
                Segment(
                    np.concatenate([theta + sigma * eps, theta - sigma * eps]),
                    (iteration, _PERTURBED, c),
                    obs,
                    (iteration, _TRAINING, c),
                )
            ]
            if mean_segment is not None and c == chunks[0]:
                segments.append(mean_segment)
            played = self._play(segments)
            out.append(played[0])
            if len(played) > 1:
                centre_played = played[1]
        return out, centre_played

    def _centre_segment(
        self,
        theta: np.ndarray,
        episodes: int,
        iteration: int,
        obs: tuple[np.ndarray, np.ndarray] | None = None,
        rows: tuple[int, int] | None = None,
    ) -> Segment:
        a, b = (0, episodes) if rows is None else rows
        if not 0 <= a < b <= episodes:
            raise ValueError(f"rows {rows} of a mean's {episodes} episodes")
        share = None if rows is None else (a, episodes)
        return Segment(self._centre_params(theta, b - a), (iteration, _CENTRE), obs, share=share)

    def centre(
        self,
        theta: np.ndarray,
        episodes: int,
        iteration: int,
        obs: tuple[np.ndarray, np.ndarray] | None = None,
        rows: tuple[int, int] | None = None,
    ) -> Played:
        """``episodes`` deterministic episodes of ``theta`` itself (reading the observation
        statistics ``obs``), from starts of their own; with ``rows = (a, b)``, episodes ``a``
        to ``b`` of them alone, each as it plays among all."""
        return self._play([self._centre_segment(theta, episodes, iteration, obs, rows)])[0]


def share_rows(n: int, parts: int) -> list[tuple[int, int]]:
    """``n`` rows cut into at most ``parts`` contiguous, nearly equal, non-empty shares."""
    bounds = np.linspace(0, n, min(parts, n) + 1).astype(int)
    return [(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:], strict=True)]


def chunk_count(n_pairs: int, batch_pairs: int) -> int:
    if n_pairs % batch_pairs:
        raise ValueError(
            f"es.pairs ({n_pairs}) must be a multiple of es.batch_pairs ({batch_pairs})"
        )
    return n_pairs // batch_pairs


def pairs_of(chunks: list[Played], batch_pairs: int) -> dict[str, np.ndarray]:
    """The chunks' episodes as per-pair arrays: ``returns (n, 2)``, ``outcomes (n, 2, d)``,
    ``lengths (n, 2)``, ``reached (n, 2)``, column 0 the ``+`` episode."""

    def pair(x: np.ndarray) -> np.ndarray:
        return np.stack([x[:batch_pairs], x[batch_pairs:]], axis=1)

    columns = {"returns": [], "outcomes": [], "lengths": [], "reached": []}
    for p in chunks:
        columns["returns"].append(pair(p.returns))
        columns["outcomes"].append(pair(p.final_outcomes))
        columns["lengths"].append(pair(p.lengths))
        columns["reached"].append(pair(p.reached_goal))
    return {k: np.concatenate(v) for k, v in columns.items()}
