"""Episodes of perturbed policies, many stepped together: what an ES worker does.

An iteration's mirrored pairs are cut into fixed *chunks* of ``es.batch_pairs`` pairs. A chunk is
the unit of work: its ``2 x batch_pairs`` episodes (``theta + sigma eps`` then ``theta - sigma eps``
for each pair) step together, one batched policy inference and one vectorised env step a step,
and its start states come from a generator seeded by (run seed, iteration, chunk). So a chunk's
result depends on nothing but its arguments: the same on one worker or on two, and the same when a
killed worker plays it again.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from qdray.envs import ENVS, make_vec
from qdray.envs.starts import Starts
from qdray.es.core import NoiseTable
from qdray.td3 import BatchedActors, actor_param_dim

# Keys of the start-state generators, so that the perturbations' and the mean's episodes of an
# iteration never share starts.
_PERTURBED, _CENTRE = 0, 1


@dataclass
class Played:
    """Episodes' results, one row per episode."""

    returns: np.ndarray  # (n,) undiscounted
    final_outcomes: np.ndarray  # (n, outcome_dim)
    lengths: np.ndarray  # (n,) int
    reached_goal: np.ndarray  # (n,) bool

    @staticmethod
    def concatenate(parts: list[Played]) -> Played:
        return Played(
            *(np.concatenate([getattr(p, f) for p in parts]) for f in Played.__dataclass_fields__)
        )


def play(env, actors: BatchedActors, rng: Starts) -> Played:
    """One deterministic episode per policy (``env.num_envs == actors.n_actors``); only the
    returns, final outcomes, lengths and goal flags are kept. An episode that ended is stepped on
    but frozen, as in :func:`qdray.rollout.rollout`. ``rng``: the starts' generator, or
    ``(generator, count)`` segments of rows (:mod:`qdray.envs.starts`)."""
    n, horizon = env.num_envs, env.max_episode_steps
    obs = env.reset(rng)
    returns = np.zeros(n)
    lengths = np.zeros(n, np.int64)
    running = np.ones(n, bool)
    final = np.zeros((n, env.outcome_dim))
    reached = np.zeros(n, bool)
    t = 0
    while t < horizon and running.any():
        obs, reward, terminated, outcome = env.step(actors.act(obs))
        returns += np.where(running, reward, 0.0)
        final[running] = outcome[running]
        lengths += running
        reached |= running & terminated
        running &= ~terminated
        t += 1
    return Played(returns, final, lengths, reached)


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

    def _env(self, n: int):
        if n not in self._envs:
            self._envs[n] = make_vec(self.cfg.env.id, n, **self.info.make_kwargs(self.cfg.env))
        return self._envs[n]

    def _rng(self, key: tuple[int, ...]) -> np.random.Generator:
        return np.random.default_rng([self.cfg.seed, *key])

    def _play(self, segments: list[tuple[np.ndarray, tuple[int, ...]]]) -> list[Played]:
        """Plays the segments' policies (``(params, key)``: rows of parameters, the key of their
        starts' generator) as one batch; one :class:`Played` per segment."""
        params = np.concatenate([p for p, _ in segments])
        actors = BatchedActors(params, self.info.obs_dim, self.info.action_dim, self.hidden)
        starts = [(self._rng(key), len(p)) for p, key in segments]
        played = play(self._env(len(params)), actors, starts)
        bounds = np.cumsum([0] + [len(p) for p, _ in segments])
        return [
            Played(*(getattr(played, f)[a:b] for f in Played.__dataclass_fields__))
            for a, b in zip(bounds[:-1], bounds[1:], strict=True)
        ]

    def _centre_params(self, theta: np.ndarray, episodes: int) -> np.ndarray:
        return np.repeat(np.asarray(theta, dtype=np.float32)[None], episodes, axis=0)

    def perturbed(
        self,
        theta: np.ndarray,
        offsets: np.ndarray,
        iteration: int,
        chunks: list[int],
        centre: tuple[np.ndarray, int, int] | None = None,
    ) -> tuple[list[Played], Played | None]:
        """The episodes of ``chunks`` of the iteration's pairs (``offsets``: every pair's noise
        offset). Each chunk's rows are its pairs' ``+`` episodes then their ``-`` episodes.

        ``centre``, ``(theta, episodes, iteration)``, is a mean's evaluation (:meth:`centre`)
        played in the same batch as chunk 0, when ``chunks`` holds it: its episodes cost almost
        nothing there, since a step's cost hardly grows with the batch. Each episode keeps the
        starts and the result it has when played alone.

        Returns:
            The chunks' episodes, and the centre's (None when not played here).
        """
        sigma, size = self.cfg.es.sigma, self.cfg.es.batch_pairs
        theta = np.asarray(theta, dtype=np.float32)
        out, centre_played = [], None
        for c in chunks:
            eps = self.table.rows(offsets[c * size : (c + 1) * size], self.dim)
            segments = [
                (
                    np.concatenate([theta + sigma * eps, theta - sigma * eps]),
                    (iteration, _PERTURBED, c),
                )
            ]
            if centre is not None and c == 0:
                mean, episodes, mean_iteration = centre
                segments.append((self._centre_params(mean, episodes), (mean_iteration, _CENTRE)))
            played = self._play(segments)
            out.append(played[0])
            if len(played) > 1:
                centre_played = played[1]
        return out, centre_played

    def centre(self, theta: np.ndarray, episodes: int, iteration: int) -> Played:
        """``episodes`` episodes of ``theta`` itself, from starts of their own."""
        return self._play([(self._centre_params(theta, episodes), (iteration, _CENTRE))])[0]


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

    fields = {"returns": [], "outcomes": [], "lengths": [], "reached": []}
    for p in chunks:
        fields["returns"].append(pair(p.returns))
        fields["outcomes"].append(pair(p.final_outcomes))
        fields["lengths"].append(pair(p.lengths))
        fields["reached"].append(pair(p.reached_goal))
    return {k: np.concatenate(v) for k, v in fields.items()}
