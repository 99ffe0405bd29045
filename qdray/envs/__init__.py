"""Environments and what the algorithm needs to know about each one.

Importing this package registers the gymnasium ids (once, so a reload does not warn) and fills
`ENVS`, the registry the algorithm reads: dimensions, episode length, outcome bounds and the
batched-rollout constructor of every environment.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import gymnasium
import numpy as np

from qdray.envs import ant_maze, point_maze

POINT_MAZE_ID = "qdray/PointMaze-v0"
ANT_MAZE_ID = "qdray/AntMaze-v0"

if POINT_MAZE_ID not in gymnasium.registry:
    # The env truncates itself at 200 steps; max_episode_steps=None keeps gymnasium.make from
    # adding a second time limit on top.
    gymnasium.register(
        id=POINT_MAZE_ID,
        entry_point="qdray.envs.point_maze:PointMazeEnv",
        max_episode_steps=None,
    )
if ANT_MAZE_ID not in gymnasium.registry:
    gymnasium.register(
        id=ANT_MAZE_ID,
        entry_point="qdray.envs.ant_maze:AntMazeEnv",
        max_episode_steps=None,  # the env truncates itself at 3000 steps
    )


@dataclass(frozen=True)
class EnvInfo:
    """What the algorithm needs to know about one environment.

    Attributes:
        id: the gymnasium id.
        make_vec: `make_vec(num_envs, **kwargs)` builds a batch of episodes for rollouts.
        obs_dim: observation size.
        action_dim: action size (actions live in [-1, 1]).
        outcome_dim: behaviour descriptor size.
        max_episode_steps: steps after which an episode is truncated.
        outcome_bounds: `(low, high)` per outcome dimension, for coverage metrics and plots.
        walls: `(x_min, x_max, y_min, y_max)` of each wall, for pictures of the maze.
        goal: `(x, y, half_size)` of the goal square, for pictures of the maze and the score
            (minus the final distance to the goal's centre).
        score_threshold: the score whose first crossing a run reports as
            `threshold_reached_at` (Table 2's "steps to -10", counted as one more score mark);
            None where the paper gives none.
        score_marks: scores whose first crossing a run's summary reports as
            `steps_to_score_<mark>` (ANT-MAZE: -30, the dead end's mouth; -20, past it; -10).
        config_keys: the `env.*` config keys the environment takes, each with the keyword of
            `make_vec` it sets (a key left at its false default, 0, is not passed); the other
            `env.*` keys are refused for it when set.
        episode_picture: a run logs a picture of its best member's episode (`render.py`).
        state_reward: ``state_reward(obs, env_config)``, the env's reward of being at the
            state of each observation ``(..., obs_dim)`` (float64) under the config's `env`
            section: the potential of qdray's reward shaping (``td3.reward_shaping =
            "potential"``); None where the env has none.
        state_outcome: ``state_outcome(obs)``, the outcome ``(..., outcome_dim)`` (float64) of
            the state of each observation, what an episode ending there would have: the
            potential of qdray's novelty shaping (``td3.novelty_shaping``); None where the
            observation does not give it.
        grid_bounds: ME-ES's MAP-Elites grid, `(low, high)` per outcome dimension, where it is
            not `outcome_bounds`: the ME-ES code's own grid for the env (`es.grid_bounds`
            overrides it).
    """

    id: str
    make_vec: Callable[..., Any]
    obs_dim: int
    action_dim: int
    outcome_dim: int
    max_episode_steps: int
    outcome_bounds: tuple[tuple[float, float], ...]
    walls: tuple[tuple[float, float, float, float], ...] = ()
    goal: tuple[float, float, float] | None = None
    score_threshold: float | None = None
    score_marks: tuple[float, ...] = ()
    config_keys: dict[str, str] = field(default_factory=dict)
    episode_picture: bool = False
    state_reward: Callable[..., np.ndarray] | None = None
    state_outcome: Callable[[np.ndarray], np.ndarray] | None = None
    grid_bounds: tuple[tuple[float, float], ...] | None = None

    def scores(self, final_outcomes: Any) -> np.ndarray | None:
        """The paper's score of each episode: minus the distance from its final outcome
        ``(n, outcome_dim)`` to the goal's centre. None for an environment without a goal."""
        if self.goal is None:
            return None
        outcomes = np.asarray(final_outcomes, dtype=float)[:, :2]
        return -np.linalg.norm(outcomes - np.asarray(self.goal[:2]), axis=1)

    def make_kwargs(self, env_config: Any) -> dict[str, Any]:
        """The `make_vec` keywords that the config's `env` section (`EnvConfig`) sets."""
        out = {}
        for key, keyword in self.config_keys.items():
            value = getattr(env_config, key)
            if value:
                out[keyword] = value
        return out


def _point_maze_state_reward(obs: np.ndarray, env_config: Any) -> np.ndarray:
    return point_maze.state_reward(obs, env_config.reward)


def _ant_maze_state_reward(obs: np.ndarray, env_config: Any) -> np.ndarray:
    return ant_maze.state_reward(obs)


ENVS: dict[str, EnvInfo] = {
    POINT_MAZE_ID: EnvInfo(
        id=POINT_MAZE_ID,
        make_vec=point_maze.PointMazeVec,
        obs_dim=point_maze.PointMazeVec.obs_dim,
        action_dim=point_maze.PointMazeVec.action_dim,
        outcome_dim=point_maze.PointMazeVec.outcome_dim,
        max_episode_steps=point_maze.MAX_EPISODE_STEPS,
        outcome_bounds=((point_maze.ARENA_LOW, point_maze.ARENA_HIGH),) * 2,
        walls=(
            (
                point_maze.LOWER_WALL_X_MIN,
                point_maze.ARENA_HIGH,
                point_maze.LOWER_WALL_BOTTOM,
                point_maze.LOWER_WALL_TOP,
            ),
            (
                point_maze.ARENA_LOW,
                point_maze.UPPER_WALL_X_MAX,
                point_maze.UPPER_WALL_BOTTOM,
                point_maze.UPPER_WALL_TOP,
            ),
        ),
        goal=(float(point_maze.GOAL[0]), float(point_maze.GOAL[1]), point_maze.GOAL_HALF_SIZE),
        config_keys={"reward": "reward_type"},
        state_reward=_point_maze_state_reward,
        # The observation is the point's position, which is the outcome.
        state_outcome=lambda obs: np.asarray(obs, np.float64),
    ),
    ANT_MAZE_ID: EnvInfo(
        id=ANT_MAZE_ID,
        make_vec=ant_maze.AntMazeVec,
        obs_dim=ant_maze.AntMazeVec.obs_dim,
        action_dim=ant_maze.AntMazeVec.action_dim,
        outcome_dim=ant_maze.AntMazeVec.outcome_dim,
        max_episode_steps=ant_maze.MAX_EPISODE_STEPS,
        outcome_bounds=ant_maze.OUTCOME_BOUNDS,
        # The ME-ES code's AntMaze grid (es_modular/interaction/interaction.py, min_max_bcs):
        # 10 cells of 8 on each axis from -40 to 40, wider than the arena's [-30, 40].
        grid_bounds=((-40.0, 40.0), (-40.0, 40.0)),
        # The inner walls A, B, C; the border walls lie on the edges of the outcome bounds.
        walls=ant_maze.WALLS,
        goal=(float(ant_maze.GOAL[0]), float(ant_maze.GOAL[1]), ant_maze.GOAL_HALF_SIZE),
        # Table 2's "steps to -10": the population's best final distance to the goal under 10.
        score_threshold=-10.0,
        # The trap against wall C scores about -25 (the paper's Q-TD3: -26): -30 is reaching
        # it, -20 is leaving it on the real route, -10 is Table 2's threshold.
        score_marks=(-30.0, -20.0, -10.0),
        config_keys={"max_episode_steps": "max_episode_steps"},
        episode_picture=True,
        state_reward=_ant_maze_state_reward,
        state_outcome=ant_maze.state_outcome,
    ),
}


def make_vec(env_id: str, num_envs: int, **kwargs: Any) -> Any:
    """Builds a batch of `num_envs` episodes of a registered environment.

    Args:
        env_id: a key of `ENVS`.
        num_envs: batch size.
        **kwargs: passed to the environment's constructor (e.g. `reward_type`, or
            `max_episode_steps` for ANT-MAZE).

    Returns:
        The batched environment.
    """
    if env_id not in ENVS:
        raise ValueError(f"unknown env_id {env_id!r}; known ids: {sorted(ENVS)}")
    return ENVS[env_id].make_vec(num_envs, **kwargs)
