"""What the tests share: the repository's paths and the smoke config, a working folder that no
store, cluster or sweep from the environment reaches into, an MLflow client of a folder's
store, a folder whose store is made already, Ray's temporary folder kept to each test process,
the rule for tests that need offscreen OpenGL, a time limit per test (the ``time_limit``
marker), a Ray run's actors killed after each test, and the comparison of a resumed run with
the straight run of its seed."""

from __future__ import annotations

import faulthandler
import os
import shutil
import signal
import sys
import tempfile
import threading
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
#: The console scripts of the environment the tests run in (qdray, ray, mlflow).
BIN = Path(sys.executable).parent
#: A QD-TD3 run of a few seconds on POINT-MAZE.
SMOKE = ROOT / "experiments" / "point_maze" / "smoke.toml"
#: The variables that would point a run or a subprocess at another store, cluster, sweep or
#: output folder than the test's own.
SCRUB = (
    "MLFLOW_TRACKING_URI",
    "RAY_ADDRESS",
    "QDRAY_SWEEP",
    "QDRAY_EXPERIMENT",
    "QDRAY_ANALYSIS_OUT",
)
#: Ray's temporary folder for this test process alone (the tests' Ray sessions, and the file in
#: which ``ray start`` names this machine's current head, which a run given no address joins): a
#: head that one test starts is never joined by a test running beside it in another process
#: (``make test`` runs two), nor is a head that the user started. Removed when the tests pass.
RAY_TMPDIR = (
    Path(tempfile.gettempdir())
    / f"qdray-tests-{os.environ.get('PYTEST_XDIST_WORKER', 'main')}-{os.getpid()}"
)
os.environ["RAY_TMPDIR"] = str(RAY_TMPDIR)
#: The learner's step runs eagerly in the tests' runs: a compiled step pays its compile time in
#: each new process and shape; the tests of the compiled step ask for it (tests/step_test.py,
#: and a short run in tests/loop_test.py).
os.environ.setdefault("QDRAY_LEARNER_BACKEND", "eager")
#: The learner's torch threads in the tests' runs: one, since ``make test`` runs two test files
#: at a time on a machine that may have two cores; two threads each would spin waiting for each
#: other (6x slower).
os.environ.setdefault("QDRAY_TORCH_THREADS", "1")
RAY_TMPDIR.mkdir(exist_ok=True)


def pytest_configure(config):
    config.addinivalue_line(
        "markers",
        "time_limit(seconds): the test fails once it has run that long (its call and its "
        "function-scoped fixtures), where it hangs, and the tests after it run",
    )


class TimeLimitExceeded(SystemExit):
    """A test ran past its ``time_limit``. A SystemExit, since that (and KeyboardInterrupt,
    which would stop the whole session) is what interrupts a blocked ``ray.get``: Ray drops any
    other exception that a signal handler raises during it. Ray raises its own SystemExit in its
    place (code 1): the line on standard error says which test and where it was."""


@pytest.fixture(autouse=True)
def _time_limit(request):
    """The ``time_limit`` marker, by SIGALRM (in the main thread, where pytest and
    pytest-xdist's workers run the tests)."""
    marker = request.node.get_closest_marker("time_limit")
    if marker is None or threading.current_thread() is not threading.main_thread():
        yield
        return
    seconds = int(marker.args[0])
    said = f"{request.node.nodeid} ran past its time limit of {seconds} s"

    def expire(signum, frame):
        print(f"qdray tests: {said}; it was here:", file=sys.stderr, flush=True)
        faulthandler.dump_traceback(file=sys.stderr, all_threads=False)
        raise TimeLimitExceeded(said)

    previous = signal.signal(signal.SIGALRM, expire)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)


def pytest_sessionfinish(session, exitstatus):
    if exitstatus == 0:
        shutil.rmtree(RAY_TMPDIR, ignore_errors=True)


#: Set to 1 where offscreen OpenGL must work (a CI machine with EGL): the tests that need it then
#: fail instead of skipping.
REQUIRE_OFFSCREEN_GL = "QDRAY_REQUIRE_OFFSCREEN_GL"


def free_ports(n: int) -> list[int]:
    """``n`` distinct TCP ports free on 127.0.0.1 now (for the servers a test starts): each
    socket stays bound until all are, so the kernel cannot hand the same port out twice, as two
    calls of :func:`free_port` one after the other may (a Ray head once got its GCS port again
    for its metrics)."""
    import socket
    from contextlib import ExitStack

    with ExitStack() as stack:
        sockets = [stack.enter_context(socket.socket()) for _ in range(n)]
        for s in sockets:
            s.bind(("127.0.0.1", 0))
        return [s.getsockname()[1] for s in sockets]


def free_port() -> int:
    """A TCP port free on 127.0.0.1 now (for a server a test starts)."""
    return free_ports(1)[0]


def scrubbed_environ(**extra: str) -> dict[str, str]:
    """This process's environment without :data:`SCRUB`, plus ``extra``: for subprocesses."""
    return {**{k: v for k, v in os.environ.items() if k not in SCRUB}, **extra}


#: Set to 1 where a CUDA GPU must be used (``make gpu-check``): the GPU tests then fail instead
#: of skipping.
REQUIRE_GPU = "QDRAY_REQUIRE_GPU"


def no_gpu(reason: str) -> None:
    """Skips the test for want of a CUDA GPU, or fails it where one is required."""
    if os.environ.get(REQUIRE_GPU) == "1":
        pytest.fail(f"a CUDA GPU is required ({REQUIRE_GPU}=1): {reason}")
    pytest.skip(reason)


def no_offscreen_gl(reason: str) -> None:
    """Skips the test for want of offscreen OpenGL, or fails it where it is required."""
    if os.environ.get(REQUIRE_OFFSCREEN_GL) == "1":
        pytest.fail(f"offscreen OpenGL is required ({REQUIRE_OFFSCREEN_GL}=1): {reason}")
    pytest.skip(reason)


def mlflow_client(folder: Path):
    """An MlflowClient of the store ``qdray run`` writes in ``folder`` (``mlflow.db``)."""
    from mlflow.tracking import MlflowClient

    return MlflowClient(tracking_uri=f"sqlite:///{Path(folder) / 'mlflow.db'}")


@pytest.fixture
def workdir(tmp_path, monkeypatch) -> Path:
    """A fresh working folder, made current, with :data:`SCRUB` unset: runs started in it log
    to its own ``mlflow.db`` and start their own Ray."""
    monkeypatch.chdir(tmp_path)
    for name in SCRUB:
        monkeypatch.delenv(name, raising=False)
    return tmp_path


@pytest.fixture(scope="session")
def _empty_store(tmp_path_factory) -> Path:
    """An MLflow store with no run, its tables made once for the whole session: MLflow takes
    3-4 s to make them (its migrations) in every new store."""
    path = tmp_path_factory.mktemp("empty-store") / "mlflow.db"
    here = os.getcwd()
    os.chdir(path.parent)  # MLflow's Default experiment (unused) keeps its artifacts here
    try:
        mlflow_client(path.parent).search_experiments()
    finally:
        os.chdir(here)
    return path


def with_store(folder: Path, empty_store: Path) -> Path:
    """``folder`` with a copy of ``empty_store`` as its ``mlflow.db``: the store a first run in
    it would make, ready. Tests of what a run does to a folder with no store (its creation, or
    nothing written on bad input) do not use it."""
    shutil.copyfile(empty_store, Path(folder) / "mlflow.db")
    return Path(folder)


@pytest.fixture
def tmp_store(tmp_path, _empty_store) -> Path:
    """``tmp_path`` with an empty MLflow store in it (``mlflow.db``), for tests that log runs
    there from a subprocess or through :func:`mlflow_client`."""
    return with_store(tmp_path, _empty_store)


@pytest.fixture
def workdir_with_store(workdir, _empty_store) -> Path:
    """:func:`workdir` with an empty MLflow store in it."""
    return with_store(workdir, _empty_store)


@pytest.fixture
def shut_down_parts():
    """Every ``RayParts`` made during the test (by the test or by a run it starts), its actors
    killed when the test ends, passed or failed: a failed assertion leaves no actor holding the
    module's Ray CPUs, on which the next test would wait for ever. Yields the list of them."""
    import ray

    from qdray.distributed import RayParts

    made = []
    init = RayParts.__init__

    def tracked(self, *args, **kwargs):
        made.append(self)
        init(self, *args, **kwargs)

    RayParts.__init__ = tracked
    try:
        yield made
    finally:
        RayParts.__init__ = init
        for parts in made:
            actors = [getattr(parts, "learner", None), getattr(parts, "archive", None)]
            for actor in [*actors, *getattr(parts, "evaluators", [])]:
                if actor is not None and ray.is_initialized():
                    ray.kill(actor)


#: What differs between two runs of the same seed: the clock and where things were written.
NOT_COMPARED = {"wall_s", "mlflow_run_id", "mlflow_run_url", "coverage_map", "checkpoint"}


def metric_histories(folder: Path, run_id: str) -> dict[str, list[tuple[int, float]]]:
    """Each metric of MLflow run ``run_id`` in ``folder``'s store: its (step, value) points."""
    client = mlflow_client(folder)
    keys = client.get_run(run_id).data.metrics
    return {
        k: sorted((m.step, m.value) for m in client.get_metric_history(run_id, k)) for k in keys
    }


def assert_same_run(straight: tuple[Path, dict], other: tuple[Path, dict]) -> None:
    """Run ``other`` (its folder and its ``--summary``), stopped and resumed, ended where the
    ``straight`` run of the same seed and config ended: the same summary but for
    :data:`NOT_COMPARED`, the same metrics logged at the same steps, each step once, with the
    same values (but the clock's)."""
    (a_dir, a), (b_dir, b) = straight, other
    assert {k: v for k, v in b.items() if k not in NOT_COMPARED} == {
        k: v for k, v in a.items() if k not in NOT_COMPARED
    }
    ha = metric_histories(a_dir, a["mlflow_run_id"])
    hb = metric_histories(b_dir, b["mlflow_run_id"])
    assert sorted(hb) == sorted(ha)  # the same metrics
    for key, points in hb.items():
        steps = [s for s, _ in points]
        assert len(steps) == len(set(steps)), f"{key}: a step logged twice"
        assert steps == [s for s, _ in ha[key]], key
        if not key.startswith(("time/", "summary/wall_s")):
            assert [v for _, v in points] == pytest.approx([v for _, v in ha[key]]), key


def random_batches(
    rng: np.random.Generator, lead: tuple[int, ...], obs_dim: int, act_dim: int
) -> tuple[np.ndarray, ...]:
    """Random learner batches of shape ``lead`` (a step's shared ``(g, batch)`` or per-actor
    ``(g, actors, batch)``): obs, actions, rewards, novelty, next_obs, terminated, as
    ``PopulationLearner.update`` takes them. Every batch terminates its first transition, so
    each masks at least one bootstrap."""
    terminated = rng.random(lead) < 0.3
    terminated[..., 0] = True
    return (
        rng.normal(size=(*lead, obs_dim)).astype(np.float32),
        rng.uniform(-1, 1, (*lead, act_dim)).astype(np.float32),
        rng.normal(size=lead).astype(np.float32),
        rng.random(lead).astype(np.float32),
        rng.normal(size=(*lead, obs_dim)).astype(np.float32),
        terminated,
    )


def load_script(name: str):
    """``analysis/<name>.py``, the script, as a module (registered under its name, which its
    dataclasses look their module up by)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(name, ROOT / "analysis" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault(name, module)
    spec.loader.exec_module(module)
    return module
