"""``make gpu-check``'s own steps, run by the GPU machine's Python with ``PYTHONPATH=.``.

The GPU machine qdray is measured on has its own ``python3`` with torch's CUDA build, numpy,
scipy and pytest, and neither Ray nor MLflow nor a network; MuJoCo and gymnasium come as carried
wheels (``make gpu-wheels``). The Makefile's target calls, in order::

    python3 -m qdray.bench.gpu_check cuda           # a CUDA GPU, or exit 1 saying there is none
    python3 -m qdray.bench.gpu_check modules OUT    # what the check imports, and OUT/machine.json
    ... the equality test, bench learner, bench iteration (JSON into OUT) ...
    python3 -m qdray.bench.gpu_check table OUT      # the Table 2 projection from OUT's JSON

Each step that cannot do its part prints one ``gpu-check: ...`` line per reason on stderr and
exits 1, so the target stops there instead of reporting a number it did not measure.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

#: What the check imports beyond qdray (``pytest`` runs the equality test).
MODULES = ("numpy", "scipy", "torch", "pytest", "gymnasium", "mujoco")
#: The ones that come as carried wheels where the machine has no copy of its own.
CARRIED = ("gymnasium", "mujoco")
#: The check's whole budget on the GPU machine, which ``table`` compares its time with.
BUDGET_S = 8 * 60
NO_GPU = "gpu-check: torch sees no CUDA GPU"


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
    }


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


def projection(out: Path, cores: int = 16) -> dict[str, Any]:
    """The paper's QD-TD3 budget on ANT-MAZE (Table 2's 6e8 env steps) projected onto ``cores``
    cores and the GPU, from ``out``'s ``iteration.json`` (rollouts per core, the update on the
    GPU with its sampling and novelty) and ``learner.json`` (the bare GPU step, both batch
    modes). Raises :class:`CheckFailed` where a number is missing or was not measured on CUDA."""
    from qdray.bench.cluster import PAPER_ENV_STEPS, project_budget

    iteration = read_json(out / "iteration.json")
    learner = read_json(out / "learner.json")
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
    if not str(iteration.get("device", "")).startswith("cuda"):
        raise CheckFailed(
            f"gpu-check: iteration.json's learner ran on {iteration.get('device')!r}, not CUDA"
        )
    ant = learner.get("ant_maze")
    if not isinstance(ant, dict):
        raise CheckFailed("gpu-check: learner.json has no ant_maze row")
    _need(ant, ("ms_per_step", "ms_per_step_shared"), "learner.json's ant_maze row")
    if not str(ant.get("device", "")).startswith("cuda"):
        raise CheckFailed(f"gpu-check: learner.json's step ran on {ant.get('device')!r}, not CUDA")
    rows = [
        (
            "the update as the iteration measured it on the GPU (sampling and novelty included)",
            iteration["update_ms_per_gradient_step"],
            project_budget(iteration, cores),
        ),
        (
            "the bare GPU step of `bench learner`, per-actor batches",
            ant["ms_per_step"],
            project_budget(iteration, cores, ant["ms_per_step"]),
        ),
        (
            "the bare GPU step of `bench learner`, shared batch",
            ant["ms_per_step_shared"],
            project_budget(iteration, cores, ant["ms_per_step_shared"]),
        ),
    ]
    return {
        "env_steps": PAPER_ENV_STEPS,
        "cores": cores,
        "rollout_core_s_per_1000_env_steps": round(
            1e3 * iteration["rollout_core_s_per_env_step"], 4
        ),
        "rows": [{"update": what, "ms_per_gradient_step": ms, **p} for what, ms, p in rows],
    }


def format_projection(p: dict[str, Any]) -> list[str]:
    """Markdown lines of :func:`projection`."""
    first = p["rows"][0]
    lines = [
        f"Table 2's budget of QD-TD3 on ANT-MAZE, {p['env_steps']:,} env steps "
        f"({first['iterations']:,} iterations), projected onto {p['cores']} cores and this GPU "
        f"({first['workers']} policy workers at the measured "
        f"{p['rollout_core_s_per_1000_env_steps']} core-s per 1,000 env steps):",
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
    return lines


def _cmd_cuda(args: argparse.Namespace) -> None:
    problems = cuda_problems()
    if problems:
        raise CheckFailed("\n".join(problems))
    import torch

    print(f"gpu-check: {torch.cuda.get_device_name(0)}, torch {torch.__version__}")


def _cmd_modules(args: argparse.Namespace) -> None:
    problems = cuda_problems() + module_problems()
    if problems:
        raise CheckFailed("\n".join(problems))
    info = machine()
    if args.out:
        Path(args.out).mkdir(parents=True, exist_ok=True)
        (Path(args.out) / "machine.json").write_text(json.dumps(info, indent=2) + "\n")
    print("gpu-check: " + ", ".join(f"{k} {v}" for k, v in info.items()))


def _cmd_table(args: argparse.Namespace) -> None:
    out = Path(args.out)
    p = projection(out, args.cores)
    (out / "projection.json").write_text(json.dumps(p, indent=2) + "\n")
    print("\n".join(format_projection(p)))
    started = out / "started"
    if started.is_file():
        took = time.time() - float(started.read_text().strip())
        over = f", over its {BUDGET_S // 60}-minute budget" if took > BUDGET_S else ""
        print(f"gpu-check: done in {took / 60:.1f} minutes{over}; its files are in {out}/")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m qdray.bench.gpu_check")
    sub = parser.add_subparsers(dest="step", required=True)
    sub.add_parser("cuda", help="exit 1 unless torch sees a CUDA GPU").set_defaults(f=_cmd_cuda)
    modules = sub.add_parser("modules", help="exit 1 unless every module of the check imports")
    modules.add_argument("out", nargs="?", help="folder to write machine.json into")
    modules.set_defaults(f=_cmd_modules)
    table = sub.add_parser("table", help="the Table 2 projection from the folder's JSON")
    table.add_argument("out", help="gpu-check's output folder (GPU_OUT)")
    table.add_argument("--cores", type=int, default=16, help="cores to project onto")
    table.set_defaults(f=_cmd_table)
    args = parser.parse_args(argv)
    try:
        args.f(args)
    except CheckFailed as err:
        print(err, file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
