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

from qdray.config import (
    ES_VARIANTS,
    PRESETS,
    ConfigError,
    ExperimentConfig,
    describe_keys,
    flatten,
    load_config,
    preset_values,
    to_dict,
    toml_value,
    with_resume_overrides,
)
from qdray.envs import ANT_MAZE_ID, ENVS, POINT_MAZE_ID
from qdray.experiment import RunOptions, format_duration, load_resume, run_experiment
from qdray.paper import LABELS, PAPER_TABLE1, PAPER_TABLE2
from qdray.report import PartDied, score_mark_key
from qdray.tracking import TrackingError, runs_table_url, tracking_uri

#: What each preset is, in the line a run starts with.
PRESET_WORDS = {
    "paper": "the paper's algorithm, everything as it defines it",
    "qdray": "qdray's choices where the paper is silent",
    "qdray-fast": "qdray's choices with half the gradient steps",
    "qdray-ant": "the paper's ANT-MAZE algorithm sized for one machine",
    "qdray-ant-walk": "qdray-ant with a shaped quality reward and pink exploration noise",
    "qdray-ant-walk-novelty": "qdray-ant-walk with the diversity critic's novelty shaped too",
    "paper-walk": "the paper's algorithm with qdray-ant-walk-novelty's two shapings and pink noise",
    "qdray-ant-es": "the ME-ES code's ES family at qdray-ant's budget of 4e6 env steps",
}
#: What a preset's first line offers instead (the paper's algorithm unless listed).
PRESET_OTHER = {
    "paper": "--preset qdray-fast (make run's default) for qdray's own choices",
    "qdray-ant": "experiments/ant_maze/qd-td3.toml and q-td3.toml run the paper's sizes",
    "qdray-ant-walk": "--preset qdray-ant for the paper's algorithm at these sizes",
    "qdray-ant-walk-novelty": "--preset qdray-ant for the paper's algorithm at these sizes",
    "paper-walk": "--preset paper for the paper's algorithm as it defines it",
    "qdray-ant-es": "experiments/ant_maze/<variant>.toml run the ME-ES code's sizes",
}
#: What a preset's keys are set over, for `qdray presets` (the paper's defaults unless listed):
#: qdray-ant's over the paper's ANT-MAZE files, which set Table 3's sizes themselves.
PRESET_OVER = {
    "qdray-ant": "experiments/ant_maze/qdray-ant-*.toml, the paper's ANT-MAZE",
    "qdray-ant-walk": "experiments/ant_maze/qdray-ant-*.toml with --preset qdray-ant-walk",
    "qdray-ant-walk-novelty": (
        "experiments/ant_maze/qdray-ant-*.toml with --preset qdray-ant-walk-novelty"
    ),
    "paper-walk": "the paper's defaults (with experiments/ant_maze/qd-td3.toml: Table 3's sizes)",
    "qdray-ant-es": "experiments/ant_maze/qdray-ant-<ES variant>.toml, the ME-ES code's ANT-MAZE",
}


def preset_line(cfg: ExperimentConfig) -> str:
    """The run's first line: its preset, what that is, the keys of it that the file or --set
    changed, and how to run the other kind."""
    name = cfg.preset
    values = flatten(to_dict(cfg))
    changed = [key for key, value in preset_values(name).items() if values[key] != value]
    mine = f"; the config sets its own {', '.join(changed)}" if changed else ""
    other = PRESET_OTHER.get(
        name, "--preset paper (make run PRESET=paper) for the paper's algorithm"
    )
    return f"qdray: preset {name} ({PRESET_WORDS.get(name, 'see `qdray presets`')}{mine}); {other}"


def closing_lines(summary: dict[str, Any], cfg: ExperimentConfig) -> list[str]:
    """The lines a run ends with: whether and when a policy reached the goal (ANT-MAZE, whose
    episodes never end at the goal: Table 2's score threshold), the best return or score against
    the paper's, where the coverage map is, the MLflow run's page and its experiment's runs
    table (the page the MLflow 3 UI, in its GenAI view, does not open an experiment on)."""
    lines = []
    env = ENVS[cfg.env.id]
    label = LABELS.get(cfg.qdrl.variant, cfg.qdrl.variant)
    if cfg.env.id == POINT_MAZE_ID:
        reached = summary["goal_reached_at"]
        explored = summary.get("exploration_goal_reached_at")
        if reached is not None:
            at = summary.get("goal_reached_at_in_perturbation_steps")
            counts = f", {at:,} of them the perturbations'" if at is not None else ""
            lines.append(
                f"qdray: a policy reached the goal at {reached:,} env steps{counts} "
                "(an archive episode ended in it)"
            )
        else:
            noise = (
                f"; an exploration episode, its noise included, did at {explored:,}"
                if explored is not None
                else ""
            )
            lines.append(
                f"qdray: no policy reached the goal in {summary['env_steps']:,} env steps{noise}"
            )
        if cfg.qdrl.variant in PAPER_TABLE1:
            mean, std = PAPER_TABLE1[cfg.qdrl.variant][3:]
            lines.append(
                f"qdray: best return {summary['best_return']:.2f}; the paper's {label} on "
                f"POINT-MAZE: {mean:.0f} ± {std:.0f} (Table 1)"
            )
    elif summary.get("best_score") is not None:
        marks = env.score_marks or (
            (env.score_threshold,) if env.score_threshold is not None else ()
        )
        if marks:
            # A summary from before the marks carries the threshold's step only.
            old = {}
            if env.score_threshold is not None:
                old[score_mark_key(env.score_threshold)] = summary.get("steps_to_threshold")
            reached = []
            for mark in marks:
                key = score_mark_key(mark)
                at = summary[key] if key in summary else old.get(key)
                reached.append(
                    f"{mark:g} at {at:,} env steps" if at is not None else f"{mark:g} never"
                )
            lines.append(f"qdray: the best score first reached {', '.join(reached)}")
        row = next((r for r in PAPER_TABLE2 if r[1] == cfg.qdrl.variant), None)
        paper = (
            f"; the paper's {label} on ANT-MAZE: {row[2]:g} ± {row[3]:g} (Table 2)"
            if row is not None and cfg.env.id == ANT_MAZE_ID
            else ""
        )
        lines.append(f"qdray: best score {summary['best_score']:.2f}{paper}")
    where = summary.get("coverage_map")
    lines.append(
        f"qdray: coverage map: {where}"
        if where
        else "qdray: no coverage map (tracking off, no --out)"
    )
    url = summary.get("mlflow_run_url")
    if url:
        uri = tracking_uri()
        serves = ""
        if uri == f"sqlite:///{Path.cwd() / 'mlflow.db'}":
            serves = " (`make mlflow-ui` serves it)"
        elif uri.startswith("sqlite:///"):
            serves = f" (`mlflow ui --backend-store-uri {uri}` serves it)"
        lines.append(f"qdray: MLflow run: {url}{serves}")
        lines.append(f"qdray: MLflow runs table: {runs_table_url(url)}")
    elif summary.get("mlflow_run_id"):
        lines.append(f"qdray: MLflow run {summary['mlflow_run_id']} in {tracking_uri()}")
    return lines


def _print_summary(
    summary: dict[str, Any], cfg: ExperimentConfig | None = None, quiet: bool = True
) -> None:
    reached = summary["goal_reached_at"]
    goal = "no policy at the goal" if reached is None else f"a policy at the goal at {reached:,}"
    score = summary.get("best_score")
    # An ES run's env steps: its perturbations' and its evaluations' apart (qdray.es).
    split = ""
    if summary.get("perturbation_env_steps") is not None:
        split = (
            f"({summary['perturbation_env_steps']:,} perturbations + "
            f"{summary['evaluation_env_steps']:,} eval) "
        )
    print(
        f"done: {summary['env_steps']:,} env steps {split}"
        f"| best episode return {summary['best_return']:.2f} "
        f"| {goal} "
        f"{'' if score is None else f'| best score {score:.2f} '}"
        f"| wall {format_duration(summary['wall_s'])} ({summary['wall_s']:.1f} s) "
        f"| MLflow run {summary['mlflow_run_id'] or '(tracking off)'}"
    )
    if cfg is not None and not quiet:
        for line in closing_lines(summary, cfg):
            print(line)


def _cmd_run(args: argparse.Namespace) -> int:
    cfg = load_config(
        args.config,
        args.set,
        seed=args.seed,
        preset=args.preset,
        qdrl__max_env_steps=args.max_env_steps,
        runtime__workers=args.workers,
        runtime__backend="local" if args.local else None,
        qdrl__stop_at_goal=True if args.stop_at_goal else None,
    )
    options = RunOptions(
        summary_path=Path(args.summary) if args.summary else None,
        quiet=args.quiet,
        output_dir=Path(args.out) if args.out else None,
        address=args.address,
    )
    if not args.quiet:
        print(preset_line(cfg), flush=True)
    summary = run_experiment(cfg, options)
    _print_summary(summary, cfg, args.quiet)
    return 0


def _cmd_resume(args: argparse.Namespace) -> int:
    cfg, resume = load_resume(args.run)
    cfg, changed = with_resume_overrides(cfg, args.set)
    if args.max_env_steps is not None:
        cfg.qdrl.max_env_steps = args.max_env_steps
    for line in changed:  # the checkpoints written from now on carry the new values
        print(f"qdray: resumed with {line}", flush=True)
    options = RunOptions(
        summary_path=Path(args.summary) if args.summary else None,
        quiet=args.quiet,
        output_dir=Path(args.out) if args.out else None,
        address=args.address,
    )
    if not args.quiet:
        print(preset_line(cfg), flush=True)
    summary = run_experiment(cfg, options, resume)
    _print_summary(summary, cfg, args.quiet)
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


def _cmd_policies(args: argparse.Namespace) -> int:
    from qdray.policies import format_report, report

    try:
        rep = report(args.checkpoint, steps=args.steps)
    except ValueError as err:
        print(err, file=sys.stderr)
        return 2
    print("\n".join(format_report(rep)))
    if args.json:
        Path(args.json).write_text(json.dumps(rep, indent=2) + "\n")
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
        if base:
            print(f"{name}: the {base} preset and")
        else:
            over = PRESET_OVER.get(name, "the paper's defaults")
            print(f"{name}: {over} except")
        for key, (value, why) in keys.items():
            if base is None or key not in PRESETS[base]:
                print(f"  {key + ' = ' + toml_value(value):40s} {why}")
    print(
        "the ES family (Table 2's other rows; qdrl.variant, settings es.*, each on the ES and "
        "ME-ES codes' defaults), its configs on POINT-MAZE, on ANT-MAZE, and on ANT-MAZE at "
        "qdray-ant's budget (preset qdray-ant-es):"
    )
    for variant in ES_VARIANTS:
        names = (f"point_maze/{variant}", f"ant_maze/{variant}", f"ant_maze/qdray-ant-{variant}")
        files = ", ".join(f"experiments/{name}.toml" for name in names)
        print(f"  {variant:40s} {files}")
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
    elif args.what == "threads":
        from qdray.bench.learner import bench_threads

        result = bench_threads()
    elif args.what == "ray":
        from qdray.bench.overhead import bench_ray

        result = bench_ray(**steps)
    elif args.what == "es":
        from qdray.bench.es import bench_es

        result = bench_es(repeats=args.repeats or 3, ray_pairs=args.pairs)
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
    elif args.what == "projection":
        from qdray.bench.cluster import PROJECTION_TOLERANCE, bench_projection

        result = bench_projection(
            workers=args.workers,
            iterations=args.iterations,
            n_actors=args.actors,
            overrides=args.set,
            ray_overhead_s=args.ray_overhead_s,
            tolerance=PROJECTION_TOLERANCE if args.tolerance is None else args.tolerance,
        )
        print(json.dumps(result, indent=2))
        p, m = result["projected"], result["measured"]
        print(
            f"bench projection: {result['workers']} workers, an iteration projected "
            f"{p['iteration_s']:.2f} s (rollouts {p['rollout_s']:.2f} s), measured on Ray "
            f"{m['iteration_s']:.2f} s (rollouts {m['rollout_s']:.2f} s): ratio "
            f"{result['ratio']} (rollouts {result['phase_ratios']['rollout_s']}), "
            + ("within" if result["within_tolerance"] else "NOT within")
            + f" {result['tolerance']:.0%}",
            file=sys.stderr,
        )
        return 0 if result["within_tolerance"] else 1
    else:
        from qdray.bench.cluster import (
            bench_iteration,
            largest_slice,
            project_budget,
            projection_workers,
        )

        # The busiest worker's slice for each machine size, timed on one core for the
        # projections (the rollout phase lasts as long as that worker's episodes).
        slices = [
            largest_slice(args.actors, projection_workers(args.actors, c)) for c in args.cores
        ]
        result = bench_iteration(
            workers=args.workers,
            iterations=args.iterations,
            n_actors=args.actors,
            overrides=args.set,
            slices=slices,
        )
        gpus = [None] if args.gpu_ms_per_step is None else [None, args.gpu_ms_per_step]
        result["projections"] = [
            project_budget(result, cores, gpu, ray_overhead_s=args.ray_overhead_s)
            for cores in args.cores
            for gpu in gpus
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
        "measure steps to goal): qdrl.stop_at_goal, which a resume keeps",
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
    resume.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="runtime.* only, where and how fast it runs (runtime.torch_threads=1, "
        "runtime.workers=15); any other key is refused",
    )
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

    policies = sub.add_parser(
        "policies",
        help="play a checkpoint's policies (its generation, the archive's best, untrained and "
        "random baselines) for one episode each: how far each moved, how its actions sit in "
        "[-1, 1], and how far its replay buffer's experience spreads",
    )
    policies.add_argument("checkpoint", help="a checkpoint file or folder")
    policies.add_argument("--steps", type=int, help="steps an episode (default the env's)")
    policies.add_argument("--json", metavar="FILE", help="also write the report as JSON")
    policies.set_defaults(func=_cmd_policies)

    keys = sub.add_parser("keys", help="list every config key with its default and help")
    keys.set_defaults(func=_cmd_keys)
    presets = sub.add_parser("presets", help="list the presets and the keys each one sets")
    presets.set_defaults(func=_cmd_presets)

    bench = sub.add_parser(
        "bench",
        help="benchmarks: learner (compiled, eager, an earlier commit's and SB3's TD3), threads "
        "(the learner's step on one torch thread against two), ray (overhead), rollout "
        "(ANT-MAZE against raw MuJoCo), workers (rollout scaling), iteration (ANT-MAZE cost "
        "split and budget projection), projection (that projection on this machine against "
        "a measured Ray iteration), nodes (a run on two "
        "Ray nodes against one), es (the ES family's rollouts on both mazes, Ray's overhead)",
    )
    bench.add_argument(
        "what",
        choices=[
            "learner",
            "threads",
            "ray",
            "rollout",
            "workers",
            "iteration",
            "projection",
            "nodes",
            "es",
        ],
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
    bench.add_argument(
        "--pairs",
        type=int,
        default=None,
        help="`bench es`: mirrored pairs an iteration in the Ray comparison (default the "
        "POINT-MAZE config's 500)",
    )
    bench.add_argument("--horizon", type=int, default=3000, help="ANT-MAZE episode length")
    bench.add_argument(
        "--repeats",
        type=int,
        default=None,
        help="timed repeats: of rollout and workers (best reported, default 2)",
    )
    bench.add_argument(
        "--workers",
        type=int,
        default=2,
        help="policy workers of `iteration`, `projection` (its Ray iteration) and `nodes`",
    )
    bench.add_argument(
        "--iterations",
        type=int,
        default=2,
        help="iterations of `iteration` and `projection` measured after the initial one",
    )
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
        "--ray-overhead-s",
        type=float,
        default=None,
        help="`iteration`, `projection`: Ray's cost of an iteration, for a projection from "
        "iterations run in process (default qdray.bench.cluster.RAY_OVERHEAD_S, measured)",
    )
    bench.add_argument(
        "--tolerance",
        type=float,
        default=None,
        help="`projection`: how far the projected iteration and rollout phase may be from the "
        "measured ones (default 0.25); the exit status is 1 beyond it",
    )
    bench.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="`iteration`, `projection`: override a config key, e.g. --set td3.batch_mode=shared",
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
