"""Running one experiment: the MLflow run, progress lines, checkpoints, the run's outputs
(archive table, coverage maps, the episode picture) and its summary, around the algorithm of
:func:`qdray.loop.train`; and resuming a run from its checkpoint.

The command line (:mod:`qdray.cli`), sweeps (:mod:`qdray.sweep`), notebooks and Python users all
run experiments through :func:`run_experiment`::

    from qdray.config import load_config
    from qdray.experiment import RunOptions, run_experiment

    cfg = load_config("experiments/point_maze/qd-td3.toml", ["runtime.backend=local"], seed=3)
    summary = run_experiment(cfg, RunOptions(quiet=True))
"""

from __future__ import annotations

import contextlib
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from qdray.config import ConfigError, ExperimentConfig
from qdray.summary import Curves, curves_path, earlier_curves, write_summary
from qdray.tracking import CHECKPOINT_TAG


def format_duration(seconds: float) -> str:
    seconds = int(max(seconds, 0))
    h, rem = divmod(seconds, 3600)
    m, s = divmod(rem, 60)
    return f"{h}h{m:02d}m" if h else f"{m}m{s:02d}s" if m else f"{s}s"


class Progress:
    """One line per iteration, at most one a second (always the first and the last).

    The speed and the time left count the steps played since the line-writer was made, from
    ``start_steps`` (a resumed run's steps before the resume were played by another process).
    The steps, their share of ``total_steps`` and the time left are those the budget counts
    (:attr:`qdray.report.IterationReport.counted_steps`); an ES run's line also gives its
    perturbations' and its evaluations' steps apart, with their sum. The speed is of every env
    step played (from ``start_env_steps``, by default ``start_steps``), the time left at the
    budget's count's own pace.
    """

    def __init__(
        self,
        total_steps: int,
        stream=None,
        every_s: float = 1.0,
        start_steps: int = 0,
        clock=time.perf_counter,
        start_env_steps: int | None = None,
    ):
        self.total = total_steps
        self.stream = stream
        self.every_s = every_s
        self.start_steps = start_steps
        self.start_env_steps = start_steps if start_env_steps is None else start_env_steps
        self.clock = clock
        self.t0 = clock()
        self.last = -float("inf")

    def __call__(self, report, force: bool = False) -> None:
        now = self.clock()
        counted = report.counted_steps
        if not force and now - self.last < self.every_s and counted < self.total:
            return
        self.last = now
        elapsed = now - self.t0
        pace = (counted - self.start_steps) / elapsed if elapsed > 0 else 0.0
        speed = (report.env_steps - self.start_env_steps) / elapsed if elapsed > 0 else 0.0
        left = (self.total - counted) / pace if pace > 0 else float("nan")
        m = report.metrics
        # An ES run's two counts: the budget's share above is of one of them (or their sum).
        split = ""
        if "es/perturbation_env_steps" in m:
            perturbations = int(m["es/perturbation_env_steps"])
            evaluations = int(m["es/evaluation_env_steps"])
            split = f" ({perturbations:,} perturbations + {evaluations:,} eval)"
            if report.budget_steps is not None and report.budget_steps != report.env_steps:
                split = f" perturbations (+{evaluations:,} eval = {report.env_steps:,})"
        # The paper's score (minus the final distance to the goal) where the env has a goal.
        score = f"| score {m['score/best_so_far']:7.2f} " if "score/best_so_far" in m else ""
        print(
            f"it {report.iteration:5d} | steps {counted:>9,}/{self.total:,}{split} "
            f"({100 * counted / self.total:5.1f}%) | best {m['return/best_so_far']:8.2f} "
            f"{score}| archive {int(m['archive/size']):5d} | {speed:7.0f} steps/s | "
            f"left {format_duration(left) if left == left else '?'}",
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
        tracker.log_artifact(path, str(Path(name).parent))


def log_episode(tracker, algo, table: dict) -> None:
    """Logs ``episode.gif``: the episode of the archive member whose final outcome is nearest the
    goal, rendered offscreen; a machine without offscreen OpenGL gets one line and no picture."""
    import tempfile

    from qdray.render import RenderError, render_in_subprocess

    outcomes = table_outcomes(table)
    best = int(np.argmax(algo.scores(outcomes)))
    params = algo.member_params(best)
    # The ES family's default policy is the ME-ES code's network, tanh in its hidden layers.
    me_es = algo.cfg.is_es and algo.cfg.es.policy == "me-es"
    with tempfile.TemporaryDirectory() as tmp:
        try:
            gif = render_in_subprocess(
                params,
                algo.cfg.td3.actor_hidden,
                Path(tmp) / "episode.gif",
                hidden_activation="tanh" if me_es else "relu",
                seed=algo.cfg.seed,
                frames=30,
                max_episode_steps=algo.cfg.env.max_episode_steps or None,
                title=f"{algo.cfg.qdrl.variant} member {int(table['id'][best])}",
            )
        except RenderError as err:
            print(f"qdray: no episode picture: {err}", file=sys.stderr)
            return
        tracker.log_artifact(gif)


@dataclass
class RunOptions:
    """How a run is watched and recorded (the algorithm's settings are in the config)."""

    summary_path: Path | None = None  # also write the summary as JSON here (qdray.summary)
    quiet: bool = False  # no progress lines
    output_dir: Path | None = None  # also write archive.csv and coverage.png here
    address: str | None = None  # Ray cluster to join (else RAY_ADDRESS, else embedded)
    tags: dict[str, str] | None = None  # more MLflow tags of the run (a sweep's)
    on_report: Any = None  # also called with every iteration's report
    tracking_uri: str | None = None  # the MLflow store (default: qdray.tracking.tracking_uri())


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

    torch.set_num_threads(cfg.runtime.learner_threads())
    tracker = (
        Tracker(cfg, tags=options.tags, uri=options.tracking_uri) if cfg.tracking.enabled else None
    )
    if tracker and resume and resume.get("mlflow_run_id"):
        run_id = tracker.resume(resume["mlflow_run_id"])
    else:
        run_id = tracker.start() if tracker else None
    run_name = run_id or f"{cfg.qdrl.variant}-seed{cfg.seed}-{time.strftime('%Y%m%d-%H%M%S')}"
    checkpoint_dir = (
        Path(resume["checkpoint_dir"]) if resume else Path(cfg.checkpoint.dir).resolve() / run_name
    )
    if tracker and not resume:
        tracker.set_tag(CHECKPOINT_TAG, str(checkpoint_dir))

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
    if cfg.is_es:
        from qdray.es.distributed import ESRayParts

        parts = ESRayParts(cfg)
    else:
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
    from qdray.report import PartDied, coverage

    run_id = tracker.run_id if tracker else None
    t0 = time.perf_counter()
    wall_before = resume["wall_s"] if resume else 0.0
    if cfg.is_es:
        from qdray.es.algorithms import ESRun, train_es

        algo, train = ESRun(cfg, parts), train_es
    else:
        algo = QDRL(cfg, parts)
    # The run's metric history for the curves file beside its summary: kept here, where every
    # iteration's report passes, rather than read back from MLflow, so that a run with tracking
    # off has it too; a checkpoint carries it on to the resumed run.
    curves = Curves()
    if resume:
        algo.load_state_dict(resume["state"])
        if "curves" in resume:
            curves.load_state_dict(resume["curves"])
        elif options.summary_path is not None:
            # A checkpoint of a qdray from before curves files: the history up to it is the
            # curves file the run left beside its summary, where there is one.
            path = curves_path(options.summary_path)
            earlier = earlier_curves(path, algo.env_steps, algo.iteration)
            print(
                "qdray: this checkpoint holds no metric history (a qdray from before curves "
                + (
                    f"files wrote it): {path} keeps its rows up to the checkpoint's "
                    f"{algo.env_steps:,} env steps"
                    if earlier is not None
                    else f"files wrote it): {path} starts at iteration {algo.iteration + 1}; "
                    "the earlier ones are in its MLflow run alone, if any"
                ),
                file=sys.stderr,
            )
            if earlier is not None:
                curves = earlier
    # Speed and time left from this process's own steps: a resumed run's earlier steps are not.
    progress = None
    if not options.quiet:
        progress = Progress(
            cfg.qdrl.max_env_steps,
            # An ES run's budget may count its perturbations' steps alone (es.budget_count).
            start_steps=algo.budget_steps() if cfg.is_es else algo.env_steps,
            start_env_steps=algo.env_steps,
        )

    def checkpoint() -> Path:
        return save_checkpoint(
            checkpoint_dir,
            {
                "config": to_toml(cfg),
                "mlflow_run_id": run_id,
                "wall_s": wall_before + time.perf_counter() - t0,
                "state": algo.state_dict(),
                "curves": curves.state_dict(),
            },
        )

    def on_iteration(report) -> bool:
        if parts is not None:
            for worker in parts.restarts():
                print(
                    f"qdray: policy worker {worker} died and was restarted "
                    f"({parts.worker_restarts} of runtime.max_worker_restarts = "
                    f"{cfg.runtime.max_worker_restarts} restarts used); its episodes were "
                    "played again from the random state of the start of the phase"
                    if not cfg.is_es
                    else f"({parts.worker_restarts} of runtime.max_worker_restarts = "
                    f"{cfg.runtime.max_worker_restarts} restarts used); its chunks were "
                    "played again with the same arguments",
                    file=sys.stderr,
                    flush=True,
                )
            report.metrics["runtime/worker_restarts"] = float(parts.worker_restarts)
        curves.add(report.iteration, report.env_steps, report.metrics)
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
        return cfg.qdrl.stop_at_goal and algo.goal_reached_at is not None

    try:
        train(algo, cfg.qdrl.max_env_steps, on_iteration)
    except BaseException as err:
        if tracker:
            tracker.finish(
                None, status="KILLED" if isinstance(err, KeyboardInterrupt) else "FAILED"
            )
        saved = (checkpoint_dir / "checkpoint.pt").exists()
        if isinstance(err, PartDied):  # one line: what died, and how to go on
            resume = f"; resume from its last checkpoint: qdray resume {checkpoint_dir}"
            raise PartDied(f"{err}{resume if saved else ''}") from err
        if saved:
            print(
                f"qdray: the run stopped; its last checkpoint is in {checkpoint_dir}: "
                f"qdray resume {checkpoint_dir}",
                file=sys.stderr,
            )
        raise
    final = checkpoint()
    table = algo.archive_table()
    # This machine's absolute paths in the summary returned and logged to MLflow; the summary
    # file names them from its own folder and leaves the run's page out (qdray.summary).
    coverage_map = None
    if options.output_dir is not None:
        coverage_map = os.path.abspath(options.output_dir / "coverage.png")
    elif tracker:
        coverage_map = tracker.artifact_location("coverage.png")
    summary = {
        "env_steps": algo.env_steps,
        # ES: the perturbations' and the evaluations' apart, and events at the first's count.
        **(algo.step_summary() if cfg.is_es else {}),
        "best_return": algo.best_return,
        # A policy's: the first env step at which an archive episode ended in the goal.
        "goal_reached_at": algo.goal_reached_at,
        # Exploration's: the first at which any episode of the buffer did, noisy ones included.
        "exploration_goal_reached_at": algo.exploration_goal_reached_at,
        # ES: the first env step at which the search distribution's mean itself did.
        **({"mean_goal_reached_at": algo.mean_goal_reached_at} if cfg.is_es else {}),
        # Where the env has a goal (a resumed run that plays no more iterations has no
        # last_scores of its own, but its best score is in its counters).
        "best_score": algo.best_score if algo.env_info.goal is not None else None,
        "steps_to_threshold": algo.threshold_reached_at,
        # ANT-MAZE's score marks (-30, -20, -10): the first env step the best score reached each.
        **algo.score_reached_at,
        # The share of a 10 x 10 grid over the outcome space that the archive's outcomes reach.
        "archive_coverage": coverage(
            np.stack([table["outcome_0"], table["outcome_1"]], axis=1),
            algo.env_info.outcome_bounds,
        ),
        "wall_s": round(wall_before + time.perf_counter() - t0, 3),
        "mlflow_run_id": run_id,
        # The run's page, for the console's last lines (qdray.cli): not in the summary file.
        "mlflow_run_url": tracker.run_url() if tracker else None,
        "coverage_map": coverage_map,
        "iterations": algo.iteration,
        "gradient_steps": algo.gradient_steps,
        "archive_size": len(table["id"]),
        "variant": cfg.qdrl.variant,
        "preset": cfg.preset,
        "seed": cfg.seed,
        # What the analysis labels a run with when it reads summaries instead of MLflow
        # (``qdray.analysis.load_summaries``): its env and the settings that set its row apart.
        "env": cfg.env.id,
        "settings": {
            "max_env_steps": cfg.qdrl.max_env_steps,
            **(
                {
                    "es_pairs": cfg.es.pairs,
                    "es_policy": cfg.es.policy,
                    "es_budget_count": cfg.es.budget_count,
                }
                if cfg.is_es
                else {"gradient_steps_ratio": cfg.qdrl.gradient_steps_ratio}
            ),
            **({"stop_at_goal": True} if cfg.qdrl.stop_at_goal else {}),
        },
        "checkpoint": os.path.abspath(final),
    }
    if options.output_dir is not None or tracker:
        import tempfile

        with tempfile.TemporaryDirectory() as tmp:
            files = write_outputs(algo, table, options.output_dir or Path(tmp))
            if tracker:
                for f in files:
                    tracker.log_artifact(f)
    if tracker and cfg.tracking.log_episode and algo.env_info.episode_picture:
        log_episode(tracker, algo, table)
    if tracker and cfg.tracking.log_checkpoint:
        tracker.log_artifact(final, "checkpoint")
    if tracker:
        tracker.finish(summary)
    if options.summary_path is not None:
        write_summary(summary, options.summary_path, curves)
    return summary


def load_resume(
    run: str, tracking_uri: str | None = None
) -> tuple[ExperimentConfig, dict[str, Any]]:
    """The config and the saved state of a run to resume: ``run`` is its checkpoint folder or
    its MLflow run id (whose tag ``checkpoint_dir`` names the folder) in the store
    ``tracking_uri`` (default: :func:`qdray.tracking.tracking_uri`)."""
    from qdray.checkpoint import find_checkpoint, load_checkpoint
    from qdray.config import load_config_text

    where = Path(run)
    if not where.exists():  # an MLflow run id: its checkpoint folder is a tag of the run
        from mlflow.exceptions import MlflowException

        from qdray.tracking import TrackingError, client_for
        from qdray.tracking import tracking_uri as default_uri

        uri = tracking_uri or default_uri()
        try:
            tags = client_for(uri).get_run(run).data.tags
        except MlflowException as err:
            if err.error_code in ("RESOURCE_DOES_NOT_EXIST", "INVALID_PARAMETER_VALUE"):
                raise ConfigError(
                    f"{run}: neither a checkpoint folder nor an MLflow run id in {uri}"
                ) from None
            raise TrackingError(f"MLflow tracking store {uri}: {err}") from None
        where = Path(tags.get(CHECKPOINT_TAG, ""))
    try:
        path = find_checkpoint(where)
    except FileNotFoundError as err:
        raise ConfigError(str(err)) from None
    saved = load_checkpoint(path)
    return load_config_text(saved["config"]), {**saved, "checkpoint_dir": str(path.parent)}
