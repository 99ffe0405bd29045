"""``make gpu-check``'s path without the GPU: what it imports works in a Python that has neither
Ray nor MLflow (the GPU machine's own), a tiny in-process ANT-MAZE iteration bench runs there, the
check stops at once where torch sees no GPU, and the projection refuses numbers not measured on
CUDA."""

import json
import subprocess
import sys
import textwrap

import pytest
import torch
from conftest import ROOT, scrubbed_environ

from qdray.bench import gpu_check

#: A Python in which ``import ray`` and ``import mlflow`` (and their submodules) fail, as on the
#: GPU machine: a finder ahead of all others refuses them.
WITHOUT_SERVICES = textwrap.dedent(
    """
    import importlib.abc, sys

    class NoServices(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in ("ray", "mlflow"):
                raise ImportError(f"{name} is not installed here (gpu_check_test)")
            return None

    sys.meta_path.insert(0, NoServices())
    """
)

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


def _run_without_services(code: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", WITHOUT_SERVICES + code],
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
    (projection,) = result["projections"]
    assert projection["cores"] == 16 and projection["workers"] == 2  # no more than N actors


def test_the_finder_would_catch_a_module_level_import():
    """The test above can fail: a module that imports Ray at import time breaks under it."""
    out = _run_without_services("import qdray.distributed")
    assert out.returncode != 0
    assert "ray is not installed here" in out.stderr


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has a CUDA GPU")
def test_make_gpu_check_stops_at_once_where_torch_sees_no_gpu(tmp_path):
    make = ["make", "-s", "-C", str(ROOT), "gpu-check", f"GPU_PYTHON={sys.executable}"]
    make += [f"GPU_OUT={tmp_path / 'out'}", f"GPU_WHEELS={tmp_path / 'wheels'}"]
    out = subprocess.run(make, env=scrubbed_environ(), capture_output=True, text=True, timeout=120)
    assert out.returncode != 0
    assert gpu_check.NO_GPU in out.stderr
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["started"]  # nothing ran
    assert not (tmp_path / "wheels").exists()


def test_make_gpu_check_uses_the_machines_python_without_an_install():
    out = subprocess.run(
        ["make", "-n", "-C", str(ROOT), "gpu-check", "GPU_PYTHON=python3.12"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0, out.stderr
    assert ".venv" not in out.stdout and "pip install -q -e" not in out.stdout
    assert f"PYTHONPATH={ROOT}" in out.stdout
    assert "python3.12 -m qdray.cli bench learner --device cuda --no-baseline" in out.stdout
    assert "--set runtime.backend=local --set runtime.device=cuda" in out.stdout
    assert "QDRAY_REQUIRE_GPU=1" in out.stdout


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
    "overhead_s": 0.05,
}
LEARNER = {"ant_maze": {"ms_per_step": 2.0, "ms_per_step_shared": 1.0, "device": "cuda"}}


def _write(folder, iteration, learner, preamble=""):
    (folder / "iteration.json").write_text(preamble + json.dumps(iteration, indent=2))
    (folder / "learner.json").write_text(json.dumps(learner, indent=2))


def test_the_projection_comes_from_the_measurements(tmp_path, capsys):
    _write(tmp_path, ITERATION, LEARNER, preamble="a library's line before the JSON\n")
    assert gpu_check.main(["table", str(tmp_path)]) == 0
    printed = capsys.readouterr().out
    assert "600,000,000 env steps (10,000 iterations)" in printed
    rows = json.loads((tmp_path / "projection.json").read_text())["rows"]
    assert [r["ms_per_gradient_step"] for r in rows] == [4.0, 2.0, 1.0]
    # The busiest of 15 workers plays two episodes of 3,000 steps at 3,000 a core-second, then
    # 300 steps of 4 ms.
    assert rows[0]["rollout_s"] == pytest.approx(2.0)
    assert rows[0]["update_s"] == pytest.approx(1.2)
    assert rows[2]["update_s"] == pytest.approx(0.3)


@pytest.mark.parametrize(
    ("iteration", "learner", "says"),
    [
        ({**ITERATION, "device": "cpu"}, LEARNER, "iteration.json's learner ran on 'cpu'"),
        (ITERATION, {"ant_maze": {**LEARNER["ant_maze"], "device": "cpu"}}, "not CUDA"),
        ({**ITERATION, "update_ms_per_gradient_step": None}, LEARNER, "update_ms_per_gradient"),
        (ITERATION, {}, "learner.json has no ant_maze row"),
    ],
)
def test_the_projection_refuses_what_was_not_measured_on_cuda(
    tmp_path, capsys, iteration, learner, says
):
    _write(tmp_path, iteration, learner)
    assert gpu_check.main(["table", str(tmp_path)]) == 1
    assert says in capsys.readouterr().err


def test_a_missing_step_output_is_named(tmp_path, capsys):
    assert gpu_check.main(["table", str(tmp_path)]) == 1
    assert "iteration.json is missing" in capsys.readouterr().err
