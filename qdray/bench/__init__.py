"""qdray's benchmarks, behind ``qdray bench <what>``.

- :mod:`~qdray.bench.learner`: the population learner against Stable-Baselines3 (``learner``),
  its optimiser step against torch's public Adams (``optimiser``), and batched inference
  (:func:`~qdray.bench.learner.bench_actors`);
- :mod:`~qdray.bench.overhead`: one run in process and on Ray (``ray``);
- :mod:`~qdray.bench.rollout`: ANT-MAZE rollouts against raw MuJoCo (``rollout``);
- :mod:`~qdray.bench.cluster`: rollout scaling over policy workers (``workers``), an ANT-MAZE
  iteration's cost split and the projection of the paper's budget (``iteration``), and a run on
  two Ray nodes against one (``nodes``).

Each returns a dict of numbers that the CLI prints as JSON; none asserts a time.
"""

from qdray.bench.cluster import bench_iteration, bench_nodes, bench_workers, project_budget
from qdray.bench.learner import bench_actors, bench_learner, bench_optimiser
from qdray.bench.overhead import bench_ray
from qdray.bench.rollout import bench_rollout

__all__ = [
    "bench_actors",
    "bench_iteration",
    "bench_nodes",
    "bench_learner",
    "bench_optimiser",
    "bench_ray",
    "bench_rollout",
    "bench_workers",
    "project_budget",
]
