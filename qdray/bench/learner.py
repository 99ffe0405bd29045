"""Speed of the population learner and of batched inference, on one CPU thread.

``bench_learner`` times one population gradient step of :class:`qdray.td3.PopulationLearner` for
the paper's two network shapes: its step as ``runtime.learner_backend`` runs it (compiled where
it can be), the same step eagerly, optionally the learner of an earlier commit (``--against``),
and, as the baseline, Stable-Baselines3's TD3 doing the same N actors' steps one after the
other (what N independent TD3 agents would cost). ``bench_actors``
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


def _ours_call(
    shape: Shape,
    device: str = "cpu",
    batch_mode: str = "per_actor",
    backend: str = "eager",
    module=None,
) -> Callable:
    """One ``update`` call of a learner (two population gradient steps) on a fixed batch: qdray's
    with ``backend``, or with ``module`` the ``PopulationLearner`` of another version of
    ``qdray/td3.py`` (:func:`td3_at`). The call has the learner as its ``learner`` attribute."""
    module = module or td3
    cfg = module.TD3Config(
        actor_hidden=shape.hidden,
        critic_hidden=shape.hidden,
        batch_size=shape.batch_size,
        batch_mode=batch_mode,
    )
    options = {"backend": backend} if module is td3 else {}
    learner = module.PopulationLearner(
        cfg,
        shape.obs_dim,
        shape.action_dim,
        shape.n_actors,
        (QUALITY, DIVERSITY),
        seed=0,
        device=device,
        **options,
    )
    params = _init_params(shape)
    roles = np.repeat([QUALITY, DIVERSITY], shape.n_actors // 2)
    learner.set_generation(params, roles)
    g, b = _STEPS_PER_CALL, shape.batch_size
    # One batch per actor and step (Algorithm 2), or one a step shared by all.
    batch = _random_batch(shape, (g, shape.n_actors, b) if batch_mode == "per_actor" else (g, b))

    def call() -> dict:
        return learner.update(*batch)

    call.learner = learner
    return call


def td3_at(commit: str):
    """``qdray/td3.py`` as it was at ``commit`` (``git show``), imported as a module of its own:
    the learner of an earlier version, timed beside today's in one process (``--against``)."""
    import importlib.util
    import subprocess
    import sys
    import tempfile
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    source = subprocess.run(
        ["git", "show", f"{commit}:qdray/td3.py"],
        cwd=root,
        capture_output=True,
        text=True,
        check=False,
    )
    if source.returncode != 0:
        raise ValueError(f"--against {commit}: {source.stderr.strip() or 'git show failed'}")
    name = f"qdray_td3_{commit[:12]}"
    path = Path(tempfile.mkdtemp(prefix="qdray-td3-")) / f"{name}.py"
    path.write_text(source.stdout)
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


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


def _threads(run: Callable[[], dict], threads: int = 1) -> dict:
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        return run()
    finally:
        torch.set_num_threads(before)


def _one_thread(run: Callable[[], dict]) -> dict:
    return _threads(run, 1)


def bench_learner(
    steps: int = 200,
    warmup: int = 20,
    baseline: bool = True,
    device: str = "cpu",
    rounds: int = 5,
    keep_freed_memory: bool = True,
    backend: str = "auto",
    against: str | None = None,
    threads: int = 1,
) -> dict:
    """Median ms per population gradient step (QD-TD3, roles half/half), on ``threads`` CPU
    threads (one by default).

    Args:
        device: where qdray's learner runs (``"cuda"`` on a GPU machine; each call's returned
            losses synchronise it, so the clock sees the GPU's work). SB3 stays on the CPU.
        steps: timed gradient steps per shape and learner (in calls of two steps).
        warmup: untimed gradient steps before the clock starts (the compiled step's compile
            falls in them; its time is ``compile_s``).
        baseline: also time SB3's TD3 (if stable_baselines3 is installed).
        rounds: the timed calls are split into this many rounds, each timing every learner in
            turn (:func:`_interleaved_ms_per_step`).
        keep_freed_memory: set this process's malloc as a run's learner has it
            (:func:`qdray.memory.keep_freed_memory`, ``runtime.keep_freed_memory``); SB3, timed in
            the same process, runs under the same settings. False leaves glibc's defaults (the
            settings cannot be undone within a process: compare in two processes).
        backend: how qdray's step runs (``runtime.learner_backend``); the eager step is timed
            beside it when it is another.
        against: a git commit: its ``qdray/td3.py`` learner is timed beside today's (per-actor
            batches), e.g. the learner before the compiled step.
        threads: torch's intra-op threads for every learner (SB3's too).

    Both batch modes are timed: ``per_actor`` (Algorithm 2, the default: each actor its own
    batch, like N independent SB3 agents each sampling its own) and ``shared`` (one batch a
    step for the whole population, the knob).

    Returns:
        ``{"point_maze": {...}, "ant_maze": {...}}`` with ``ms_per_step`` (per-actor batches,
        ``backend``, resolved: ``backend``), ``ms_per_step_shared``, ``compile_s``;
        ``ms_per_step_eager`` and ``speedup_vs_eager`` where the backend is not eager;
        ``ms_per_step_against``, ``speedup_vs_against`` and ``against`` with a commit; the shape,
        ``threads``, ``keep_freed_memory``; with the baseline ``sb3_ms_per_step`` (one SB3
        agent), ``sb3_population_ms_per_step`` (N × that: the N actors' TD3 steps one after
        the other), ``speedup`` (= sb3_population / ours, per-actor batches) and
        ``speedup_shared``. The work (module docstring): ``gflop_per_step``,
        ``gflop_per_step_shared``, ``gflops`` (per-actor, reached), ``sgemm_gflops``, and with the
        baseline ``sb3_population_gflop_per_step``, ``sb3_gflops`` and, for a learner on the
        CPU, ``speedup_bound`` (SB3 × N's time over the per-actor step's GFLOP at
        ``sgemm_gflops``).
    """

    malloc_kept = keep_freed_memory and memory.keep_freed_memory()
    old = td3_at(against) if against else None

    def run() -> dict:
        results = {}
        for name, shape in SHAPES.items():
            calls = {
                "per_actor": _ours_call(shape, device, "per_actor", backend),
                "shared": _ours_call(shape, device, "shared", backend),
            }
            resolved = calls["per_actor"].learner.backend
            if resolved != "eager":
                calls["eager"] = _ours_call(shape, device, "per_actor", "eager")
            if old is not None:
                calls["against"] = _ours_call(shape, device, "per_actor", module=old)
            with_sb3 = baseline and _sb3_available()
            if with_sb3:
                calls["sb3"] = _sb3_call(shape)
            ms = _interleaved_ms_per_step(calls, steps, warmup, rounds)
            # The work, counted on the eager step (a compiled step's products are the same).
            counted = {"per_actor": _ours_call(shape, "cpu", "per_actor", "eager")}
            counted["shared"] = _ours_call(shape, "cpu", "shared", "eager")
            if with_sb3:
                counted["sb3"] = calls["sb3"]
            gflop = {k: _matmul_gflop(call) / _STEPS_PER_CALL for k, call in counted.items()}
            ours, shared, sgemm = ms["per_actor"], ms["shared"], _sgemm_gflops(shape)
            runner = calls["per_actor"].learner.runner
            row = {
                # read after the timing: a compile that failed under "auto" ran eagerly
                "backend": runner.backend,
                "fallback_reason": runner.fallback_reason,
                "ms_per_step": ours,
                "ms_per_step_shared": shared,
                "compile_s": runner.compile_seconds
                + calls["shared"].learner.runner.compile_seconds,
                "gflop_per_step": gflop["per_actor"],
                "gflop_per_step_shared": gflop["shared"],
                "gflops": gflop["per_actor"] / ours * 1e3,
                "sgemm_gflops": sgemm,
                "device": device,
                "threads": threads,
                "n_actors": shape.n_actors,
                "obs_dim": shape.obs_dim,
                "action_dim": shape.action_dim,
                "hidden": list(shape.hidden),
                "batch_size": shape.batch_size,
                "keep_freed_memory": malloc_kept,
            }
            if "eager" in ms:
                row["ms_per_step_eager"] = ms["eager"]
                row["speedup_vs_eager"] = ms["eager"] / ours
            if "against" in ms:
                row["against"] = against
                row["ms_per_step_against"] = ms["against"]
                row["speedup_vs_against"] = ms["against"] / ours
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

    return _threads(run, threads)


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


def bench_threads(
    threads: tuple[int, ...] = (1, 2), steps: int = 100, warmup: int = 10, rounds: int = 5
) -> dict:
    """ms per population gradient step (per-actor batches, ``runtime.learner_backend = auto``)
    on each of ``threads`` torch threads, one learner per count, interleaved round by round in
    one process: each learner is built, compiled and timed under its own count (a compiled
    step's kernels keep the thread count they were compiled with).

    Returns:
        ``{"point_maze": {"ms_per_step": {1: ..., 2: ...}, "speedup": {2: t1 / t2}, ...}, ...}``.
    """
    memory.keep_freed_memory()
    before = torch.get_num_threads()
    results = {}
    try:
        for name, shape in SHAPES.items():
            calls = {}
            for n in threads:
                torch.set_num_threads(n)
                call = _ours_call(shape, "cpu", "per_actor", "auto")
                for _ in range(max(1, warmup // _STEPS_PER_CALL)):
                    call()  # compiles under n threads
                calls[n] = call
            per_round = max(1, steps // _STEPS_PER_CALL // rounds)
            times: dict[int, list[float]] = {n: [] for n in threads}
            for _ in range(rounds):
                for n, call in calls.items():
                    torch.set_num_threads(n)
                    for _ in range(per_round):
                        start = time.perf_counter()
                        call()
                        times[n].append(time.perf_counter() - start)
            ms = {n: 1e3 * statistics.median(t) / _STEPS_PER_CALL for n, t in times.items()}
            results[name] = {
                "backend": calls[threads[0]].learner.backend,
                "ms_per_step": ms,
                "speedup": {n: ms[threads[0]] / ms[n] for n in threads},
            }
    finally:
        torch.set_num_threads(before)
    return results
