import warnings

import gymnasium
import mujoco
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

from qdray import envs
from qdray.envs import ant_maze
from qdray.envs.ant_maze import GOAL, INIT_QPOS, AntMazeEnv, AntMazeVec, build_model, build_spec
from qdray.rollout import rollout
from qdray.td3 import BatchedActors, init_actor_params

ANT_BODIES = slice(1, 14)  # torso, then the 12 leg bodies; body 14 is the static ballast


@pytest.fixture(scope="module")
def model():
    return build_model()


def test_masses_reproduce_settotalmass(model):
    # The spec gives "about 41.5" (ant) and "about 14.9" (torso), i.e. rounded to 0.1; the exact
    # values are 25755 * m / 566.40 with m the unscaled masses (0.9115 ant, 0.3279 torso): 41.449
    # and 14.910. A 0.06 tolerance accepts the spec's rounding and nothing else (the ballast's
    # density, the head or a missed body would each move the ant by more than 0.1).
    assert model.body(14).name == "ballast"
    assert model.body_mass.sum() == pytest.approx(ant_maze.TOTAL_MASS, rel=1e-12)
    assert model.body_mass[ANT_BODIES].sum() == pytest.approx(41.5, abs=0.06)
    assert model.body("torso").mass[0] == pytest.approx(14.9, abs=0.06)
    # The same model as the deprecated compiler attribute gives, derived quantities included.
    spec = build_spec()
    spec.compiler.settotalmass = ant_maze.TOTAL_MASS
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*settotalmass.*deprecated")
        reference = spec.compile()
    np.testing.assert_allclose(model.body_mass, reference.body_mass, rtol=1e-12)
    np.testing.assert_allclose(model.body_inertia, reference.body_inertia, rtol=1e-12)
    np.testing.assert_allclose(model.dof_invweight0, reference.dof_invweight0, rtol=1e-12)
    assert model.stat.meaninertia == pytest.approx(reference.stat.meaninertia, rel=1e-12)


def test_simulation_and_ant_as_in_gymnasium(model):
    assert (model.nq, model.nv, model.nu) == (15, 14, 8)
    assert model.opt.timestep == 0.005
    assert model.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4
    np.testing.assert_array_equal(model.qpos0, INIT_QPOS)
    np.testing.assert_array_equal(INIT_QPOS[:7], [-25, -25, 0.6, 1, 0, 0, 0])
    joints = [model.joint(model.actuator_trnid[i, 0]).name for i in range(model.nu)]
    assert tuple(joints) == ant_maze.ACTUATED_JOINTS
    assert joints == [
        "hip_4",
        "ankle_4",
        "hip_1",
        "ankle_1",
        "hip_2",
        "ankle_2",
        "hip_3",
        "ankle_3",
    ]
    np.testing.assert_array_equal(model.actuator_gear[:, 0], 150.0)
    np.testing.assert_array_equal(model.actuator_ctrlrange, [[-1.0, 1.0]] * 8)
    assert model.actuator_ctrllimited.all()
    hinges = range(1, model.njnt)
    np.testing.assert_array_equal(model.dof_armature[6:], 1.0)
    np.testing.assert_array_equal(model.dof_damping[6:], 1.0)
    np.testing.assert_array_equal(model.dof_armature[:6], 0.0)
    ranges = {model.joint(j).name: np.degrees(model.jnt_range[j]) for j in hinges}
    for leg in (1, 2, 3, 4):
        np.testing.assert_allclose(ranges[f"hip_{leg}"], [-30, 30])
    for leg in (1, 4):
        np.testing.assert_allclose(ranges[f"ankle_{leg}"], [30, 70])
    for leg in (2, 3):
        np.testing.assert_allclose(ranges[f"ankle_{leg}"], [-70, -30])
    torso = model.body("torso").id
    ant_geoms = [g for g in range(model.ngeom) if 1 <= model.geom_bodyid[g] <= 13]
    assert len(ant_geoms) == 14  # torso, head and 12 capsules
    np.testing.assert_array_equal(model.geom_friction[ant_geoms], [[1.0, 0.5, 0.5]] * 14)
    np.testing.assert_array_equal(model.geom_margin[ant_geoms], 0.01)
    np.testing.assert_array_equal(model.geom_conaffinity[ant_geoms], 0)  # no self-collision
    head = model.geom("head")
    assert head.bodyid[0] == torso and head.type[0] == mujoco.mjtGeom.mjGEOM_SPHERE
    np.testing.assert_allclose(head.size[0], 0.25)
    np.testing.assert_allclose(head.pos, [0.4, 0.0, 0.25])
    np.testing.assert_allclose(model.geom("torso_geom").size[0], 0.25)


def _box(model, name):
    geom = model.geom(name)
    assert geom.type[0] == mujoco.mjtGeom.mjGEOM_BOX and geom.bodyid[0] == 0
    return geom.pos, geom.size


def test_maze_geometry(model):
    expected = {
        "border_north": ((5, 40), (35, 0.3)),
        "border_south": ((5, -30), (35, 0.3)),
        "border_east": ((40, 5), (0.3, 35)),
        "border_west": ((-30, 5), (0.3, 35)),
        "wall_a": ((-15, 20), (0.3, 17)),
        "wall_b": ((-3, -15), (13, 0.3)),
        "wall_c": ((10, -15), (0.3, 15)),
    }
    for name, (centre, half) in expected.items():
        pos, size = _box(model, name)
        np.testing.assert_allclose(pos, [*centre, 0.0])
        np.testing.assert_allclose(size, [*half, 2.0])  # z from -2 to 2
        assert model.geom(name).conaffinity[0] == 1 and model.geom(name).contype[0] == 1
    # The walls as the spec describes them, and as ENVS draws them.
    np.testing.assert_allclose(
        ant_maze.WALLS, [(-15.3, -14.7, 3, 37), (-16, 10, -15.3, -14.7), (9.7, 10.3, -30, 0)]
    )
    floor = model.geom("floor")
    assert floor.type[0] == mujoco.mjtGeom.mjGEOM_PLANE and floor.conaffinity[0] == 1
    np.testing.assert_allclose(floor.pos, [5, 5, 0])
    np.testing.assert_allclose(floor.size[:2], [35, 35])
    pos, size = _box(model, "goal")
    np.testing.assert_allclose(pos, [35, -25, 3])
    np.testing.assert_allclose(size[:2], [5, 5])
    assert (model.geom("goal").contype[0], model.geom("goal").conaffinity[0]) == (0, 0)
    ballast = model.body("ballast")
    assert ballast.jntnum[0] == 0 and ballast.parentid[0] == 0
    np.testing.assert_allclose(ballast.pos, [0, 0, 100])
    geom = model.geom("ballast_geom")
    assert geom.type[0] == mujoco.mjtGeom.mjGEOM_ELLIPSOID and geom.conaffinity[0] == 1
    np.testing.assert_allclose(geom.size, [3, 3, 3])


def _contact_geoms(model, qpos):
    data = mujoco.MjData(model)
    data.qpos[:] = qpos
    mujoco.mj_forward(model, data)
    return {model.geom(int(g)).name for c in data.contact[: data.ncon] for g in c.geom}


def test_walls_collide_with_the_ant_and_the_goal_marker_does_not(model):
    # Torso pushed into wall C's west face (x = 9.7), then into the goal marker at z = 3.
    assert "wall_c" in _contact_geoms(model, np.r_[9.6, -25, 0.6, INIT_QPOS[3:]])
    assert "wall_b" in _contact_geoms(model, np.r_[0, -15.4, 0.6, INIT_QPOS[3:]])
    assert _contact_geoms(model, np.r_[35, -25, 3.0, INIT_QPOS[3:]]) == set()


def test_observation_layout_and_reward():
    env = AntMazeEnv()
    obs, info = env.reset(seed=3)
    rng = np.random.default_rng(0)
    for _ in range(5):
        obs, reward, terminated, truncated, info = env.step(rng.uniform(-1, 1, 8))
    qpos, qvel = env.data.qpos, env.data.qvel
    assert obs.dtype == np.float32 and obs.shape == (29,)
    np.testing.assert_array_equal(obs[:2], ((qpos[:2] - 5) / 70).astype(np.float32))
    np.testing.assert_array_equal(obs[2:15], qpos[2:].astype(np.float32))
    np.testing.assert_array_equal(obs[15:], qvel.astype(np.float32))
    np.testing.assert_array_equal(info["outcome"], qpos[:2])
    assert reward == pytest.approx(-np.linalg.norm(qpos[:2] - GOAL), rel=1e-15)
    assert reward == pytest.approx(-60.0, abs=0.5)  # the start is 60 from the goal
    assert not terminated and not truncated


def test_reset_noise_ranges():
    qpos, qvel = ant_maze.sample_start(np.random.default_rng(0), 2000)
    noise = qpos - INIT_QPOS
    assert np.all(np.abs(noise) <= 0.1)
    # Every coordinate, quaternion included, is actually spread over the whole range.
    assert np.all(noise.min(axis=0) < -0.095) and np.all(noise.max(axis=0) > 0.095)
    # 0.1 N(0, 1): with 2000 draws per coordinate the std is within 0.1 +- 0.01 (6 sigma).
    np.testing.assert_allclose(qvel.std(axis=0), 0.1, atol=0.01)
    np.testing.assert_allclose(qvel.mean(axis=0), 0.0, atol=0.015)
    # The env starts from such states.
    env = AntMazeEnv()
    starts = np.array([env.reset(seed=s)[1]["outcome"] for s in range(50)])
    assert np.all(np.abs(starts - (-25.0)) <= 0.1) and starts.std() > 0.03
    # reset(seed=s) draws with gymnasium's generator for s, which is numpy's default_rng(s).
    drawn = ant_maze.sample_start(np.random.default_rng(49), 1)
    np.testing.assert_array_equal(env.data.qpos, drawn[0][0])
    np.testing.assert_array_equal(env.data.qvel, drawn[1][0])
    env.reset(options={"qpos": qpos[0], "qvel": qvel[0]})
    np.testing.assert_array_equal(env.data.qpos, qpos[0])
    np.testing.assert_array_equal(env.data.qvel, qvel[0])


def test_check_env_passes():
    with warnings.catch_warnings():
        # Gymnasium warns about unbounded Box spaces, as for its own MuJoCo envs.
        warnings.filterwarnings("ignore", message=".*infinity.*")
        check_env(AntMazeEnv(), skip_render_check=True)


def test_registered_env_truncates_and_never_terminates():
    env = gymnasium.make(envs.ANT_MAZE_ID, max_episode_steps=4)
    env.reset(seed=0)
    flags = [env.step(env.action_space.sample())[2:4] for _ in range(4)]
    assert flags == [(False, False)] * 3 + [(False, True)]
    assert AntMazeEnv().max_episode_steps == 3000


def test_env_info():
    info = envs.ENVS[envs.ANT_MAZE_ID]
    assert (info.obs_dim, info.action_dim, info.outcome_dim) == (29, 8, 2)
    assert info.max_episode_steps == 3000
    assert info.outcome_bounds == ((-30, 40), (-30, 40))
    assert info.goal == (35.0, -25.0, 5.0)
    assert info.walls == ant_maze.WALLS
    vec = envs.make_vec(envs.ANT_MAZE_ID, 2, max_episode_steps=7)
    assert isinstance(vec, AntMazeVec) and vec.num_envs == 2 and vec.max_episode_steps == 7


def test_random_policy_stays_near_the_start():
    # The spec: a random policy moves the heavy ant less than one unit in a full 3000-step
    # episode (about 1 s per episode here, so three episodes stepped together).
    n = 3
    vec = AntMazeVec(n)
    rng = np.random.default_rng(0)
    obs = vec.reset(rng)
    start = obs[:, :2].astype(np.float64) * 70 + 5
    for _ in range(vec.max_episode_steps):
        _, _, _, outcome = vec.step(rng.uniform(-1, 1, (n, 8)))
    assert np.all(np.linalg.norm(outcome - start, axis=1) < 1.0)


def test_vec_matches_env_step_for_step():
    n, steps = 3, 100
    rng = np.random.default_rng(1)
    vec = AntMazeVec(n, max_episode_steps=steps)
    vec_obs = vec.reset(np.random.default_rng(7))
    qpos, qvel = ant_maze.sample_start(np.random.default_rng(7), n)
    actions = rng.uniform(-1.2, 1.2, (steps, n, 8))  # beyond the range: MuJoCo clamps
    singles = [AntMazeEnv(max_episode_steps=steps) for _ in range(n)]
    for i, env in enumerate(singles):
        obs, _ = env.reset(options={"qpos": qpos[i], "qvel": qvel[i]})
        np.testing.assert_array_equal(vec_obs[i], obs)
    for t in range(steps):
        next_obs, reward, terminated, outcome = vec.step(actions[t])
        assert next_obs.dtype == np.float32 and reward.dtype == np.float64
        assert terminated.dtype == bool and not terminated.any()
        np.testing.assert_array_equal(reward, -np.linalg.norm(outcome - GOAL, axis=1))
        for i, env in enumerate(singles):
            obs, r, term, trunc, info = env.step(actions[t, i])
            np.testing.assert_array_equal(next_obs[i], obs)
            assert reward[i] == r and not term and trunc == (t == steps - 1)
            np.testing.assert_array_equal(outcome[i], info["outcome"])
    for i, env in enumerate(singles):
        qpos_i, qvel_i = vec.state(i)
        np.testing.assert_array_equal(qpos_i, env.data.qpos)
        np.testing.assert_array_equal(qvel_i, env.data.qvel)


def test_vec_returns_fresh_arrays():
    vec = AntMazeVec(2)
    first = vec.reset(np.random.default_rng(0))
    a = vec.step(np.zeros((2, 8)))
    kept = [x.copy() for x in a]
    b = vec.step(np.ones((2, 8)))
    for x, y, z in zip(a, kept, b, strict=True):
        np.testing.assert_array_equal(x, y)
        assert not np.shares_memory(x, z)
    assert not np.shares_memory(first, a[0])


def test_bad_input():
    with pytest.raises(ValueError, match="num_envs"):
        AntMazeVec(0)
    with pytest.raises(ValueError, match="max_episode_steps"):
        AntMazeVec(1, max_episode_steps=0)
    vec = AntMazeVec(2)
    vec.reset(np.random.default_rng(0))
    with pytest.raises(ValueError, match="shape"):
        vec.step(np.zeros((2, 2)))
    env = AntMazeEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(3))
    with pytest.raises(ValueError, match="qpos"):
        env.reset(options={"qpos": INIT_QPOS})


def test_rollout_with_batched_actors():
    n, horizon, hidden = 3, 20, (256, 256)
    vec = envs.make_vec(envs.ANT_MAZE_ID, n, max_episode_steps=horizon)
    params = init_actor_params(n, 29, 8, hidden, torch.Generator().manual_seed(0))
    episodes = rollout(
        vec, BatchedActors(params, 29, 8, hidden), np.random.default_rng(0), 0.3, 0.99
    )
    np.testing.assert_array_equal(episodes.lengths, horizon)
    assert episodes.obs.shape == (n * horizon, 29) and episodes.actions.shape == (n * horizon, 8)
    assert not episodes.terminated.any() and not episodes.reached_goal.any()
    np.testing.assert_array_equal(
        episodes.rewards, -np.linalg.norm(episodes.outcomes - GOAL, axis=1)
    )
    # Each episode's next observation holds the outcome, normalised.
    np.testing.assert_allclose(
        episodes.next_obs[:, :2], (episodes.outcomes - 5) / 70, rtol=1e-6, atol=1e-7
    )
    np.testing.assert_array_equal(
        episodes.final_outcomes, episodes.outcomes.reshape(n, horizon, 2)[:, -1]
    )
    assert np.all(np.linalg.norm(episodes.final_outcomes - (-25.0), axis=1) < 1.0)
