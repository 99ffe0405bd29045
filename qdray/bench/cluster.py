"""What an ANT-MAZE iteration costs on Ray, and what the paper's budget would cost on C cores.

``bench_workers`` times the evaluation phase (step 3) of a 20-actor ANT-MAZE generation with 1
and with 2 policy workers on the same Ray. ``bench_iteration`` runs a few whole iterations of
ANT-MAZE QD-TD3 on Ray (or in process, rollouts on one core: a machine without Ray) and splits
each one into update, rollouts, archive and the rest (transfers and the driver), the split that
``project_budget`` scales up to the paper's 6e8 env steps. Ray is imported only where it is used.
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
        where they ran. ``overrides`` are ``key=value`` config overrides (e.g.
        ``td3.batch_mode=shared``, or ``env.max_episode_steps=20`` for a toy run), applied after
        the benchmark's own.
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
            finally:
                parts.shutdown()
        finally:
            if connected:
                ray.shutdown()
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
    }


def project_budget(
    iteration: dict[str, Any],
    cores: int,
    gpu_ms_per_gradient_step: float | None = None,
    env_steps: int = PAPER_ENV_STEPS,
) -> dict[str, Any]:
    """What ``env_steps`` would take on a machine of ``cores`` cores (and optionally a GPU for the
    learner), from the measured costs of an iteration (``bench_iteration``'s output).

    The model: the phases run one after the other (Algorithm 2); rollouts spread over
    ``min(cores - 1, N)`` workers (one core is left to the parameter server, the archive and the
    driver), each running at the measured per-core speed; the update runs on one CPU thread at
    the measured speed, or on the GPU at ``gpu_ms_per_gradient_step``; archive and overhead as
    measured.
    """
    n = iteration["n_actors"]
    workers = max(1, min(cores - 1, n))
    env_per_it = iteration["env_steps_per_iteration"]
    rollout_s = iteration["rollout_core_s_per_env_step"] * env_per_it / workers
    update_ms = (
        gpu_ms_per_gradient_step
        if gpu_ms_per_gradient_step is not None
        else iteration["update_ms_per_gradient_step"]
    )
    update_s = update_ms * iteration["gradient_steps_per_iteration"] / 1e3
    iteration_s = rollout_s + update_s + iteration["archive_s"] + iteration["overhead_s"]
    n_iterations = math.ceil(env_steps / env_per_it)
    total_s = n_iterations * iteration_s
    return {
        "cores": cores,
        "gpu_ms_per_gradient_step": gpu_ms_per_gradient_step,
        "workers": workers,
        "iterations": n_iterations,
        "iteration_s": round(iteration_s, 3),
        "rollout_s": round(rollout_s, 3),
        "update_s": round(update_s, 3),
        "total_hours": round(total_s / 3600, 1),
        "total_days": round(total_s / 86400, 2),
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
