"""`qdray sweep`: the grid, its checks, a real sweep on Ray Tune, and a sweep interrupted and
started again."""

import json
import os
import re
import signal
import subprocess
import time
from pathlib import Path

import pytest
from conftest import BIN, ROOT, SMOKE, mlflow_client, scrubbed_environ

from qdray.config import ConfigError
from qdray.sweep import load_sweep, member_bundles, member_file_name, placement_error, plan

# Starts a Ray cluster or runs experiments end to end: `make test-fast` skips it.
pytestmark = pytest.mark.slow


def write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def sweep_file(tmp_path, name="tiny", grid="seed = [0, 1]", extra="", steps=2000) -> Path:
    return write(
        tmp_path / f"{name}.toml",
        f"""name = "{name}"
experiment = "qdray-sweep-test"
{extra}
[grid]
config = ["{SMOKE}"]
{grid}

[set]
"qdrl.max_env_steps" = {steps}
""",
    )


def test_the_grid_is_the_product_of_its_axes(tmp_path):
    path = sweep_file(tmp_path, grid='seed = [0, 1, 2]\n"qdrl.variant" = ["qd-td3", "q-td3"]')
    sweep = load_sweep(path, ["td3.lr=1e-3"])
    assert [m.key for m in sweep.members] == [
        f"smoke,seed={s},variant={v}" for s in (0, 1, 2) for v in ("qd-td3", "q-td3")
    ]
    m = sweep.members[3]
    assert (m.cfg.seed, m.cfg.qdrl.variant, m.cfg.qdrl.max_env_steps) == (1, "q-td3", 2000)
    assert m.cfg.td3.lr == 1e-3  # the command line's override reaches every member
    assert {x.cfg.tracking.experiment for x in sweep.members} == {"qdray-sweep-test"}
    assert {x.cfg.runtime.backend for x in sweep.members} == {"local"}
    assert m.cfg.tracking.run_name == m.key


def test_a_member_in_process_holds_its_cpus_as_learner_threads(tmp_path, monkeypatch):
    # Not the machine's cores, which members side by side would each take (6x slower on two).
    monkeypatch.setattr("qdray.config.usable_cores", lambda: 16)
    m = load_sweep(sweep_file(tmp_path, extra="cpus_per_member = 4"), ["runtime.torch_threads=0"])
    assert m.members[0].cfg.runtime.cpus == 4.0
    assert m.members[0].cfg.runtime.learner_threads() == 4
    one = load_sweep(sweep_file(tmp_path, grid="seed = [0]"), ["runtime.torch_threads=0"])
    assert one.members[0].cfg.runtime.learner_threads() == 1  # the default cpus_per_member
    mine = load_sweep(sweep_file(tmp_path, extra="cpus_per_member = 4"), ["runtime.cpus=2"])
    assert mine.members[0].cfg.runtime.cpus == 2.0  # a member's own runtime.cpus is kept


def test_order_makes_its_keys_vary_slowest_and_keeps_the_keys(tmp_path):
    (tmp_path / "cfg").mkdir()
    for name in ("a", "b"):
        write(tmp_path / "cfg" / f"{name}.toml", SMOKE.read_text())
    grid = '[grid]\nconfig = ["cfg/a.toml", "cfg/b.toml"]\nseed = [0, 1]\n'
    as_written = load_sweep(write(tmp_path / "w.toml", grid))
    assert [m.key for m in as_written.members] == ["a,seed=0", "a,seed=1", "b,seed=0", "b,seed=1"]
    reordered = load_sweep(write(tmp_path / "r.toml", 'order = ["seed"]\n' + grid))
    assert [m.key for m in reordered.members] == ["a,seed=0", "b,seed=0", "a,seed=1", "b,seed=1"]
    assert [(m.cfg.seed, m.config_path.stem) for m in reordered.members] == [
        (0, "a"),
        (0, "b"),
        (1, "a"),
        (1, "b"),
    ]


def test_config_files_relative_to_the_sweep_file(tmp_path):
    (tmp_path / "cfg").mkdir()
    write(tmp_path / "cfg" / "a.toml", SMOKE.read_text())
    write(tmp_path / "cfg" / "b.toml", SMOKE.read_text().replace('"qd-td3"', '"d-td3"'))
    path = write(tmp_path / "s.toml", '[grid]\nconfig = ["cfg/a.toml", "cfg/b.toml"]\n')
    sweep = load_sweep(path)
    assert sweep.name == "s" and [m.key for m in sweep.members] == ["a", "b"]
    assert [m.cfg.qdrl.variant for m in sweep.members] == ["qd-td3", "d-td3"]


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ('nme = "x"\n', "unknown sweep key"),
        ('name = "a b"\n', "name:"),
        ("[grid]\nseed = []\n", "grid.seed"),
        ('[grid]\nconfig = ["missing.toml"]\n', "config file not found"),
        ("cpus_per_member = 0\n", "cpus_per_member"),
        ('[grid]\n"td3.lr" = [1e-3, -1.0]\n', "member lr=-1.0: td3.lr"),
        ('[grid]\n"td3.lr" = [1e-3]\n"archive.lr" = [1]\n', "archive.lr"),
        ("[grid]\nseed = [0, 0]\n", "the same key"),
        ('order = ["lr"]\n[grid]\nseed = [0]\n', "order:"),
        ('order = ["seed", "seed"]\n[grid]\nseed = [0]\n', "order:"),
        ('order = [["seed"]]\n[grid]\nseed = [0]\n', "order:"),
    ],
)
def test_bad_sweep_files_are_one_line_errors(tmp_path, text, message):
    with pytest.raises(ConfigError, match=message.replace(".", r"\.")) as err:
        load_sweep(write(tmp_path / "bad.toml", text))
    assert "\n" not in str(err.value)


def qdray(*args, cwd, **kwargs):
    env = scrubbed_environ()
    return subprocess.run(
        [BIN / "qdray", *map(str, args)],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
        **kwargs,
    )


def store_runs(tmp_path):

    client = mlflow_client(tmp_path)
    exp = client.get_experiment_by_name("qdray-sweep-test")
    return client.search_runs([exp.experiment_id])


@pytest.mark.usefixtures("tmp_store")
def test_a_sweep_runs_every_member_under_one_parent_and_a_rerun_does_nothing(tmp_path):
    path = sweep_file(tmp_path, grid='seed = [0]\n"qdrl.variant" = ["qd-td3", "q-td3"]')
    done = qdray("sweep", path, "--quiet", "--summary", "s.json", cwd=tmp_path)
    assert done.returncode == 0, done.stderr[-3000:]
    summary = json.loads((tmp_path / "s.json").read_text())
    assert summary["finished"] == 2 and summary["failed"] == 0

    runs = store_runs(tmp_path)
    parents = [r for r in runs if r.data.tags.get("qdray.role") == "sweep"]
    children = [r for r in runs if r.data.tags.get("qdray.role") == "member"]
    assert len(parents) == 1 and parents[0].info.status == "FINISHED"
    parent = parents[0].info.run_id
    assert summary["mlflow_parent_run_id"] == parent
    assert sorted(r.info.run_name for r in children) == sorted(
        f"smoke,seed=0,variant={v}" for v in ("qd-td3", "q-td3")
    )
    for r in children:
        assert r.info.status == "FINISHED"
        assert r.data.tags["mlflow.parentRunId"] == parent
        assert r.data.tags["sweep_id"] == "tiny"
        assert r.data.metrics["summary/env_steps"] >= 2000
        assert r.data.tags["variant"] == r.info.run_name.rsplit("=", 1)[1]

    again = qdray("sweep", path, "--quiet", cwd=tmp_path)
    assert again.returncode == 0, again.stderr[-3000:]
    assert "2 done, 0 to resume, 0 to start" in again.stderr
    assert len(store_runs(tmp_path)) == 3  # no run was added


@pytest.mark.usefixtures("tmp_store")
def test_a_larger_budget_extends_finished_members_as_if_they_had_run_on(tmp_path):
    path = sweep_file(tmp_path, grid="seed = [0]", steps=2000)
    first = qdray("sweep", path, "--quiet", cwd=tmp_path)
    assert first.returncode == 0, first.stderr[-3000:]
    (before,) = [r for r in store_runs(tmp_path) if "qdray.member" in r.data.tags]

    longer = qdray("sweep", path, "--quiet", "--set", "qdrl.max_env_steps=4000", cwd=tmp_path)
    assert longer.returncode == 0, longer.stderr[-3000:]
    assert "0 done, 0 to resume, 1 to extend, 0 to start" in longer.stderr
    (after,) = [r for r in store_runs(tmp_path) if "qdray.member" in r.data.tags]
    assert after.info.run_id == before.info.run_id and after.info.status == "FINISHED"
    assert (
        before.data.metrics["summary/env_steps"] < 4000 <= after.data.metrics["summary/env_steps"]
    )

    # The extended member is the run that would have gone to 4000 steps at once.
    straight = tmp_path / "straight.json"
    direct = qdray(
        "run",
        SMOKE,
        "--local",
        "--quiet",
        "--seed",
        "0",
        "--max-env-steps",
        "4000",
        "--set",
        "tracking.enabled=false",
        "--summary",
        straight,
        cwd=tmp_path,
    )
    assert direct.returncode == 0, direct.stderr[-3000:]
    expected = json.loads(straight.read_text())
    for key in ("env_steps", "gradient_steps", "iterations", "archive_size", "best_return"):
        assert after.data.metrics[f"summary/{key}"] == pytest.approx(expected[key], rel=1e-6), key

    # At the new budget the extended member is done: a rerun would start nothing (the sweep's plan,
    # asked directly; the first test reruns a whole sweep).
    client = mlflow_client(tmp_path)
    exp = client.get_experiment_by_name("qdray-sweep-test")
    longer_sweep = load_sweep(path, ["qdrl.max_env_steps=4000"])
    assert plan(longer_sweep, client, exp.experiment_id) == {"smoke,seed=0": "done"}
    assert plan(load_sweep(path, ["qdrl.max_env_steps=8000"]), client, exp.experiment_id) == {
        "smoke,seed=0": "extend"
    }


@pytest.mark.usefixtures("tmp_store")
def test_an_interrupted_sweep_finishes_only_what_is_missing(tmp_path):
    # Three members, one at a time: seed 0 finishes, seed 1 is interrupted while it holds past
    # its first checkpoint (qdray.sweep.HOLD_ENV), seed 2 never starts. Ctrl-C is sent once
    # seed 1 says it holds, not after a wait: seed 1 cannot finish before it takes effect (Tune
    # lets a trial run on for seconds), however fast the machine or the learner.
    steps = 4000  # iterations 0-4 of 800 steps: seed 1 holds in iteration 3
    path = sweep_file(tmp_path, grid="seed = [0, 1, 2]", extra="max_concurrent = 1", steps=steps)
    holds = tmp_path / "holds"
    holds.mkdir()
    hold = holds / f"{member_file_name('smoke,seed=1')}.hold"
    hold.touch()
    first = subprocess.Popen(
        [BIN / "qdray", "sweep", path, "--quiet", "--set", "checkpoint.every=2"],
        cwd=tmp_path,
        env=scrubbed_environ(QDRAY_TEST_HOLD_MEMBER=str(holds)),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        # A guard only: the loop ends when seed 1 holds.
        deadline = time.monotonic() + 300
        while not hold.with_suffix(".held").exists():
            assert first.poll() is None, first.stderr.read()[-3000:]
            assert time.monotonic() < deadline, "seed 1 never reached its hold"
            time.sleep(0.2)
        os.killpg(first.pid, signal.SIGINT)  # Ctrl-C
        first.communicate(timeout=180)
    finally:
        hold.unlink(missing_ok=True)  # a member still held goes on, and its sweep ends
        if first.poll() is None:
            os.killpg(first.pid, signal.SIGKILL)
            first.wait()
    before = {r.info.run_name: r for r in store_runs(tmp_path) if "qdray.member" in r.data.tags}
    assert sorted(before) == ["smoke,seed=0", "smoke,seed=1"]
    finished, interrupted = before["smoke,seed=0"], before["smoke,seed=1"]
    assert finished.info.status == "FINISHED"
    assert interrupted.info.status != "FINISHED"
    assert (Path(interrupted.data.tags["checkpoint_dir"]) / "checkpoint.pt").is_file()

    again = qdray("sweep", path, "--quiet", "--set", "checkpoint.every=2", cwd=tmp_path)
    assert again.returncode == 0, again.stderr[-3000:]
    assert "3 members, 1 done, 1 to resume, 1 to start" in again.stderr
    members = {
        r.info.run_name: r
        for r in store_runs(tmp_path)
        if r.data.tags.get("qdray.role") == "member"
    }
    assert sorted(members) == ["smoke,seed=0", "smoke,seed=1", "smoke,seed=2"]  # one run each
    # The finished member was not run again: its run is the one it was, ended when it was.
    assert members["smoke,seed=0"].info.run_id == finished.info.run_id
    assert members["smoke,seed=0"].info.end_time == finished.info.end_time
    assert members["smoke,seed=1"].info.run_id == interrupted.info.run_id  # resumed in its run
    assert all(r.info.status == "FINISHED" for r in members.values())
    assert all(r.data.metrics["summary/env_steps"] >= steps for r in members.values())


@pytest.mark.usefixtures("tmp_store")
def test_members_on_ray_get_the_cpus_of_their_placement_group(tmp_path):
    path = write(
        tmp_path / "onray.toml",
        f"""name = "onray"
experiment = "qdray-sweep-test"
cpus_per_member = 2
member_backend = "ray"

[grid]
config = ["{SMOKE}"]
seed = [0]

[set]
"qdrl.max_env_steps" = 1600
"runtime.workers" = 2
""",
    )
    sweep = load_sweep(path)
    assert sweep.members[0].cfg.runtime.backend == "ray"
    assert sweep.members[0].cfg.runtime.cpus == 1.75  # what the trial leaves to the actors
    # The whole 2-CPU cluster is the member's placement group: its actors only start if Tune
    # places them inside it.
    done = qdray("sweep", path, "--quiet", cwd=tmp_path)
    assert done.returncode == 0, done.stderr[-3000:]
    (run,) = [r for r in store_runs(tmp_path) if r.data.tags.get("qdray.role") == "member"]
    assert run.info.status == "FINISHED"
    assert run.data.params["runtime.backend"] == "ray"
    assert run.data.params["runtime.workers"] == "2"
    assert run.data.metrics["summary/env_steps"] >= 1600


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        ('member_backend = "dask"\n', "member_backend"),
        ('member_backend = "ray"\ncpus_per_member = 1\n', "at least 1.25"),
    ],
)
def test_members_on_ray_need_a_backend_and_cpus_that_fit(tmp_path, extra, message):
    with pytest.raises(ConfigError, match=message):
        load_sweep(sweep_file(tmp_path, extra=extra))


@pytest.mark.usefixtures("tmp_store")
@pytest.mark.parametrize(
    ("extra", "message"),
    [
        # In process, a member is one bundle: it must fit on one node.
        ("", r"cpus_per_member = 64, but the largest node of this Ray cluster has \d+ CPUs: "),
        # On Ray, its actors may span nodes, but not more CPUs than the cluster has.
        (
            'member_backend = "ray"',
            r"cpus_per_member = 64, but this Ray cluster has \d+ CPUs in all",
        ),
    ],
    ids=["in process", "on Ray"],
)
def test_members_that_cannot_be_placed_stop_the_sweep_before_anything_is_written(
    tmp_path, extra, message
):
    path = sweep_file(tmp_path, extra=f"cpus_per_member = 64\n{extra}")
    done = qdray("sweep", path, "--quiet", cwd=tmp_path)
    assert done.returncode == 2
    assert re.search(message, done.stderr), done.stderr[-3000:]
    assert store_runs(tmp_path) == []  # no parent run, no member run


TABLE2 = ROOT / "experiments" / "ant_maze" / "table2.toml"


def _nodes(*cpus, gpus=()):
    nodes = [{"CPU": float(c), "memory": 1e9} for c in cpus]
    for node, g in zip(nodes, gpus, strict=False):
        node["GPU"] = float(g)
    total = {k: sum(n.get(k, 0.0) for n in nodes) for k in ("CPU", "GPU")}
    return nodes, total


@pytest.mark.parametrize(
    ("node_cpus", "overrides", "message"),
    [
        ((16,), [], None),
        ((8, 8, 8), [], None),  # a member spans three 8-core nodes
        ((4,) * 5, [], None),
        ((8,), [], "cpus_per_member = 16, but this Ray cluster has 8 CPUs in all"),
        # 16 CPUs, but 15 workers of 0.97 CPUs leave too little room beside them on two nodes.
        (
            (8, 8),
            [],
            "member qd-td3,seed=0: its bundles (2 x 0.25 + 1 + 15 x 0.9667 CPUs) fit in this Ray "
            "cluster's 16 CPUs but on no placement over its nodes (2 x 8 CPUs)",
        ),
        ((8, 8), ["runtime.workers=14"], None),  # 14 workers of one CPU do
        (
            (8, 8, 8),
            ["runtime.learner_cpus=10"],
            "member qd-td3,seed=0: its parameter server asks for 10 CPUs on one node, but no node "
            "of this Ray cluster has that (the largest has 8 CPUs): lower runtime.learner_cpus",
        ),
    ],
)
def test_a_member_on_ray_is_refused_only_where_its_bundles_cannot_be_placed(
    node_cpus, overrides, message
):
    sweep = load_sweep(TABLE2, overrides)
    nodes, cluster = _nodes(*node_cpus)
    error = placement_error(sweep, sweep.members, nodes, cluster)
    if message is None:
        assert error is None
    else:
        assert error is not None and error.startswith(message) and "\n" not in error


def test_a_member_on_ray_has_one_bundle_per_actor_and_its_gpu(tmp_path):
    sweep = load_sweep(TABLE2)
    m = sweep.members[0]
    bundles = member_bundles(sweep, m, {"CPU": 24.0})
    assert len(bundles) == 1 + 2 + 15  # the trial, the parameter server, the archive, workers
    assert bundles[:3] == [{"CPU": 0.25}, {"CPU": 1.0}, {"CPU": 0.25}]
    assert bundles[3:] == [{"CPU": pytest.approx(14.5 / 15)}] * 15
    assert sum(b["CPU"] for b in bundles) == pytest.approx(16)
    # The parameter server's GPU is in its bundle, where the cluster has one; a member needs a
    # node with that GPU and a CPU beside it.
    assert member_bundles(sweep, m, {"CPU": 24.0, "GPU": 1.0})[1] == {"CPU": 1.0, "GPU": 1.0}
    nodes, cluster = _nodes(8, 8, 8, gpus=(1,))
    assert placement_error(sweep, sweep.members, nodes, cluster) is None
    nodes, cluster = _nodes(8, 8, 8, 0.5, gpus=(0, 0, 0, 1))
    error = placement_error(sweep, sweep.members, nodes, cluster)
    assert "its parameter server asks for 1 CPUs and 1 GPU on one node" in error
    local = load_sweep(sweep_file(tmp_path, extra="cpus_per_member = 3"))
    assert member_bundles(local, local.members[0], cluster) == [{"CPU": 3.0}]


@pytest.mark.usefixtures("tmp_store")
def test_a_member_stopped_before_its_first_checkpoint_starts_afresh(tmp_path):

    path = sweep_file(tmp_path, grid="seed = [0]")
    # What a member killed in its first iterations leaves: a RUNNING run and no checkpoint.
    client = mlflow_client(tmp_path)
    exp = client.create_experiment("qdray-sweep-test")
    tags = {"sweep_id": "tiny", "qdray.role": "member", "qdray.member": "smoke,seed=0"}
    stale = client.create_run(exp, tags={**tags, "checkpoint_dir": str(tmp_path / "none")})
    done = qdray("sweep", path, "--quiet", cwd=tmp_path)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "0 done, 0 to resume, 1 to start" in done.stderr
    assert client.get_run(stale.info.run_id).info.status == "KILLED"
    fresh = [
        r
        for r in store_runs(tmp_path)
        if r.data.tags.get("qdray.role") == "member" and r.info.run_id != stale.info.run_id
    ]
    assert [r.info.status for r in fresh] == ["FINISHED"]
