"""The learner's CUDA-graph path (``runtime.learner_backend = "cuda_graph"``).

On a GPU (``make gpu-check``, which sets ``QDRAY_REQUIRE_GPU=1`` so that they fail instead of
skipping): the captured compiled step against the eager step *on the same GPU*, with target
smoothing noise on (both learners seeded alike draw the same CUDA noise), per-actor and shared
batches, across generations and a checkpoint, and the number of captures. Here, without a GPU,
those skip, and the runner's host logic runs with a stub in place of CUDA's graph: the capture,
the static batch buffers, the replay, the clone of its output and the capture again when the
state's buffers move, against the eager step.

``make gpu-check`` selects the tests of this file with ``-k gpu`` (its name), with the GPU tests
of tests/td3_test.py and tests/step_test.py.
"""

from contextlib import contextmanager, nullcontext

import numpy as np
import pytest
import torch
from conftest import no_gpu
from step_test import ACT, BATCH, HIDDEN, OBS, _assert_alike, _train

from qdray import step
from qdray.td3 import DIVERSITY, QUALITY, PopulationLearner, TD3Config

#: Phases of several lengths, odd and even, so that the delayed actor step (policy delay 2)
#: falls on both parities and each generation starts anew.
PHASES = (3, 1, 4)
#: The flag sets such phases use (per batch mode): the critic step with and without the actor
#: step, the targets moving every step. One capture each, for the learner's life.
CAPTURES = 2


def _learner(
    backend: str, batch_mode: str, device: str = "cuda", seed: int = 3, target_noise: float = 0.2
):
    config = TD3Config(
        actor_hidden=HIDDEN,
        critic_hidden=HIDDEN,
        batch_size=BATCH,
        batch_mode=batch_mode,
        target_noise=target_noise,
        target_noise_clip=0.5,
    )
    kinds = (QUALITY, DIVERSITY)
    return PopulationLearner(config, OBS, ACT, 4, kinds, seed, device=device, backend=backend)


def _captured_backend() -> str:
    """What "cuda_graph" captures on this GPU: the compiled step, or the eager one where
    torch.compile cannot build GPU kernels here (triton, its C compiler, Python's headers)."""
    try:
        reason = step.compile_unavailable("cuda")
    except TypeError:  # a check of the CPU's compiler alone: the compiled step is captured
        return "cuda_graph"
    return "cuda_graph" if reason is None else "cuda_graph(eager)"


# --- on a GPU -----------------------------------------------------------------------------------


@pytest.mark.parametrize("batch_mode", ["per_actor", "shared"])
def test_the_cuda_graph_step_matches_the_eager_step_on_the_gpu(batch_mode):
    if not torch.cuda.is_available():
        no_gpu("needs a GPU")
    per_actor = batch_mode == "per_actor"
    eager, graph = _learner("eager", batch_mode), _learner("cuda_graph", batch_mode)
    # The compiled step captured, or the eager one where triton cannot build here, said so.
    assert graph.backend == _captured_backend()
    runs_e, runs_g = _train(eager, PHASES, per_actor), _train(graph, PHASES, per_actor)
    _assert_alike(eager, graph, runs_e, runs_g)
    assert graph.runner.graphs == CAPTURES
    # The noise is on and matters: without it the same phases end elsewhere.
    quiet = _learner("eager", batch_mode, target_noise=0.0)
    (_, actors_quiet), *_ = _train(quiet, PHASES[:1], per_actor)
    assert np.abs(actors_quiet - runs_e[0][1]).max() > 1e-6

    # Across a checkpoint (the same kind of device: the CUDA generator's state as it was): a
    # fresh captured learner and the eager one go on alike, and the learner that was already
    # captured loads it into the buffers its graphs read, so it captures nothing again.
    state = graph.state_dict()
    fresh = _learner("cuda_graph", batch_mode, seed=11)
    for learner in (eager, fresh, graph):
        learner.load_state_dict(state)
    runs = [_train(learner, (2, 3), per_actor, seed=9) for learner in (eager, fresh, graph)]
    _assert_alike(eager, fresh, runs[0], runs[1])
    _assert_alike(eager, graph, runs[0], runs[2])
    assert fresh.runner.graphs == CAPTURES and graph.runner.graphs == CAPTURES


# --- the host logic on the CPU, with a stub graph ------------------------------------------------


class _StubGraph:
    """``torch.cuda.CUDAGraph`` on the CPU. As on a GPU, capturing runs nothing: the step called
    inside ``torch.cuda.graph(g)`` is recorded with its tensors (the learner's state and the
    runner's static batch buffers) and answers an output of the right shape computed on
    copies; ``replay`` runs the recorded call on those very tensors, in place, and writes its
    result into that output."""

    capturing: "_StubGraph | None" = None

    def __init__(self) -> None:
        self.calls: list[tuple] = []
        self.replays = 0

    def replay(self) -> None:
        self.replays += 1
        for run, args, out in self.calls:
            out.copy_(run(*args))


class _StubStream:
    def wait_stream(self, other) -> None:
        pass


@contextmanager
def _stub_capture(graph: _StubGraph, **kwargs):
    _StubGraph.capturing = graph
    try:
        yield
    finally:
        _StubGraph.capturing = None


def _recording(run):
    """``run`` (the runner's step) that, under a stub capture, records its call and runs it on
    copies of the state instead (a capture must not move the learner)."""

    def step_call(flags, *args):
        graph = _StubGraph.capturing
        if graph is None:
            return run(flags, *args)
        out = run(flags, *step._state_clones(args))
        graph.calls.append((run, (flags, *args), out))
        return out

    return step_call


@pytest.fixture
def stub_cuda(monkeypatch):
    """torch.cuda's graph, streams and synchronisation as stubs: the graph runner on the CPU."""
    monkeypatch.setattr(torch.cuda, "CUDAGraph", _StubGraph)
    monkeypatch.setattr(torch.cuda, "graph", _stub_capture)
    monkeypatch.setattr(torch.cuda, "Stream", _StubStream)
    monkeypatch.setattr(torch.cuda, "stream", lambda s: nullcontext())
    monkeypatch.setattr(torch.cuda, "current_stream", _StubStream)
    monkeypatch.setattr(torch.cuda, "synchronize", lambda *a: None)


def _stub_graph_learner(batch_mode: str) -> tuple[PopulationLearner, step.CudaGraphRunner]:
    learner = _learner("eager", batch_mode, device="cpu")
    runner = step.CudaGraphRunner(learner.spec, compiled=False)
    runner._step = _recording(runner._step)
    learner.runner = runner
    return learner, runner


@pytest.mark.parametrize("batch_mode", ["per_actor", "shared"])
def test_the_graph_runner_replays_what_it_captured_on_the_cpu_with_a_stub_graph(
    stub_cuda, batch_mode
):
    per_actor = batch_mode == "per_actor"
    learner, runner = _stub_graph_learner(batch_mode)
    # The eager step the runner captures: Adam by its formulas (the runner's spec), not the
    # fused kernel, so both sides compute the same operations on the same numbers.
    eager = _learner("eager", batch_mode, device="cpu")
    eager.runner = step.EagerRunner(runner.spec)
    runs_e, runs_g = _train(eager, PHASES, per_actor), _train(learner, PHASES, per_actor)
    # Equal, not close: each replay ran the eager step on the batch copied into its buffers,
    # and each step's losses were cloned before the next replay overwrote them.
    for (loss_e, actors_e), (loss_g, actors_g) in zip(runs_e, runs_g, strict=True):
        np.testing.assert_array_equal(actors_g, actors_e)
        assert loss_g == pytest.approx(loss_e, rel=0, abs=0, nan_ok=True)
    for a, b in zip(eager.state_dict()["critic"], learner.state_dict()["critic"], strict=True):
        torch.testing.assert_close(b, a, rtol=0, atol=0)
    graphs = list(graph for graph, *_ in runner._captured.values())
    assert runner.graphs == len(graphs) == CAPTURES
    assert sum(g.replays for g in graphs) == sum(PHASES)  # every step a replay, none eager

    # A checkpoint loads into the same buffers: no capture again.
    learner.load_state_dict(eager.state_dict())
    _train(learner, (2,), per_actor, seed=5)
    assert runner.graphs == CAPTURES
    # State in other buffers (other addresses) is captured anew, once.
    flags = next(iter(runner._captured))
    args = runner._captured[flags][0].calls[0][1][1:]
    moved = step._state_clones(args)
    runner(flags, *moved)
    runner(flags, *moved)
    assert runner.graphs == CAPTURES + 1
