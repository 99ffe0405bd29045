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
"""

from __future__ import annotations

import json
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


def write_summary(summary: dict[str, Any], path: str | os.PathLike[str]) -> dict[str, Any]:
    """Writes ``summary`` as the JSON file ``path`` (its folder made where missing), its paths
    relative to that folder; returns what it wrote. Paths in ``summary`` that are relative are
    from the working directory."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    written = to_file(summary, path.parent)
    path.write_text(json.dumps(written, indent=2) + "\n")
    return written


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
    Raises what reading and :func:`json.loads` raise (OSError, ValueError) and TypeError where
    the file holds no JSON object."""
    path = Path(path)
    summary = json.loads(path.read_text())
    if not isinstance(summary, dict):
        raise TypeError(f"{path}: a summary is a JSON object, not {type(summary).__name__}")
    return from_file(summary, path.parent, older_from)
