"""How fast Q-TD3's ANT-MAZE actors saturate, with and without the changes tried against it.

A diagnostic, not a run: it builds the learner and one evaluator of
``experiments/ant_maze/qdray-ant-q-td3.toml`` in this process, fills the replay buffer with one
iteration's episodes (the untrained actors', or uniform random actions', or random +-1 torques
held 20 steps), then trains the same four actors for six generations of the preset's gradient
steps each, with no selection in between, and after each generation plays them once and prints
the share of their action coordinates at the bound (|a| > 0.99), how far each ant moved and the
critic's mean Q. The question it answers: does the pinning of docs/results.md ("The rows")
follow from the first data the critic sees, the size of its values, or the learning rate?

    .venv/bin/python analysis/ant_pinning.py                        # the preset as it is
    .venv/bin/python analysis/ant_pinning.py --first uniform        # uniform random first data
    .venv/bin/python analysis/ant_pinning.py --reward-shift 60      # rewards near 0, not -60
    .venv/bin/python analysis/ant_pinning.py --set td3.lr=3e-5      # any config override

About 75 s on two cores; seed 0, the preset's tuning seed.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from qdray.config import load_config
from qdray.envs import ENVS, make_vec
from qdray.loop import Evaluator, Learner, RunSeeds, _roles_for
from qdray.rollout import RANDOM_KINDS, SATURATED, RandomActions, rollout
from qdray.td3 import init_actor_params

CONFIG = "experiments/ant_maze/qdray-ant-q-td3.toml"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--first", choices=["policy", *RANDOM_KINDS], default="policy")
    parser.add_argument("--reward-shift", type=float, default=0.0)
    parser.add_argument("--generations", type=int, default=6)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = parser.parse_args()

    cfg = load_config(CONFIG, args.set)
    seeds, info = RunSeeds(args.seed), ENVS[cfg.env.id]
    n = cfg.qdrl.n_actors
    learner = Learner(cfg, seeds)
    evaluator = Evaluator(cfg, n, seeds.rollout(1)[0])
    generator = torch.Generator().manual_seed(seeds.init)
    params = init_actor_params(n, info.obs_dim, info.action_dim, cfg.td3.actor_hidden, generator)
    roles = _roles_for(cfg)

    def store(episodes) -> None:
        episodes.rewards = episodes.rewards + args.reward_shift
        learner.add(episodes)

    if args.first == "policy":
        store(evaluator.evaluate(params)[0])
    else:
        rng = np.random.default_rng(args.seed)
        env = make_vec(cfg.env.id, n, **info.make_kwargs(cfg.env))
        store(
            rollout(
                env, RandomActions(args.first, rng, n, info.action_dim), rng, 0.0, cfg.td3.gamma
            )
        )
    steps = int(len(learner.buffer) * cfg.qdrl.gradient_steps_ratio)
    print(f"first data: {args.first}, reward shift {args.reward_shift}, overrides {args.set}")
    for generation in range(1, args.generations + 1):
        started = time.perf_counter()
        params, losses = learner.update(params, roles, steps, np.zeros((0, info.outcome_dim)))
        transitions, scored, _ = evaluator.evaluate(params)
        store(transitions)
        at_bound = float(np.mean(np.abs(scored.actions) > SATURATED))
        print(
            f"generation {generation}: at the bound {at_bound:.2f}, "
            f"moved {np.array2string(scored.moved, precision=2)}, "
            f"mean Q {losses['q_mean/quality']:.1f}, {time.perf_counter() - started:.1f} s",
            flush=True,
        )


if __name__ == "__main__":
    main()
