"""What a run's policies do: ``qdray policies CHECKPOINT``.

A run that does not learn needs a reason, and its metrics (scores, returns, the critic's values)
say only that nothing improved. This plays the policies a QD-TD3-family checkpoint holds (each
member of its current generation, and the archive member that ended nearest the goal) for one
noiseless episode each, beside two baselines, and reports per episode how far the agent moved,
its final distance to the goal, and how its actions sit in their box [-1, 1]: the mean ``|a|``,
the share of action coordinates at the bound (``|a| > 0.99``) and the spread of each coordinate
over the episode. A policy whose actions are pinned to the bound and constant over the episode
holds one pose (on ANT-MAZE the ant does not walk). With the replay buffer's spread of outcomes
(how far the experience the critics learn from ever got), this tells a policy that cannot move
from one that moves the wrong way.

The baselines: untrained policies (fresh actors, PyTorch's initialisation, seeded with the run's
seed: not the run's own first generation),
uniform random actions, and random actions at ±1 held for ``HOLD`` steps (what temporally
correlated exploration would try). Episodes are the environment's own (``gymnasium.make`` of
the run's ``env.id``), seeded 0, 1, ... in order.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from qdray.rollout import HOLD, SATURATED, RandomActions


@dataclass
class Episode:
    """One played episode of one policy."""

    who: str
    seed: int
    steps: int
    moved: float  # distance from the first outcome to the last
    outcome: tuple[float, ...]  # the final outcome
    score: float | None  # minus the final distance to the goal's centre (None: no goal)
    mean_abs_action: float
    saturated: float  # the share of action coordinates with |a| > SATURATED
    action_spread: float  # the std over the episode of each action coordinate, averaged


def play(act, env_id: str, seed: int, steps: int | None = None, who: str = "") -> Episode:
    """Plays one episode of ``act`` (observation -> action) in ``env_id``, seeded ``seed``, for
    ``steps`` steps (default: until the env ends it)."""
    import gymnasium

    import qdray.envs  # noqa: F401  (registers the mazes)
    from qdray.envs import ENVS

    env = gymnasium.make(env_id)
    try:
        obs, info = env.reset(seed=seed)
        first = np.asarray(info["outcome"], float)
        actions, t = [], 0
        while steps is None or t < steps:
            action = np.asarray(act(obs), np.float32)
            actions.append(action)
            obs, _, terminated, truncated, info = env.step(action)
            t += 1
            if terminated or truncated:
                break
    finally:
        env.close()
    last = np.asarray(info["outcome"], float)
    a = np.abs(np.stack(actions))
    scores = ENVS[env_id].scores(last[None]) if env_id in ENVS else None
    score = None if scores is None else float(scores[0])
    return Episode(
        who=who,
        seed=seed,
        steps=t,
        moved=float(np.linalg.norm(last - first)),
        outcome=tuple(float(x) for x in last),
        score=score,
        mean_abs_action=float(a.mean()),
        saturated=float((a > SATURATED).mean()),
        action_spread=float(np.stack(actions).std(axis=0).mean()),
    )


def _actor(params: np.ndarray, obs_dim: int, action_dim: int, hidden: tuple[int, ...]):
    from qdray.td3 import BatchedActors

    actors = BatchedActors(
        np.asarray(params, np.float32).reshape(1, -1), obs_dim, action_dim, hidden
    )
    return lambda obs: actors.act(np.asarray(obs, np.float32)[None])[0]


def report(checkpoint: str | Path, steps: int | None = None) -> dict[str, Any]:
    """The episodes of a checkpoint's policies and baselines, and its replay buffer's spread.

    Args:
        checkpoint: a checkpoint file or folder (as ``qdray resume`` takes).
        steps: steps an episode (default: the environment's episode length).

    Returns:
        ``{"env", "iteration", "env_steps", "gradient_steps", "episodes": [Episode as dict],
        "buffer": {...} or None}``; the buffer's ``outcome_spread`` is the range of each outcome
        coordinate over its transitions, ``saturated`` the share of its action coordinates at the
        bound.

    Raises:
        ValueError: a checkpoint of the ES family (no generation of TD3 actors).
    """
    import torch

    from qdray.checkpoint import load_checkpoint
    from qdray.config import load_config_text
    from qdray.envs import ENVS
    from qdray.td3 import init_actor_params

    saved = load_checkpoint(checkpoint)
    cfg = load_config_text(saved["config"])
    state = saved["state"]
    if "generation" not in state:
        raise ValueError(
            f"qdray policies: {checkpoint} is a checkpoint of {cfg.qdrl.variant}; only the TD3 "
            "family's (a generation of actors) can be played"
        )
    info = ENVS[cfg.env.id]
    hidden = tuple(cfg.td3.actor_hidden)
    dims = (info.obs_dim, info.action_dim, hidden)
    episodes: list[Episode] = []
    seed = 0

    def add(act, who: str) -> None:
        nonlocal seed
        episodes.append(play(act, cfg.env.id, seed, steps, who))
        seed += 1

    for i, params in enumerate(state["generation"]["params"]):
        add(_actor(params, *dims), f"generation member {i}")
    archive = state.get("archive", {}).get("archive")
    if archive is not None and len(archive["params"]):
        scores = info.scores(archive["outcomes"])
        best = int(np.argmax(archive["quality"] if scores is None else scores))
        add(
            _actor(archive["params"][best], *dims), f"archive best (id {int(archive['ids'][best])})"
        )
    generator = torch.Generator().manual_seed(cfg.seed)
    add(_actor(init_actor_params(1, *dims, generator)[0], *dims), "untrained")
    rng = np.random.default_rng(cfg.seed)
    for kind, who in (
        ("uniform", "uniform random actions"),
        ("held", f"random ±1, held {HOLD} steps"),
    ):
        random = RandomActions(kind, rng, 1, info.action_dim)
        add(lambda obs, random=random: random.act(obs[None])[0], who)

    counters = state["counters"]
    buffer = None
    replay = state.get("learner", {}).get("buffer")
    if replay is not None:
        filled = min(int(counters["env_steps"]), len(replay["obs"]))
        if filled:
            outcomes = np.asarray(replay["outcomes"][:filled], float)
            actions = np.abs(np.asarray(replay["actions"][:filled], float))
            buffer = {
                "transitions": filled,
                "outcome_spread": [float(x) for x in np.ptp(outcomes, axis=0)],
                "mean_abs_action": float(actions.mean()),
                "saturated": float((actions > SATURATED).mean()),
            }
    return {
        "env": cfg.env.id,
        "variant": cfg.qdrl.variant,
        "iteration": int(counters["iteration"]),
        "env_steps": int(counters["env_steps"]),
        "gradient_steps": int(counters["gradient_steps"]),
        "episodes": [asdict(e) for e in episodes],
        "buffer": buffer,
        "slope_agreement": slope_agreement(cfg, state),
    }


#: buffer states the critic's slope is read at (slope_agreement)
SLOPE_STATES = 2048


def slope_agreement(cfg, state: dict[str, Any], states: int = SLOPE_STATES) -> list[float] | None:
    """The sign agreement across states of each generation member's critic slope ``dQ_1/da``
    at its own actions (:func:`qdray.td3.sign_agreement`), at ``states`` states drawn from the
    checkpoint's replay buffer (seeded: the same states each time), in generation order. None
    for a checkpoint without critics or buffer (no gradient step yet, or the ES family)."""
    from qdray.td3 import PopulationLearner, sign_agreement

    learner_state = state.get("learner", {})
    replay = learner_state.get("buffer")
    if "learner" not in learner_state or replay is None or not len(replay["obs"]):
        return None
    from qdray.envs import ENVS

    info = ENVS[cfg.env.id]
    saved = learner_state["learner"]
    learner = PopulationLearner(
        cfg.td3, info.obs_dim, info.action_dim, cfg.qdrl.n_actors, tuple(saved["kinds"]), 0
    )
    learner.load_state_dict(saved)
    generation = state["generation"]
    learner.set_generation(np.asarray(generation["params"]), np.asarray(generation["roles"]))
    rows = np.random.default_rng(0).integers(0, len(replay["obs"]), states)
    grads = learner.action_gradients(np.asarray(replay["obs"])[rows])
    return [float(x) for x in sign_agreement(grads)]


def format_report(rep: dict[str, Any]) -> list[str]:
    """The report as the lines ``qdray policies`` prints."""
    lines = [
        f"{rep['variant']} on {rep['env']}: iteration {rep['iteration']}, "
        f"{rep['env_steps']:,} env steps, {rep['gradient_steps']:,} gradient steps",
        f"{'policy':<28} {'moved':>8} {'score':>8} {'mean |a|':>9} {'at bound':>9} {'a spread':>9}",
    ]
    for e in rep["episodes"]:
        score = "-" if e["score"] is None else f"{e['score']:.2f}"
        lines.append(
            f"{e['who']:<28} {e['moved']:>8.3f} {score:>8} {e['mean_abs_action']:>9.3f} "
            f"{e['saturated']:>9.1%} {e['action_spread']:>9.3f}"
        )
    buf = rep["buffer"]
    if buf is not None:
        spread = " x ".join(f"{s:.2f}" for s in buf["outcome_spread"])
        lines.append(
            f"replay buffer: {buf['transitions']:,} transitions, outcomes spread over {spread}, "
            f"mean |a| {buf['mean_abs_action']:.3f}, {buf['saturated']:.1%} at the bound"
        )
    agreement = rep.get("slope_agreement")
    if agreement is not None:
        lines.append(
            "the critic's slope dQ/da at each member's actions, sign agreement over "
            f"{SLOPE_STATES} buffer states (1: the same push at every state, 0: none): "
            + ", ".join(f"{x:.2f}" for x in agreement)
        )
    lines.append(
        "moved: distance from the first outcome to the last; score: minus the final distance to "
        f"the goal; at bound: the share of action coordinates with |a| > {SATURATED}; a spread: "
        "the std over the episode of each action coordinate, averaged"
    )
    return lines
