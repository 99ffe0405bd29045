"""Speed of ANT-MAZE rollouts on one core, against raw MuJoCo stepping.

``bench_rollout`` times, in one run and interleaved repeat by repeat (so both see the same
background load):

- raw: one ``MjData`` of the ANT-MAZE model stepped with ``mj_step(model, data,
  nstep=FRAME_SKIP)`` for ``horizon`` env steps with random controls, the physics alone;
- worker: what a policy worker does for one generation, ``qdray.rollout.rollout`` of an
  ``AntMazeVec(n_envs)`` driven by ``BatchedActors`` of ``n_envs`` fresh actors (256, 256 hidden
  units), with AR(1) exploration noise (std 0.5, correlation 0.9; what the noise costs does not
  depend on its size), torch on one thread.

Both are counted in env steps per second of the process's CPU time (``time.process_time``): the
benchmark runs on one core, and CPU time is much less disturbed than wall time when other
processes share the machine (wall-clock rates are reported too). ``ratio`` = worker / raw is the
share of the core a worker spends on physics. The worker's time is also split into policy
inference (``BatchedActors.act``), env stepping (``AntMazeVec.step``) and the rest of the rollout
loop (noise, buffers), measured by thin timing proxies around the actors and the env (two clock
reads per call, about a microsecond against milliseconds of physics per step).
"""

from __future__ import annotations

import time
from typing import Any

import mujoco
import numpy as np
import torch

from qdray.envs import ant_maze
from qdray.envs.ant_maze import ACTION_DIM, FRAME_SKIP, OBS_DIM, AntMazeVec
from qdray.rollout import rollout
from qdray.td3 import BatchedActors, init_actor_params

HIDDEN = (256, 256)


class _Timed:
    """Delegates to ``inner`` and adds the time spent in ``inner.<method>`` to ``seconds``."""

    def __init__(self, inner: Any, method: str) -> None:
        self._inner, self.seconds = inner, 0.0
        call = getattr(inner, method)

        def timed(*args: Any) -> Any:
            start = time.process_time()
            try:
                return call(*args)
            finally:
                self.seconds += time.process_time() - start

        setattr(self, method, timed)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)


def _raw_seconds(
    model: mujoco.MjModel, horizon: int, rng: np.random.Generator
) -> tuple[float, float]:
    """CPU and wall seconds for `horizon` env steps of one MjData with random controls."""
    data = mujoco.MjData(model)
    qpos, qvel = ant_maze.sample_start(rng, 1)
    ant_maze.reset_data(model, data, qpos[0], qvel[0])
    controls = rng.uniform(-1.0, 1.0, (horizon, ACTION_DIM))
    ctrl = data.ctrl
    cpu, wall = time.process_time(), time.perf_counter()
    for control in controls:
        ctrl[:] = control
        mujoco.mj_step(model, data, nstep=FRAME_SKIP)
    return time.process_time() - cpu, time.perf_counter() - wall


def bench_rollout(
    n_envs: int = 20,
    horizon: int = ant_maze.MAX_EPISODE_STEPS,
    repeats: int = 3,
    action_noise: float = 0.5,
    noise_correlation: float = 0.9,
    seed: int = 0,
) -> dict[str, Any]:
    """Raw MuJoCo speed and a worker's rollout speed on ANT-MAZE, in env steps/s on one core.

    Args:
        n_envs: actors of the generation, one episode each (20: an ANT-MAZE generation).
        horizon: steps per episode (3000, the full episode; shorter for a quick look).
        repeats: raw and worker runs, interleaved; the best of each is reported, as the least
            disturbed by other processes, with every run's number for the spread.
        action_noise: std of the exploration noise of the worker's episodes.
        noise_correlation: its AR(1) correlation.
        seed: seeds the actors, the start states, the controls and the noise.

    Returns:
        A dict: ``raw_steps_per_s``, ``worker_steps_per_s`` (bests, per CPU second), ``ratio``
        (their quotient), ``*_all`` lists per repeat (CPU and wall clock), ``ratio_all`` (per
        repeat), the settings, and the split of the best worker run (CPU time):
        ``policy_ms_per_step``, ``env_ms_per_step``, ``other_ms_per_step`` (per env step of the
        whole batch) and ``policy_fraction``, ``env_fraction``.
    """
    if n_envs < 1 or horizon < 1 or repeats < 1:
        raise ValueError(
            f"n_envs, horizon and repeats must be >= 1, got {n_envs}, {horizon}, {repeats}"
        )
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        model = ant_maze.build_model()
        params = init_actor_params(
            n_envs, OBS_DIM, ACTION_DIM, HIDDEN, torch.Generator().manual_seed(seed)
        )
        rng = np.random.default_rng(seed)
        raw, worker, raw_wall, worker_wall, splits = [], [], [], [], []
        for _ in range(repeats):
            cpu, wall = _raw_seconds(model, horizon, rng)
            raw.append(horizon / cpu)
            raw_wall.append(horizon / wall)
            env = _Timed(AntMazeVec(n_envs, max_episode_steps=horizon), "step")
            actors = _Timed(BatchedActors(params, OBS_DIM, ACTION_DIM, HIDDEN), "act")
            cpu, wall = time.process_time(), time.perf_counter()
            episodes = rollout(env, actors, rng, action_noise, 0.99, noise_correlation)
            cpu, wall = time.process_time() - cpu, time.perf_counter() - wall
            worker.append(episodes.env_steps / cpu)
            worker_wall.append(episodes.env_steps / wall)
            splits.append((cpu, actors.seconds, env.seconds))
    finally:
        torch.set_num_threads(threads)

    best = int(np.argmax(worker))
    seconds, policy, stepping = splits[best]
    per_step = 1e3 / horizon
    return {
        "n_envs": n_envs,
        "horizon": horizon,
        "repeats": repeats,
        "raw_steps_per_s": max(raw),
        "worker_steps_per_s": max(worker),
        "ratio": max(worker) / max(raw),
        "raw_steps_per_s_all": raw,
        "worker_steps_per_s_all": worker,
        "ratio_all": [w / r for w, r in zip(worker, raw, strict=True)],
        "raw_wall_steps_per_s_all": raw_wall,
        "worker_wall_steps_per_s_all": worker_wall,
        "worker_cpu_seconds": seconds,
        "policy_ms_per_step": policy * per_step,
        "env_ms_per_step": stepping * per_step,
        "other_ms_per_step": (seconds - policy - stepping) * per_step,
        "policy_fraction": policy / seconds,
        "env_fraction": stepping / seconds,
    }
