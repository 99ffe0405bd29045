"""``qdray run | resume | sweep | keys | bench``: the command line."""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from qdray.config import (
    PRESETS,
    ConfigError,
    ExperimentConfig,
    describe_keys,
    load_config,
    toml_value,
)
from qdray.tracking import TrackingError


def _fmt_duration(seconds: float) -> str:
    seconds = int(max(seconds, 0))
    h, rem = divmod(seconds, 3600)
    m, s = divmod(rem, 60)
    return f"{h}h{m:02d}m" if h else f"{m}m{s:02d}s" if m else f"{s}s"


class Progress:
    """One line per iteration, at most one a second (always the first and the last)."""

    def __init__(self, total_steps: int, stream=None, every_s: float = 1.0):
        self.total = total_steps
        self.stream = stream
        self.every_s = every_s
        self.t0 = time.perf_counter()
        self.last = -float("inf")

    def __call__(self, report, force: bool = False) -> None:
        now = time.perf_counter()
        if not force and now - self.last < self.every_s and report.env_steps < self.total:
            return
        self.last = now
        elapsed = now - self.t0
        speed = report.env_steps / elapsed if elapsed > 0 else 0.0
        left = (self.total - report.env_steps) / speed if speed > 0 else float("nan")
        m = report.metrics
        # The paper's score (minus the final distance to the goal) where the env has a goal.
        score = f"| score {m['score/best_so_far']:7.2f} " if "score/best_so_far" in m else ""
        print(
            f"it {report.iteration:5d} | steps {report.env_steps:>9,}/{self.total:,} "
            f"({100 * report.env_steps / self.total:5.1f}%) | best {m['return/best_so_far']:8.2f} "
            f"{score}| archive {int(m['archive/size']):5d} | {speed:7.0f} steps/s | "
            f"left {_fmt_duration(left) if left == left else '?'}",
            file=self.stream or sys.stderr,
            flush=True,
        )


def table_outcomes(table: dict) -> np.ndarray:
    """``(n, outcome_dim)``: the outcome columns of an archive table (``algo.archive_table()``)."""
    return np.stack([v for k, v in table.items() if k.startswith("outcome_")], axis=1)


def write_outputs(algo, table: dict, directory: Path) -> list[Path]:
    """The final archive as a table (outcome, returns, novelty, iteration added) and its
    coverage map, written into ``directory``.

    Args:
        algo: the run.
        table: ``algo.archive_table()``.
        directory: where to write ``archive.csv`` and ``coverage.png``.
    """
    import pandas as pd

    from qdray.plots import plot_coverage

    directory.mkdir(parents=True, exist_ok=True)
    csv = directory / "archive.csv"
    pd.DataFrame(table).to_csv(csv, index=False)
    outcomes = table_outcomes(table)
    png = plot_coverage(
        algo.env_info,
        outcomes,
        table["iteration"],
        directory / "coverage.png",
        title=f"{algo.cfg.qdrl.variant} seed {algo.cfg.seed}: {len(outcomes)} members, "
        f"{algo.env_steps:,} steps",
    )
    return [csv, png]


def log_coverage(tracker, algo, name: str) -> None:
    """Logs the archive's coverage map now as the artifact ``name`` (a path in the run)."""
    import tempfile

    from qdray.plots import plot_coverage

    table = algo.archive_table()
    outcomes = table_outcomes(table)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / Path(name).name
        plot_coverage(
            algo.env_info,
            outcomes,
            table["iteration"],
            path,
            title=f"{algo.cfg.qdrl.variant} seed {algo.cfg.seed}: iteration {algo.iteration}, "
            f"{algo.env_steps:,} steps",
        )
        tracker.client.log_artifact(tracker.run_id, str(path), str(Path(name).parent))


def log_episode(tracker, algo, table: dict) -> None:
    """Logs ``episode.gif``: the episode of the archive member whose final outcome is nearest the
    goal, rendered offscreen; a machine without offscreen OpenGL gets one line and no picture."""
    import tempfile

    from qdray.render import RenderError, render_in_subprocess

    outcomes = table_outcomes(table)
    best = int(np.argmax(algo.scores(outcomes)))
    p = algo.parts
    params = p.get(p.call(p.archive, "member_params", best))
    with tempfile.TemporaryDirectory() as tmp:
        try:
            gif = render_in_subprocess(
                params,
                algo.cfg.td3.actor_hidden,
                Path(tmp) / "episode.gif",
                seed=algo.cfg.seed,
                frames=30,
                max_episode_steps=algo.cfg.env.max_episode_steps or None,
                title=f"{algo.cfg.qdrl.variant} member {int(table['id'][best])}",
            )
        except RenderError as err:
            print(f"qdray: no episode picture: {err}", file=sys.stderr)
            return
        tracker.client.log_artifact(tracker.run_id, str(gif))


@dataclass
class RunOptions:
    """How a run is watched and recorded (the algorithm's settings are in the config)."""

    summary_path: Path | None = None  # also write the summary as JSON here
    quiet: bool = False  # no progress lines
    output_dir: Path | None = None  # also write archive.csv and coverage.png here
    stop_at_goal: bool = False  # end at the first episode that reaches the goal
    address: str | None = None  # Ray cluster to join (else RAY_ADDRESS, else embedded)
    tags: dict[str, str] | None = None  # more MLflow tags of the run (a sweep's)
    on_report: Any = None  # also called with every iteration's report


def run_experiment(
    cfg: ExperimentConfig,
    options: RunOptions | None = None,
    resume: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Runs one experiment (or, with ``resume``, a checkpoint's run onwards) and returns its
    summary. The MLflow run, progress lines, checkpoints and outputs are handled here; the
    algorithm is :func:`qdray.loop.train`."""
    import torch

    from qdray.tracking import Tracker

    options = options or RunOptions()

    torch.set_num_threads(cfg.runtime.torch_threads)
    tracker = Tracker(cfg, tags=options.tags) if cfg.tracking.enabled else None
    if tracker and resume and resume.get("mlflow_run_id"):
        run_id = tracker.resume(resume["mlflow_run_id"])
    else:
        run_id = tracker.start() if tracker else None
    run_name = run_id or f"{cfg.qdrl.variant}-seed{cfg.seed}-{time.strftime('%Y%m%d-%H%M%S')}"
    checkpoint_dir = (
        Path(resume["checkpoint_dir"]) if resume else Path(cfg.checkpoint.dir).resolve() / run_name
    )
    if tracker and not resume:
        tracker.set_tag("checkpoint_dir", str(checkpoint_dir))

    with _parts_for(cfg, options.address) as parts:
        return _train_and_record(cfg, options, parts, tracker, checkpoint_dir, resume)


@contextlib.contextmanager
def _parts_for(cfg: ExperimentConfig, address: str | None):
    """The run's Ray actors (None for the local backend), released when the run ends; an
    embedded Ray started here is shut down too."""
    if cfg.runtime.backend != "ray":
        yield None
        return
    import ray

    from qdray.distributed import RayParts, init_ray
    from qdray.loop import RunSeeds

    connected = init_ray(address)
    parts = RayParts(cfg, RunSeeds(cfg.seed))
    try:
        yield parts
    finally:
        parts.shutdown()
        if connected:
            ray.shutdown()


def _train_and_record(
    cfg: ExperimentConfig,
    options: RunOptions,
    parts,
    tracker,
    checkpoint_dir: Path,
    resume: dict[str, Any] | None,
) -> dict[str, Any]:
    """Trains, with progress lines, MLflow metrics, checkpoints, outputs and the summary."""
    from qdray.checkpoint import save_checkpoint
    from qdray.config import to_toml
    from qdray.loop import QDRL, train

    run_id = tracker.run_id if tracker else None
    progress = None if options.quiet else Progress(cfg.qdrl.max_env_steps)
    t0 = time.perf_counter()
    wall_before = resume["wall_s"] if resume else 0.0
    algo = QDRL(cfg, parts)
    if resume:
        algo.load_state_dict(resume["state"])

    def checkpoint() -> Path:
        return save_checkpoint(
            checkpoint_dir,
            {
                "config": to_toml(cfg),
                "mlflow_run_id": run_id,
                "wall_s": wall_before + time.perf_counter() - t0,
                "state": algo.state_dict(),
            },
        )

    def on_iteration(report) -> bool:
        if tracker:
            tracker.log_iteration(report.env_steps, report.metrics, report.iteration)
        if progress:
            progress(report)
        if options.on_report:
            options.on_report(report)
        maps = cfg.tracking.coverage_every
        if tracker and maps and report.iteration % maps == 0 and report.iteration > 0:
            log_coverage(tracker, algo, f"coverage/iteration_{report.iteration:06d}.png")
        every = cfg.checkpoint.every
        if every and report.iteration % every == 0 and report.iteration > 0:
            checkpoint()
        return options.stop_at_goal and algo.goal_reached_at is not None

    try:
        train(algo, cfg.qdrl.max_env_steps, on_iteration)
    except BaseException as err:
        if tracker:
            tracker.finish(
                None, status="KILLED" if isinstance(err, KeyboardInterrupt) else "FAILED"
            )
        if (checkpoint_dir / "checkpoint.pt").exists():
            print(
                f"qdray: the run stopped; its last checkpoint is in {checkpoint_dir}: "
                f"qdray resume {checkpoint_dir}",
                file=sys.stderr,
            )
        raise
    final = checkpoint()
    table = algo.archive_table()
    summary = {
        "env_steps": algo.env_steps,
        "best_return": algo.best_return,
        "goal_reached_at": algo.goal_reached_at,
        "best_score": algo.best_score if algo.last_scores is not None else None,
        "steps_to_threshold": algo.threshold_reached_at,
        "wall_s": round(wall_before + time.perf_counter() - t0, 3),
        "mlflow_run_id": run_id,
        "iterations": algo.iteration,
        "gradient_steps": algo.gradient_steps,
        "archive_size": len(table["id"]),
        "variant": cfg.qdrl.variant,
        "seed": cfg.seed,
        "checkpoint": str(final),
    }
    if options.output_dir is not None or tracker:
        import tempfile

        with tempfile.TemporaryDirectory() as tmp:
            files = write_outputs(algo, table, options.output_dir or Path(tmp))
            if tracker:
                for f in files:
                    tracker.client.log_artifact(tracker.run_id, str(f))
    if tracker and cfg.tracking.log_episode and cfg.env.id == "qdray/AntMaze-v0":
        log_episode(tracker, algo, table)
    if tracker and cfg.tracking.log_checkpoint:
        tracker.client.log_artifact(tracker.run_id, str(final), "checkpoint")
    if tracker:
        tracker.finish(summary)
    if options.summary_path is not None:
        options.summary_path.parent.mkdir(parents=True, exist_ok=True)
        options.summary_path.write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def _print_summary(summary: dict[str, Any]) -> None:
    reached = summary["goal_reached_at"]
    score = summary.get("best_score")
    print(
        f"done: {summary['env_steps']:,} env steps "
        f"| best episode return {summary['best_return']:.2f} "
        f"| goal first reached at {f'{reached:,} env steps' if reached is not None else 'never'} "
        f"{'' if score is None else f'| best score {score:.2f} '}"
        f"| wall {_fmt_duration(summary['wall_s'])} ({summary['wall_s']:.1f} s) "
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


def load_resume(run: str) -> tuple[ExperimentConfig, dict[str, Any]]:
    """The config and the saved state of a run to resume: ``run`` is its checkpoint folder or
    its MLflow run id (whose tag ``checkpoint_dir`` names the folder)."""
    from qdray.checkpoint import find_checkpoint, load_checkpoint
    from qdray.config import load_config_text

    where = Path(run)
    if not where.exists():  # an MLflow run id: its checkpoint folder is a tag of the run
        from mlflow.tracking import MlflowClient

        from qdray.tracking import tracking_uri

        try:
            tags = MlflowClient(tracking_uri=tracking_uri()).get_run(run).data.tags
        except Exception:
            raise ConfigError(f"{run}: neither a checkpoint folder nor an MLflow run id") from None
        where = Path(tags.get("checkpoint_dir", ""))
    try:
        path = find_checkpoint(where)
    except FileNotFoundError as err:
        raise ConfigError(str(err)) from None
    saved = load_checkpoint(path)
    return load_config_text(saved["config"]), {**saved, "checkpoint_dir": str(path.parent)}


def _cmd_resume(args: argparse.Namespace) -> int:
    cfg, resume = load_resume(args.run)
    if args.max_env_steps is not None:
        cfg.qdrl.max_env_steps = args.max_env_steps
    options = RunOptions(
        summary_path=Path(args.summary) if args.summary else None,
        quiet=args.quiet,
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
        f"in {_fmt_duration(summary['wall_s'])} "
        f"| MLflow parent run {summary['mlflow_parent_run_id']}"
    )
    if args.summary:
        Path(args.summary).parent.mkdir(parents=True, exist_ok=True)
        Path(args.summary).write_text(json.dumps(summary, indent=2) + "\n")
    return 0 if summary["failed"] == 0 else 1


def _cmd_keys(args: argparse.Namespace) -> int:
    for key, default, text in describe_keys():
        print(f"{key:32s} {default:20s} {text}")
    return 0


def _cmd_presets(args: argparse.Namespace) -> int:
    for name, keys in PRESETS.items():
        if not keys:
            print(f"{name}: the defaults (`qdray keys`), everything as the paper defines it")
            continue
        print(f"{name}: the paper's defaults except")
        for key, (value, why) in keys.items():
            print(f"  {key + ' = ' + toml_value(value):40s} {why}")
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    if args.what == "learner":
        from qdray.bench import bench_learner

        result = bench_learner(steps=args.steps, baseline=not args.no_baseline, device=args.device)
    elif args.what == "ray":
        from qdray.bench import bench_ray

        result = bench_ray(max_env_steps=args.max_env_steps)
    elif args.what == "rollout":
        from qdray.bench_rollout import bench_rollout

        result = bench_rollout(n_envs=args.actors, horizon=args.horizon, repeats=args.repeats)
    elif args.what == "workers":
        from qdray.bench_cluster import bench_workers

        result = bench_workers(n_actors=args.actors, horizon=args.horizon, repeats=args.repeats)
    else:
        from qdray.bench_cluster import bench_iteration, project_budget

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
    run.add_argument(
        "--address", help="Ray cluster to join (default: RAY_ADDRESS, else an embedded local Ray)"
    )
    run.add_argument("--workers", type=int, help="policy workers (runtime.workers)")
    run.add_argument(
        "--local", action="store_true", help="run everything in this process, without Ray"
    )
    run.add_argument("--quiet", action="store_true", help="no progress lines")
    run.add_argument(
        "--stop-at-goal",
        action="store_true",
        help="end the run at the first episode that reaches the goal (to measure steps to goal)",
    )
    run.add_argument("--out", metavar="DIR", help="also write archive.csv and coverage.png here")
    run.set_defaults(func=_cmd_run)

    resume = sub.add_parser("resume", help="continue a run from its last checkpoint")
    resume.add_argument("run", help="a checkpoint folder, or the run's MLflow run id")
    resume.add_argument("--max-env-steps", type=int, help="a new env-step budget")
    resume.add_argument("--summary", metavar="FILE", help="also write the summary as JSON")
    resume.add_argument("--address", help="Ray cluster to join")
    resume.add_argument("--quiet", action="store_true", help="no progress lines")
    resume.set_defaults(func=_cmd_resume)

    sweep = sub.add_parser(
        "sweep", help="run a grid of experiments (variants x seeds, any key) with Ray Tune"
    )
    sweep.add_argument("sweep", help="sweep TOML, e.g. experiments/point_maze/table1.toml")
    sweep.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="override for every member"
    )
    sweep.add_argument("--address", help="Ray cluster to join (default: RAY_ADDRESS, else local)")
    sweep.add_argument("--summary", metavar="FILE", help="also write the sweep's summary as JSON")
    sweep.add_argument("--dry-run", action="store_true", help="list the members and stop")
    sweep.add_argument("--quiet", action="store_true", help="no Tune status lines")
    sweep.set_defaults(func=_cmd_sweep)

    keys = sub.add_parser("keys", help="list every config key with its default and help")
    keys.set_defaults(func=_cmd_keys)
    presets = sub.add_parser("presets", help="list the presets and the keys each one sets")
    presets.set_defaults(func=_cmd_presets)

    bench = sub.add_parser(
        "bench",
        help="benchmarks: learner (against SB3), ray (overhead), rollout (ANT-MAZE against raw "
        "MuJoCo), workers (rollout scaling), iteration (ANT-MAZE cost split and budget projection)",
    )
    bench.add_argument("what", choices=["learner", "ray", "rollout", "workers", "iteration"])
    bench.add_argument("--steps", type=int, default=200, help="gradient steps measured")
    bench.add_argument("--no-baseline", action="store_true", help="skip Stable-Baselines3")
    bench.add_argument(
        "--device", default="cpu", help="device of qdray's learner in `bench learner` (cuda)"
    )
    bench.add_argument(
        "--max-env-steps", type=int, default=40_000, help="run length of `bench ray`"
    )
    bench.add_argument("--actors", type=int, default=20, help="ANT-MAZE generation size")
    bench.add_argument("--horizon", type=int, default=3000, help="ANT-MAZE episode length")
    bench.add_argument("--repeats", type=int, default=2, help="timed repeats (best reported)")
    bench.add_argument("--workers", type=int, default=2, help="policy workers of `iteration`")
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


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except (ConfigError, TrackingError) as err:
        print(f"qdray: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("qdray: interrupted", file=sys.stderr)
        return 130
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
