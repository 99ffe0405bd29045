"""The ES workers as Ray actors: each holds the noise table (built from its seed) and its own
vectorised envs, and plays the chunks it is given; only the mean, the offsets and the episodes'
few numbers travel.

Chunks are dealt to the workers in contiguous slices. A chunk's result depends only on its
arguments (:mod:`qdray.es.evaluate`), so a worker that dies is restarted by Ray and its task run
again, with the same result, and one worker or two give the same run.
"""

from __future__ import annotations

import os

import numpy as np
import ray

from qdray.config import ExperimentConfig
from qdray.es.evaluate import ESEvaluator, Played, share_rows
from qdray.report import PartDied


def _first_to_create(path: str) -> bool:
    """Creates ``path`` if no process has yet: True for exactly one caller (``O_EXCL``), so two
    workers that take their tasks at the same moment cannot both see it missing."""
    try:
        os.close(os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY))
    except FileExistsError:
        return False
    return True


class _ESWorker(ESEvaluator):
    def perturbed_chunks(
        self, theta, offsets, iteration: int, chunks: list[int], centre=None, obs=None
    ):
        """The chunks' episodes, the centre's (``ESEvaluator.perturbed``), and this
        incarnation's process id (restarts are counted from it)."""
        hook = os.environ.get("QDRAY_TEST_KILL_ES_WORKER")
        if hook and chunks and _first_to_create(hook):
            # Tests: one worker dies once in the middle of a task (the marker file stops the
            # restarted worker, and the other workers, from dying too).
            os._exit(1)
        return (*self.perturbed(theta, offsets, iteration, chunks, centre, obs), os.getpid())

    def pid(self) -> int:
        return os.getpid()


ESWorker = ray.remote(_ESWorker)


class _CentreShares:
    """The workers' tasks of one evaluation of a mean, in the order of its episodes."""

    def __init__(self, refs: list) -> None:
        self.refs = refs


def worker_cpus(total_cpus: float, n_workers: int) -> float:
    """CPUs each worker asks for, so that all fit in ``total_cpus`` with room left for the
    driver's share of an iteration (the gradient)."""
    return min(1.0, total_cpus / n_workers)


class ESRayParts:
    """``runtime.workers`` ES workers on the Ray cluster, spread over its nodes."""

    def __init__(self, cfg: ExperimentConfig):
        rt = cfg.runtime
        cpus = worker_cpus(rt.cpus or ray.cluster_resources().get("CPU", 1.0), rt.workers)
        self.workers = [
            ESWorker.options(
                num_cpus=cpus,
                max_restarts=rt.max_worker_restarts,
                max_task_retries=-1,
                scheduling_strategy="SPREAD",
            ).remote(cfg)
            for _ in range(rt.workers)
        ]
        self.n_evaluators = rt.workers
        self.max_worker_restarts = rt.max_worker_restarts
        self.worker_restarts = 0
        self._pids = ray.get([w.pid.remote() for w in self.workers])
        self._pending: list = []
        self._ids = {w._actor_id.hex(): i for i, w in enumerate(self.workers)}
        self._restarted: list[int] = []

    def perturbed(
        self, theta, offsets, iteration: int, n_chunks: int, centre=None, obs=None
    ) -> list:
        """Deals the chunks in contiguous slices; ``centre`` (a mean's evaluation) is shared
        among the workers too, each playing its share of the episodes in the batch of its first
        chunk, so that neither waits on the other's evaluation; ``obs``: the observation
        statistics the perturbations read."""
        theta_ref, offsets_ref = ray.put(np.asarray(theta)), ray.put(np.asarray(offsets))
        bounds = np.linspace(0, n_chunks, len(self.workers) + 1).astype(int)
        shares = self._centre_shares(centre)
        self._pending = [
            w.perturbed_chunks.remote(
                theta_ref, offsets_ref, iteration, list(range(a, b)), share, obs
            )
            for w, a, b, share in zip(self.workers, bounds[:-1], bounds[1:], shares, strict=True)
        ]
        return self._pending

    def _centre_shares(self, centre) -> list:
        """Each worker's share of the mean's evaluation ``centre`` (None: none)."""
        if centre is None:
            return [None] * len(self.workers)
        theta, episodes, iteration, *more = centre
        obs = more[0] if more else None
        shares = share_rows(episodes, len(self.workers))
        return [(theta, episodes, iteration, obs, rows) for rows in shares] + [None] * (
            len(self.workers) - len(shares)
        )

    def centre(self, theta, episodes: int, iteration: int, obs=None) -> _CentreShares:
        """The mean's ``episodes``, each worker playing its share (:func:`share_rows`)."""
        theta_ref = ray.put(np.asarray(theta))
        shares = share_rows(episodes, len(self.workers))
        return _CentreShares(
            [
                w.centre.remote(theta_ref, episodes, iteration, obs, rows)
                for w, rows in zip(self.workers[: len(shares)], shares, strict=True)
            ]
        )

    def get(self, value):
        try:
            if isinstance(value, list) and value is self._pending:
                out: list[Played] = []
                centre_parts = []
                for i, (chunks, centre, pid) in enumerate(ray.get(value)):
                    if pid != self._pids[i]:
                        self._restarted.append(i)
                        self._pids[i] = pid
                    out.extend(chunks)
                    if centre is not None:
                        centre_parts.append(centre)
                self._pending = []
                return out, Played.concatenate(centre_parts) if centre_parts else None
            if isinstance(value, _CentreShares):
                return Played.concatenate(ray.get(value.refs))
            if isinstance(value, ray.ObjectRef):
                return ray.get(value)
        except ray.exceptions.RayActorError as err:
            raise PartDied(self._death(err)) from err
        return value

    def restarts(self) -> list[int]:
        """The workers found restarted since the last call (their task ran in a new process)."""
        found, self._restarted = self._restarted, []
        self.worker_restarts += len(found)
        return found

    def _death(self, err) -> str:
        actor = getattr(err, "actor_id", None) or ""
        if actor in self._ids:
            return (
                f"ES worker {self._ids[actor]} died and has no restart left "
                f"(runtime.max_worker_restarts = {self.max_worker_restarts})"
            )
        return "an ES worker of the run died"

    def shutdown(self) -> None:
        for w in self.workers:
            ray.kill(w)
