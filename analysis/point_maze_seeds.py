"""Per-seed results of the POINT-MAZE variants, from the ``--summary`` files of
`make point-maze-seeds`.

Usage: python analysis/point_maze_seeds.py outputs/point_maze > results.md
       python analysis/point_maze_seeds.py --regions outputs/point_maze   (where the archives and
       replay buffers lie: corridors, goal, piled on walls)
       python analysis/point_maze_seeds.py --critic CHECKPOINT [Y]   (the critics along the
       middle corridor, or at height Y, against the novelty there)
       python analysis/point_maze_seeds.py --critic-fit outputs/point_maze   (per run: whether
       its diversity critic points the way out of the middle corridor, and the range of the
       rewards it learns from)
       python analysis/point_maze_seeds.py --curves curves.png outputs/point_maze [MORE ...]
       (each run's best return and archive coverage against env steps, from its MLflow run; a
       resumed run is one curve; the numbers go to curves.csv beside the figure)
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from qdray.config import VARIANTS
from qdray.paper import PAPER_TABLE1
from qdray.summary import read_summary  # a summary names its files from its folder


def paper(variant: str) -> str:
    """The paper's Table 1 entry of ``variant``: ``-29 ± 1``."""
    mean, std = PAPER_TABLE1[variant][3:]
    return f"{mean:.0f} ± {std:.0f}"


def load(directory: Path) -> dict[str, list[dict]]:
    runs: dict[str, list[dict]] = {}
    for path in sorted(directory.glob("*.json")):
        summary = read_summary(path)
        runs.setdefault(summary["variant"], []).append(summary)
    return runs


#: The footnote of a goal step from a summary written before the two goal counts: its
#: ``goal_reached_at`` counted any episode that fed the buffer.
ANY_EPISODE = (
    "† an older summary, whose goal step counted any episode, noisy exploration episodes "
    "included (a policy's only where the archive scores the noisy episode, "
    'rollout.archive_episode = "noisy")'
)


def goal_at(summary: dict) -> str:
    """The env steps at which a policy first reached the goal (an archive episode ended in it),
    as a table cell; ``never``; a step with † where the summary is older and counted any episode
    (its never is a policy's never too)."""
    at = summary.get("goal_reached_at")
    if at is None:
        return "never"
    return f"{at:,}" if "exploration_goal_reached_at" in summary else f"{at:,} †"


def table(runs: dict[str, list[dict]]) -> str:
    lines = [
        "| variant | seeds | a policy at the goal | env steps to a policy at the goal, per seed "
        "| best return, mean ± std | paper (Table 1) | wall s per run, per seed |",
        "|---|---|---|---|---|---|---|",
    ]
    cells = []
    for variant in VARIANTS:
        rs = sorted(runs.get(variant, []), key=lambda r: r["seed"])
        if not rs:
            continue
        reached = [r["goal_reached_at"] for r in rs]
        best = np.array([r["best_return"] for r in rs])
        goals = [goal_at(r) for r in rs]
        cells += goals
        older = " †" if any(g.endswith("†") for g in goals) else ""
        lines.append(
            f"| {variant} | {len(rs)} | {sum(x is not None for x in reached)}/{len(rs)}{older} | "
            + ", ".join(goals)
            + f" | {best.mean():.1f} ± {best.std():.1f} | {paper(variant)} | "
            + ", ".join(f"{r['wall_s']:.0f}" for r in rs)
            + " |"
        )
    if any(c.endswith("†") for c in cells):
        lines += ["", ANY_EPISODE]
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
        summary = read_summary(path)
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


def _critics(checkpoint: str | Path):
    """(config, state, stacked critic layers, kinds) of a run's checkpoint."""
    import torch

    from qdray.checkpoint import load_checkpoint
    from qdray.config import load_config_text

    saved = load_checkpoint(checkpoint)
    cfg, state = load_config_text(saved["config"]), saved["state"]
    learner = state["learner"]["learner"]
    return cfg, state, [torch.as_tensor(t) for t in learner["critic"]], list(learner["kinds"])


def _q_of_moves(critic: list, states: np.ndarray, moves: np.ndarray) -> np.ndarray:
    """``(C, m, B)``: each stacked critic's Q at each of ``B`` states for each of ``m`` moves."""
    import torch

    from qdray.td3 import critic_forward

    obs = torch.tensor(states, dtype=torch.float32)
    actions = torch.tensor(moves, dtype=torch.float32)  # (m, a)
    per = actions[:, None, :].expand(len(moves), len(obs), actions.shape[1])
    with torch.no_grad():
        q = critic_forward(critic, obs, per.expand(critic[0].shape[0], -1, -1, -1).contiguous())
    return q.numpy()


def critic_profile(checkpoint: str | Path, y: float = -0.15) -> str:
    """What a QD-TD3 run's critics say along a corridor (at height ``y``; -0.15: the middle one,
    0.6: the top one), from its checkpoint: for x from -0.9 to 0.9, the novelty of the position
    against the final archive (the diversity reward there), and the first twin of each critic at
    that state for a full step right, left and up. A diversity critic that is flat where the
    novelty is high has not learnt that region, and its actors get no gradient there."""
    from qdray.archive import novelty
    from qdray.td3 import KIND_NAMES

    cfg, state, critic, kinds = _critics(checkpoint)
    xs = np.round(np.linspace(-0.9, 0.9, 10), 2)
    states = np.array([[x, y] for x in xs])
    moves = {"right": (1.0, 0.0), "left": (-1.0, 0.0), "up": (0.0, 1.0)}
    q = _q_of_moves(critic, states, np.array(list(moves.values())))  # (C, m, B)
    outcomes = state["archive"]["archive"]["outcomes"]
    nov = novelty(states.astype(np.float32).astype(np.float64), outcomes, cfg.archive.k)
    head = ["novelty"] + [f"Q_{KIND_NAMES[k][0].upper()} {m}" for k in kinds for m in moves]
    lines = ["| x | " + " | ".join(head) + " |", "|---" * (len(head) + 1) + "|"]
    for i, x in enumerate(xs):
        cells = [f"{nov[i]:.4f}"]
        cells += [f"{q[2 * s, j, i]:.2f}" for s in range(len(kinds)) for j in range(3)]
        lines.append(f"| {x:+.2f} | " + " | ".join(cells) + " |")
    return f"y = {y}, {len(outcomes):,} archive members\n\n" + "\n".join(lines)


def critic_fit(directory: Path, samples: int = 20_000) -> str:
    """Per QD-TD3 run of ``directory`` (its final checkpoint): over a grid of the middle
    corridor's left half (x in [-0.95, 0), y in [-0.45, 0.15]), the share of points where the
    diversity critic's best of eight unit moves goes right (towards the way out) and the share
    where that best Q is below 0 (the diversity reward is never negative, so a negative Q is a
    misfit); the range of the best Q over the whole corridor; and percentiles of the rewards the
    diversity critic learns from (``samples`` transitions of the buffer, scored as the learner
    scores them: reference, novelty_scale and novelty_transform of the run's config; the buffer
    reference is drawn afresh, so they are a sample of the last phase's, not the same draw)."""
    from qdray.archive import novelty
    from qdray.loop import diversity_reward, reference_rows
    from qdray.td3 import DIVERSITY

    xs, ys = np.linspace(-0.95, 0.95, 20), np.linspace(-0.45, 0.15, 7)
    grid = np.array([[x, y] for y in ys for x in xs])
    left = grid[:, 0] < 0
    angles = np.arange(8) * np.pi / 4
    moves = np.stack([np.cos(angles), np.sin(angles)], 1)
    lines = [
        "| run | best return | a policy at the goal at | left half: best move right "
        "| left half: best Q < 0 "
        "| best Q over the corridor | rewards: median, 90th, 99th percentile, max |",
        "|---|---|---|---|---|---|---|",
    ]
    for path in sorted(directory.glob("*.json")):
        summary = read_summary(path)
        checkpoint = summary.get("checkpoint")
        if summary.get("variant") != "qd-td3" or not checkpoint or not Path(checkpoint).is_file():
            continue
        cfg, state, critic, kinds = _critics(checkpoint)
        twin = 2 * kinds.index(DIVERSITY)  # the diversity critic's first twin
        q = _q_of_moves(critic, grid, moves)[twin]  # (8 moves, grid)
        best_q, best_move = q.max(0), q.argmax(0)
        right = np.cos(angles[best_move]) > 0.1
        outcomes = state["learner"]["buffer"]["outcomes"]
        rng = np.random.default_rng(0)
        how = cfg.qdrl.novelty_reference
        if how == "buffer":
            reference = outcomes[reference_rows(rng, len(outcomes), cfg.qdrl.reference_size)]
        elif how == "archive":
            reference = state["archive"]["archive"]["outcomes"]
        else:
            raise SystemExit(f"{path}: --critic-fit scores 'archive' and 'buffer' references only")
        drawn = outcomes[rng.choice(len(outcomes), min(samples, len(outcomes)), replace=False)]
        r = diversity_reward(novelty(drawn, reference, cfg.archive.k).astype(np.float32), cfg.qdrl)
        lines.append(
            f"| {path.stem} | {summary['best_return']:.1f} | {goal_at(summary)}"
            + f" | {100 * right[left].mean():.0f}% | {100 * (best_q[left] < 0).mean():.0f}% | "
            f"{best_q.min():.1f} to {best_q.max():.1f} | "
            + ", ".join(f"{v:.1f}" for v in np.percentile(r, [50, 90, 99, 100]))
            + " |"
        )
    if any("†" in line for line in lines):
        lines += ["", ANY_EPISODE]
    return "\n".join(lines)


#: The histories :func:`curves` reads: the archive's highest return and its coverage.
CURVE_KEYS = ("archive/best_return", "archive/coverage")


def curves(directories: Sequence[Path], keys=CURVE_KEYS, tracking_uri: str | None = None):
    """The MLflow histories of the runs summarised in ``directories`` (each summary names its
    run): a DataFrame with columns ``run`` (the summary's name), ``variant``, ``seed``, ``key``,
    ``step`` (env steps) and ``value``. A run resumed from its checkpoint logs into the same
    MLflow run, so it is one curve; where it logged a step twice, the later value counts. The
    curves are step functions, so a row whose value equals the one before is left out (the
    first and last rows stay). A summary without a run id, or whose run has no history of a key
    in the store (MLflow's database is not committed; the summaries are), is an error that names
    it."""
    import pandas as pd

    from qdray.analysis.runs import default_tracking_uri, metric_history

    uri = tracking_uri or default_tracking_uri()
    frames = []
    for path in [p for d in directories for p in sorted(Path(d).glob("*.json"))]:
        summary = read_summary(path)
        run_id = summary.get("mlflow_run_id")
        if not run_id:
            raise SystemExit(f"{path}: the summary names no MLflow run")
        for key in keys:
            try:
                history = metric_history({"tracking_uri": uri, "run_id": run_id}, key)
            except Exception as err:  # mlflow raises its own exception types
                raise SystemExit(f"{path}: run {run_id} not read from {uri}: {err}") from err
            if history.empty:
                raise SystemExit(f"{path}: run {run_id} has no {key!r} history in {uri}")
            # A step curve: a value equal to the one before says nothing new (first, last stay).
            changed = history["value"].diff().ne(0)
            changed.iloc[-1] = True
            history = history[changed]
            frames.append(
                history.assign(
                    run=path.stem, variant=summary["variant"], seed=summary["seed"], key=key
                )
            )
    if not frames:
        raise SystemExit(f"{', '.join(map(str, directories))}: no summary files (*.json)")
    return pd.concat(frames, ignore_index=True)[["run", "variant", "seed", "key", "step", "value"]]


def plot_curves(data, path: str | Path, threshold: float = -40.0) -> Path:
    """One panel per key of :func:`curves`'s ``data``, a line per run; the return panel shows
    ``threshold`` (the mark of a run at the goal). Writes a PNG; returns its path."""
    from matplotlib.figure import Figure

    keys = list(dict.fromkeys(data["key"]))
    fig = Figure(figsize=(5.5 * len(keys), 4.0), layout="constrained")
    axes = fig.subplots(1, len(keys), squeeze=False)[0]
    for ax, key in zip(axes, keys, strict=True):
        for run, rows in data[data["key"] == key].groupby("run", sort=True):
            ax.plot(rows["step"], rows["value"], label=run, drawstyle="steps-post")
        if key == "archive/best_return":
            ax.axhline(threshold, color="grey", linestyle=":", label=f"{threshold:g}")
        ax.set_xlabel("env steps")
        ax.set_title(key)
        ax.grid(alpha=0.3)
        ax.legend(fontsize="small")
    fig.savefig(path, dpi=110)
    return Path(path)


if __name__ == "__main__":
    if len(sys.argv) >= 4 and sys.argv[1] == "--curves":
        data = curves([Path(d) for d in sys.argv[3:]])
        png = plot_curves(data, sys.argv[2])
        data.to_csv(png.with_suffix(".csv"), index=False)  # the numbers behind the figure
        print(png, png.with_suffix(".csv"))
    elif len(sys.argv) == 3 and sys.argv[1] == "--regions":
        print(regions(Path(sys.argv[2])))
    elif len(sys.argv) == 3 and sys.argv[1] == "--critic-fit":
        print(critic_fit(Path(sys.argv[2])))
    elif len(sys.argv) in (3, 4) and sys.argv[1] == "--critic":
        print(critic_profile(sys.argv[2], *map(float, sys.argv[3:])))
    else:
        print(table(load(Path(sys.argv[1]))))
