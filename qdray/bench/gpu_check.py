"""``make gpu-check``: the GPU learner checked and measured in one bounded call, run by the GPU
machine's own Python with ``PYTHONPATH=.``.

The GPU machine qdray is measured on has its own ``python3`` with torch's CUDA build, numpy,
scipy and pytest, and neither Ray nor MLflow nor a network; MuJoCo and gymnasium come as carried
wheels (``make gpu-wheels``). A slot on it may be one try of a few minutes, so the check is one
command, ``python3 -m qdray.bench.gpu_check run OUT`` (the Makefile's target, under a
``timeout``), that runs its steps one after the other, each a subprocess with its own time
limit, all of them within :data:`BUDGET_S`::

    cuda       a CUDA GPU, or stop saying there is none         cuda.txt
    wheels     the carried wheels' size, then pip --no-index    wheels.txt
    modules    what the check imports, the ANT-MAZE model       modules.txt, machine.json
    equality   the GPU tests (pytest -k gpu)                    equality.txt
    iteration  `bench iteration`: ANT-MAZE QD-TD3, GPU learner  iteration.json (+ .log)
    learner    `bench learner --device cuda`                    learner.json (+ .log)
    table      the Table 2 projection from the JSON above       projection.md, projection.json

After each step it rewrites ``OUT/progress.json`` and appends a row to ``OUT/report.md`` (and
prints it), so a run cut anywhere, by a step's limit, the budget or a signal, still leaves what
it measured. A step that times out or fails is recorded and the next one runs (the table takes
what is there); only the first three stop the check, since nothing after them could run. With
``--dry-run`` (``make gpu-check GPU_DRY_RUN=1``) it runs the whole script on a machine without a
GPU: the GPU steps are skipped or stand in at toy sizes on the CPU (:func:`plan`).

The steps can also be run one by one (``python3 -m qdray.bench.gpu_check cuda``, ``wheels``,
``modules``, ``table``: each prints one ``gpu-check: ...`` line per reason it cannot do its part
on stderr and exits 1).
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

#: The repository's root: the steps' working folder and the first entry of their PYTHONPATH.
ROOT = Path(__file__).resolve().parents[2]
#: What the check imports beyond qdray (``pytest`` runs the equality test).
MODULES = ("numpy", "scipy", "torch", "pytest", "gymnasium", "mujoco")
#: The ones that come as carried wheels where the machine has no copy of its own.
CARRIED = ("gymnasium", "mujoco")
#: The check's whole budget on the GPU machine, cold (an empty inductor cache), end to end.
BUDGET_S = 8 * 60
#: Each step's own limit, s (the budget caps them too). What a step should take, cold, on a
#: 16-core machine with one GPU, is in the comment: the limits give the compiles room, whose
#: time this project could not measure on a GPU; the sum is over the budget on purpose, since
#: the budget, not the sum, bounds the whole.
LIMITS = {
    "cuda": 60,  # torch's import and CUDA's start: seconds
    "wheels": 90,  # pip unpacking about 25 MiB of wheels from the folder: seconds
    "modules": 60,  # the imports and the ANT-MAZE model: seconds
    "equality": 150,  # the GPU tests: a dozen small steps compiled by inductor and triton
    "iteration": 180,  # 180,000 ANT-MAZE env steps on one core (a minute), the ANT compile
    "learner": 150,  # both shapes and batch modes compiled (ANT's per-actor one cached), timed
    "table": 60,  # the projection: imports (qdray.loop's actor split: torch) and arithmetic
}
#: A step given less time than this (the budget nearly spent) is skipped, not started.
MIN_STEP_S = 10
#: The carried wheels may come to this much: the device carries at most 64 MiB of ignored
#: files, and the rest of that is left to whatever else a call carries.
WHEELS_MAX_MIB = 60
NO_GPU = "gpu-check: torch sees no CUDA GPU"
#: Toy sizes of the iteration a dry run stands in with on the CPU: the same command, the
#: learner eager on the CPU, episodes of 20 steps (seconds, not minutes).
DRY_ITERATION = [
    "runtime.device=cpu",
    "runtime.learner_backend=eager",
    "env.max_episode_steps=20",
    "qdrl.gradient_steps_ratio=0.05",
    "td3.batch_size=8",
    "td3.actor_hidden=[8, 8]",
    "td3.critic_hidden=[8, 8]",
    "replay.capacity=1000",
    "archive.max_size=10",
]


class CheckFailed(RuntimeError):
    """A step of the check could not measure what it is for; the message is its lines."""


def cuda_problems() -> list[str]:
    """Why torch here cannot run the learner on a CUDA GPU (empty: it can)."""
    try:
        import torch
    except ImportError as err:
        return [f"gpu-check: cannot import torch ({err})"]
    if torch.cuda.is_available():
        return []
    build = f"CUDA {torch.version.cuda}" if torch.version.cuda else "a build without CUDA"
    return [f"{NO_GPU} (torch {torch.__version__}, {build})"]


def module_problems() -> list[str]:
    """What the check needs and cannot import here, and an ANT-MAZE model that does not build."""
    import importlib

    problems = []
    for name in MODULES:
        try:
            importlib.import_module(name)
        except Exception as err:  # an ImportError, or a carried wheel that does not load
            hint = (
                " (carried as wheels: `make gpu-wheels` where PyPI is reachable, then carry "
                "the wheels' folder with the working tree)"
                if name in CARRIED
                else ""
            )
            problems.append(f"gpu-check: cannot import {name}: {type(err).__name__}: {err}{hint}")
    if problems:
        return problems
    try:
        from qdray.envs.ant_maze import build_model

        build_model()
    except Exception as err:
        problems.append(
            f"gpu-check: the ANT-MAZE model does not build ({type(err).__name__}: {err})"
        )
    return problems


def machine() -> dict[str, Any]:
    """What the numbers were measured on."""
    import platform

    import mujoco
    import numpy
    import torch

    cuda = torch.cuda.is_available()
    return {
        "gpu": torch.cuda.get_device_name(0) if cuda else None,
        "gpu_memory_gib": round(torch.cuda.get_device_properties(0).total_memory / 2**30, 1)
        if cuda
        else None,
        "cpu_cores": os.cpu_count(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "torch_cuda": torch.version.cuda,
        "numpy": numpy.__version__,
        "mujoco": mujoco.__version__,
        "ray_importable": _importable("ray"),
        "mlflow_importable": _importable("mlflow"),
        "compile_on_cuda": _compile_on_cuda() if cuda else None,
    }


def _compile_on_cuda() -> str:
    """ "ok", or why torch.compile cannot build the step's GPU kernels here (triton, its C
    compiler, Python's headers): the learner then captures its eager step, slower but right."""
    from qdray.step import compile_unavailable

    try:
        reason = compile_unavailable("cuda")
    except TypeError:  # a qdray whose check knows the CPU's toolchain only
        return "not checked: this qdray checks the CPU's compiler only"
    return reason or "ok"


def _importable(name: str) -> bool:
    import importlib.util

    try:
        return importlib.util.find_spec(name) is not None
    except (ImportError, ValueError):
        return False


def read_json(path: Path) -> dict[str, Any]:
    """The JSON object a benchmark printed into ``path``: the first line that opens an object
    starts it (a library's line printed before it is skipped)."""
    if not path.is_file():
        raise CheckFailed(f"gpu-check: {path} is missing: its step did not run")
    text = path.read_text()
    start = next((i for i, line in enumerate(text.splitlines(True)) if line.startswith("{")), None)
    if start is None:
        raise CheckFailed(f"gpu-check: {path} holds no JSON object")
    try:
        value, _ = json.JSONDecoder().raw_decode("".join(text.splitlines(True)[start:]))
    except json.JSONDecodeError as err:
        raise CheckFailed(f"gpu-check: {path} does not parse: {err}") from err
    return value


def _need(data: dict[str, Any], keys: tuple[str, ...], what: str) -> None:
    missing = [k for k in keys if data.get(k) is None]
    if missing:
        raise CheckFailed(f"gpu-check: {what} has no {', '.join(missing)}")


def projection(
    out: Path, cores: int = 16, ray_overhead_s: float | None = None, allow_cpu: bool = False
) -> dict[str, Any]:
    """The paper's QD-TD3 budget on ANT-MAZE (Table 2's 6e8 env steps) projected onto ``cores``
    cores and the GPU, from ``out``'s ``iteration.json`` (the update on the GPU with its sampling
    and novelty, the rollouts of the busiest worker's slice on one core) and, where that step
    ran, ``learner.json`` (the bare GPU step, both batch modes); the model is
    :func:`qdray.bench.cluster.project_iteration`'s, with Ray's overhead (``ray_overhead_s``,
    default measured on Ray) in place of the in-process driver's. Raises :class:`CheckFailed`
    where the iteration's numbers are missing or were not measured on CUDA (``allow_cpu``: a
    dry run's toy numbers on the CPU); a ``learner.json`` that is missing or not CUDA's leaves
    its rows out, with a note saying why."""
    from qdray.bench.cluster import PAPER_ENV_STEPS, project_budget

    iteration = read_json(out / "iteration.json")
    keys = (
        "n_actors",
        "env_steps_per_iteration",
        "gradient_steps_per_iteration",
        "update_ms_per_gradient_step",
        "rollout_core_s_per_env_step",
        "archive_s",
        "overhead_s",
    )
    _need(iteration, keys, "iteration.json")
    if not allow_cpu and not str(iteration.get("device", "")).startswith("cuda"):
        raise CheckFailed(
            f"gpu-check: iteration.json's learner ran on {iteration.get('device')!r}, not CUDA"
        )

    def budget(gpu_ms: float | None) -> dict[str, Any]:
        return project_budget(iteration, cores, gpu_ms, ray_overhead_s=ray_overhead_s)

    rows = [
        (
            "the update as the iteration measured it on the GPU (sampling and novelty included)",
            iteration["update_ms_per_gradient_step"],
            budget(None),
        )
    ]
    notes = []
    try:
        ant = _learner_row(out, allow_cpu)
    except CheckFailed as err:
        notes.append(f"{err} (no rows of the bare step)".removeprefix("gpu-check: "))
    else:
        for mode, key in (("per-actor batches", "ms_per_step"), ("shared", "ms_per_step_shared")):
            what = f"the bare GPU step of `bench learner`, {mode} batch".replace("es batch", "es")
            rows.append((what, ant[key], budget(ant[key])))
    return {
        "env_steps": PAPER_ENV_STEPS,
        "cores": cores,
        "device": iteration.get("device"),
        "rollout_core_s_per_1000_env_steps": round(
            1e3 * rows[0][2]["rollout_core_s_per_env_step"], 4
        ),
        "rows": [{"update": what, "ms_per_gradient_step": ms, **p} for what, ms, p in rows],
        "notes": notes,
    }


def _learner_row(out: Path, allow_cpu: bool) -> dict[str, Any]:
    learner = read_json(out / "learner.json")
    ant = learner.get("ant_maze")
    if not isinstance(ant, dict):
        raise CheckFailed("gpu-check: learner.json has no ant_maze row")
    _need(ant, ("ms_per_step", "ms_per_step_shared"), "learner.json's ant_maze row")
    if not allow_cpu and not str(ant.get("device", "")).startswith("cuda"):
        raise CheckFailed(f"gpu-check: learner.json's step ran on {ant.get('device')!r}, not CUDA")
    return ant


def format_projection(p: dict[str, Any]) -> list[str]:
    """Markdown lines of :func:`projection`."""
    first = p["rows"][0]
    lines = [
        f"Table 2's budget of QD-TD3 on ANT-MAZE, {p['env_steps']:,} env steps "
        f"({first['iterations']:,} iterations), projected onto {p['cores']} cores and this GPU: "
        f"{first['workers']} policy workers, the busiest playing "
        f"{first['busiest_worker_actors']} actors' episodes at "
        f"{p['rollout_core_s_per_1000_env_steps']} core-s per 1,000 env steps "
        f"({first['rollout_speed']}); Ray's overhead {first['overhead_s']:.3f} s an iteration "
        f"({first['overhead']}):",
        "",
        "| update | ms a population step | rollouts, s | update, s | s per iteration | total |",
        "|---|---|---|---|---|---|",
    ]
    for r in p["rows"]:
        lines.append(
            f"| {r['update']} | {r['ms_per_gradient_step']:.2f} | {r['rollout_s']:.2f} | "
            f"{r['update_s']:.2f} | {r['iteration_s']:.2f} | {r['total_hours']} hours "
            f"({r['total_days']} days) |"
        )
    if not str(p.get("device") or "").startswith("cuda"):
        lines += ["", f"A dry run's numbers, measured on {p.get('device')!r}: no projection."]
    lines += [f"- {note}" for note in p["notes"]]
    return lines


def wheels(folder: Path, max_mib: float = WHEELS_MAX_MIB) -> tuple[list[Path], float]:
    """The carried wheels in ``folder`` and their size in MiB; raises :class:`CheckFailed` where
    they come to more than ``max_mib`` (more than the device carries beside the working tree)."""
    found = sorted(Path(folder).glob("*.whl"))
    mib = sum(w.stat().st_size for w in found) / 2**20
    if mib > max_mib:
        raise CheckFailed(
            f"gpu-check: {mib:.1f} MiB of wheels in {folder}/, over the {max_mib:g} MiB that may "
            "be carried: leave out what the GPU machine has (GPU_WHEELS_EXCLUDE)"
        )
    return found, mib


def install_command(found: list[Path], site: Path) -> list[str]:
    """pip installing the carried wheels into ``site`` without an index, a cache or their
    dependencies (the folder holds those, numpy aside: the machine's own)."""
    return [
        *(sys.executable, "-m", "pip", "install", "-q", "--no-index", "--no-deps"),
        *("--no-cache-dir", "--upgrade", "--target", str(site)),
        *map(str, found),
    ]


def _has_pip() -> bool:
    import importlib.util

    return importlib.util.find_spec("pip") is not None


def unpack_wheels(found: list[Path], site: Path) -> None:
    """What pip's install does for these wheels, for a Python without pip: a wheel is a zip of
    what goes into site-packages, and of ``NAME.data/purelib`` and ``platlib``, which go there
    too (its scripts and headers, which nothing here runs, are left out). Their dependencies
    are wheels of the folder as well, so nothing is resolved."""
    import shutil
    import zipfile

    site.mkdir(parents=True, exist_ok=True)
    for wheel in found:
        with zipfile.ZipFile(wheel) as z:
            for member in z.infolist():
                parts = Path(member.filename).parts
                if not parts or ".." in parts or member.is_dir():
                    continue
                if parts[0].endswith(".data"):
                    if len(parts) < 3 or parts[1] not in ("purelib", "platlib"):
                        continue
                    parts = parts[2:]
                target = site.joinpath(*parts)
                target.parent.mkdir(parents=True, exist_ok=True)
                with z.open(member) as src, open(target, "wb") as dst:
                    shutil.copyfileobj(src, dst)
                if (member.external_attr >> 16) & 0o111:  # a shared library's mode kept
                    target.chmod((member.external_attr >> 16) & 0o777)


def _cmd_cuda(args: argparse.Namespace) -> None:
    problems = cuda_problems()
    if problems and args.dry_run:
        print(f"{problems[0]}: a dry run goes on without it")
        return
    if problems:
        raise CheckFailed("\n".join(problems))
    import torch

    print(f"gpu-check: {torch.cuda.get_device_name(0)}, torch {torch.__version__}")


def _cmd_wheels(args: argparse.Namespace) -> None:
    found, mib = wheels(Path(args.folder), args.max_mib)
    if not found:
        print(
            f"gpu-check: no wheels in {args.folder}/ (make gpu-wheels): MuJoCo and gymnasium "
            "must be this Python's own"
        )
        return
    for w in found:
        print(f"  {w.name}  {w.stat().st_size / 2**20:.1f} MiB")
    command = install_command(found, Path(args.site))
    if args.dry_run:  # built for the GPU machine's CPython, not necessarily this one
        print(f"gpu-check: a dry run installs nothing; it would run: {shlex.join(command)}")
    elif not _has_pip():
        print(f"gpu-check: this Python has no pip: the wheels unpacked into {args.site}/")
        unpack_wheels(found, Path(args.site))
    else:
        done = subprocess.run(command)
        if done.returncode != 0:
            raise CheckFailed(f"gpu-check: pip could not install the wheels ({done.returncode})")
    print(f"gpu-check: {len(found)} wheels, {mib:.1f} MiB of the {args.max_mib:g} MiB carried")


def _cmd_modules(args: argparse.Namespace) -> None:
    problems = ([] if args.dry_run else cuda_problems()) + module_problems()
    if problems:
        raise CheckFailed("\n".join(problems))
    info = machine()
    if args.out:
        Path(args.out).mkdir(parents=True, exist_ok=True)
        (Path(args.out) / "machine.json").write_text(json.dumps(info, indent=2) + "\n")
    if info["compile_on_cuda"] not in (None, "ok"):
        print(
            f"gpu-check: torch.compile cannot build the GPU step here ({info['compile_on_cuda']}): "
            "the learner captures its eager step instead (cuda_graph(eager))"
        )
    print("gpu-check: " + ", ".join(f"{k} {v}" for k, v in info.items()))


def _cmd_table(args: argparse.Namespace) -> None:
    out = Path(args.out)
    p = projection(out, args.cores, args.ray_overhead_s, args.allow_cpu)
    (out / "projection.json").write_text(json.dumps(p, indent=2) + "\n")
    print("\n".join(format_projection(p)))


# --- the whole check ----------------------------------------------------------------------------


@dataclass
class Step:
    """One step of the check: a command, its limit, where its output goes."""

    name: str
    argv: list[str]
    #: the file in OUT its standard output goes to (and its standard error, without ``log``)
    output: str
    #: the file in OUT its standard error goes to (a JSON output stays parseable)
    log: str | None = None
    env: dict[str, str] = field(default_factory=dict)
    limit_s: float = 60
    #: a failure stops the check: nothing after it could run
    needed: bool = False
    #: runs even after the steps before it failed or timed out (on what they left), in time
    #: kept back for it from the budget
    always: bool = False
    #: why a dry run skips it (None: it runs, as it is or standing in at toy sizes)
    skip: str | None = None


def plan(
    out: Path,
    wheels_folder: Path = Path("gpu-wheels"),
    dry_run: bool = False,
    iterations: int = 2,
    cores: int = 16,
    learner_args: list[str] = (),
    iteration_args: list[str] = (),
    ray_overhead_s: float | None = None,
    max_mib: float = WHEELS_MAX_MIB,
) -> list[Step]:
    """The check's steps, in order. A dry run (a machine without a GPU) keeps every step but
    these: the cuda and modules steps go on without a GPU, the wheels are measured but not
    installed, the GPU tests run without ``QDRAY_REQUIRE_GPU`` (so they skip), the iteration
    runs at toy sizes (:data:`DRY_ITERATION`) with its learner on the CPU, the learner
    benchmark (CUDA only) is skipped, and the table takes CPU numbers, labelled as such."""
    me = [sys.executable, "-m", "qdray.bench.gpu_check"]
    dry = ["--dry-run"] if dry_run else []
    cli = [sys.executable, "-m", "qdray.cli"]
    site = Path(wheels_folder) / "site"
    tests = ["tests/td3_test.py", "tests/step_test.py", "tests/gpu_test.py"]
    pytest = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *tests, "-k", "gpu"]
    overrides = DRY_ITERATION if dry_run else ["runtime.backend=local", "runtime.device=cuda"]
    if dry_run:
        overrides = ["runtime.backend=local", *overrides]
    iteration = [*cli, "bench", "iteration", "--iterations", "1" if dry_run else str(iterations)]
    iteration += ["--cores", str(cores)]
    iteration += [a for o in overrides for a in ("--set", o)]
    overhead = [] if ray_overhead_s is None else ["--ray-overhead-s", str(ray_overhead_s)]
    table = [*me, "table", str(out), "--cores", str(cores), *overhead]
    wheel_step = [*me, "wheels", str(wheels_folder), str(site), "--max-mib", str(max_mib), *dry]
    steps = [
        Step("cuda", [*me, "cuda", *dry], "cuda.txt", needed=True),
        Step("wheels", wheel_step, "wheels.txt", needed=True),
        Step("modules", [*me, "modules", str(out), *dry], "modules.txt", needed=True),
        Step("equality", pytest, "equality.txt", env={} if dry_run else {"QDRAY_REQUIRE_GPU": "1"}),
        Step(
            "iteration",
            [*iteration, *overhead, *iteration_args],
            "iteration.json",
            log="iteration.log",
        ),
        Step(
            "learner",
            [*cli, "bench", "learner", "--device", "cuda", "--no-baseline", *learner_args],
            "learner.json",
            log="learner.log",
            skip="a dry run: it measures the step on CUDA only" if dry_run else None,
        ),
        Step("table", table + (["--allow-cpu"] if dry_run else []), "projection.md", always=True),
    ]
    for s in steps:
        s.limit_s = LIMITS[s.name]
    return steps


class Cut(BaseException):
    """The check was told to stop (SIGTERM: the ``timeout`` around it, a scheduler)."""


def _stop(signum, frame):
    raise Cut(signal.Signals(signum).name)


def _kill(proc: subprocess.Popen) -> None:
    """The step's whole process group (it runs in a session of its own): its children too."""
    for sig, wait in ((signal.SIGTERM, 5), (signal.SIGKILL, 5)):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            return
        try:
            proc.wait(timeout=wait)
            return
        except subprocess.TimeoutExpired:
            pass


def _tail(path: Path, lines: int) -> list[str]:
    try:
        text = path.read_text(errors="replace").splitlines()
    except OSError:
        return []
    return [line for line in text if line.strip()][-lines:]


def summary(step: Step, out: Path) -> str:
    """One line of what a step found, for the report: its JSON's key numbers, or the last line
    of its output."""
    try:
        if step.name == "iteration":
            it = read_json(out / step.output)
            slices = ", ".join(
                f"{1e3 * r['core_s_per_env_step']:.3f} for a worker of {r['actors']} on one thread"
                for r in it.get("worker_rollouts") or ()
            )
            return (
                f"update {it['update_ms_per_gradient_step']} ms a population step on "
                f"{it['device']} ({it.get('learner_backend') or it.get('backend')}), compile "
                f"{it['compile_s']} s; rollouts {1e3 * it['rollout_core_s_per_env_step']:.3f} "
                f"core-s per 1,000 env steps in process" + (f", {slices}" if slices else "")
            )
        if step.name == "learner":
            rows = read_json(out / step.output)
            return "; ".join(
                f"{name} {r['ms_per_step']:.3f} ms a step, shared {r['ms_per_step_shared']:.3f} "
                f"({r['backend']}, compile {r['compile_s']:.1f} s)"
                for name, r in rows.items()
                if isinstance(r, dict) and "ms_per_step" in r
            )
        if step.name == "table":
            p = read_json(out / "projection.json")
            return f"Table 2's budget on {p['cores']} cores: " + "; ".join(
                f"{r['total_hours']} hours at {r['ms_per_gradient_step']:.2f} ms a step"
                for r in p["rows"]
            )
    except (CheckFailed, KeyError, TypeError, ValueError):
        pass
    last = _tail(out / step.output, 1)
    return last[0].removeprefix("gpu-check: ") if last else ""


class Progress:
    """What the check has done so far, on disk after every step: ``progress.json`` (rewritten
    whole, through a rename) and ``report.md`` (appended), and on standard output."""

    def __init__(self, out: Path, budget_s: float, dry_run: bool) -> None:
        self.out = out
        self.started = time.time()
        self.record: dict[str, Any] = {
            "started": time.strftime("%Y-%m-%d %H:%M:%S %Z", time.localtime(self.started)),
            "budget_s": budget_s,
            "dry_run": dry_run,
            "steps": [],
            "finished": False,
        }
        self._write()
        kind = "a dry run (no GPU steps)" if dry_run else "on the GPU"
        with open(out / "report.md", "w") as f:
            f.write(
                f"# make gpu-check, {self.record['started']}, {kind}, budget {budget_s:.0f} s\n\n"
                "| step | status | s | limit, s | what it found |\n|---|---|---|---|---|\n"
            )
        print(f"gpu-check: {kind}, within {budget_s:.0f} s; its files go to {out}/", flush=True)

    def _write(self) -> None:
        tmp = self.out / "progress.json.tmp"
        tmp.write_text(json.dumps(self.record, indent=2) + "\n")
        tmp.replace(self.out / "progress.json")

    def add(self, step: Step, status: str, wall_s: float, limit_s: float | None, found: str):
        entry = {
            "step": step.name,
            "status": status,
            "wall_s": round(wall_s, 1),
            "limit_s": None if limit_s is None else round(limit_s),
            "output": step.output,
            "found": found,
        }
        self.record["steps"].append(entry)
        self._write()
        limit = "" if limit_s is None else f"{limit_s:.0f}"
        cell = found.replace("|", "/")
        with open(self.out / "report.md", "a") as f:
            f.write(f"| {step.name} | {status} | {wall_s:.1f} | {limit} | {cell} |\n")
        took = "" if limit_s is None else f" ({wall_s:.1f} s of {limit_s:.0f} s)"
        print(f"gpu-check: {step.name}: {status}{took}{': ' + found if found else ''}", flush=True)

    def finish(self, exit_status: int, lines: list[str]) -> None:
        self.record.update(
            finished=True, exit_status=exit_status, wall_s=round(time.time() - self.started, 1)
        )
        self._write()
        if lines:
            with open(self.out / "report.md", "a") as f:
                f.write("\n" + "\n".join(lines) + "\n")


def run_steps(
    steps: list[Step],
    out: Path,
    budget_s: float = BUDGET_S,
    dry_run: bool = False,
    site: Path | None = None,
) -> int:
    """Runs ``steps`` one after the other within ``budget_s``, each in its own session with
    its own limit (``Step.limit_s``, or what is left of the budget once the time of the
    ``always`` steps after it is kept back), with the repository and ``site`` (where the
    wheels go) first on its PYTHONPATH, recording each in :class:`Progress`. Returns 0 when
    every step that ran succeeded, else 1."""
    out.mkdir(parents=True, exist_ok=True)
    progress = Progress(out, budget_s, dry_run)
    deadline = time.monotonic() + budget_s
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    paths = [str(ROOT), *([str(site)] if site else []), os.environ.get("PYTHONPATH")]
    env["PYTHONPATH"] = os.pathsep.join(filter(None, paths))
    previous = signal.signal(signal.SIGTERM, _stop)
    failed, stopped, step, closing = False, None, steps[0], []
    try:
        for i, step in enumerate(steps):
            kept = sum(s.limit_s for s in steps[i + 1 :] if s.always)
            left = deadline - time.monotonic() - (0 if step.always else kept)
            limit = min(step.limit_s, left)
            if stopped or step.skip:
                progress.add(step, f"skipped: {stopped or step.skip}", 0.0, None, "")
                continue
            if limit < MIN_STEP_S:
                progress.add(step, "skipped: out of time", 0.0, None, "")
                failed = True
                continue
            status, wall = _run(step, out, env, limit)
            ok = status == "ok"
            found = summary(step, out)
            progress.add(step, status, wall, limit, found)
            if not ok:
                failed = True
                for line in _tail(out / (step.log or step.output), 15):
                    print(f"  {line}", flush=True)
                if step.needed:  # nothing after it could run, the table included
                    stopped = f"{step.name} did not pass"
            if step.always and ok:  # the table: in full, here and at the report's end
                closing = (out / step.output).read_text(errors="replace").splitlines()[:200]
                print("\n".join(closing), flush=True)
    except (Cut, KeyboardInterrupt) as err:
        failed = True
        progress.add(step, f"cut: {err or 'interrupted'}", 0.0, None, "")
    finally:
        signal.signal(signal.SIGTERM, previous)
    took = time.time() - progress.started
    progress.finish(int(failed), closing)
    steps_ok = sum(e["status"] == "ok" for e in progress.record["steps"])
    print(
        f"gpu-check: {'a dry run ' if dry_run else ''}done in {took / 60:.1f} minutes of its "
        f"{budget_s / 60:.0f}: {steps_ok} of {len(progress.record['steps'])} steps ok"
        f"{', some did not pass' if failed else ''}; its files are in {out}/",
        flush=True,
    )
    return int(failed)


def _run(step: Step, out: Path, env: dict[str, str], limit_s: float) -> tuple[str, float]:
    started = time.monotonic()
    with open(out / step.output, "w") as stdout:
        stderr = open(out / step.log, "w") if step.log else subprocess.STDOUT
        try:
            proc = subprocess.Popen(
                step.argv,
                cwd=ROOT,
                env={**env, **step.env},
                stdin=subprocess.DEVNULL,
                stdout=stdout,
                stderr=stderr,
                start_new_session=True,
            )
            try:
                rc = proc.wait(timeout=limit_s)
            except subprocess.TimeoutExpired:
                _kill(proc)
                return f"timed out after {limit_s:.0f} s", time.monotonic() - started
            except BaseException:
                _kill(proc)
                raise
        finally:
            if step.log:
                stderr.close()
    wall = time.monotonic() - started
    return ("ok" if rc == 0 else f"failed (exit status {rc})"), wall


def _from_root(path: str) -> Path:
    """``path`` (from the working folder) as the steps see it from the repository's root, where
    they run: relative where it lies inside the root, so that what the check writes into a
    folder there (its report, its JSON) names no path of this machine; absolute elsewhere."""
    resolved = Path(path).resolve()
    return resolved.relative_to(ROOT) if resolved.is_relative_to(ROOT) else resolved


def _cmd_run(args: argparse.Namespace) -> int:
    # The check and its steps run in the repository's root, so the folders given are taken
    # from there (relative inside it: what the check writes names no path of this machine).
    out, wheels_folder = _from_root(args.out), _from_root(args.wheels)
    os.chdir(ROOT)
    steps = plan(
        out,
        wheels_folder,
        args.dry_run,
        args.iterations,
        args.cores,
        shlex.split(args.learner_args),
        shlex.split(args.iteration_args),
        args.ray_overhead_s,
        args.max_mib,
    )
    if args.print:
        for step in steps:
            env = " ".join(f"{k}={v}" for k, v in step.env.items())
            print(f"{step.name}: {env + ' ' if env else ''}{shlex.join(step.argv)}")
        return 0
    return run_steps(steps, out, args.budget_s, args.dry_run, wheels_folder / "site")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m qdray.bench.gpu_check")
    sub = parser.add_subparsers(dest="step", required=True)
    dry = {"action": "store_true", "help": "a machine without a GPU: go on without one"}
    run = sub.add_parser("run", help="the whole check, within --budget-s (make gpu-check)")
    run.add_argument("out", help="the output folder (GPU_OUT)")
    run.add_argument("--dry-run", action="store_true", help="no GPU: the GPU steps skipped")
    run.add_argument("--budget-s", type=float, default=BUDGET_S, help="the whole check's limit")
    run.add_argument("--wheels", default="gpu-wheels", help="the carried wheels' folder")
    run.add_argument("--max-mib", type=float, default=WHEELS_MAX_MIB, help="their size limit")
    run.add_argument("--iterations", type=int, default=2, help="ANT-MAZE iterations measured")
    run.add_argument("--cores", type=int, default=16, help="cores to project onto")
    run.add_argument("--learner-args", default="", help="more flags of `bench learner`")
    run.add_argument("--iteration-args", default="", help="more flags of `bench iteration`")
    run.add_argument("--ray-overhead-s", type=float, default=None, help="Ray's, for the table")
    run.add_argument("--print", action="store_true", help="print the steps' commands, run none")
    run.set_defaults(f=_cmd_run)
    cuda = sub.add_parser("cuda", help="exit 1 unless torch sees a CUDA GPU")
    cuda.add_argument("--dry-run", **dry)
    cuda.set_defaults(f=_cmd_cuda)
    wheel = sub.add_parser("wheels", help="the carried wheels' size, then their install")
    wheel.add_argument("folder", help="the carried wheels (GPU_WHEELS)")
    wheel.add_argument("site", help="the folder to install them into (on PYTHONPATH after)")
    wheel.add_argument("--max-mib", type=float, default=WHEELS_MAX_MIB, help="their size limit")
    wheel.add_argument("--dry-run", action="store_true", help="measure them, install nothing")
    wheel.set_defaults(f=_cmd_wheels)
    modules = sub.add_parser("modules", help="exit 1 unless every module of the check imports")
    modules.add_argument("out", nargs="?", help="folder to write machine.json into")
    modules.add_argument("--dry-run", **dry)
    modules.set_defaults(f=_cmd_modules)
    table = sub.add_parser("table", help="the Table 2 projection from the folder's JSON")
    table.add_argument("out", help="gpu-check's output folder (GPU_OUT)")
    table.add_argument("--cores", type=int, default=16, help="cores to project onto")
    table.add_argument(
        "--ray-overhead-s",
        type=float,
        default=None,
        help="Ray's cost of an iteration (default qdray.bench.cluster.RAY_OVERHEAD_S)",
    )
    table.add_argument(
        "--allow-cpu", action="store_true", help="a dry run's CPU numbers, labelled as such"
    )
    table.set_defaults(f=_cmd_table)
    args = parser.parse_args(argv)
    try:
        return args.f(args) or 0
    except CheckFailed as err:
        print(err, file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
