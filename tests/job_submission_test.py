"""`ray job submit` against a real local head started the way users start it (`make ray-start`)."""

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
GCS_PORT, DASHBOARD_PORT = "6391", "8276"


@pytest.fixture(scope="module")
def head():
    env = {**os.environ, "PATH": f"{BIN}:{os.environ['PATH']}"}
    subprocess.run(
        [
            BIN / "ray",
            "start",
            "--head",
            f"--port={GCS_PORT}",
            "--node-ip-address=127.0.0.1",
            "--dashboard-host=127.0.0.1",
            f"--dashboard-port={DASHBOARD_PORT}",
            "--num-cpus=2",
            "--disable-usage-stats",
        ],
        check=True,
        capture_output=True,
        env=env,
        timeout=180,
    )
    yield env
    subprocess.run([BIN / "ray", "stop", "--force"], capture_output=True, env=env, timeout=120)


def test_submitted_run_succeeds_and_logs_to_mlflow(head, tmp_path):
    store = tmp_path / "mlflow.db"
    summary = tmp_path / "summary.json"
    runtime_env = {"env_vars": {"MLFLOW_TRACKING_URI": f"sqlite:///{store}"}}
    submit = [
        BIN / "ray",
        "job",
        "submit",
        "--address",
        f"http://127.0.0.1:{DASHBOARD_PORT}",
        "--working-dir",
        str(ROOT),
        "--runtime-env-json",
        json.dumps(runtime_env),
        "--",
        str(BIN / "python"),
        "-m",
        "qdray.cli",
        "run",
        "experiments/point_maze/smoke.toml",
        "--max-env-steps",
        "2400",
        "--summary",
        str(summary),
        "--quiet",
    ]
    # A head just started may not have its job agent up yet ("No available agent to submit
    # job"); nothing was submitted then, so asking again is safe.
    for _ in range(12):
        out = subprocess.run(
            submit, capture_output=True, text=True, env=head, timeout=900, cwd=ROOT
        )
        if "No available agent" not in out.stderr + out.stdout:
            break
        time.sleep(5)
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-2000:]
    assert "succeeded" in out.stdout + out.stderr
    result = json.loads(summary.read_text())
    assert result["env_steps"] >= 2400

    from mlflow.tracking import MlflowClient

    run = MlflowClient(tracking_uri=f"sqlite:///{store}").get_run(result["mlflow_run_id"])
    assert run.info.status == "FINISHED"
    assert run.data.params["runtime.backend"] == "ray"
