"""``qdray sweep``: a grid of runs on a Ray cluster, with Ray Tune, as one MLflow parent run.

A sweep file names the grid and what every member shares::

    name = "table1-point-maze"          # the sweep id: MLflow tag `sweep_id`, Tune's folder
    experiment = "qdray-point-maze"     # MLflow experiment of the parent and every member
    cpus_per_member = 1                 # what Tune reserves for each member
    max_concurrent = 0                  # 0: as many at once as the cluster's CPUs hold
    member_backend = "local"            # "ray": each member's parts as Ray actors on its CPUs
    order = ["seed", "config"]          # grid keys, slowest-varying first (default: as written,
                                        # config first); the order members start in

    [grid]                              # the cartesian product
    config = ["qd-td3.toml", "q-td3.toml"]   # config files, relative to the sweep file
    seed = [0, 1, 2, 3, 4]
    "td3.lr" = [3e-4, 1e-3]             # any config key

    [set]                               # overrides every member gets
    "qdrl.max_env_steps" = 200_000

Every member is one Tune trial running one ``qdray run``, which logs its own MLflow run, a child
of the sweep's parent run. By default the member runs in process (``runtime.backend = "local"``)
on the CPUs Tune gives it; with ``member_backend = "ray"`` its parameter server, archive and
``runtime.workers`` policy workers are Ray actors inside the trial's placement group of
``cpus_per_member`` CPUs (for ANT-MAZE, whose rollouts want many cores): one bundle for the trial
itself and one per actor, packed onto as few nodes as hold them (PACK), so that a member larger
than a node spans several.

A member is known by its key (``qd-td3,seed=0,lr=0.001``) through the tags ``sweep_id`` and
``qdray.member``, so running the same sweep again skips the members that finished, resumes from
its last checkpoint each member that was stopped, and starts the others.

For tests, ``QDRAY_TEST_HOLD_MEMBER`` names a folder (:data:`HOLD_ENV`): a member whose
``<key>.hold`` is in it (the key made file-safe, :func:`member_file_name`) holds at its first
report after its first checkpoint, writes ``<key>.held`` there, and goes on once the ``.hold``
file is removed. A test then interrupts a sweep while a member is certain to be running, with a
checkpoint to resume from, however fast the machine or the learner.
"""

from __future__ import annotations

import itertools
import json
import math
import os
import re
import sys
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import tomllib

from qdray.config import ConfigError, ExperimentConfig, load_config, to_toml, toml_value
from qdray.tracking import CHECKPOINT_TAG, MEMBER_TAG, ROLE_TAG, SWEEP_TAG

SWEEP_KEYS = {
    "name",
    "experiment",
    "cpus_per_member",
    "max_concurrent",
    "member_backend",
    "order",
    "grid",
    "set",
}
MEMBER_BACKENDS = ("local", "ray")
# A member on Ray: its driver (the Tune trial itself) takes this much of its CPUs, its actors
# (parameter server, archive, policy workers) share the rest.
MEMBER_DRIVER_CPUS = 0.25
NAME_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
REPORT_EVERY_S = 10.0
#: Tests: the folder of the hold files of members (the module's docstring). A member's trial
#: reads it from its Ray worker, which a Ray started by the sweep gives the sweep's environment.
HOLD_ENV = "QDRAY_TEST_HOLD_MEMBER"


@dataclass
class Member:
    """One run of the grid: its key, the config it came from and its validated config."""

    key: str
    config_path: Path
    overrides: list[str]
    cfg: ExperimentConfig


@dataclass
class Sweep:
    """A validated sweep file: every member's config is checked before anything runs."""

    name: str
    path: Path
    experiment: str
    members: list[Member]
    cpus_per_member: float = 1.0
    max_concurrent: int = 0
    grid: dict[str, list[Any]] = field(default_factory=dict)
    member_backend: str = "local"


def _member_key(config_path: Path | None, assignment: dict[str, Any]) -> str:
    parts = [config_path.stem] if config_path is not None else []
    # The last part of a dotted key is enough to tell members apart (``lr=0.001``); a grid whose
    # keys end alike is refused as giving two members the same key.
    parts += [f"{k.rsplit('.', 1)[-1]}={v}" for k, v in assignment.items()]
    return ",".join(parts) or "default"


def member_file_name(key: str) -> str:
    """A member's key as a file or folder name (its Tune trial's folder, its hold files):
    ``smoke,seed=0`` is ``smoke_seed_0``."""
    return re.sub(r"[^A-Za-z0-9_.-]", "_", key)


def load_sweep(path: str | Path, overrides: list[str] | tuple[str, ...] = ()) -> Sweep:
    """Reads and checks a sweep file; ``overrides`` (``key=value``) apply to every member last.

    Raises:
        ConfigError: one line naming the sweep key or the member and config key at fault.
    """
    path = Path(path).resolve()
    if not path.is_file():
        raise ConfigError(f"sweep file not found: {path}")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{path}: not valid TOML: {err}") from None
    unknown = set(data) - SWEEP_KEYS
    if unknown:
        raise ConfigError(
            f"{path.name}: unknown sweep key(s) {sorted(unknown)}; known: {sorted(SWEEP_KEYS)}"
        )
    name = data.get("name", path.stem)
    if not isinstance(name, str) or not NAME_PATTERN.match(name):
        raise ConfigError(f"name: letters, digits, '_', '.', '-' only, got {name!r}")
    grid = data.get("grid", {})
    if not isinstance(grid, dict):
        raise ConfigError("grid: expected a table of key = [values]")
    for key, values in grid.items():
        if not isinstance(values, list) or not values:
            raise ConfigError(f"grid.{key}: expected a non-empty list of values, got {values!r}")
    shared = data.get("set", {})
    if not isinstance(shared, dict):
        raise ConfigError("set: expected a table of key = value")
    cpus = data.get("cpus_per_member", 1)
    if isinstance(cpus, bool) or not isinstance(cpus, int | float) or cpus <= 0:
        raise ConfigError(f"cpus_per_member: expected a positive number, got {cpus!r}")
    concurrent = data.get("max_concurrent", 0)
    if isinstance(concurrent, bool) or not isinstance(concurrent, int) or concurrent < 0:
        raise ConfigError(f"max_concurrent: expected an integer >= 0, got {concurrent!r}")

    backend = data.get("member_backend", "local")
    if backend not in MEMBER_BACKENDS:
        raise ConfigError(f"member_backend: one of {MEMBER_BACKENDS}, got {backend!r}")
    if backend == "ray" and cpus - MEMBER_DRIVER_CPUS < 1:
        raise ConfigError(
            f"cpus_per_member: a member on Ray needs at least {1 + MEMBER_DRIVER_CPUS}, got {cpus}"
        )

    configs = [path.parent / c for c in grid.get("config", [])] or [None]
    for c in configs:
        if c is not None and not c.is_file():
            raise ConfigError(f"grid.config: config file not found: {c}")
    axes = {k: v for k, v in grid.items() if k != "config"}
    # The order members start in: `order`'s keys vary slowest, then the rest as written, config
    # first. A member's key keeps the written order, so reordering a sweep renames nothing.
    order = data.get("order", [])
    if (
        not isinstance(order, list)
        or not all(isinstance(k, str) for k in order)
        or len(set(order)) != len(order)
        or not set(order) <= {"config", *axes}
    ):
        raise ConfigError(
            f"order: expected distinct grid keys among {['config', *axes]}, got {order!r}"
        )
    written = ["config", *axes]
    nesting = [*order, *(k for k in written if k not in order)]
    values_of = {"config": configs, **axes}
    base = [f"{k}={toml_value(v)}" for k, v in shared.items()]
    members: list[Member] = []
    for combo in itertools.product(*(values_of[k] for k in nesting)):
        chosen = dict(zip(nesting, combo, strict=True))
        config_path = chosen["config"]
        assignment = {k: chosen[k] for k in axes}
        key = _member_key(config_path, assignment)
        member_overrides = base + [f"{k}={toml_value(v)}" for k, v in assignment.items()]
        try:
            cfg = load_config(config_path, [*member_overrides, *overrides])
        except ConfigError as err:
            raise ConfigError(f"member {key}: {err}") from None
        members.append(Member(key, config_path or path, member_overrides, cfg))
    keys = [m.key for m in members]
    if len(set(keys)) != len(keys):
        raise ConfigError(f"{path.name}: the grid gives two members the same key")
    experiment = data.get("experiment", members[0].cfg.tracking.experiment)
    if not isinstance(experiment, str) or not experiment:
        raise ConfigError(f"experiment: expected a non-empty string, got {experiment!r}")
    for m in members:
        m.cfg.tracking.experiment = experiment
        m.cfg.tracking.run_name = m.key
        m.cfg.runtime.backend = backend
        if backend == "local" and not m.cfg.runtime.cpus:
            # A member in process holds its trial's CPUs: its learner takes that many torch
            # threads (runtime.learner_threads), not the machine's cores, which members running
            # side by side would each take and then wait on each other for.
            m.cfg.runtime.cpus = float(cpus)
        elif backend == "ray":
            # The member's actors share its placement group, less its driver's share.
            m.cfg.runtime.cpus = float(cpus) - MEMBER_DRIVER_CPUS
            try:
                from qdray.distributed.runtime import plan_resources

                rt = m.cfg.runtime
                plan_resources(rt.cpus, rt.workers, rt.learner_cpus)
            except ValueError as err:
                raise ConfigError(f"member {m.key}: cpus_per_member: {err}") from None
    return Sweep(name, path, experiment, members, float(cpus), concurrent, grid, backend)


# --- the MLflow side ------------------------------------------------------------------------


def _client():
    from qdray.tracking import client_for, tracking_uri

    return client_for(tracking_uri())


def _experiment_id(client, name: str) -> str:
    from qdray.tracking import experiment_id, tracking_uri

    return experiment_id(client, tracking_uri(), name)


def member_runs(client, experiment_id: str, sweep_name: str) -> dict[str, Any]:
    """The latest MLflow run of each member of the sweep, by member key."""
    runs = client.search_runs(
        [experiment_id],
        filter_string=f"tags.{SWEEP_TAG} = '{sweep_name}' and tags.`{ROLE_TAG}` = 'member'",
        order_by=["attributes.start_time DESC"],
        max_results=10_000,
    )
    latest: dict[str, Any] = {}
    for run in runs:
        latest.setdefault(run.data.tags.get(MEMBER_TAG, ""), run)
    return latest


def _parent_run(client, experiment_id: str, sweep: Sweep) -> str:
    """The sweep's parent run: the one a previous start of the sweep made, else a new one."""
    runs = client.search_runs(
        [experiment_id],
        filter_string=f"tags.{SWEEP_TAG} = '{sweep.name}' and tags.`{ROLE_TAG}` = 'sweep'",
        order_by=["attributes.start_time DESC"],
        max_results=1,
    )
    if runs:
        run_id = runs[0].info.run_id
        client.update_run(run_id, status="RUNNING")
        return run_id
    from qdray.tracking import provenance_tags

    tags = {SWEEP_TAG: sweep.name, ROLE_TAG: "sweep", **provenance_tags()}
    run = client.create_run(experiment_id, run_name=f"sweep {sweep.name}", tags=tags)
    run_id = run.info.run_id
    client.log_param(run_id, "members", len(sweep.members))
    for key, values in sweep.grid.items():
        client.log_param(run_id, f"grid.{key}", json.dumps(values)[:6000])
    client.log_artifact(run_id, str(sweep.path))
    return run_id


# --- one member, inside a Tune trial --------------------------------------------------------


def _run_member(trial_config: dict, members: dict, tracking: str, checkpoint_root: str) -> None:
    """A Tune function trainable: one member's run, resumed when it has a checkpoint."""
    from ray import tune

    from qdray.config import load_config_text
    from qdray.experiment import RunOptions, load_resume, run_experiment

    spec = members[trial_config["member"]]
    cfg = load_config_text(spec["config"])
    cfg.checkpoint.dir = checkpoint_root
    resume = None
    if spec["resume_run"]:
        cfg, resume = load_resume(spec["resume_run"], tracking_uri=tracking)
        cfg.qdrl.max_env_steps = spec["max_env_steps"]
    last = [0.0]

    def report(r) -> None:
        # run_experiment checkpoints after the report of iteration `every`: past it, the member
        # has a checkpoint to resume from.
        if cfg.checkpoint.every and r.iteration > cfg.checkpoint.every:
            _hold_if_asked(trial_config["member"])
        now = time.monotonic()
        if now - last[0] >= REPORT_EVERY_S:
            last[0] = now
            m = r.metrics
            tune.report(
                {
                    "env_steps": r.env_steps,
                    "iteration": r.iteration,
                    "best_return": m["return/best_so_far"],
                    "archive_size": m["archive/size"],
                }
            )

    options = RunOptions(quiet=True, tags=spec["tags"], on_report=report, tracking_uri=tracking)
    summary = run_experiment(cfg, options, resume)
    tune.report(
        {
            "env_steps": summary["env_steps"],
            "iteration": summary["iterations"],
            "best_return": summary["best_return"],
            "archive_size": summary["archive_size"],
            "wall_s": summary["wall_s"],
            "mlflow_run_id": summary["mlflow_run_id"],
            "done_member": True,
        }
    )


def _hold_if_asked(key: str) -> None:
    """Tests: waits while the member's ``.hold`` file is in the :data:`HOLD_ENV` folder, having
    written its ``.held`` file there to say so (the module's docstring)."""
    folder = os.environ.get(HOLD_ENV)
    if not folder:
        return
    hold = Path(folder) / f"{member_file_name(key)}.hold"
    if not hold.exists():
        return
    hold.with_suffix(".held").touch()
    while hold.exists():
        time.sleep(0.1)


# --- the sweep ------------------------------------------------------------------------------


def plan(sweep: Sweep, client, experiment_id: str) -> dict[str, str]:
    """What each member needs: ``done``, ``resume`` (an unfinished run with a checkpoint),
    ``extend`` (a finished run with fewer env steps than the member's budget now, e.g. after
    ``--set qdrl.max_env_steps=...``: it goes on from its final checkpoint in the same MLflow run)
    or ``start`` (no run, or one that stopped before its first checkpoint)."""
    from qdray.checkpoint import CHECKPOINT_FILE

    runs = member_runs(client, experiment_id, sweep.name)
    out = {}
    for m in sweep.members:
        run = runs.get(m.key)
        saved = run is not None and (
            (Path(run.data.tags.get(CHECKPOINT_TAG, "/-")) / CHECKPOINT_FILE).is_file()
        )
        if run is None:
            out[m.key] = "start"
        elif run.info.status == "FINISHED":
            # The steps the budget counts: an ES run's may be its perturbations' alone.
            metrics = run.data.metrics
            steps = metrics.get("summary/budget_env_steps", metrics.get("summary/env_steps"))
            steps = math.inf if steps is None else steps
            out[m.key] = "extend" if saved and steps < m.cfg.qdrl.max_env_steps else "done"
        elif saved:
            out[m.key] = "resume"
        else:
            out[m.key] = "start"
    return out


def run_sweep(
    sweep: Sweep,
    address: str | None = None,
    quiet: bool = False,
    storage: Path | None = None,
) -> dict[str, Any]:
    """Runs the members that are not done, as many at once as the cluster holds, and returns
    the sweep's summary (one row per member, from MLflow).

    Args:
        sweep: from :func:`load_sweep`.
        address: Ray cluster to join (else ``RAY_ADDRESS``, else an embedded local Ray).
        quiet: no Tune status lines.
        storage: Tune's folder (default ``<cwd>/sweeps``); one subfolder per sweep.
    """
    import ray

    from qdray.distributed import init_ray

    client = _client()
    experiment_id = _experiment_id(client, sweep.experiment)
    todo = plan(sweep, client, experiment_id)
    pending = [m for m in sweep.members if todo[m.key] != "done"]
    connected = init_ray(address) if pending else False
    try:
        if pending:
            _check_resources(sweep, pending)  # before anything is written
        return _run_pending(sweep, client, experiment_id, todo, pending, quiet, storage)
    finally:
        if connected:
            ray.shutdown()


def member_bundles(sweep: Sweep, member: Member, cluster: dict[str, float]) -> list[dict]:
    """The placement bundles of a member's trial (``cluster``: ``ray.cluster_resources()``). In
    process, one of ``cpus_per_member`` CPUs. On Ray, the trial's own (``MEMBER_DRIVER_CPUS``),
    then one per actor, each exactly what that actor asks for
    (:func:`qdray.distributed.runtime.actor_requests`: the parameter server's, with its GPU where
    it takes one, the archive's, one per policy worker), so every actor has a bundle to start in
    and a member may span nodes."""
    if sweep.member_backend != "ray":
        return [{"CPU": sweep.cpus_per_member}]
    from qdray.distributed.runtime import actor_requests

    return [{"CPU": MEMBER_DRIVER_CPUS}, *actor_requests(member.cfg, cluster)]


# Ray counts resources in units of 1e-4, rounding requests down.
_RESOURCE_UNITS = 10_000


def _packs(bundles: list[dict[str, float]], nodes: list[dict[str, float]]) -> bool:
    """Whether ``bundles`` can all be placed on ``nodes`` (their total resources) at once, each
    bundle on one node. Exact: the most common bundle (a member's policy workers) is counted into
    the room every node has left, after the few others are tried on every kind of node."""
    keys = sorted({k for b in bundles for k in b})

    def units(resources: dict[str, float]) -> tuple[int, ...]:
        return tuple(int(resources.get(k, 0.0) * _RESOURCE_UNITS) for k in keys)

    counts = Counter(units(b) for b in bundles)
    common, n_common = counts.most_common(1)[0]
    others = sorted((b for b, n in counts.items() if b != common for _ in range(n)), reverse=True)

    def holds(room: tuple[int, ...]) -> int:  # how many of the common bundle fit in ``room``
        return min((r // u for r, u in zip(room, common, strict=True) if u), default=n_common)

    def place(i: int, rooms: tuple[tuple[int, ...], ...]) -> bool:
        if i == len(others):
            return sum(map(holds, rooms)) >= n_common
        for room in set(rooms):
            left = tuple(r - u for r, u in zip(room, others[i], strict=True))
            j = rooms.index(room)
            if min(left) >= 0 and place(i + 1, (*rooms[:j], left, *rooms[j + 1 :])):
                return True
        return False

    return place(0, tuple(units(n) for n in nodes))


def _sizes(bundles: list[dict[str, float]]) -> str:
    """``0.25 + 1 + 0.25 + 15 x 0.9667 CPUs``: each bundle's CPUs (and the GPUs, where any)."""
    counts = Counter(b.get("CPU", 0.0) for b in bundles)
    cpus = " + ".join(f"{c:.4g}" if n == 1 else f"{n} x {c:.4g}" for c, n in counts.items())
    gpus = sum(b.get("GPU", 0.0) for b in bundles)
    return f"{cpus} CPUs" + (f" and {gpus:g} GPU" if gpus else "")


# What the first bundles of a member on Ray are for (member_bundles' order).
_BUNDLE_OWNERS = ("the trial itself", "its parameter server", "its archive actor")


def placement_error(
    sweep: Sweep, members: list[Member], nodes: list[dict[str, float]], cluster: dict[str, float]
) -> str | None:
    """Why a member of ``members`` could never start on a Ray cluster of ``nodes`` (each node's
    total resources; ``cluster``: their sum), in one line, or None: a bundle larger than every
    node, a member larger than the whole cluster, or bundles that no placement fits on its
    nodes."""
    bigger = "or run the sweep on a bigger cluster with --address"
    largest = max((n.get("CPU", 0.0) for n in nodes), default=0.0)
    total = cluster.get("CPU", 0.0)
    seen = []
    for m in members:
        bundles = member_bundles(sweep, m, cluster)
        if bundles in seen:  # members of a grid mostly ask for the same
            continue
        seen.append(bundles)
        for i, b in enumerate(bundles):
            if any(all(n.get(k, 0.0) >= v for k, v in b.items()) for n in nodes):
                continue
            if sweep.member_backend != "ray":
                return (
                    f"cpus_per_member = {sweep.cpus_per_member:g}, but the largest node of this "
                    f"Ray cluster has {largest:g} CPUs: a member in process runs on one node "
                    '(lower cpus_per_member, set member_backend = "ray" so that a member\'s '
                    f"actors may span nodes, {bigger})"
                )
            owner = _BUNDLE_OWNERS[i] if i < len(_BUNDLE_OWNERS) else "each policy worker"
            knob = "runtime.learner_cpus" if i == 1 else "cpus_per_member"
            return (
                f"member {m.key}: {owner} asks for {_sizes([b])} on one node, but no node of "
                f"this Ray cluster has that (the largest has {largest:g} CPUs): lower {knob}, "
                f"{bigger}"
            )
        if sum(b.get("CPU", 0.0) for b in bundles) > total + 1 / _RESOURCE_UNITS:
            return (
                f"cpus_per_member = {sweep.cpus_per_member:g}, but this Ray cluster has "
                f"{total:g} CPUs in all: no member could start (lower cpus_per_member, {bigger})"
            )
        if not _packs(bundles, nodes):
            counts = Counter(n.get("CPU", 0.0) for n in nodes)
            shape = " + ".join(f"{n} x {c:g}" for c, n in sorted(counts.items(), reverse=True))
            return (
                f"member {m.key}: its bundles ({_sizes(bundles)}) fit in this Ray cluster's "
                f"{total:g} CPUs but on no placement over its nodes ({shape} CPUs): lower "
                f"cpus_per_member or runtime.workers, {bigger}"
            )
    return None


def _check_resources(sweep: Sweep, members: list[Member]) -> None:
    """Refuses, in one line, a sweep whose members could never start on this Ray cluster
    (:func:`placement_error`)."""
    import ray

    nodes = [n["Resources"] for n in ray.nodes() if n.get("Alive")]
    problem = placement_error(sweep, members, nodes, ray.cluster_resources())
    if problem:
        raise ConfigError(problem)


def _run_pending(sweep, client, experiment_id, todo, pending, quiet, storage) -> dict[str, Any]:
    from qdray.tracking import tracking_uri

    parent = _parent_run(client, experiment_id, sweep)
    runs = member_runs(client, experiment_id, sweep.name)
    for m in pending:
        # A run stopped before its first checkpoint starts afresh; its old run is closed.
        old = runs.get(m.key)
        if todo[m.key] == "start" and old is not None and old.info.status == "RUNNING":
            client.set_terminated(old.info.run_id, status="KILLED")
    counts = {s: sum(v == s for v in todo.values()) for s in ("done", "resume", "extend", "start")}
    extend = f"{counts['extend']} to extend, " if counts["extend"] else ""
    print(
        f"sweep {sweep.name}: {len(sweep.members)} members, {counts['done']} done, "
        f"{counts['resume']} to resume, {extend}{counts['start']} to start "
        f"| MLflow parent run {parent}",
        file=sys.stderr,
        flush=True,
    )
    started = time.perf_counter()
    status = "FINISHED"
    try:
        if pending:
            _fit(sweep, pending, todo, runs, parent, quiet, storage, tracking_uri())
    except BaseException as err:
        status = "KILLED" if isinstance(err, KeyboardInterrupt) else "FAILED"
        raise
    finally:
        summary = _summarise(client, experiment_id, sweep, parent, time.perf_counter() - started)
        if status == "FINISHED" and summary["failed"]:
            status = "FAILED"
        client.set_terminated(parent, status=status)
    return summary


def _fit(sweep, pending, todo, runs, parent, quiet, storage, uri) -> None:
    """The pending members as Tune trials, on the Ray this process is connected to."""
    from ray import tune

    specs = {}
    for m in pending:
        specs[m.key] = {
            "config": to_toml(m.cfg),
            "resume_run": runs[m.key].info.run_id if todo[m.key] in ("resume", "extend") else None,
            "max_env_steps": m.cfg.qdrl.max_env_steps,
            "tags": {
                SWEEP_TAG: sweep.name,
                ROLE_TAG: "member",
                MEMBER_TAG: m.key,
                "mlflow.parentRunId": parent,
            },
        }
    checkpoint_root = str(Path(pending[0].cfg.checkpoint.dir).resolve() / sweep.name)
    trainable = tune.with_parameters(
        _run_member, members=specs, tracking=uri, checkpoint_root=checkpoint_root
    )
    if sweep.member_backend == "ray":
        import ray

        # The trial (the member's driver) takes the first bundle, each of the member's actors
        # its own (qdray.distributed.runtime.actor_placements). PACK fills a node before the
        # next: a member stays on one node where one holds it, and spans several where not.
        cluster = ray.cluster_resources()
        groups = {
            m.key: tune.PlacementGroupFactory(member_bundles(sweep, m, cluster), strategy="PACK")
            for m in pending
        }

        def resources(config: dict) -> Any:
            return groups[config["member"]]
    else:
        resources = {"cpu": sweep.cpus_per_member}
    trainable = tune.with_resources(trainable, resources)
    tuner = tune.Tuner(
        trainable,
        param_space={"member": tune.grid_search([m.key for m in pending])},
        tune_config=tune.TuneConfig(
            max_concurrent_trials=sweep.max_concurrent or None,
            # A member's process is kept for the next one: torch, MLflow and the envs are
            # imported once per CPU, not once per member.
            reuse_actors=True,
            trial_name_creator=lambda t: t.config["member"],
            trial_dirname_creator=lambda t: member_file_name(t.config["member"]),
        ),
        run_config=tune.RunConfig(
            name=sweep.name,
            storage_path=str((storage or Path.cwd() / "sweeps").resolve()),
            verbose=0 if quiet else 1,
        ),
    )
    tuner.fit()


def _summarise(client, experiment_id, sweep: Sweep, parent: str, wall_s: float) -> dict[str, Any]:
    """One row per member from its MLflow run; logged on the parent as ``members.csv``."""
    import tempfile

    import pandas as pd

    runs = member_runs(client, experiment_id, sweep.name)
    rows = []
    for m in sweep.members:
        run = runs.get(m.key)
        metrics = run.data.metrics if run else {}
        rows.append(
            {
                "member": m.key,
                "status": run.info.status if run else "MISSING",
                "mlflow_run_id": run.info.run_id if run else None,
                "env_steps": metrics.get("summary/env_steps"),
                "best_return": metrics.get("summary/best_return"),
                "goal_reached_at": metrics.get("summary/goal_reached_at"),
                "exploration_goal_reached_at": metrics.get("summary/exploration_goal_reached_at"),
                "wall_s": metrics.get("summary/wall_s"),
            }
        )
    table = pd.DataFrame(rows)
    with tempfile.TemporaryDirectory() as tmp:
        csv = Path(tmp) / "members.csv"
        table.to_csv(csv, index=False)
        client.log_artifact(parent, str(csv))
    finished = int((table["status"] == "FINISHED").sum())
    client.log_metric(parent, "members_finished", finished)
    return {
        "sweep": sweep.name,
        "mlflow_parent_run_id": parent,
        "members": rows,
        "finished": finished,
        "failed": len(rows) - finished,
        "wall_s": round(wall_s, 3),
    }
