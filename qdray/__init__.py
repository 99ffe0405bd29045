"""qdray: QD-RL (Cideron et al. 2020) on Ray.

Importing ``qdray`` does nothing but name the version: the gymnasium ids ``qdray/PointMaze-v0``
and ``qdray/AntMaze-v0`` are registered by ``import qdray.envs`` (which the loop imports), or
by naming the module in ``gymnasium.make("qdray.envs:qdray/PointMaze-v0")``.
"""

__version__ = "0.1.0"
