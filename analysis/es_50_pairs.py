"""ES throughput at POINT-MAZE Table 2's own settings: 50 mirrored pairs an iteration.

At 50 pairs an iteration is 26,000 env steps (100 perturbation episodes and the mean's 30, of 200
steps), so what a step costs whatever the batch (NumPy calls, one batched inference) and what an
iteration costs whatever its size (Ray's round trips, the two cores slowing each other) weigh more
than at the configs' 500. This script times, in one run:

- in this process, one core: a chunk of 25 pairs (one worker's share), the mean's 30 episodes
  alone, and both in one batch (what a worker plays when the evaluation rides with its chunk);
  best of 20 calls each;
- on an embedded Ray with two ES workers (25 pairs a chunk), for NS-ES, ES and ME-ES explore,
  ``--iterations`` iterations after five of warm-up, the mean's evaluation shared by both workers
  (qdray's default) and played by worker 0 alone (as before), interleaved, ``--repeats`` times;
  env steps per wall second, every step played counted.

    .venv/bin/python analysis/es_50_pairs.py --out results/bench/es-50-pairs.json

Both ways of playing the evaluation give the same run, bit for bit (tests/es_ray_test.py), so
only the time differs.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
VARIANTS = ("ns-es", "es", "me-es-explore")
SIZES = ["tracking.enabled=false", "es.pairs=50", "es.batch_pairs=25", "runtime.cpus=2"]


def _config(variant: str):
    from qdray.config import load_config

    return load_config(ROOT / "experiments" / "point_maze" / f"{variant}.toml", SIZES)


def chunk_times(calls: int = 20) -> dict[str, float]:
    """Milliseconds of one worker's work at 50 pairs, in this process: best of ``calls``."""
    from qdray.es.evaluate import ESEvaluator

    ev = ESEvaluator(_config("ns-es"))
    theta = np.zeros(ev.dim, np.float32)
    offsets = ev.table.sample_offsets(np.random.default_rng(0), ev.dim, 50)
    obs = (np.zeros(ev.info.obs_dim), np.ones(ev.info.obs_dim))
    work = {
        "chunk_25_pairs_ms": lambda i: ev.perturbed(theta, offsets, i, [0], obs=obs),
        "mean_30_episodes_ms": lambda i: ev.centre(theta, 30, i, obs),
        "chunk_and_mean_ms": lambda i: ev.perturbed(
            theta, offsets, i, [0], centre=(theta, 30, i, obs), obs=obs
        ),
        "chunk_and_half_the_mean_ms": lambda i: ev.perturbed(
            theta, offsets, i, [0], centre=(theta, 30, i, obs, (0, 15)), obs=obs
        ),
    }
    out = {}
    for name, fn in work.items():
        fn(0)
        best = np.inf
        for i in range(calls):
            t = time.perf_counter()
            fn(i + 1)
            best = min(best, time.perf_counter() - t)
        out[name] = 1e3 * best
    return out


def ray_rates(iterations: int, repeats: int) -> dict[str, dict[str, list[float]]]:
    """Env steps per second of each variant on two Ray workers, the evaluation shared or not."""
    import ray

    import qdray.es.distributed as dist
    from qdray.es.algorithms import ESRun, train_es

    shared = dist.share_rows

    def alone(n: int, parts: int) -> list[tuple[int, int]]:
        return [(0, n)]

    rates: dict[str, dict[str, list[float]]] = {}
    ray.init(num_cpus=2, include_dashboard=False)
    try:
        for _ in range(repeats):
            for variant in VARIANTS:
                for mode, split in (("shared", shared), ("worker_0_alone", alone)):
                    dist.share_rows = split
                    cfg = _config(variant)
                    parts = dist.ESRayParts(cfg)
                    try:
                        algo = ESRun(cfg, parts)
                        train_es(algo, 10**12, lambda r: r.iteration >= 5)
                        steps, t = algo.env_steps, time.perf_counter()
                        train_es(algo, 10**12, lambda r: r.iteration >= 5 + iterations)
                        rate = (algo.env_steps - steps) / (time.perf_counter() - t)
                    finally:
                        parts.shutdown()
                        dist.share_rows = shared
                    rates.setdefault(variant, {}).setdefault(mode, []).append(rate)
                    print(f"{variant:14s} {mode:15s} {rate / 1e3:6.0f}k env steps/s", flush=True)
    finally:
        ray.shutdown()
    return rates


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iterations", type=int, default=150)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", type=Path, default=None, help="write the numbers as JSON here")
    args = parser.parse_args()
    chunks = chunk_times()
    for name, ms in chunks.items():
        print(f"{name:28s} {ms:6.1f}")
    result = {
        "machine": platform.processor() or platform.machine(),
        "in_process": chunks,
        "ray_two_workers_env_steps_per_s": ray_rates(args.iterations, args.repeats),
        "iterations": args.iterations,
    }
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=1) + "\n")
        print("wrote", args.out)


if __name__ == "__main__":
    main()
