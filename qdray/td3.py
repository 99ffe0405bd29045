"""TD3 for a whole population with shared critics (QD-RL eq. 1 and 2, Appendix A).

Every actor of a generation and every critic of the active kinds (quality, diversity) are stored
as stacked tensors, one per layer (``(n, in, out)`` weights, ``(n, 1, out)`` biases), so that one
population gradient step is a handful of batched matmuls (``torch.baddbmm``) whatever the
population size: no Python loop runs over actors or kinds inside a step.

Shapes used below: ``n`` actors, ``K`` active kinds, ``n_k = n / K`` actors per kind,
``C = 2K`` critics (the twin Q1, Q2 of each kind, ordered ``[k0.Q1, k0.Q2, k1.Q1, k1.Q2]``),
``B`` batch size, ``o`` observation size, ``a`` action size.

The flat actor layout ``[W1 (in, h1) row-major, b1, W2 (h1, h2), b2, ...]`` is the archive's
storage format: ``x @ W + b`` per layer, ReLU between layers, tanh at the output.

Choices the paper leaves open (all as in TD3 / Stable-Baselines3 unless said otherwise):

- Batches (``TD3Config.batch_mode``). ``"per_actor"`` (the default, Algorithm 2): every gradient
  step each actor has its own batch, drawn "inside its thread"; a shared critic's loss is the mean
  over its kind's actors of each actor's TD3 critic loss on that actor's batch, which is the
  average of the threads' critic gradients ("averaged between parallel thread ... critic
  gradients"), so a critic learns from ``n_k × B`` transitions a step. ``"shared"`` (qdray's
  knob, cheaper): one batch a step for every actor and both critics; a critic then regresses its
  one prediction at each ``(s, a)`` on its ``n_k`` actors' targets.
- A shared critic regresses on the mean over its kind's actors of the squared TD errors (eq. 1's
  ``2/N`` times a sum over ``N/2`` actors) and the mean over the batch, twins summed (eq. 3).
- Each actor's loss is its own TD3 loss; the population's losses are summed, so every actor gets
  exactly the gradient it would get alone (Adam works per element, so stacking changes nothing).
- The actor step uses the same batch as the critic step (its own, with per-actor batches), and
  the critics just updated.
- The policy delay counts the critic steps of the current generation (so every generation's
  actors get their first update at step ``policy_delay``); ``target_update_interval`` counts the
  critic steps over the learner's life. With Table 3's interval of 1 the critic targets move every
  step, not only with the delayed actor step as in the original TD3.
- ``terminated`` masks the bootstrap; a time-limit truncation must not be passed as terminated.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import Tensor

QUALITY = 0
DIVERSITY = 1
KIND_NAMES = {QUALITY: "quality", DIVERSITY: "diversity"}
BATCH_MODES = ("per_actor", "shared")


@dataclass
class TD3Config:
    """TD3 hyper-parameters; defaults are the paper's Table 3 (POINT-MAZE sizes)."""

    actor_hidden: tuple[int, ...] = field(
        default=(64, 32), metadata={"help": "hidden layers (Table 3: 64/32 POINT, 256/256 ANT)"}
    )
    critic_hidden: tuple[int, ...] = field(
        default=(64, 32), metadata={"help": "critic hidden layers (Table 3: as the actor's)"}
    )
    lr: float = field(
        default=3e-4, metadata={"help": "Adam learning rate of actors and critics (Table 3: 3e-4)"}
    )
    gamma: float = field(default=0.99, metadata={"help": "discount factor (Table 3: 0.99)"})
    batch_size: int = field(
        default=256, metadata={"help": "transitions per gradient step (Table 3: minibatch 256)"}
    )
    tau: float = field(
        default=0.005, metadata={"help": "target <- (1 - tau) target + tau net (Table 3: 0.005)"}
    )
    policy_delay: int = field(
        default=2, metadata={"help": "critic steps per actor step (Table 3: delay policy update 2)"}
    )
    target_noise: float = field(
        default=0.2,
        metadata={"help": "std of the Gaussian smoothing noise on target actions (TD3: 0.2)"},
    )
    target_noise_clip: float = field(
        default=0.5, metadata={"help": "the smoothing noise is clipped to +-this (TD3: 0.5)"}
    )
    target_update_interval: int = field(
        default=1, metadata={"help": "critic steps between critic target updates (Table 3: 1)"}
    )
    use_target_actor: bool = field(
        default=True, metadata={"help": "target actions by target actors (TD3), else the actors"}
    )
    batch_mode: str = field(
        default="per_actor",
        metadata={
            "help": "'per_actor' (Algorithm 2): every gradient step each actor draws its own batch "
            "and each critic learns from its actors' batches together (N/2 x batch_size "
            "transitions a step in QD-TD3); 'shared' (qdray's knob): one batch a step for all "
            "actors and both critics, cheaper, N/2 times less critic data"
        },
    )


# --- flat actor parameters -------------------------------------------------------------------


def _layer_sizes(in_dim: int, out_dim: int, hidden: tuple[int, ...]) -> list[tuple[int, int]]:
    dims = [in_dim, *hidden, out_dim]
    return list(zip(dims[:-1], dims[1:], strict=True))


def actor_param_dim(obs_dim: int, action_dim: int, hidden: tuple[int, ...]) -> int:
    """Number of parameters of one actor MLP ``obs -> hidden (ReLU) ... -> action (tanh)``."""
    return sum(i * o + o for i, o in _layer_sizes(obs_dim, action_dim, tuple(hidden)))


def _uniform_stack(
    n: int, fan_in: int, fan_out: int, generator: torch.Generator
) -> tuple[Tensor, Tensor]:
    """Weights ``(n, fan_in, fan_out)`` and biases ``(n, 1, fan_out)`` drawn as nn.Linear does.

    nn.Linear's ``kaiming_uniform_(a=sqrt(5))`` has bound ``sqrt(6 / ((1 + 5) fan_in))``, i.e.
    ``1/sqrt(fan_in)``, the same bound as its bias: both are U(-1/sqrt(fan_in), 1/sqrt(fan_in)).
    """
    bound = 1.0 / np.sqrt(fan_in)
    w = torch.rand((n, fan_in, fan_out), generator=generator).mul_(2 * bound).sub_(bound)
    b = torch.rand((n, 1, fan_out), generator=generator).mul_(2 * bound).sub_(bound)
    return w, b


def init_actor_params(
    n: int, obs_dim: int, action_dim: int, hidden: tuple[int, ...], generator: torch.Generator
) -> np.ndarray:
    """Draws ``n`` fresh actors with PyTorch's default nn.Linear initialisation.

    Every weight and bias of a layer with ``fan_in`` inputs is drawn from
    U(-1/sqrt(fan_in), 1/sqrt(fan_in)) (what ``kaiming_uniform_(a=sqrt(5))`` amounts to), layer by
    layer, all ``n`` actors of a layer in one draw from ``generator``.

    Returns:
        ``(n, actor_param_dim(...))`` float32, in the flat layout of the module docstring.
    """
    layers = []
    for fan_in, fan_out in _layer_sizes(obs_dim, action_dim, tuple(hidden)):
        layers.extend(_uniform_stack(n, fan_in, fan_out, generator))
    return flatten_layers(layers).numpy()


def unflatten_layers(flat: Tensor, sizes: list[tuple[int, int]]) -> list[Tensor]:
    """Flat parameters ``(n, p)`` -> ``[W1 (n, in, h1), b1 (n, 1, h1), W2, b2, ...]``, contiguous
    copies (so they can become independent leaves)."""
    n, layers, offset = flat.shape[0], [], 0
    for fan_in, fan_out in sizes:
        for shape in ((fan_in, fan_out), (1, fan_out)):
            size = shape[0] * shape[1]
            layers.append(flat[:, offset : offset + size].reshape(n, *shape).clone())
            offset += size
    if offset != flat.shape[1]:
        raise ValueError(f"flat parameters have {flat.shape[1]} columns, the layers need {offset}")
    return layers


def flatten_layers(layers: list[Tensor]) -> Tensor:
    """``[W1 (n, in, h1), b1 (n, 1, h1), ...]`` -> flat ``(n, p)`` (the inverse of unflatten)."""
    return torch.cat([t.detach().reshape(t.shape[0], -1) for t in layers], dim=1)


# --- networks on stacked weights -------------------------------------------------------------


def actor_forward(layers: list[Tensor], obs: Tensor, out: list[Tensor] | None = None) -> Tensor:
    """Actions of ``n`` stacked actors.

    Args:
        layers: ``[W1 (n, o, h1), b1 (n, 1, h1), ..., WL (n, hL, a), bL (n, 1, a)]``.
        obs: ``(B, o)``, the same states for every actor, or ``(n, B, o)``, one set per actor.
        out: for calls without autograd, preallocated outputs, one ``(n, B, size)`` per layer.

    Returns:
        ``(n, B, a)`` actions in [-1, 1] (``out[-1]`` when ``out`` is given).
    """
    n = layers[0].shape[0]
    h = obs.expand(n, *obs.shape) if obs.dim() == 2 else obs
    last = len(layers) - 2
    for i in range(0, len(layers), 2):
        h = torch.baddbmm(layers[i + 1], h, layers[i], out=None if out is None else out[i // 2])
        # In place: baddbmm's backward needs its inputs, not its output.
        h = h.relu_() if i < last else h.tanh_()
    return h


#: From how many activations a critic layer takes the large-layer paths (the first layer's one
#: product, ``_ValueHead``'s per-critic products); below it, the split first layer and one
#: batched product in ``_ValueHead``. On POINT-MAZE's learner step (4 critics of 512 rows,
#: width 32) the per-critic value head made it 7% slower and the one product gained nothing; on
#: ANT-MAZE's (4 critics of 2,560 rows, width 256) the two made it 6.8% faster (one CPU
#: thread, docs/benchmarks.md).
_LARGE = 1 << 20


def critic_forward(layers: list[Tensor], obs: Tensor, actions: Tensor) -> Tensor:
    """Q-values of ``C`` stacked critics, each on the same states and ``m`` action sets.

    The first layer is stored split into an observation part and an action part, so that
    ``obs @ W1_obs`` is computed once per critic and shared by the ``m`` action sets (no
    concatenation of states with actions, and ``m`` times fewer multiply-adds in that part). On
    large layers (``_LARGE``) one action set without gradient is judged by one product of the
    concatenated ``[s, a, 1]`` instead. The output layer is ``_ValueHead``, whose products
    follow the layer's size too: the same values up to the order of the sums.

    Args:
        layers: ``[W1_obs (C, o, h1), W1_act (C, a, h1), b1 (C, 1, h1), W2 (C, h1, h2), b2, ...,
            WL (C, hL, 1), bL (C, 1, 1)]``.
        obs: ``(B, o)``, the same states for every critic, or ``(C, B, o)``, one set per critic.
        actions: ``(C, m, B, a)``; ``actions[c, j]`` is the j-th action set critic ``c`` judges.

    Returns:
        ``(C, m, B)``.
    """
    w_obs, w_act, b1 = layers[:3]
    c, m, batch, _ = actions.shape
    obs = obs if obs.dim() == 3 else obs.expand(c, *obs.shape)
    if m == 1 and not actions.requires_grad and c * batch * w_obs.shape[2] >= _LARGE:
        # One action set the loss does not differentiate (the critic's own update and its
        # targets), on large layers: the first layer as one product of [s, a, 1] with
        # [W_obs; W_act; b1]. The (C, B, h1) activations are then written once, instead of a
        # bias copy, a product into it and a second product accumulated into it, and the
        # backward reads their gradient once for the whole first layer's weights and bias.
        ones = torch.ones(c, batch, 1, dtype=obs.dtype, device=obs.device)
        x = torch.cat([obs, actions.reshape(c, batch, -1), ones], dim=2)
        return _critic_rest(layers, torch.bmm(x, torch.cat([w_obs, w_act, b1], dim=1)).relu_(), m)
    h = torch.baddbmm(b1, obs, w_obs)  # (C, B, h1)
    if m > 1:
        h = h.unsqueeze(1).expand(c, m, batch, -1).reshape(c, m * batch, -1)
    # The action part accumulates in place into the (copied) obs part: one pass over the
    # (C, m B, h1) activations fewer than a separate add. Not a view, so autograd needs no
    # CopySlices, and baddbmm's backward does not need the overwritten values. (The actor loss
    # comes this way: its gradient to the actions then costs a product with W_act alone.)
    return _critic_rest(layers, h.baddbmm_(actions.reshape(c, m * batch, -1), w_act).relu_(), m)


def _critic_rest(layers: list[Tensor], h: Tensor, m: int) -> Tensor:
    """The critic's layers after the first, on its ``(C, m B, h1)`` activations -> ``(C, m, B)``."""
    c, batch = h.shape[0], h.shape[1] // m
    for i in range(3, len(layers) - 2, 2):
        h = torch.baddbmm(layers[i + 1], h, layers[i]).relu_()
    return _ValueHead.apply(h, layers[-2], layers[-1]).view(c, m, batch)


class _ValueHead(torch.autograd.Function):
    """The critics' output layer ``h @ w + b`` with one output, ``(C, R, k) -> (C, R)``, without
    a batched matrix product of one column (what ``baddbmm(b, h, w)`` is).

    As such a product its forward and its two gradients ran slowly on both mazes' shapes: on
    ANT-MAZE's (4 critics of 2,560 rows, width 256) at a third of the memory speed (4.4, 7.2 and
    5.6 ms against 1.6, 1.7 and 1.5 ms), on POINT-MAZE's (4 critics of 512 rows, width 32) about
    twice as long as below (one CPU thread, docs/benchmarks.md). Instead, on large layers
    (``_LARGE``), the forward and the weights' gradient are one matrix-vector product per
    critic; on small ones, where those per-critic calls cost more than they save, one batched
    product each with the one-row operand first (``w^T h^T``, ``g^T h``): 5% off POINT-MAZE's
    learner step. The input's gradient is the outer product ``g w^T``, a broadcast multiply.
    Same values as ``baddbmm`` up to the order of the sums.
    """

    @staticmethod
    def forward(ctx, h: Tensor, w: Tensor, b: Tensor) -> Tensor:
        """``h (C, R, k)``, ``w (C, k, 1)``, ``b (C, 1, 1)`` -> ``(C, R)``."""
        ctx.save_for_backward(h, w)
        ctx.per_critic = h.numel() >= _LARGE
        if not ctx.per_critic:
            return torch.baddbmm(b, w.transpose(1, 2), h.transpose(1, 2)).view(h.shape[:2])
        out = h.new_empty(h.shape[:2])
        for c in range(h.shape[0]):
            torch.addmv(b[c, 0], h[c], w[c, :, 0], out=out[c])
        return out

    @staticmethod
    def backward(ctx, grad: Tensor) -> tuple[Tensor | None, Tensor | None, Tensor | None]:
        h, w = ctx.saved_tensors
        grad = grad.contiguous()
        grad_h = grad_w = grad_b = None
        if ctx.needs_input_grad[0]:
            grad_h = grad.unsqueeze(2) * w.transpose(1, 2)
        if ctx.needs_input_grad[1] and not ctx.per_critic:
            grad_w = torch.bmm(grad.unsqueeze(1), h).transpose(1, 2)
        elif ctx.needs_input_grad[1]:
            grad_w = w.new_empty(w.shape)
            for c in range(h.shape[0]):
                torch.mv(h[c].t(), grad[c], out=grad_w[c, :, 0])
        if ctx.needs_input_grad[2]:
            grad_b = grad.sum(dim=1).view(-1, 1, 1)
        return grad_h, grad_w, grad_b


def init_critic_layers(
    n: int, obs_dim: int, action_dim: int, hidden: tuple[int, ...], generator: torch.Generator
) -> list[Tensor]:
    """``n`` stacked critics ``(obs, action) -> hidden (ReLU) ... -> 1`` with nn.Linear's init
    (the first layer drawn whole with fan_in = o + a, then split into its obs and action rows)."""
    layers = []
    for i, (fan_in, fan_out) in enumerate(_layer_sizes(obs_dim + action_dim, 1, tuple(hidden))):
        w, b = _uniform_stack(n, fan_in, fan_out, generator)
        if i == 0:
            layers += [w[:, :obs_dim].contiguous(), w[:, obs_dim:].contiguous(), b]
        else:
            layers += [w, b]
    return layers


# --- losses (pure functions) -----------------------------------------------------------------


def critic_targets(
    reward: Tensor, terminated: Tensor, q1_next: Tensor, q2_next: Tensor, gamma: float
) -> Tensor:
    """TD3's clipped double-Q target ``y = r + gamma (1 - terminated) min(Q'_1, Q'_2)`` (eq. 4).

    Args:
        reward: ``(..., B)``, broadcastable against the q's (e.g. ``(K, 1, B)``).
        terminated: ``(B,)`` bool, true where s' is terminal (a time-limit truncation is not).
        q1_next: ``(..., B)``, target twin 1 at ``(s', a')``.
        q2_next: ``(..., B)``, target twin 2 at ``(s', a')``.
        gamma: discount factor.

    Returns:
        ``(..., B)`` regression targets.
    """
    bootstrap = torch.minimum(q1_next, q2_next).masked_fill_(terminated, 0.0)
    return bootstrap.mul_(gamma).add_(reward)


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
    err = q_pred - targets.unsqueeze(-3)  # (..., T, M, B)
    return err.square().mean(dim=(-2, -1)).sum(dim=-1)


def actor_loss(q_of_policy: Tensor) -> Tensor:
    """Eq. 5 per actor, averaged over the batch: ``-mean_b Q_1(s_b, pi(s_b))``.

    Args:
        q_of_policy: ``(..., B)``, the first twin of the actor's role at ``(s, pi(s))``.

    Returns:
        ``(...)``, one loss per actor.
    """
    return -q_of_policy.mean(dim=-1)


# --- rollouts ---------------------------------------------------------------------------------


class BatchedActors:
    """``n`` actors evaluated together, each on its own observation (one env step of a rollout).

    Args:
        params: ``(n, p)`` flat actor parameters (layout of the module docstring).
        obs_dim: observation size ``o``.
        action_dim: action size ``a``.
        hidden: hidden layer sizes.
    """

    def __init__(
        self, params: np.ndarray, obs_dim: int, action_dim: int, hidden: tuple[int, ...]
    ) -> None:
        sizes = _layer_sizes(obs_dim, action_dim, tuple(hidden))
        p = actor_param_dim(obs_dim, action_dim, tuple(hidden))
        if params.ndim != 2 or params.shape[1] != p:
            raise ValueError(f"params: expected shape (n, {p}), got {params.shape}")
        self.n_actors, self.obs_dim, self.action_dim = params.shape[0], obs_dim, action_dim
        flat = np.ascontiguousarray(params, dtype=np.float32)
        if not flat.flags.writeable:  # e.g. fetched from Ray's object store; torch wants to own it
            flat = flat.copy()
        self._layers = unflatten_layers(torch.from_numpy(flat), sizes)
        # One output buffer per layer, reused by every call (act runs once per env step).
        self._buffers = [torch.empty(self.n_actors, 1, out) for _, out in sizes]
        self._actions = self._buffers[-1].numpy().reshape(self.n_actors, action_dim)

    @torch.no_grad()
    def act(self, obs: np.ndarray) -> np.ndarray:
        """Actions of actor ``i`` on ``obs[i]``.

        Args:
            obs: ``(n, o)``.

        Returns:
            ``(n, a)`` float32 in [-1, 1], a fresh array.
        """
        if obs.shape != (self.n_actors, self.obs_dim):
            raise ValueError(
                f"obs: expected shape {(self.n_actors, self.obs_dim)}, got {obs.shape}"
            )
        obs_t = torch.from_numpy(np.ascontiguousarray(obs, dtype=np.float32))
        actor_forward(self._layers, obs_t.view(self.n_actors, 1, self.obs_dim), self._buffers)
        return self._actions.copy()


# --- the learner ------------------------------------------------------------------------------


@torch.no_grad()
def _soft_update(target: Tensor, source: Tensor, tau: float) -> None:
    """``target <- target + tau (source - target)`` on a network's flat buffer, in one call."""
    target.lerp_(source, tau)


class _FlatParams:
    """A network's stacked tensors as contiguous views of one flat buffer, their gradients views
    of one flat gradient buffer.

    The views are the leaves autograd differentiates: backward accumulates each view's gradient
    in place into its slice of ``grad`` (``zero_grad`` zeroes the whole buffer in one call), and
    the optimiser, the target update and a copy each work on the one flat tensor. On small
    networks that is most of what Adam costs: its Python and its per-tensor step counters took
    more time than its arithmetic on POINT-MAZE's 7-tensor critics (docs/benchmarks.md). Adam and
    the target lerp work element by element, so the values are the same as with separate tensors.
    """

    def __init__(self, tensors: list[Tensor], device: torch.device) -> None:
        self.shapes = [tuple(t.shape) for t in tensors]
        self.flat = torch.cat([t.detach().reshape(-1) for t in tensors]).to(device)
        self.flat.grad = torch.zeros_like(self.flat)
        self.views = self.split(self.flat)
        for view, grad in zip(self.views, self.split(self.flat.grad), strict=True):
            view.requires_grad_()
            view.grad = grad

    def split(self, flat: Tensor) -> list[Tensor]:
        """Views of a buffer laid out as ``flat`` in the shapes of the tensors."""
        sizes = [int(np.prod(shape)) for shape in self.shapes]
        return [
            part.view(shape) for part, shape in zip(flat.split(sizes), self.shapes, strict=True)
        ]

    def zero_grad(self) -> None:
        self.flat.grad.zero_()


def _adam(params: _FlatParams, lr: float) -> torch.optim.Adam:
    """torch's fused Adam on the flat buffer: one kernel updates the whole network (CPU support
    since torch 2.4); ``foreach`` was 1.22x slower on POINT-MAZE (``qdray bench optimiser``,
    docs/benchmarks.md). The learner steps it with :func:`_adam_step`."""
    return torch.optim.Adam([params.flat], lr=lr, fused=True)


def _adam_step(opt: torch.optim.Adam) -> None:
    """``opt.step()`` of an Adam over one flat tensor, as torch's fused path computes it (the
    same values bit for bit, tested), without the Python around the kernel.

    ``Optimizer.step`` spends about 150 us in Python per call (hooks, grouping tensors by
    device, state checks) around a kernel of 15 us on POINT-MAZE's networks: calling the kernel
    directly made the POINT-MAZE learner step 0.90x as long, ANT-MAZE's 0.99x (per-actor
    batches, interleaved, one thread, docs/benchmarks.md). The first step goes through torch
    (it creates the state), and so does every step of an optimiser that is not a plain fused
    Adam of one tensor, or where torch has no ``_fused_adam_``.
    """
    group = opt.param_groups[0]
    param = group["params"][0]
    state = opt.state.get(param)
    direct = (
        _FUSED_ADAM is not None
        and type(opt) is torch.optim.Adam  # a subclass may step differently
        and group["fused"]
        and not (group["amsgrad"] or group["maximize"] or group["decoupled_weight_decay"])
        and len(group["params"]) == 1
    )
    if not (direct and state):
        opt.step()
        return
    step = state["step"]
    step.add_(1)  # torch's _fused_adam counts the step before its kernel, as here
    beta1, beta2 = group["betas"]
    _FUSED_ADAM(
        [param],
        [param.grad],
        [state["exp_avg"]],
        [state["exp_avg_sq"]],
        [],
        [step],
        amsgrad=False,
        lr=group["lr"],
        beta1=beta1,
        beta2=beta2,
        weight_decay=group["weight_decay"],
        eps=group["eps"],
        maximize=False,
    )


_FUSED_ADAM = getattr(torch, "_fused_adam_", None)


def _flat_adam_state(state: dict[str, Any]) -> dict[str, Any]:
    """An Adam state saved over the network's separate tensors (checkpoints written before the
    flat buffer) -> the same state over the flat buffer. A flat state comes back as it is."""
    params = state["param_groups"][0]["params"]
    if len(params) == 1:
        return state
    per_tensor = [state["state"][i] for i in params] if state["state"] else []
    flat_state = {}
    if per_tensor:
        flat_state[0] = {
            "step": per_tensor[0]["step"],
            **{
                key: torch.cat([s[key].reshape(-1) for s in per_tensor])
                for key in ("exp_avg", "exp_avg_sq")
            },
        }
    groups = [{**state["param_groups"][0], "params": [0]}]
    return {"state": flat_state, "param_groups": groups}


def _to_cpu(value: Any) -> Any:
    """A nested optimiser state with every tensor on the CPU (a checkpoint loads anywhere)."""
    if isinstance(value, Tensor):
        return value.cpu()
    if isinstance(value, dict):
        return {k: _to_cpu(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return type(value)(_to_cpu(v) for v in value)
    return value


class PopulationLearner:
    """Shared twin critics per active kind and the TD3 update of a whole generation (eq. 1, 2).

    The critics and their optimiser live as long as the learner; the actors are the generation
    being trained (``set_generation``), each updated against the critic of its role.

    Args:
        config: TD3 hyper-parameters.
        obs_dim: observation size ``o``.
        action_dim: action size ``a``.
        n_actors: population size ``n``, split evenly between the active kinds.
        kinds: active critic roles, e.g. ``(QUALITY, DIVERSITY)`` for QD-TD3, ``(DIVERSITY,)``
            for D-TD3, ``(QUALITY,)`` for Q-TD3.
        seed: seeds the learner's own torch.Generator (critic init, target smoothing noise).
        device: where the critics, the generation and the batches live (``"cpu"``, ``"cuda"``,
            ``"cuda:1"``...). Parameters come in and go out as numpy arrays whatever the device;
            the critics are initialised on the CPU first, so a seed gives the same initial
            critics everywhere (the smoothing noise then comes from a generator on the device).
    """

    def __init__(
        self,
        config: TD3Config,
        obs_dim: int,
        action_dim: int,
        n_actors: int,
        kinds: tuple[int, ...],
        seed: int,
        device: str | torch.device = "cpu",
    ) -> None:
        kinds = tuple(int(k) for k in kinds)
        if not kinds or len(set(kinds)) != len(kinds) or not set(kinds) <= set(KIND_NAMES):
            raise ValueError(
                f"kinds: expected distinct values among {sorted(KIND_NAMES)} (QUALITY, DIVERSITY), "
                f"got {kinds}"
            )
        if n_actors <= 0 or n_actors % len(kinds):
            raise ValueError(
                f"n_actors: must be a positive multiple of {len(kinds)}, got {n_actors}"
            )
        self.config = config
        self.obs_dim, self.action_dim = obs_dim, action_dim
        self.n_actors, self.kinds = n_actors, kinds
        self.actors_per_kind = n_actors // len(kinds)
        self._actor_sizes = _layer_sizes(obs_dim, action_dim, tuple(config.actor_hidden))
        self.device = torch.device(device)
        self._generator = torch.Generator().manual_seed(int(seed))

        self._critic_flat = _FlatParams(
            init_critic_layers(
                2 * len(kinds), obs_dim, action_dim, tuple(config.critic_hidden), self._generator
            ),
            self.device,
        )
        self._critic = self._critic_flat.views
        if self.device.type != "cpu":
            # Drawing the smoothing noise on the device: no host-to-device copy per step.
            self._generator = torch.Generator(device=self.device).manual_seed(int(seed))
        self._critic_target_flat = self._critic_flat.flat.detach().clone()
        self._critic_target = self._critic_flat.split(self._critic_target_flat)
        self._critic_opt = _adam(self._critic_flat, config.lr)
        # Detached views of each kind's twin 1, for the actor step: its backward then computes
        # gradients for the actions only, none for the critic's weights. Views of the same
        # storage, so they follow the in-place optimiser steps and checkpoint loads.
        self._critic_q1 = [t.detach()[0::2] for t in self._critic]
        self._total_steps = 0  # critic steps over the learner's life (drives target updates)

        self._actors: list[Tensor] | None = None
        self._actor_flat: _FlatParams | None = None
        self._actor_target_flat: Tensor | None = None
        self._actor_target: list[Tensor] = []
        self._actor_opt: torch.optim.Adam | None = None
        self._order = np.arange(n_actors)  # row j of the stacks is input actor _order[j]
        self._generation_steps = 0  # critic steps in this generation (drives the policy delay)

    # --- generation ---------------------------------------------------------------------------

    def set_generation(self, actor_params: np.ndarray, roles: np.ndarray) -> None:
        """Takes the generation to train; fresh actor Adam state, actor targets = the actors.

        Args:
            actor_params: ``(n, p)`` flat actor parameters.
            roles: ``(n,)`` int, the kind of the critic each actor follows.

        Raises:
            ValueError: on wrong shapes, roles outside ``kinds`` or unequal numbers per kind.
        """
        p = actor_param_dim(self.obs_dim, self.action_dim, tuple(self.config.actor_hidden))
        if actor_params.shape != (self.n_actors, p):
            raise ValueError(
                f"actor_params: expected shape {(self.n_actors, p)}, got {actor_params.shape}"
            )
        roles = np.asarray(roles)
        if roles.shape != (self.n_actors,):
            raise ValueError(f"roles: expected shape {(self.n_actors,)}, got {roles.shape}")
        counts = {int(k): int(np.sum(roles == k)) for k in np.unique(roles)}
        if counts != {k: self.actors_per_kind for k in self.kinds}:
            raise ValueError(
                f"roles: each active kind {self.kinds} needs {self.actors_per_kind} actors, "
                f"got counts {counts}"
            )
        slot = np.empty(len(roles), np.int64)
        for s, k in enumerate(self.kinds):
            slot[roles == k] = s
        # Grouping the actors by role makes each kind's actors one contiguous block of the stacks.
        self._order = np.argsort(slot, kind="stable")
        flat = torch.from_numpy(np.ascontiguousarray(actor_params[self._order], dtype=np.float32))
        flat = flat.to(self.device)
        self._actor_flat = _FlatParams(unflatten_layers(flat, self._actor_sizes), self.device)
        self._actors = self._actor_flat.views
        if self.config.use_target_actor:
            self._actor_target_flat = self._actor_flat.flat.detach().clone()
            self._actor_target = self._actor_flat.split(self._actor_target_flat)
        else:
            self._actor_target_flat, self._actor_target = None, []
        self._actor_opt = _adam(self._actor_flat, self.config.lr)
        self._generation_steps = 0

    def actor_params(self) -> np.ndarray:
        """``(n, p)`` float32 flat parameters of the generation, in set_generation's order."""
        self._require_generation()
        flat = flatten_layers(self._actors).cpu().numpy()
        out = np.empty_like(flat)
        out[self._order] = flat
        return out

    def _require_generation(self) -> None:
        if self._actors is None:
            raise RuntimeError("no generation: call set_generation(actor_params, roles) first")

    # --- training -----------------------------------------------------------------------------

    def update(
        self,
        obs: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        novelty: np.ndarray,
        next_obs: np.ndarray,
        terminated: np.ndarray,
    ) -> dict[str, float]:
        """``G`` population gradient steps, step ``g`` on batch ``g``.

        The batches' shape says the batch mode: ``(G, B, ...)`` is one batch a step shared by
        every actor and both critics; ``(G, n, B, ...)`` gives actor ``i`` (in set_generation's
        order) its own batch ``[g, i]``, and each critic learns from its actors' batches.

        Args:
            obs: ``(G, B, o)`` or ``(G, n, B, o)``.
            actions: ``(G, [n,] B, a)``.
            rewards: ``(G, [n,] B)`` environment rewards (the quality critic's reward).
            novelty: ``(G, [n,] B)`` novelty scores of the outcomes (the diversity critic's reward).
            next_obs: ``(G, [n,] B, o)``.
            terminated: ``(G, [n,] B)`` bool.

        Returns:
            Means over the phase: ``critic_loss/<kind>``, ``q_mean/<kind>`` (mean of both twins
            at the batches' ``(s, a)``) and ``actor_loss/<kind>`` (mean over the kind's actors
            and the actor steps; NaN if the phase had none) for each active kind.
        """
        self._require_generation()
        per_actor = rewards.ndim == 3
        if rewards.ndim not in (2, 3) or rewards.shape[0] == 0:
            raise ValueError(
                f"rewards: expected shape (G, B) or (G, n, B) with G >= 1, got {rewards.shape}"
            )
        if per_actor and rewards.shape[1] != self.n_actors:
            raise ValueError(
                f"rewards: per-actor batches need one per actor, shape (G, {self.n_actors}, B), "
                f"got {rewards.shape}"
            )
        lead = rewards.shape
        o, a = self.obs_dim, self.action_dim
        expected = {
            "obs": (obs, (*lead, o)),
            "actions": (actions, (*lead, a)),
            "novelty": (novelty, lead),
            "next_obs": (next_obs, (*lead, o)),
            "terminated": (terminated, lead),
        }
        for name, (array, shape) in expected.items():
            if array.shape != shape:
                raise ValueError(
                    f"{name}: expected shape {shape} (from rewards), got {array.shape}"
                )

        def as_tensor(x: np.ndarray, dtype=np.float32) -> Tensor:
            if per_actor:  # row j of the stacks is input actor _order[j]: its batch goes there
                x = x[:, self._order]
            t = torch.from_numpy(np.ascontiguousarray(x, dtype=dtype))
            return t.to(self.device, non_blocking=True) if self.device.type != "cpu" else t

        obs_t, actions_t, next_obs_t = as_tensor(obs), as_tensor(actions), as_tensor(next_obs)
        terminated_t = as_tensor(terminated, bool)
        if per_actor:
            # (G, K, n_k, B): the reward of each actor's own role on its own batch. Row j of the
            # stacks follows kind kinds[j // n_k], and holds input actor _order[j].
            n_k = self.actors_per_kind
            quality_actor = np.empty(self.n_actors, bool)
            quality_actor[self._order] = np.repeat(np.array(self.kinds) == QUALITY, n_k)
            reward = np.where(quality_actor[None, :, None], rewards, novelty)
            reward_t = as_tensor(reward).view(lead[0], len(self.kinds), n_k, lead[2])
        else:
            by_kind = {QUALITY: rewards, DIVERSITY: novelty}
            # (G, K, 1, B): each critic's own reward, broadcast over its kind's actors.
            reward_t = as_tensor(np.stack([by_kind[k] for k in self.kinds], axis=1))[:, :, None]

        critic_losses, q_means, actor_losses = [], [], []
        for g in range(lead[0]):
            loss, q_mean = self._critic_step(
                obs_t[g], actions_t[g], reward_t[g], next_obs_t[g], terminated_t[g]
            )
            critic_losses.append(loss)
            q_means.append(q_mean)
            if self._generation_steps % self.config.policy_delay == 0:
                actor_losses.append(self._actor_step(obs_t[g]))

        no_actor_step = [float("nan")] * len(self.kinds)
        stats = {
            "critic_loss": torch.stack(critic_losses).mean(0).tolist(),
            "q_mean": torch.stack(q_means).mean(0).tolist(),
            "actor_loss": torch.stack(actor_losses).mean(0).tolist()
            if actor_losses
            else no_actor_step,
        }
        return {
            f"{key}/{KIND_NAMES[k]}": values[s]
            for key, values in stats.items()
            for s, k in enumerate(self.kinds)
        }

    def _per_critic(self, x: Tensor) -> Tensor:
        """Per-actor rows ``(n, B, d)`` -> ``(2K, n_k B, d)``: each kind's twins both get the rows
        of that kind's actors (the stacks are grouped by role)."""
        n_kinds = len(self.kinds)
        rows = x.reshape(n_kinds, 1, -1, x.shape[-1])
        return rows.expand(n_kinds, 2, rows.shape[2], x.shape[-1]).reshape(
            2 * n_kinds, rows.shape[2], x.shape[-1]
        )

    def _critic_step(
        self, obs: Tensor, actions: Tensor, reward: Tensor, next_obs: Tensor, terminated: Tensor
    ) -> tuple[Tensor, Tensor]:
        """One critic update of every active kind (eq. 1 with TD3's twins and smoothing).

        Args:
            obs: ``(B, o)`` shared, or ``(n, B, o)`` per actor (role-grouped rows); actions:
            ``([n,] B, a)``; reward: ``(K, 1, B)`` shared or ``(K, n_k, B)`` per actor;
            next_obs: ``([n,] B, o)``; terminated: ``([n,] B)`` bool.

        Returns:
            Detached ``(K,)`` critic losses and ``(K,)`` mean Q at ``(s, a)``.
        """
        cfg, n_kinds, n_k = self.config, len(self.kinds), self.actors_per_kind
        per_actor = obs.dim() == 3
        batch = obs.shape[-2]
        with torch.no_grad():
            target_actors = self._actor_target if cfg.use_target_actor else self._actors
            next_actions = actor_forward(target_actors, next_obs)  # (n, B, a)
            if cfg.target_noise > 0:
                noise = torch.randn(
                    next_actions.shape, generator=self._generator, device=self.device
                )
                noise.mul_(cfg.target_noise).clamp_(-cfg.target_noise_clip, cfg.target_noise_clip)
                next_actions.add_(noise).clamp_(-1.0, 1.0)
            if per_actor:
                # Kind k's twins judge each of kind k's actors at that actor's own s'.
                q_next = critic_forward(
                    self._critic_target,
                    self._per_critic(next_obs),
                    self._per_critic(next_actions).unsqueeze(1),
                )
                terminated = terminated.view(n_kinds, n_k, batch)
            else:
                # Kind k's twins both judge the target actions of kind k's actors only.
                per_critic = (
                    next_actions.view(n_kinds, 1, n_k, batch, -1)
                    .expand(n_kinds, 2, n_k, batch, self.action_dim)
                    .reshape(2 * n_kinds, n_k, batch, self.action_dim)
                )
                q_next = critic_forward(self._critic_target, next_obs, per_critic)
            q_next = q_next.view(n_kinds, 2, n_k, batch)
            targets = critic_targets(reward, terminated, q_next[:, 0], q_next[:, 1], cfg.gamma)

        if per_actor:
            q_pred = critic_forward(
                self._critic, self._per_critic(obs), self._per_critic(actions).unsqueeze(1)
            ).view(n_kinds, 2, n_k, batch)
        else:
            # The critic sees (s, a) once; its prediction is broadcast against the n_k targets.
            batch_actions = actions.expand(2 * n_kinds, 1, batch, self.action_dim)
            q_pred = critic_forward(self._critic, obs, batch_actions).view(n_kinds, 2, 1, batch)
        losses = critic_loss(q_pred, targets)
        self._critic_flat.zero_grad()
        losses.sum().backward()
        _adam_step(self._critic_opt)

        self._total_steps += 1
        self._generation_steps += 1
        if self._total_steps % cfg.target_update_interval == 0:
            _soft_update(self._critic_target_flat, self._critic_flat.flat, cfg.tau)
        return losses.detach(), q_pred.detach().mean(dim=(1, 2, 3))

    def _actor_step(self, obs: Tensor) -> Tensor:
        """One policy step of every actor against Q1 of its role (eq. 2, 5), then target updates.

        Args:
            obs: ``(B, o)`` shared, or ``(n, B, o)``, each actor's own batch (role-grouped).

        Returns:
            Detached ``(K,)`` mean actor loss per kind.
        """
        n_kinds, n_k = len(self.kinds), self.actors_per_kind
        batch = obs.shape[-2]
        policy_actions = actor_forward(self._actors, obs)  # (n, B, a), role-grouped
        if obs.dim() == 3:
            # Kind k's Q1 judges each of its actors' actions at that actor's own states.
            q = critic_forward(
                self._critic_q1,
                obs.reshape(n_kinds, n_k * batch, self.obs_dim),
                policy_actions.reshape(n_kinds, 1, n_k * batch, self.action_dim),
            )
        else:
            q = critic_forward(
                self._critic_q1, obs, policy_actions.view(n_kinds, n_k, batch, self.action_dim)
            )
        losses = actor_loss(q.view(n_kinds, n_k, batch))  # (K, n_k)
        self._actor_flat.zero_grad()
        # Summed, not averaged, over actors: each actor gets exactly its own TD3 gradient.
        losses.sum().backward()
        _adam_step(self._actor_opt)
        if self.config.use_target_actor:
            _soft_update(self._actor_target_flat, self._actor_flat.flat, self.config.tau)
        return losses.detach().mean(dim=1)

    # --- checkpoints --------------------------------------------------------------------------

    def state_dict(self) -> dict[str, Any]:
        """The learner's lasting state (torch.save-able copies): critics, critic targets, critic
        Adam, generator state and step counter. The generation (actors, actor targets, actor
        Adam) is not included: it comes from the archive, and set_generation must follow a load.
        """
        return {
            "kinds": self.kinds,
            "shapes": [tuple(t.shape) for t in self._critic],
            "critic": [t.detach().cpu().clone() for t in self._critic],
            "critic_target": [t.cpu().clone() for t in self._critic_target],
            "critic_optimizer": _to_cpu(copy.deepcopy(self._critic_opt.state_dict())),
            "generator": self._generator.get_state(),
            "total_steps": self._total_steps,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restores ``state_dict()``'s output; the current generation is dropped.

        Raises:
            ValueError: if the state belongs to other kinds or network shapes.
        """
        shapes = [tuple(t.shape) for t in self._critic]
        if tuple(state["kinds"]) != self.kinds or [tuple(s) for s in state["shapes"]] != shapes:
            raise ValueError(
                f"state: kinds {tuple(state['kinds'])} / critic shapes {state['shapes']} do not "
                f"match this learner's {self.kinds} / {shapes}"
            )
        with torch.no_grad():
            torch._foreach_copy_(self._critic, [t.to(self.device) for t in state["critic"]])
            torch._foreach_copy_(
                self._critic_target, [t.to(self.device) for t in state["critic_target"]]
            )
        self._critic_opt.load_state_dict(_flat_adam_state(copy.deepcopy(state["critic_optimizer"])))
        self._generator.set_state(state["generator"])
        self._total_steps = int(state["total_steps"])
        self._actors, self._actor_target, self._actor_opt = None, [], None
        self._actor_flat, self._actor_target_flat = None, None
        self._generation_steps = 0
