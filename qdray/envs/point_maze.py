"""POINT-MAZE: the paper's toy maze, a point pushed through two walls' gaps to a goal square.

Every number follows the maze as the QD literature's public implementations define it (QD-PG's
gym PointMaze, QDax's pointmaze up to 0.4). The dynamics are pure numpy functions over a leading
batch dimension (`move`, `step_reward`, `in_goal`, `sample_start`); `PointMazeEnv` wraps them as a
single gymnasium environment and `PointMazeVec` as a batch of episodes for rollouts.
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np

from qdray.envs.starts import Starts, draw_starts

GOAL = np.array([-0.5, 0.8])
GOAL_HALF_SIZE = 0.05
MAX_EPISODE_STEPS = 200
ARENA_LOW = -1.0
ARENA_HIGH = 1.0
# The policy's [-1, 1] output is divided by this to give the move.
ACTION_DIVISOR = 10.0

# Each wall is a band between a lower and an upper face line, open on one side of the arena.
LOWER_WALL_BOTTOM = -0.5
LOWER_WALL_TOP = -0.49
LOWER_WALL_X_MIN = -0.5  # the lower wall spans x in [-0.5, 1.0]; its gap is x < -0.5
UPPER_WALL_BOTTOM = 0.2
UPPER_WALL_TOP = 0.21
UPPER_WALL_X_MAX = 0.5  # the upper wall spans x in [-1.0, 0.5]; its gap is x > 0.5

START_X_RANGE = (-0.1, 0.1)
START_Y_RANGE = (-1.0, -0.7)

REWARD_TYPES = ("distance", "squared")


def _crossing_x(
    x0: np.ndarray,
    y0: np.ndarray,
    x1: np.ndarray,
    y1: np.ndarray,
    y_face: float,
    crosses: np.ndarray,
) -> np.ndarray:
    """Where each move crosses the line y = y_face; meaningful only where `crosses` is true.

    Args:
        x0, y0: start of each move, `(n,)`.
        x1, y1: end of each move, `(n,)`.
        y_face: the face line.
        crosses: `(n,)` bool, the moves that cross the line (so y1 != y0 there).

    Returns:
        `(n,)` x of the crossing point; 0 where `crosses` is false.
    """
    # In the spec's operation order, so that rounding agrees with implementations that follow it.
    fraction = np.divide(y_face - y0, y1 - y0, out=np.zeros_like(y0), where=crosses)
    return x0 + fraction * (x1 - x0)


def move(pos: np.ndarray, action: np.ndarray) -> np.ndarray:
    """Applies one step of the maze dynamics to a batch of points.

    The action is clipped to [-1, 1] and divided by 10; x always moves, y is set to a wall's face
    when the move crosses that face line within the wall's x range (lower wall first, then upper
    wall), then both coordinates are clipped to the arena. As in the original rules, the crossing
    is tested on one face line only (a diagonal move may clip a wall's end), and a point inside a
    wall's thin band is not blocked by either face.

    Args:
        pos: positions, `(n, 2)`.
        action: policy outputs, `(n, 2)`.

    Returns:
        New positions, `(n, 2)` float64.
    """
    pos = np.asarray(pos, dtype=np.float64)
    delta = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0) / ACTION_DIVISOR
    x0, y0 = pos[:, 0], pos[:, 1]
    x1 = x0 + delta[:, 0]
    y1 = y0 + delta[:, 1]

    # A move crosses a face line rarely. Where no move's span of y holds one (every crossing
    # below needs it), the walls leave every move as it is: the same positions, fewer steps.
    lo, hi = np.minimum(y0, y1), np.maximum(y0, y1)
    near = ((lo <= LOWER_WALL_TOP) & (hi >= LOWER_WALL_BOTTOM)) | (
        (lo <= UPPER_WALL_TOP) & (hi >= UPPER_WALL_BOTTOM)
    )
    if not near.any():
        new_pos = np.stack([x1, y1], axis=1)
        return np.clip(new_pos, ARENA_LOW, ARENA_HIGH, out=new_pos)

    # Lower wall, from below then from above; the two cases exclude each other. Where no move
    # crosses a line, its crossing points are not computed (the same values either way, each
    # row's on its own).
    up = (y0 <= LOWER_WALL_BOTTOM) & (y1 > LOWER_WALL_BOTTOM)
    down = (y1 < LOWER_WALL_TOP) & (y0 >= LOWER_WALL_TOP)
    if up.any():
        up &= _crossing_x(x0, y0, x1, y1, LOWER_WALL_BOTTOM, up) >= LOWER_WALL_X_MIN
    if down.any():
        down &= _crossing_x(x0, y0, x1, y1, LOWER_WALL_TOP, down) >= LOWER_WALL_X_MIN
    y1[up] = LOWER_WALL_BOTTOM
    y1[down] = LOWER_WALL_TOP

    # Upper wall, tested on the y the lower wall left.
    down = (y0 >= UPPER_WALL_TOP) & (y1 < UPPER_WALL_TOP)
    up = (y1 > UPPER_WALL_BOTTOM) & (y0 <= UPPER_WALL_BOTTOM)
    if down.any():
        down &= _crossing_x(x0, y0, x1, y1, UPPER_WALL_TOP, down) <= UPPER_WALL_X_MAX
    if up.any():
        up &= _crossing_x(x0, y0, x1, y1, UPPER_WALL_BOTTOM, up) <= UPPER_WALL_X_MAX
    y1[down] = UPPER_WALL_TOP
    y1[up] = UPPER_WALL_BOTTOM

    new_pos = np.stack([x1, y1], axis=1)
    return np.clip(new_pos, ARENA_LOW, ARENA_HIGH, out=new_pos)


def step_reward(pos: np.ndarray, squared: bool = False) -> np.ndarray:
    """Reward of arriving at each position: minus its distance to the goal's centre.

    Args:
        pos: positions, `(n, 2)`.
        squared: use minus the squared distance (the paper's text) instead of the distance (which
            fits the paper's Table 1: 200 steps stuck 0.6 from the goal give about -120).

    Returns:
        Rewards, `(n,)` float64.
    """
    diff = np.asarray(pos, dtype=np.float64) - GOAL
    squared_distance = np.einsum("ij,ij->i", diff, diff)
    return -squared_distance if squared else -np.sqrt(squared_distance)


def state_reward(obs: np.ndarray, reward_type: str = "distance") -> np.ndarray:
    """The reward of being at the state of each observation ``(..., 2)`` (the observation is the
    position): what `step_reward` gives a step that arrives there, ``(...)`` float64. The
    potential of qdray's reward shaping (``td3.reward_shaping``)."""
    obs = np.asarray(obs)
    flat = step_reward(obs.reshape(-1, 2), squared=_check_reward_type(reward_type))
    return flat.reshape(obs.shape[:-1])


def in_goal(pos: np.ndarray) -> np.ndarray:
    """Whether each position lies in the goal square (closed: its border counts).

    Args:
        pos: positions, `(n, 2)`.

    Returns:
        `(n,)` bool.
    """
    return np.all(np.abs(np.asarray(pos, dtype=np.float64) - GOAL) <= GOAL_HALF_SIZE, axis=1)


REGIONS = (
    "bottom corridor",
    "middle corridor, left half",
    "middle corridor, right half",
    "top corridor",
    "goal",
)


def region_shares(pos: np.ndarray, edge: float = 0.011) -> dict[str, float]:
    """Where positions lie, for the diagnosis of a run (which corridors its archive or replay
    buffer covers, and how much of it is piled against walls): the share of positions in each
    of ``REGIONS`` (the walls' thin bands count with the corridor below them; the goal square
    is counted on its own, not in the top corridor), and ``"on a wall or the arena's edge"``:
    the share within ``edge`` of a wall's face or of the arena's border.

    Args:
        pos: ``(n, 2)`` positions, n >= 1.
    """
    pos = np.asarray(pos, dtype=np.float64)
    if pos.ndim != 2 or pos.shape[1] < 2 or len(pos) == 0:
        raise ValueError(f"pos: expected shape (n, 2) with n >= 1, got {pos.shape}")
    x, y = pos[:, 0], pos[:, 1]
    goal = in_goal(pos[:, :2])
    bottom = y < LOWER_WALL_TOP
    top = (y > UPPER_WALL_TOP) & ~goal
    middle = ~bottom & ~top & ~goal
    shares = dict(
        zip(
            REGIONS,
            (float(m.mean()) for m in (bottom, middle & (x < 0), middle & (x >= 0), top, goal)),
            strict=True,
        )
    )
    faces = np.array([LOWER_WALL_BOTTOM, LOWER_WALL_TOP, UPPER_WALL_BOTTOM, UPPER_WALL_TOP])
    near_face = np.abs(y[:, None] - faces) <= edge
    spans = np.array([x >= LOWER_WALL_X_MIN] * 2 + [x <= UPPER_WALL_X_MAX] * 2).T
    on_border = (np.abs(x) >= ARENA_HIGH - edge) | (np.abs(y) >= ARENA_HIGH - edge)
    shares["on a wall or the arena's edge"] = float(((near_face & spans).any(1) | on_border).mean())
    return shares


def sample_start(rng: np.random.Generator, n: int) -> np.ndarray:
    """Draws start positions, x ~ U(-0.1, 0.1) and y ~ U(-1, -0.7).

    Args:
        rng: the generator to draw from.
        n: number of positions.

    Returns:
        `(n, 2)` float64.
    """
    x = rng.uniform(*START_X_RANGE, size=n)
    y = rng.uniform(*START_Y_RANGE, size=n)
    return np.stack([x, y], axis=1)


def _check_reward_type(reward_type: str) -> bool:
    """Validates `reward_type` and says whether it asks for the squared distance."""
    if reward_type not in REWARD_TYPES:
        raise ValueError(f"reward_type must be one of {REWARD_TYPES}, got {reward_type!r}")
    return reward_type == "squared"


class PointMazeEnv(gymnasium.Env):
    """One POINT-MAZE episode as a gymnasium environment.

    Observation: (x, y), float32. Action: (dx, dy) in [-1, 1]. The episode terminates in the goal
    square and truncates itself after `MAX_EPISODE_STEPS` steps, so it is registered without a
    `TimeLimit` wrapper. `info["outcome"]` is the position as float64, the behaviour descriptor.

    Args:
        reward_type: "distance" (default) or "squared".
    """

    metadata = {"render_modes": []}

    def __init__(self, reward_type: str = "distance") -> None:
        self._squared = _check_reward_type(reward_type)
        self.reward_type = reward_type
        self.observation_space = gymnasium.spaces.Box(ARENA_LOW, ARENA_HIGH, (2,), np.float32)
        self.action_space = gymnasium.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self._pos = np.zeros(2)
        self._steps = 0

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Starts an episode.

        Args:
            seed: reseeds `self.np_random` when given.
            options: `{"start": (x, y)}` places the point there instead of drawing a start
                (used by tests to replay a fixed episode).

        Returns:
            The observation `(2,)` float32 and `{"outcome": (2,) float64}`.
        """
        super().reset(seed=seed)
        start = None if options is None else options.get("start")
        if start is None:
            self._pos = sample_start(self.np_random, 1)[0]
        else:
            self._pos = np.array(start, dtype=np.float64).reshape(2)
        self._steps = 0
        return self._pos.astype(np.float32), {"outcome": self._pos.copy()}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Moves the point once.

        Args:
            action: `(2,)`.

        Returns:
            (observation `(2,)` float32, reward, terminated, truncated, {"outcome": `(2,)`}).
        """
        pos = move(self._pos[None], np.asarray(action).reshape(1, 2))
        self._pos = pos[0]
        self._steps += 1
        reward = float(step_reward(pos, squared=self._squared)[0])
        terminated = bool(in_goal(pos)[0])
        truncated = not terminated and self._steps >= MAX_EPISODE_STEPS
        info = {"outcome": self._pos.copy()}
        return self._pos.astype(np.float32), reward, terminated, truncated, info


class PointMazeVec:
    """A batch of POINT-MAZE episodes stepped together, for rollouts.

    Every call steps all episodes; the caller tracks which ones have finished and counts steps
    against `max_episode_steps` (this class never truncates).

    Args:
        num_envs: number of episodes in the batch.
        reward_type: "distance" (default) or "squared".
    """

    obs_dim = 2
    action_dim = 2
    outcome_dim = 2
    max_episode_steps = MAX_EPISODE_STEPS

    def __init__(self, num_envs: int, reward_type: str = "distance") -> None:
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self._squared = _check_reward_type(reward_type)
        self.num_envs = num_envs
        self.reward_type = reward_type
        self._pos = np.zeros((num_envs, 2))

    def reset(self, rng: Starts) -> np.ndarray:
        """Draws a start for every episode.

        Args:
            rng: the generator to draw the starts from, or ``(generator, count)`` segments of
                rows (:func:`qdray.envs.starts.draw_starts`).

        Returns:
            Observations, `(num_envs, 2)` float32.
        """
        self._pos[:] = draw_starts(sample_start, rng, self.num_envs)
        return self._pos.astype(np.float32)

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Moves every point once.

        Args:
            actions: `(num_envs, 2)`.

        Returns:
            next_obs `(num_envs, 2)` float32, reward `(num_envs,)` float64, terminated
            `(num_envs,)` bool (in the goal), outcome `(num_envs, 2)` float64 (the new position).
            All are fresh arrays the caller may keep.
        """
        actions = np.asarray(actions)
        if actions.shape != (self.num_envs, 2):
            raise ValueError(f"actions must have shape {(self.num_envs, 2)}, got {actions.shape}")
        outcome = move(self._pos, actions)
        # Copied into the state buffer so that the caller owns `outcome`.
        np.copyto(self._pos, outcome)
        reward = step_reward(outcome, squared=self._squared)
        return outcome.astype(np.float32), reward, in_goal(outcome), outcome
