"""`qdray policies`: a checkpoint's policies played, with what their actions do."""

import json

import numpy as np
import pytest
from conftest import ROOT, SMOKE

from qdray.checkpoint import save_checkpoint
from qdray.cli import main
from qdray.config import load_config, to_toml
from qdray.envs import ENVS, POINT_MAZE_ID
from qdray.policies import report
from qdray.td3 import actor_param_dim

INFO = ENVS[POINT_MAZE_ID]


def _checkpoint(tmp_path, cfg, generation, buffer_actions=None):
    """A checkpoint of ``cfg`` whose generation (and archive) holds ``generation``."""
    n = len(generation)
    state = {
        "counters": {"iteration": 1, "env_steps": 3, "gradient_steps": 7},
        "generation": {"params": generation, "roles": np.zeros(n), "parents": np.zeros(n)},
        "archive": {
            "archive": {
                "params": generation,
                # The second member's outcome is the one nearest the goal.
                "outcomes": np.array([[0.0, 0.0], INFO.goal[:2]] + [[0.0, 0.0]] * (n - 2)),
                "quality": np.zeros(n),
                "ids": np.arange(10, 10 + n),
            }
        },
    }
    if buffer_actions is not None:
        outcomes = np.array([[0.0, 0.0], [0.5, -0.25], [0.2, 0.1]] + [[9.0, 9.0]] * 7)
        state["learner"] = {
            "buffer": {"obs": np.zeros((10, 2)), "actions": buffer_actions, "outcomes": outcomes}
        }
    return save_checkpoint(tmp_path / "ckpt", {"config": to_toml(cfg), "state": state})


def test_pinned_and_idle_policies_are_told_apart(tmp_path):
    cfg = load_config(SMOKE)
    hidden = tuple(cfg.td3.actor_hidden)
    dim = actor_param_dim(INFO.obs_dim, INFO.action_dim, hidden)
    idle = np.zeros(dim, np.float32)  # every weight and bias 0: tanh(0) = 0, no motion
    pinned = np.zeros(dim, np.float32)
    pinned[-INFO.action_dim :] = 10.0  # the output bias alone: tanh(10), every step at the bound
    actions = np.array([[1.0, 0.5]] * 3 + [[0.0, 0.0]] * 7)  # 3 transitions filled of 10
    path = _checkpoint(tmp_path, cfg, np.stack([idle, pinned]), buffer_actions=actions)

    rep = report(path, steps=50)
    who = [e["who"] for e in rep["episodes"]]
    assert who == [
        "generation member 0",
        "generation member 1",
        "archive best (id 11)",
        "untrained",
        "uniform random actions",
        "random ±1, held 20 steps",
    ]
    idle_ep, pinned_ep, best, untrained, rand, held = rep["episodes"]
    assert held["saturated"] == 1.0 and held["action_spread"] > 0.5
    assert idle_ep["moved"] == 0.0 and idle_ep["mean_abs_action"] == 0.0
    assert idle_ep["saturated"] == 0.0 and idle_ep["steps"] == 50
    assert pinned_ep["saturated"] == 1.0 and pinned_ep["action_spread"] == pytest.approx(0.0)
    assert pinned_ep["moved"] > 0.1  # a constant push of (1, 1) moves the point
    assert best["moved"] == pytest.approx(pinned_ep["moved"], rel=0.2)  # the same policy
    assert 0.0 < untrained["mean_abs_action"] < 1.0 and untrained["saturated"] < 1.0
    assert rand["mean_abs_action"] == pytest.approx(0.5, abs=0.1)
    assert rand["saturated"] < 0.05 and rand["action_spread"] > 0.4
    goal = np.asarray(INFO.goal[:2])
    expected = -np.linalg.norm(np.asarray(pinned_ep["outcome"]) - goal)
    assert pinned_ep["score"] == pytest.approx(expected)
    # Only the 3 transitions played are read, not the buffer's empty rows after them.
    buf = rep["buffer"]
    assert buf["transitions"] == 3
    assert buf["outcome_spread"] == pytest.approx([0.5, 0.35])
    assert buf["saturated"] == pytest.approx(0.5)
    assert buf["mean_abs_action"] == pytest.approx(0.75)


def test_the_command_prints_and_writes_the_report(tmp_path, capsys):
    cfg = load_config(SMOKE)
    dim = actor_param_dim(INFO.obs_dim, INFO.action_dim, tuple(cfg.td3.actor_hidden))
    path = _checkpoint(tmp_path, cfg, np.zeros((2, dim), np.float32))
    out = tmp_path / "report.json"
    assert main(["policies", str(path.parent), "--steps", "20", "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "generation member 1" in printed and "uniform random actions" in printed
    rep = json.loads(out.read_text())
    assert rep["env"] == POINT_MAZE_ID and rep["buffer"] is None
    assert [e["steps"] for e in rep["episodes"]] == [20] * 6


def test_an_es_checkpoint_is_refused(tmp_path, capsys):
    cfg = load_config(ROOT / "experiments" / "point_maze" / "ns-es.toml")
    path = save_checkpoint(tmp_path / "es", {"config": to_toml(cfg), "state": {"counters": {}}})
    assert main(["policies", str(path)]) == 2
    assert "only the TD3 family's" in capsys.readouterr().err


def test_the_report_reads_the_critics_slope_at_the_generations_actions(tmp_path):
    from qdray.loop import QDRL, train
    from qdray.policies import SLOPE_STATES
    from qdray.td3 import sign_agreement

    cfg = load_config(SMOKE, ["qdrl.max_env_steps=2400", "runtime.backend=local"])
    algo = train(QDRL(cfg), cfg.qdrl.max_env_steps)
    path = save_checkpoint(tmp_path / "run", {"config": to_toml(cfg), "state": algo.state_dict()})
    rep = report(path, steps=5)
    buffer, learner = algo.parts.learner.buffer, algo.parts.learner.learner
    # The learner still holds the generation it trained last, the checkpoint's generation.
    np.testing.assert_array_equal(learner.actor_params(), algo.generation_params())
    rows = np.random.default_rng(0).integers(0, len(buffer), SLOPE_STATES)
    grads = learner.action_gradients(buffer.get(rows).obs)
    assert grads.shape == (cfg.qdrl.n_actors, SLOPE_STATES, INFO.action_dim)
    np.testing.assert_allclose(rep["slope_agreement"], sign_agreement(grads), rtol=1e-6)
    assert all(0.0 <= x <= 1.0 for x in rep["slope_agreement"])
