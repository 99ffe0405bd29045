"""The metric history of a run from before qdray wrote it beside its summary, from MLflow.

A run writes ``<summary>.curves.csv`` beside its summary file itself (:class:`qdray.summary.Curves`:
an iteration a row, every metric it logs). A run made before that has its history only in the
MLflow store it logged to, which is not committed; this script writes the same file from there,
so that the history is kept with the summary:

    .venv/bin/python analysis/export_curves.py results/ant_maze/qdray-ant-walk/qd-td3-seed0.json
    .venv/bin/python analysis/export_curves.py results/ant_maze/qdray-ant-walk   # its summaries

A summary that has its curves file already is left alone (``--force`` rewrites it). The store is
``MLFLOW_TRACKING_URI``, else ``./mlflow.db``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from qdray.analysis.runs import run_curves  # noqa: E402
from qdray.summary import curves_path, read_summary  # noqa: E402


def export(summary_path: Path, tracking_uri: str, force: bool = False) -> Path | None:
    """Writes the curves file of the run ``summary_path`` summarises; None where it was there."""
    target = curves_path(summary_path)
    if target.exists() and not force:
        return None
    summary = read_summary(summary_path)
    curves = run_curves(tracking_uri, summary["mlflow_run_id"])
    if not curves.rows:
        raise SystemExit(
            f"{summary_path}: its MLflow run {summary['mlflow_run_id']} has no history in "
            f"{tracking_uri}"
        )
    last = int(curves.rows[-1]["env_steps"])
    if last != summary["env_steps"]:
        raise SystemExit(
            f"{summary_path}: its MLflow run ends at {last:,} env steps, the summary at "
            f"{summary['env_steps']:,}: not the run summarised"
        )
    return curves.write(target)


def main(argv: list[str] | None = None) -> int:
    from qdray.tracking import tracking_uri

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("paths", nargs="+", type=Path, help="summary files or folders of them")
    parser.add_argument("--force", action="store_true", help="rewrite a curves file that is there")
    args = parser.parse_args(argv)
    uri = tracking_uri()
    for path in args.paths:
        summaries = sorted(path.glob("*.json")) if path.is_dir() else [path]
        for summary in summaries:
            if summary.name.endswith(".probe.json"):
                continue
            written = export(summary, uri, args.force)
            print(f"{summary}: {'wrote ' + str(written) if written else 'has its curves file'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
