"""``make gpu-check``'s path without the GPU, step by step: the module checks in a Python without
Ray, MLflow, MuJoCo or gymnasium (a finder refuses them), the carried wheels' size and their
install without an index, each step's command line, the runner's limits, budget, records and
signal, a tiny in-process ANT-MAZE iteration bench as the check runs it, the check stopping at
once where torch sees no GPU, the Table 2 projection's pieces (the actor split, the busiest
worker's speed, Ray's overhead) and ``qdray bench projection``'s comparison, and (slow) the
whole script as a dry run. The GPU tests themselves are in tests/gpu_test.py."""

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
import zipfile

import numpy as np
import pytest
import torch
from conftest import ROOT, scrubbed_environ

from qdray.bench import cluster, gpu_check


def _without(*names: str) -> str:
    """Code that makes ``import NAME`` (and its submodules) fail for each of ``names`` in the
    Python it starts: a finder ahead of all others refuses them, as on the GPU machine."""
    return textwrap.dedent(
        f"""
        import importlib.abc, sys

        class Absent(importlib.abc.MetaPathFinder):
            def find_spec(self, name, path=None, target=None):
                if name.split(".")[0] in {names!r}:
                    raise ImportError(f"{{name}} is not installed here (gpu_check_test)")
                return None

        sys.meta_path.insert(0, Absent())
        """
    )


#: A Python in which ``import ray`` and ``import mlflow`` fail, as on the GPU machine.
WITHOUT_SERVICES = _without("ray", "mlflow")

#: What gpu-check imports, then its iteration bench at toy sizes on the CPU, through the CLI's
#: bench dispatch as the Makefile calls it, without naming the backend: with Ray not importable
#: it runs in process.
CHECK_PATH = textwrap.dedent(
    """
    import json, sys
    import qdray.cli, qdray.config, qdray.loop, qdray.experiment, qdray.tracking
    import qdray.bench, qdray.bench.learner, qdray.bench.cluster, qdray.bench.gpu_check
    from qdray.bench import bench_iteration, bench_learner, project_budget

    for name in ("ray", "mlflow"):
        try:
            __import__(name)
        except ImportError:
            pass
        else:
            sys.exit(f"{name} imported: the finder does not hold")
    qdray.cli.main([
        "bench", "iteration", "--actors", "2", "--workers", "1", "--iterations", "1",
        "--cores", "16",
        "--set", "runtime.device=cpu", "--set", "env.max_episode_steps=20",
        "--set", "qdrl.gradient_steps_ratio=0.5", "--set", "td3.batch_size=8",
        "--set", "td3.actor_hidden=[8, 8]", "--set", "td3.critic_hidden=[8, 8]",
        "--set", "replay.capacity=1000", "--set", "archive.max_size=10",
    ])
    """
)


def _run_without_services(
    code: str, absent: str = WITHOUT_SERVICES, args: tuple[str, ...] = ()
) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", absent + code, *args],
        cwd=ROOT,
        env=scrubbed_environ(PYTHONPATH=str(ROOT)),
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_the_check_runs_in_a_python_without_ray_or_mlflow():
    out = _run_without_services(CHECK_PATH)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "Ray is not importable here: in process instead" in out.stderr
    result = json.loads(out.stdout)
    assert result["backend"] == "local" and result["workers"] == 1
    assert result["device"] == "cpu"
    assert result["iterations"] == 1
    assert result["env_steps_per_iteration"] == 2 * 20  # two actors, one episode each
    assert result["gradient_steps_per_iteration"] == 20  # 0.5 x the previous 40 env steps
    # One evaluator: its rollout time (rounded to ms in the output) is the generation's core time.
    per_step = result["rollout_core_s_per_env_step"]
    assert per_step == pytest.approx(result["rollout_s"] / 40, abs=0.0005 / 40)
    assert result["compile_s"] >= 0.0  # the learner's, left out of the update's time
    # The busiest worker of 16 cores (two workers for two actors: one each), timed on one core.
    (worker,) = result["worker_rollouts"]
    assert worker["actors"] == 1 and worker["env_steps"] == 20
    (projection,) = result["projections"]
    assert projection["cores"] == 16 and projection["workers"] == 2  # no more than N actors
    assert projection["busiest_worker_actors"] == 1
    assert projection["rollout_core_s_per_env_step"] == worker["core_s_per_env_step"]


def test_the_finder_would_catch_a_module_level_import():
    """The test above can fail: a module that imports Ray at import time breaks under it."""
    out = _run_without_services("import qdray.distributed")
    assert out.returncode != 0
    assert "ray is not installed here" in out.stderr


MODULE_CHECK = "import sys; from qdray.bench.gpu_check import main; sys.exit(main(sys.argv[1:]))"


def test_the_module_check_names_the_carried_modules_a_python_lacks(tmp_path):
    """As on the GPU machine before its wheels are installed: no Ray, MLflow, MuJoCo or
    gymnasium. Ray and MLflow are not asked for; MuJoCo and gymnasium are, with the hint."""
    absent = _without("ray", "mlflow", "mujoco", "gymnasium")
    out = _run_without_services(MODULE_CHECK, absent, ("modules", str(tmp_path), "--dry-run"))
    assert out.returncode == 1
    lines = out.stderr.strip().splitlines()
    assert [line.split(":")[1].strip() for line in lines] == [
        "cannot import gymnasium",
        "cannot import mujoco",
    ]
    assert all("make gpu-wheels" in line for line in lines)
    assert not (tmp_path / "machine.json").exists()


def test_the_module_check_passes_without_ray_or_mlflow(tmp_path):
    out = _run_without_services(MODULE_CHECK, args=("modules", str(tmp_path), "--dry-run"))
    assert out.returncode == 0, out.stderr
    info = json.loads((tmp_path / "machine.json").read_text())
    assert info["ray_importable"] is False and info["mlflow_importable"] is False
    assert info["mujoco"] and info["python"] == ".".join(map(str, sys.version_info[:3]))


def _wheel(folder, name="qdray_probe", version="0.1"):
    """A pure-Python wheel of one module ``name`` that sets ``VALUE = 42``."""
    dist = f"{name}-{version}.dist-info"
    files = {
        f"{name}.py": "VALUE = 42\n",
        f"{dist}/METADATA": f"Metadata-Version: 2.1\nName: {name}\nVersion: {version}\n",
        f"{dist}/WHEEL": "Wheel-Version: 1.0\nGenerator: gpu_check_test\n"
        "Root-Is-Purelib: true\nTag: py3-none-any\n",
    }
    record = "".join(f"{path},,\n" for path in [*files, f"{dist}/RECORD"])
    path = folder / f"{name}-{version}-py3-none-any.whl"
    with zipfile.ZipFile(path, "w") as z:
        for member, text in {**files, f"{dist}/RECORD": record}.items():
            z.writestr(member, text)
    return path


def test_the_wheels_install_without_an_index_where_the_steps_look(tmp_path, capsys):
    folder, site = tmp_path / "wheels", tmp_path / "wheels" / "site"
    folder.mkdir()
    _wheel(folder)
    assert gpu_check.main(["wheels", str(folder), str(site)]) == 0
    assert "1 wheels, 0.0 MiB of the 60 MiB carried" in capsys.readouterr().out
    done = subprocess.run(
        [sys.executable, "-c", "import qdray_probe; print(qdray_probe.VALUE)"],
        env=scrubbed_environ(PYTHONPATH=str(site)),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.stdout.strip() == "42", done.stderr
    # A dry run measures them and installs nothing.
    other = tmp_path / "other"
    assert gpu_check.main(["wheels", str(folder), str(other), "--dry-run"]) == 0
    assert "a dry run installs nothing" in capsys.readouterr().out and not other.exists()


def test_without_pip_the_wheels_are_unpacked_as_pip_would(tmp_path, monkeypatch, capsys):
    folder, site = tmp_path / "wheels", tmp_path / "site"
    folder.mkdir()
    wheel = _wheel(folder)
    with zipfile.ZipFile(wheel, "a") as z:  # a platlib file in .data, a script left out
        z.writestr("qdray_probe-0.1.data/platlib/qdray_probe_lib.py", "LIB = 7\n")
        z.writestr("qdray_probe-0.1.data/scripts/probe", "#!/bin/sh\n")
    monkeypatch.setattr(gpu_check, "_has_pip", lambda: False)
    assert gpu_check.main(["wheels", str(folder), str(site)]) == 0
    assert "this Python has no pip" in capsys.readouterr().out
    code = "import qdray_probe, qdray_probe_lib; print(qdray_probe.VALUE + qdray_probe_lib.LIB)"
    done = subprocess.run(
        [sys.executable, "-c", code],
        env=scrubbed_environ(PYTHONPATH=str(site)),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.stdout.strip() == "49", done.stderr
    assert not (site / "probe").exists() and (site / "qdray_probe-0.1.dist-info").is_dir()


def test_wheels_over_what_may_be_carried_stop_the_check(tmp_path, capsys):
    for i, mib in enumerate((40, 25)):  # sparse files of those sizes
        with open(tmp_path / f"w{i}-1-py3-none-any.whl", "wb") as f:
            f.truncate(mib * 2**20)
    found, mib = gpu_check.wheels(tmp_path, max_mib=70)
    assert len(found) == 2 and mib == pytest.approx(65)
    with pytest.raises(gpu_check.CheckFailed, match="65.0 MiB of wheels .* over the 64 MiB"):
        gpu_check.wheels(tmp_path, max_mib=64)
    assert gpu_check.main(["wheels", str(tmp_path), str(tmp_path / "site")]) == 1
    assert "over the 60 MiB" in capsys.readouterr().err
    assert gpu_check.WHEELS_MAX_MIB < 64  # the device's carry limit, room left beside them


@pytest.mark.skipif(
    not list((ROOT / "gpu-wheels").glob("*.whl")), reason="no gpu-wheels/ (make gpu-wheels)"
)
def test_the_downloaded_wheels_fit_what_may_be_carried():
    found, mib = gpu_check.wheels(ROOT / "gpu-wheels")
    names = {w.name.split("-")[0].lower() for w in found}
    assert {"mujoco", "gymnasium"} <= names and "numpy" not in names
    assert mib < gpu_check.WHEELS_MAX_MIB


def _steps(dry_run=False, **kw):
    return {s.name: s for s in gpu_check.plan(ROOT / "out", ROOT / "wh", dry_run, **kw)}


def test_the_steps_command_lines():
    steps = _steps(learner_args=["--steps", "50"], iteration_args=["--workers", "1"])
    assert list(steps) == list(gpu_check.LIMITS)  # every step, in order, each with its limit
    assert all(s.limit_s == gpu_check.LIMITS[n] and s.skip is None for n, s in steps.items())
    python = [sys.executable]
    me = [*python, "-m", "qdray.bench.gpu_check"]
    assert steps["cuda"].argv == [*me, "cuda"]
    assert steps["wheels"].argv == [*me, "wheels", f"{ROOT}/wh", f"{ROOT}/wh/site"] + [
        "--max-mib",
        "60",
    ]
    assert steps["modules"].argv == [*me, "modules", f"{ROOT}/out"]
    assert [s.needed for s in steps.values()] == [True] * 3 + [False] * 4
    equality = steps["equality"]
    assert equality.env == {"QDRAY_REQUIRE_GPU": "1"}  # the GPU tests fail instead of skipping
    assert equality.argv[:3] == [*python, "-m", "pytest"] and equality.argv[-2:] == ["-k", "gpu"]
    assert "tests/gpu_test.py" in equality.argv
    assert all((ROOT / a).is_file() for a in equality.argv if a.startswith("tests/"))
    assert steps["iteration"].argv == [
        *(*python, "-m", "qdray.cli", "bench", "iteration", "--iterations", "2"),
        *("--cores", "16", "--set", "runtime.backend=local", "--set", "runtime.device=cuda"),
        *("--workers", "1"),
    ]
    assert (steps["iteration"].output, steps["iteration"].log) == (
        "iteration.json",
        "iteration.log",
    )
    assert steps["learner"].argv == [
        *(*python, "-m", "qdray.cli", "bench", "learner", "--device", "cuda", "--no-baseline"),
        *("--steps", "50"),
    ]
    assert steps["table"].argv == [*me, "table", f"{ROOT}/out", "--cores", "16"]
    assert steps["table"].always
    # Every command parses: the CLI's and gpu_check's own parsers take them.
    from qdray.cli import build_parser

    for name in ("iteration", "learner"):
        build_parser().parse_args(steps[name].argv[3:])


def test_a_dry_run_s_steps_go_on_without_a_gpu():
    steps = _steps(dry_run=True, ray_overhead_s=0.1)
    assert steps["cuda"].argv[-1] == steps["modules"].argv[-1] == "--dry-run"
    assert steps["wheels"].argv[-1] == "--dry-run"  # measured, not installed
    assert steps["equality"].env == {}  # the GPU tests skip
    iteration = steps["iteration"].argv
    assert "runtime.device=cpu" in iteration and "runtime.device=cuda" not in iteration
    assert "env.max_episode_steps=20" in iteration
    assert steps["learner"].skip and steps["table"].argv[-3:] == [
        "--ray-overhead-s",
        "0.1",
        "--allow-cpu",
    ]


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has a CUDA GPU")
def test_make_gpu_check_stops_at_once_where_torch_sees_no_gpu(tmp_path):
    make = ["make", "-s", "-C", str(ROOT), "gpu-check", f"GPU_PYTHON={sys.executable}"]
    make += [f"GPU_OUT={tmp_path / 'out'}", f"GPU_WHEELS={tmp_path / 'wheels'}"]
    out = subprocess.run(make, env=scrubbed_environ(), capture_output=True, text=True, timeout=120)
    assert out.returncode != 0
    assert gpu_check.NO_GPU in out.stdout
    files = sorted(p.name for p in (tmp_path / "out").iterdir())
    assert files == ["cuda.txt", "progress.json", "report.md"]  # nothing else ran
    progress = json.loads((tmp_path / "out" / "progress.json").read_text())
    assert progress["finished"] and progress["exit_status"] == 1
    statuses = [s["status"] for s in progress["steps"]]
    assert statuses[0] == "failed (exit status 1)"
    assert statuses[1:] == ["skipped: cuda did not pass"] * 6
    assert not (tmp_path / "wheels").exists()


def test_make_gpu_check_is_one_bounded_command_in_the_machines_python():
    def dry_make(*args):
        out = subprocess.run(
            [
                "make",
                "-n",
                "--no-print-directory",
                "-C",
                str(ROOT),
                "gpu-check",
                "GPU_PYTHON=python3.12",
                *args,
            ],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert out.returncode == 0, out.stderr
        return out.stdout.replace("\\\n", " ")

    text = dry_make()
    assert ".venv" not in text and "pip install -q -e" not in text
    assert f"PYTHONPATH={ROOT}" in text
    # The whole under `timeout`, a little past the budget the check keeps itself.
    assert "timeout -k 10 $((480 + 30)) env" in text
    assert "python3.12 -m qdray.bench.gpu_check run outputs/gpu-check --budget-s 480" in text
    assert "--dry-run" not in text
    assert dry_make("GPU_DRY_RUN=1").rstrip().endswith("--dry-run")
    assert "--budget-s 300" in dry_make("GPU_BUDGET_S=300")


def _py_step(name, code, **kw):
    return gpu_check.Step(name, [sys.executable, "-c", code], f"{name}.txt", **kw)


def test_a_step_past_its_limit_is_cut_and_the_next_runs(tmp_path, monkeypatch):
    monkeypatch.setattr(gpu_check, "MIN_STEP_S", 0.5)
    steps = [
        _py_step("first", "print('measured 1')", limit_s=30),
        _py_step("slow", "import time; print('started', flush=True); time.sleep(60)", limit_s=2),
        _py_step("broken", "raise SystemExit(3)", limit_s=30),
        _py_step("last", "print('the table')", limit_s=30, always=True),
    ]
    started = time.monotonic()
    assert gpu_check.run_steps(steps, tmp_path, budget_s=60) == 1
    assert time.monotonic() - started < 30
    progress = json.loads((tmp_path / "progress.json").read_text())
    assert [(s["step"], s["status"]) for s in progress["steps"]] == [
        ("first", "ok"),
        ("slow", "timed out after 2 s"),
        ("broken", "failed (exit status 3)"),
        ("last", "ok"),
    ]
    assert progress["steps"][0]["found"] == "measured 1"
    assert (tmp_path / "slow.txt").read_text() == "started\n"  # what it printed before the cut
    report = (tmp_path / "report.md").read_text()
    assert "| first | ok |" in report and "| slow | timed out after 2 s |" in report
    assert report.rstrip().endswith("the table")


def test_the_budget_bounds_the_whole_and_keeps_the_last_steps_time(tmp_path, monkeypatch):
    monkeypatch.setattr(gpu_check, "MIN_STEP_S", 0.5)
    steps = [
        _py_step("long", "import time; time.sleep(60)", limit_s=50),
        _py_step("next", "print('no time for me')", limit_s=50),
        _py_step("last", "print('the table')", limit_s=2, always=True),
    ]
    started = time.monotonic()
    assert gpu_check.run_steps(steps, tmp_path, budget_s=5) == 1
    assert time.monotonic() - started < 15
    progress = json.loads((tmp_path / "progress.json").read_text())
    (long, nxt, last) = progress["steps"]
    assert long["status"] == "timed out after 3 s" and long["limit_s"] == 3  # 5 s less 2 kept
    assert nxt["status"] == "skipped: out of time"
    assert last["status"] == "ok"


def test_sigterm_records_the_cut_and_ends_the_running_step(tmp_path):
    """The ``timeout`` around the check sends SIGTERM: the running step's process group is
    ended and the record says where the check was cut."""
    pid_file = tmp_path / "child.pid"
    code = textwrap.dedent(
        f"""
        import sys
        from pathlib import Path
        from qdray.bench import gpu_check as g
        sleeper = "import os, time; Path = __import__('pathlib').Path; "
        sleeper += "Path({str(pid_file)!r}).write_text(str(os.getpid())); time.sleep(120)"
        steps = [g.Step("first", [sys.executable, "-c", "print(1)"], "first.txt"),
                 g.Step("sleeper", [sys.executable, "-c", sleeper], "sleeper.txt", limit_s=120)]
        sys.exit(g.run_steps(steps, Path({str(tmp_path)!r}), budget_s=200))
        """
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", code], cwd=ROOT, env=scrubbed_environ(PYTHONPATH=str(ROOT))
    )
    for _ in range(600):
        if pid_file.is_file() and pid_file.read_text():
            break
        time.sleep(0.1)
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=30) == 1
    progress = json.loads((tmp_path / "progress.json").read_text())
    assert [(s["step"], s["status"]) for s in progress["steps"]] == [
        ("first", "ok"),
        ("sleeper", "cut: SIGTERM"),
    ]
    assert progress["finished"]
    with pytest.raises(ProcessLookupError):
        os.kill(int(pid_file.read_text()), 0)


#: An in-process iteration on a GPU machine (bench iteration's keys): 60,000 env steps of 20
#: actors, 3,000 a core-second as one process plays them, 2,000 as a worker of two actors does.
ITERATION = {
    "backend": "local",
    "workers": 1,
    "device": "cuda",
    "n_actors": 20,
    "env_steps_per_iteration": 60_000,
    "gradient_steps_per_iteration": 300.0,
    "update_ms_per_gradient_step": 4.0,
    "rollout_core_s_per_env_step": 1 / 3000,
    "archive_s": 0.01,
    "overhead_s": 0.005,
    "worker_rollouts": [{"actors": 2, "env_steps": 6000, "core_s_per_env_step": 1 / 2000}],
}
LEARNER = {"ant_maze": {"ms_per_step": 2.0, "ms_per_step_shared": 1.0, "device": "cuda"}}


def _write(folder, iteration, learner, preamble=""):
    (folder / "iteration.json").write_text(preamble + json.dumps(iteration, indent=2))
    if learner is not None:
        (folder / "learner.json").write_text(json.dumps(learner, indent=2))


def test_the_actor_split_is_the_runtime_s():
    from qdray.loop import slice_bounds

    # 20 actors over 15 workers: five play two, ten play one; the phase lasts two episodes.
    assert np.diff(slice_bounds(20, 15)).tolist().count(2) == 5
    assert cluster.largest_slice(20, 15) == 2
    assert [cluster.largest_slice(20, w) for w in (1, 2, 3, 7, 10, 19, 20)] == [
        20,
        10,
        7,
        3,
        2,
        2,
        1,
    ]
    assert cluster.largest_slice(4, 3) == 2
    # One core is left to the parameter server, the archive and the driver; no more than N.
    assert [cluster.projection_workers(20, c) for c in (1, 2, 16, 21, 64)] == [1, 1, 15, 20, 20]


def test_the_rollout_phase_is_the_busiest_worker_s_episodes_at_its_own_speed():
    p = cluster.project_iteration(ITERATION, 15)
    assert p["busiest_worker_actors"] == 2
    assert p["rollout_s"] == pytest.approx(2 * 3000 / 2000)  # two episodes of 3,000 steps
    assert p["rollout_speed"] == "one worker of 2 actors on one thread"
    # Without that worker's speed, the generation's in one process, and a name saying so: the
    # split alone makes the phase 1.5x the even spread (2 episodes, not 20 / 15).
    alone = {k: v for k, v in ITERATION.items() if k != "worker_rollouts"}
    q = cluster.project_iteration(alone, 15)
    assert q["rollout_s"] == pytest.approx(2 * 3000 / 3000)
    assert q["rollout_s"] / (60_000 / 15 / 3000) == pytest.approx(1.5)
    assert "no worker of 2 timed" in q["rollout_speed"]
    # On 10 workers every worker plays two: the same phase; on 2 workers, ten actors each.
    assert cluster.project_iteration(ITERATION, 10)["rollout_s"] == p["rollout_s"]
    assert cluster.project_iteration(alone, 2)["rollout_s"] == pytest.approx(10.0)


def test_the_overhead_is_ray_s():
    # In process: Ray's measured overhead replaces the driver's own (which Ray's includes).
    p = cluster.project_iteration(ITERATION, 15)
    assert p["overhead_s"] == cluster.RAY_OVERHEAD_S and p["overhead_in_process_s"] == 0.005
    assert cluster.project_iteration(ITERATION, 15, ray_overhead_s=0.2)["overhead_s"] == 0.2
    # On Ray: the iteration's own.
    on_ray = cluster.project_iteration({**ITERATION, "backend": "ray", "overhead_s": 0.04}, 15)
    assert on_ray["overhead_s"] == 0.04 and on_ray["overhead_in_process_s"] is None
    # The iteration: the phases one after the other.
    assert p["iteration_s"] == pytest.approx(3.0 + 1.2 + 0.01 + cluster.RAY_OVERHEAD_S, abs=1e-3)
    budget = cluster.project_budget(ITERATION, 16, gpu_ms_per_gradient_step=1.0)
    assert budget["iterations"] == 10_000 and budget["workers"] == 15
    assert budget["iteration_s"] == pytest.approx(
        3.0 + 0.3 + 0.01 + cluster.RAY_OVERHEAD_S, abs=1e-3
    )
    assert budget["total_hours"] == pytest.approx(10_000 * budget["iteration_s"] / 3600, abs=0.1)


def test_the_projection_comes_from_the_measurements(tmp_path, capsys):
    _write(tmp_path, ITERATION, LEARNER, preamble="a library's line before the JSON\n")
    assert gpu_check.main(["table", str(tmp_path)]) == 0
    printed = capsys.readouterr().out
    assert "600,000,000 env steps (10,000 iterations)" in printed
    assert "15 policy workers, the busiest playing 2 actors' episodes at 0.5 core-s" in printed
    projection = json.loads((tmp_path / "projection.json").read_text())
    rows = projection["rows"]
    assert [r["ms_per_gradient_step"] for r in rows] == [4.0, 2.0, 1.0]
    # Two episodes of 3,000 steps at 2,000 a core-second, then 300 steps of 4 ms.
    assert rows[0]["rollout_s"] == pytest.approx(3.0)
    assert rows[0]["update_s"] == pytest.approx(1.2)
    assert rows[2]["update_s"] == pytest.approx(0.3)
    assert rows[0]["overhead_s"] == cluster.RAY_OVERHEAD_S and projection["notes"] == []
    assert gpu_check.main(["table", str(tmp_path), "--ray-overhead-s", "1"]) == 0
    rows = json.loads((tmp_path / "projection.json").read_text())["rows"]
    assert rows[0]["overhead_s"] == 1.0


def test_a_cut_run_s_projection_takes_what_was_measured(tmp_path, capsys):
    """No learner.json (its step cut or failed): the iteration's row, and a note."""
    _write(tmp_path, ITERATION, None)
    assert gpu_check.main(["table", str(tmp_path)]) == 0
    projection = json.loads((tmp_path / "projection.json").read_text())
    assert len(projection["rows"]) == 1
    (note,) = projection["notes"]
    assert "learner.json is missing" in note and note in capsys.readouterr().out
    _write(tmp_path, ITERATION, {"ant_maze": {**LEARNER["ant_maze"], "device": "cpu"}})
    assert gpu_check.main(["table", str(tmp_path)]) == 0
    assert (
        "ran on 'cpu', not CUDA"
        in json.loads((tmp_path / "projection.json").read_text())["notes"][0]
    )


@pytest.mark.parametrize(
    ("iteration", "says"),
    [
        ({**ITERATION, "device": "cpu"}, "iteration.json's learner ran on 'cpu'"),
        ({**ITERATION, "update_ms_per_gradient_step": None}, "update_ms_per_gradient"),
    ],
)
def test_the_projection_refuses_what_was_not_measured_on_cuda(tmp_path, capsys, iteration, says):
    _write(tmp_path, iteration, LEARNER)
    assert gpu_check.main(["table", str(tmp_path)]) == 1
    assert says in capsys.readouterr().err
    # A dry run's CPU numbers pass, labelled.
    if iteration["device"] == "cpu":
        assert gpu_check.main(["table", str(tmp_path), "--allow-cpu"]) == 0
        assert "A dry run's numbers, measured on 'cpu'" in capsys.readouterr().out


def test_a_missing_step_output_is_named(tmp_path, capsys):
    assert gpu_check.main(["table", str(tmp_path)]) == 1
    assert "iteration.json is missing" in capsys.readouterr().err


def _measured(**phases):
    """bench_iteration's keys with these phases (the rest as ITERATION)."""
    return {**ITERATION, "device": "cpu", **phases}


@pytest.mark.parametrize(
    ("ray_rollout_s", "ray_iteration_s", "within"),
    [(30.0, 54.3, True), (38.0, 62.0, False), (30.0, 70.0, False)],
)
def test_bench_projection_compares_the_projection_with_a_ray_iteration(
    monkeypatch, ray_rollout_s, ray_iteration_s, within
):
    """The comparison's own logic, with the two benchmarks stubbed (no timing): the projection
    from the in-process iteration (its worker of 10 actors at 1 ms a step: 30 s of rollouts),
    against the Ray iteration, phase by phase."""
    calls = []

    def fake_bench_iteration(workers, overrides, slices=(), **kw):
        calls.append((workers, list(overrides), list(slices)))
        if "runtime.backend=local" in overrides:
            return _measured(
                update_ms_per_gradient_step=80.0,
                worker_rollouts=[{"actors": 10, "env_steps": 30_000, "core_s_per_env_step": 1e-3}],
            )
        return _measured(
            backend="ray",
            rollout_s=ray_rollout_s,
            update_s=24.0,
            archive_s=0.01,
            overhead_s=0.05,
            iteration_s=ray_iteration_s,
        )

    monkeypatch.setattr(cluster, "bench_iteration", fake_bench_iteration)
    result = cluster.bench_projection(workers=2, overrides=["td3.batch_mode=shared"])
    # In process with the busiest worker's slice of 2 workers timed, then on Ray with 2 workers.
    assert calls == [
        (1, ["td3.batch_mode=shared", "runtime.backend=local"], [10]),
        (2, ["td3.batch_mode=shared", "runtime.backend=ray"], []),
    ]
    projected = result["projected"]
    assert projected["rollout_s"] == pytest.approx(30.0)  # 10 actors x 3,000 steps x 1 ms
    assert projected["update_s"] == pytest.approx(24.0)  # 300 steps x 80 ms
    assert projected["overhead_s"] == cluster.RAY_OVERHEAD_S
    assert projected["iteration_s"] == pytest.approx(54.073, abs=1e-3)
    assert result["measured"]["iteration_s"] == ray_iteration_s
    assert result["ratio"] == pytest.approx(ray_iteration_s / projected["iteration_s"], abs=1e-3)
    assert result["phase_ratios"]["rollout_s"] == pytest.approx(ray_rollout_s / 30.0, abs=1e-3)
    assert result["tolerance"] == 0.25 and result["within_tolerance"] is within


def test_qdray_bench_projection_prints_both_and_fails_beyond_the_tolerance(monkeypatch, capsys):
    from qdray import cli

    def fake(**kw):
        ratio = 1.4 if kw["tolerance"] < 0.3 else 1.0
        return {
            "workers": kw["workers"],
            "projected": {"iteration_s": 10.0, "rollout_s": 2.0},
            "measured": {"iteration_s": 10.0 * ratio, "rollout_s": 2.0},
            "ratio": ratio,
            "phase_ratios": {"rollout_s": 1.0},
            "tolerance": kw["tolerance"],
            "within_tolerance": abs(ratio - 1) <= kw["tolerance"],
        }

    monkeypatch.setattr(cluster, "bench_projection", fake)
    assert cli.main(["bench", "projection", "--workers", "2"]) == 1
    err = capsys.readouterr().err
    assert "2 workers, an iteration projected 10.00 s" in err and "measured on Ray 14.00 s" in err
    assert "ratio 1.4" in err and "NOT within 25%" in err
    assert cli.main(["bench", "projection", "--tolerance", "0.5"]) == 0
    assert "within 50%" in capsys.readouterr().err


@pytest.mark.slow
@pytest.mark.time_limit(400)
def test_the_dry_run_runs_the_whole_script(tmp_path):
    """``make gpu-check GPU_DRY_RUN=1`` on this machine: every step runs (the learner's, CUDA
    only, is skipped) and the record says so."""
    make = ["make", "-s", "-C", str(ROOT), "gpu-check", f"GPU_PYTHON={sys.executable}"]
    make += [f"GPU_OUT={tmp_path}", f"GPU_WHEELS={tmp_path / 'wheels'}", "GPU_DRY_RUN=1"]
    out = subprocess.run(make, env=scrubbed_environ(), capture_output=True, text=True, timeout=390)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    progress = json.loads((tmp_path / "progress.json").read_text())
    statuses = {s["step"]: s["status"] for s in progress["steps"]}
    assert list(statuses) == list(gpu_check.LIMITS)
    assert statuses.pop("learner").startswith("skipped: a dry run")
    assert set(statuses.values()) == {"ok"}
    assert progress["finished"] and progress["exit_status"] == 0 and progress["dry_run"]
    assert "A dry run's numbers, measured on 'cpu'" in (tmp_path / "projection.md").read_text()
    assert "gpu-check: a dry run done in" in out.stdout
