"""How far exploration noise alone moves the ANT-MAZE ant: the untrained actors of the qdray-ant
preset play one whole episode each under each kind of exploration noise, no gradient step.

The question is what the critic gets to see before it has learned anything: an ant that stays
where it started (TD3's white noise, std 0.1, is filtered away by the ant's heavy, damped joints)
or one that moves. Each setting plays the four initial actors of each tuning seed (0, 1, 2), the
same actors and start states for every setting (and, for comparison, the warm-up's random
actions in their place), and reports how far each episode's torso went
(first step to last), the share of torque coordinates at the bound, and the lag-1
autocorrelation of the noise (the mean of x_t x_{t-1} over the mean of x_t^2).

    .venv/bin/python analysis/ant_noise.py            # writes results/ant_maze/probes/noise.md

About 2 minutes on one core.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from qdray.config import load_config
from qdray.envs import ENVS, make_vec
from qdray.loop import RunSeeds
from qdray.rollout import RANDOM_KINDS, SATURATED, RandomActions, rollout
from qdray.td3 import BatchedActors, init_actor_params

CONFIG = Path(__file__).resolve().parents[1] / "experiments" / "ant_maze" / "qdray-ant-q-td3.toml"
OUT = Path(__file__).resolve().parents[1] / "results" / "ant_maze" / "probes" / "noise.md"
#: (label, action_noise, noise_correlation, noise_exponent)
SETTINGS = (
    ("white, std 0.1 (TD3, the paper)", 0.1, 0.0, 0.0),
    ("white, std 0.3", 0.3, 0.0, 0.0),
    ("AR(1) 0.9, std 0.1", 0.1, 0.9, 0.0),
    ("pink, std 0.1", 0.1, 0.0, 1.0),
    ("pink, std 0.3", 0.3, 0.0, 1.0),
    ("pink, std 0.5", 0.5, 0.0, 1.0),
    ("pink, std 1.0", 1.0, 0.0, 1.0),
    ("red, std 0.1", 0.1, 0.0, 2.0),
    ("red, std 0.3", 0.3, 0.0, 2.0),
    ("red, std 0.5", 0.5, 0.0, 2.0),
)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--out", type=Path, default=OUT)
    args = parser.parse_args()
    torch.set_num_threads(1)
    cfg = load_config(CONFIG)
    info, n = ENVS[cfg.env.id], cfg.qdrl.n_actors
    env = make_vec(cfg.env.id, n)
    lines = [
        "| exploration noise | moved, mean (min-max) | at the bound | noise lag-1 correlation |",
        "|---|---|---|---|",
    ]
    for kind in RANDOM_KINDS:  # the warm-up's random actions, for comparison (no policy)
        moved, bound = [], []
        for seed in args.seeds:
            rng = np.random.default_rng(seed)
            actors = RandomActions(kind, rng, n, info.action_dim)
            ep = rollout(env, actors, rng, 0.0, cfg.td3.gamma)
            moved += ep.moved.tolist()
            bound.append(float(np.mean(np.abs(ep.actions) > SATURATED)))
        lines.append(
            f"| warm-up actions '{kind}' (no policy, no noise) | {np.mean(moved):.2f} "
            f"({min(moved):.2f}-{max(moved):.2f}) | {np.mean(bound):.1%} | – |"
        )
        print(lines[-1], flush=True)
    for label, std, rho, beta in SETTINGS:
        moved, bound, lag1 = [], [], []
        for seed in args.seeds:
            seeds = RunSeeds(seed)
            generator = torch.Generator().manual_seed(seeds.init)
            params = init_actor_params(
                n, info.obs_dim, info.action_dim, cfg.td3.actor_hidden, generator
            )
            actors = BatchedActors(params, info.obs_dim, info.action_dim, cfg.td3.actor_hidden)
            rng = np.random.default_rng(seed)
            ep = rollout(env, actors, rng, std, cfg.td3.gamma, rho, beta)
            moved += ep.moved.tolist()
            bound.append(float(np.mean(np.abs(ep.actions) > SATURATED)))
            # The noise is what the actions add to the policy's own output.
            obs = ep.obs.reshape(n, -1, info.obs_dim)
            own = np.stack([actors.act(obs[:, t]) for t in range(obs.shape[1])], axis=1)
            noise = ep.actions.reshape(n, -1, info.action_dim) - own
            lag1.append(float(np.mean(noise[:, 1:] * noise[:, :-1]) / np.mean(noise**2)))
        lines.append(
            f"| {label} | {np.mean(moved):.2f} ({min(moved):.2f}-{max(moved):.2f}) | "
            f"{np.mean(bound):.1%} | {np.mean(lag1):.2f} |"
        )
        print(lines[-1], flush=True)
    note = (
        f"\nThe qdray-ant preset's untrained actors (4 a seed, seeds {args.seeds}), one "
        "episode of 3,000 steps each, no gradient step; moved: the torso's distance from the "
        "first step to the last. `.venv/bin/python analysis/ant_noise.py`\n"
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(lines) + "\n" + note)


if __name__ == "__main__":
    main()
