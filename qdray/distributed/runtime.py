"""The Ray actors and their placement."""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
from collections.abc import Iterator
from typing import Any

import numpy as np
import ray
import torch

from qdray.config import ConfigError, ExperimentConfig
from qdray.distributed.head import ray_address_file
from qdray.loop import ArchiveKeeper, Evaluator, Learner, RunSeeds, slice_bounds
from qdray.report import PartDied


def _node_id(self) -> str:
    """The id of the Ray node this actor runs on."""
    return ray.get_runtime_context().get_node_id()


class _ParameterServer(Learner):
    node_id = _node_id

    def __init__(self, cfg: ExperimentConfig, seeds: RunSeeds, threads: int):
        from qdray.config import usable_cores

        torch.set_num_threads(min(threads, usable_cores()))
        super().__init__(cfg, seeds)


class _PolicyWorker(Evaluator):
    def __init__(self, cfg: ExperimentConfig, num_envs: int, seed: np.random.SeedSequence):
        # Rollouts run one tiny forward per env step: one thread is fastest, and leaves the
        # other cores to the other actors.
        torch.set_num_threads(1)
        super().__init__(cfg, num_envs, seed)

    def evaluate_from(self, params, start: int, stop: int, state: dict | None, random_actions=None):
        """``evaluate`` from the random state ``state`` (the one this worker ended its previous
        phase with; None in the first phase, which starts from the worker's seed). Returns the
        episodes, the state after them, and where this incarnation of the worker runs. A worker
        that died and was restarted gets the same arguments again, so it plays the same
        episodes."""
        if state is not None:
            self.load_state_dict(state)
        transitions, scored, stats = self.evaluate(params, start, stop, random_actions)
        return transitions, scored, stats, self.state_dict(), self.where()

    node_id = _node_id

    def where(self) -> tuple[str, int]:
        """The node and process of this incarnation of the worker."""
        return ray.get_runtime_context().get_node_id(), os.getpid()


class _ArchiveActor(ArchiveKeeper):
    node_id = _node_id


ParameterServer = ray.remote(_ParameterServer)
PolicyWorker = ray.remote(_PolicyWorker)
ArchiveActor = ray.remote(_ArchiveActor)


def _head_on_this_machine() -> str | None:
    """The address of the head that ``ray start`` last started on this machine, if Ray recorded
    one: the file Ray itself reads when ``ray.init()`` is given no address, and the one that
    ``qdray ray-stop`` forgets (:func:`qdray.distributed.head.ray_address_file`)."""
    try:
        return ray_address_file().read_text().strip() or None
    except OSError:
        return None


def cluster_address(address: str | None = None) -> tuple[str | None, str]:
    """The Ray cluster a run joins, by Ray's own rule, and where that came from: ``address``
    (``"local"``: none, an embedded Ray), else ``RAY_ADDRESS``, else a head started with ``ray
    start`` on this machine; None: start an embedded Ray. Another process's embedded Ray is never
    joined."""
    if address == "local":
        return None, "--address local"
    if address:
        return address, "--address"
    if os.environ.get("RAY_ADDRESS"):
        return os.environ["RAY_ADDRESS"], "RAY_ADDRESS"
    return _head_on_this_machine(), "the head ray start started on this machine"


@contextlib.contextmanager
def _sigterm_handler_kept() -> Iterator[None]:
    """Puts back the SIGTERM handler that Python code set before ``ray.init``, which sets its
    own: Ray's raises SystemExit, and its C++ failure handler, chained before it, prints a stack
    and aborts the process 3 s later, in the middle of a graceful end. Python's signal.signal
    installs its own C handler again, so the caller's (qdray's: the run ends as KILLED, status
    143) is the one that runs, and nothing aborts. A handler not set from Python (SIG_DFL, one
    set in C) and a thread other than the main one are left as Ray makes them."""
    in_main = threading.current_thread() is threading.main_thread()
    before = signal.getsignal(signal.SIGTERM) if in_main else None
    try:
        yield
    finally:
        if callable(before):
            signal.signal(signal.SIGTERM, before)


def init_ray(address: str | None = None, num_cpus: int | None = None) -> bool:
    """Joins the cluster that :func:`cluster_address` names, else starts an embedded local Ray
    (``num_cpus``, default all). Inside a Ray job (``ray job submit``) the job's cluster is
    joined. Joining one says so in one line on standard error. Returns whether this call
    connected (so the caller knows to disconnect)."""
    if ray.is_initialized():
        return False
    target, source = cluster_address(address)
    if target is None:
        with _sigterm_handler_kept():
            ray.init(
                address="local", num_cpus=num_cpus, include_dashboard=False, log_to_driver=True
            )
        return True
    try:
        with _sigterm_handler_kept():
            ray.init(address=target)
    except ConnectionError as err:
        raise ConfigError(
            f"no Ray cluster answers at {target} ({source}): start it, or run on an "
            f"embedded Ray with --address local ({str(err).splitlines()[0] if str(err) else ''})"
        ) from None
    res = ray.cluster_resources()
    gpus = f", {res['GPU']:g} GPUs" if res.get("GPU") else ""
    try:
        where = ray.get_runtime_context().gcs_address
    except Exception:  # a Ray Client connection (ray://) has no GCS address of its own
        where = target
    print(
        f"qdray: joined the Ray cluster at {where} ({source}; {len(ray.nodes())} nodes, "
        f"{res.get('CPU', 0):g} CPUs{gpus}); --address local runs on an embedded Ray instead",
        file=sys.stderr,
        flush=True,
    )
    return True


def plan_resources(
    total_cpus: float, n_workers: int, learner_cpus: float = 1.0
) -> dict[str, float]:
    """CPUs to ask for per actor, so that all of them fit in ``total_cpus`` at once.

    The parameter server does most of the work on POINT-MAZE and gets ``learner_cpus`` where the
    cluster has that and one more, else half the cluster; the archive is light; the workers
    share the rest. Asking for whole CPUs everywhere deadlocks a 2-CPU Ray (the last actor never
    starts).
    """
    ps = learner_cpus if total_cpus >= learner_cpus + 1 else total_cpus / 2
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


def actor_requests(cfg: ExperimentConfig, cluster: dict[str, float]) -> list[dict[str, float]]:
    """What each of a run's actors asks Ray for, in the order :class:`RayParts` creates them:
    the parameter server (its CPUs, and its GPU where :func:`parameter_server_gpus` gives it
    one), the archive, then one per policy worker; ``cluster`` is ``ray.cluster_resources()``.
    A sweep's member on Ray gets one placement bundle per actor, each exactly this
    (``qdray.sweep``)."""
    rt = cfg.runtime
    cpus = plan_resources(rt.cpus or cluster.get("CPU", 1.0), rt.workers, rt.learner_cpus)
    gpus = parameter_server_gpus(rt.device, cluster.get("GPU", 0.0))
    learner = {"CPU": cpus["parameter_server"], **({"GPU": gpus} if gpus else {})}
    return [
        learner,
        {"CPU": cpus["archive"]},
        *({"CPU": cpus["worker"]} for _ in range(rt.workers)),
    ]


def _same_bundle(a: dict[str, float], b: dict[str, float]) -> bool:
    """Whether two resource bundles are the same, to Ray's precision (1e-4 of a unit)."""
    return all(abs(a.get(k, 0.0) - b.get(k, 0.0)) < 1e-4 for k in {*a, *b})


def actor_placements(requests: list[dict[str, float]]) -> list[dict[str, Any]]:
    """Ray options that place each actor of ``requests`` (:func:`actor_requests`' order).

    In a placement group whose last bundles are exactly ``requests`` (a sweep's member, which
    has the trial's own bundle first), each actor goes into its own bundle, so that the group's
    strategy decides which node each one runs on, and no actor takes another's room. In
    another placement group, Ray puts each in any bundle with room. Outside one, the workers
    are spread over the nodes (SPREAD), so that a run larger than a node spans several, and a
    smaller one still uses every node's cores.
    """
    from ray.util import get_current_placement_group
    from ray.util.scheduling_strategies import PlacementGroupSchedulingStrategy

    group = get_current_placement_group()
    if group is None:
        return [{}, {}, *({"scheduling_strategy": "SPREAD"} for _ in requests[2:])]
    bundles = group.bundle_specs
    first = len(bundles) - len(requests)
    if first < 0 or not all(map(_same_bundle, bundles[first:], requests)):
        return [{} for _ in requests]
    return [
        {"scheduling_strategy": PlacementGroupSchedulingStrategy(group, first + i)}
        for i in range(len(requests))
    ]


class RayParts:
    """The parts of the loop as Ray actors (:class:`qdray.loop.Parts`); its methods return object
    refs.

    Args:
        cfg: the experiment config (``runtime.workers`` workers).
        seeds: the run's seeds; worker 0 gets the run's own rollout seed, so a one-worker Ray run
            computes exactly what the in-process run computes.
    """

    def __init__(self, cfg: ExperimentConfig, seeds: RunSeeds):
        rt = cfg.runtime
        n_workers = rt.workers
        bounds = slice_bounds(cfg.qdrl.n_actors, n_workers)
        cluster = ray.cluster_resources()
        requests = actor_requests(cfg, cluster)
        placements = actor_placements(requests)
        learner, archive, worker = requests[:3]
        cpus = {
            "parameter_server": learner["CPU"],
            "archive": archive["CPU"],
            "worker": worker["CPU"],
        }
        gpus = learner.get("GPU", 0.0)
        # The update phase leaves the workers' cores idle: the learner takes the run's CPUs
        # (capped again at its own node's cores where it starts).
        threads = rt.learner_threads(rt.cpus or cluster.get("CPU", 1.0))
        # Ray places each actor on a node with room for it: the parameter server where a GPU
        # is, when it asks for one; the workers over the nodes, or in a sweep member's
        # placement group each in its own bundle (actor_placements).
        self.learner = ParameterServer.options(
            num_cpus=cpus["parameter_server"], num_gpus=gpus, **placements[0]
        ).remote(cfg, seeds, threads)
        self.archive = ArchiveActor.options(num_cpus=cpus["archive"], **placements[1]).remote(
            cfg, seeds
        )
        # A worker that dies is restarted (at most runtime.max_worker_restarts times) and Ray
        # runs its unfinished task again on it, with the same arguments: the same actors and
        # the random state the worker started the phase with (see evaluate_from).
        self.evaluators = [
            PolicyWorker.options(
                num_cpus=cpus["worker"],
                max_restarts=rt.max_worker_restarts,
                max_task_retries=-1,
                **placement,
            ).remote(cfg, int(b - a), seed)
            for a, b, seed, placement in zip(
                bounds[:-1], bounds[1:], seeds.rollout(n_workers), placements[2:], strict=True
            )
        ]
        self.n_evaluators = n_workers
        self.max_worker_restarts = rt.max_worker_restarts
        self.resources = {**cpus, "parameter_server_gpus": gpus, "learner_threads": threads}
        # Per worker: its random state after its last phase (a ref, or a loaded state) and
        # where it last ran; where it runs now, as refs not yet looked at.
        self._states: list[Any] = [None] * n_workers
        self._where: list[tuple[str, int] | None] = [None] * n_workers
        self._where_pending: list[Any] = [w.where.remote() for w in self.evaluators]
        self.worker_restarts = 0
        self._names = {self.learner._actor_id.hex(): "the parameter server"}
        self._names[self.archive._actor_id.hex()] = "the archive actor"
        self._worker_ids = {w._actor_id.hex(): i for i, w in enumerate(self.evaluators)}

    # The Parts interface (qdray.loop.Parts): each method runs in its actor and returns refs.

    def select(self, n: int) -> tuple[ray.ObjectRef, ray.ObjectRef]:
        return self.archive.select.options(num_returns=2).remote(n)

    def archive_outcomes(self) -> ray.ObjectRef:
        return self.archive.outcomes.remote()

    def update(self, params, roles, n_steps, outcomes) -> tuple[ray.ObjectRef, ray.ObjectRef]:
        return self.learner.update.options(num_returns=2).remote(params, roles, n_steps, outcomes)

    def evaluate(
        self, worker, params, start, stop, random_actions=None
    ) -> tuple[ray.ObjectRef, ...]:
        call = self.evaluators[worker].evaluate_from.options(num_returns=5)
        transitions, scored, stats, state, where = call.remote(
            params, start, stop, self._states[worker], random_actions
        )
        self._states[worker] = state
        self._where_pending[worker] = where
        return transitions, scored, stats

    def restarts(self) -> list[int]:
        """The workers found restarted since the last call (each one counted in
        ``worker_restarts``): a worker's phase ran in another process than its previous one."""
        restarted = []
        for i, ref in enumerate(self._where_pending):
            if ref is None:
                continue
            where = self.get(ref)
            if self._where[i] is not None and where != self._where[i]:
                restarted.append(i)
            self._where[i], self._where_pending[i] = where, None
        self.worker_restarts += len(restarted)
        return restarted

    def placement(self) -> dict[str, list[str]]:
        """The node id of each actor: ``{"parameter_server": [...], "archive": [...],
        "workers": [...]}``."""
        return {
            "parameter_server": [ray.get(self.learner.node_id.remote())],
            "archive": [ray.get(self.archive.node_id.remote())],
            "workers": self.get([w.node_id.remote() for w in self.evaluators]),
        }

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
            # The state each worker ended its last phase with, as the driver holds it (a worker
            # restarted since would report its seed's state).
            "evaluators": [
                w.state_dict.remote() if s is None else s
                for w, s in zip(self.evaluators, self._states, strict=True)
            ],
        }

    def load_state_dict(self, state: dict[str, Any]) -> list[ray.ObjectRef]:
        self._states = list(state["evaluators"])
        return [
            self.learner.load_state_dict.remote(state["learner"]),
            self.archive.load_state_dict.remote(state["archive"]),
            *(
                w.load_state_dict.remote(s)
                for w, s in zip(self.evaluators, state["evaluators"], strict=True)
            ),
        ]

    def get(self, value):
        try:
            if isinstance(value, ray.ObjectRef):
                return ray.get(value)
            if isinstance(value, list) and any(isinstance(v, ray.ObjectRef) for v in value):
                at = [i for i, v in enumerate(value) if isinstance(v, ray.ObjectRef)]
                out = list(value)
                for i, fetched in zip(at, ray.get([value[i] for i in at]), strict=True):
                    out[i] = fetched
                return out
        except ray.exceptions.RayActorError as err:
            raise PartDied(self._death(err)) from err
        return value

    def _death(self, err: ray.exceptions.RayActorError) -> str:
        """One line: which actor died, and for a worker, how many restarts it had."""
        actor = getattr(err, "actor_id", None) or ""
        if actor in self._worker_ids:
            return (
                f"policy worker {self._worker_ids[actor]} died and has no restart left "
                f"(runtime.max_worker_restarts = {self.max_worker_restarts})"
            )
        return f"{self._names.get(actor, 'a Ray actor of the run')} died"

    def shutdown(self) -> None:
        for handle in [self.learner, self.archive, *self.evaluators]:
            ray.kill(handle)
