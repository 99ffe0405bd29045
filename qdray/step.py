"""One population gradient step of TD3 with shared critics, written as formulas.

The step (QD-RL eq. 1 and 2 with TD3's twins, delay and target smoothing) is plain tensor code:
the forward passes of the stacked networks keep their activations, and the gradients are the
networks' backward passes written out by hand (the networks are fixed MLPs: ReLU hidden layers,
a tanh actor output, a linear critic output), so no autograd graph is built. Adam and the soft
target updates follow in the same function. Written this way the step is one function of
tensors, which runs as it is (the eager path) or compiled whole by ``torch.compile`` with
``fullgraph=True`` (the fast path, :mod:`qdray.td3`'s ``learner_backend``) or captured into a
CUDA graph: the three compute the same formulas, so a change to TD3's update is made here once.

The shapes and the layout of the stacks are those of :mod:`qdray.td3`: ``n`` actors grouped by
role, ``K`` kinds of ``n_k`` actors each, ``C = 2K`` critics ``[k0.Q1, k0.Q2, k1.Q1, ...]``, a
critic's first layer split into an observation part, an action part and a bias. Each network's
tensors are views of one flat buffer (``split``), which is what Adam and the target updates act
on; the step takes the flat buffers and mutates them in place.

What the step computes, in order (as the autograd learner before it did, and as tests check
against a plain per-actor TD3 written with ``torch.nn``):

1. target actions ``a' = clip(pi'(s') + clip(noise), -1, 1)``, with the smoothing noise drawn by
   the caller (a compiled graph takes no generator), and the clipped double-Q target
   ``y = r + gamma (1 - terminated) min(Q'_1, Q'_2)``;
2. each kind's twin critics regress on their actors' targets: the loss is the mean over the
   kind's actors and the batch of the squared errors, twins summed; its gradient, by hand;
3. Adam on the critics' flat buffer; the critic targets move by ``tau`` (when due);
4. (every ``policy_delay`` critic steps) each actor's loss ``-mean_b Q_1(s, pi(s))`` against the
   updated twin 1 of its role, summed over actors (so each gets its own TD3 gradient), its
   gradient through Q_1 to the actions and back through the actor; Adam; actor targets move.
   With ``td3.saturation_penalty`` (qdray's knob, off by default) each actor's loss also pays
   for pre-tanh outputs beyond ``td3.saturation_bound`` (:func:`saturation_penalty`).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, replace
from typing import NamedTuple

import torch
from torch import Tensor

#: torch's fused Adam kernel (CPU since torch 2.4, CUDA), called directly by the eager path; a
#: compiled or captured step computes the same update with the formulas of :func:`adam_`.
FUSED_ADAM = getattr(torch, "_fused_adam_", None)


@dataclass(frozen=True)
class StepSpec:
    """What a step's shapes and constants are: fixed for a learner's life, so a compiled step
    specialises on them once.

    ``critic_shapes`` and ``actor_shapes`` are the shapes of the stacked tensors in their flat
    buffers' order.
    """

    n_kinds: int
    actors_per_kind: int
    obs_dim: int
    action_dim: int
    critic_shapes: tuple[tuple[int, ...], ...]
    actor_shapes: tuple[tuple[int, ...], ...]
    gamma: float
    tau: float
    lr: float  # the critics' Adam step (and the actors' unless actor_lr says otherwise)
    target_noise: float
    target_noise_clip: float
    use_target_actor: bool
    betas: tuple[float, float] = (0.9, 0.999)
    eps: float = 1e-8
    #: the actor's saturation penalty (:func:`saturation_penalty`): its weight (0: none) and
    #: the |pre-tanh output| it starts at
    saturation_penalty: float = 0.0
    saturation_bound: float = 2.0
    #: the actors' Adam step; None: lr (Table 3 has one rate for both)
    actor_lr: float | None = None
    #: the eager path steps Adam with torch's fused kernel, a compiled or captured one with the
    #: formulas (the kernel cannot be traced); both are torch's Adam
    fused_adam: bool = True


class Flags(NamedTuple):
    """What varies from step to step: a compiled step has one graph for each combination used."""

    per_actor: bool  # one batch per actor (Algorithm 2), else one shared by all
    with_actor: bool  # the delayed actor step follows the critic step
    update_critic_target: bool  # the critic targets move (TD3's target_update_interval)


def split(flat: Tensor, shapes: tuple[tuple[int, ...], ...]) -> list[Tensor]:
    """Views of a flat buffer in the given shapes, laid out one after the other."""
    out, offset = [], 0
    for shape in shapes:
        size = 1
        for d in shape:
            size *= d
        out.append(flat[offset : offset + size].view(shape))
        offset += size
    return out


def _flat(tensors: list[Tensor]) -> Tensor:
    return torch.cat([t.reshape(-1) for t in tensors])


# --- losses (pure functions) -----------------------------------------------------------------


def critic_targets(
    reward: Tensor, terminated: Tensor, q1_next: Tensor, q2_next: Tensor, gamma: float
) -> Tensor:
    """TD3's clipped double-Q target ``y = r + gamma (1 - terminated) min(Q'_1, Q'_2)`` (eq. 4).

    Args:
        reward: ``(..., B)``, broadcastable against the q's (e.g. ``(K, 1, B)``).
        terminated: ``(..., B)`` bool, true where s' is terminal (a time-limit truncation is
            not), broadcastable against the q's.
        q1_next: ``(..., B)``, target twin 1 at ``(s', a')``.
        q2_next: ``(..., B)``, target twin 2 at ``(s', a')``.
        gamma: discount factor.

    Returns:
        ``(..., B)`` regression targets.
    """
    bootstrap = torch.minimum(q1_next, q2_next).masked_fill(terminated, 0.0)
    return reward + gamma * bootstrap


def critic_loss(q_pred: Tensor, targets: Tensor) -> Tensor:
    """Eq. 1 (twins summed, eq. 3): ``sum_j mean_{i, b} (Q_j(s_ib, a_ib) - y_ib)^2``.

    A critic shared by ``M`` actors regresses on the ``M`` actors' targets, each built from that
    actor's target action (eq. 1 sums over those actors; the mean keeps the scale of one TD3
    agent's loss). With per-actor batches actor ``i``'s targets belong to its own transitions
    ``(s_ib, a_ib)`` (``P = M`` predictions); with a shared batch every actor's targets belong to
    the same ``(s_b, a_b)`` and the one prediction there is broadcast (``P = 1``).

    Args:
        q_pred: ``(..., T, P, B)``, the ``T`` twins' predictions at the batches' ``(s, a)``,
            ``P`` = 1 (one shared batch) or ``M`` (one batch per actor).
        targets: ``(..., M, B)``, one row of targets per actor of the critic's kind.

    Returns:
        ``(...)``, one loss per critic kind.
    """
    return critic_errors(q_pred, targets).square().mean(dim=(-2, -1)).sum(dim=-1)


def critic_errors(q_pred: Tensor, targets: Tensor) -> Tensor:
    """``q_pred (..., T, P, B) - targets (..., M, B)`` -> ``(..., T, M, B)``, the errors whose
    mean square :func:`critic_loss` is."""
    return q_pred - targets.unsqueeze(-3)


def actor_loss(q_of_policy: Tensor) -> Tensor:
    """Eq. 5 per actor, averaged over the batch: ``-mean_b Q_1(s_b, pi(s_b))``.

    Args:
        q_of_policy: ``(..., B)``, the first twin of the actor's role at ``(s, pi(s))``.

    Returns:
        ``(...)``, one loss per actor.
    """
    return -q_of_policy.mean(dim=-1)


def saturation_penalty(pre_tanh: Tensor, weight: float, bound: float) -> tuple[Tensor, Tensor]:
    """qdray's penalty on an actor's tanh saturating (``td3.saturation_penalty``), added to its
    loss: ``weight mean_b sum_j max(0, |u_bj| - bound)^2`` over its pre-tanh outputs ``u``.

    Without it (TD3, the paper) an actor whose critic slopes one way for long drives its
    outputs deep into the tanh's flat tails, where ``tanh'(u) = 1 - a^2`` passes back almost
    no gradient: the actions stay at the bound whatever the critic learns later. The penalty's
    own gradient does not pass through the tanh, so it pulls ``u`` back however deep it is.

    Args:
        pre_tanh: ``(..., B, a)``, the output layer before its tanh.
        weight: the penalty's weight.
        bound: where it starts.

    Returns:
        ``(...)`` the penalty per actor, and its gradient to ``pre_tanh`` (same shape).
    """
    excess = (pre_tanh.abs() - bound).clamp(min=0.0)
    batch = pre_tanh.shape[-2]
    penalty = weight * excess.square().sum(dim=-1).mean(dim=-1)
    grad = (2.0 * weight / batch) * excess * pre_tanh.sign()
    return penalty, grad


# --- networks: forward with saved activations, backward by hand -----------------------------

#: Products with an inner size (or, for a weight's gradient, an outer size) up to this many are
#: written as broadcast multiply-adds when the step is compiled: a matrix product of 2-4 columns
#: (POINT-MAZE's first layers) costs a pass over its output like any product, and as multiply-adds
#: it fuses into the bias and ReLU around it (docs/benchmarks.md). Eagerly, products.
SMALL_K = 8


def _mm(x: Tensor, w: Tensor) -> Tensor:
    """``x (C, R, k) @ w (C, k, h)``; as ``k`` multiply-adds when compiled and ``k`` is small."""
    k = x.shape[-1]
    if k > SMALL_K or not torch.compiler.is_compiling():
        return torch.bmm(x, w)
    out = x[..., 0:1] * w[:, 0:1]
    for j in range(1, k):
        out = out + x[..., j : j + 1] * w[:, j : j + 1]
    return out


def _affine(x: Tensor, w: Tensor, b: Tensor) -> Tensor:
    """``x @ w + b``: compiled, a product (or multiply-adds) whose bias the compiler fuses into
    what follows; eagerly one ``baddbmm``, which writes the output once."""
    if torch.compiler.is_compiling():
        return _mm(x, w) + b
    return torch.baddbmm(b, x, w)


def _relu_grad(g: Tensor, x: Tensor) -> Tensor:
    """``g`` where the ReLU's output ``x`` is positive, else 0 (autograd's own ReLU backward,
    one pass)."""
    return torch.ops.aten.threshold_backward(g, x, 0.0)


#: From how many activations the eager value head takes one matrix-vector product per critic:
#: as a batched product of one row it ran at a third of the memory's speed on ANT-MAZE's
#: shapes (4 critics of 2,560 rows, width 256), and on POINT-MAZE's the per-critic calls cost
#: more than they save (docs/benchmarks.md). Compiled, the value head is a fused dot product.
LARGE = 1 << 20


def _tmm(x: Tensor, g: Tensor) -> Tensor:
    """``x^T (C, k, R) @ g (C, R, h)``, a weight's gradient; as ``k`` reductions over the rows
    when compiled and ``k`` is small."""
    k = x.shape[-1]
    if k > SMALL_K or not torch.compiler.is_compiling():
        return torch.bmm(x.transpose(1, 2), g)
    return torch.stack([(x[..., j : j + 1] * g).sum(dim=1) for j in range(k)], dim=1)


def actor_forward(
    layers: list[Tensor], obs: Tensor, pre_tanh: list[Tensor] | None = None
) -> tuple[Tensor, list[Tensor]]:
    """``n`` stacked actors on ``obs (n, B, o)`` -> actions ``(n, B, a)`` in [-1, 1] and the
    inputs of every layer ``[obs, h1, ..., h_{L-1}]`` (for :func:`actor_grads`). Given a list
    ``pre_tanh``, the output layer's values before the tanh are appended to it."""
    inputs, h = [], obs
    last = len(layers) - 2
    for i in range(0, len(layers), 2):
        inputs.append(h)
        h = _affine(h, layers[i], layers[i + 1])
        if i < last:
            h = h.relu_()
        elif pre_tanh is None:
            h = h.tanh_()
        else:
            pre_tanh.append(h)
            h = torch.tanh(h)
    return h, inputs


def actor_grads(
    layers: list[Tensor],
    inputs: list[Tensor],
    out: Tensor,
    grad_out: Tensor,
    grad_pre_tanh: Tensor | None = None,
) -> list[Tensor]:
    """Gradients of the actors' weights and biases, given the loss's gradient to their actions
    ``grad_out (n, B, a)`` and :func:`actor_forward`'s ``out`` and ``inputs``; plus, if given,
    a gradient straight to the output layer's values before the tanh (a penalty on them)."""
    grads: list[Tensor] = [None] * len(layers)  # type: ignore[list-item]
    g = grad_out * (1.0 - out * out)  # tanh'
    if grad_pre_tanh is not None:
        g = g + grad_pre_tanh
    for i in range(len(layers) - 2, -1, -2):
        x = inputs[i // 2]
        grads[i] = _tmm(x, g)
        grads[i + 1] = g.sum(dim=1, keepdim=True)
        if i:
            g = _relu_grad(_mm(g, layers[i].transpose(1, 2)), x)  # the layer below's ReLU
    return grads


def _value_head(h: Tensor, w: Tensor, b: Tensor) -> Tensor:
    """The critics' output layer ``h (C, R, k) @ w (C, k, 1) + b`` -> ``(C, R)``, written with
    the one-row operand first (``w^T h^T``): as a batched product of one column it ran slowly
    on both mazes' shapes (docs/benchmarks.md)."""
    if not torch.compiler.is_compiling() and h.numel() >= LARGE:
        out = h.new_empty(h.shape[:2])
        for c in range(h.shape[0]):
            torch.addmv(b[c, 0], h[c], w[c, :, 0], out=out[c])
        return out
    return _affine(w.transpose(1, 2), h.transpose(1, 2), b).squeeze(1)


def critic_input(obs: Tensor, actions: Tensor) -> Tensor:
    """``[s, a]`` rows ``(C, R, o + a)``, the input of a critic's first layer with one action
    set per state (what :func:`critic_forward` and :func:`critic_grads` take as ``x``)."""
    return torch.cat([obs.expand(*actions.shape[:-1], obs.shape[-1]), actions], dim=-1)


def critic_forward(
    layers: list[Tensor], x: Tensor, actions: Tensor | None = None, m: int = 1
) -> tuple[Tensor, list[Tensor]]:
    """``C`` stacked critics -> Q ``(C, m R)`` and each hidden layer's output ``[h1, ...]``.

    Args:
        layers: ``[W_obs (C, o, h1), W_act (C, a, h1), b1 (C, 1, h1), W2, b2, ..., WL (C, hL, 1),
            bL (C, 1, 1)]``.
        x: with ``actions`` None, the first layer's input ``[s, a]`` (:func:`critic_input`),
            ``(C, R, o + a)``: one product with ``[W_obs; W_act]``. Else the states ``(C, R, o)``,
            judged with ``m`` action sets each.
        actions: ``(C, m R, a)``, ``m`` action sets at each state, set-major: ``s @ W_obs`` is
            computed once and shared by the sets (the shared batch's target and actor losses).
    """
    if actions is None:
        h = _affine(x, torch.cat([layers[0], layers[1]], dim=1), layers[2])
    else:
        h = _affine(x, layers[0], layers[2])  # (C, R, h1)
        if m > 1:
            c, rows, width = h.shape
            h = h.unsqueeze(1).expand(c, m, rows, width).reshape(c, m * rows, width)
        h = h + _mm(actions, layers[1])
    h = h.relu_()
    hidden = [h]
    for i in range(3, len(layers) - 2, 2):
        h = _affine(h, layers[i], layers[i + 1]).relu_()
        hidden.append(h)
    return _value_head(h, layers[-2], layers[-1]), hidden


def _critic_backward(layers: list[Tensor], hidden: list[Tensor], grad_q: Tensor, weights: bool):
    """Backward through the critics from ``grad_q (C, R)`` down to the first layer's
    pre-activation: that gradient ``(C, R, h1)`` and, with ``weights``, the gradients of every
    layer after the first (``None`` for the first layer's three)."""
    grads: list[Tensor | None] = [None] * len(layers)
    x = hidden[-1]
    if weights:
        if not torch.compiler.is_compiling() and x.numel() >= LARGE:
            grads[-2] = x.new_empty(layers[-2].shape)
            for c in range(x.shape[0]):
                torch.mv(x[c].t(), grad_q[c], out=grads[-2][c, :, 0])
        else:
            grads[-2] = torch.bmm(grad_q.unsqueeze(1), x).transpose(1, 2)
        grads[-1] = grad_q.sum(dim=1).view(-1, 1, 1)
    # (C, R, hL): the value head's input gradient, an outer product, through the ReLU
    g = _relu_grad(grad_q.unsqueeze(2) * layers[-2].transpose(1, 2), x)
    for j, i in enumerate(range(len(layers) - 4, 2, -2)):
        x = hidden[-2 - j]
        if weights:
            grads[i] = torch.bmm(x.transpose(1, 2), g)
            grads[i + 1] = g.sum(dim=1, keepdim=True)
        g = _relu_grad(torch.bmm(g, layers[i].transpose(1, 2)), x)
    return g, grads


def critic_grads(
    layers: list[Tensor], x: Tensor, hidden: list[Tensor], grad_q: Tensor
) -> list[Tensor]:
    """Gradients of every critic weight and bias from the loss's gradient to the Q-values
    ``grad_q (C, R)``, given the first layer's input ``x = [s, a]`` and :func:`critic_forward`'s
    ``hidden``."""
    g, grads = _critic_backward(layers, hidden, grad_q, weights=True)
    first = _tmm(x, g)  # (C, o + a, h1): [W_obs; W_act]'s gradient
    obs_dim = layers[0].shape[1]
    grads[0], grads[1] = first[:, :obs_dim], first[:, obs_dim:]
    grads[2] = g.sum(dim=1, keepdim=True)
    return grads  # type: ignore[return-value]


def critic_action_grad(layers: list[Tensor], hidden: list[Tensor], grad_q: Tensor) -> Tensor:
    """The gradient to the actions ``(C, R, a)`` from ``grad_q (C, R)`` (no weight gradients)."""
    g, _ = _critic_backward(layers, hidden, grad_q, weights=False)
    return torch.bmm(g, layers[1].transpose(1, 2))  # (C, R, a): a contraction over h1


# --- Adam and the targets -------------------------------------------------------------------


def adam_(
    param: Tensor,
    grad: Tensor,
    exp_avg: Tensor,
    exp_avg_sq: Tensor,
    step: Tensor,
    spec: StepSpec,
    lr: float | None = None,
) -> None:
    """torch's Adam (no weight decay, no amsgrad) on one flat tensor, in place; ``step`` is the
    0-d float step count, incremented first as torch does; ``lr``: its step size (None:
    ``spec.lr``).

    Eagerly, with ``spec.fused_adam``, torch's fused kernel; otherwise the same update written
    out (what a compiled step runs: ``m <- m + (1 - b1)(g - m)``, ``v <- b2 v + (1 - b2) g^2``,
    ``p <- p - lr / (1 - b1^t) m / (sqrt(v) / sqrt(1 - b2^t) + eps)``), equal to the kernel up
    to float rounding (tested).
    """
    beta1, beta2 = spec.betas
    lr = spec.lr if lr is None else lr
    step.add_(1)
    if spec.fused_adam and FUSED_ADAM is not None and not torch.compiler.is_compiling():
        FUSED_ADAM(
            [param],
            [grad],
            [exp_avg],
            [exp_avg_sq],
            [],
            [step],
            amsgrad=False,
            lr=lr,
            beta1=beta1,
            beta2=beta2,
            weight_decay=0.0,
            eps=spec.eps,
            maximize=False,
        )
        return
    exp_avg.lerp_(grad, 1 - beta1)
    exp_avg_sq.mul_(beta2).addcmul_(grad, grad, value=1 - beta2)
    bias1 = 1 - torch.pow(beta1, step)
    bias2_sqrt = (1 - torch.pow(beta2, step)).sqrt()
    denom = exp_avg_sq.sqrt().div_(bias2_sqrt).add_(spec.eps)
    param.sub_(exp_avg / denom * (lr / bias1))


# --- the step -------------------------------------------------------------------------------


def _per_critic(x: Tensor, n_kinds: int) -> Tensor:
    """Per-actor rows ``(n, B, d)`` -> ``(2K, n_k B, d)``: each kind's twins both get the rows
    of that kind's actors (the stacks are grouped by role)."""
    rows = x.reshape(n_kinds, 1, -1, x.shape[-1])
    return rows.expand(n_kinds, 2, rows.shape[2], x.shape[-1]).reshape(
        2 * n_kinds, rows.shape[2], x.shape[-1]
    )


def population_step(
    spec: StepSpec,
    flags: Flags,
    critic: tuple[Tensor, Tensor, Tensor, Tensor],
    critic_target: Tensor,
    actor: tuple[Tensor, Tensor, Tensor, Tensor],
    actor_target: Tensor | None,
    obs: Tensor,
    actions: Tensor,
    reward: Tensor,
    next_obs: Tensor,
    terminated: Tensor,
    noise: Tensor | None,
) -> Tensor:
    """One gradient step of every critic and (``flags.with_actor``) every actor, in place:
    :func:`critic_update`, then :func:`actor_update`.

    Args:
        spec: the learner's shapes and constants.
        flags: the batch mode, whether the delayed actor step follows, whether the critic
            targets move.
        critic: the critics' flat ``(parameters, Adam exp_avg, exp_avg_sq, step)``.
        critic_target: the critic targets' flat buffer.
        actor: the generation's flat ``(parameters, exp_avg, exp_avg_sq, step)``.
        actor_target: the actor targets' flat buffer (None without target actors).
        obs, actions, next_obs: ``(n, B, ·)`` per actor (role-grouped rows), or ``(B, ·)``.
        reward: ``(K, n_k, B)`` per actor, each actor's own role's reward, or ``(K, 1, B)``.
        terminated: ``(n, B)`` or ``(B,)`` bool.
        noise: ``(n, B, a)`` standard normal draws for the target smoothing, or None.

    Returns:
        ``(3, K)``: each kind's critic loss, mean Q at the batches' ``(s, a)`` and mean actor
        loss (zeros without the actor step).
    """
    stats = critic_update(
        spec,
        flags,
        critic,
        critic_target,
        actor[0],
        actor_target,
        obs,
        actions,
        reward,
        next_obs,
        terminated,
        noise,
    )
    if not flags.with_actor:
        return torch.cat([stats, torch.zeros_like(stats[:1])])
    losses = actor_update(spec, flags, critic[0], actor, actor_target, obs)
    return torch.cat([stats, losses.unsqueeze(0)])


def critic_update(
    spec: StepSpec,
    flags: Flags,
    critic: tuple[Tensor, Tensor, Tensor, Tensor],
    critic_target: Tensor,
    actor_flat: Tensor,
    actor_target: Tensor | None,
    obs: Tensor,
    actions: Tensor,
    reward: Tensor,
    next_obs: Tensor,
    terminated: Tensor,
    noise: Tensor | None,
) -> Tensor:
    """Steps 1-3: the critics' targets, loss, gradient, Adam and target update (arguments as
    :func:`population_step`'s; ``actor_flat`` the actors' parameters). Returns ``(2, K)``: the
    critic loss and mean Q of each kind."""
    n_kinds, n_k, a_dim = spec.n_kinds, spec.actors_per_kind, spec.action_dim
    per_actor = flags.per_actor
    batch = obs.shape[-2]
    n = n_kinds * n_k
    critic_layers = split(critic[0], spec.critic_shapes)
    actor_layers = split(actor_flat, spec.actor_shapes)

    # 1. targets
    target_actor_layers = (
        split(actor_target, spec.actor_shapes) if spec.use_target_actor else actor_layers
    )
    next_in = next_obs if per_actor else next_obs.expand(n, batch, spec.obs_dim)
    next_actions, _ = actor_forward(target_actor_layers, next_in)  # (n, B, a)
    if noise is not None:
        smoothing = (noise * spec.target_noise).clamp(
            -spec.target_noise_clip, spec.target_noise_clip
        )
        next_actions = (next_actions + smoothing).clamp(-1.0, 1.0)
    target_layers = split(critic_target, spec.critic_shapes)
    if per_actor:
        x_next = critic_input(_per_critic(next_obs, n_kinds), _per_critic(next_actions, n_kinds))
        q_next, _ = critic_forward(target_layers, x_next)
        done = terminated.view(n_kinds, n_k, batch)
    else:
        # Kind k's twins both judge the target actions of kind k's actors at the shared s'.
        per_critic = (
            next_actions.view(n_kinds, 1, n_k * batch, a_dim)
            .expand(n_kinds, 2, n_k * batch, a_dim)
            .reshape(2 * n_kinds, n_k * batch, a_dim)
        )
        shared_next = next_obs.unsqueeze(0).expand(2 * n_kinds, batch, spec.obs_dim)
        q_next, _ = critic_forward(target_layers, shared_next, per_critic, m=n_k)
        done = terminated
    q_next = q_next.view(n_kinds, 2, n_k, batch)
    targets = critic_targets(reward, done, q_next[:, 0], q_next[:, 1], spec.gamma)  # (K, n_k, B)

    # 2. the critics' loss and its gradient
    if per_actor:
        x = critic_input(_per_critic(obs, n_kinds), _per_critic(actions, n_kinds))
    else:
        x = critic_input(obs, actions).unsqueeze(0).expand(2 * n_kinds, batch, -1)
    q, hidden = critic_forward(critic_layers, x)
    q = q.view(n_kinds, 2, -1, batch)  # (K, 2, n_k, B), or (K, 2, 1, B) with a shared batch
    err = critic_errors(q, targets)  # (K, 2, n_k, B): a shared prediction against n_k targets
    losses = err.square().mean(dim=(2, 3)).sum(dim=1)  # critic_loss
    grad_q = err * (2.0 / (n_k * batch))
    if not per_actor:
        grad_q = grad_q.sum(dim=2)  # (K, 2, B): the one prediction's gradient from n_k targets
    q_mean = q.mean(dim=(1, 2, 3))
    grads = critic_grads(critic_layers, x, hidden, grad_q.reshape(2 * n_kinds, -1))

    # 3. Adam, critic targets
    adam_(critic[0], _flat(grads), critic[1], critic[2], critic[3], spec)
    if flags.update_critic_target:
        critic_target.lerp_(critic[0], spec.tau)

    return torch.stack([losses, q_mean])


def actor_update(
    spec: StepSpec,
    flags: Flags,
    critic_flat: Tensor,
    actor: tuple[Tensor, Tensor, Tensor, Tensor],
    actor_target: Tensor | None,
    obs: Tensor,
) -> Tensor:
    """Step 4: each actor against the (updated) twin 1 of its role, Adam, the actor targets
    (arguments as :func:`population_step`'s). Returns ``(K,)``: each kind's mean actor loss."""
    n_kinds, n_k, a_dim = spec.n_kinds, spec.actors_per_kind, spec.action_dim
    batch = obs.shape[-2]
    n = n_kinds * n_k
    actor_layers = split(actor[0], spec.actor_shapes)
    q1_layers = [t[0::2] for t in split(critic_flat, spec.critic_shapes)]
    actor_in = obs if flags.per_actor else obs.expand(n, batch, spec.obs_dim)
    pre_tanh: list[Tensor] | None = [] if spec.saturation_penalty > 0.0 else None
    policy_actions, inputs = actor_forward(actor_layers, actor_in, pre_tanh)  # (n, B, a)
    if flags.per_actor:
        x1 = critic_input(
            obs.reshape(n_kinds, n_k * batch, spec.obs_dim),
            policy_actions.reshape(n_kinds, n_k * batch, a_dim),
        )
        q1, q1_hidden = critic_forward(q1_layers, x1)
    else:
        q1, q1_hidden = critic_forward(
            q1_layers,
            obs.unsqueeze(0).expand(n_kinds, batch, spec.obs_dim),
            policy_actions.reshape(n_kinds, n_k * batch, a_dim),
            m=n_k,
        )
    per_actor_loss = actor_loss(q1.view(n_kinds, n_k, batch))
    grad_pre = None
    if pre_tanh is not None:
        penalty, grad_pre = saturation_penalty(
            pre_tanh[0], spec.saturation_penalty, spec.saturation_bound
        )
        per_actor_loss = per_actor_loss + penalty.view(n_kinds, n_k)
    losses = per_actor_loss.mean(dim=1)
    grad_q1 = torch.full_like(q1, -1.0 / batch)
    grad_actions = critic_action_grad(q1_layers, q1_hidden, grad_q1).view(n, batch, a_dim)
    grads = actor_grads(actor_layers, inputs, policy_actions, grad_actions, grad_pre)
    adam_(actor[0], _flat(grads), actor[1], actor[2], actor[3], spec, spec.actor_lr)
    if actor_target is not None:
        actor_target.lerp_(actor[0], spec.tau)
    return losses


# --- how the step runs: eager, compiled, captured -------------------------------------------

#: ``runtime.learner_backend``'s values: "auto" picks "compile" on a CPU and "cuda_graph" on a
#: GPU where they work, else "eager" with one line saying why. A runner's ``backend`` is what
#: runs: one of these but "auto", or "cuda_graph(eager)" (the eager step captured).
BACKENDS = ("auto", "eager", "compile", "cuda_graph")


class EagerRunner:
    """:func:`population_step` called as it is (torch's fused Adam kernel for Adam)."""

    backend = "eager"
    compiled = False  # whether compiled code runs the step (the metric learner/compiled)

    def __init__(self, spec: StepSpec, reason: str | None = None) -> None:
        self.spec = spec
        self.compile_seconds = 0.0  # nothing is compiled
        self.graphs = 0
        #: why "auto" fell back to this path, or None
        self.fallback_reason = reason

    def __call__(self, flags: Flags, *args: Tensor | tuple | None) -> Tensor:
        return population_step(self.spec, flags, *args)


def _state_clones(args: tuple) -> tuple:
    """The step's arguments with its mutated state (the first four) cloned: a warm-up call on
    them compiles or captures without moving the learner."""
    critic, critic_target, actor, actor_target, *batch = args
    return (
        tuple(t.clone() for t in critic),
        critic_target.clone(),
        tuple(t.clone() for t in actor),
        None if actor_target is None else actor_target.clone(),
        *batch,
    )


class CompiledRunner:
    """:func:`population_step` compiled whole by ``torch.compile`` (inductor, ``fullgraph=True``,
    static shapes), Adam inside the graph.

    Every combination of :class:`Flags` a learner can use is compiled at its first step, on
    clones of its state (``warm_up``): that is ``compile_seconds``, paid once per process, and
    ``graphs`` counts the graphs compiled. After it, a step that would compile again (a shape
    or a flag not seen, a guard that fails) raises instead of compiling silently in the middle
    of a run.
    """

    backend = "compile"

    def __init__(
        self, spec: StepSpec, flag_sets: list[Flags] | None = None, fall_back: bool = False
    ) -> None:
        # The fused Adam kernel cannot be traced: inside the graph Adam is its formulas.
        self.spec = replace(spec, fused_adam=False)
        self._eager_spec = spec
        self.compile_seconds = 0.0
        self.graphs = 0
        self.fallback_reason = None
        self._flag_sets = flag_sets
        self._fall_back = fall_back
        self._warm = False
        self._compiled: dict[tuple, object] | None = {}
        _raise_recompile_limit()

    @property
    def compiled(self) -> bool:
        """Whether compiled code runs the step: until a failed compile sends "auto" to eager."""
        return self._compiled is not None

    def _compile(self, gm, example_inputs):
        from torch._inductor.compile_fx import compile_fx

        self.graphs += 1
        return compile_fx(gm, example_inputs)

    def _compiled_part(self, part, flags: Flags):
        """``critic_update`` or ``actor_update`` for one flag set, compiled: the spec and the
        flags are the closure's, so that a call passes (and dynamo guards) tensors only."""
        spec = self.spec

        def step(*args):
            return part(spec, flags, *args)

        return torch.compile(step, backend=self._compile, fullgraph=True, dynamic=False)

    def warm_up(self, flags: Flags, args: tuple) -> None:
        """Compiles the step for each flag set this learner uses (``flags`` and the others of
        ``flag_sets``), on clones of the state, and times it: the critic update once per batch
        mode and target setting, the actor update once per batch mode (two graphs for Table
        3's settings, each compiled once: less to compile than a graph of the critic update
        alone and one of both)."""
        import time

        started = time.perf_counter()
        try:
            for each in dict.fromkeys([flags, *(self._flag_sets or [])]):
                self._run(each, _state_clones(args), compiling=True)
        except Exception as err:
            if not self._fall_back:
                raise
            # "auto": a compiler that fails is a reason to run eagerly, said once.
            first = (str(err).strip().splitlines() or [type(err).__name__])[0]
            self.fallback_reason = f"torch.compile failed: {type(err).__name__}: {first}"[:300]
            print(f"qdray: the learner runs eagerly: {self.fallback_reason}", file=sys.stderr)
            self.backend, self._compiled = "eager", None
        self.compile_seconds += time.perf_counter() - started
        self._warm = True
        self._graphs_warm = self.graphs

    def _run(self, flags: Flags, args: tuple, compiling: bool = False) -> Tensor:
        critic, critic_target, actor, actor_target, obs, *batch = args
        critic_key = ("critic", flags.per_actor, flags.update_critic_target)
        actor_key = ("actor", flags.per_actor)
        if compiling:
            for key, part in ((critic_key, critic_update), (actor_key, actor_update)):
                if key not in self._compiled and (part is critic_update or flags.with_actor):
                    self._compiled[key] = self._compiled_part(part, flags)
        critic_fn = self._compiled.get(critic_key)
        actor_fn = self._compiled.get(actor_key) if flags.with_actor else None
        if critic_fn is None or (flags.with_actor and actor_fn is None):
            raise RuntimeError(f"learner step: flags {flags} were not compiled at warm-up")
        stats = critic_fn(critic, critic_target, actor[0], actor_target, obs, *batch)
        if actor_fn is None:
            return torch.cat([stats, torch.zeros_like(stats[:1])])
        losses = actor_fn(critic[0], actor, actor_target, obs)
        return torch.cat([stats, losses.unsqueeze(0)])

    def __call__(self, flags: Flags, *args: Tensor | tuple | None) -> Tensor:
        if not self._warm:
            self.warm_up(flags, args)
        if self._compiled is None:
            return population_step(self._eager_spec, flags, *args)
        out = self._run(flags, args)
        if self.graphs != self._graphs_warm:
            # A guard failed (a shape, a stride, a dtype changed) and dynamo compiled again in
            # the middle of the run: said loudly (a `with torch.compiler.set_stance(
            # "fail_on_recompile")` around each call would say it first, at 7% of the step).
            raise RuntimeError(
                f"learner step recompiled after warm-up ({self.graphs} graphs, "
                f"{self._graphs_warm} at warm-up): an input changed shape, stride or dtype"
            )
        return out


def _raise_recompile_limit() -> None:
    """Every learner of a process compiles :func:`population_step` anew for its own shapes
    (tests and benchmarks make many); dynamo's default of 8 graphs per function would send the
    ninth learner to eager code without a word."""
    config = torch._dynamo.config
    name = "recompile_limit" if hasattr(config, "recompile_limit") else "cache_size_limit"
    setattr(config, name, max(getattr(config, name), 256))
    if hasattr(config, "accumulated_recompile_limit"):
        config.accumulated_recompile_limit = max(config.accumulated_recompile_limit, 4096)


class CudaGraphRunner:
    """The step on a GPU replayed as one CUDA graph per flag set: the compiled step (or the
    eager one, ``compiled=False``) captured once with static batch buffers; each step copies
    its batch into them and replays the graph, so the hundreds of kernels of a step cost one
    launch. The state the graph reads and writes must keep its addresses: the learner keeps
    its buffers for life and copies each generation into them. A graph is captured again if
    the state's buffers change (``data_ptr``).

    What runs inside the graph is reported as it is: ``backend`` is ``"cuda_graph"`` for the
    captured compiled step and ``"cuda_graph(eager)"`` for a captured eager one, whether it was
    asked for (``compiled=False``, with the ``reason`` why) or the compile failed under "auto"
    (the inner runner's fallback); ``fallback_reason`` says why, as the other runners' do.
    """

    def __init__(
        self,
        spec: StepSpec,
        compiled: bool = True,
        flag_sets=None,
        fall_back: bool = False,
        reason: str | None = None,
    ) -> None:
        # Adam by its formulas, compiled or not, so that a compile that falls back captures the
        # same eager step as compiled=False does.
        self.spec = replace(spec, fused_adam=False)
        self._inner = CompiledRunner(self.spec, flag_sets, fall_back) if compiled else None
        self._reason = reason
        self.graphs = 0
        self._capture_seconds = 0.0
        self._captured: dict[Flags, tuple] = {}

    @property
    def compiled(self) -> bool:
        """Whether the captured step is the compiled one (until its compile fails, if it does)."""
        return self._inner is not None and self._inner.compiled

    @property
    def backend(self) -> str:
        """``"cuda_graph"`` (the compiled step captured) or ``"cuda_graph(eager)"``."""
        return "cuda_graph" if self.compiled else "cuda_graph(eager)"

    @property
    def fallback_reason(self) -> str | None:
        """Why the captured step is the eager one ("auto"), or None."""
        return self._reason if self._inner is None else self._inner.fallback_reason

    @property
    def compile_seconds(self) -> float:
        """Every capture's time, the inner step's compile included (it happens in the first)."""
        return self._capture_seconds

    def _step(self, flags: Flags, *args) -> Tensor:
        if self._inner is None:
            return population_step(self.spec, flags, *args)
        return self._inner(flags, *args)

    def _capture(self, flags: Flags, args: tuple) -> tuple:
        import time

        started = time.perf_counter()
        critic, critic_target, actor, actor_target, *batch = args
        static = [None if t is None else t.clone() for t in batch]
        side = torch.cuda.Stream()
        side.wait_stream(torch.cuda.current_stream())
        with torch.cuda.stream(side):  # compile and warm up (cuBLAS handles) on copies
            for _ in range(2):
                self._step(
                    flags, *_state_clones((critic, critic_target, actor, actor_target)), *static
                )
        torch.cuda.current_stream().wait_stream(side)
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph):
            out = self._step(flags, critic, critic_target, actor, actor_target, *static)
        torch.cuda.synchronize()
        self.graphs += 1
        self._capture_seconds += time.perf_counter() - started
        return graph, static, out, _pointers(args[:4])

    def __call__(self, flags: Flags, *args: Tensor | tuple | None) -> Tensor:
        entry = self._captured.get(flags)
        if entry is None or entry[3] != _pointers(args[:4]):
            entry = self._captured[flags] = self._capture(flags, args)
        graph, static, out, _ = entry
        for buffer, value in zip(static, args[4:], strict=True):
            if buffer is not None:
                buffer.copy_(value, non_blocking=True)
        graph.replay()
        return out.clone()


def _pointers(state: tuple) -> tuple[int, ...]:
    flat = [t for part in state for t in (part if isinstance(part, tuple) else (part,))]
    return tuple(0 if t is None else t.data_ptr() for t in flat)


def compile_unavailable(device: torch.device | str = "cpu") -> str | None:
    """Why ``torch.compile`` cannot run the step on ``device`` here, or None if it can.

    Inductor writes a CPU's kernels in C++ (a C++ compiler, vector instructions) and a GPU's in
    triton (:func:`_triton_unavailable`), so each device has its own check.
    """
    try:
        import torch._dynamo
        import torch._inductor.cpp_builder as cpp_builder
    except ImportError as err:  # a torch without dynamo or inductor
        return f"this torch ({torch.__version__}) has no torch.compile: {err}"
    if not torch._dynamo.is_dynamo_supported():
        return f"torch.compile does not support this Python with torch {torch.__version__}"
    if torch.device(device).type == "cuda":
        return _triton_unavailable(torch.device(device))
    try:
        cpp_builder.get_cpp_compiler()
    except Exception:  # inductor's InvalidCxxCompiler, or its search failing another way
        from torch._inductor import config

        return f"no C++ compiler for torch.compile (looked for {config.cpp.cxx!r}; set CXX)"
    try:
        from torch._inductor.cpu_vec_isa import pick_vec_isa

        if not pick_vec_isa():
            return "this CPU has none of the vector instructions torch.compile's kernels use"
    except ImportError:
        pass
    return None


def _triton_unavailable(device: torch.device) -> str | None:
    """Why inductor's triton kernels cannot run on the GPU ``device``, or None if they can: the
    triton package (inductor raises TritonMissing without it), a GPU of compute capability 7.0
    or above (GPUTooOldForTriton), and what triton builds its kernel launchers with at the first
    kernel, a C compiler (``$CC``, else gcc or clang on the PATH, as triton looks) and Python's
    headers. A machine without the compiler but with triton's launchers already in its cache
    would run; it is told to set CC all the same, since a cold cache needs it."""
    import os
    import shutil
    import sysconfig
    from pathlib import Path

    from torch.utils import _triton

    if not _triton.has_triton_package():
        return f"triton is not installed (torch.compile's GPU kernels; torch {torch.__version__})"
    if not torch.cuda.is_available():
        return f"no CUDA device here for triton's kernels (torch {torch.__version__})"
    major, minor = torch.cuda.get_device_capability(device)
    if major < 7:
        return f"this GPU (compute capability {major}.{minor}) is too old for triton (7.0 and up)"
    cc = os.environ.get("CC")
    if (shutil.which(cc) if cc else shutil.which("gcc") or shutil.which("clang")) is None:
        looked = f"CC={cc!r}" if cc else "gcc, clang"
        return f"no C compiler for triton's kernel launchers (looked for {looked}; set CC)"
    scheme = sysconfig.get_default_scheme()
    include = sysconfig.get_paths(scheme="posix_prefix" if scheme == "posix_local" else scheme)
    if not (Path(include["include"]) / "Python.h").is_file():
        return (
            f"no Python.h in {include['include']} for triton's kernel launchers (the Python "
            "development headers)"
        )
    return None


def make_runner(
    backend: str, spec: StepSpec, device: torch.device, flag_sets: list[Flags] | None = None
):
    """The runner of ``runtime.learner_backend`` for a learner on ``device``.

    "auto" takes "compile" on a CPU and "cuda_graph" on a GPU where ``torch.compile`` works
    (:func:`compile_unavailable` for that device), else "eager" ("cuda_graph(eager)" on a GPU:
    the eager step captured), and says why in one line on stderr (also kept as the runner's
    ``fallback_reason``). "compile" or "cuda_graph" named outright raise where they cannot run.
    ``flag_sets``: the flag combinations the learner will use, compiled together at its first
    step.
    """
    if backend not in BACKENDS:
        raise ValueError(f"learner backend: expected one of {BACKENDS}, got {backend!r}")
    if backend == "eager":
        return EagerRunner(spec)
    on_gpu = device.type == "cuda"
    if backend == "cuda_graph" and not on_gpu:
        raise ValueError(f"learner backend 'cuda_graph' needs a CUDA device, got {device}")
    reason = compile_unavailable(device)
    if backend == "auto" and reason is not None:
        print(f"qdray: the learner runs eagerly: {reason}", file=sys.stderr, flush=True)
        if on_gpu:  # a captured eager step still saves the launches
            return CudaGraphRunner(spec, compiled=False, flag_sets=flag_sets, reason=reason)
        return EagerRunner(spec, reason)
    if reason is not None:  # "compile" or "cuda_graph" named: the compiled step, or nothing
        raise RuntimeError(f"learner backend {backend!r}: {reason}")
    if on_gpu and backend in ("auto", "cuda_graph"):
        return CudaGraphRunner(spec, True, flag_sets, fall_back=backend == "auto")
    return CompiledRunner(spec, flag_sets, fall_back=backend == "auto")
