"""The policy workers of a run outside a placement group spread over a cluster's nodes even
where one node has room for the whole run: on two nodes of 6 CPUs, Ray's default (hybrid)
placement keeps every actor on one node (under half its CPUs taken), so only the workers' SPREAD
strategy (``qdray.distributed.runtime.actor_placements``) puts one on each node.
(``tests/multinode_test.py``'s nodes of 3 CPUs spread under Ray's default too.)"""

from __future__ import annotations

import pytest
import ray
from conftest import SMOKE
from ray.cluster_utils import Cluster

from qdray.config import load_config
from qdray.distributed import RayParts
from qdray.loop import RunSeeds

# Starts a Ray cluster: `make test-fast` skips it; a hung start fails the test.
pytestmark = [pytest.mark.slow, pytest.mark.time_limit(300)]

NODE_CPUS = 6


@pytest.fixture(scope="module")
def two_roomy_nodes():
    if ray.is_initialized():
        ray.shutdown()
    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": NODE_CPUS})
    try:
        cluster.add_node(num_cpus=NODE_CPUS)
        cluster.wait_for_nodes()
        ray.init(address=cluster.address, log_to_driver=False)
        yield cluster
    finally:
        ray.shutdown()
        cluster.shutdown()


def _worker_nodes(cfg) -> list[str]:
    parts = RayParts(cfg, RunSeeds(cfg.seed))
    try:
        return parts.placement()["workers"]
    finally:
        parts.shutdown()


def test_the_workers_spread_over_nodes_that_each_hold_the_whole_run(two_roomy_nodes, monkeypatch):
    assert len([n for n in ray.nodes() if n["Alive"]]) == 2
    cfg = load_config(SMOKE, ["runtime.workers=2", "tracking.enabled=false"])
    # The premise: without a strategy, Ray puts both workers on one node (the parameter server,
    # 1 CPU, the archive, 0.25, and two workers of 1 CPU each, leave a node under half taken).
    import qdray.distributed.runtime as runtime

    placements = runtime.actor_placements
    with monkeypatch.context() as m:
        m.setattr(runtime, "actor_placements", lambda requests: [{} for _ in requests])
        assert len(set(_worker_nodes(cfg))) == 1
    assert runtime.actor_placements is placements
    assert len(set(_worker_nodes(cfg))) == 2  # SPREAD: one policy worker on each node
