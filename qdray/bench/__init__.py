"""qdray's benchmarks, behind ``qdray bench <what>``.

- :mod:`~qdray.bench.learner`: the population learner's step, compiled and eager, against an
  earlier commit's learner and Stable-Baselines3 (``learner``), and batched inference
  (:func:`~qdray.bench.learner.bench_actors`);
- :mod:`~qdray.bench.overhead`: one run in process and on Ray (``ray``);
- :mod:`~qdray.bench.rollout`: ANT-MAZE rollouts against raw MuJoCo (``rollout``);
- :mod:`~qdray.bench.es`: the ES family's rollout throughput on both mazes and Ray's overhead of
  an ES run (``es``);
- :mod:`~qdray.bench.cluster`: rollout scaling over policy workers (``workers``), an ANT-MAZE
  iteration's cost split and the projection of the paper's budget (``iteration``), that
  projection against a measured Ray iteration (``projection``), and a run on two Ray nodes
  against one (``nodes``);
- :mod:`~qdray.bench.gpu_check`: ``make gpu-check``, the GPU learner checked and measured in one
  bounded call.

Each returns a dict of numbers that the CLI prints as JSON; none asserts a time.

The names below are imported on first use (``qdray.bench.bench_learner`` imports
:mod:`~qdray.bench.learner` alone): one benchmark does not load another's libraries (MuJoCo for
the rollouts, Ray for the cluster), and Ray and MLflow are imported only inside the functions
that use them, so ``make gpu-check`` runs in a Python that has neither.
"""

from __future__ import annotations

import importlib
from typing import Any

#: Each public name and the submodule that defines it.
_WHERE = {
    "bench_actors": "learner",
    "bench_es": "es",
    "bench_iteration": "cluster",
    "bench_nodes": "cluster",
    "bench_projection": "cluster",
    "bench_learner": "learner",
    "bench_ray": "overhead",
    "bench_rollout": "rollout",
    "bench_threads": "learner",
    "bench_worker_rollout": "cluster",
    "bench_workers": "cluster",
    "project_budget": "cluster",
}

__all__ = sorted(_WHERE)


def __getattr__(name: str) -> Any:
    if name not in _WHERE:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{_WHERE[name]}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_WHERE})
