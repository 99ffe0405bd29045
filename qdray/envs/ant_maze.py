"""ANT-MAZE: the ME-ES ant maze, the classic gym ant walking from (-25, -25) to a goal at (35, -25).

Every number follows the ME-ES ant maze's public definition. The model is gymnasium's own
``ant.xml`` (loaded from the installed gymnasium package) edited with MuJoCo's ``MjSpec`` API
(`build_model`). `AntMazeEnv` is one episode as a gymnasium environment, `AntMazeVec` a batch of
episodes for rollouts; both share one reset procedure and one observation function, so they agree
step for step.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium
import mujoco
import numpy as np

from qdray.envs.starts import Starts, draw_starts

ANT_XML = Path(gymnasium.__file__).resolve().parent / "envs" / "mujoco" / "assets" / "ant.xml"

TIMESTEP = 0.005
FRAME_SKIP = 5  # mj_steps per env step: one env step is 0.025 s
MAX_EPISODE_STEPS = 3000
GOAL = np.array([35.0, -25.0])
GOAL_HALF_SIZE = 5.0  # the goal marker is a 10 x 10 box
GOAL_MARKER_HEIGHT = 3.0  # above the ant's reach
GOAL_MARKER_HALF_THICKNESS = 0.1  # the spec gives no thickness; a thin tile
START = (-25.0, -25.0, 0.6)  # the torso's start position (identity orientation, hinges at 0)
TOTAL_MASS = 25755.0  # the ME-ES model's settotalmass, scaled over all bodies
ARENA_LOW = -30.0
ARENA_HIGH = 40.0
OUTCOME_BOUNDS = ((ARENA_LOW, ARENA_HIGH), (ARENA_LOW, ARENA_HIGH))

# Observation: (qpos[0:2] - OBS_XY_SHIFT) / OBS_XY_SCALE replaces the torso's x, y.
OBS_XY_SHIFT = 5.0
OBS_XY_SCALE = 70.0
# Reset noise: qpos + U(-POS_NOISE, POS_NOISE), qvel + VEL_NOISE * N(0, 1).
POS_NOISE = 0.1
VEL_NOISE = 0.1

HEAD_RADIUS = 0.25
HEAD_POS = (0.4, 0.0, 0.25)
HEAD_DENSITY = 0.01
BALLAST_RADIUS = 3.0  # the static ellipsoid's radii
BALLAST_HEIGHT = 100.0

FLOOR_CENTRE = (5.0, 5.0)
FLOOR_HALF_SIZE = 35.0
WALL_HALF_HEIGHT = 2.0  # every wall spans z from -2 to 2
# (name, centre x, centre y, half-size x, half-size y) of every wall box.
BORDER_BOXES = (
    ("border_north", 5.0, 40.0, 35.0, 0.3),
    ("border_south", 5.0, -30.0, 35.0, 0.3),
    ("border_east", 40.0, 5.0, 0.3, 35.0),
    ("border_west", -30.0, 5.0, 0.3, 35.0),
)
MAZE_BOXES = (
    ("wall_a", -15.0, 20.0, 0.3, 17.0),  # x = -15 from y = 3 to y = 37
    ("wall_b", -3.0, -15.0, 13.0, 0.3),  # y = -15 from x = -16 to x = 10
    ("wall_c", 10.0, -15.0, 0.3, 15.0),  # x = 10 from y = -30 to y = 0
)


def _extent(box: tuple[str, float, float, float, float]) -> tuple[float, float, float, float]:
    _, x, y, hx, hy = box
    return (x - hx, x + hx, y - hy, y + hy)


# (x_min, x_max, y_min, y_max) of the inner walls A, B, C, for pictures (the border walls lie on
# the edges of OUTCOME_BOUNDS).
WALLS = tuple(_extent(box) for box in MAZE_BOXES)
BORDERS = tuple(_extent(box) for box in BORDER_BOXES)

NQ = 15  # free joint (x, y, z, quaternion) and 8 hinges
NV = 14
OBS_DIM = NQ + NV  # qpos then qvel
ACTION_DIM = 8
OUTCOME_DIM = 2
# Actuator order of gymnasium's ant (and of the action vector).
# The model's initial qpos: torso at START with identity orientation, all hinges at 0.
INIT_QPOS = np.array([*START, 1.0, 0.0, 0.0, 0.0] + [0.0] * (NQ - 7))
ACTUATED_JOINTS = (
    "hip_4",
    "ankle_4",
    "hip_1",
    "ankle_1",
    "hip_2",
    "ankle_2",
    "hip_3",
    "ankle_3",
)


def build_spec() -> mujoco.MjSpec:
    """Gymnasium's ant edited into the maze, before the mass scaling (see `build_model`).

    Everything not listed in the spec's differences (joints, actuators, geom defaults, the
    contact setup where ant geoms have conaffinity 0 and so touch only the floor, walls and
    ballast) stays as in gymnasium's file.
    """
    spec = mujoco.MjSpec.from_file(str(ANT_XML))
    spec.modelname = "ant_maze"
    spec.option.timestep = TIMESTEP
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_RK4

    torso = spec.body("torso")
    torso.pos = START
    torso.add_geom(
        name="head",
        type=mujoco.mjtGeom.mjGEOM_SPHERE,
        size=[HEAD_RADIUS, 0.0, 0.0],
        pos=HEAD_POS,
        density=HEAD_DENSITY,
    )

    floor = spec.geom("floor")
    floor.pos = [*FLOOR_CENTRE, 0.0]
    floor.size = [FLOOR_HALF_SIZE] * 3  # plane: half x, half y, grid spacing (as gymnasium's)

    world = spec.worldbody
    for name, x, y, hx, hy in BORDER_BOXES + MAZE_BOXES:
        world.add_geom(
            name=name,
            type=mujoco.mjtGeom.mjGEOM_BOX,
            pos=[x, y, 0.0],
            size=[hx, hy, WALL_HALF_HEIGHT],
            contype=1,
            conaffinity=1,  # the ant's geoms have conaffinity 0: the walls must have 1
            rgba=[0.5, 0.5, 0.5, 1.0],
        )
    # A visual marker only: with contype = conaffinity = 0 it collides with nothing. At z = 3 the
    # ant cannot reach it anyway, and a static world geom has no mass, so this changes nothing
    # physical; it just keeps it out of collision detection.
    world.add_geom(
        name="goal",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        pos=[*GOAL, GOAL_MARKER_HEIGHT],
        size=[GOAL_HALF_SIZE, GOAL_HALF_SIZE, GOAL_MARKER_HALF_THICKNESS],
        contype=0,
        conaffinity=0,
        rgba=[0.9, 0.2, 0.2, 1.0],
    )
    # The static ballast body of the ME-ES model: no joint, it takes almost all of TOTAL_MASS.
    # Its geom keeps the default density 5, which is what gives the ant about 41.5 after scaling.
    ballast = world.add_body(name="ballast", pos=[0.0, 0.0, BALLAST_HEIGHT])
    ballast.add_geom(
        name="ballast_geom",
        type=mujoco.mjtGeom.mjGEOM_ELLIPSOID,
        size=[BALLAST_RADIUS] * 3,
        conaffinity=1,
    )
    return spec


def build_model() -> mujoco.MjModel:
    """Compiles the ANT-MAZE model with its masses scaled to a total of `TOTAL_MASS`.

    The ME-ES model sets the compiler's ``settotalmass``, deprecated in MuJoCo 4. Instead every
    body geom's density is scaled by ``TOTAL_MASS / (unscaled total)`` and the spec compiled again:
    masses and inertias are linear in density (all inertias come from geoms here), so this gives
    the same model as ``settotalmass``, derived quantities included (``stat.meaninertia``, which
    the constraint solver uses, is not updated by ``mj_setTotalmass`` + ``mj_setConst``).
    Result: ant 41.45, torso 14.91, the ballast the rest.
    """
    spec = build_spec()
    factor = TOTAL_MASS / spec.compile().body_mass[1:].sum()
    for body in spec.bodies:
        if body.name == "world":
            continue
        for geom in body.geoms:
            geom.density *= factor
    return spec.compile()


def sample_start(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Draws the noisy start states of `n` episodes.

    Every position coordinate (x, y and the quaternion included; it is not renormalised, MuJoCo
    normalises it when it uses it) gets U(-0.1, 0.1) added to the model's initial qpos, every
    velocity coordinate 0.1 * N(0, 1). All positions are drawn first, then all velocities.

    Args:
        rng: the generator to draw from.
        n: number of episodes.

    Returns:
        qpos `(n, 15)` and qvel `(n, 14)`, float64.
    """
    qpos = INIT_QPOS + rng.uniform(-POS_NOISE, POS_NOISE, size=(n, NQ))
    qvel = VEL_NOISE * rng.standard_normal(size=(n, NV))
    return qpos, qvel


def observe(qpos: np.ndarray, qvel: np.ndarray, out: np.ndarray) -> np.ndarray:
    """Observations of a batch of states: qpos then qvel, x and y normalised.

    Args:
        qpos: `(n, 15)`.
        qvel: `(n, 14)`.
        out: `(n, 29)` float32, written and returned.
    """
    out[:, 2:NQ] = qpos[:, 2:]
    out[:, :2] = (qpos[:, :2] - OBS_XY_SHIFT) / OBS_XY_SCALE  # in float64, then rounded once
    out[:, NQ:] = qvel
    return out


def goal_distance(xy: np.ndarray) -> np.ndarray:
    """Euclidean distance of each `(n, 2)` torso position to the goal, `(n,)` float64.

    The torso's position is qpos[0:2], the free joint's, i.e. the state the step ended in (the
    spec says "the torso's (x, y)"; MuJoCo's body ``xpos`` after ``mj_step`` would lag one
    physics step behind it). The reward and the outcome both use it.
    """
    diff = np.asarray(xy, dtype=np.float64) - GOAL
    return np.sqrt(np.einsum("ij,ij->i", diff, diff))


def state_reward(obs: np.ndarray) -> np.ndarray:
    """The reward of being at the state of each observation ``(..., 29)``: minus the torso's
    distance to the goal, its x, y read back from the observation's normalised ones (float32,
    so to about 4e-6), ``(...)`` float64. The potential of qdray's reward shaping
    (``td3.reward_shaping``): any function of the state keeps the optimal policy, so the
    rounding changes nothing but the shaped reward's last digits."""
    xy = state_outcome(obs)
    return -goal_distance(xy.reshape(-1, 2)).reshape(xy.shape[:-1])


def state_outcome(obs: np.ndarray) -> np.ndarray:
    """The outcome (the torso's x, y) of the state of each observation ``(..., 29)``, read back
    from the observation's normalised x, y, ``(..., 2)`` float64: what the episode's outcome
    would be were it to end there. The novelty potential of ``td3.novelty_shaping``."""
    obs = np.asarray(obs)
    return obs[..., :2].astype(np.float64) * OBS_XY_SCALE + OBS_XY_SHIFT


def reset_data(model: mujoco.MjModel, data: mujoco.MjData, qpos, qvel) -> None:
    """Puts `data` in a fresh state (warmstart included) at `qpos`, `qvel`, as gymnasium does."""
    mujoco.mj_resetData(model, data)
    data.qpos[:] = qpos
    data.qvel[:] = qvel
    mujoco.mj_forward(model, data)


def _check_max_steps(max_episode_steps: int) -> int:
    if int(max_episode_steps) != max_episode_steps or max_episode_steps < 1:
        raise ValueError(f"max_episode_steps must be an integer >= 1, got {max_episode_steps!r}")
    return int(max_episode_steps)


class AntMazeEnv(gymnasium.Env):
    """One ANT-MAZE episode as a gymnasium environment.

    Observation: 29 float32 (qpos then qvel, x and y normalised). Action: 8 torques in [-1, 1].
    Reward: minus the torso's distance to the goal. Never terminated; it truncates itself after
    `max_episode_steps`, so it is registered without a `TimeLimit` wrapper. `info["outcome"]` is
    the torso's (x, y) as float64, the behaviour descriptor.

    Args:
        max_episode_steps: episode length (3000, the spec's; shorter for quick tests).
    """

    metadata = {"render_modes": []}

    def __init__(self, max_episode_steps: int = MAX_EPISODE_STEPS) -> None:
        self.max_episode_steps = _check_max_steps(max_episode_steps)
        self.model = build_model()
        self.data = mujoco.MjData(self.model)
        self.observation_space = gymnasium.spaces.Box(-np.inf, np.inf, (OBS_DIM,), np.float32)
        self.action_space = gymnasium.spaces.Box(-1.0, 1.0, (ACTION_DIM,), np.float32)
        self._steps = 0

    def _observation(self) -> tuple[np.ndarray, dict[str, Any]]:
        obs = observe(
            self.data.qpos[None], self.data.qvel[None], np.empty((1, OBS_DIM), np.float32)
        )
        return obs[0], {"outcome": self.data.qpos[:2].copy()}

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Starts an episode.

        Args:
            seed: reseeds `self.np_random` when given.
            options: `{"qpos": (15,), "qvel": (14,)}` starts from that state instead of drawing
                one (used by tests to replay a batched episode).

        Returns:
            The observation `(29,)` float32 and `{"outcome": (2,) float64}`.
        """
        super().reset(seed=seed)
        options = options or {}
        if "qpos" in options or "qvel" in options:
            if "qpos" not in options or "qvel" not in options:
                raise ValueError("options: give both 'qpos' and 'qvel', or neither")
            qpos = np.asarray(options["qpos"], dtype=np.float64).reshape(NQ)
            qvel = np.asarray(options["qvel"], dtype=np.float64).reshape(NV)
        else:
            qpos, qvel = (a[0] for a in sample_start(self.np_random, 1))
        reset_data(self.model, self.data, qpos, qvel)
        self._steps = 0
        return self._observation()

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Applies one action for `FRAME_SKIP` physics steps.

        Args:
            action: `(8,)`; MuJoCo clamps it to the control range.

        Returns:
            (observation `(29,)` float32, reward, False, truncated, {"outcome": `(2,)`}).
        """
        action = np.asarray(action)
        if action.shape != (ACTION_DIM,):
            raise ValueError(f"action must have shape {(ACTION_DIM,)}, got {action.shape}")
        self.data.ctrl[:] = action
        mujoco.mj_step(self.model, self.data, nstep=FRAME_SKIP)
        self._steps += 1
        obs, info = self._observation()
        reward = -float(goal_distance(info["outcome"][None])[0])
        return obs, reward, False, self._steps >= self.max_episode_steps, info


# What carries over from one env step to the next: time, qpos, qvel and the solver's warmstart
# (the model has no activations, plugins or mocap bodies; ctrl is set before every step).
STEP_STATE = mujoco.mjtState.mjSTATE_FULLPHYSICS | mujoco.mjtState.mjSTATE_WARMSTART
_QPOS = slice(1, 1 + NQ)  # the state vector's layout: time, qpos, qvel, warmstart
_QVEL = slice(1 + NQ, 1 + NQ + NV)


class AntMazeVec:
    """A batch of ANT-MAZE episodes stepped together, for rollouts.

    Every call steps all episodes; the caller counts steps against `max_episode_steps` (this class
    never truncates, and nothing terminates an episode).

    How it steps, the fastest single-core option measured (20 episodes with a 20 x 256 x 256
    BatchedActors inference between env steps, as in a rollout; env steps per CPU second, the
    machine shared with other work): one `MjModel` and ONE scratch `MjData`; each episode is a
    `STEP_STATE` vector, loaded with ``mj_setState``, stepped with ``mj_step(model, data,
    nstep=FRAME_SKIP)`` and saved with ``mj_getState``. One `MjData` per episode gives the same
    numbers bit for bit but was about 2% slower (median of 12 interleaved 200-step rollouts: 3006
    against 3076 steps/s; it was faster in 3 of the 12 pairs), presumably as its 20 working sets
    compete for the cache with each other and with the policy's weights; it also takes three
    times the memory (15 against 5 MiB resident for 20 episodes).
    ``mujoco.rollout`` single-threaded measured the same as this within noise, and it does not
    hand back the solver's warmstart, so its trajectories drift from `AntMazeEnv`'s (by 1e-3 in
    300 steps); its threads would not help a worker that owns one core. Physics is about 90% of a
    rollout's time either way.

    Args:
        num_envs: number of episodes in the batch.
        max_episode_steps: episode length (3000, the spec's; shorter for quick runs).
    """

    obs_dim = OBS_DIM
    action_dim = ACTION_DIM
    outcome_dim = OUTCOME_DIM
    max_episode_steps = MAX_EPISODE_STEPS  # the default; an instance may set a shorter one

    def __init__(self, num_envs: int, max_episode_steps: int = MAX_EPISODE_STEPS) -> None:
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.num_envs = num_envs
        self.max_episode_steps = _check_max_steps(max_episode_steps)
        self.model = build_model()
        self._data = mujoco.MjData(self.model)
        self._ctrl = self._data.ctrl  # a view, taken once
        self._states = np.zeros((num_envs, mujoco.mj_stateSize(self.model, STEP_STATE)))
        self._diff = np.empty((num_envs, 2))

    def reset(self, rng: Starts) -> np.ndarray:
        """Draws a start for every episode (`sample_start`).

        Args:
            rng: the generator to draw the starts from, or ``(generator, count)`` segments of
                rows (:func:`qdray.envs.starts.draw_starts`).

        Returns:
            Observations, `(num_envs, 29)` float32.
        """
        qpos, qvel = draw_starts(sample_start, rng, self.num_envs)
        for i, state in enumerate(self._states):
            reset_data(self.model, self._data, qpos[i], qvel[i])
            mujoco.mj_getState(self.model, self._data, state, STEP_STATE)
        return self._observe()

    def _observe(self) -> np.ndarray:
        obs = np.empty((self.num_envs, OBS_DIM), np.float32)
        return observe(self._states[:, _QPOS], self._states[:, _QVEL], obs)

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Steps every episode once (`FRAME_SKIP` physics steps).

        Args:
            actions: `(num_envs, 8)`; MuJoCo clamps them to the control range.

        Returns:
            next_obs `(num_envs, 29)` float32, reward `(num_envs,)` float64, terminated
            `(num_envs,)` bool (all False), outcome `(num_envs, 2)` float64 (the torso's x, y).
            All are fresh arrays the caller may keep.
        """
        actions = np.asarray(actions)
        if actions.shape != (self.num_envs, ACTION_DIM):
            raise ValueError(
                f"actions must have shape {(self.num_envs, ACTION_DIM)}, got {actions.shape}"
            )
        model, data, ctrl = self.model, self._data, self._ctrl
        for state, action in zip(self._states, actions, strict=True):
            mujoco.mj_setState(model, data, state, STEP_STATE)
            ctrl[:] = action
            mujoco.mj_step(model, data, nstep=FRAME_SKIP)
            mujoco.mj_getState(model, data, state, STEP_STATE)
        outcome = self._states[:, _QPOS][:, :2].copy()
        # goal_distance without its temporaries: the same operations, so the same numbers.
        diff = np.subtract(outcome, GOAL, out=self._diff)
        reward = np.sqrt(np.einsum("ij,ij->i", diff, diff))
        np.negative(reward, out=reward)
        return self._observe(), reward, np.zeros(self.num_envs, bool), outcome

    def state(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Copies of episode `i`'s qpos `(15,)` and qvel `(14,)`."""
        return self._states[i, _QPOS].copy(), self._states[i, _QVEL].copy()
