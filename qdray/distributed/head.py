"""Stopping one Ray head by its port: what ``make ray-stop`` and ``qdray ray-stop`` do.

``ray stop`` stops every Ray of the machine: a colleague's head, a sweep's embedded Ray, another
run's. A head started with ``ray start --head --port=P`` (``make ray-start``) is stopped here by
its port alone: every process of that head, and of any node started with
``ray start --address=HOST:P``, names the port in an argument (``HOST:P``, or
``--gcs_server_port=P``). Linux only (it reads ``/proc``).
"""

from __future__ import annotations

import os
import re
import signal
import time
from pathlib import Path


def _stat(pid: int) -> tuple[str, int] | None:
    """A process's state letter and parent pid (None: gone), from ``/proc/PID/stat``."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return fields[0], int(fields[1])  # the fields after the name: state, parent


def _ancestors() -> set[int]:
    """This process and the ones above it (the shell, ``make``), which may name the port too."""
    pids, pid = set(), os.getpid()
    while pid > 1 and (stat := _stat(pid)) is not None:
        pids.add(pid)
        pid = stat[1]
    return pids


def head_pids(port: int) -> list[int]:
    """The processes of the Ray cluster whose head listens on ``port`` (this machine's): Ray's
    own programs (a path with ``/ray/`` in it) that name the port, not this process nor those
    that started it."""
    proc = Path("/proc")
    if not proc.is_dir():
        raise OSError("qdray ray-stop reads /proc (Linux); elsewhere use `ray stop`")
    marker = re.compile(rb"[:=]" + str(port).encode() + rb"(\x00|$)")
    mine = _ancestors()
    pids = []
    for entry in proc.iterdir():
        if not entry.name.isdigit() or int(entry.name) in mine:
            continue
        try:
            cmdline = (entry / "cmdline").read_bytes()
        except OSError:
            continue
        if b"/ray/" in cmdline and marker.search(cmdline):
            pids.append(int(entry.name))
    return sorted(_with_descendants(pids) - mine)


def _with_descendants(pids: list[int]) -> set[int]:
    """``pids`` and the processes they started, at any depth: Ray's agents and workers rename
    themselves (``ray::DashboardAgent``, ``ray::IDLE``) and name no port."""
    children: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit() and (stat := _stat(int(entry.name))) is not None:
            children.setdefault(stat[1], []).append(int(entry.name))
    found, todo = set(), list(pids)
    while todo:
        pid = todo.pop()
        if pid not in found:
            found.add(pid)
            todo.extend(children.get(pid, []))
    return found


def _alive(pid: int) -> bool:
    stat = _stat(pid)
    return stat is not None and stat[0] != "Z"


def ray_address_file() -> Path:
    """The file where ``ray start`` records this machine's current head, by Ray's rule for its
    temporary folder on Linux: ``$RAY_TMPDIR/ray``, else ``$TMPDIR/ray``, else ``/tmp/ray``."""
    base = os.environ.get("RAY_TMPDIR") or os.environ.get("TMPDIR") or "/tmp"
    return Path(base) / "ray" / "ray_current_cluster"


def stop_head(port: int, grace_s: float = 10.0) -> int:
    """Stops the Ray cluster whose head listens on ``port``, and the processes it started:
    SIGTERM, then SIGKILL for what is left after ``grace_s``. Forgets it as this machine's
    current cluster (the file a plain ``ray.init()`` reads), as ``ray stop`` does. Returns how
    many processes there were."""
    # Found before anything is stopped: a child whose parent is gone names neither.
    found = set(head_pids(port))

    def left() -> set[int]:
        return {pid for pid in found | set(head_pids(port)) if _alive(pid)}

    for sig, wait_s in ((signal.SIGTERM, grace_s), (signal.SIGKILL, 5.0)):
        for pid in left():
            try:
                os.kill(pid, sig)
            except ProcessLookupError:
                pass
        deadline = time.monotonic() + wait_s
        while left() and time.monotonic() < deadline:
            time.sleep(0.2)
        if not left():
            break
    current = ray_address_file()
    if current.is_file() and current.read_text().strip().endswith(f":{port}"):
        current.unlink()
    return len(found)
