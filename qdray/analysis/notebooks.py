"""Running the analysis notebooks headless: ``python -m qdray.analysis run-notebooks``."""

from __future__ import annotations

import argparse
import contextlib
import os
import re
import sys
from collections.abc import Sequence
from pathlib import Path

from qdray.analysis.runs import REPO, default_tracking_uri, output_dir

NOTEBOOKS = ("table1_point_maze", "table2_ant_maze", "table2_point_maze", "figures")


@contextlib.contextmanager
def _environ(values: dict[str, str | None]):
    """The environment with ``values`` set (None: unset) while inside, as it was afterwards."""

    def put(settings: dict[str, str | None]) -> None:
        for k, v in settings.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v

    saved = {k: os.environ.get(k) for k in values}
    try:
        put(values)
        yield
    finally:
        put(saved)


def run_notebooks(
    names: Sequence[str] | None = None,
    out: str | Path | None = None,
    experiment: str | None = None,
    sweep: str | None = None,
    tracking_uri: str | None = None,
    summaries: Sequence[str | Path] | None = None,
    notebooks_dir: str | Path | None = None,
    timeout_s: int = 600,
) -> dict[str, str | None]:
    """Executes the analysis notebooks (the jupytext scripts ``analysis/<name>.py``) headless, in
    a fresh kernel each, from the repository root; each executed notebook is saved next to its
    outputs as ``<out>/<name>.ipynb``. The arguments given are passed as the notebooks' environment
    (``QDRAY_EXPERIMENT``, ``QDRAY_SWEEP``, ``QDRAY_SUMMARIES``, ``MLFLOW_TRACKING_URI``,
    ``QDRAY_ANALYSIS_OUT``); the others are left as they are. ``summaries`` (summary files or
    folders, :func:`~qdray.analysis.runs.load_summaries`) read the runs from those instead of a
    store: the tables of summary numbers, no curves. The store is ``tracking_uri``, else the one
    this process reads (:func:`~qdray.analysis.runs.default_tracking_uri`, from the working
    folder), though the kernels run in the repository.

    Returns ``{name: None}`` for a notebook that ran, ``{name: error}`` for one that failed (the
    others still run).
    """
    import jupytext
    import nbformat
    from nbclient import NotebookClient
    from nbclient.exceptions import CellExecutionError

    directory = Path(notebooks_dir or REPO / "analysis")
    overrides: dict[str, str | None] = {}
    if summaries is not None:
        # Absolute: the kernels run in the repository, not in this process's working folder.
        overrides["QDRAY_SUMMARIES"] = ",".join(str(Path(p).resolve()) for p in summaries)
    elif experiment is not None or sweep is not None:
        overrides["QDRAY_SUMMARIES"] = None  # a store asked for: no summaries from the environment
    if experiment is not None:
        overrides["QDRAY_EXPERIMENT"] = experiment
        overrides["QDRAY_SWEEP"] = sweep  # an experiment asked for: no sweep from the environment
    elif sweep is not None:
        overrides["QDRAY_SWEEP"] = sweep
    # The kernels start in the repository: they read the store this process would read.
    overrides["MLFLOW_TRACKING_URI"] = tracking_uri or default_tracking_uri()
    if out is not None:
        overrides["QDRAY_ANALYSIS_OUT"] = str(Path(out).resolve())
    overrides.setdefault("MPLBACKEND", "Agg")
    results: dict[str, str | None] = {}
    with _environ(overrides):
        target = output_dir()
        for name in names or NOTEBOOKS:
            nb = jupytext.read(directory / f"{name}.py")
            client = NotebookClient(
                nb,
                timeout=timeout_s,
                kernel_name="python3",
                resources={"metadata": {"path": str(REPO)}},
            )
            try:
                client.execute()
                results[name] = None
            except CellExecutionError as err:
                results[name] = _short_error(err)
            except Exception as err:  # the kernel could not start, a timeout
                results[name] = f"{type(err).__name__}: {err}"
            nbformat.write(nb, target / f"{name}.ipynb")
    return results


def _short_error(err: Exception) -> str:
    """The last line of a cell's traceback (the exception), without terminal colours."""
    text = re.sub(r"\x1b\[[0-9;]*m", "", str(err))
    lines = [line for line in text.splitlines() if line.strip()]
    return lines[-1] if lines else type(err).__name__


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m qdray.analysis", description="run qdray's analysis notebooks headless"
    )
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run-notebooks", help="execute the analysis notebooks headless")
    run.add_argument("names", nargs="*", help=f"notebooks (default all: {', '.join(NOTEBOOKS)})")
    run.add_argument("--experiment", help="experiment name(s), comma-separated (QDRAY_EXPERIMENT)")
    run.add_argument("--sweep", help="a sweep id (QDRAY_SWEEP)")
    run.add_argument("--tracking-uri", help="MLflow store (MLFLOW_TRACKING_URI)")
    run.add_argument(
        "--summaries",
        nargs="+",
        metavar="PATH",
        help="read the runs from these summary files or folders (qdray run --summary) instead of "
        "MLflow: tables only, no curves (QDRAY_SUMMARIES)",
    )
    run.add_argument("--out", help="output folder (QDRAY_ANALYSIS_OUT; default analysis/output)")
    run.add_argument("--timeout", type=int, default=600, help="seconds per cell")
    args = parser.parse_args(argv)
    results = run_notebooks(
        args.names or None,
        out=args.out,
        experiment=args.experiment,
        sweep=args.sweep,
        tracking_uri=args.tracking_uri,
        summaries=args.summaries,
        timeout_s=args.timeout,
    )
    where = args.out or os.environ.get("QDRAY_ANALYSIS_OUT") or REPO / "analysis" / "output"
    for name, error in results.items():
        print(f"{name}: {'ok' if error is None else 'FAILED: ' + error}", file=sys.stderr)
    print(f"outputs in {where}", file=sys.stderr)
    return 0 if all(e is None for e in results.values()) else 1
