"""The reproduction path end to end, as `make reproduce-point-maze-quick` and `make
reproduce-ant-maze-quick` take it: the quick Table 1 and Table 2 sweeps (`qdray sweep`, in a
subprocess, in a temporary working folder with its own MLflow store), then the analysis notebooks
executed headless on each sweep's runs (`python -m qdray.analysis run-notebooks --sweep ...`), and
the tables and figures they write.

Each sweep runs once (a module-scoped fixture). Measured alone on a 2-core AMD EPYC (about 2 GHz):
the POINT-MAZE sweep and its notebooks 145 s, the ANT-MAZE ones (table2-quick.toml as it is: 4
members of 24,000 env steps) 193 s, of which the sweep 122 s; the file about 6 minutes.
"""

from __future__ import annotations

import json
import math
import re
import struct
import subprocess
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from conftest import BIN, ROOT, scrubbed_environ, with_store

# Starts a Ray cluster or runs experiments end to end: `make test-fast` skips it.
pytestmark = pytest.mark.slow

TABLE1_SWEEP = ROOT / "experiments" / "point_maze" / "table1-quick.toml"
TABLE2_SWEEP = ROOT / "experiments" / "ant_maze" / "table2-quick.toml"

# The row labels of qdray.analysis (the paper's names), in the paper's order.
TABLE1_ROWS = ["QD-TD3", "D-TD3 + PARETO", "D-TD3", "Q-TD3 + PARETO", "Q-TD3"]
# Table 2's rows of ours name their preset and budget (the quick sweep's 24,000 env steps).
TABLE2_OURS = ["QD-TD3 (preset paper, 2.4e4 steps)", "Q-TD3 (preset paper, 2.4e4 steps)"]
TABLE2_PAPER = [
    "QD-TD3",
    "NS-ES",
    "NSR-ES",
    "NSRA-ES",
    "ME-ES-EXPLORE-EXPLOIT",
    "ME-ES-EXPLORE",
    "ME-ES-EXPLOIT",
    "Q-TD3",
]
SEEDS = 2  # both quick sweeps run seeds 0 and 1
ANT_STEPS = 24_000  # table2-quick.toml's budget (its [set] qdrl.max_env_steps)
MIN_PNG_BYTES = 10_000
NUMBER_PM = re.compile(r"^-?\d+(\.\d+)? ± \d+(\.\d+)?$")


def _run(args, cwd: Path, timeout: int) -> subprocess.CompletedProcess:
    env = scrubbed_environ()
    return subprocess.run(
        [str(a) for a in args],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def _reproduce(tmp: Path, sweep_file: Path, sweep_id: str, notebooks: list[str]) -> dict:
    """`qdray sweep` in ``tmp`` (store ``tmp/mlflow.db``), then the notebooks on its runs."""
    sweep = _run(
        [BIN / "qdray", "sweep", sweep_file, "--quiet", "--summary", tmp / "sweep.json"],
        cwd=tmp,
        timeout=900,
    )
    notebooks_run = None
    if sweep.returncode == 0:
        notebooks_run = _run(
            [
                BIN / "python",
                "-m",
                "qdray.analysis",
                "run-notebooks",
                *notebooks,
                "--sweep",
                sweep_id,
                "--tracking-uri",
                f"sqlite:///{tmp / 'mlflow.db'}",
                "--out",
                tmp / "out",
            ],
            cwd=tmp,
            timeout=900,
        )
    return {"tmp": tmp, "out": tmp / "out", "sweep": sweep, "notebooks": notebooks_run}


@pytest.fixture(scope="module")
def point_maze(tmp_path_factory, _empty_store):
    tmp = with_store(tmp_path_factory.mktemp("reproduce-point-maze"), _empty_store)
    return _reproduce(
        tmp, TABLE1_SWEEP, "table1-point-maze-quick", ["table1_point_maze", "figures"]
    )


@pytest.fixture(scope="module")
def ant_maze(tmp_path_factory, _empty_store):
    tmp = with_store(tmp_path_factory.mktemp("reproduce-ant-maze"), _empty_store)
    return _reproduce(tmp, TABLE2_SWEEP, "table2-ant-maze-quick", ["table2_ant_maze", "figures"])


def _check_ran(result: dict, members: int) -> None:
    sweep, notebooks = result["sweep"], result["notebooks"]
    assert sweep.returncode == 0, f"qdray sweep failed:\n{sweep.stderr[-4000:]}"
    summary = json.loads((result["tmp"] / "sweep.json").read_text())
    assert (summary["finished"], summary["failed"]) == (members, 0), summary["members"]
    assert notebooks is not None and notebooks.returncode == 0, (
        f"run-notebooks failed:\n{notebooks.stderr[-4000:]}"
    )
    assert re.search(r"^figures: ok$", notebooks.stderr, re.M), notebooks.stderr[-2000:]


def _markdown_rows(path: Path) -> list[dict[str, str]]:
    """The rows of the first Markdown table in ``path``, as {column: cell}."""
    lines = [ln for ln in path.read_text().splitlines() if ln.startswith("|")]
    assert len(lines) >= 3, f"no Markdown table in {path}:\n{path.read_text()}"
    header = [c.strip() for c in lines[0].strip("|").split("|")]
    return [
        dict(zip(header, (c.strip() for c in ln.strip("|").split("|")), strict=True))
        for ln in lines[2:]
    ]


def _check_png(path: Path) -> None:
    assert path.is_file(), f"{path.name} was not written (folder: {sorted(path.parent.iterdir())})"
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n", f"{path.name} is not a PNG"
    assert len(data) > MIN_PNG_BYTES, f"{path.name}: only {len(data)} bytes"
    width, height = struct.unpack(">II", data[16:24])  # the IHDR chunk
    assert width >= 300 and height >= 200, f"{path.name}: {width}x{height}"
    import matplotlib.image

    rgb = matplotlib.image.imread(path)[..., :3].reshape(-1, 3)
    # Something is drawn: at least 1% of the pixels stand out from the background (the median
    # colour); the figures here have 4-50%.
    drawn = (np.abs(rgb - np.median(rgb, axis=0)).max(axis=1) > 0.1).mean()
    assert drawn > 0.01, f"{path.name}: only {drawn:.2%} of its pixels differ from the background"


# --- POINT-MAZE: Table 1, Figures 3 and 5 ------------------------------------------------------


def test_point_maze_sweep_and_notebooks_succeed(point_maze):
    _check_ran(point_maze, members=5 * SEEDS)


def test_table1_has_the_five_variants_with_numbers(point_maze):
    _check_ran(point_maze, members=5 * SEEDS)
    data = pd.read_csv(point_maze["out"] / "table1.csv")
    assert list(data["algorithm"]) == TABLE1_ROWS
    assert list(data["seeds"]) == [SEEDS] * 5
    for column in ("return_mean", "return_std", "any_episode_return_mean"):
        values = data[column].to_numpy(dtype=float)
        assert all(math.isfinite(v) for v in values), f"{column}: {values}"
    # A POINT-MAZE return is minus a sum of distances: negative, and above an episode's worst.
    assert (data["return_mean"] < 0).all() and (data["return_mean"] > -1000).all()
    assert list(data["paper_return_mean"]) == [-29.0, -35.0, -111.0, -128.0, -128.0]

    md = point_maze["out"] / "table1.md"
    rows = _markdown_rows(md)
    assert [r["Algorithm"] for r in rows] == TABLE1_ROWS
    for r in rows:
        assert r["Seeds"] == str(SEEDS), r
        assert NUMBER_PM.match(r["Episode return (± std)"]), r
        assert NUMBER_PM.match(r["Paper (± std)"]), r
    assert "sweep 'table1-point-maze-quick'" in md.read_text()  # the sweep's runs, no others


def test_point_maze_figures(point_maze):
    _check_ran(point_maze, members=5 * SEEDS)
    _check_png(point_maze["out"] / "figure3.png")
    _check_png(point_maze["out"] / "figure5_point_maze.png")
    assert not (point_maze["out"] / "figure5_ant_maze.png").exists()  # no ANT-MAZE runs here


# --- ANT-MAZE: Table 2, Figures 3 and 5 --------------------------------------------------------


def test_ant_maze_sweep_and_notebooks_succeed(ant_maze):
    _check_ran(ant_maze, members=2 * SEEDS)


def test_table2_has_our_rows_with_numbers_and_the_papers_rows(ant_maze):
    _check_ran(ant_maze, members=2 * SEEDS)
    data = pd.read_csv(ant_maze["out"] / "table2.csv")
    ours = data[data["source"] == "qdray"]
    paper = data[data["source"] == "paper"]
    assert list(ours["algorithm"]) == TABLE2_OURS
    assert list(ours["seeds"]) == [SEEDS, SEEDS]
    for column in ("final_mean", "final_std", "sampled_steps"):
        values = ours[column].to_numpy(dtype=float)
        assert all(math.isfinite(v) for v in values), f"{column}: {values}"
    # The score is minus a distance to the goal in a maze of about 70 x 70.
    assert (ours["final_mean"] <= 0).all() and (ours["final_mean"] > -150).all()
    assert (ours["sampled_steps"] >= ANT_STEPS).all(), list(ours["sampled_steps"])
    assert list(paper["algorithm"]) == TABLE2_PAPER
    quoted = paper.set_index("algorithm")
    assert (quoted.loc["QD-TD3", "final_mean"], quoted.loc["QD-TD3", "sampled_steps"]) == (
        -10.0,
        6e8,
    )
    assert quoted.loc["Q-TD3", "final_mean"] == -26.0

    md = ant_maze["out"] / "table2.md"
    rows = {r["Algorithm"]: r for r in _markdown_rows(md)}
    assert list(rows) == TABLE2_OURS + [f"{name} (paper)" for name in TABLE2_PAPER]
    for name in TABLE2_OURS:
        assert rows[name]["Source"] == "qdray", rows[name]
        assert NUMBER_PM.match(rows[name]["Final Perf. (± std)"]), rows[name]
        assert rows[name]["Seeds"] == str(SEEDS), rows[name]
    for name in TABLE2_PAPER:
        assert rows[f"{name} (paper)"]["Source"] == "quoted from the paper"
    assert rows["QD-TD3 (paper)"]["Final Perf. (± std)"] == "-10.0 ± 10.1"
    assert "sweep 'table2-ant-maze-quick'" in md.read_text()


def test_ant_maze_figures(ant_maze):
    _check_ran(ant_maze, members=2 * SEEDS)
    _check_png(ant_maze["out"] / "figure3.png")
    _check_png(ant_maze["out"] / "figure5_ant_maze.png")
    assert not (ant_maze["out"] / "figure5_point_maze.png").exists()  # no POINT-MAZE runs here
