"""The Ray runtime's arithmetic, without Ray: the CPUs each actor asks for, the parameter
server's GPU, and where each actor is placed (tests/distributed_test.py runs them on Ray)."""

import pytest
from conftest import SMOKE

from qdray.config import ConfigError, load_config
from qdray.distributed.runtime import (
    actor_placements,
    actor_requests,
    parameter_server_gpus,
    plan_resources,
)


@pytest.mark.parametrize("cpus, workers", [(2, 1), (2, 3), (1, 1), (16, 8)])
def test_resources_fit_the_cluster(cpus, workers):
    plan = plan_resources(cpus, workers)
    total = plan["parameter_server"] + plan["archive"] + workers * plan["worker"]
    assert total <= cpus + 1e-9
    assert min(plan.values()) > 0


def test_the_parameter_server_asks_for_a_gpu_when_there_is_one():
    assert parameter_server_gpus("auto", 0.0) == 0.0
    assert parameter_server_gpus("auto", 4.0) == 1.0
    assert parameter_server_gpus("cuda", 1.0) == 1.0
    assert parameter_server_gpus("cpu", 4.0) == 0.0
    with pytest.raises(ConfigError, match="has no GPU"):
        parameter_server_gpus("cuda", 0.0)


def test_in_a_member_s_placement_group_each_actor_starts_in_its_own_bundle(monkeypatch):
    cfg = load_config(SMOKE, ["runtime.workers=3", "runtime.cpus=4.75"])
    requests = actor_requests(cfg, {"CPU": 16.0})
    assert requests == [{"CPU": 1.0}, {"CPU": 0.25}, *[{"CPU": 1.0}] * 3]
    assert actor_requests(cfg, {"CPU": 16.0, "GPU": 2.0})[0] == {"CPU": 1.0, "GPU": 1.0}

    class Group:  # what ray.util.get_current_placement_group returns in a sweep's trial
        bundle_specs = [{"CPU": 0.25}, *requests]

    group = Group()
    monkeypatch.setattr("ray.util.get_current_placement_group", lambda: group)
    placed = [p["scheduling_strategy"] for p in actor_placements(requests)]
    assert [s.placement_group for s in placed] == [group] * 5
    assert [s.placement_group_bundle_index for s in placed] == [1, 2, 3, 4, 5]
    # A group of another shape: Ray puts each actor in any bundle with room.
    group.bundle_specs = [{"CPU": 0.25}, {"CPU": 4.75}]
    assert actor_placements(requests) == [{}] * 5
    # No group: the workers spread over the nodes (tests/spread_test.py: on Ray).
    monkeypatch.setattr("ray.util.get_current_placement_group", lambda: None)
    assert actor_placements(requests) == [{}, {}, *[{"scheduling_strategy": "SPREAD"}] * 3]
