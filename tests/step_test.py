"""Tests of qdray/step.py: the step's hand-written gradients against autograd, its Adam against
torch's, and the compiled step against the eager one (the learner's fast path, within a float
tolerance, on every batch mode, critic set and policy delay, across checkpoints), its fallback
and its compile count."""

import os
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest
import torch
from conftest import ROOT
from td3_test import _phase as td3_phase

from qdray import step
from qdray.td3 import DIVERSITY, QUALITY, PopulationLearner, TD3Config, init_actor_params

OBS, ACT, HIDDEN, BATCH = 3, 2, (6, 5), 8
#: compiled against eager after a few phases: the same formulas, sums in another order
ATOL, RTOL = 1e-5, 1e-4


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _stack(shapes, seed):
    gen = _gen(seed)
    return [torch.randn(s, generator=gen, dtype=torch.float64, requires_grad=True) for s in shapes]


# --- gradients by hand against autograd ---------------------------------------------------------


@pytest.mark.parametrize("hidden", [(6,), (6, 5), (7, 6, 5)], ids=["1", "2", "3"])
def test_critic_gradients_by_hand_are_autograds(hidden):
    c, rows = 4, 9
    dims = [OBS + ACT, *hidden, 1]
    shapes = [(c, OBS, dims[1]), (c, ACT, dims[1]), (c, 1, dims[1])]
    shapes += [s for i, o in zip(dims[1:-1], dims[2:], strict=True) for s in ((c, i, o), (c, 1, o))]
    layers = _stack(shapes, 0)
    gen = _gen(1)
    obs = torch.randn(c, rows, OBS, generator=gen, dtype=torch.float64)
    actions = torch.randn(c, rows, ACT, generator=gen, dtype=torch.float64, requires_grad=True)
    x = step.critic_input(obs, actions)
    q, hidden_out = step.critic_forward(layers, x)
    grad_q = torch.randn(c, rows, generator=gen, dtype=torch.float64)
    want = torch.autograd.grad(q, [*layers, actions], grad_q)
    got = step.critic_grads(layers, x.detach(), hidden_out, grad_q)
    for g_got, g_want in zip(got, want[:-1], strict=True):
        torch.testing.assert_close(g_got, g_want)
    torch.testing.assert_close(step.critic_action_grad(layers, hidden_out, grad_q), want[-1])
    # The split first layer (m action sets per state) computes the same Q-values.
    q_split, _ = step.critic_forward(layers, obs, actions)
    torch.testing.assert_close(q_split, q)


def test_actor_gradients_by_hand_are_autograds():
    n, rows = 3, 7
    dims = [OBS, *HIDDEN, ACT]
    shapes = [s for i, o in zip(dims[:-1], dims[1:], strict=True) for s in ((n, i, o), (n, 1, o))]
    layers = _stack(shapes, 2)
    obs = torch.randn(n, rows, OBS, generator=_gen(3), dtype=torch.float64)
    out, inputs = step.actor_forward(layers, obs)
    grad_out = torch.randn(n, rows, ACT, generator=_gen(4), dtype=torch.float64)
    want = torch.autograd.grad(out, layers, grad_out)
    got = step.actor_grads(layers, inputs, out, grad_out)
    for g_got, g_want in zip(got, want, strict=True):
        torch.testing.assert_close(g_got, g_want)


def test_the_saturation_penalty_s_gradient_by_hand_is_autograds():
    n, rows, weight, bound = 3, 7, 0.7, 2.0
    dims = [OBS, *HIDDEN, ACT]
    shapes = [s for i, o in zip(dims[:-1], dims[1:], strict=True) for s in ((n, i, o), (n, 1, o))]
    layers = _stack(shapes, 2)
    obs = 3 * torch.randn(n, rows, OBS, generator=_gen(3), dtype=torch.float64)
    pre_tanh = []
    out, inputs = step.actor_forward(layers, obs, pre_tanh)
    (u,) = pre_tanh
    # Some outputs beyond the bound and some inside it: both sides of the penalty's kink.
    assert (u.abs() > bound).any() and (u.abs() < bound).any()
    torch.testing.assert_close(out, torch.tanh(u))
    penalty, grad_u = step.saturation_penalty(u.detach(), weight, bound)
    excess = (u.detach().abs() - bound).clamp(min=0)
    torch.testing.assert_close(penalty, weight * (excess**2).sum(-1).mean(-1))  # by hand
    grad_out = torch.randn(n, rows, ACT, generator=_gen(4), dtype=torch.float64)
    loss = (out * grad_out).sum() + step.saturation_penalty(u, weight, bound)[0].sum()
    want = torch.autograd.grad(loss, layers)
    got = step.actor_grads(layers, inputs, out.detach(), grad_out, grad_u)
    for g_got, g_want in zip(got, want, strict=True):
        torch.testing.assert_close(g_got, g_want)


@pytest.mark.parametrize("backend", ["eager", "compile"])
def test_the_saturation_penalty_pulls_saturated_actors_back_under_its_bound(backend):
    from qdray.td3 import BatchedActors

    roles = _roles((QUALITY, DIVERSITY))
    params = init_actor_params(4, OBS, ACT, HIDDEN, _gen(0))
    params[:, -ACT:] = 6.0  # the output layer's biases: every action at tanh(6) = 0.99999
    obs = np.random.default_rng(0).normal(size=(20, 4, OBS)).astype(np.float32)

    def actions(p):
        actors = BatchedActors(p, OBS, ACT, HIDDEN)
        return np.abs(np.stack([actors.act(o) for o in obs]))

    assert actions(params).min() > 0.999
    after = {}
    for weight in (0.0, 10.0):
        learner = _learner(backend, saturation_penalty=weight, lr=1e-2)
        learner.set_generation(params, roles)
        losses = learner.update(*_phase(200, 0, per_actor=True))
        assert np.isfinite(list(losses.values())).all()
        after[weight] = actions(learner.actor_params())
    # With the penalty the actions come back inside the bound (tanh(2) = 0.964, a soft wall);
    # without it the actors stay saturated (their tanh passes back 1e-5 of the critic's slope).
    assert after[10.0].max() < np.tanh(3.0) and after[10.0].mean() < 0.9
    assert after[0.0].mean() > 0.99


@pytest.mark.parametrize("fused", [True, False], ids=["kernel", "formulas"])
def test_adam_is_torchs_adam(fused):
    spec = _learner().spec
    spec = type(spec)(**{**spec.__dict__, "lr": 1e-2, "fused_adam": fused})
    gen = _gen(5)
    ours = torch.randn(300, generator=gen)
    theirs = ours.clone().requires_grad_()
    m, v, t = torch.zeros(300), torch.zeros(300), torch.zeros(())
    opt = torch.optim.Adam([theirs], lr=1e-2, fused=True)
    for _ in range(6):
        grad = torch.randn(300, generator=gen)
        step.adam_(ours, grad, m, v, t, spec)
        theirs.grad = grad.clone()
        opt.step()
    state = opt.state[theirs]
    if fused:  # torch's own kernel, called directly: bit for bit
        assert torch.equal(ours, theirs.detach()) and torch.equal(m, state["exp_avg"])
    torch.testing.assert_close(ours, theirs.detach(), atol=1e-6, rtol=1e-5)  # float32 rounding
    torch.testing.assert_close(v, state["exp_avg_sq"])
    assert float(t) == float(state["step"]) == 6
    assert (ours - theirs.detach()).abs().max() < 1e-6 < (ours - torch.zeros(300)).abs().max()


# --- the compiled step against the eager one ----------------------------------------------------


def _learner(backend="eager", kinds=(QUALITY, DIVERSITY), seed=3, **cfg) -> PopulationLearner:
    config = TD3Config(actor_hidden=HIDDEN, critic_hidden=HIDDEN, batch_size=BATCH, **cfg)
    return PopulationLearner(config, OBS, ACT, 4, kinds, seed, backend=backend)


def _phase(g: int, seed: int, per_actor: bool) -> tuple[np.ndarray, ...]:
    return td3_phase(g, seed, batch=BATCH, actors=4 if per_actor else None)


def _roles(kinds) -> np.ndarray:
    return np.array([kinds[0], kinds[-1], kinds[0], kinds[-1]])  # not grouped: checks the order


def _train(learner: PopulationLearner, phases, per_actor: bool, seed: int = 0):
    """Phases of the given lengths, each a fresh generation; their losses and final actors."""
    out, roles = [], _roles(learner.kinds)
    for i, g in enumerate(phases):
        learner.set_generation(init_actor_params(4, OBS, ACT, HIDDEN, _gen(seed + i)), roles)
        out.append((learner.update(*_phase(g, seed + i, per_actor)), learner.actor_params()))
    return out


def _assert_alike(a: PopulationLearner, b: PopulationLearner, runs_a, runs_b) -> None:
    for (loss_a, actors_a), (loss_b, actors_b) in zip(runs_a, runs_b, strict=True):
        np.testing.assert_allclose(actors_a, actors_b, atol=ATOL, rtol=RTOL)
        assert loss_a.keys() == loss_b.keys()
        for key in loss_a:
            np.testing.assert_allclose(loss_a[key], loss_b[key], atol=ATOL, rtol=1e-3)
    sa, sb = a.state_dict(), b.state_dict()
    for key in ("critic", "critic_target"):
        for ta, tb in zip(sa[key], sb[key], strict=True):
            torch.testing.assert_close(ta, tb, atol=ATOL, rtol=RTOL)
    torch.testing.assert_close(
        sa["critic_optimizer"]["state"][0]["exp_avg_sq"],
        sb["critic_optimizer"]["state"][0]["exp_avg_sq"],
        atol=1e-8,
        rtol=1e-3,
    )


KIND_SETS = {"qd-td3": (QUALITY, DIVERSITY), "d-td3": (DIVERSITY,), "q-td3": (QUALITY,)}


@pytest.mark.slow
@pytest.mark.parametrize(
    "batch_mode, variant",
    [("per_actor", "qd-td3"), ("per_actor", "d-td3"), ("per_actor", "q-td3"), ("shared", "qd-td3")],
)
def test_compiled_step_matches_the_eager_step(batch_mode, variant):
    kinds = KIND_SETS[variant]
    per_actor = batch_mode == "per_actor"
    eager = _learner("eager", kinds, batch_mode=batch_mode)
    fast = _learner("compile", kinds, batch_mode=batch_mode)
    assert fast.backend == "compile"
    # Phases of several lengths, odd and even, so that actor steps fall on both parities.
    phases = (3, 1, 4)
    runs_e, runs_f = _train(eager, phases, per_actor), _train(fast, phases, per_actor)
    _assert_alike(eager, fast, runs_e, runs_f)
    # It really ran compiled: one graph for the critic update, one for the actor update.
    assert fast.runner.graphs == 2 and fast.runner.compile_seconds > 0
    # The first step moved the actors by about lr: the comparison is not trivially met.
    start = init_actor_params(4, OBS, ACT, HIDDEN, _gen(2))
    assert np.abs(runs_f[-1][1] - start).max() > 1e-4


@pytest.mark.slow
@pytest.mark.parametrize("policy_delay", [3])
def test_compiled_step_keeps_the_policy_delay(policy_delay):
    cfg = dict(policy_delay=policy_delay, target_update_interval=2)
    eager, fast = _learner("eager", **cfg), _learner("compile", **cfg)
    phases = (2, 5)
    runs_e, runs_f = _train(eager, phases, True), _train(fast, phases, True)
    _assert_alike(eager, fast, runs_e, runs_f)
    # 2 phases of 2 and 5 steps: the actor steps at generation steps k * delay (none in the
    # first phase with a delay of 3, whose actor loss is then NaN on both paths).
    first = runs_f[0][0]["actor_loss/quality"]
    assert np.isnan(first) == (policy_delay == 3) == np.isnan(runs_e[0][0]["actor_loss/quality"])
    # The critic update with and without the target move (interval 2), the actor update.
    assert fast.runner.graphs == 3


@pytest.mark.slow
def test_checkpoint_saved_on_one_path_loads_on_the_other():
    eager, fast = _learner("eager"), _learner("compile")
    _train(eager, (3,), True)
    _train(fast, (3,), True)
    # Cross over: each continues from the other's checkpoint.
    state_e, state_f = eager.state_dict(), fast.state_dict()
    eager.load_state_dict(state_f)
    fast.load_state_dict(state_e)
    runs_e, runs_f = _train(eager, (4,), True, seed=7), _train(fast, (4,), True, seed=7)
    _assert_alike(eager, fast, runs_e, runs_f)


@pytest.mark.slow
def test_no_recompilation_across_phases_of_other_lengths():
    fast = _learner("compile")
    _train(fast, (2,), True)
    graphs = fast.runner.graphs
    assert graphs == 2
    _train(fast, (1, 7, 3, 12), True, seed=20)
    assert fast.runner.graphs == graphs  # no compile after the warm-up
    # A change the warm-up did not see is refused loudly, not compiled in the middle of a run.
    fast.set_generation(init_actor_params(4, OBS, ACT, HIDDEN, _gen(0)), _roles(fast.kinds))
    with pytest.raises(RuntimeError, match="recompiled after warm-up|not compiled"):
        fast.update(*_phase(2, 0, per_actor=False))  # a shared batch: another graph


@pytest.mark.slow
def test_auto_compiles_where_a_compiler_is_and_does_not_fall_back_silently():
    """On this machine (gcc, a supported torch) "auto" must be the compiled step: if it fell
    back to eager without a reason, the learner would be silently slower."""
    assert step.compile_unavailable() is None
    fast = _learner("auto")
    _train(fast, (2,), True)
    assert fast.backend == "compile" and fast.runner.fallback_reason is None
    assert fast.runner.graphs == 2


_FALLBACK = """
import numpy as np
from qdray.td3 import PopulationLearner, TD3Config, init_actor_params
import torch
config = TD3Config(actor_hidden=(4,), critic_hidden=(4,), batch_size=4)
learner = PopulationLearner(config, 2, 2, 2, (0, 1), 0, backend="{backend}")
learner.set_generation(init_actor_params(2, 2, 2, (4,), torch.Generator()), np.array([0, 1]))
learner.update(*[np.zeros((1, 2, 4, 2), np.float32)] * 2, *[np.zeros((1, 2, 4), np.float32)] * 2,
               np.zeros((1, 2, 4, 2), np.float32), np.zeros((1, 2, 4), bool))
print("backend", learner.backend, learner.runner.fallback_reason is not None)
"""


@pytest.mark.parametrize("backend", ["auto", "compile"])
def test_without_a_cxx_compiler_auto_falls_back_with_one_line(backend):
    env = {**os.environ, "CXX": "/nonexistent/g++", "PYTHONPATH": str(ROOT)}
    done = subprocess.run(
        [sys.executable, "-c", _FALLBACK.format(backend=backend)],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    if backend == "auto":
        assert done.returncode == 0, done.stderr
        assert "backend eager True" in done.stdout
        lines = [line for line in done.stderr.splitlines() if line.startswith("qdray:")]
        assert lines == [
            "qdray: the learner runs eagerly: no C++ compiler for torch.compile "
            "(looked for (None, '/nonexistent/g++'); set CXX)"
        ]
    else:  # named outright, it does not fall back
        assert done.returncode != 0
        assert "learner backend 'compile': no C++ compiler" in done.stderr


def test_unknown_backend_is_refused():
    with pytest.raises(ValueError, match="learner backend"):
        _learner("fast")
    with pytest.raises(ValueError, match="needs a CUDA device"):
        _learner("cuda_graph")


@pytest.mark.parametrize("backend", ["cuda_graph", "compile"])
def test_the_step_on_a_gpu_matches_the_eager_cpu_step(backend):
    """On a GPU (make gpu-check): the captured and the compiled step against the CPU's eager
    one, without target noise (the devices draw different noise), across a checkpoint."""
    from conftest import no_gpu

    if not torch.cuda.is_available():
        no_gpu("needs a GPU")
    config = TD3Config(actor_hidden=HIDDEN, critic_hidden=HIDDEN, batch_size=BATCH, target_noise=0)
    cpu = PopulationLearner(config, OBS, ACT, 4, (QUALITY, DIVERSITY), 3, backend="eager")
    gpu = PopulationLearner(
        config, OBS, ACT, 4, (QUALITY, DIVERSITY), 3, device="cuda", backend=backend
    )
    assert gpu.backend == backend
    runs_c, runs_g = _train(cpu, (3, 4), True), _train(gpu, (3, 4), True)
    _assert_alike(cpu, gpu, runs_c, runs_g)
    # Its checkpoint holds CPU tensors and continues on the CPU as the CPU learner does.
    cpu.load_state_dict(gpu.state_dict())
    back = PopulationLearner(config, OBS, ACT, 4, (QUALITY, DIVERSITY), 3, backend="eager")
    back.load_state_dict(gpu.state_dict())
    _assert_alike(cpu, back, _train(cpu, (2,), True, 9), _train(back, (2,), True, 9))


# --- the CUDA graph runner's host logic, on the CPU with a stub graph ----------------------------


class _StubGraph:
    """A CUDA graph as :class:`qdray.step.CudaGraphRunner` sees it, on the CPU. Capturing records
    the step's call instead of running it (a capture only records kernels); each replay runs it
    on the recorded tensors (the learner's own buffers, the static batch) and writes the result
    into the output the capture gave back, as the graph's kernels would write its memory."""

    def __init__(self) -> None:
        self.call = None
        self.replays = 0

    def replay(self) -> None:
        run, out = self.call
        out.copy_(run())
        self.replays += 1


class _Stubs:
    """What the stubs saw: every graph made, the step's calls on the side stream (warm-ups)."""

    def __init__(self) -> None:
        self.graphs: list[_StubGraph] = []
        self.side_calls = 0
        self.on_side = False


@pytest.fixture
def stub_cuda(monkeypatch) -> _Stubs:
    """torch.cuda's streams, graphs and synchronisation as the graph runner uses them, stubbed
    so that its bookkeeping (warm-up, capture, static buffers, replay, recapture, reporting)
    runs on CPU tensors."""
    import contextlib

    seen = _Stubs()
    real_step = step.CudaGraphRunner._step

    class Stream:
        def wait_stream(self, other) -> None:
            pass

    @contextlib.contextmanager
    def on_stream(stream):
        seen.on_side = True
        try:
            yield
        finally:
            seen.on_side = False

    def counted_step(self, flags, *args):
        seen.side_calls += seen.on_side
        return real_step(self, flags, *args)

    def new_graph() -> _StubGraph:
        seen.graphs.append(_StubGraph())
        return seen.graphs[-1]

    @contextlib.contextmanager
    def capture(graph: _StubGraph):
        def record(self, flags, *args):
            # The output's shape from a call on copies: the learner's state is not moved.
            out = real_step(self, flags, *step._state_clones(args))
            graph.call = (lambda: real_step(self, flags, *args), out)
            return out

        step.CudaGraphRunner._step = record
        try:
            yield
        finally:
            step.CudaGraphRunner._step = counted_step

    monkeypatch.setattr(step.CudaGraphRunner, "_step", counted_step)
    monkeypatch.setattr(torch.cuda, "Stream", Stream)
    monkeypatch.setattr(torch.cuda, "current_stream", Stream)
    monkeypatch.setattr(torch.cuda, "stream", on_stream)
    monkeypatch.setattr(torch.cuda, "CUDAGraph", new_graph)
    monkeypatch.setattr(torch.cuda, "graph", capture)
    monkeypatch.setattr(torch.cuda, "synchronize", lambda: None)
    return seen


def _graphed(learner: PopulationLearner, **options) -> step.CudaGraphRunner:
    learner.runner = step.CudaGraphRunner(learner.spec, **options)
    return learner.runner


@pytest.mark.parametrize("per_actor", [True, False], ids=["per_actor", "shared"])
def test_the_graph_runner_captures_once_per_flag_set_and_replays_the_step(stub_cuda, per_actor):
    """Against the eager step with the same Adam formulas (what a captured step runs), bit for
    bit, target noise on: each step's batch and noise go through the static buffers, the
    warm-ups run on copies of the state, the learner keeps its buffers across generations."""
    mode = "per_actor" if per_actor else "shared"
    eager, graphed = _learner(batch_mode=mode), _learner(batch_mode=mode)
    assert eager.config.target_noise > 0 and eager.config.policy_delay == 2
    eager.runner = step.EagerRunner(replace(eager.spec, fused_adam=False))
    runner = _graphed(graphed, compiled=False)
    assert (runner.backend, runner.compiled, runner.fallback_reason) == (
        "cuda_graph(eager)",
        False,
        None,
    )
    phases = (3, 1, 4)
    runs_e, runs_g = _train(eager, phases, per_actor), _train(graphed, phases, per_actor)
    for (loss_e, actors_e), (loss_g, actors_g) in zip(runs_e, runs_g, strict=True):
        assert np.array_equal(actors_e, actors_g) and loss_e.keys() == loss_g.keys()
        assert all(np.array_equal(loss_e[k], loss_g[k], equal_nan=True) for k in loss_e)
    assert all(map(torch.equal, eager.state_dict()["critic"], graphed.state_dict()["critic"]))
    # Two flag sets (with and without the delayed actor step), each captured once, with two
    # warm-ups on the side stream; every one of the 8 steps a replay.
    assert runner.graphs == len(stub_cuda.graphs) == 2 and stub_cuda.side_calls == 4
    assert sum(g.replays for g in stub_cuda.graphs) == 8 and runner.compile_seconds > 0
    # The state's buffers changed (another learner's): captured again, not replayed on the old.
    other = _learner(batch_mode=mode)
    other.runner = runner
    _train(other, (2,), per_actor, seed=5)
    assert runner.graphs == 4


def test_a_failed_compile_under_cuda_graph_is_reported(stub_cuda, monkeypatch, capsys):
    """Under "auto" a compile that fails sends the captured step to eager: the runner says so
    in its backend and its fallback reason (a graph of the eager step is no compiled step)."""

    def broken(self, part, flags):
        def compiled(*args):
            raise RuntimeError("Cannot find a working triton installation.")

        return compiled

    monkeypatch.setattr(step.CompiledRunner, "_compiled_part", broken)
    learner = _learner()
    runner = _graphed(learner, compiled=True, fall_back=True)
    assert (learner.backend, runner.compiled, runner.fallback_reason) == ("cuda_graph", True, None)
    losses = _train(learner, (3,), True)[0][0]
    assert all(np.isfinite(v) for v in losses.values())
    assert (learner.backend, runner.compiled) == ("cuda_graph(eager)", False)
    assert runner.fallback_reason == (
        "torch.compile failed: RuntimeError: Cannot find a working triton installation."
    )
    assert runner.graphs == 2  # the eager step, captured
    assert f"qdray: the learner runs eagerly: {runner.fallback_reason}" in capsys.readouterr().err
    # Named outright, the compile's failure is raised, not run around.
    named = _graphed(_learner(), compiled=True, fall_back=False)
    with pytest.raises(RuntimeError, match="triton"):
        named(step.Flags(True, False, True), *_step_args(learner))


def _step_args(learner: PopulationLearner) -> tuple:
    """One step's arguments for ``learner``'s runner (a fresh generation, per-actor batches)."""
    learner.set_generation(init_actor_params(4, OBS, ACT, HIDDEN, _gen(0)), _roles(learner.kinds))
    obs, actions, rewards, _, next_obs, terminated = (
        torch.from_numpy(x[0]) for x in _phase(1, 0, per_actor=True)
    )
    reward = rewards.view(2, 2, BATCH)
    return (
        learner._critic_net.adam(),
        learner._critic_target_flat,
        learner._actor_net.adam(),
        learner._actor_target_flat,
        obs,
        actions,
        reward,
        next_obs,
        terminated,
        None,
    )


def test_without_a_compiler_for_the_gpu_auto_captures_the_eager_step_and_says_why(monkeypatch):
    reason = "triton is not installed (test)"
    monkeypatch.setattr(step, "compile_unavailable", lambda device="cpu": reason)
    spec, gpu = _learner().spec, torch.device("cuda")
    runner = step.make_runner("auto", spec, gpu)
    assert isinstance(runner, step.CudaGraphRunner)
    assert (runner.backend, runner.compiled, runner.fallback_reason) == (
        "cuda_graph(eager)",
        False,
        reason,
    )
    for named in ("cuda_graph", "compile"):  # named outright: no silent eager step
        with pytest.raises(RuntimeError, match=f"learner backend '{named}': triton is not"):
            step.make_runner(named, spec, gpu)


def test_the_compile_check_on_a_gpu_is_triton_s(monkeypatch, tmp_path):
    """On CUDA the check is what inductor's GPU kernels need (triton, a recent enough GPU, the C
    compiler and headers triton builds its launchers with), not the CPU's C++ toolchain."""
    from torch.utils import _triton

    monkeypatch.setattr(_triton, "has_triton_package", lambda: False)
    assert step.compile_unavailable("cuda").startswith("triton is not installed")
    assert step.compile_unavailable("cpu") is None  # this machine's C++ toolchain works
    monkeypatch.setattr(_triton, "has_triton_package", lambda: True)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert step.compile_unavailable("cuda").startswith("no CUDA device here")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "get_device_capability", lambda device=None: (6, 1))
    assert "compute capability 6.1) is too old for triton" in step.compile_unavailable("cuda")
    monkeypatch.setattr(torch.cuda, "get_device_capability", lambda device=None: (9, 0))
    monkeypatch.setenv("CC", "/nonexistent/cc")
    assert step.compile_unavailable("cuda") == (
        "no C compiler for triton's kernel launchers (looked for CC='/nonexistent/cc'; set CC)"
    )
    # The CPU's check does not look at CC, nor the GPU's at CXX.
    assert step.compile_unavailable("cpu") is None
    import sysconfig

    cc, include = tmp_path / "cc", tmp_path / "include"
    cc.write_text("#!/bin/sh\n")
    cc.chmod(0o755)
    include.mkdir()
    monkeypatch.setenv("CC", str(cc))
    monkeypatch.setenv("CXX", "/nonexistent/g++")
    monkeypatch.setattr(sysconfig, "get_paths", lambda scheme=None: {"include": str(include)})
    assert step.compile_unavailable("cuda:0").startswith(f"no Python.h in {include}")
    (include / "Python.h").touch()
    assert step.compile_unavailable("cuda:0") is None
