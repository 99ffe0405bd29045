"""Per-seed results of the POINT-MAZE variants, from the ``--summary`` files of
`make point-maze-seeds`.

Usage: python analysis/point_maze_seeds.py outputs/point_maze > results.md
       python analysis/point_maze_seeds.py --regions outputs/point_maze   (where the archives and
       replay buffers lie: corridors, goal, piled on walls)
       python analysis/point_maze_seeds.py --critic CHECKPOINT   (the critics along the middle
       corridor against the novelty there)
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from qdray.config import VARIANTS
from qdray.paper import PAPER_TABLE1


def paper(variant: str) -> str:
    """The paper's Table 1 entry of ``variant``: ``-29 ± 1``."""
    mean, std = PAPER_TABLE1[variant][3:]
    return f"{mean:.0f} ± {std:.0f}"


def load(directory: Path) -> dict[str, list[dict]]:
    runs: dict[str, list[dict]] = {}
    for path in sorted(directory.glob("*.json")):
        summary = json.loads(path.read_text())
        runs.setdefault(summary["variant"], []).append(summary)
    return runs


def table(runs: dict[str, list[dict]]) -> str:
    lines = [
        "| variant | seeds | goal reached | env steps to the goal, per seed "
        "| best return, mean ± std | paper (Table 1) | wall s per run, per seed |",
        "|---|---|---|---|---|---|---|",
    ]
    for variant in VARIANTS:
        rs = sorted(runs.get(variant, []), key=lambda r: r["seed"])
        if not rs:
            continue
        reached = [r["goal_reached_at"] for r in rs]
        best = np.array([r["best_return"] for r in rs])
        lines.append(
            f"| {variant} | {len(rs)} | {sum(x is not None for x in reached)}/{len(rs)} | "
            + ", ".join(f"{x:,}" if x is not None else "never" for x in reached)
            + f" | {best.mean():.1f} ± {best.std():.1f} | {paper(variant)} | "
            + ", ".join(f"{r['wall_s']:.0f}" for r in rs)
            + " |"
        )
    return "\n".join(lines)


def regions(directory: Path) -> str:
    """Where each run's final archive (``archive.csv`` of its ``--out`` folder) and replay buffer
    (its final checkpoint) lie: the shares of :func:`qdray.envs.point_maze.region_shares`."""
    import pandas as pd

    from qdray.checkpoint import load_checkpoint
    from qdray.envs.point_maze import region_shares

    names = ["bottom", "middle left", "middle right", "top", "goal", "on walls/edges"]
    lines = [
        "| run | where | members / transitions | " + " | ".join(names) + " |",
        "|---|---|---|" + "---|" * len(names),
    ]
    for path in sorted(directory.glob("*.json")):
        summary = json.loads(path.read_text())
        archive = pd.read_csv(path.with_suffix("") / "archive.csv")
        sources = [("archive", archive[["outcome_0", "outcome_1"]].to_numpy())]
        checkpoint = summary.get("checkpoint")
        if checkpoint and Path(checkpoint).is_file():
            buffer = load_checkpoint(checkpoint)["state"]["learner"]["buffer"]
            sources.append(("replay buffer", buffer["outcomes"]))
        for where, points in sources:
            shares = region_shares(points)
            lines.append(
                f"| {path.stem} | {where} | {len(points):,} | "
                + " | ".join(f"{100 * v:.1f}%" for v in shares.values())
                + " |"
            )
    return "\n".join(lines)


def critic_profile(checkpoint: str | Path, y: float = -0.15) -> str:
    """What a QD-TD3 run's critics say along the middle corridor (at height ``y``), from its
    checkpoint: for x from -0.9 to 0.9, the novelty of the position against the final archive
    (the diversity reward there), and the first twin of each critic at that state for a full
    step right, left and up. A diversity critic that is flat where the novelty is high has not
    learnt that region, and its actors get no gradient there."""
    import torch

    from qdray.archive import novelty
    from qdray.checkpoint import load_checkpoint
    from qdray.config import load_config_text
    from qdray.td3 import KIND_NAMES, critic_forward

    saved = load_checkpoint(checkpoint)
    cfg, state = load_config_text(saved["config"]), saved["state"]
    learner = state["learner"]["learner"]
    critic = [torch.as_tensor(t) for t in learner["critic"]]
    kinds = list(learner["kinds"])
    xs = np.round(np.linspace(-0.9, 0.9, 10), 2)
    obs = torch.tensor([[x, y] for x in xs], dtype=torch.float32)
    moves = {"right": (1.0, 0.0), "left": (-1.0, 0.0), "up": (0.0, 1.0)}
    actions = torch.tensor(list(moves.values()), dtype=torch.float32)  # (m, a)
    c = critic[0].shape[0]
    per = actions[:, None, :].expand(len(moves), len(xs), 2).expand(c, -1, -1, -1)
    with torch.no_grad():
        q = critic_forward(critic, obs, per.contiguous())  # (C, m, B)
    outcomes = state["archive"]["archive"]["outcomes"]
    nov = novelty(obs.numpy().astype(np.float64), outcomes, cfg.archive.k)
    head = ["novelty"] + [f"Q_{KIND_NAMES[k][0].upper()} {m}" for k in kinds for m in moves]
    lines = ["| x | " + " | ".join(head) + " |", "|---" * (len(head) + 1) + "|"]
    for i, x in enumerate(xs):
        cells = [f"{nov[i]:.4f}"]
        cells += [f"{q[2 * s, j, i].item():.2f}" for s in range(len(kinds)) for j in range(3)]
        lines.append(f"| {x:+.2f} | " + " | ".join(cells) + " |")
    return f"y = {y}, {len(outcomes):,} archive members\n\n" + "\n".join(lines)


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--regions":
        print(regions(Path(sys.argv[2])))
    elif len(sys.argv) == 3 and sys.argv[1] == "--critic":
        print(critic_profile(sys.argv[2]))
    else:
        print(table(load(Path(sys.argv[1]))))
