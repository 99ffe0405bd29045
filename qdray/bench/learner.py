"""Speed of the population learner and of batched inference, on one CPU thread.

``bench_learner`` times one population gradient step of :class:`qdray.td3.PopulationLearner` for
the paper's two network shapes and, as the baseline, Stable-Baselines3's TD3 doing the same N
actors' steps one after the other (what N independent TD3 agents would cost). ``bench_actors``
times :meth:`qdray.td3.BatchedActors.act`, the per-env-step inference of a rollout.

Timing: the clock runs over ``update`` / ``train`` calls of two gradient steps each (so each call
holds one delayed actor step, with policy_delay 2); ``ms_per_step`` is the median over calls of
the call's time / 2. The learners are timed in turn, round by round, so that a drift of the
machine's speed during the run falls on all of them. Batches are random and built before the
clock starts (SB3 samples its own from its replay buffer inside ``train``, which is part of its
time).

Work: besides the times, each row counts the floating-point operations of the matrix products
in one gradient step (``gflop_per_step``, by torch's ``FlopCounterMode``, one untimed call after
the clock stops) and times one large single-thread matrix product of the shape's widths
(``sgemm_gflops``, the rate the machine reaches on that kind of work). Their quotient bounds what
vectorisation can give: ``speedup_bound`` is the speedup the learner would reach if all its
multiply-adds ran at that rate and nothing else cost time.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from qdray import memory, td3
from qdray.td3 import (
    DIVERSITY,
    QUALITY,
    BatchedActors,
    PopulationLearner,
    TD3Config,
    init_actor_params,
)

_STEPS_PER_CALL = 2  # one critic step without and one with the delayed actor step


@dataclass(frozen=True)
class Shape:
    """A benchmark problem: population and network sizes (the paper's Table 3)."""

    n_actors: int
    obs_dim: int
    action_dim: int
    hidden: tuple[int, ...]
    batch_size: int = 256


SHAPES = {
    "point_maze": Shape(n_actors=4, obs_dim=2, action_dim=2, hidden=(64, 32)),
    "ant_maze": Shape(n_actors=20, obs_dim=29, action_dim=8, hidden=(256, 256)),
}


def _median_seconds(call: Callable[[], object], calls: int, warmup: int) -> float:
    for _ in range(warmup):
        call()
    times = []
    for _ in range(calls):
        start = time.perf_counter()
        call()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def _init_params(shape: Shape) -> np.ndarray:
    gen = torch.Generator().manual_seed(0)
    return init_actor_params(shape.n_actors, shape.obs_dim, shape.action_dim, shape.hidden, gen)


def _matmul_gflop(call: Callable[[], object]) -> float:
    """GFLOP (two per multiply-add) of the matrix products ``call`` runs. torch's FlopCounterMode
    has no entry for the in-place ``baddbmm_`` (the critic's action part), for the
    matrix-vector products (its value head on large layers) nor for the outer products written
    as broadcast multiplies (the value heads' input gradient), so they are added."""
    from torch.utils.flop_counter import FlopCounterMode, bmm_flop

    def baddbmm_inplace(_self, a, b, *_args, out_shape=None, **_kwargs) -> int:
        return bmm_flop(a, b)

    def mv(mat, _vec, *_args, out_shape=None, **_kwargs) -> int:
        return 2 * mat[0] * mat[1]

    def addmv(_self, mat, vec, *args, out_shape=None, **kwargs) -> int:
        return mv(mat, vec)

    def outer(a, b, *_args, out_shape=None, **_kwargs) -> int:
        # The value heads' input gradient, an outer product (C, R, 1) x (C, 1, k) written as
        # a broadcast multiply: a matrix product with one term per sum. Other multiplies are
        # elementwise work and are not counted.
        if isinstance(a, list | tuple) and isinstance(b, list | tuple) and len(a) == len(b) == 3:
            if a[2] == 1 and b[1] == 1 and a[1] > 1 and b[2] > 1:
                return 2 * a[0] * a[1] * b[2]
        return 0

    extra = {
        torch.ops.aten.baddbmm_: baddbmm_inplace,
        torch.ops.aten.mv: mv,
        torch.ops.aten.mul: outer,
    }
    with FlopCounterMode(
        display=False, custom_mapping={**extra, torch.ops.aten.addmv: addmv}
    ) as counter:
        call()
    return counter.get_total_flops() / 1e9


def _sgemm_gflops(shape: Shape, repeats: int = 30) -> float:
    """GFLOP/s of one large single-thread matrix product with the shape's hidden widths: the
    critic's hidden layer over 10 batches of rows (the per-actor critic of 10 actors), best of 3."""
    gen = torch.Generator().manual_seed(0)
    a = torch.randn(10 * shape.batch_size, shape.hidden[0], generator=gen)
    b = torch.randn(shape.hidden[0], shape.hidden[-1], generator=gen)
    flop = 2 * a.shape[0] * a.shape[1] * b.shape[1]
    a @ b
    best = float("inf")
    for _ in range(3):
        start = time.perf_counter()
        for _ in range(repeats):
            a @ b
        best = min(best, (time.perf_counter() - start) / repeats)
    return flop / best / 1e9


def _random_batch(shape: Shape, lead: tuple[int, ...]) -> tuple[np.ndarray, ...]:
    """Random (obs, actions, rewards, novelty, next obs, terminated) of leading shape ``lead``, as
    the learner's ``update`` takes them: built before the clock starts."""
    rng = np.random.default_rng(0)
    return (
        rng.normal(size=(*lead, shape.obs_dim)).astype(np.float32),
        rng.uniform(-1, 1, (*lead, shape.action_dim)).astype(np.float32),
        rng.normal(size=lead).astype(np.float32),
        rng.random(lead).astype(np.float32),
        rng.normal(size=(*lead, shape.obs_dim)).astype(np.float32),
        rng.random(lead) < 0.01,
    )


def _ours_call(shape: Shape, device: str = "cpu", batch_mode: str = "per_actor") -> Callable:
    """One ``update`` call of qdray's learner (two population gradient steps) on a fixed batch."""
    cfg = TD3Config(
        actor_hidden=shape.hidden,
        critic_hidden=shape.hidden,
        batch_size=shape.batch_size,
        batch_mode=batch_mode,
    )
    learner = PopulationLearner(
        cfg,
        shape.obs_dim,
        shape.action_dim,
        shape.n_actors,
        (QUALITY, DIVERSITY),
        seed=0,
        device=device,
    )
    params = _init_params(shape)
    roles = np.repeat([QUALITY, DIVERSITY], shape.n_actors // 2)
    learner.set_generation(params, roles)
    g, b = _STEPS_PER_CALL, shape.batch_size
    # One batch per actor and step (Algorithm 2), or one a step shared by all.
    batch = _random_batch(shape, (g, shape.n_actors, b) if batch_mode == "per_actor" else (g, b))
    return lambda: learner.update(*batch)


def _sb3_call(shape: Shape) -> Callable:
    """One ``train`` call (two gradient steps) of an SB3 TD3 agent (one actor, twin critic) with
    the same networks and batch size, on batches it samples from a filled replay buffer."""
    import gymnasium as gym
    from stable_baselines3 import TD3
    from stable_baselines3.common.logger import Logger

    class _BoxEnv(gym.Env):
        observation_space = gym.spaces.Box(-1.0, 1.0, (shape.obs_dim,), np.float32)
        action_space = gym.spaces.Box(-1.0, 1.0, (shape.action_dim,), np.float32)

        def reset(self, *, seed=None, options=None):
            return np.zeros(shape.obs_dim, np.float32), {}

        def step(self, action):
            return np.zeros(shape.obs_dim, np.float32), 0.0, False, False, {}

    size = 10_000
    model = TD3(
        "MlpPolicy",
        _BoxEnv(),
        buffer_size=size,
        batch_size=shape.batch_size,
        policy_kwargs={"net_arch": list(shape.hidden)},
        device="cpu",
        seed=0,
    )
    # A logger with no outputs and no folder (SB3's configure() makes a folder in /tmp each call).
    model.set_logger(Logger(folder=None, output_formats=[]))
    buffer, rng = model.replay_buffer, np.random.default_rng(0)
    buffer.observations[:] = rng.normal(size=buffer.observations.shape)
    buffer.next_observations[:] = rng.normal(size=buffer.next_observations.shape)
    buffer.actions[:] = rng.uniform(-1, 1, buffer.actions.shape)
    buffer.rewards[:] = rng.normal(size=buffer.rewards.shape)
    buffer.dones[:] = rng.random(buffer.dones.shape) < 0.01
    buffer.full = True

    def train() -> None:
        model.train(gradient_steps=_STEPS_PER_CALL, batch_size=shape.batch_size)

    return train


def _interleaved_ms_per_step(
    calls: dict[str, Callable], steps: int, warmup: int, rounds: int
) -> dict[str, float]:
    """Median ms per gradient step of each call (two steps a call), timed in ``rounds`` rounds
    that each time every call in turn, so that a machine that slows down or speeds up while the
    benchmark runs moves them all alike; the median is over all the timed calls of each."""
    per_round = max(1, steps // _STEPS_PER_CALL // rounds)
    for call in calls.values():
        for _ in range(max(1, warmup // _STEPS_PER_CALL)):
            call()
    times: dict[str, list[float]] = {name: [] for name in calls}
    for _ in range(rounds):
        for name, call in calls.items():
            for _ in range(per_round):
                start = time.perf_counter()
                call()
                times[name].append(time.perf_counter() - start)
    return {name: 1e3 * statistics.median(t) / _STEPS_PER_CALL for name, t in times.items()}


def _sb3_available() -> bool:
    try:
        import stable_baselines3  # noqa: F401
    except ImportError:
        return False
    return True


def _one_thread(run: Callable[[], dict]) -> dict:
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return run()
    finally:
        torch.set_num_threads(threads)


def bench_learner(
    steps: int = 200,
    warmup: int = 20,
    baseline: bool = True,
    device: str = "cpu",
    rounds: int = 5,
    keep_freed_memory: bool = True,
) -> dict:
    """Median ms per population gradient step (QD-TD3, roles half/half), one CPU thread.

    Args:
        device: where qdray's learner runs (``"cuda"`` on a GPU machine; each call's returned
            losses synchronise it, so the clock sees the GPU's work). SB3 stays on the CPU.
        steps: timed gradient steps per shape and learner (in calls of two steps).
        warmup: untimed gradient steps before the clock starts.
        baseline: also time SB3's TD3 (if stable_baselines3 is installed).
        rounds: the timed calls are split into this many rounds, each timing qdray's learner in
            both batch modes and SB3 in turn (:func:`_interleaved_ms_per_step`).
        keep_freed_memory: set this process's malloc as a run's learner has it
            (:func:`qdray.memory.keep_freed_memory`, ``runtime.keep_freed_memory``); SB3, timed in
            the same process, runs under the same settings. False leaves glibc's defaults (the
            settings cannot be undone within a process: compare in two processes).

    Both batch modes are timed: ``per_actor`` (Algorithm 2, the default: each actor its own
    batch, like N independent SB3 agents each sampling its own) and ``shared`` (one batch a
    step for the whole population, the knob).

    Returns:
        ``{"point_maze": {...}, "ant_maze": {...}}`` with ``ms_per_step`` (per-actor batches),
        ``ms_per_step_shared``, the shape, ``keep_freed_memory`` (whether the malloc settings
        were in force), and, with the baseline, ``sb3_ms_per_step`` (one SB3
        agent), ``sb3_population_ms_per_step`` (N × that: the N actors' TD3 steps one after
        the other), ``speedup`` (= sb3_population / ours, per-actor batches) and
        ``speedup_shared``. The work (module docstring): ``gflop_per_step``,
        ``gflop_per_step_shared``, ``gflops`` (per-actor, reached), ``sgemm_gflops``, and with the
        baseline ``sb3_population_gflop_per_step``, ``sb3_gflops`` and, for a learner on the
        CPU, ``speedup_bound`` (SB3 × N's time over the per-actor step's GFLOP at
        ``sgemm_gflops``).
    """

    malloc_kept = keep_freed_memory and memory.keep_freed_memory()

    def run() -> dict:
        results = {}
        for name, shape in SHAPES.items():
            calls = {
                "per_actor": _ours_call(shape, device, "per_actor"),
                "shared": _ours_call(shape, device, "shared"),
            }
            with_sb3 = baseline and _sb3_available()
            if with_sb3:
                calls["sb3"] = _sb3_call(shape)
            ms = _interleaved_ms_per_step(calls, steps, warmup, rounds)
            gflop = {k: _matmul_gflop(call) / _STEPS_PER_CALL for k, call in calls.items()}
            ours, shared, sgemm = ms["per_actor"], ms["shared"], _sgemm_gflops(shape)
            row = {
                "ms_per_step": ours,
                "ms_per_step_shared": shared,
                "gflop_per_step": gflop["per_actor"],
                "gflop_per_step_shared": gflop["shared"],
                "gflops": gflop["per_actor"] / ours * 1e3,
                "sgemm_gflops": sgemm,
                "device": device,
                "n_actors": shape.n_actors,
                "obs_dim": shape.obs_dim,
                "action_dim": shape.action_dim,
                "hidden": list(shape.hidden),
                "batch_size": shape.batch_size,
                "keep_freed_memory": malloc_kept,
            }
            if with_sb3:
                sb3, sb3_gflop = ms["sb3"], gflop["sb3"]
                row["sb3_ms_per_step"] = sb3
                row["sb3_population_ms_per_step"] = shape.n_actors * sb3
                row["sb3_population_gflop_per_step"] = shape.n_actors * sb3_gflop
                row["sb3_gflops"] = sb3_gflop / sb3 * 1e3
                row["speedup"] = shape.n_actors * sb3 / ours
                row["speedup_shared"] = shape.n_actors * sb3 / shared
                if device == "cpu":  # the bound is the CPU matmul's, for a learner on the CPU
                    row["speedup_bound"] = shape.n_actors * sb3 / (gflop["per_actor"] / sgemm * 1e3)
            results[name] = row
        return results

    return _one_thread(run)


def bench_actors(calls: int = 2000, warmup: int = 200) -> dict:
    """Median µs per :meth:`BatchedActors.act` call (n actors, one observation each), one thread.

    Returns:
        ``{"point_maze": {"us_per_call": ...}, "ant_maze": {"us_per_call": ...}}``.
    """

    def run() -> dict:
        results = {}
        for name, shape in SHAPES.items():
            params = _init_params(shape)
            actors = BatchedActors(params, shape.obs_dim, shape.action_dim, shape.hidden)
            obs = np.random.default_rng(0).normal(size=(shape.n_actors, shape.obs_dim))
            obs = obs.astype(np.float32)
            seconds = _median_seconds(lambda a=actors, o=obs: a.act(o), calls, warmup)
            results[name] = {"us_per_call": 1e6 * seconds, "n_actors": shape.n_actors}
        return results

    return _one_thread(run)


class _SteppedAdam(torch.optim.Adam):
    """torch's fused Adam stepped through ``Optimizer.step``: the learner calls the kernel directly
    only for a plain ``torch.optim.Adam`` (``td3._adam_step``)."""


#: The optimisers ``bench_optimiser`` compares: torch's fused Adam with its kernel called directly
#: (qdray's), the same through ``Optimizer.step``, the multi-tensor ``foreach`` one and the
#: one-tensor-at-a-time loop, each on a network's flat buffer (``td3._FlatParams``).
OPTIMISERS = {
    "adam_fused": lambda params, lr: torch.optim.Adam([params.flat], lr=lr, fused=True),
    "adam_fused_step": lambda params, lr: _SteppedAdam([params.flat], lr=lr, fused=True),
    "adam_foreach": lambda params, lr: torch.optim.Adam([params.flat], lr=lr, foreach=True),
    "adam_for_loop": lambda params, lr: torch.optim.Adam([params.flat], lr=lr, foreach=False),
}


def _learner_with(shape: Shape, make_optimiser) -> tuple[PopulationLearner, tuple]:
    """A learner of ``shape`` whose Adams ``make_optimiser`` builds, and a batch of two steps."""
    default = td3._adam
    td3._adam = make_optimiser
    try:
        cfg = TD3Config(
            actor_hidden=shape.hidden, critic_hidden=shape.hidden, batch_size=shape.batch_size
        )
        learner = PopulationLearner(
            cfg, shape.obs_dim, shape.action_dim, shape.n_actors, (QUALITY, DIVERSITY), seed=0
        )
        # The actors' optimiser is built with each generation.
        roles = np.repeat([QUALITY, DIVERSITY], shape.n_actors // 2)
        learner.set_generation(_init_params(shape), roles)
    finally:
        td3._adam = default
    batch = _random_batch(shape, (_STEPS_PER_CALL, shape.n_actors, shape.batch_size))
    return learner, batch


def bench_optimiser(rounds: int = 7, calls: dict[str, int] | None = None) -> dict:
    """ms per population gradient step (per-actor batches, one thread) with each of
    :data:`OPTIMISERS`, the optimisers interleaved round by round so that a busy machine slows
    all of them alike; the median round, and its ratio to qdray's optimiser (``adam_fused``).

    Args:
        rounds: timed rounds; each times every optimiser once.
        calls: update calls (of two steps) per round and shape; default 150 on POINT-MAZE, 15 on
            ANT-MAZE.
    """
    calls = {"point_maze": 150, "ant_maze": 15, **(calls or {})}

    def run() -> dict:
        results = {}
        for name, shape in SHAPES.items():
            learners = {k: _learner_with(shape, make) for k, make in OPTIMISERS.items()}
            times: dict[str, list[float]] = {k: [] for k in OPTIMISERS}
            for learner, batch in learners.values():
                for _ in range(3):
                    learner.update(*batch)
            for _ in range(rounds):
                for k, (learner, batch) in learners.items():
                    start = time.perf_counter()
                    for _ in range(calls[name]):
                        learner.update(*batch)
                    seconds = time.perf_counter() - start
                    times[k].append(1e3 * seconds / calls[name] / _STEPS_PER_CALL)
            medians = {k: statistics.median(v) for k, v in times.items()}
            base = medians["adam_fused"]
            results[name] = {
                k: {"ms_per_step": m, "ratio_to_qdray": m / base} for k, m in medians.items()
            }
        return results

    return _one_thread(run)
