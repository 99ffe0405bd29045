"""``qdray run | resume | sweep | keys | presets | bench``: the command line. It parses arguments
and prints; running an experiment is :mod:`qdray.experiment`."""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
from pathlib import Path
from typing import Any

from qdray.config import PRESETS, ConfigError, describe_keys, load_config, toml_value
from qdray.experiment import RunOptions, format_duration, load_resume, run_experiment
from qdray.loop import PartDied
from qdray.tracking import TrackingError


def _print_summary(summary: dict[str, Any]) -> None:
    reached = summary["goal_reached_at"]
    score = summary.get("best_score")
    print(
        f"done: {summary['env_steps']:,} env steps "
        f"| best episode return {summary['best_return']:.2f} "
        f"| goal first reached at {f'{reached:,} env steps' if reached is not None else 'never'} "
        f"{'' if score is None else f'| best score {score:.2f} '}"
        f"| wall {format_duration(summary['wall_s'])} ({summary['wall_s']:.1f} s) "
        f"| MLflow run {summary['mlflow_run_id'] or '(tracking off)'}"
    )


def _cmd_run(args: argparse.Namespace) -> int:
    cfg = load_config(
        args.config,
        args.set,
        seed=args.seed,
        preset=args.preset,
        qdrl__max_env_steps=args.max_env_steps,
        runtime__workers=args.workers,
        runtime__backend="local" if args.local else None,
    )
    options = RunOptions(
        summary_path=Path(args.summary) if args.summary else None,
        quiet=args.quiet,
        output_dir=Path(args.out) if args.out else None,
        stop_at_goal=args.stop_at_goal,
        address=args.address,
    )
    summary = run_experiment(cfg, options)
    _print_summary(summary)
    return 0


def _cmd_resume(args: argparse.Namespace) -> int:
    cfg, resume = load_resume(args.run)
    if args.max_env_steps is not None:
        cfg.qdrl.max_env_steps = args.max_env_steps
    options = RunOptions(
        summary_path=Path(args.summary) if args.summary else None,
        quiet=args.quiet,
        output_dir=Path(args.out) if args.out else None,
        address=args.address,
    )
    summary = run_experiment(cfg, options, resume)
    _print_summary(summary)
    return 0


def _cmd_sweep(args: argparse.Namespace) -> int:
    from qdray.sweep import load_sweep, run_sweep

    sweep = load_sweep(args.sweep, args.set)
    if args.dry_run:
        for m in sweep.members:
            print(f"{m.key:40s} {m.config_path}  {' '.join(m.overrides)}")
        return 0
    summary = run_sweep(sweep, address=args.address, quiet=args.quiet)
    for row in summary["members"]:
        best, steps = row["best_return"], row["env_steps"]
        print(
            f"{row['member']:40s} {row['status']:9s} "
            f"best {'-' if best is None else f'{best:.2f}'} "
            f"steps {'-' if steps is None else f'{steps:,.0f}'}"
        )
    print(
        f"sweep {summary['sweep']}: {summary['finished']}/{len(summary['members'])} finished "
        f"in {format_duration(summary['wall_s'])} "
        f"| MLflow parent run {summary['mlflow_parent_run_id']}"
    )
    if args.summary:
        Path(args.summary).parent.mkdir(parents=True, exist_ok=True)
        Path(args.summary).write_text(json.dumps(summary, indent=2) + "\n")
    return 0 if summary["failed"] == 0 else 1


def _cmd_ray_stop(args: argparse.Namespace) -> int:
    from qdray.distributed.head import stop_head

    n = stop_head(args.port)
    print(
        f"qdray: stopped the Ray head on port {args.port} ({n} processes)"
        if n
        else f"qdray: no Ray head on port {args.port}"
    )
    return 0


def _cmd_keys(args: argparse.Namespace) -> int:
    for key, default, text in describe_keys():
        print(f"{key:32s} {default:20s} {text}")
    return 0


def _cmd_presets(args: argparse.Namespace) -> int:
    for name, keys in PRESETS.items():
        if not keys:
            print(f"{name}: the defaults (`qdray keys`), everything as the paper defines it")
            continue
        # A preset that holds an earlier one whole is printed as that one and its other keys.
        bases = [
            other
            for other, theirs in PRESETS.items()
            if other != name and theirs and theirs.items() <= keys.items()
        ]
        base = max(bases, key=lambda other: len(PRESETS[other]), default=None)
        print(f"{name}: the {base} preset and" if base else f"{name}: the paper's defaults except")
        for key, (value, why) in keys.items():
            if base is None or key not in PRESETS[base]:
                print(f"  {key + ' = ' + toml_value(value):40s} {why}")
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    # The benchmark's own default budget unless --max-env-steps gives one.
    steps = {} if args.max_env_steps is None else {"max_env_steps": args.max_env_steps}
    if args.what == "learner":
        from qdray.bench.learner import bench_learner

        result = bench_learner(
            steps=args.steps,
            baseline=not args.no_baseline,
            device=args.device,
            keep_freed_memory=not args.malloc_defaults,
            backend=args.learner_backend,
            against=args.against,
            threads=args.threads,
        )
    elif args.what == "ray":
        from qdray.bench.overhead import bench_ray

        result = bench_ray(**steps)
    elif args.what == "rollout":
        from qdray.bench.rollout import bench_rollout

        result = bench_rollout(n_envs=args.actors, horizon=args.horizon, repeats=args.repeats or 2)
    elif args.what == "workers":
        from qdray.bench.cluster import bench_workers

        result = bench_workers(
            n_actors=args.actors, horizon=args.horizon, repeats=args.repeats or 2
        )
    elif args.what == "nodes":
        from qdray.bench.cluster import bench_nodes

        result = bench_nodes(workers=args.workers, **steps)
    else:
        from qdray.bench.cluster import bench_iteration, project_budget

        result = bench_iteration(
            workers=args.workers,
            iterations=args.iterations,
            n_actors=args.actors,
            overrides=args.set,
        )
        gpus = [None] if args.gpu_ms_per_step is None else [None, args.gpu_ms_per_step]
        result["projections"] = [
            project_budget(result, cores, gpu) for cores in args.cores for gpu in gpus
        ]
    print(json.dumps(result, indent=2))
    return 0


ADDRESS_HELP = (
    "Ray cluster to join, host:port, or 'local' for an embedded Ray of this run's own (default: "
    "RAY_ADDRESS, else a head started with `ray start` on this machine, else an embedded Ray)"
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="qdray", description="QD-RL on Ray")
    sub = parser.add_subparsers(dest="command", required=True)

    run = sub.add_parser("run", help="run one experiment from a TOML config")
    run.add_argument("config", help="TOML config, e.g. experiments/point_maze/qd-td3.toml")
    run.add_argument("--seed", type=int, help="root seed (overrides the file's)")
    run.add_argument("--max-env-steps", type=int, help="env-step budget (qdrl.max_env_steps)")
    run.add_argument(
        "--preset",
        help="'paper' or 'qdray' (the config's preset; `qdray presets` lists what each sets)",
    )
    run.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a config key, e.g. --set td3.lr=1e-3 (repeatable; `qdray keys` lists them)",
    )
    run.add_argument("--summary", metavar="FILE", help="also write the summary as JSON")
    run.add_argument("--address", help=ADDRESS_HELP)
    run.add_argument("--workers", type=int, help="policy workers (runtime.workers)")
    run.add_argument(
        "--local", action="store_true", help="run everything in this process, without Ray"
    )
    run.add_argument("--quiet", action="store_true", help="no progress lines")
    run.add_argument(
        "--stop-at-goal",
        action="store_true",
        help="end the run when a policy reaches the goal (an archive episode ends in it; to "
        "measure steps to goal)",
    )
    run.add_argument("--out", metavar="DIR", help="also write archive.csv and coverage.png here")
    run.set_defaults(func=_cmd_run)

    resume = sub.add_parser("resume", help="continue a run from its last checkpoint")
    resume.add_argument("run", help="a checkpoint folder, or the run's MLflow run id")
    resume.add_argument("--max-env-steps", type=int, help="a new env-step budget")
    resume.add_argument("--summary", metavar="FILE", help="also write the summary as JSON")
    resume.add_argument("--address", help=ADDRESS_HELP)
    resume.add_argument("--quiet", action="store_true", help="no progress lines")
    resume.add_argument("--out", metavar="DIR", help="also write archive.csv and coverage.png here")
    resume.set_defaults(func=_cmd_resume)

    sweep = sub.add_parser(
        "sweep", help="run a grid of experiments (variants x seeds, any key) with Ray Tune"
    )
    sweep.add_argument("sweep", help="sweep TOML, e.g. experiments/point_maze/table1.toml")
    sweep.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="override for every member"
    )
    sweep.add_argument("--address", help=ADDRESS_HELP)
    sweep.add_argument("--summary", metavar="FILE", help="also write the sweep's summary as JSON")
    sweep.add_argument("--dry-run", action="store_true", help="list the members and stop")
    sweep.add_argument("--quiet", action="store_true", help="no Tune status lines")
    sweep.set_defaults(func=_cmd_sweep)

    stop = sub.add_parser(
        "ray-stop",
        help="stop the Ray head on --port (and its nodes) started with `ray start`; no other Ray",
    )
    stop.add_argument("--port", type=int, required=True, help="the head's port (ray start --port)")
    stop.set_defaults(func=_cmd_ray_stop)

    keys = sub.add_parser("keys", help="list every config key with its default and help")
    keys.set_defaults(func=_cmd_keys)
    presets = sub.add_parser("presets", help="list the presets and the keys each one sets")
    presets.set_defaults(func=_cmd_presets)

    bench = sub.add_parser(
        "bench",
        help="benchmarks: learner (compiled, eager, an earlier commit's and SB3's TD3), ray "
        "(overhead), rollout (ANT-MAZE against raw MuJoCo), workers (rollout "
        "scaling), iteration (ANT-MAZE cost split and budget projection), nodes (a run on two "
        "Ray nodes against one)",
    )
    bench.add_argument(
        "what",
        choices=["learner", "ray", "rollout", "workers", "iteration", "nodes"],
    )
    bench.add_argument("--steps", type=int, default=200, help="gradient steps measured")
    bench.add_argument("--no-baseline", action="store_true", help="skip Stable-Baselines3")
    bench.add_argument(
        "--malloc-defaults",
        action="store_true",
        help="`bench learner`: glibc's own malloc settings, not the learner's "
        "(runtime.keep_freed_memory; both learners are timed under the same settings)",
    )
    bench.add_argument(
        "--device", default="cpu", help="device of qdray's learner in `bench learner` (cuda)"
    )
    bench.add_argument(
        "--learner-backend",
        default="auto",
        help="`bench learner`: how qdray's step runs (runtime.learner_backend: auto, eager, "
        "compile, cuda_graph); the eager step is timed beside it",
    )
    bench.add_argument(
        "--against",
        default=None,
        metavar="COMMIT",
        help="`bench learner`: also time the learner of qdray/td3.py at this git commit, "
        "in the same rounds (e.g. the learner before the compiled step)",
    )
    bench.add_argument(
        "--threads", type=int, default=1, help="`bench learner`: torch threads (default 1)"
    )
    bench.add_argument(
        "--max-env-steps",
        type=int,
        default=None,
        help="run length of `bench ray` (default 40,000) and `bench nodes` (36,000)",
    )
    bench.add_argument("--actors", type=int, default=20, help="ANT-MAZE generation size")
    bench.add_argument("--horizon", type=int, default=3000, help="ANT-MAZE episode length")
    bench.add_argument(
        "--repeats",
        type=int,
        default=None,
        help="timed repeats: of rollout and workers (best reported, default 2)",
    )
    bench.add_argument(
        "--workers", type=int, default=2, help="policy workers of `iteration` and `nodes`"
    )
    bench.add_argument("--iterations", type=int, default=2, help="iterations of `iteration`")
    bench.add_argument(
        "--cores",
        type=int,
        nargs="+",
        default=[16],
        help="machine sizes to project the paper's 6e8 env steps onto",
    )
    bench.add_argument(
        "--gpu-ms-per-step",
        type=float,
        default=None,
        help="a GPU's time per population gradient step, for the projection with a GPU",
    )
    bench.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="`iteration`: override a config key, e.g. --set td3.batch_mode=shared",
    )
    bench.set_defaults(func=_cmd_bench)
    return parser


class Terminated(KeyboardInterrupt):
    """SIGTERM (``kill``, a batch scheduler's stop), raised where the driver is, so
    that a run ends as Ctrl-C ends it: its MLflow run marked KILLED, its last checkpoint named.
    Python's own SIGTERM exits at once, which leaves the MLflow run RUNNING for ever."""


def _raise_terminated(signum: int, frame: Any) -> None:
    raise Terminated


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    in_main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _raise_terminated) if in_main_thread else None
    try:
        return _run(args)
    finally:
        if previous is not None:  # None: not ours to restore (a thread, or a handler set in C)
            signal.signal(signal.SIGTERM, previous)


def _run(args: argparse.Namespace) -> int:
    """The command, its failures turned into one line and an exit status."""
    try:
        return args.func(args)
    except (ConfigError, TrackingError) as err:
        print(f"qdray: error: {err}", file=sys.stderr)
        return 2
    except Terminated:
        print("qdray: terminated (SIGTERM)", file=sys.stderr)
        return 128 + signal.SIGTERM
    except KeyboardInterrupt:
        print("qdray: interrupted", file=sys.stderr)
        return 130
    except PartDied as err:
        print(f"qdray: error: {err}", file=sys.stderr)
        return 1
    except Exception as err:
        if type(err).__module__.startswith("ray."):
            first = str(err).strip().splitlines()[0] if str(err).strip() else ""
            print(
                f"qdray: error: a Ray actor of the run failed ({type(err).__name__}): {first}",
                file=sys.stderr,
            )
            return 1
        raise


if __name__ == "__main__":
    sys.exit(main())
