"""A run's summary as a file: what ``qdray run --summary FILE`` (and ``qdray resume``) writes,
and what every reader of such a file reads through (the analysis, its scripts, the tests).

A summary file travels with the results it sits beside (``results/`` is committed, a clone
lies anywhere), so it names the run's files relative to its own folder, not from this machine's
root: ``"checkpoint": "qd-td3-seed0/checkpoints/<run id>/checkpoint.pt"`` for a summary written
beside the run's ``--out`` folder. It holds no link into the MLflow store either, which does not
travel with it: the run's id (``mlflow_run_id``) stays, its page in the MLflow UI
(``mlflow_run_url``, which the command line prints at the end of a run) is left out.

:func:`read_summary` gives the paths back as this machine's absolute paths, whatever the
working directory. The summary :func:`qdray.experiment.run_experiment` returns in process (and
logs to MLflow as ``summary.json``) keeps absolute paths and the run's page: it is no file
that travels.

Beside the summary ``<stem>.json`` lies its run's metric history, ``<stem>.curves.csv``
(:func:`curves_path`), which MLflow holds too but in a store that does not travel: one row an
iteration, the columns ``iteration``, ``env_steps``, ``gradient_steps`` (QD-RL; the ES family
has none) and every other metric the run logged that iteration, by the names MLflow gives them,
sorted (``archive/coverage``, ..., ``score/best``, ..., ``time/update_s``). :class:`Curves`
collects it as the run reports its iterations, with MLflow's tracking on or off, and a checkpoint
keeps it, so a resumed run writes its whole history. It holds numbers and metric names alone.
"""

from __future__ import annotations

import csv
import json
import math
import os
import re
from pathlib import Path
from typing import Any

#: The summary's values that are paths of the run's files (a path, or None).
PATH_KEYS = ("checkpoint", "coverage_map")
#: The summary's values that point into this machine's MLflow store: not written to the file.
STORE_KEYS = ("mlflow_run_url",)
#: A URI's scheme (``mlflow-artifacts:/...``, ``s3://...``): an artifact on a tracking server is
#: no path of this machine. Two letters at least, so that a Windows drive (``C:``) is a path.
_URI = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]+:")


def relative_path(path: str | os.PathLike[str], folder: str | os.PathLike[str]) -> str:
    """``path`` (absolute, or relative to the working directory) as a summary file in ``folder``
    names it: relative to ``folder`` where the two share a folder below the filesystem's root (a
    run's folder beside its summary, ``qd-td3-seed0/coverage.png``; a checkpoint elsewhere in
    the same checkout, ``../../checkpoints/<run id>/checkpoint.pt``), which stays right when the
    tree that holds both moves. Else absolute: a path that shares nothing but the root with the
    summary (``/tmp/...`` for a summary under ``/home/...``), or none at all (another drive),
    is bound to this machine whichever way it is written, and reads plainer absolute (the
    committed results refuse both, tests/results_test.py). A URI stays as it is."""
    text = os.fspath(path)
    if _URI.match(text):
        return text
    target, base = os.path.abspath(text), os.path.abspath(folder)
    try:
        common = os.path.commonpath([target, base])
    except ValueError:  # another drive: no relative path leads there
        return target
    if os.path.dirname(common) == common:  # the root alone
        return target
    return os.path.relpath(target, base)


def resolve_path(path: str, folder: str | os.PathLike[str]) -> str:
    """A summary's ``path`` as this machine's absolute path: a relative one from ``folder``; an
    absolute one (a summary written before they were relative) and a URI as they are."""
    if _URI.match(path) or os.path.isabs(path):
        return path
    return os.path.abspath(os.path.join(folder, path))


def to_file(summary: dict[str, Any], folder: str | os.PathLike[str]) -> dict[str, Any]:
    """The ``summary`` a file in ``folder`` holds: its paths relative to ``folder``
    (:func:`relative_path`), without the keys that point into the MLflow store."""
    out = {k: v for k, v in summary.items() if k not in STORE_KEYS}
    for key in PATH_KEYS:
        if isinstance(out.get(key), str):
            out[key] = relative_path(out[key], folder)
    return out


def write_summary(
    summary: dict[str, Any], path: str | os.PathLike[str], curves: Curves | None = None
) -> dict[str, Any]:
    """Writes ``summary`` as the JSON file ``path`` (its folder made where missing), its paths
    relative to that folder, and with ``curves`` the run's metric history beside it
    (:func:`curves_path`); returns the summary it wrote. Paths in ``summary`` that are relative
    are from the working directory."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    written = to_file(summary, path.parent)
    path.write_text(json.dumps(written, indent=2) + "\n")
    if curves is not None:
        curves.write(curves_path(path))
    return written


def curves_path(path: str | os.PathLike[str]) -> Path:
    """The metric history beside the summary file ``path``: ``qd-td3-seed0.json`` ->
    ``qd-td3-seed0.curves.csv``."""
    path = Path(path)
    return path.with_name(f"{path.stem}.curves.csv")


#: The columns a curves file starts with, where the run has them; the other metrics follow,
#: sorted. ``gradient_steps`` is a metric of QD-RL's reports; the ES family's have none.
LEADING = ("iteration", "env_steps", "gradient_steps")
#: The most rows a curves file holds, under 700 KB (a row of QD-TD3's 32 columns measured 200
#: bytes, of NSRA-ES's 25 180): every iteration of a run of up to 3,000 of them (ANT-MAZE's
#: 4e6 env steps are 333, POINT-MAZE's ES runs of 1e8 about 500). A longer run (the
#: paper's 6e8 ANT-MAZE steps are 10,000 iterations) keeps every k-th iteration from its first,
#: k the least that leaves at most this many, and its last (:meth:`Curves.kept`). Its MLflow run
#: and its checkpoint keep every iteration.
MAX_ROWS = 3000


def format_value(value: float | None) -> str:
    """A curves file's cell: empty where the iteration did not log the metric, a whole number as
    one (env steps to 10^10 and counts stay exact), any other number to 6 significant digits
    (``%.6g``): a metric's noise is far above that, and it keeps a row of some thirty metrics
    to about 200 bytes."""
    if value is None:
        return ""
    if math.isfinite(value) and value.is_integer() and abs(value) < 2**53:
        return str(int(value))
    return f"{value:.6g}"


class Curves:
    """A run's metric history, an iteration a row, as it reports them (:meth:`add`), for the
    curves file beside its summary (:meth:`write`). It is small enough to keep whole: some
    thirty floats an iteration, and the paper's 10,000 ANT-MAZE iterations make a few MB, beside
    a replay buffer of hundreds. A checkpoint keeps it (:meth:`state_dict`), so that a resumed
    run goes on from the history its checkpoint had:
    the iterations the run played after that checkpoint and before it stopped are played again
    with the same numbers, and counted once."""

    def __init__(self) -> None:
        self.rows: list[dict[str, float]] = []

    def add(self, iteration: int, env_steps: int, metrics: dict[str, float]) -> None:
        """The iteration's row: its counters and every scalar of ``metrics``, as MLflow gets
        them (:meth:`qdray.tracking.Tracker.log_iteration`)."""
        row = {"iteration": float(iteration), "env_steps": float(env_steps)}
        row.update((k, float(v)) for k, v in metrics.items() if k not in row)
        self.rows.append(row)

    def columns(self) -> list[str]:
        """:data:`LEADING` where a row has them, then every other metric any row has, sorted
        (``iteration`` and ``env_steps`` alone for a history of no iteration: a run resumed
        from its final checkpoint of a qdray before curves files)."""
        names = {"iteration", "env_steps"} | {k for row in self.rows for k in row}
        return [k for k in LEADING if k in names] + sorted(names - set(LEADING))

    def kept(self, max_rows: int = MAX_ROWS) -> list[dict[str, float]]:
        """The rows a curves file holds: all of them up to ``max_rows``, else every k-th from
        the first and the last (:data:`MAX_ROWS`). Rows, not means over the rows left out: each
        is an iteration the run played, as MLflow has it."""
        n = len(self.rows)
        if n <= max_rows:
            return list(self.rows)
        k = -(-(n - 1) // (max_rows - 1))  # ceil: rows 0, k, 2k, ... and n - 1
        return [row for i, row in enumerate(self.rows) if i % k == 0 or i == n - 1]

    def write(self, path: str | os.PathLike[str], max_rows: int = MAX_ROWS) -> Path:
        """Writes the history as the CSV file ``path``: :meth:`kept`'s rows,
        :func:`format_value`'s cells."""
        path = Path(path)
        columns = self.columns()
        with path.open("w", newline="") as f:
            out = csv.writer(f, lineterminator="\n")
            out.writerow(columns)
            for row in self.kept(max_rows):
                out.writerow([format_value(row.get(k)) for k in columns])
        return path

    def state_dict(self) -> dict[str, Any]:
        """The history for a checkpoint: the names once, a list of values (None: not logged)
        per row, which pickles smaller than a dict a row."""
        columns = self.columns()
        return {"columns": columns, "rows": [[row.get(k) for k in columns] for row in self.rows]}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.rows = [
            {k: v for k, v in zip(state["columns"], values, strict=True) if v is not None}
            for values in state["rows"]
        ]


def earlier_curves(path: str | os.PathLike[str], env_steps: int, iteration: int) -> Curves | None:
    """The history up to a checkpoint that holds none (a qdray from before curves files wrote
    it), at ``env_steps`` and ``iteration``, from the curves file ``path`` that the run left
    beside its summary before: qdray's, or one exported from its MLflow run
    (analysis/ant_probes.py, which has no ``iteration`` column: its rows are numbered from 0
    where they are as many as the checkpoint's iterations). Its rows past ``env_steps`` are
    left out: the resumed run plays them again. None where there is no such file, or where it
    has no row at the checkpoint's env steps: then it is not this run's history up to there."""
    path = Path(path)
    if not path.is_file():
        return None
    try:
        columns = read_curves(path)
    except (OSError, ValueError, IndexError):  # not a curves file
        return None
    steps = columns.get("env_steps") or []
    if float(env_steps) not in steps:
        return None
    n = steps.index(float(env_steps)) + 1
    if "iteration" not in columns and n == iteration + 1:
        columns["iteration"] = [float(i) for i in range(len(steps))]
    curves = Curves()
    curves.rows = [{k: v[i] for k, v in columns.items() if v[i] is not None} for i in range(n)]
    return curves


def read_curves(path: str | os.PathLike[str]) -> dict[str, list[float | None]]:
    """The curves file ``path`` (or the one beside the summary file ``path``) as columns of
    floats, None where a row has no value. ``pandas.read_csv`` reads it as well."""
    path = Path(path)
    if path.suffix == ".json":
        path = curves_path(path)
    with path.open(newline="") as f:
        rows = list(csv.reader(f))
    header, body = rows[0], rows[1:]
    return {
        name: [float(row[i]) if row[i] != "" else None for row in body]
        for i, name in enumerate(header)
    }


def is_older(summary: dict[str, Any]) -> bool:
    """Whether ``summary`` was written by a qdray from before summary files named their paths
    from their folder: those wrote ``mlflow_run_url`` (None without tracking) beside the
    paths, and the later ones never do. Their relative paths (a coverage map under a relative
    ``--out``) were from the run's working directory; older ones still held absolute paths
    only."""
    return any(key in summary for key in STORE_KEYS)


def from_file(
    summary: dict[str, Any],
    folder: str | os.PathLike[str],
    older_from: str | os.PathLike[str] | None = None,
) -> dict[str, Any]:
    """The summary of a file in ``folder`` with its paths as this machine's absolute paths
    (:func:`resolve_path`). A summary from an older qdray (:func:`is_older`) names a relative
    path from ``older_from``, the folder its run ran in (the repository's root, for the
    Makefile's runs), by default the working directory, as it was read before."""
    base = (older_from if older_from is not None else os.getcwd()) if is_older(summary) else folder
    out = dict(summary)
    for key in PATH_KEYS:
        if isinstance(out.get(key), str):
            out[key] = resolve_path(out[key], base)
    return out


def read_summary(
    path: str | os.PathLike[str], older_from: str | os.PathLike[str] | None = None
) -> dict[str, Any]:
    """The summary file ``path``, its paths resolved to this machine's (:func:`from_file`).
    Its run's metric history is beside it (:func:`curves_path`, :func:`read_curves`). Raises
    what reading and :func:`json.loads` raise (OSError, ValueError) and TypeError where the file
    holds no JSON object."""
    path = Path(path)
    summary = json.loads(path.read_text())
    if not isinstance(summary, dict):
        raise TypeError(f"{path}: a summary is a JSON object, not {type(summary).__name__}")
    return from_file(summary, path.parent, older_from)
