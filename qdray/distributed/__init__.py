"""QD-RL on Ray: the three parts of the loop as Ray actors, driven by the same ``QDRL`` driver.

- ``ParameterServer`` hosts the :class:`qdray.loop.Learner` (critics, replay buffer, the
  vectorised population update);
- ``PolicyWorker`` hosts an :class:`qdray.loop.Evaluator` (environments, batched rollouts) for a
  slice of the generation;
- ``ArchiveActor`` hosts the :class:`qdray.loop.ArchiveKeeper` (archive, novelty, selection).

Every message is per iteration: weights, transitions and episodes travel between actors as object
refs, and the driver fetches only what it reports.
"""

from qdray.distributed.runtime import RayParts, init_ray

__all__ = ["RayParts", "init_ray"]
