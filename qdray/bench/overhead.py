"""What Ray costs: the same POINT-MAZE run in one process and on Ray."""

from __future__ import annotations

import time

import torch


def bench_ray(max_env_steps: int = 40_000, seed: int = 0) -> dict:
    """The same POINT-MAZE QD-TD3 run (same seed, same steps) in one process and on Ray with one
    worker, each timed from building the run to its end; Ray's own start is timed apart.

    Returns:
        ``{"in_process_s", "ray_s", "ratio", "ray_init_s", "identical"}``: ``identical`` says
        whether both runs reported the same metrics.
    """
    import ray

    from qdray.config import load_config
    from qdray.distributed import RayParts, init_ray
    from qdray.loop import QDRL, RunSeeds, train

    cfg = load_config(
        None, [f"qdrl.max_env_steps={max_env_steps}", f"seed={seed}", "tracking.enabled=false"]
    )
    torch.set_num_threads(cfg.runtime.learner_threads())

    def timed(make_parts) -> tuple[float, list]:
        reports: list = []
        start = time.perf_counter()
        train(QDRL(cfg, make_parts()), max_env_steps, reports.append)
        elapsed = time.perf_counter() - start
        return elapsed, [
            {k: v for k, v in r.metrics.items() if not k.startswith("time/")} for r in reports
        ]

    in_process_s, local_metrics = timed(lambda: None)
    start = time.perf_counter()
    init_ray()
    ray_init_s = time.perf_counter() - start
    parts_holder: list = []

    def make_ray_parts():
        parts_holder.append(RayParts(cfg, RunSeeds(cfg.seed)))
        return parts_holder[-1]

    ray_s, ray_metrics = timed(make_ray_parts)
    parts_holder[-1].shutdown()
    ray.shutdown()
    return {
        "in_process_s": round(in_process_s, 3),
        "ray_s": round(ray_s, 3),
        "ratio": round(ray_s / in_process_s, 4),
        "ray_init_s": round(ray_init_s, 3),
        "identical": local_metrics == ray_metrics,
        "max_env_steps": max_env_steps,
    }
