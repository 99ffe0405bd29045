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
import tempfile
import time
from pathlib import Path


def head_pids(port: int) -> list[int]:
    """The processes of the Ray cluster whose head listens on ``port`` (this machine's)."""
    proc = Path("/proc")
    if not proc.is_dir():
        raise OSError("qdray ray-stop reads /proc (Linux); elsewhere use `ray stop`")
    marker = re.compile(rb"[:=]" + str(port).encode() + rb"(\x00|$)")
    pids = []
    for entry in proc.iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            cmdline = (entry / "cmdline").read_bytes()
        except OSError:
            continue
        if b"ray" in cmdline and marker.search(cmdline):
            pids.append(int(entry.name))
    return pids


def stop_head(port: int, grace_s: float = 10.0) -> int:
    """Stops the Ray cluster whose head listens on ``port``: SIGTERM, then SIGKILL for what is
    left after ``grace_s``. Forgets it as this machine's current cluster (the file a plain
    ``ray.init()`` reads), as ``ray stop`` does. Returns how many processes there were."""
    found = head_pids(port)
    for sig, wait_s in ((signal.SIGTERM, grace_s), (signal.SIGKILL, 5.0)):
        for pid in head_pids(port):
            try:
                os.kill(pid, sig)
            except ProcessLookupError:
                pass
        deadline = time.monotonic() + wait_s
        while head_pids(port) and time.monotonic() < deadline:
            time.sleep(0.2)
        if not head_pids(port):
            break
    current = Path(tempfile.gettempdir()) / "ray" / "ray_current_cluster"
    if current.is_file() and current.read_text().strip().endswith(f":{port}"):
        current.unlink()
    return len(found)
