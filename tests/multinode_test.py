"""A run over two Ray nodes started the way users start them (``ray start --head``, then
``ray start --address=...`` with its own CPUs), on free ports: its workers on both nodes, its
metrics those of the one-node run; a sweep's member larger than a node placed across both;
``qdray run`` joining that head, or not, and saying which; ``qdray ray-stop`` stopping that
cluster and nothing else."""

from __future__ import annotations

import re
import subprocess

import pytest
import ray
from conftest import BIN, ROOT, SMOKE, free_ports, mlflow_client, scrubbed_environ

from qdray.config import load_config
from qdray.distributed import RayParts
from qdray.distributed.head import head_pids, stop_head
from qdray.loop import QDRL, RunSeeds, train

# Starts a Ray cluster or runs experiments end to end: `make test-fast` skips it.
pytestmark = pytest.mark.slow

CFG = [f"qdrl.max_env_steps={3600}", "runtime.workers=2", "tracking.enabled=false"]


def _ray_start(*args: str, agent: int, metrics: int) -> None:
    out = subprocess.run(
        [
            BIN / "ray",
            "start",
            "--node-ip-address=127.0.0.1",
            "--disable-usage-stats",
            *args,
            f"--dashboard-agent-listen-port={agent}",
            f"--metrics-export-port={metrics}",
        ],
        capture_output=True,
        text=True,
        env=scrubbed_environ(PATH=f"{BIN}:{scrubbed_environ()['PATH']}"),
        timeout=180,
    )
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-2000:]


def _metrics(reports):
    return [{k: v for k, v in r.metrics.items() if not k.startswith("time/")} for r in reports]


def _train(cfg):
    parts = RayParts(cfg, RunSeeds(cfg.seed))
    reports = []
    train(QDRL(cfg, parts), cfg.qdrl.max_env_steps, reports.append)
    placement = parts.placement()
    parts.shutdown()
    return reports, placement


@pytest.fixture(scope="module")
def one_node_reports():
    """The run on one node (an embedded Ray of 6 CPUs), before the two-node cluster starts.
    (Logical CPUs: 3 a node leaves room for a worker beside the parameter server and the
    archive, so that the workers can spread.)"""
    if ray.is_initialized():
        ray.shutdown()
    ray.init(address="local", num_cpus=6, include_dashboard=False, log_to_driver=False)
    reports, placement = _train(load_config(SMOKE, CFG))
    ray.shutdown()
    assert len(set(placement["workers"])) == 1
    return reports


@pytest.fixture(scope="module")
def two_nodes(one_node_reports):
    # Every port the two nodes listen on, distinct (ports drawn one at a time may repeat).
    port, head_agent, head_metrics, agent, metrics = free_ports(5)
    head = ("--head", f"--port={port}", "--num-cpus=3", "--include-dashboard=false")
    _ray_start(*head, agent=head_agent, metrics=head_metrics)
    try:
        _ray_start(f"--address=127.0.0.1:{port}", "--num-cpus=3", agent=agent, metrics=metrics)
        yield port
    finally:
        if ray.is_initialized():
            ray.shutdown()
        stop_head(port)


def test_a_run_spans_both_nodes_and_computes_what_one_node_computes(two_nodes, one_node_reports):
    ray.init(address=f"127.0.0.1:{two_nodes}", log_to_driver=False)
    try:
        assert len([n for n in ray.nodes() if n["Alive"]]) == 2
        reports, placement = _train(load_config(SMOKE, CFG))
    finally:
        ray.shutdown()
    assert len(set(placement["workers"])) == 2  # one policy worker on each node
    assert len(reports) == len(one_node_reports) >= 3
    assert _metrics(reports) == _metrics(one_node_reports)


def _qdray_run(cwd, *args):
    return subprocess.run(
        [
            BIN / "qdray",
            "run",
            SMOKE,
            "--quiet",
            "--max-env-steps",
            "1200",
            "--set",
            "tracking.enabled=false",
            *args,
        ],
        cwd=cwd,
        env=scrubbed_environ(),
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_qdray_run_joins_the_head_started_here_and_says_so(two_nodes, tmp_path):
    joined = _qdray_run(tmp_path)
    assert joined.returncode == 0, joined.stderr[-3000:]
    lines = [line for line in joined.stderr.splitlines() if "joined the Ray cluster" in line]
    # The host is the address Ray gave the head's GCS (its node's IP on this machine).
    assert len(lines) == 1 and re.fullmatch(
        rf"qdray: joined the Ray cluster at [\d.]+:{two_nodes} \(the head ray start started on "
        r"this machine; 2 nodes, 6 CPUs\); --address local runs on an embedded Ray instead",
        lines[0],
    ), joined.stderr[-3000:]

    embedded = _qdray_run(tmp_path, "--address", "local")
    assert embedded.returncode == 0, embedded.stderr[-3000:]
    assert "joined the Ray cluster" not in embedded.stderr
    assert "Started a local Ray instance" in embedded.stderr


def test_a_sweep_member_larger_than_a_node_runs_across_both(two_nodes, tmp_store):
    # 5 CPUs on nodes of 3: the trial's bundle (0.25), the parameter server's (1), the
    # archive's (0.25) and four workers' of 0.875 CPUs, which no node holds all four of. (Two
    # bundles, the trial's and 4.75 CPUs for its actors, would fit on no node: the sweep was
    # refused, and without that check it waits for ever.)
    path = tmp_store / "span.toml"
    path.write_text(
        f"""name = "span"
experiment = "qdray-sweep-test"
cpus_per_member = 5
member_backend = "ray"

[grid]
config = ["{SMOKE}"]
seed = [0]

[set]
"qdrl.max_env_steps" = 1200
"runtime.workers" = 4
"""
    )
    ray.init(address=f"127.0.0.1:{two_nodes}", log_to_driver=False)
    try:
        before = set(ray._private.state.actors())
        done = subprocess.run(
            [BIN / "qdray", "sweep", path, "--quiet", "--address", f"127.0.0.1:{two_nodes}"],
            cwd=tmp_store,
            env=scrubbed_environ(),
            capture_output=True,
            text=True,
            timeout=300,
        )
        actors = [a for i, a in ray._private.state.actors().items() if i not in before]
    finally:
        ray.shutdown()
    assert done.returncode == 0, done.stderr[-3000:]
    client = mlflow_client(tmp_store)
    experiment = client.get_experiment_by_name("qdray-sweep-test").experiment_id
    (run,) = client.search_runs([experiment], filter_string="tags.`qdray.role` = 'member'")
    assert run.info.status == "FINISHED" and run.data.metrics["summary/env_steps"] >= 1200
    workers = [a for a in actors if a["ActorClassName"].endswith("PolicyWorker")]
    assert len(workers) == 4
    assert len({a["Address"]["NodeID"] for a in workers}) == 2  # the member spans both nodes


def test_ray_stop_stops_that_cluster_and_no_other(two_nodes):
    # Another Ray on this machine: an embedded one, as a user's run or a sweep would start.
    ray.init(address="local", num_cpus=1, include_dashboard=False, log_to_driver=False)
    try:
        assert head_pids(two_nodes)
        # As users call it: make's own command line names the port too (RAY_PORT=...).
        stopped = subprocess.run(
            ["make", "-s", "ray-stop", f"RAY_PORT={two_nodes}"],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert stopped.returncode == 0, stopped.stdout + stopped.stderr
        assert f"stopped the Ray head on port {two_nodes}" in stopped.stdout
        assert head_pids(two_nodes) == []  # the head and the second node
        assert ray.get(ray.put(7)) == 7  # the embedded Ray still answers
    finally:
        ray.shutdown()
