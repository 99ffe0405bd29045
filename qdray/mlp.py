"""The ME-ES code's policy network, on qdray's flat parameter layout: what the ES family plays by
default (``es.policy = "me-es"``), and what a picture of one of its episodes replays.

The network is the ME-ES code's ``ControllerAndEnv`` (uber-research/Map-Elites-Evolutionary,
``es_modular/interaction/model.py``): ``h = tanh(h @ W + b)`` for every layer, the output layer
too, so an action lies in [-1, 1]. Its flat parameters are laid out as QD-TD3's actor's
(:mod:`qdray.td3`): ``[W1 (in, h1) row-major, b1, W2, b2, ...]``, which is also the order in which
that code cuts its parameter vector. Only the hidden layers' nonlinearity differs from QD-TD3's
actor (tanh, not ReLU), so the two have the same number of parameters.

- :func:`normc_params`: the ME-ES code's ``get_normc_model_params``: each layer's weights a
  Gaussian draw whose every column (the weights into one unit) is rescaled to the norm
  ``scale`` (0.01), the biases 0. So the starting network is almost zero, and ES's noise of
  std 0.02 per parameter is many times its weights.
- :func:`fold_normalisation`: a network that reads normalised observations ``(s - mean) / std``
  written as one that reads raw ones (the first layer is linear), so that an archived policy is
  a plain network with nothing stored beside it.
- :class:`TanhPolicies`: ``n`` such networks stepped together, one batched inference per env
  step, as :class:`qdray.td3.BatchedActors` steps QD-TD3's actors.
"""

from __future__ import annotations

import numpy as np
import torch

from qdray.td3 import actor_param_dim, layer_sizes, unflatten_layers


def normc_params(
    n: int,
    obs_dim: int,
    action_dim: int,
    hidden: tuple[int, ...],
    rng: np.random.Generator,
    scale: float = 0.01,
) -> np.ndarray:
    """``n`` fresh networks, ``(n, p)`` float32: every layer's ``(fan_in, fan_out)`` weights
    drawn standard normal, each column then rescaled to the norm ``scale``
    (``w *= scale / sqrt(sum_i w_i^2)``, the sum over the column's ``fan_in`` entries), biases
    0; layer by layer, input first, each network drawn whole before the next."""
    out = np.zeros((n, actor_param_dim(obs_dim, action_dim, tuple(hidden))), dtype=np.float32)
    for row in out:
        at = 0
        for fan_in, fan_out in layer_sizes(obs_dim, action_dim, tuple(hidden)):
            w = rng.standard_normal((fan_in, fan_out)).astype(np.float32)
            w *= scale / np.sqrt(np.square(w).sum(axis=0, keepdims=True))
            row[at : at + fan_in * fan_out] = w.ravel()
            at += fan_in * fan_out + fan_out  # the biases stay 0
    return out


def fold_normalisation(
    params: np.ndarray,
    mean: np.ndarray,
    std: np.ndarray,
    obs_dim: int,
    action_dim: int,
    hidden: tuple[int, ...],
) -> np.ndarray:
    """Networks ``params`` ``(n, p)`` (or ``(p,)``) that read ``(s - mean) / std``, as networks
    that read ``s``: the first layer's ``W1`` becomes ``W1 / std`` (row ``i`` divided by
    ``std_i``) and its ``b1`` becomes ``b1 - (mean / std) @ W1``; the other layers stay. The same
    function of ``s``, up to float32 rounding, for QD-TD3's actor as for the ME-ES network."""
    params = np.asarray(params, dtype=np.float32)
    flat = np.atleast_2d(params).copy()
    fan_in, fan_out = layer_sizes(obs_dim, action_dim, tuple(hidden))[0]
    if flat.shape[1] != actor_param_dim(obs_dim, action_dim, tuple(hidden)):
        raise ValueError(f"params: expected {actor_param_dim(obs_dim, action_dim, hidden)} per row")
    mean = np.asarray(mean, dtype=np.float64).reshape(-1, fan_in)
    std = np.asarray(std, dtype=np.float64).reshape(-1, fan_in)
    w = flat[:, : fan_in * fan_out].reshape(-1, fan_in, fan_out).astype(np.float64)
    b = flat[:, fan_in * fan_out : fan_in * fan_out + fan_out].astype(np.float64)
    shift = np.einsum("ni,nio->no", np.broadcast_to(mean / std, (len(w), fan_in)), w)
    flat[:, : fan_in * fan_out] = (w / std[:, :, None]).reshape(len(w), -1)
    flat[:, fan_in * fan_out : fan_in * fan_out + fan_out] = b - shift
    return flat.reshape(params.shape)


class TanhPolicies:
    """``n`` ME-ES networks evaluated together, each on its own observation.

    Args:
        params: ``(n, p)`` flat parameters (the module's layout).
        obs_dim, action_dim: observation and action sizes.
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
        layers = unflatten_layers(torch.from_numpy(np.asarray(params, dtype=np.float32)), sizes)
        self._layers = list(zip(layers[0::2], layers[1::2], strict=True))
        # One output buffer per layer, reused by every call (act runs once per env step).
        self._buffers = [torch.empty(self.n_actors, 1, out) for _, out in sizes]
        self._actions = self._buffers[-1].numpy().reshape(self.n_actors, action_dim)

    @torch.no_grad()
    def act(self, obs: np.ndarray) -> np.ndarray:
        """Actions of network ``i`` on ``obs[i]``: ``(n, o)`` -> ``(n, a)`` float32 in [-1, 1],
        a fresh array."""
        if obs.shape != (self.n_actors, self.obs_dim):
            raise ValueError(
                f"obs: expected shape {(self.n_actors, self.obs_dim)}, got {obs.shape}"
            )
        h = torch.from_numpy(np.ascontiguousarray(obs, dtype=np.float32)).view(
            self.n_actors, 1, self.obs_dim
        )
        for (w, b), out in zip(self._layers, self._buffers, strict=True):
            h = torch.baddbmm(b, h, w, out=out).tanh_()
        return self._actions.copy()
