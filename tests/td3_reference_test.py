"""TD3's smoothing noise, policy delay and target intervals against a reference of their own.

The learner (qdray/td3.py, its step in qdray/step.py) runs with the target smoothing noise on, a
policy delay of 2 and a critic target interval of 3, beside a plain per-actor TD3 written here
with ``torch.nn``: one network per actor and per twin critic, loops over actors and roles,
``torch.optim.Adam``, TD3's formulas as the TD3 paper writes them. Both take the same smoothing
draws (put into the learner through its one place of drawing them, ``_target_noise``) and the
same per-actor batches, over two generations; after every step their actors, actor targets,
critics, critic targets and reported losses must agree. Apart from the reference, the test says
by hand at which steps the targets and the actors move, from the documented rule: the delay
counts a generation's critic steps, the interval the learner's life's (qdray/td3.py's module
docstring). The tests of qdray/td3.py and qdray/step.py compare the step with the noise off
(tests/td3_test.py) or with itself (eager against compiled): here the noise's scale, its clip,
the clamp of the noisy action, which actor each draw belongs to, and the counters each have a
reference.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
from conftest import random_batches
from torch import nn

from qdray.td3 import (
    DIVERSITY,
    QUALITY,
    PopulationLearner,
    TD3Config,
    flatten_layers,
    init_actor_params,
)

OBS, ACT, HIDDEN, BATCH, N = 3, 2, (6, 5), 5, 4
KINDS = (QUALITY, DIVERSITY)
#: A large tau and learning rate: a target's move, and a step's, are far above float rounding.
GAMMA, TAU, LR = 0.99, 0.25, 1e-2
#: The smoothing noise's std and clip: the clip cuts about a fifth of the draws.
SIGMA, CLIP = 0.4, 0.5
DELAY, INTERVAL = 2, 3
#: Two generations, of 5 and 4 critic steps; the roles not grouped, and other in the second.
GENERATIONS = (
    (np.array([DIVERSITY, QUALITY, QUALITY, DIVERSITY]), 5),
    (np.array([QUALITY, DIVERSITY, QUALITY, DIVERSITY]), 4),
)
#: By hand: the interval counts the learner's critic steps 1..9 (targets move at 3, 6, 9); the
#: delay counts each generation's (steps 2, 4 of the first, 2, 4 of the second: 7 and 9).
CRITIC_TARGET_MOVES = [3, 6, 9]
ACTOR_MOVES = [2, 4, 7, 9]


def _mlp(sizes: list[int], tanh: bool) -> nn.Sequential:
    modules: list[nn.Module] = []
    for i, (fan_in, fan_out) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
        modules.append(nn.Linear(fan_in, fan_out))
        if i < len(sizes) - 2:
            modules.append(nn.ReLU())
    if tanh:
        modules.append(nn.Tanh())
    return nn.Sequential(*modules)


def _linears(net: nn.Sequential) -> list[nn.Linear]:
    return [m for m in net if isinstance(m, nn.Linear)]


def _actor_from_flat(flat: np.ndarray) -> nn.Sequential:
    """An actor from the archive's flat row ``[W1 (in, out) row-major, b1, W2, b2, ...]``, the
    layer computing ``x @ W + b`` (nn.Linear's weight is ``W^T``)."""
    net, offset = _mlp([OBS, *HIDDEN, ACT], tanh=True), 0
    with torch.no_grad():
        for linear in _linears(net):
            fan_out, fan_in = linear.weight.shape
            w = flat[offset : offset + fan_in * fan_out].reshape(fan_in, fan_out)
            offset += fan_in * fan_out
            linear.weight.copy_(torch.from_numpy(w.T.copy()))
            linear.bias.copy_(torch.from_numpy(flat[offset : offset + fan_out].copy()))
            offset += fan_out
    assert offset == flat.size
    return net


def _actor_flat(net: nn.Sequential) -> np.ndarray:
    return np.concatenate(
        [
            np.concatenate([m.weight.detach().numpy().T.ravel(), m.bias.detach().numpy()])
            for m in _linears(net)
        ]
    )


def _critics_from_stacks(layers: list[torch.Tensor]) -> list[nn.Sequential]:
    """The learner's stacked critics ``[W_obs (C, o, h1), W_act (C, a, h1), b1 (C, 1, h1), W2,
    b2, ...]`` as ``C`` separate ``(s, a) -> Q`` networks, in its order ``[k0.Q1, k0.Q2, k1.Q1,
    k1.Q2]``."""
    nets = []
    for c in range(layers[0].shape[0]):
        net = _mlp([OBS + ACT, *HIDDEN, 1], tanh=False)
        weights = [torch.cat([layers[0][c], layers[1][c]], 0)] + [w[c] for w in layers[3::2]]
        biases = [b[c, 0] for b in layers[2::2]]
        with torch.no_grad():
            for linear, w, b in zip(_linears(net), weights, biases, strict=True):
                linear.weight.copy_(w.T)
                linear.bias.copy_(b)
        nets.append(net)
    return nets


def _critic_stacks(nets: list[nn.Sequential]) -> list[torch.Tensor]:
    """:func:`_critics_from_stacks`'s inverse: the networks in the learner's layout."""
    per_net = [_linears(net) for net in nets]
    first = torch.stack([ls[0].weight.detach().T for ls in per_net])
    out = [
        first[:, :OBS],
        first[:, OBS:],
        torch.stack([ls[0].bias.detach()[None] for ls in per_net]),
    ]
    for j in range(1, len(per_net[0])):
        out.append(torch.stack([ls[j].weight.detach().T for ls in per_net]))
        out.append(torch.stack([ls[j].bias.detach()[None] for ls in per_net]))
    return out


def _soft_update(target: nn.Module, net: nn.Module) -> None:
    with torch.no_grad():
        for t, p in zip(target.parameters(), net.parameters(), strict=True):
            t.mul_(1 - TAU).add_(TAU * p)


class ReferenceTD3:
    """TD3 (Fujimoto et al. 2018) for a population whose actors of one role share that role's
    twin critics, one network per actor and per critic, written from the paper:

    - the target action ``a' = clip(pi'_i(s') + clip(sigma eps, -c, c), -1, 1)``, the target
      ``y = r + gamma (1 - done) min(Q'_1, Q'_2)(s', a')``, each actor on its own batch and with
      its own role's reward (quality: the env's reward, diversity: the novelty);
    - each role's twins regress on their actors' targets: for each twin the mean over the
      role's actors of the mean squared error on that actor's batch, twins summed; Adam;
    - the critic targets move by tau every ``INTERVAL`` critic steps of the learner's life;
    - every ``DELAY`` critic steps of the generation, each actor descends ``-mean Q_1(s,
      pi(s))`` of its role's updated twin 1, Adam (fresh each generation); its target moves.
    """

    def __init__(self, critic_layers: list[torch.Tensor]):
        self.critics = _critics_from_stacks(critic_layers)
        self.critic_targets = copy.deepcopy(self.critics)
        params = [p for net in self.critics for p in net.parameters()]
        self.critic_opt = torch.optim.Adam(params, lr=LR)
        self.total_steps = 0

    def set_generation(self, flats: np.ndarray, roles: np.ndarray) -> None:
        self.actors = [_actor_from_flat(f) for f in flats]
        self.actor_targets = copy.deepcopy(self.actors)
        self.roles = [int(r) for r in roles]
        params = [p for net in self.actors for p in net.parameters()]
        self.actor_opt = torch.optim.Adam(params, lr=LR)
        self.generation_steps = 0

    def twins(self, role: int) -> tuple[int, int]:
        slot = KINDS.index(role)
        return 2 * slot, 2 * slot + 1

    def step(self, batch: list[tuple[torch.Tensor, ...]], eps: torch.Tensor) -> dict[str, float]:
        """One step on ``batch[i]`` = actor i's ``(s, a, r, novelty, s', done)``, with the
        smoothing draws ``eps[i]`` ``(B, a)`` of actor i. Returns what the learner reports."""
        self.total_steps += 1
        self.generation_steps += 1
        out: dict[str, float] = {}
        with torch.no_grad():
            targets = []
            for i, (_, _, r, nov, s2, done) in enumerate(batch):
                smoothing = (SIGMA * eps[i]).clamp(-CLIP, CLIP)
                a2 = (self.actor_targets[i](s2) + smoothing).clamp(-1.0, 1.0)
                q1, q2 = (
                    self.critic_targets[c](torch.cat([s2, a2], 1))
                    for c in self.twins(self.roles[i])
                )
                reward = r if self.roles[i] == QUALITY else nov
                targets.append(reward + GAMMA * (~done).float() * torch.minimum(q1, q2).squeeze(1))
        total = 0.0
        for kind in KINDS:
            members = [i for i in range(N) if self.roles[i] == kind]
            loss, q_sum = 0.0, 0.0
            for c in self.twins(kind):
                errors = []
                for i in members:
                    s, a = batch[i][:2]
                    q = self.critics[c](torch.cat([s, a], 1)).squeeze(1)
                    errors.append(((q - targets[i]) ** 2).mean())
                    q_sum += q.detach().mean().item()
                loss = loss + torch.stack(errors).mean()
            total = total + loss
            out[f"critic_loss/{_name(kind)}"] = loss.item()
            out[f"q_mean/{_name(kind)}"] = q_sum / (2 * len(members))
        self.critic_opt.zero_grad()
        total.backward()
        self.critic_opt.step()
        if self.total_steps % INTERVAL == 0:
            for net, target in zip(self.critics, self.critic_targets, strict=True):
                _soft_update(target, net)
        actor_losses = {kind: [] for kind in KINDS}
        if self.generation_steps % DELAY == 0:
            losses = []
            for i, actor in enumerate(self.actors):
                s = batch[i][0]
                q1 = self.critics[self.twins(self.roles[i])[0]]
                losses.append(-q1(torch.cat([s, actor(s)], 1)).mean())
                actor_losses[self.roles[i]].append(losses[-1].item())
            self.actor_opt.zero_grad()
            torch.stack(losses).sum().backward()
            self.actor_opt.step()
            for actor, target in zip(self.actors, self.actor_targets, strict=True):
                _soft_update(target, actor)
        for kind, values in actor_losses.items():
            out[f"actor_loss/{_name(kind)}"] = float(np.mean(values)) if values else float("nan")
        return out


def _name(kind: int) -> str:
    return {QUALITY: "quality", DIVERSITY: "diversity"}[kind]


def _stack_order(roles: np.ndarray) -> np.ndarray:
    """The learner's row order, from its documented layout: the actors grouped by role, in the
    order of its kinds, each group in input order (row j holds input actor order[j])."""
    return np.argsort([KINDS.index(int(r)) for r in roles], kind="stable")


def _batches(rng: np.random.Generator) -> tuple[np.ndarray, ...]:
    """One step's per-actor batches, ``(1, N, B, ...)``, as ``PopulationLearner.update``
    takes them."""
    return random_batches(rng, (1, N, BATCH), OBS, ACT)


def _learner_actor_targets(learner: PopulationLearner, order: np.ndarray) -> np.ndarray:
    """The learner's actor targets as flat rows in input order."""
    flat = flatten_layers(learner._actor_target).numpy()
    out = np.empty_like(flat)
    out[order] = flat
    return out


def _close(got, want, what: str) -> None:
    torch.testing.assert_close(
        torch.as_tensor(got),
        torch.as_tensor(want),
        atol=5e-6,
        rtol=1e-5,
        msg=lambda m: f"{what}: {m}",
    )


@pytest.mark.parametrize("backend", ["eager", pytest.param("compile", marks=pytest.mark.slow)])
def test_td3_with_smoothing_noise_delay_and_target_interval_matches_a_plain_td3(backend):
    config = TD3Config(
        actor_hidden=HIDDEN,
        critic_hidden=HIDDEN,
        batch_size=BATCH,
        lr=LR,
        gamma=GAMMA,
        tau=TAU,
        policy_delay=DELAY,
        target_noise=SIGMA,
        target_noise_clip=CLIP,
        target_update_interval=INTERVAL,
    )
    learner = PopulationLearner(config, OBS, ACT, N, KINDS, seed=3, backend=backend)
    reference = ReferenceTD3(learner.state_dict()["critic"])
    rng = np.random.default_rng(11)
    # The draws of the step, per input actor; the learner gets them in its row order.
    shared: dict[str, torch.Tensor] = {}
    calls = []

    def draws(shape):
        calls.append(shape)
        return shared["stack_order"].clone()

    learner._target_noise = draws

    moves = {"critic_target": [], "actor": [], "actor_target": []}
    clipped, clamped = 0, 0
    step = 0
    for generation, (roles, steps) in enumerate(GENERATIONS):
        # Larger actors than nn.Linear's init: some target actions near +-1, so that the clamp
        # of the noisy action to [-1, 1] acts.
        params = 2.0 * init_actor_params(
            N, OBS, ACT, HIDDEN, torch.Generator().manual_seed(generation)
        )
        learner.set_generation(params, roles)
        reference.set_generation(params, roles)
        order = _stack_order(roles)
        for _ in range(steps):
            step += 1
            phase = _batches(rng)
            eps = torch.from_numpy(rng.standard_normal((N, BATCH, ACT)).astype(np.float32))
            shared["stack_order"] = eps[torch.from_numpy(order)]
            with torch.no_grad():
                pre = [
                    reference.actor_targets[i](torch.from_numpy(phase[4][0, i])) for i in range(N)
                ]
                smoothed = [p + (SIGMA * eps[i]).clamp(-CLIP, CLIP) for i, p in enumerate(pre)]
            clipped += int(((SIGMA * eps).abs() > CLIP).sum())
            clamped += sum(int((s.abs() > 1).sum()) for s in smoothed)

            before = learner.state_dict()
            actors_before = learner.actor_params()
            actor_targets_before = _learner_actor_targets(learner, order)
            got = learner.update(*phase)
            want = reference.step(
                [tuple(torch.from_numpy(x[0, i]) for x in phase) for i in range(N)], eps
            )
            after = learner.state_dict()

            # When each part moved, from the learner alone.
            assert not all(
                torch.equal(x, y) for x, y in zip(before["critic"], after["critic"], strict=True)
            ), f"step {step}: the critics did not move"
            if not all(
                torch.equal(x, y)
                for x, y in zip(before["critic_target"], after["critic_target"], strict=True)
            ):
                moves["critic_target"].append(step)
            if not np.array_equal(actors_before, learner.actor_params()):
                moves["actor"].append(step)
            if not np.array_equal(actor_targets_before, _learner_actor_targets(learner, order)):
                moves["actor_target"].append(step)

            # Against the reference, part by part.
            assert set(got) == set(want)
            for key, value in want.items():
                if np.isnan(value):
                    assert np.isnan(got[key]), f"step {step}: {key} {got[key]}, no actor step"
                else:
                    assert got[key] == pytest.approx(value, rel=1e-5, abs=5e-6), (
                        f"step {step}: {key}"
                    )
            _close(
                learner.actor_params(),
                np.stack([_actor_flat(a) for a in reference.actors]),
                f"step {step}: actors",
            )
            _close(
                _learner_actor_targets(learner, order),
                np.stack([_actor_flat(a) for a in reference.actor_targets]),
                f"step {step}: actor targets",
            )
            for key, nets in (
                ("critic", reference.critics),
                ("critic_target", reference.critic_targets),
            ):
                for j, (x, y) in enumerate(zip(after[key], _critic_stacks(nets), strict=True)):
                    _close(x, y, f"step {step}: {key} tensor {j}")

    assert calls == [(N, BATCH, ACT)] * step  # one draw a step, every step through the seam
    assert moves["critic_target"] == CRITIC_TARGET_MOVES
    assert moves["actor"] == ACTOR_MOVES
    assert moves["actor_target"] == ACTOR_MOVES
    # The draws were such that the noise's clip and the action's clamp both acted.
    assert clipped > 0.1 * step * N * BATCH * ACT and clamped > 0
