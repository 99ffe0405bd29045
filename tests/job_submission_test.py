"""`make submit` to a cluster that is not the submitter's environment: a head started from another
Python environment, one without qdray installed (only its dependencies), and a tracking server
on loopback that the job's runs log to. qdray reaches the cluster in the job's working dir."""

import os
import socket
import subprocess
import sys
import sysconfig
import time

import pytest
from conftest import BIN, ROOT, free_port, free_ports, scrubbed_environ

from qdray.distributed.head import stop_head

# Starts a Ray cluster or runs experiments end to end: `make test-fast` skips it.
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def cluster_python(tmp_path_factory) -> tuple[object, dict]:
    """A virtual environment that sees qdray's dependencies (this environment's packages, read
    as a plain path) but not qdray; its ``ray`` command; the environment to run it in."""
    venv = tmp_path_factory.mktemp("cluster") / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", venv], check=True)
    purelib = sysconfig.get_paths()["purelib"]
    site = next((venv / "lib").glob("python3*/site-packages"))
    # A path, not a site dir: the editable install's .pth file there is not run, so no qdray.
    (site / "dependencies.pth").write_text(purelib + "\n")
    ray = venv / "bin" / "ray"
    ray.write_text(f"#!{venv}/bin/python\nfrom ray.scripts.scripts import main\nmain()\n")
    ray.chmod(0o755)
    env = scrubbed_environ(PATH=f"{venv / 'bin'}:/usr/bin:/bin")
    env.pop("VIRTUAL_ENV", None)
    probe = (
        "import ray, torch, mlflow\ntry:\n import qdray\nexcept ImportError:\n print('no qdray')"
    )
    out = subprocess.run(
        [venv / "bin" / "python", "-c", probe], env=env, cwd=venv, capture_output=True, text=True
    )
    assert out.stdout.strip() == "no qdray", out.stdout + out.stderr
    return venv, env


@pytest.fixture(scope="module")
def head(cluster_python):
    venv, env = cluster_python
    port, dashboard, agent, metrics = free_ports(4)
    subprocess.run(
        [
            venv / "bin" / "ray",
            "start",
            "--head",
            f"--port={port}",
            "--node-ip-address=127.0.0.1",
            "--dashboard-host=127.0.0.1",
            f"--dashboard-port={dashboard}",
            f"--dashboard-agent-listen-port={agent}",
            f"--metrics-export-port={metrics}",
            "--num-cpus=2",
            "--disable-usage-stats",
        ],
        check=True,
        capture_output=True,
        env=env,
        cwd=venv.parent,
        timeout=180,
    )
    try:
        yield f"http://127.0.0.1:{dashboard}"
    finally:
        stop_head(port)


@pytest.fixture(scope="module")
def tracking_server(tmp_path_factory):
    """``mlflow server`` on loopback, as ``make mlflow-server`` starts it."""
    where = tmp_path_factory.mktemp("tracking")
    port = free_port()
    server = subprocess.Popen(
        [
            BIN / "mlflow",
            "server",
            "--backend-store-uri",
            f"sqlite:///{where / 'mlflow.db'}",
            "--artifacts-destination",
            str(where / "mlruns"),
            "--serve-artifacts",
            "--host",
            "127.0.0.1",
            "--port",
            str(port),
            "--workers",
            "1",
        ],
        cwd=where,
        env=scrubbed_environ(),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    uri = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 120
    while True:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                break
        assert server.poll() is None and time.monotonic() < deadline, "mlflow server did not start"
        time.sleep(0.5)
    try:
        yield uri
    finally:
        os.killpg(server.pid, 15)
        server.wait(timeout=30)


def test_make_submit_runs_on_a_cluster_without_qdray_and_logs_to_its_server(head, tracking_server):
    make = [
        "make",
        "-s",
        "submit",
        f"RAY_JOBS={head}",
        f"TRACKING_URI={tracking_server}",
        "CONFIG=experiments/point_maze/smoke.toml",
        "SEED=3",
        "SUBMIT_ARGS=--max-env-steps 2400 --quiet",
    ]
    # A head just started may not have its job agent up yet ("No available agent to submit
    # job"); nothing was submitted then, so asking again is safe. The test goes on when the
    # agent takes the job, however long it takes to come up; the deadline is a guard only.
    deadline = time.monotonic() + 600
    while True:
        out = subprocess.run(
            make, capture_output=True, text=True, env=scrubbed_environ(), timeout=900, cwd=ROOT
        )
        if "No available agent" not in out.stderr + out.stdout or time.monotonic() > deadline:
            break
        time.sleep(5)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    assert "succeeded" in out.stdout + out.stderr
    # the job ran its entrypoint in the cluster's Python, not this checkout's environment
    assert str(BIN) not in out.stdout + out.stderr

    from mlflow.tracking import MlflowClient

    client = MlflowClient(tracking_uri=tracking_server)
    (run,) = client.search_runs([client.get_experiment_by_name("qdray-smoke").experiment_id])
    assert run.info.status == "FINISHED"
    assert run.data.params["runtime.backend"] == "ray" and run.data.params["seed"] == "3"
    assert run.data.metrics["summary/env_steps"] >= 2400
    artifacts = {a.path for a in client.list_artifacts(run.info.run_id)}
    assert {"summary.json", "archive.csv", "config.toml"} <= artifacts
