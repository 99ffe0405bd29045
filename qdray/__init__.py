from qdray import envs as _envs  # noqa: F401  (registers qdray/PointMaze-v0)

__version__ = "0.1.0"
