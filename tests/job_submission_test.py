"""`ray job submit` against a real local head started the way users start it (`make ray-start`)."""

import json
import os
import re
import signal
import socket
import subprocess
import tempfile
import time
from pathlib import Path

import pytest
from conftest import BIN, ROOT

# Starts a Ray cluster or runs experiments end to end: `make test-fast` skips it.
pytestmark = pytest.mark.slow

GCS_PORT, DASHBOARD_PORT = "6391", "8276"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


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
            # Not the default 52365: a Ray already running on the machine (a sweep's embedded
            # one) may hold it, and the head's job agent then never comes up ("No available
            # agent to submit job").
            f"--dashboard-agent-listen-port={_free_port()}",
            "--num-cpus=2",
            "--disable-usage-stats",
        ],
        check=True,
        capture_output=True,
        env=env,
        timeout=180,
    )
    yield env
    _stop_head(GCS_PORT)


def _stop_head(port: str) -> None:
    """Stops the processes of the head on ``port`` only. (``ray stop`` would stop every Ray on
    the machine, a user's embedded Ray or a running sweep included.)"""
    # Every process of the head names the GCS's port in an argument (host:port, whatever
    # address Ray picked for the node, or --gcs_server_port=port).
    marker = re.compile(rb"[:=]" + port.encode() + rb"(\x00|$)")

    def head_pids() -> list[int]:
        pids = []
        for proc in Path("/proc").iterdir():
            if not proc.name.isdigit():
                continue
            try:
                cmdline = (proc / "cmdline").read_bytes()
            except OSError:
                continue
            if marker.search(cmdline):
                pids.append(int(proc.name))
        return pids

    for sig, wait_s in ((signal.SIGTERM, 10.0), (signal.SIGKILL, 5.0)):
        for pid in head_pids():
            try:
                os.kill(pid, sig)
            except ProcessLookupError:
                pass
        deadline = time.monotonic() + wait_s
        while head_pids() and time.monotonic() < deadline:
            time.sleep(0.2)
        if not head_pids():
            break
    # `ray start` recorded the head as the machine's current cluster, which a later plain
    # `ray.init()` would try to join: forget it, as `ray stop` does.
    current = Path(tempfile.gettempdir()) / "ray" / "ray_current_cluster"
    if current.is_file() and current.read_text().strip().endswith(f":{port}"):
        current.unlink()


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
