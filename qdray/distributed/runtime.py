"""The Ray actors and their placement."""

from __future__ import annotations

import os
from typing import Any

import numpy as np
import ray
import torch

from qdray.config import ConfigError, ExperimentConfig
from qdray.loop import ArchiveKeeper, Evaluator, Learner, RunSeeds, slice_bounds


class _ParameterServer(Learner):
    def __init__(self, cfg: ExperimentConfig, seeds: RunSeeds):
        torch.set_num_threads(cfg.runtime.torch_threads)
        super().__init__(cfg, seeds)


class _PolicyWorker(Evaluator):
    def __init__(self, cfg: ExperimentConfig, num_envs: int, seed: np.random.SeedSequence):
        # Rollouts run one tiny forward per env step: one thread is fastest, and leaves the
        # other cores to the other actors.
        torch.set_num_threads(1)
        super().__init__(cfg, num_envs, seed)

    def pid(self) -> int:
        return os.getpid()


ParameterServer = ray.remote(_ParameterServer)
PolicyWorker = ray.remote(_PolicyWorker)
ArchiveActor = ray.remote(ArchiveKeeper)


def init_ray(address: str | None = None, num_cpus: int | None = None) -> bool:
    """Joins the cluster at ``address`` (or ``RAY_ADDRESS``), else starts an embedded local Ray.
    Inside a Ray job (``ray job submit``) the job's cluster is joined. Returns whether this call
    connected (so the caller knows to disconnect)."""
    if ray.is_initialized():
        return False
    kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": True}
    if address or os.environ.get("RAY_ADDRESS"):
        ray.init(address=address or os.environ["RAY_ADDRESS"])
    else:
        ray.init(num_cpus=num_cpus, **kwargs)
    return True


def plan_resources(total_cpus: float, n_workers: int) -> dict[str, float]:
    """CPUs to ask for per actor, so that all of them fit in ``total_cpus`` at once.

    The parameter server does most of the work on POINT-MAZE and gets one CPU where the cluster
    has two or more; the archive is light; the workers share the rest. Asking for whole CPUs
    everywhere deadlocks a 2-CPU Ray (the last actor never starts).
    """
    ps = 1.0 if total_cpus >= 2 else total_cpus / 2
    archive = min(0.25, (total_cpus - ps) / 4)
    worker = min(1.0, (total_cpus - ps - archive) / n_workers)
    if worker <= 0:
        raise ValueError(f"a cluster of {total_cpus} CPUs cannot host {n_workers} workers")
    return {"parameter_server": ps, "archive": archive, "worker": worker}


def parameter_server_gpus(device: str, cluster_gpus: float) -> float:
    """GPUs the parameter server asks for: one when ``runtime.device`` allows a GPU and the
    cluster has one (Ray then sets the actor's CUDA_VISIBLE_DEVICES), else none."""
    if device == "cpu":
        return 0.0
    if cluster_gpus >= 1:
        return 1.0
    if device != "auto":
        raise ConfigError(f"runtime.device = {device!r}, but the Ray cluster has no GPU")
    return 0.0


class RayParts:
    """The parts of the loop as Ray actors (:class:`qdray.loop.Parts`); its methods return object
    refs.

    Args:
        cfg: the experiment config (``runtime.workers`` workers).
        seeds: the run's seeds; worker 0 gets the run's own rollout seed, so a one-worker Ray run
            computes exactly what the in-process run computes.
    """

    def __init__(self, cfg: ExperimentConfig, seeds: RunSeeds):
        n_workers = cfg.runtime.workers
        bounds = slice_bounds(cfg.qdrl.n_actors, n_workers)
        cluster = ray.cluster_resources()
        cpus = plan_resources(cfg.runtime.cpus or cluster.get("CPU", 1.0), n_workers)
        gpus = parameter_server_gpus(cfg.runtime.device, cluster.get("GPU", 0.0))
        self.learner = ParameterServer.options(
            num_cpus=cpus["parameter_server"], num_gpus=gpus
        ).remote(cfg, seeds)
        self.archive = ArchiveActor.options(num_cpus=cpus["archive"]).remote(cfg, seeds)
        # A worker that dies is restarted and its unfinished rollouts run again on it.
        self.evaluators = [
            PolicyWorker.options(
                num_cpus=cpus["worker"], max_restarts=-1, max_task_retries=-1
            ).remote(cfg, int(b - a), seed)
            for a, b, seed in zip(bounds[:-1], bounds[1:], seeds.rollout(n_workers), strict=True)
        ]
        self.n_evaluators = n_workers
        self.resources = {**cpus, "parameter_server_gpus": gpus}

    # The Parts interface (qdray.loop.Parts): each method runs in its actor and returns refs.

    def select(self, n: int) -> tuple[ray.ObjectRef, ray.ObjectRef]:
        return self.archive.select.options(num_returns=2).remote(n)

    def archive_outcomes(self) -> ray.ObjectRef:
        return self.archive.outcomes.remote()

    def update(self, params, roles, n_steps, outcomes) -> tuple[ray.ObjectRef, ray.ObjectRef]:
        return self.learner.update.options(num_returns=2).remote(params, roles, n_steps, outcomes)

    def evaluate(self, worker, params, start, stop) -> tuple[ray.ObjectRef, ...]:
        return self.evaluators[worker].evaluate.options(num_returns=3).remote(params, start, stop)

    def add_transitions(self, transitions: list) -> ray.ObjectRef:
        return self.learner.add.remote(*transitions)

    def add_to_archive(self, params, iteration, scored: list) -> ray.ObjectRef:
        return self.archive.add.remote(params, iteration, *scored)

    def archive_stats(self) -> ray.ObjectRef:
        return self.archive.stats.remote()

    def archive_table(self) -> ray.ObjectRef:
        return self.archive.table.remote()

    def archive_snapshot(self) -> ray.ObjectRef:
        return self.archive.snapshot.remote()

    def member_params(self, index: int) -> ray.ObjectRef:
        return self.archive.member_params.remote(index)

    def state_dict(self) -> dict[str, Any]:
        return {
            "learner": self.learner.state_dict.remote(),
            "archive": self.archive.state_dict.remote(),
            "evaluators": [w.state_dict.remote() for w in self.evaluators],
        }

    def load_state_dict(self, state: dict[str, Any]) -> list[ray.ObjectRef]:
        return [
            self.learner.load_state_dict.remote(state["learner"]),
            self.archive.load_state_dict.remote(state["archive"]),
            *(
                w.load_state_dict.remote(s)
                for w, s in zip(self.evaluators, state["evaluators"], strict=True)
            ),
        ]

    def get(self, value):
        if isinstance(value, ray.ObjectRef):
            return ray.get(value)
        if isinstance(value, list) and value and isinstance(value[0], ray.ObjectRef):
            return ray.get(value)
        return value

    def shutdown(self) -> None:
        for handle in [self.learner, self.archive, *self.evaluators]:
            ray.kill(handle)
