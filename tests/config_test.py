"""Config loading and validation: the files in experiments/ load, bad input names the key."""

from pathlib import Path

import pytest

from qdray.config import (
    ConfigError,
    ExperimentConfig,
    describe_keys,
    flatten,
    load_config,
    parse_override,
    to_dict,
    to_toml,
)

EXPERIMENTS = Path(__file__).resolve().parents[1] / "experiments" / "point_maze"
VARIANTS = ["qd-td3", "d-td3-pareto", "d-td3", "q-td3-pareto", "q-td3"]


@pytest.mark.parametrize("variant", VARIANTS)
def test_variant_files_hold_table_3(variant):
    cfg = load_config(EXPERIMENTS / f"{variant}.toml")
    assert cfg.qdrl.variant == variant
    # Table 3, POINT-MAZE column.
    assert cfg.qdrl.n_actors == 4
    assert cfg.td3.actor_hidden == (64, 32) and cfg.td3.critic_hidden == (64, 32)
    assert (cfg.td3.lr, cfg.td3.gamma, cfg.td3.batch_size, cfg.td3.tau) == (3e-4, 0.99, 256, 0.005)
    assert cfg.td3.policy_delay == 2
    assert cfg.replay.capacity == 1_000_000
    assert (cfg.archive.max_size, cfg.archive.threshold, cfg.archive.k) == (10_000, 1e-4, 10)
    assert cfg.qdrl.gradient_steps_ratio == 1.0


def test_overrides_apply_in_order_and_parse_toml_values():
    cfg = load_config(
        EXPERIMENTS / "qd-td3.toml",
        ["td3.lr=1e-3", "td3.actor_hidden=[8, 8]", "qdrl.variant=q-td3", "td3.lr=2e-3"],
        seed=7,
    )
    assert cfg.td3.lr == 2e-3
    assert cfg.td3.actor_hidden == (8, 8)
    assert cfg.qdrl.variant == "q-td3"  # a bare word is taken as a string
    assert cfg.seed == 7


@pytest.mark.parametrize(
    "overrides, message",
    [
        (["td3.lrr=1"], "unknown key 'td3.lrr'"),
        (["bogus=1"], "unknown key 'bogus'"),
        (["td3.batch_size=big"], "td3.batch_size: expected an integer"),
        (["td3.lr=true"], "td3.lr: expected a number"),
        (["qdrl.variant=qd-sac"], "qdrl.variant: 'qd-sac' is not allowed (allowed: qd-td3"),
        (
            ["qdrl.n_actors=5"],
            "qdrl.n_actors: qd-td3 splits the population half/half, so N must be even",
        ),
        (["qdrl.gradient_steps_ratio=0"], "qdrl.gradient_steps_ratio: must be > 0"),
        (["env.reward=cubic"], "env.reward: 'cubic' is not allowed (allowed: distance, squared)"),
        (["env.id=qdray/Nowhere-v0"], "env.id: 'qdray/Nowhere-v0' is not allowed"),
        (["td3.gamma=1.5"], "td3.gamma: must be in (0, 1]"),
        (["td3=3"], "td3: expected a table"),
        (["td3.lr"], "expected key=value"),
        (["rollout.archive_episode=best"], "rollout.archive_episode: 'best' is not allowed"),
        (["qdrl.role_assignment=first"], "qdrl.role_assignment: 'first' is not allowed"),
        (["runtime.device=tpu"], "runtime.device: 'auto', 'cpu' or 'cuda[:N]', got 'tpu'"),
    ],
)
def test_bad_input_names_the_key(overrides, message):
    with pytest.raises(ConfigError) as err:
        load_config(EXPERIMENTS / "qd-td3.toml", overrides)
    assert message in str(err.value)
    assert "\n" not in str(err.value)


def test_odd_population_is_fine_for_single_role_variants():
    cfg = load_config(None, ["qdrl.variant=d-td3", "qdrl.n_actors=3"])
    assert cfg.qdrl.n_actors == 3


def test_missing_file_and_bad_toml(tmp_path):
    with pytest.raises(ConfigError, match="config file not found"):
        load_config(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[td3\nlr = 1")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(bad)


def test_toml_round_trip(tmp_path):
    cfg = load_config(
        EXPERIMENTS / "qd-td3.toml", ["td3.actor_hidden=[16, 8]", 'tracking.run_name=a"b']
    )
    path = tmp_path / "again.toml"
    path.write_text(to_toml(cfg))
    assert load_config(path) == cfg


def test_flatten_and_keys_cover_every_field():
    flat = flatten(to_dict(ExperimentConfig()))
    keys = [k for k, _, _ in describe_keys()]
    assert sorted(flat) == sorted(keys)
    assert "td3.lr" in keys and "archive.threshold" in keys
    assert all(text for _, _, text in describe_keys())  # `qdray keys` explains every key


def test_parse_override():
    assert parse_override("a.b=3") == (["a", "b"], 3)
    assert parse_override("a=[1, 2]") == (["a"], [1, 2])
    assert parse_override("a=hello world") == (["a"], "hello world")
