"""TD3 for a whole population with shared critics (QD-RL eq. 1 and 2, Appendix A).

Every actor of a generation and every critic of the active kinds (quality, diversity) are stored
as stacked tensors, one per layer (``(n, in, out)`` weights, ``(n, 1, out)`` biases), so that one
population gradient step is a handful of batched matmuls whatever the population size: no Python
loop runs over actors or kinds inside a step. The step itself, its gradients written out by
hand, is :func:`qdray.step.population_step`, run eagerly or compiled (``backend``).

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

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import Tensor

from qdray import step
from qdray.step import actor_loss, critic_loss, critic_targets  # noqa: F401  (re-exported)

QUALITY = 0
DIVERSITY = 1
KIND_NAMES = {QUALITY: "quality", DIVERSITY: "diversity"}
BATCH_MODES = ("per_actor", "shared")
REWARD_SHAPINGS = ("none", "potential")
#: The diversity critic's reward: the novelty itself (the paper) or shaped by its potential.
NOVELTY_SHAPINGS = ("none", "potential")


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
    saturation_penalty: float = field(
        default=0.0,
        metadata={
            "help": "weight w of a penalty on the actor's tanh saturating, added to each actor's "
            "-Q loss: w mean_b sum_j max(0, |u_bj| - saturation_bound)^2 over its pre-tanh "
            "outputs u; a saturated tanh passes back almost no gradient, this pulls it back "
            "(qdray's knob; 0, the paper's and TD3's: no penalty)"
        },
    )
    saturation_bound: float = field(
        default=2.0,
        metadata={
            "help": "|u| the saturation penalty starts at: 2.0, tanh(2) = 0.964, so actions "
            "inside +-0.96 pay nothing"
        },
    )
    actor_lr: float = field(
        default=0.0,
        metadata={
            "help": "Adam learning rate of the actors; 0: td3.lr, as Table 3 has one rate for "
            "both (qdray's knob: an actor slower than its critic follows the critic's settled "
            "slope rather than its fitting error)"
        },
    )
    actor_start_steps: int = field(
        default=0,
        metadata={
            "help": "critic steps over the learner's life before any actor step: the critics "
            "fit the values first, as TD3's start_timesteps gives them data first (qdray's "
            "knob; 0, the paper's: the actors train from the first generation's policy delay)"
        },
    )
    obs_normalization: bool = field(
        default=False,
        metadata={
            "help": "the learner's critics and actors see observations standardised by the "
            "replay buffer's running mean and std (std at least 0.1, as the ME-ES code floors "
            "it), frozen for each update phase; the actors are stored, archived and played in "
            "raw coordinates (the standardisation folded into their first layer), so an "
            "archived policy stays what it was, and the critics are re-expressed when the "
            "statistics move, so their values stay what they were (qdray's knob; false, the "
            "paper's: raw observations)"
        },
    )
    reward_shaping: str = field(
        default="none",
        metadata={
            "help": "the quality critic's reward: 'none' (the env's, the paper's) or "
            "'potential': r + gamma (1 - terminated) Phi(s') - Phi(s) with Phi(s) = R(s) / "
            "(1 - gamma), R(s) the env's reward at s (minus the goal distance): on ANT-MAZE "
            "(d(s) - d(s')) / (1 - gamma), the progress toward the goal, in place of a value "
            "of about -6,000 whose action slope is fitting error. Potential-based shaping keeps "
            "the optimal policy (Ng et al. 1999); the archive, the selection and every reported "
            "number keep the env's reward (qdray's knob)"
        },
    )
    novelty_shaping: str = field(
        default="none",
        metadata={
            "help": "the diversity critic's reward: 'none' (the novelty of the step's outcome, "
            "the paper's r_D) or 'potential': the same shaping with Phi(s) = r_D(s) / (1 - "
            "gamma), r_D(s) the novelty reward of the outcome of state s against the phase's "
            "reference: (r_D(s') - r_D(s)) / (1 - gamma), the gain in novelty a step makes, in "
            "place of a value of about the novelty over 1 - gamma. For a fixed reference (the "
            "phase's) it keeps the diversity critic's optimal policy; the archive and the "
            "selection keep the paper's novelty (qdray's knob)"
        },
    )


def sign_agreement(grads: np.ndarray) -> np.ndarray:
    """How much the critic's action slope agrees in sign across states: for ``grads (n, B, a)``
    (:meth:`PopulationLearner.action_gradients`), ``|mean_b sign(g)|`` averaged over the action
    coordinates, one number per actor in [0, 1]. 1: the slope pushes every coordinate the same
    way at every state, so the actor is driven to one constant action (the bound, under Adam);
    about 0: the push depends on the state, as it must for a gait."""
    return np.abs(np.sign(grads).mean(axis=1)).mean(axis=-1)


# --- flat actor parameters -------------------------------------------------------------------


def layer_sizes(in_dim: int, out_dim: int, hidden: tuple[int, ...]) -> list[tuple[int, int]]:
    """``(fan_in, fan_out)`` of each layer of an MLP ``in -> hidden ... -> out``, input first."""
    dims = [in_dim, *hidden, out_dim]
    return list(zip(dims[:-1], dims[1:], strict=True))


def actor_param_dim(obs_dim: int, action_dim: int, hidden: tuple[int, ...]) -> int:
    """Number of parameters of one actor MLP ``obs -> hidden (ReLU) ... -> action (tanh)``."""
    return sum(i * o + o for i, o in layer_sizes(obs_dim, action_dim, tuple(hidden)))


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
    for fan_in, fan_out in layer_sizes(obs_dim, action_dim, tuple(hidden)):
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


def critic_forward(layers: list[Tensor], obs: Tensor, actions: Tensor) -> Tensor:
    """Q-values of ``C`` stacked critics, each on the same states and ``m`` action sets
    (:func:`qdray.step.critic_forward`, whose first layer computes ``obs @ W1_obs`` once per
    critic for the ``m`` sets).

    Args:
        layers: ``[W1_obs (C, o, h1), W1_act (C, a, h1), b1 (C, 1, h1), W2 (C, h1, h2), b2, ...,
            WL (C, hL, 1), bL (C, 1, 1)]``.
        obs: ``(B, o)``, the same states for every critic, or ``(C, B, o)``, one set per critic.
        actions: ``(C, m, B, a)``; ``actions[c, j]`` is the j-th action set critic ``c`` judges.

    Returns:
        ``(C, m, B)``.
    """
    c, m, batch, _ = actions.shape
    obs = obs if obs.dim() == 3 else obs.expand(c, *obs.shape)
    q, _ = step.critic_forward(layers, obs, actions.reshape(c, m * batch, -1), m)
    return q.view(c, m, batch)


def init_critic_layers(
    n: int, obs_dim: int, action_dim: int, hidden: tuple[int, ...], generator: torch.Generator
) -> list[Tensor]:
    """``n`` stacked critics ``(obs, action) -> hidden (ReLU) ... -> 1`` with nn.Linear's init
    (the first layer drawn whole with fan_in = o + a, then split into its obs and action rows)."""
    layers = []
    for i, (fan_in, fan_out) in enumerate(layer_sizes(obs_dim + action_dim, 1, tuple(hidden))):
        w, b = _uniform_stack(n, fan_in, fan_out, generator)
        if i == 0:
            layers += [w[:, :obs_dim].contiguous(), w[:, obs_dim:].contiguous(), b]
        else:
            layers += [w, b]
    return layers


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
        sizes = layer_sizes(obs_dim, action_dim, tuple(hidden))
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


class _Net:
    """A network's stacked tensors as views of one flat buffer, with Adam's state over it.

    Adam, the target update and a copy each work on the one flat tensor: on small networks that
    is most of what Adam costs (docs/benchmarks.md). Adam and the target lerp work element by
    element, so the values are those of separate tensors.
    """

    def __init__(self, tensors: list[Tensor], device: torch.device) -> None:
        self.shapes = tuple(tuple(t.shape) for t in tensors)
        self.flat = torch.cat([t.detach().reshape(-1) for t in tensors]).to(device)
        self.views = step.split(self.flat, self.shapes)
        self.exp_avg = torch.zeros_like(self.flat)
        self.exp_avg_sq = torch.zeros_like(self.flat)
        # torch's fused Adam counts its steps in a float32 tensor on the parameters' device.
        self.step = torch.zeros((), dtype=torch.float32, device=device)

    def reset(self, tensors: list[Tensor]) -> None:
        """New values in the same buffers, Adam's state zeroed (a fresh optimiser)."""
        with torch.no_grad():
            self.flat.copy_(torch.cat([t.reshape(-1) for t in tensors]))
            self.exp_avg.zero_()
            self.exp_avg_sq.zero_()
            self.step.zero_()

    def adam(self) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        return self.flat, self.exp_avg, self.exp_avg_sq, self.step

    def optimizer_state(self, lr: float) -> dict[str, Any]:
        """Adam's state as ``torch.optim.Adam(fused=True).state_dict()`` of the flat buffer
        writes it (CPU copies), so a checkpoint reads the same either way."""
        state = {}
        if self.step.item() > 0:
            state[0] = {
                "step": self.step.detach().cpu().clone(),
                "exp_avg": self.exp_avg.cpu().clone(),
                "exp_avg_sq": self.exp_avg_sq.cpu().clone(),
            }
        group = {
            "lr": lr,
            "betas": (0.9, 0.999),
            "eps": 1e-8,
            "weight_decay": 0,
            "amsgrad": False,
            "maximize": False,
            "foreach": None,
            "capturable": False,
            "differentiable": False,
            "fused": True,
            "decoupled_weight_decay": False,
            "params": [0],
        }
        return {"state": state, "param_groups": [group]}

    def load_optimizer_state(self, state: dict[str, Any]) -> None:
        """Restores :meth:`optimizer_state`'s output, or a torch Adam state over the network's
        separate tensors (checkpoints written before the flat buffer)."""
        flat_state = _flat_adam_state(state)["state"]
        with torch.no_grad():
            if flat_state:
                saved = flat_state[0]
                self.exp_avg.copy_(saved["exp_avg"])
                self.exp_avg_sq.copy_(saved["exp_avg_sq"])
                self.step.copy_(torch.as_tensor(saved["step"], dtype=torch.float32))
            else:
                self.exp_avg.zero_()
                self.exp_avg_sq.zero_()
                self.step.zero_()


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
        backend: str = "eager",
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
        if config.batch_mode not in BATCH_MODES:
            raise ValueError(
                f"batch_mode: expected one of {BATCH_MODES}, got {config.batch_mode!r}"
            )
        self.config = config
        self.obs_dim, self.action_dim = obs_dim, action_dim
        self.n_actors, self.kinds = n_actors, kinds
        self.actors_per_kind = n_actors // len(kinds)
        self._actor_sizes = layer_sizes(obs_dim, action_dim, tuple(config.actor_hidden))
        self.device = torch.device(device)
        self._generator = torch.Generator().manual_seed(int(seed))

        critic = init_critic_layers(
            2 * len(kinds), obs_dim, action_dim, tuple(config.critic_hidden), self._generator
        )
        self._critic_net = _Net(critic, self.device)
        self._critic = self._critic_net.views
        if self.device.type != "cpu":
            # Drawing the smoothing noise on the device: no host-to-device copy per step.
            self._generator = torch.Generator(device=self.device).manual_seed(int(seed))
        self._critic_target_flat = self._critic_net.flat.clone()
        self._critic_target = step.split(self._critic_target_flat, self._critic_net.shapes)
        self._total_steps = 0  # critic steps over the learner's life (drives target updates)
        # The observations' standardisation (td3.obs_normalization): the networks inside the
        # learner see (s - mean) / std; the identity until set_normalizer moves it.
        self._obs_mean = torch.zeros(obs_dim, device=self.device)
        self._obs_std = torch.ones(obs_dim, device=self.device)

        self._actor_net: _Net | None = None
        self._actors: list[Tensor] | None = None
        self._actor_target_flat: Tensor | None = None
        self._actor_target: list[Tensor] = []
        self._order = np.arange(n_actors)  # row j of the stacks is input actor _order[j]
        self._generation_steps = 0  # critic steps in this generation (drives the policy delay)

        actor_shapes = tuple(
            shape for i, o in self._actor_sizes for shape in ((n_actors, i, o), (n_actors, 1, o))
        )
        self.spec = step.StepSpec(
            n_kinds=len(kinds),
            actors_per_kind=self.actors_per_kind,
            obs_dim=obs_dim,
            action_dim=action_dim,
            critic_shapes=self._critic_net.shapes,
            actor_shapes=actor_shapes,
            gamma=config.gamma,
            tau=config.tau,
            lr=config.lr,
            actor_lr=config.actor_lr or config.lr,
            target_noise=config.target_noise,
            target_noise_clip=config.target_noise_clip,
            use_target_actor=config.use_target_actor,
            saturation_penalty=config.saturation_penalty,
            saturation_bound=config.saturation_bound,
        )
        #: how the step runs (:func:`qdray.step.make_runner`): its ``backend`` and why it fell
        #: back (``fallback_reason``), ``compile_seconds`` and ``graphs`` once it ran
        per_actor = config.batch_mode == "per_actor"
        flag_sets = [
            step.Flags(per_actor, with_actor, target)
            for with_actor in {True, config.policy_delay == 1 and not config.actor_start_steps}
            for target in {True, config.target_update_interval == 1}
        ]
        self.runner = step.make_runner(backend, self.spec, self.device, flag_sets)

    @property
    def backend(self) -> str:
        """What runs the step: "eager", "compile", "cuda_graph" or "cuda_graph(eager)"."""
        return self.runner.backend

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
        layers = unflatten_layers(flat, self._actor_sizes)
        if self.config.obs_normalization:
            # x @ W + b = ((x - mean) / std) @ (std W) + (b + mean @ W): the same policy, its
            # first layer over standardised observations.
            w, b = layers[0], layers[1]
            layers[1] = b + torch.matmul(self._obs_mean, w).unsqueeze(1)
            layers[0] = w * self._obs_std[None, :, None]
        if self._actor_net is None:
            self._actor_net = _Net(layers, self.device)
            if self.config.use_target_actor:
                self._actor_target_flat = self._actor_net.flat.clone()
                self._actor_target = step.split(self._actor_target_flat, self.spec.actor_shapes)
        else:
            # The same buffers for every generation: a captured CUDA graph keeps reading them.
            self._actor_net.reset(layers)
            if self._actor_target_flat is not None:
                self._actor_target_flat.copy_(self._actor_net.flat)
        self._actors = self._actor_net.views
        self._generation_steps = 0

    def actor_params(self) -> np.ndarray:
        """``(n, p)`` float32 flat parameters of the generation, in set_generation's order."""
        self._require_generation()
        layers = list(self._actors)
        if self.config.obs_normalization:  # back to raw observations (set_generation's inverse)
            w = layers[0] / self._obs_std[None, :, None]
            layers[0], layers[1] = w, layers[1] - torch.matmul(self._obs_mean, w).unsqueeze(1)
        flat = flatten_layers(layers).cpu().numpy()
        out = np.empty_like(flat)
        out[self._order] = flat
        return out

    def set_normalizer(self, mean: np.ndarray, std: np.ndarray) -> None:
        """The observations' standardisation from now on (``td3.obs_normalization``): the
        learner's networks see ``(s - mean) / std``. The critics and their targets are
        re-expressed so that each computes the same values of raw observations as before (their
        first layer's observation rows and bias; Adam's moments of those rows rescaled with
        them); the generation must be set again after it (set_generation folds the new
        statistics into the actors)."""
        mean_t = torch.as_tensor(np.asarray(mean, np.float32), device=self.device)
        std_t = torch.as_tensor(np.asarray(std, np.float32), device=self.device)
        if mean_t.shape != (self.obs_dim,) or std_t.shape != (self.obs_dim,):
            raise ValueError(f"mean, std: expected shape ({self.obs_dim},) each")
        if not bool((std_t > 0).all()):
            raise ValueError("std: every coordinate must be > 0")
        ratio = std_t / self._obs_std  # new std over old
        shift = (mean_t - self._obs_mean) / self._obs_std
        exp_avg = step.split(self._critic_net.exp_avg, self._critic_net.shapes)
        exp_avg_sq = step.split(self._critic_net.exp_avg_sq, self._critic_net.shapes)
        with torch.no_grad():
            for layers in (self._critic, self._critic_target):
                w, b = layers[0], layers[2]  # (C, o, h1) observation rows, (C, 1, h1)
                b.add_(torch.matmul(shift, w).unsqueeze(1))
                w.mul_(ratio[None, :, None])
            # A row's gradient scales inversely with its parameter's scale.
            exp_avg[0].div_(ratio[None, :, None])
            exp_avg_sq[0].div_(ratio.square()[None, :, None])
            self._obs_mean.copy_(mean_t)
            self._obs_std.copy_(std_t)
        self._actors = None  # its first layer was folded with the old statistics

    def _standardised(self, obs: Tensor) -> Tensor:
        if not self.config.obs_normalization:
            return obs
        return (obs - self._obs_mean) / self._obs_std

    def action_gradients(self, obs: np.ndarray) -> np.ndarray:
        """Each actor's critic slope at its own actions: ``dQ_1/da`` of its role's twin 1 at
        ``(s, pi_i(s))`` for the states ``obs (B, o)``, ``(n, B, a)`` in set_generation's order.
        What the actor step follows (a diagnostic; the step itself is :mod:`qdray.step`'s)."""
        self._require_generation()
        n, spec = self.n_actors, self.spec
        with torch.no_grad():
            states = torch.as_tensor(np.asarray(obs, np.float32), device=self.device)
            states = self._standardised(states)
            batch = states.shape[0]
            actions, _ = step.actor_forward(self._actors, states.expand(n, batch, spec.obs_dim))
            q1_layers = [t[0::2] for t in self._critic]
            kinds = len(self.kinds)
            x = step.critic_input(
                states.expand(kinds, batch, spec.obs_dim).repeat(1, self.actors_per_kind, 1),
                actions.reshape(kinds, self.actors_per_kind * batch, spec.action_dim),
            )
            _, hidden = step.critic_forward(q1_layers, x)
            ones = torch.ones(kinds, self.actors_per_kind * batch, device=self.device)
            grads = step.critic_action_grad(q1_layers, hidden, ones).reshape(
                n, batch, spec.action_dim
            )
        out = np.empty((n, batch, spec.action_dim), np.float32)
        out[self._order] = grads.cpu().numpy()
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
        obs_t, next_obs_t = self._standardised(obs_t), self._standardised(next_obs_t)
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

        cfg = self.config
        noise_shape = (self.n_actors, lead[-1], self.action_dim)
        critic, actor = self._critic_net.adam(), self._actor_net.adam()
        stats, actor_steps = [], 0
        for g in range(lead[0]):
            self._total_steps += 1
            self._generation_steps += 1
            # The delayed actor step, once the critics have had td3.actor_start_steps.
            with_actor = (
                self._generation_steps % cfg.policy_delay == 0
                and self._total_steps > cfg.actor_start_steps
            )
            noise = None
            if cfg.target_noise > 0:
                noise = self._target_noise(noise_shape)
            stats.append(
                self.runner(
                    step.Flags(
                        per_actor=per_actor,
                        with_actor=with_actor,
                        update_critic_target=self._total_steps % cfg.target_update_interval == 0,
                    ),
                    critic,
                    self._critic_target_flat,
                    actor,
                    self._actor_target_flat,
                    obs_t[g],
                    actions_t[g],
                    reward_t[g],
                    next_obs_t[g],
                    terminated_t[g],
                    noise,
                )
            )
            actor_steps += with_actor
        # (3, K): critic loss, mean Q, actor loss summed over the phase's steps; one transfer
        total = torch.stack(stats).sum(0).cpu()
        critic_losses = (total[0] / lead[0]).tolist()
        q_means = (total[1] / lead[0]).tolist()
        actor_losses = (total[2] / actor_steps).tolist() if actor_steps else None
        no_actor_step = [float("nan")] * len(self.kinds)
        per_kind = {
            "critic_loss": critic_losses,
            "q_mean": q_means,
            "actor_loss": actor_losses or no_actor_step,
        }
        return {
            f"{key}/{KIND_NAMES[k]}": values[s]
            for key, values in per_kind.items()
            for s, k in enumerate(self.kinds)
        }

    def _target_noise(self, shape: tuple[int, int, int]) -> Tensor:
        """One step's standard normal draws for the target smoothing, ``(n, B, a)``, row ``j``
        for the stacks' row ``j`` (input actor ``_order[j]``), from the learner's generator.
        The one place the learner draws them, so that a test can put in draws of its own and
        share them with a reference TD3 written apart (tests/td3_reference_test.py)."""
        return torch.randn(shape, generator=self._generator, device=self.device)

    # --- checkpoints --------------------------------------------------------------------------

    def state_dict(self) -> dict[str, Any]:
        """The learner's lasting state (torch.save-able copies): critics, critic targets, critic
        Adam, generator state (loadable on a CPU or a GPU: :func:`restore_generator`) and step
        counter. The generation (actors, actor targets, actor Adam) is not included: it comes
        from the archive, and set_generation must follow a load.
        """
        return {
            "kinds": self.kinds,
            "shapes": [tuple(t.shape) for t in self._critic],
            "critic": [t.detach().cpu().clone() for t in self._critic],
            "critic_target": [t.cpu().clone() for t in self._critic_target],
            "critic_optimizer": self._critic_net.optimizer_state(self.config.lr),
            "generator": generator_state(self._generator),
            "total_steps": self._total_steps,
            "obs_mean": self._obs_mean.cpu().clone(),
            "obs_std": self._obs_std.cpu().clone(),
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
        self._critic_net.load_optimizer_state(state["critic_optimizer"])
        restore_generator(self._generator, state["generator"])
        self._total_steps = int(state["total_steps"])
        if "obs_mean" in state:  # checkpoints from before td3.obs_normalization: the identity
            self._obs_mean.copy_(state["obs_mean"].to(self.device))
            self._obs_std.copy_(state["obs_std"].to(self.device))
        self._actors = None  # the buffers stay, for the next generation
        self._generation_steps = 0


# --- the generator in a checkpoint: portable between a CPU and a GPU ---------------------------
#
# The smoothing noise comes from a generator on the learner's device (no host-to-device copy a
# step): a CPU's Mersenne Twister (a 5,056-byte state) or a GPU's Philox (16 bytes: its seed and
# its offset). They draw other normals from the same seed, and neither state converts into the
# other, so a checkpoint keeps the generator's own state with the kind of device it is for:
#
# - on the same kind of device the state is set as it was, and the resumed run draws what the
#   uninterrupted one would have, bit for bit (on the same machine, as a run is reproducible);
# - on the other kind (a GPU run resumed on a CPU, or the reverse) the generator is seeded afresh
#   from a hash of the saved state. The run goes on from the checkpoint's critics, targets, Adam
#   state, counters, buffer and archive; only its smoothing noise from then on is another draw
#   of the same distribution: the same for every resume of that checkpoint on that kind of
#   device, but not the draws the other device would have made. Nothing could give those (the
#   CPU does not run Philox's kernel), and the devices' float sums differ in their last bits
#   anyway, so across devices "the same run" is the same state carried on, not the same bits.
#
# Checkpoints from before this record hold the bare state; its size tells its kind.

#: the size of a CUDA generator's state (Philox: a 64-bit seed and a 64-bit offset), in bytes
PHILOX_STATE_BYTES = 16


def generator_state(generator: torch.Generator) -> dict[str, Any]:
    """What a checkpoint keeps of a generator: ``{"device": "cpu" or "cuda", "state": its
    get_state()}``, which :func:`restore_generator` loads on either kind of device."""
    return {"device": generator.device.type, "state": generator.get_state()}


def restore_generator(generator: torch.Generator, saved: dict[str, Any] | Tensor) -> None:
    """Sets ``generator`` from :func:`generator_state`'s record, or from a bare state (older
    checkpoints): as it was if it belongs to ``generator``'s kind of device, else seeded afresh
    from the saved state (:func:`reseed_from`; see the comment above)."""
    if isinstance(saved, dict):
        kind, state = saved["device"], saved["state"]
    else:  # the bare state of an older checkpoint: a CUDA generator's is 16 bytes
        state = saved
        kind = "cuda" if state.numel() == PHILOX_STATE_BYTES else "cpu"
    if kind == generator.device.type:
        generator.set_state(state)
    else:
        generator.manual_seed(reseed_from(state))


def reseed_from(state: Tensor) -> int:
    """A 64-bit seed hashed from a generator's state (numpy's SeedSequence over its bytes): the
    same for the same state, another for another checkpoint of the run."""
    raw = state.detach().cpu().contiguous().view(torch.uint8).numpy().tobytes()
    raw += b"\0" * (-len(raw) % 4)
    words = np.frombuffer(raw, dtype=np.uint32)
    return int(np.random.SeedSequence(words.tolist()).generate_state(1, np.uint64)[0])
