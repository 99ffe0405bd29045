"""What an ANT-MAZE iteration costs on Ray, and what the paper's budget would cost on C cores.

``bench_workers`` times the evaluation phase (step 3) of a 20-actor ANT-MAZE generation with 1
and with 2 policy workers on the same Ray. ``bench_iteration`` runs a few whole iterations of
ANT-MAZE QD-TD3 on Ray (or in process, rollouts on one core: a machine without Ray) and splits
each one into update, rollouts, archive and the rest (transfers and the driver), the split that
``project_budget`` scales up to the paper's 6e8 env steps; ``bench_worker_rollout`` times one
policy worker's slice of a generation on one core, the rollout speed the projection spreads over
a machine's workers. ``bench_projection`` checks the projection on this machine against a
measured Ray iteration. Ray is imported only where it is used.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from typing import Any

from qdray.config import QD_TD3
from qdray.paper import PAPER_TABLE2

#: The paper's budget of a QD-TD3 run on ANT-MAZE: Table 2's sampled steps.
PAPER_ENV_STEPS = int(next(row[4] for row in PAPER_TABLE2 if row[1] == QD_TD3))
ANT_CONFIG = "experiments/ant_maze/qd-td3.toml"
#: What Ray adds to an ANT-MAZE iteration, for a projection from iterations that ran in process
#: (a GPU machine without Ray): the "transfers and the driver" of a two-worker Ray iteration
#: (the weights out, 60,000 transitions back as object refs, the driver's calls), the larger of
#: the two batch modes' on this project's 2-core machine (docs/benchmarks.md: 0.063 and 0.046 s,
#: 0.034 and 0.031 s in an earlier session). Each worker adds one task and one reply, so it
#: stays near this on 15 workers. ``qdray bench projection`` measures it again
#: (``ray.overhead_s``); ``--ray-overhead-s`` puts another figure in.
RAY_OVERHEAD_S = 0.063
#: How far the projection of ``bench_projection`` may be from the measured Ray iteration.
PROJECTION_TOLERANCE = 0.25


def _bench_config(overrides: list[str], config: str = ANT_CONFIG):
    """``config`` (relative to the repository) without tracking or checkpoints."""
    from pathlib import Path

    from qdray.config import load_config

    path = Path(__file__).resolve().parents[2] / config
    return load_config(path, ["tracking.enabled=false", "checkpoint.every=0", *overrides])


def bench_workers(
    n_actors: int = 20, horizon: int = 3000, repeats: int = 2, seed: int = 0
) -> dict[str, Any]:
    """The evaluation phase of one ANT-MAZE generation with 1 and with 2 policy workers.

    Both runs use the same Ray (embedded, or the one this process joined), the same generation
    and the same episodes' length; each is timed from the driver's first call to the stats in
    hand, best of ``repeats`` (the least disturbed by other processes).

    Returns:
        ``one_worker_s``, ``two_workers_s``, ``speedup`` (their quotient), ``env_steps`` of the
        phase, the settings, and every repeat's time.
    """
    import ray

    from qdray.distributed import RayParts, init_ray
    from qdray.loop import QDRL, EpisodeStats, RunSeeds

    connected = init_ray()
    cluster_cpus = ray.cluster_resources().get("CPU", 0.0)
    try:
        times: dict[int, list[float]] = {}
        steps = 0
        for workers in (1, 2):
            cfg = _bench_config(
                [
                    f"seed={seed}",
                    f"qdrl.n_actors={n_actors}",
                    f"env.max_episode_steps={horizon}",
                    f"runtime.workers={workers}",
                ]
            )
            parts = RayParts(cfg, RunSeeds(cfg.seed))
            try:
                algo = QDRL(cfg, parts)
                ray.get(parts.state_dict()["evaluators"])  # all started
                times[workers] = []
                for _ in range(repeats):
                    started = time.perf_counter()
                    _, _, stats = algo.evaluate(algo.generation)
                    steps = EpisodeStats.concatenate(ray.get(stats)).env_steps
                    times[workers].append(time.perf_counter() - started)
            finally:
                parts.shutdown()
    finally:
        if connected:
            ray.shutdown()
    one, two = min(times[1]), min(times[2])
    return {
        "n_actors": n_actors,
        "horizon": horizon,
        "env_steps": steps,
        "cluster_cpus": cluster_cpus,
        "one_worker_s": one,
        "two_workers_s": two,
        "speedup": one / two,
        "one_worker_all_s": times[1],
        "two_workers_all_s": times[2],
    }


def ray_importable() -> bool:
    """Whether this Python has Ray (a GPU machine's own Python may not)."""
    try:
        import ray  # noqa: F401
    except ImportError:
        return False
    return True


def bench_iteration(
    workers: int = 2,
    iterations: int = 2,
    n_actors: int = 20,
    seed: int = 0,
    overrides: Sequence[str] = (),
    slices: Sequence[int] = (),
) -> dict[str, Any]:
    """A few iterations of ANT-MAZE QD-TD3 (Table 3's settings, full episodes), each split into
    the phases the run itself reports (``time/*``).

    Where they run follows ``runtime.backend``: on Ray (the default) with ``workers`` policy
    workers; in this process (``runtime.backend=local`` among ``overrides``, or where Ray cannot
    be imported, which a line on stderr says) with one evaluator, whose rollouts run on one core
    (torch on ``runtime.torch_threads`` threads, 1 by default, as a run in process has it), the
    per-core speed that :func:`project_budget` spreads over a machine's cores.

    Returns:
        The mean over the iterations after the first one (whose update has no batches yet) of
        ``update_s``, ``rollout_s``, ``archive_s``, ``overhead_s`` (transfers and the driver) and
        ``iteration_s`` (the learner's compile time, paid once at its first update, left out of
        both and given as ``compile_s``); with ``env_steps_per_iteration``,
        ``gradient_steps_per_iteration`` and what they give per unit:
        ``update_ms_per_gradient_step`` and ``rollout_core_s_per_env_step`` (the rollout time
        times the evaluators: the CPU time an env step costs); ``backend`` and ``workers`` say
        where they ran, ``learner_backend`` and ``learner_fallback_reason`` what ran the
        learner's step (:meth:`qdray.loop.Learner.step_backend`). ``overrides`` are
        ``key=value`` config overrides (e.g. ``td3.batch_mode=shared``, or
        ``env.max_episode_steps=20`` for a toy run), applied after
        the benchmark's own. With ``slices``, ``worker_rollouts`` holds
        :func:`bench_worker_rollout` of each slice size, timed after the iterations, when nothing
        else runs: the per-core speed that :func:`project_budget` spreads over the workers of
        a machine whose split gives its busiest worker that many actors.
    """
    import sys

    import torch

    from qdray.loop import QDRL, RunSeeds, train

    cfg = _bench_config(
        [f"seed={seed}", f"qdrl.n_actors={n_actors}", f"runtime.workers={workers}", *overrides]
    )
    if cfg.runtime.backend == "ray" and not ray_importable():
        print("bench iteration: Ray is not importable here: in process instead", file=sys.stderr)
        cfg.runtime.backend = "local"
    # The iterations are counted, not the steps: the budget only has to outlast them.
    cfg.qdrl.max_env_steps = 10**15
    reports: list = []

    def on_report(report) -> bool:
        reports.append(report)
        return len(reports) > iterations  # iteration 0 only evaluates the initial population

    if cfg.runtime.backend == "local":
        threads = torch.get_num_threads()
        torch.set_num_threads(cfg.runtime.learner_threads())
        try:
            algo = QDRL(cfg)
            evaluators = algo.parts.n_evaluators
            train(algo, cfg.qdrl.max_env_steps, on_report)
            step_backend = algo.parts.learner.step_backend()
        finally:
            torch.set_num_threads(threads)
    else:
        import ray

        from qdray.distributed import RayParts, init_ray

        connected = init_ray()
        try:
            parts = RayParts(cfg, RunSeeds(cfg.seed))
            evaluators = parts.n_evaluators
            try:
                train(QDRL(cfg, parts), cfg.qdrl.max_env_steps, on_report)
                step_backend = ray.get(parts.learner.step_backend.remote())
            finally:
                parts.shutdown()
        finally:
            if connected:
                ray.shutdown()
    worker_rollouts = [bench_worker_rollout(cfg, m, seed) for m in sorted(set(slices))]
    measured = reports[1:]
    # The learner's compile time (cumulative, paid at its first update) is no iteration's cost.
    compiled = [r.metrics.get("time/compile_s", 0.0) for r in reports]
    paid = [after - before for before, after in zip(compiled, compiled[1:], strict=False)]
    times = [
        {
            key: r.metrics[f"time/{key}"] - (paid[i] if key in ("update_s", "iteration_s") else 0)
            for key in ("update_s", "rollout_s", "archive_s", "overhead_s", "iteration_s")
        }
        for i, r in enumerate(measured)
    ]
    mean = {key: sum(t[key] for t in times) / len(times) for key in times[0]}
    steps_per_iteration = (reports[-1].env_steps - reports[0].env_steps) // len(measured)
    gradient_steps = (reports[-1].gradient_steps - reports[0].gradient_steps) / len(measured)
    return {
        "backend": cfg.runtime.backend,
        "workers": evaluators,
        "device": cfg.runtime.device,
        # what ran the learner's step ("compile", "cuda_graph", "cuda_graph(eager)", ...) and
        # why it fell back, if it did: the update's time is that step's
        "learner_backend": step_backend["backend"],
        "learner_fallback_reason": step_backend["fallback_reason"],
        "n_actors": n_actors,
        "iterations": len(measured),
        "env_steps_per_iteration": steps_per_iteration,
        "gradient_steps_per_iteration": gradient_steps,
        **{k: round(v, 3) for k, v in mean.items()},
        "compile_s": round(compiled[-1], 3),
        "env_steps_per_s": round(steps_per_iteration / mean["iteration_s"], 1),
        "gradient_steps_per_s": round(gradient_steps / mean["update_s"], 1),
        "update_ms_per_gradient_step": round(1e3 * mean["update_s"] / gradient_steps, 3),
        "rollout_core_s_per_env_step": mean["rollout_s"]
        * min(evaluators, n_actors)
        / steps_per_iteration,
        **({"worker_rollouts": worker_rollouts} if worker_rollouts else {}),
    }


def bench_worker_rollout(cfg, n_envs: int, seed: int = 0) -> dict[str, Any]:
    """One policy worker's phase on one core: ``n_envs`` fresh actors of ``cfg`` play their
    episodes in one :class:`qdray.loop.Evaluator` of ``n_envs`` environments (a worker's slice,
    its batched inference of ``n_envs`` actors a step included), torch on one thread as a
    ``PolicyWorker`` has it, exploration noise and the archive episode as ``cfg`` says.

    A slice of a few actors costs more per env step than a whole generation in one process (the
    inference of each env step is shared by fewer of them), so the projection times the slice
    it has. Fresh actors cost what trained ones do: ANT-MAZE's episodes never end early, and a
    forward pass costs the same whatever the weights.

    Returns:
        ``actors``, ``env_steps``, ``rollout_s`` (wall, as the worker reports it), ``cpu_s``
        (this process's CPU time over it) and ``core_s_per_env_step`` (wall per env step).
    """
    import numpy as np
    import torch

    from qdray.envs import ENVS
    from qdray.loop import Evaluator
    from qdray.td3 import init_actor_params

    info = ENVS[cfg.env.id]
    gen = torch.Generator().manual_seed(seed)
    hidden = tuple(cfg.td3.actor_hidden)
    params = init_actor_params(n_envs, info.obs_dim, info.action_dim, hidden, gen)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        evaluator = Evaluator(cfg, n_envs, np.random.SeedSequence(seed))
        cpu = time.process_time()
        _, _, stats = evaluator.evaluate(params)
        cpu = time.process_time() - cpu
    finally:
        torch.set_num_threads(threads)
    return {
        "actors": n_envs,
        "env_steps": int(stats.env_steps),
        "rollout_s": round(stats.rollout_s, 3),
        "cpu_s": round(cpu, 3),
        "core_s_per_env_step": stats.rollout_s / stats.env_steps,
    }


def largest_slice(n_actors: int, workers: int) -> int:
    """The most actors one of ``workers`` policy workers plays in a generation of ``n_actors``,
    by the runtime's own split (:func:`qdray.loop.slice_bounds`). The rollout phase lasts as
    long as that worker's slice: 20 actors over 15 workers give five workers two actors each,
    so the phase is two episodes long, not 20 / 15."""
    import numpy as np

    from qdray.loop import slice_bounds

    return int(np.diff(slice_bounds(n_actors, workers)).max())


def projection_workers(n_actors: int, cores: int) -> int:
    """The policy workers of a machine of ``cores`` cores: one a core but the one left to the
    parameter server, the archive and the driver, and no more than the actors."""
    return max(1, min(cores - 1, n_actors))


def project_iteration(
    iteration: dict[str, Any],
    workers: int,
    gpu_ms_per_gradient_step: float | None = None,
    ray_overhead_s: float | None = None,
) -> dict[str, Any]:
    """One iteration's phases on ``workers`` policy workers, from the measured costs of an
    iteration (``bench_iteration``'s output).

    The model: the phases run one after the other (Algorithm 2).

    - Rollouts: the busiest worker's slice, ``m = largest_slice(N, workers)`` actors, plays
      ``env_steps_per_iteration / N`` env steps an actor at the per-core speed of a worker of
      ``m`` actors on one thread (``worker_rollouts``' row of ``m`` actors; where the iteration
      has none, the speed of its whole generation in one process, ``rollout_core_s_per_env_step``,
      which ``rollout_speed`` then names).
    - The update on the learner as measured (``update_ms_per_gradient_step``), or on the GPU at
      ``gpu_ms_per_gradient_step``, times the iteration's gradient steps.
    - The archive as measured.
    - Ray's overhead: the iteration's own ``overhead_s`` where it ran on Ray, else
      ``ray_overhead_s`` (default :data:`RAY_OVERHEAD_S`, measured on Ray) in place of the
      in-process driver's (``overhead_in_process_s``), which a Ray run also pays inside it.
    """
    n = iteration["n_actors"]
    env_per_it = iteration["env_steps_per_iteration"]
    busiest = largest_slice(n, workers)
    rows = {r["actors"]: r for r in iteration.get("worker_rollouts") or ()}
    if busiest in rows:
        core_s = rows[busiest]["core_s_per_env_step"]
        speed = f"one worker of {busiest} actors on one thread"
    else:
        core_s = iteration["rollout_core_s_per_env_step"]
        speed = f"the whole generation ({n} actors) in one process: no worker of {busiest} timed"
    rollout_s = busiest * env_per_it / n * core_s
    update_ms = (
        gpu_ms_per_gradient_step
        if gpu_ms_per_gradient_step is not None
        else iteration["update_ms_per_gradient_step"]
    )
    update_s = update_ms * iteration["gradient_steps_per_iteration"] / 1e3
    if iteration.get("backend") == "ray":
        overhead_s, overhead = iteration["overhead_s"], "this iteration's own, on Ray"
    else:
        overhead_s = RAY_OVERHEAD_S if ray_overhead_s is None else ray_overhead_s
        overhead = "measured on Ray apart: the iterations ran in process"
    iteration_s = rollout_s + update_s + iteration["archive_s"] + overhead_s
    return {
        "workers": workers,
        "busiest_worker_actors": busiest,
        "rollout_speed": speed,
        "rollout_core_s_per_env_step": core_s,
        "overhead": overhead,
        "iteration_s": round(iteration_s, 3),
        "rollout_s": round(rollout_s, 3),
        "update_s": round(update_s, 3),
        "archive_s": iteration["archive_s"],
        "overhead_s": overhead_s,
        "overhead_in_process_s": None
        if iteration.get("backend") == "ray"
        else iteration["overhead_s"],
    }


def project_budget(
    iteration: dict[str, Any],
    cores: int,
    gpu_ms_per_gradient_step: float | None = None,
    env_steps: int = PAPER_ENV_STEPS,
    ray_overhead_s: float | None = None,
) -> dict[str, Any]:
    """What ``env_steps`` would take on a machine of ``cores`` cores (and optionally a GPU for the
    learner), from the measured costs of an iteration (``bench_iteration``'s output): the
    iteration of :func:`project_iteration` on :func:`projection_workers` workers, as many times
    as ``env_steps`` takes iterations."""
    workers = projection_workers(iteration["n_actors"], cores)
    it = project_iteration(iteration, workers, gpu_ms_per_gradient_step, ray_overhead_s)
    n_iterations = math.ceil(env_steps / iteration["env_steps_per_iteration"])
    total_s = n_iterations * it["iteration_s"]
    return {
        "cores": cores,
        "gpu_ms_per_gradient_step": gpu_ms_per_gradient_step,
        "iterations": n_iterations,
        **it,
        "total_hours": round(total_s / 3600, 1),
        "total_days": round(total_s / 86400, 2),
    }


def bench_projection(
    workers: int = 2,
    iterations: int = 1,
    n_actors: int = 20,
    seed: int = 0,
    overrides: Sequence[str] = (),
    ray_overhead_s: float | None = None,
    tolerance: float = PROJECTION_TOLERANCE,
) -> dict[str, Any]:
    """The projection checked on this machine: the iterations measured in process, as a GPU
    machine without Ray measures them (``runtime.backend=local``, plus the busiest worker's
    slice on one core), projected onto ``workers`` policy workers by :func:`project_iteration`,
    against the same iterations measured on this machine's Ray with ``workers`` workers.

    Returns:
        ``projected`` and ``measured``: each phase and the iteration, s (the means over the
        iterations after the first); ``ratio`` (measured over projected iteration time) and
        ``phase_ratios`` (each phase's); ``within_tolerance``: whether the iteration and the
        rollout phase, the part the model spreads over workers, are both within
        ``tolerance`` of the measured ones; the two benchmarks' outputs as ``in_process`` and
        ``ray``. Timings: run it on a machine that nothing else loads.
    """
    busiest = largest_slice(n_actors, workers)
    common = dict(iterations=iterations, n_actors=n_actors, seed=seed)
    local = bench_iteration(
        workers=1, overrides=[*overrides, "runtime.backend=local"], slices=[busiest], **common
    )
    on_ray = bench_iteration(
        workers=workers, overrides=[*overrides, "runtime.backend=ray"], **common
    )
    projected = project_iteration(local, workers, ray_overhead_s=ray_overhead_s)
    phases = ("rollout_s", "update_s", "archive_s", "overhead_s", "iteration_s")
    measured = {key: on_ray[key] for key in phases}
    ratios = {
        key: round(measured[key] / projected[key], 3) if projected[key] else None for key in phases
    }
    within = all(
        ratios[key] is not None and abs(ratios[key] - 1) <= tolerance
        for key in ("iteration_s", "rollout_s")
    )
    return {
        "workers": workers,
        "n_actors": n_actors,
        "iterations": iterations,
        "projected": {key: projected[key] for key in phases},
        "measured": measured,
        "ratio": ratios["iteration_s"],
        "phase_ratios": ratios,
        "tolerance": tolerance,
        "within_tolerance": within,
        "projection": projected,
        "in_process": local,
        "ray": on_ray,
    }


def bench_nodes(
    config: str = "experiments/ant_maze/quick.toml",
    max_env_steps: int = 36_000,
    workers: int = 2,
    cpus_per_node: int = 3,
    seed: int = 0,
) -> dict[str, Any]:
    """The same run on one Ray node and on two (``ray.cluster_utils.Cluster``: raylets on this
    machine, as ``ray start`` starts them), timed from the actors' creation to the last report.

    The one node has ``2 × cpus_per_node`` CPUs, the two nodes ``cpus_per_node`` each (logical
    CPUs: on one machine both layouts share its cores), so each layout holds the same actors,
    and the policy workers spread over the two nodes. Weights and transitions then cross from
    one node's object store to the other's, which is the cost measured.

    Returns:
        ``one_node_s``, ``two_nodes_s``, ``ratio`` (two over one), ``identical`` (the same
        metrics, time aside), and the nodes each layout's workers ran on.
    """
    import ray
    from ray.cluster_utils import Cluster

    from qdray.distributed import RayParts
    from qdray.loop import QDRL, RunSeeds, train

    steps = [f"seed={seed}", f"qdrl.max_env_steps={max_env_steps}", f"runtime.workers={workers}"]
    cfg = _bench_config(steps, config)
    if ray.is_initialized():
        raise RuntimeError("bench nodes starts its own clusters: run it outside any Ray")
    out: dict[str, Any] = {"config": config, "max_env_steps": max_env_steps, "workers": workers}
    metrics = {}
    for name, layout in (("one_node", [2 * cpus_per_node]), ("two_nodes", [cpus_per_node] * 2)):
        cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": layout[0]})
        for cpus in layout[1:]:
            cluster.add_node(num_cpus=cpus)
        cluster.wait_for_nodes()
        ray.init(address=cluster.address, log_to_driver=False)
        try:
            reports: list = []
            start = time.perf_counter()
            parts = RayParts(cfg, RunSeeds(cfg.seed))
            train(QDRL(cfg, parts), cfg.qdrl.max_env_steps, reports.append)
            out[f"{name}_s"] = round(time.perf_counter() - start, 3)
            out[f"{name}_worker_nodes"] = len(set(parts.placement()["workers"]))
            parts.shutdown()
        finally:
            ray.shutdown()
            cluster.shutdown()
        metrics[name] = [
            {k: v for k, v in r.metrics.items() if not k.startswith("time/")} for r in reports
        ]
    out["ratio"] = round(out["two_nodes_s"] / out["one_node_s"], 3)
    out["identical"] = metrics["one_node"] == metrics["two_nodes"]
    return out
