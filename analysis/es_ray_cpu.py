"""Where an ES run on Ray spends its CPU, process by process, against the same work in one process.

The measure behind `qdray bench es`'s "Ray overhead" (docs/benchmarks.md), broken down: ten
iterations of POINT-MAZE ES (500 pairs, two chunks of 250) in this process, then ten on an
embedded Ray with ``W`` ES workers (default 2), three repeats interleaved. For the Ray side it
prints the CPU seconds of the driver, of each worker and of Ray's own processes (raylet, GCS,
agents) over those iterations, so that what the workers spend on the chunks can be told from
what Ray adds around them. Run from the repository's root, the machine otherwise idle:

    .venv/bin/python analysis/es_ray_cpu.py            # two workers
    W=1 .venv/bin/python analysis/es_ray_cpu.py        # one worker: the same chunks, one core
"""

from __future__ import annotations

import os
import time

import psutil
import ray

from qdray.bench.es import _cfg, _iterations_seconds
from qdray.es.algorithms import ESRun
from qdray.es.distributed import ESRayParts


def main(variant: str = "es", iterations: int = 10, repeats: int = 3) -> None:
    workers = int(os.environ.get("W", "2"))
    ray.init(num_cpus=2, include_dashboard=False)
    local_cfg = _cfg("point_maze", variant)
    ray_cfg = _cfg("point_maze", variant, "runtime.backend=ray", f"runtime.workers={workers}")
    parts = ESRayParts(ray_cfg)
    worker_pids = sorted(parts._pids)
    here, there = ESRun(local_cfg), ESRun(ray_cfg, parts)
    for algo in (here, there):
        algo.max_env_steps = 10**15
        algo.start()
    me = psutil.Process()

    def cpu_by_process() -> dict[tuple[int, str], float]:
        out = {}
        for p in [me, *me.children(recursive=True)]:
            try:
                t = p.cpu_times()
            except psutil.NoSuchProcess:
                continue
            if p.pid == me.pid:
                name = "driver"
            elif p.pid in worker_pids:
                name = f"worker{worker_pids.index(p.pid)}"
            else:
                name = p.name()[:18]
            out[(p.pid, name)] = t.user + t.system
        return out

    try:
        for rep in range(repeats):
            c0 = time.process_time()
            here_s, _, _ = _iterations_seconds(here, iterations)
            here_cpu = time.process_time() - c0
            before = cpu_by_process()
            ray_s, _, _ = _iterations_seconds(there, iterations)
            after = cpu_by_process()
            spent: dict[str, float] = {}
            for key, value in after.items():
                spent[key[1]] = spent.get(key[1], 0.0) + value - before.get(key, 0.0)
            work = sum(v for k, v in spent.items() if k.startswith("worker"))
            print(
                f"repeat {rep}: process {here_s:.2f} s wall, {here_cpu:.2f} s CPU | Ray "
                f"{ray_s:.2f} s wall (overhead {workers * ray_s / here_s:.2f}), workers "
                f"{work:.2f} s CPU ({work / here_cpu:.2f}x the process's), the rest "
                f"{sum(spent.values()) - work:.2f} s: "
                + ", ".join(f"{k} {v:.2f}" for k, v in sorted(spent.items()) if v > 0.005),
                flush=True,
            )
    finally:
        parts.shutdown()
        ray.shutdown()


if __name__ == "__main__":
    main()
