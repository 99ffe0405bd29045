"""Pictures of a run: the coverage map of the archive (the paper's Figure 5)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from qdray.envs import EnvInfo


def draw_maze(ax, env: EnvInfo | None) -> None:
    """Draws the maze's walls and goal square on ``ax`` and sets its limits to the outcome bounds.
    ``env`` None (an environment whose geometry is not known here) draws nothing."""
    from matplotlib.patches import Rectangle

    if env is None:
        return
    (x0, x1), (y0, y1) = env.outcome_bounds[:2]
    for wx0, wx1, wy0, wy1 in env.walls:
        # Thin walls are drawn at least a few pixels thick so they stay visible.
        pad = max(0.0, 0.01 * (y1 - y0) - (wy1 - wy0)) / 2
        ax.add_patch(Rectangle((wx0, wy0 - pad), wx1 - wx0, wy1 - wy0 + 2 * pad, color="0.2"))
    if env.goal is not None:
        gx, gy, h = env.goal
        ax.add_patch(Rectangle((gx - h, gy - h), 2 * h, 2 * h, color="tab:green", alpha=0.5))
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)


def draw_coverage(
    ax,
    env: EnvInfo | None,
    outcomes: np.ndarray,
    iterations: np.ndarray,
    title: str = "",
    colorbar: bool = True,
) -> None:
    """Draws a coverage map on ``ax``: the maze, and the final outcomes coloured by the iteration
    that added them (see :func:`plot_coverage`)."""
    draw_maze(ax, env)
    if len(outcomes):
        sc = ax.scatter(outcomes[:, 0], outcomes[:, 1], c=iterations, s=6, cmap="viridis")
        if colorbar:
            ax.figure.colorbar(sc, ax=ax, label="iteration added", fraction=0.046, pad=0.04)
    ax.set_aspect("equal")
    ax.set_title(title or f"archive: {len(outcomes)} members")


def plot_coverage(
    env: EnvInfo,
    outcomes: np.ndarray,
    iterations: np.ndarray,
    path: str | Path,
    title: str = "",
) -> Path:
    """Saves the archive's final outcomes coloured by the iteration that added them, over the maze.

    Args:
        env: the environment's registry entry (bounds, walls, goal).
        outcomes: `(n, >=2)` final outcomes; the first two dimensions are drawn.
        iterations: `(n,)` iteration each member was added at.
        path: the PNG to write.
        title: the picture's title.
    """
    from matplotlib.figure import Figure

    fig = Figure(figsize=(5, 5), dpi=100)
    draw_coverage(fig.add_subplot(), env, outcomes, iterations, title)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, bbox_inches="tight")
    return path
