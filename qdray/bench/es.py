"""The ES family's speed: rollout throughput on POINT-MAZE and ANT-MAZE, and Ray's overhead.

``bench_es`` measures, in one run:

- ``point_maze``: env steps per second of an ES worker's chunks (``ESEvaluator.perturbed``) in
  this process on one core, for each ``batch_pairs`` (episodes stepped together), wall clock;
- ``ray``: whole ES iterations (``ESRun.step``: the perturbations, the gradient, the mean's
  evaluation) on POINT-MAZE, in this process (one core) and on an embedded Ray with two workers
  (two cores), the two interleaved repeat by repeat. ``ray_overhead`` is
  ``2 x ray seconds / process seconds``: 1.0 when the two workers split the work perfectly;
  ``ray_cpu_overhead`` is the CPU seconds of the Ray run (the driver and every process of the
  embedded cluster) over the process's: what Ray adds, whatever the machine's cores give;
  ``throughput_steps_per_s`` is the Ray run's env steps per second over the machine's two cores;
  ``rollout_steps_per_s_*`` the rollout phase's alone, where each evaluation is played alone
  (NS-ES: the perturbations' episodes, without the mean's evaluation and the driver's gradient).
  Each of ``ray_variants`` is compared: NS-ES plays each evaluation alone; ES and ME-ES overlap
  it with the next iteration's perturbations (``es.overlap_eval``);
- ``machine_two_cores``: the same chunks in one process alone and in two bare processes at once
  (no Ray): what the machine's two cores give, the ceiling of any two-worker speedup;
- ``ant_maze``: env steps per CPU second of an ES worker's ANT-MAZE chunk against raw MuJoCo
  stepping of the same model (:func:`qdray.bench.rollout._raw_seconds`), on one core.

Nothing here asserts a time; it returns numbers.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import torch

from qdray.config import load_config


def _cfg(env: str, variant: str, *extra: str):
    return load_config(
        f"experiments/{env}/{variant}.toml",  # run from the repository's root, as the others
        ["tracking.enabled=false", "checkpoint.every=0", "runtime.backend=local", *extra],
    )


def _point_maze_chunks(batch_pairs: int, chunks: int, repeats: int) -> float:
    from qdray.es.evaluate import ESEvaluator

    cfg = _cfg(
        "point_maze",
        "es",
        f"es.batch_pairs={batch_pairs}",
        f"es.pairs={batch_pairs}",
        "runtime.workers=1",
    )
    ev = ESEvaluator(cfg)
    theta = np.zeros(ev.dim, np.float32)
    rng = np.random.default_rng(0)
    best = 0.0
    for r in range(repeats):
        offsets = ev.table.sample_offsets(rng, ev.dim, batch_pairs * chunks)
        t0 = time.perf_counter()
        played, _ = ev.perturbed(theta, offsets, r, list(range(chunks)))
        seconds = time.perf_counter() - t0
        best = max(best, sum(int(p.lengths.sum()) for p in played) / seconds)
    return best


def _iterations_seconds(algo, iterations: int) -> tuple[float, int, tuple[float, float] | None]:
    """Wall seconds of ``iterations`` iterations, their env steps, and the rollout phase's
    seconds and env steps (the perturbations' episodes alone); None for the last when an
    evaluation overlapped the next rollouts (the phases are then not apart)."""
    steps0 = algo.env_steps
    rollout_s = rollout_steps = 0.0
    t0 = time.perf_counter()
    overlapped = False
    for _ in range(iterations):
        m = algo.step()
        rollout_s += m["time/rollout_s"]
        rollout_steps += m["es/perturbed_steps"]
        overlapped |= bool(m["es/overlapped_eval"])
    rollout = None if overlapped else (rollout_s, rollout_steps)
    return time.perf_counter() - t0, algo.env_steps - steps0, rollout


def _machine_scaling(batch_pairs: int, repeats: int) -> dict[str, float]:
    """The machine's own two-core scaling on the same work: an ES worker's chunks in one
    process alone, then in two processes at once (no Ray), env steps per wall second."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    chunks = max(1, 1000 // batch_pairs)
    with ProcessPoolExecutor(2, mp_context=multiprocessing.get_context("spawn")) as pool:
        pool.submit(_point_maze_chunks, batch_pairs, 1, 1).result()  # warm both up
        one = pool.submit(_point_maze_chunks, batch_pairs, chunks, repeats).result()
        both = [pool.submit(_point_maze_chunks, batch_pairs, chunks, repeats) for _ in range(2)]
        each = [f.result() for f in both]
    return {
        "one_process_steps_per_s": one,
        "two_processes_steps_per_s": sum(each),
        "speedup": sum(each) / one,
        # A synchronous iteration waits for the slower of its two workers: how far apart the
        # two cores ran at the same time.
        "two_processes_each_steps_per_s": each,
        "faster_over_slower": max(each) / min(each),
    }


def _cpu_seconds(children: bool) -> float:
    """User and system CPU seconds of this process, and with ``children`` of every process
    under it (an embedded Ray's raylet, GCS and workers)."""
    import psutil

    me = psutil.Process()
    procs = [me, *(me.children(recursive=True) if children else [])]
    total = 0.0
    for p in procs:
        try:
            t = p.cpu_times()
            total += t.user + t.system
        except psutil.NoSuchProcess:
            pass
    return total


def _ray_comparison(
    variant: str, ray_pairs: int | None, iterations: int, repeats: int
) -> dict[str, Any]:
    """One variant's iterations in this process and on the running Ray's two workers,
    interleaved repeat by repeat."""
    from qdray.es.algorithms import ESRun
    from qdray.es.distributed import ESRayParts

    sizes = [] if ray_pairs is None else [f"es.pairs={ray_pairs}"]
    if ray_pairs is not None:
        sizes.append(f"es.batch_pairs={ray_pairs // 2}")
    local_cfg = _cfg("point_maze", variant, *sizes)
    ray_cfg = _cfg("point_maze", variant, "runtime.backend=ray", "runtime.workers=2", *sizes)
    parts = ESRayParts(ray_cfg)
    here, there = ESRun(local_cfg), ESRun(ray_cfg, parts)
    for algo in (here, there):
        algo.max_env_steps = 10**15  # as under train_es: es.overlap_eval may overlap
        algo.start()
    # Per side (the process, then Ray, whose CPU counts the cluster's processes): wall
    # seconds, CPU seconds and rollout-phase steps per second of each repeat, and env steps.
    timed = {side: {"s": [], "cpu": [], "rollout": [], "steps": 0} for side in ("here", "ray")}
    try:
        for _ in range(repeats):
            for side, algo in (("here", here), ("ray", there)):
                t = timed[side]
                c0 = _cpu_seconds(children=side == "ray")
                s, t["steps"], rollout = _iterations_seconds(algo, iterations)
                t["cpu"].append(_cpu_seconds(children=side == "ray") - c0)
                t["s"].append(s)
                t["rollout"].append(rollout and rollout[1] / rollout[0])
    finally:
        parts.shutdown()
    local_s, ray_s = timed["here"]["s"], timed["ray"]["s"]
    local_cpu, ray_cpu = timed["here"]["cpu"], timed["ray"]["cpu"]
    local_rollout, ray_rollout = timed["here"]["rollout"], timed["ray"]["rollout"]
    local_steps, ray_steps = timed["here"]["steps"], timed["ray"]["steps"]
    result = {
        "iterations": iterations,
        "pairs": local_cfg.es.pairs,
        "env_steps": ray_steps,
        "process_s_all": local_s,
        "ray_two_workers_s_all": ray_s,
        "ray_overhead": 2 * min(ray_s) / min(local_s),
        "ray_overhead_all": [2 * r / p for r, p in zip(ray_s, local_s, strict=True)],
        "speedup": min(local_s) / min(ray_s),
        # CPU seconds: the process's own; on Ray, the driver's and every process of the
        # embedded cluster's (workers, raylet, GCS), so what Ray adds to the work.
        "process_cpu_s_all": local_cpu,
        "ray_cpu_s_all": ray_cpu,
        "ray_cpu_overhead": min(ray_cpu) / min(local_cpu),
        "ray_cpu_overhead_all": [r / p for r, p in zip(ray_cpu, local_cpu, strict=True)],
        "throughput_steps_per_s": ray_steps / min(ray_s),
        "process_steps_per_s": local_steps / min(local_s),
    }
    if None not in local_rollout + ray_rollout:
        # The rollout phase alone: the perturbations' episodes per second of that phase (with
        # the overlap, the phase holds the mean's evaluation and straddles two iterations).
        result["rollout_steps_per_s_process_all"] = local_rollout
        result["rollout_steps_per_s_ray_two_workers_all"] = ray_rollout
        result["rollout_speedup"] = max(ray_rollout) / max(local_rollout)
    return result


def bench_es(
    batch_pairs: tuple[int, ...] = (100, 250, 500, 1000),
    iterations: int = 10,
    repeats: int = 3,
    ant_horizon: int = 300,
    ray_pairs: int | None = None,
    ray_variants: tuple[str, ...] = ("ns-es", "es", "me-es-explore"),
) -> dict[str, Any]:
    """See the module docstring. ``iterations`` ES iterations per repeat of the Ray comparison
    (POINT-MAZE's config, 500 pairs in chunks of 250); ``ant_horizon`` the ANT-MAZE episode
    length timed (the full 3000 only takes longer); ``ray_pairs`` the pairs of an iteration in the
    Ray comparison (default the config's 500), in two chunks; ``ray_variants`` the variants
    compared (NS-ES plays each mean's evaluation alone, ES and ME-ES with the next iteration's
    perturbations, ``es.overlap_eval``)."""
    import ray

    from qdray.bench.rollout import _raw_seconds
    from qdray.envs import ant_maze
    from qdray.es.evaluate import ESEvaluator

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    out: dict[str, Any] = {"point_maze": {}}
    try:
        for b in batch_pairs:
            out["point_maze"][f"batch_pairs_{b}_steps_per_s"] = _point_maze_chunks(
                b, max(1, 1000 // b), repeats
            )
        out["machine_two_cores"] = _machine_scaling(250, repeats)
        ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)
        try:
            out["ray"] = {
                v: _ray_comparison(v, ray_pairs, iterations, repeats) for v in ray_variants
            }
        finally:
            ray.shutdown()
        cfg = _cfg("ant_maze", "es", f"env.max_episode_steps={ant_horizon}", "runtime.workers=1")
        ev = ESEvaluator(cfg)
        theta = np.zeros(ev.dim, np.float32)
        model = ant_maze.build_model()
        rng = np.random.default_rng(0)
        raw, worker = [], []
        for r in range(repeats):
            cpu, _ = _raw_seconds(model, ant_horizon, rng)
            raw.append(ant_horizon / cpu)
            offsets = ev.table.sample_offsets(rng, ev.dim, cfg.es.batch_pairs)
            c0 = time.process_time()
            played, _ = ev.perturbed(theta, offsets, r, [0])
            worker.append(int(played[0].lengths.sum()) / (time.process_time() - c0))
        out["ant_maze"] = {
            "horizon": ant_horizon,
            "episodes_per_chunk": 2 * cfg.es.batch_pairs,
            "raw_steps_per_s_all": raw,
            "worker_steps_per_s_all": worker,
            "ratio": max(worker) / max(raw),
        }
    finally:
        torch.set_num_threads(threads)
    return out
