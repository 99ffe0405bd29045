"""Tests of qdray/td3.py: hand-computed losses, and the vectorised learner against a plain
per-actor TD3 written with separate torch networks."""

import copy
import io

import numpy as np
import pytest
import torch
from conftest import no_gpu, random_batches
from torch import nn

from qdray import step as step_module
from qdray.td3 import (
    DIVERSITY,
    QUALITY,
    BatchedActors,
    PopulationLearner,
    TD3Config,
    actor_loss,
    actor_param_dim,
    critic_loss,
    critic_targets,
    flatten_layers,
    init_actor_params,
    reseed_from,
    restore_generator,
    sign_agreement,
    unflatten_layers,
)

OBS, ACT, HIDDEN, BATCH = 3, 2, (5, 4), 6


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _phase(
    g: int, seed: int = 0, batch: int = BATCH, actors: int | None = None
) -> tuple[np.ndarray, ...]:
    """Random (obs, actions, rewards, novelty, next_obs, terminated), ``g`` steps: one shared
    batch a step, or with ``actors`` one batch per actor, ``(g, actors, batch, ...)``."""
    lead = (g, batch) if actors is None else (g, actors, batch)
    return random_batches(np.random.default_rng(seed), lead, OBS, ACT)


def _learner(seed: int = 0, kinds=(QUALITY, DIVERSITY), n: int = 4, **cfg) -> PopulationLearner:
    config = TD3Config(actor_hidden=HIDDEN, critic_hidden=HIDDEN, batch_size=BATCH, **cfg)
    return PopulationLearner(config, OBS, ACT, n, kinds, seed)


# --- pure losses --------------------------------------------------------------------------------


def test_critic_targets_by_hand():
    reward = torch.tensor([1.0, 2.0])
    terminated = torch.tensor([False, True])
    q1 = torch.tensor([3.0, 5.0])
    q2 = torch.tensor([4.0, 1.0])
    # Sample 0: 1 + 0.5 * min(3, 4) = 2.5. Sample 1 is terminal: 2 + 0 = 2.
    y = critic_targets(reward, terminated, q1, q2, gamma=0.5)
    assert torch.allclose(y, torch.tensor([2.5, 2.0]))


def test_critic_loss_by_hand():
    # One shared batch: each twin's one prediction per sample, against both actors' targets.
    q_pred = torch.tensor([[[1.0, 2.0]], [[0.0, 1.0]]])  # (twins, 1, B)
    targets = torch.tensor([[1.0, 1.0], [2.0, 3.0]])  # (actors, B)
    # Twin 1: errors (0, 1) and (-1, -1) -> mean of squares (0 + 1 + 1 + 1) / 4 = 0.75.
    # Twin 2: errors (-1, 0) and (-2, -2) -> (1 + 0 + 4 + 4) / 4 = 2.25. Sum: 3.0.
    assert critic_loss(q_pred, targets).item() == pytest.approx(3.0)
    # Batched over kinds: a second kind with zero error adds a 0 entry.
    stacked = critic_loss(
        torch.stack([q_pred, torch.ones(2, 1, 2)]), torch.stack([targets, torch.ones(2, 2)])
    )
    assert torch.allclose(stacked, torch.tensor([3.0, 0.0]))


def test_critic_loss_by_hand_per_actor_batches():
    # Two actors, each with its own batch of 2: each twin predicts at each actor's own (s, a).
    q_pred = torch.tensor([[[1.0, 2.0], [3.0, 0.0]], [[0.0, 0.0], [1.0, 1.0]]])  # (twins, M, B)
    targets = torch.tensor([[1.0, 1.0], [2.0, 3.0]])  # (actors, B)
    # Twin 1: actor 0 errors (0, 1), actor 1 errors (1, -3) -> (0 + 1 + 1 + 9) / 4 = 2.75.
    # Twin 2: actor 0 errors (-1, -1), actor 1 errors (-1, -2) -> (1 + 1 + 1 + 4) / 4 = 1.75.
    assert critic_loss(q_pred, targets).item() == pytest.approx(4.5)


def test_actor_loss_by_hand():
    q = torch.tensor([[1.0, 3.0], [2.0, -4.0]])  # (actors, B)
    # -mean: -(1 + 3) / 2 = -2 and -(2 - 4) / 2 = 1.
    assert torch.allclose(actor_loss(q), torch.tensor([-2.0, 1.0]))


# --- flat parameters and inference --------------------------------------------------------------


def test_actor_param_dim_by_hand():
    # 2*64 + 64 + 64*32 + 32 + 32*2 + 2 = 2338.
    assert actor_param_dim(2, 2, (64, 32)) == 2338


def _reference_actor(flat: np.ndarray) -> nn.Sequential:
    """One actor as a plain nn.Sequential built from its flat row [W1 (in, out), b1, ...]."""
    dims = [OBS, *HIDDEN, ACT]
    modules, offset = [], 0
    for i, (fan_in, fan_out) in enumerate(zip(dims[:-1], dims[1:], strict=True)):
        linear = nn.Linear(fan_in, fan_out)
        w = flat[offset : offset + fan_in * fan_out].reshape(fan_in, fan_out)
        offset += fan_in * fan_out
        b = flat[offset : offset + fan_out]
        offset += fan_out
        with torch.no_grad():
            linear.weight.copy_(torch.from_numpy(w.T.copy()))
            linear.bias.copy_(torch.from_numpy(b.copy()))
        modules += [linear, nn.ReLU() if i < len(HIDDEN) else nn.Tanh()]
    return nn.Sequential(*modules)


def test_flat_round_trip_and_init_bounds():
    params = init_actor_params(3, OBS, ACT, HIDDEN, _gen(0))
    assert params.shape == (3, actor_param_dim(OBS, ACT, HIDDEN)) and params.dtype == np.float32
    sizes = [(OBS, 5), (5, 4), (4, ACT)]
    layers = unflatten_layers(torch.from_numpy(params), sizes)
    assert [tuple(t.shape) for t in layers] == [
        (3, 3, 5),
        (3, 1, 5),
        (3, 5, 4),
        (3, 1, 4),
        (3, 4, 2),
        (3, 1, 2),
    ]
    assert np.array_equal(flatten_layers(layers).numpy(), params)
    # First layer (fan_in 3): weights and biases inside +-1/sqrt(3).
    first = params[:, : 3 * 5 + 5]
    assert np.abs(first).max() <= 1 / np.sqrt(3) and np.abs(first).max() > 0.3
    assert np.array_equal(init_actor_params(3, OBS, ACT, HIDDEN, _gen(0)), params)


def test_batched_actors_match_per_actor_forward():
    params = init_actor_params(3, OBS, ACT, HIDDEN, _gen(1))
    obs = np.random.default_rng(0).normal(size=(3, OBS)).astype(np.float32)
    actions = BatchedActors(params, OBS, ACT, HIDDEN).act(obs)
    expected = np.stack(
        [_reference_actor(params[i])(torch.from_numpy(obs[i])).detach().numpy() for i in range(3)]
    )
    assert actions.shape == (3, ACT) and actions.dtype == np.float32
    np.testing.assert_allclose(actions, expected, atol=1e-6)


# --- the learner against a per-actor reference --------------------------------------------------


def _reference_critics(state: dict) -> list[nn.Sequential]:
    """The learner's stacked critics as separate nn.Sequential, [k0.Q1, k0.Q2, k1.Q1, ...]."""
    layers = state["critic"]
    nets = []
    for c in range(layers[0].shape[0]):
        weights = [torch.cat([layers[0][c], layers[1][c]], 0), *layers[3::2]]
        weights = [w[c] if i else w for i, w in enumerate(weights)]
        biases = [b[c, 0] for b in layers[2::2]]
        modules = []
        for i, (w, b) in enumerate(zip(weights, biases, strict=True)):
            linear = nn.Linear(*w.shape)
            with torch.no_grad():
                linear.weight.copy_(w.T)
                linear.bias.copy_(b)
            modules += [linear, nn.ReLU()] if i < len(biases) - 1 else [linear]
        nets.append(nn.Sequential(*modules))
    return nets


def _soft(target: nn.Module, net: nn.Module, tau: float) -> None:
    with torch.no_grad():
        for t, p in zip(target.parameters(), net.parameters(), strict=True):
            t.mul_(1 - tau).add_(tau * p)


def _reference_step(actors, actor_targets, critics, critic_targets_, roles, kinds, batches, cfg):
    """Plain TD3 with shared critics: loops over kinds, twins and actors (target noise 0).
    ``batches[i]`` is actor i's batch (the same one for all with a shared batch); a critic's
    loss is the mean over its actors of each one's TD3 loss on its own batch. Returns the
    critic loss of each kind (twins summed)."""
    batches = [tuple(torch.as_tensor(x) for x in b) for b in batches]
    losses = []
    for slot, kind in enumerate(kinds):
        members = [i for i in range(len(actors)) if roles[i] == kind]
        with torch.no_grad():
            ys = []
            for i in members:
                _, _, r, nov, s2, done = batches[i]
                sa2 = torch.cat([s2, actor_targets[i](s2)], 1)
                q_next = torch.minimum(
                    critic_targets_[2 * slot](sa2), critic_targets_[2 * slot + 1](sa2)
                ).squeeze(1)
                reward = r if kind == QUALITY else nov
                ys.append(reward + cfg.gamma * (~done).float() * q_next)
        kind_loss = 0.0
        for twin in (2 * slot, 2 * slot + 1):
            terms = []
            for i, y in zip(members, ys, strict=True):
                s, a = batches[i][:2]
                q = critics[twin](torch.cat([s, a], 1)).squeeze(1)
                terms.append(((q - y) ** 2).mean())
            loss = torch.stack(terms).mean()
            kind_loss += loss.item()
            critics[twin].opt.zero_grad()
            loss.backward()
            critics[twin].opt.step()
            _soft(critic_targets_[twin], critics[twin], cfg.tau)
        losses.append(kind_loss)
    for i, actor in enumerate(actors):
        s = batches[i][0]
        q1 = critics[2 * kinds.index(roles[i])]
        loss = -q1(torch.cat([s, actor(s)], 1)).mean()
        actor.opt.zero_grad()
        loss.backward()
        actor.opt.step()
        _soft(actor_targets[i], actor, cfg.tau)
    return losses


@pytest.mark.parametrize("large_paths", [False, True], ids=["small_layers", "large_layers"])
@pytest.mark.parametrize("batch_mode", ["per_actor", "shared"])
def test_vectorised_learner_matches_per_actor_reference(batch_mode, large_paths, monkeypatch):
    if large_paths:  # the eager value head as one matrix-vector product per critic (ANT-MAZE)
        monkeypatch.setattr(step_module, "LARGE", 0)
    cfg = dict(target_noise=0.0, policy_delay=1, lr=1e-2)
    learner = _learner(seed=3, **cfg)
    params = init_actor_params(4, OBS, ACT, HIDDEN, _gen(4))
    roles = np.array([DIVERSITY, QUALITY, QUALITY, DIVERSITY])  # not grouped: checks the order
    learner.set_generation(params, roles)

    actors = [_reference_actor(p) for p in params]
    actor_targets = [_reference_actor(p) for p in params]
    critics = _reference_critics(learner.state_dict())
    critic_targets_ = _reference_critics(learner.state_dict())
    for net in actors + critics:
        net.opt = torch.optim.Adam(net.parameters(), lr=1e-2)

    per_actor = batch_mode == "per_actor"
    phase = _phase(2, seed=5, actors=4 if per_actor else None)
    learner.update(*phase)
    for g in range(2):
        step = [tuple(x[g, i] if per_actor else x[g] for x in phase) for i in range(4)]
        _reference_step(
            actors,
            actor_targets,
            critics,
            critic_targets_,
            roles,
            (QUALITY, DIVERSITY),
            step,
            learner.config,
        )

    def flat(net):
        return np.concatenate(
            [
                np.concatenate([m.weight.detach().numpy().T.ravel(), m.bias.detach().numpy()])
                for m in net
                if isinstance(m, nn.Linear)
            ]
        )

    np.testing.assert_allclose(
        learner.actor_params(), np.stack([flat(a) for a in actors]), atol=1e-5
    )
    targets = flatten_layers(learner._actor_target).numpy()[np.argsort(learner._order)]
    np.testing.assert_allclose(targets, np.stack([flat(a) for a in actor_targets]), atol=1e-5)
    state = learner.state_dict()
    for key, reference in (("critic", critics), ("critic_target", critic_targets_)):
        got = _reference_critics({"critic": state[key]})
        for net_got, net_ref in zip(got, reference, strict=True):
            for p_got, p_ref in zip(net_got.parameters(), net_ref.parameters(), strict=True):
                torch.testing.assert_close(p_got, p_ref, atol=1e-5, rtol=0)
    # Step 1 moved everything by ~lr: the comparison above is not trivially satisfied.
    assert np.abs(learner.actor_params() - params).max() > 5e-3


def test_critic_loss_on_two_actors_with_their_own_batches_by_hand():
    """One quality critic, two actors, a batch of 2 each: the reported critic loss is the mean
    over the two actors of each one's TD3 loss on its own transitions (computed here by hand
    from the initial networks), not the loss of either batch alone."""
    learner = _learner(seed=1, kinds=(QUALITY,), n=2, target_noise=0.0, policy_delay=1)
    params = init_actor_params(2, OBS, ACT, HIDDEN, _gen(2))
    learner.set_generation(params, np.full(2, QUALITY))
    critics = _reference_critics(learner.state_dict())  # twins Q1, Q2; the targets equal them
    phase = _phase(1, seed=9, batch=2, actors=2)
    s, a, r, _, s2, done = (torch.as_tensor(x[0]) for x in phase)  # (actor, B, ...)

    def loss_of(i: int) -> float:  # actor i's TD3 critic loss on its own batch, twins summed
        with torch.no_grad():
            sa2 = torch.cat([s2[i], _reference_actor(params[i])(s2[i])], 1)
            q_next = torch.minimum(critics[0](sa2), critics[1](sa2)).squeeze(1)
            y = r[i] + 0.99 * (~done[i]).float() * q_next
            sa = torch.cat([s[i], a[i]], 1)
            return sum(((c(sa).squeeze(1) - y) ** 2).mean().item() for c in critics)

    out = learner.update(*phase)
    expected = (loss_of(0) + loss_of(1)) / 2
    assert out["critic_loss/quality"] == pytest.approx(expected, rel=1e-5)
    assert abs(loss_of(0) - loss_of(1)) > 1e-3 * expected  # two batches that differ


def test_per_actor_batches_must_have_one_batch_per_actor():
    learner = _learner()
    learner.set_generation(init_actor_params(4, OBS, ACT, HIDDEN, _gen(0)), np.arange(4) % 2)
    with pytest.raises(ValueError, match="one per actor"):
        learner.update(*_phase(1, actors=3))


def test_policy_delay():
    learner = _learner(policy_delay=2)
    params = init_actor_params(4, OBS, ACT, HIDDEN, _gen(0))
    learner.set_generation(params, np.array([QUALITY, QUALITY, DIVERSITY, DIVERSITY]))
    critic_before = learner.state_dict()["critic"]
    out = learner.update(*_phase(1))
    # Step 1: the critics moved, the actors did not (no actor step: NaN actor loss).
    assert not torch.equal(learner.state_dict()["critic"][0], critic_before[0])
    assert np.array_equal(learner.actor_params(), params)
    assert np.isnan(out["actor_loss/quality"])
    out = learner.update(*_phase(1, seed=1))
    # Step 2: the delayed actor step ran.
    assert not np.array_equal(learner.actor_params(), params)
    assert set(out) == {
        f"{key}/{kind}"
        for key in ("critic_loss", "actor_loss", "q_mean")
        for kind in ("quality", "diversity")
    }
    assert all(np.isfinite(v) for v in out.values())


def test_set_generation_rejects_unequal_roles():
    learner = _learner()
    params = init_actor_params(4, OBS, ACT, HIDDEN, _gen(0))
    with pytest.raises(ValueError, match="roles"):
        learner.set_generation(params, np.array([QUALITY, QUALITY, QUALITY, DIVERSITY]))
    # A single-kind learner (D-TD3) takes only that kind.
    with pytest.raises(ValueError, match="roles"):
        _learner(kinds=(DIVERSITY,)).set_generation(params, np.array([DIVERSITY] * 3 + [QUALITY]))
    _learner(kinds=(DIVERSITY,)).set_generation(params, np.full(4, DIVERSITY))


def test_single_kind_learner_reports_its_kind_only():
    learner = _learner(kinds=(QUALITY,))
    learner.set_generation(init_actor_params(4, OBS, ACT, HIDDEN, _gen(0)), np.full(4, QUALITY))
    out = learner.update(*_phase(2))
    assert set(out) == {"critic_loss/quality", "actor_loss/quality", "q_mean/quality"}


def test_determinism_same_seed_same_results():
    params = init_actor_params(4, OBS, ACT, HIDDEN, _gen(0))
    roles = np.array([QUALITY, DIVERSITY, QUALITY, DIVERSITY])
    results = []
    for _ in range(2):
        learner = _learner(seed=7)  # default config: target noise on, drawn from the generator
        learner.set_generation(params, roles)
        out = learner.update(*_phase(4))
        results.append((out, learner.actor_params(), learner.state_dict()["critic"]))
    (out_a, actors_a, critic_a), (out_b, actors_b, critic_b) = results
    assert out_a == out_b
    assert np.array_equal(actors_a, actors_b)
    assert all(torch.equal(x, y) for x, y in zip(critic_a, critic_b, strict=True))
    # Another seed gives other critics (the seed is used).
    other = _learner(seed=8).state_dict()["critic"][0]
    assert not torch.equal(other, _learner(seed=7).state_dict()["critic"][0])


#: The generation of the checkpoint tests.
_PARAMS = init_actor_params(4, OBS, ACT, HIDDEN, _gen(0))
_ROLES = np.array([QUALITY, QUALITY, DIVERSITY, DIVERSITY])


def _trained_learner() -> PopulationLearner:
    learner = _learner(seed=1)
    learner.set_generation(_PARAMS, _ROLES)
    learner.update(*_phase(3))
    return learner


def _go_on(learner: PopulationLearner) -> tuple[dict[str, float], np.ndarray]:
    """A new generation (the same one) and three more steps: their losses and the actors."""
    learner.set_generation(_PARAMS, _ROLES)
    return learner.update(*_phase(3, seed=2)), learner.actor_params()


def _assert_go_on_alike(a: PopulationLearner, b: PopulationLearner) -> dict[str, float]:
    (loss_a, actors_a), (loss_b, actors_b) = _go_on(a), _go_on(b)
    assert loss_a == loss_b
    assert np.array_equal(actors_a, actors_b)
    return loss_a


def test_state_dict_round_trip_continues_identically():
    original = _trained_learner()

    buffer = io.BytesIO()
    torch.save(original.state_dict(), buffer)
    buffer.seek(0)
    restored = _learner(seed=99)
    restored.load_state_dict(torch.load(buffer))
    with pytest.raises(RuntimeError, match="set_generation"):
        restored.update(*_phase(1))  # the generation is not part of a checkpoint

    _assert_go_on_alike(original, restored)
    for x, y in zip(original.state_dict()["critic"], restored.state_dict()["critic"], strict=True):
        assert torch.equal(x, y)


def test_a_checkpoint_with_adam_state_per_tensor_loads_and_continues_identically():
    # Checkpoints written before the flat parameter buffer hold one Adam state per critic tensor.
    original = _trained_learner()
    saved = copy.deepcopy(original.state_dict())
    state = copy.deepcopy(saved)
    flat = state["critic_optimizer"]
    sizes = [t.numel() for t in state["critic"]]
    per_key = {key: flat["state"][0][key].split(sizes) for key in ("exp_avg", "exp_avg_sq")}
    state["critic_optimizer"] = {
        "state": {
            i: {
                "step": flat["state"][0]["step"].clone(),
                **{key: per_key[key][i].view(t.shape).clone() for key in per_key},
            }
            for i, t in enumerate(state["critic"])
        },
        "param_groups": [{**flat["param_groups"][0], "params": list(range(len(sizes)))}],
    }
    restored = _learner(seed=99)
    restored.load_state_dict(state)
    losses = _assert_go_on_alike(original, restored)
    # The conversion is used: a fresh Adam state would have stepped differently.
    saved["critic_optimizer"]["state"] = {}
    fresh = _learner(seed=99)
    fresh.load_state_dict(saved)
    assert _go_on(fresh)[0] != losses


# --- checkpoints across devices: a CUDA generator's state on a CPU, and the reverse -----------


def _cuda_generator_state(seed: int, offset: int) -> torch.Tensor:
    """What a CUDA generator's get_state() gives: its Philox seed and offset, 16 bytes."""
    return torch.from_numpy(np.array([seed, offset], np.uint64).view(np.uint8).copy())


@pytest.mark.parametrize("written_by", ["this qdray", "an older qdray"])
def test_a_gpu_learners_checkpoint_resumes_on_a_cpu(written_by):
    """A GPU learner's checkpoint holds its CUDA generator's state, which a CPU generator cannot
    take (its set_state wants 5,056 bytes): the CPU learner seeds its generator from it and goes
    on, target noise on, the same way each time. Shown on the CPU with the state a CUDA
    generator gives, in the record this qdray writes and bare as an older one wrote it."""
    saved = _trained_learner().state_dict()

    def on_a_gpu(seed: int, offset: int) -> dict:
        cuda = _cuda_generator_state(seed, offset)
        record = {"device": "cuda", "state": cuda} if written_by == "this qdray" else cuda
        return {**saved, "generator": record}

    resumed = []
    for state in (on_a_gpu(1, 48), on_a_gpu(1, 48), on_a_gpu(1, 52), saved):
        learner = _learner(seed=99)
        learner.load_state_dict(state)
        loaded = learner.state_dict()
        assert all(map(torch.equal, loaded["critic_target"], saved["critic_target"]))
        assert loaded["generator"]["device"] == "cpu"  # a CPU record from now on
        resumed.append(_go_on(learner))
    (loss_a, actors_a), (loss_b, actors_b), (loss_c, _), (loss_cpu, _) = resumed
    assert loss_a == loss_b and np.array_equal(actors_a, actors_b)  # a checkpoint, one way on
    assert loss_a != loss_c  # another state (a later offset), other noise
    assert loss_a != loss_cpu  # reseeded: not the CPU generator's own draws


def test_a_cpu_checkpoint_from_before_the_device_record_resumes_bit_for_bit():
    """Older checkpoints hold the CPU generator's bare state: it is set as it was."""
    original = _trained_learner()
    state = original.state_dict()
    state["generator"] = state["generator"]["state"]
    restored = _learner(seed=99)
    restored.load_state_dict(state)
    _assert_go_on_alike(original, restored)


class _CudaGenerator:
    """What restore_generator sees of a CUDA generator, on a CPU: its device, a set_state that
    takes a state of its own size only (as torch's raises otherwise), and manual_seed."""

    device = torch.device("cuda")

    def __init__(self) -> None:
        self.state, self.seed = _cuda_generator_state(0, 0), None

    def set_state(self, state: torch.Tensor) -> None:
        if state.numel() != 16:
            raise RuntimeError(f"Expected a CUDAGeneratorImplState of size 16 but found {state}")
        self.state = state

    def manual_seed(self, seed: int):
        self.seed = seed
        return self


def test_a_cpu_learners_checkpoint_seeds_a_gpu_learners_generator():
    saved = _trained_learner().state_dict()["generator"]
    for record in (saved, saved["state"]):  # this qdray's record, an older bare state
        gpu = _CudaGenerator()
        restore_generator(gpu, record)
        assert gpu.seed == reseed_from(saved["state"])
        assert torch.equal(gpu.state, _cuda_generator_state(0, 0))  # not set: seeded
    # A GPU's own state is set as it was (a same-device resume), in either form.
    own = _cuda_generator_state(5, 32)
    for record in ({"device": "cuda", "state": own}, own):
        gpu = _CudaGenerator()
        restore_generator(gpu, record)
        assert torch.equal(gpu.state, own) and gpu.seed is None
    # The seed is the state's: another state, another seed.
    assert reseed_from(own) != reseed_from(_cuda_generator_state(5, 36))


def test_without_target_actor_equals_a_target_actor_that_tracks_fully():
    # With tau = 1 the actor targets equal the actors after every actor step, so a learner that
    # uses the actors themselves for the target actions computes the same (critics too: tau = 1).
    params = init_actor_params(4, OBS, ACT, HIDDEN, _gen(0))
    roles = np.array([QUALITY, DIVERSITY, QUALITY, DIVERSITY])
    results = []
    for use_target_actor in (True, False):
        learner = _learner(seed=2, tau=1.0, policy_delay=1, use_target_actor=use_target_actor)
        learner.set_generation(params, roles)
        results.append((learner.update(*_phase(3)), learner.actor_params()))
    assert results[0][0] == pytest.approx(results[1][0], abs=1e-6)
    np.testing.assert_allclose(results[0][1], results[1][1], atol=1e-6)


@pytest.mark.parametrize("actors", [4, None], ids=["per_actor", "shared"])
def test_learner_on_a_gpu_matches_the_cpu(actors):
    if not torch.cuda.is_available():
        no_gpu("needs a GPU")
    params = init_actor_params(4, OBS, ACT, HIDDEN, _gen(0))
    roles = np.array([QUALITY, QUALITY, DIVERSITY, DIVERSITY])
    # Without target noise both devices draw nothing, so they compute the same update.
    config = TD3Config(
        actor_hidden=HIDDEN, critic_hidden=HIDDEN, batch_size=BATCH, target_noise=0.0
    )
    outs = []
    for device in ("cpu", "cuda"):
        learner = PopulationLearner(config, OBS, ACT, 4, (QUALITY, DIVERSITY), 3, device=device)
        learner.set_generation(params, roles)
        phase = _phase(3, actors=actors)
        outs.append((learner.update(*phase), learner.actor_params(), learner.state_dict()))
    (loss_cpu, actors_cpu, state_cpu), (loss_gpu, actors_gpu, state_gpu) = outs
    np.testing.assert_allclose(actors_gpu, actors_cpu, rtol=1e-4, atol=1e-5)
    for key in loss_cpu:
        np.testing.assert_allclose(loss_gpu[key], loss_cpu[key], rtol=1e-3, atol=1e-5)
    # The checkpoint of a GPU learner holds CPU tensors and loads into a CPU learner.
    assert all(t.device.type == "cpu" for t in state_gpu["critic"])
    cpu = PopulationLearner(config, OBS, ACT, 4, (QUALITY, DIVERSITY), 3)
    cpu.load_state_dict(state_gpu)


def test_the_learners_adam_is_torchs_fused_adam_on_one_flat_buffer():
    """Each network is one flat buffer whose storage its layers are views of; one phase of the
    learner moves the critics' buffer, and its Adam state, as torch's fused Adam over that
    buffer would with the same gradients (checked in tests/step_test.py): here, that the
    state it carries is torch's (step count, moments of the buffer's size)."""
    learner = _learner(seed=0)
    roles = np.array([QUALITY, QUALITY, DIVERSITY, DIVERSITY])
    learner.set_generation(init_actor_params(4, OBS, ACT, HIDDEN, _gen(0)), roles)
    for net, layers in (
        (learner._critic_net, learner._critic),
        (learner._actor_net, learner._actors),
    ):
        assert sum(t.numel() for t in layers) == net.flat.numel()
        storage = net.flat.untyped_storage().data_ptr()
        assert all(t.untyped_storage().data_ptr() == storage for t in layers)
    before = learner._critic_net.flat.clone()
    learner.update(*_phase(3, actors=4))
    assert not torch.equal(before, learner._critic_net.flat)
    state = learner.state_dict()["critic_optimizer"]
    assert state["param_groups"][0]["fused"] and state["param_groups"][0]["lr"] == 3e-4
    saved = state["state"][0]
    assert float(saved["step"]) == 3 and saved["exp_avg"].shape == before.shape
    # It loads into torch's own Adam over the same buffer.
    opt = torch.optim.Adam([learner._critic_net.flat.clone()], lr=3e-4, fused=True)
    opt.load_state_dict(state)
    assert float(next(iter(opt.state.values()))["step"]) == 3


# --- qdray's ANT-MAZE knobs: the actors' own learning rate, their late start, the slope probe --


def test_actor_lr_sets_the_actors_first_adam_step_by_hand():
    # Adam's first step moves every parameter with a non-zero gradient by lr * g / (|g| + eps),
    # i.e. by the learning rate itself: the actors by td3.actor_lr, the critics by td3.lr.
    roles = np.array([QUALITY, QUALITY, DIVERSITY, DIVERSITY])
    params = init_actor_params(4, OBS, ACT, HIDDEN, _gen(0))
    moved = {}
    for actor_lr in (0.0, 1e-2):
        learner = _learner(policy_delay=1, lr=1e-3, actor_lr=actor_lr)
        critic_before = learner.state_dict()["critic"][0].clone()
        learner.set_generation(params, roles)
        learner.update(*_phase(1))
        step_sizes = np.abs(learner.actor_params() - params)
        moved[actor_lr] = np.median(step_sizes[step_sizes > 0])
        critic_step = (learner.state_dict()["critic"][0] - critic_before).abs()
        assert torch.median(critic_step[critic_step > 0]).item() == pytest.approx(1e-3, rel=1e-3)
    assert moved[0.0] == pytest.approx(1e-3, rel=1e-3)  # 0: the critics' td3.lr
    assert moved[1e-2] == pytest.approx(1e-2, rel=1e-3)


def test_actor_start_steps_holds_the_actors_for_that_many_critic_steps():
    roles = np.array([QUALITY, QUALITY, DIVERSITY, DIVERSITY])
    params = init_actor_params(4, OBS, ACT, HIDDEN, _gen(0))
    learner = _learner(policy_delay=1, actor_start_steps=3)
    learner.set_generation(params, roles)
    out = learner.update(*_phase(3))
    assert np.array_equal(learner.actor_params(), params)  # three critic steps, no actor step
    assert np.isnan(out["actor_loss/quality"])
    # The count is the learner's life, not the generation's: a new generation does not restart it.
    learner.set_generation(params, roles)
    out = learner.update(*_phase(1, seed=1))
    assert not np.array_equal(learner.actor_params(), params)
    assert np.isfinite(out["actor_loss/quality"])


def test_action_gradients_match_autograd_through_the_reference_critic():
    learner = _learner()
    roles = np.array([DIVERSITY, QUALITY, DIVERSITY, QUALITY])  # grouped by role inside
    params = init_actor_params(4, OBS, ACT, HIDDEN, _gen(1))
    learner.set_generation(params, roles)
    learner.update(*_phase(2))
    params = learner.actor_params()
    obs = np.random.default_rng(3).normal(size=(7, OBS)).astype(np.float32)
    grads = learner.action_gradients(obs)
    critics = _reference_critics(learner.state_dict())  # [q.Q1, q.Q2, d.Q1, d.Q2]
    for i, role in enumerate(roles):
        actor = _reference_actor(params[i])
        a = actor(torch.from_numpy(obs)).detach().requires_grad_(True)
        q1 = critics[2 * learner.kinds.index(int(role))]
        q1(torch.cat([torch.from_numpy(obs), a], dim=1)).sum().backward()
        np.testing.assert_allclose(grads[i], a.grad.numpy(), rtol=1e-4, atol=1e-6)


def test_sign_agreement_by_hand():
    grads = np.array(
        [
            [[1.0, -2.0], [3.0, 0.5], [0.2, -1.0], [4.0, 1.0]],  # coord 0: all +, coord 1: 2 vs 2
            [[-1.0, -2.0], [-3.0, -0.5], [-0.2, -1.0], [-4.0, 1.0]],  # all -, 3 - vs 1 +
        ]
    )
    # Actor 0: (|1| + |0|) / 2 = 0.5; actor 1: (|-1| + |-0.5|) / 2 = 0.75.
    np.testing.assert_allclose(sign_agreement(grads), [0.5, 0.75])


# --- td3.obs_normalization: standardised inside the learner, raw outside -----------------------


def _stats(seed: int = 5) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return rng.normal(size=OBS).astype(np.float32), rng.uniform(0.2, 3.0, OBS).astype(np.float32)


def test_normalised_actors_are_stored_and_played_in_raw_coordinates():
    learner = _learner(obs_normalization=True)
    roles = np.array([QUALITY, QUALITY, DIVERSITY, DIVERSITY])
    params = init_actor_params(4, OBS, ACT, HIDDEN, _gen(0))
    obs = np.random.default_rng(1).normal(size=(9, OBS)).astype(np.float32)
    learner.set_generation(params, roles)
    before = learner.action_gradients(obs)
    critics_before = [
        net(torch.from_numpy(np.c_[obs, obs[:, :ACT]]))
        for net in _reference_critics(learner.state_dict())
    ]
    mean, std = _stats()
    learner.set_normalizer(mean, std)
    with pytest.raises(RuntimeError, match="no generation"):
        learner.actor_params()  # the generation must be set again, with the new statistics
    learner.set_generation(params, roles)
    np.testing.assert_allclose(learner.actor_params(), params, rtol=1e-5, atol=1e-6)
    # The same policies and critics of raw observations: the same slope at the same states...
    np.testing.assert_allclose(learner.action_gradients(obs), before, rtol=1e-4, atol=1e-5)
    # ...and the same values: the critics now read standardised observations.
    inside = (obs - mean) / std
    critics_after = [
        net(torch.from_numpy(np.c_[inside, obs[:, :ACT]].astype(np.float32)))
        for net in _reference_critics(learner.state_dict())
    ]
    for a, b in zip(critics_after, critics_before, strict=True):
        np.testing.assert_allclose(a.detach().numpy(), b.detach().numpy(), rtol=1e-4, atol=1e-5)
    assert not np.allclose(
        learner.state_dict()["critic"][0].numpy(), _learner().state_dict()["critic"][0].numpy()
    )  # re-expressed, not left as initialised


def test_a_normalised_learner_trains_as_a_plain_one_on_standardised_observations():
    """Learner A standardises raw batches itself; learner B is given the standardised batches and
    the same networks in standardised coordinates: after the same steps they agree."""
    roles = np.array([QUALITY, QUALITY, DIVERSITY, DIVERSITY])
    params = init_actor_params(4, OBS, ACT, HIDDEN, _gen(2))
    mean, std = _stats()
    a = _learner(seed=3, obs_normalization=True, policy_delay=1)
    a.set_normalizer(mean, std)
    a.set_generation(params, roles)
    b = _learner(seed=3, policy_delay=1)
    b.load_state_dict(a.state_dict() | {"obs_mean": torch.zeros(OBS), "obs_std": torch.ones(OBS)})
    inside = flatten_layers(a._actors).numpy()  # A's actors over standardised observations
    b.set_generation(inside[np.argsort(a._order)], roles)
    obs, actions, rewards, novelty, next_obs, terminated = _phase(4, actors=4)
    a.update(obs, actions, rewards, novelty, next_obs, terminated)
    b.update((obs - mean) / std, actions, rewards, novelty, (next_obs - mean) / std, terminated)
    for x, y in zip(a.state_dict()["critic"], b.state_dict()["critic"], strict=True):
        np.testing.assert_allclose(x.numpy(), y.numpy(), rtol=1e-4, atol=1e-5)
    # B's actors, brought back to raw observations, are A's.
    trained = unflatten_layers(torch.from_numpy(b.actor_params()), a._actor_sizes)
    w = trained[0] / torch.from_numpy(std)[None, :, None]
    trained[0], trained[1] = w, trained[1] - torch.matmul(torch.from_numpy(mean), w).unsqueeze(1)
    np.testing.assert_allclose(
        flatten_layers(trained).numpy(), a.actor_params(), rtol=1e-4, atol=1e-5
    )
    assert not np.allclose(a.actor_params(), params)  # they trained


def test_the_normaliser_is_checkpointed_with_the_learner():
    a = _learner(obs_normalization=True)
    a.set_normalizer(*_stats())
    b = _learner(obs_normalization=True)
    b.load_state_dict(a.state_dict())
    roles = np.array([QUALITY, QUALITY, DIVERSITY, DIVERSITY])
    params = init_actor_params(4, OBS, ACT, HIDDEN, _gen(0))
    for learner in (a, b):
        learner.set_generation(params, roles)
        learner.update(*_phase(2))
    np.testing.assert_array_equal(a.actor_params(), b.actor_params())


def test_moving_statistics_rescale_adams_moments_of_the_rows_they_rescale():
    learner = _learner(obs_normalization=True)
    roles = np.array([QUALITY, QUALITY, DIVERSITY, DIVERSITY])
    learner.set_generation(init_actor_params(4, OBS, ACT, HIDDEN, _gen(0)), roles)
    learner.update(*_phase(3))
    net = learner._critic_net
    before = [t.clone() for t in (net.exp_avg, net.exp_avg_sq)]
    rows = int(np.prod(net.shapes[0]))  # the first layer's observation rows come first
    learner.set_normalizer(np.zeros(OBS), np.full(OBS, 2.0))  # every std doubled, no shift
    # A parameter twice as large gets half the gradient: m halves, v quarters; the rest stays.
    torch.testing.assert_close(net.exp_avg[:rows], before[0][:rows] / 2)
    torch.testing.assert_close(net.exp_avg_sq[:rows], before[1][:rows] / 4)
    torch.testing.assert_close(net.exp_avg[rows:], before[0][rows:])
