"""Checkpoints of a run: one file, written whole or not at all.

A checkpoint holds the config (as TOML), the MLflow run id, and ``QDRL.state_dict()``: counters,
the generation, the archive, the replay buffer, the critics with their optimiser, every RNG state.
It also holds the run's metric history so far (``curves``, :class:`qdray.summary.Curves`), so a
resumed run writes its whole history beside its summary; one from before that has none.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch

CHECKPOINT_FILE = "checkpoint.pt"


def save_checkpoint(directory: Path, state: dict[str, Any]) -> Path:
    """Writes ``directory/checkpoint.pt`` through a temporary file and an atomic rename, so a
    process killed while writing leaves the previous checkpoint intact."""
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / CHECKPOINT_FILE
    tmp = directory / (CHECKPOINT_FILE + ".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)
    return path


def find_checkpoint(where: str | Path) -> Path:
    """``where``: a checkpoint file, or the folder that holds one."""
    path = Path(where)
    if path.is_dir():
        path = path / CHECKPOINT_FILE
    if not path.is_file():
        raise FileNotFoundError(
            f"no checkpoint at {where} (expected a folder with {CHECKPOINT_FILE})"
        )
    return path


def load_checkpoint(where: str | Path) -> dict[str, Any]:
    # The file holds numpy arrays and plain containers as well as tensors: it is qdray's own.
    return torch.load(find_checkpoint(where), weights_only=False)
