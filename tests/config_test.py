"""Config loading and validation: the files in experiments/ load, bad input names the key."""

from pathlib import Path

import pytest
import tomllib

from qdray.config import (
    ES_VARIANTS,
    PARTITION_RULES,
    PRESETS,
    ConfigError,
    ExperimentConfig,
    describe_keys,
    flatten,
    load_config,
    load_config_text,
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


ANT = EXPERIMENTS.parent / "ant_maze"
ALL_FILES = [EXPERIMENTS / f"{v}.toml" for v in VARIANTS] + [
    ANT / f for f in ("qd-td3.toml", "q-td3.toml", "quick.toml")
]


@pytest.mark.parametrize("path", ALL_FILES, ids=lambda p: f"{p.parent.name}/{p.stem}")
def test_variant_files_run_the_paper_preset_as_the_paper_defines_it(path):
    cfg = load_config(path)
    assert cfg.preset == "paper"
    assert cfg.td3.batch_mode == "per_actor"  # Algorithm 2: a batch inside each thread
    assert cfg.qdrl.role_assignment in PARTITION_RULES  # two disjoint halves
    # TD3's exploration on the one episode each actor plays, which feeds buffer and archive.
    r = cfg.rollout
    assert (r.action_noise, r.noise_correlation, r.archive_episode) == (0.1, 0.0, "noisy")
    # Novelty against the archive's outcomes (eq. 1's NS(o, A)), unscaled.
    q = cfg.qdrl
    assert (q.novelty_reference, q.novelty_scale, q.novelty_transform) == ("archive", 1.0, "linear")
    # qdray's ANT-MAZE knobs are off: white noise, the env's reward, one learning rate, actors
    # trained from the first generation.
    t = cfg.td3
    assert (r.noise_exponent, t.reward_shaping, t.actor_lr, t.actor_start_steps) == (
        0.0,
        "none",
        0.0,
        0,
    )


@pytest.mark.parametrize(
    "override, message",
    [
        ("rollout.noise_exponent=-1", "rollout.noise_exponent: must be in"),
        ("rollout.noise_exponent=4", "rollout.noise_exponent: must be in"),
        ("td3.reward_shaping=progress", "td3.reward_shaping: 'progress' is not allowed"),
        ("td3.actor_lr=-1e-4", "td3.actor_lr: must be >= 0"),
        ("td3.actor_start_steps=-1", "td3.actor_start_steps: must be >= 0"),
    ],
)
def test_the_ant_maze_knobs_refuse_bad_values(override, message):
    with pytest.raises(ConfigError, match=message):
        load_config(ANT / "q-td3.toml", [override])


def test_coloured_noise_is_not_combined_with_ar1_noise():
    with pytest.raises(ConfigError, match="not combined with rollout.noise_correlation"):
        load_config(
            ANT / "q-td3.toml", ["rollout.noise_exponent=1", "rollout.noise_correlation=0.5"]
        )


@pytest.mark.parametrize("name", [name for name, keys in PRESETS.items() if keys])
@pytest.mark.parametrize("path", ALL_FILES, ids=lambda p: f"{p.parent.name}/{p.stem}")
def test_presets_differ_only_in_the_keys_they_document(path, name):
    paper = flatten(to_dict(load_config(path)))
    assert paper == flatten(to_dict(load_config(path, ["preset=paper"])))
    # A key the file sets itself wins over the preset (ANT-MAZE's files set Table 3's ratio).
    own = flatten(tomllib.loads(path.read_text()))
    preset = flatten(to_dict(load_config(path, [f"preset={name}"])))
    differ = {k for k in paper if paper[k] != preset[k]}
    assert differ == {"preset", *(k for k in PRESETS[name] if k not in own)}
    assert all(preset[k] == value for k, (value, _) in PRESETS[name].items() if k not in own)
    assert all(why for _, why in PRESETS[name].values())  # each key says why


@pytest.mark.parametrize("variant", ["qd-td3", "q-td3"])
def test_the_one_machine_ant_maze_files_are_the_papers_under_the_qdray_ant_preset(variant):
    mine = flatten(to_dict(load_config(ANT / f"qdray-ant-{variant}.toml")))
    paper = flatten(to_dict(load_config(ANT / f"{variant}.toml")))
    differ = {k for k in paper if paper[k] != mine[k]}
    # The algorithm's keys that differ are the preset's, each documented; the others name the
    # run's MLflow experiment and how often it draws a coverage map.
    keys = set(PRESETS["qdray-ant"])
    assert {k for k in differ if not k.startswith("tracking.")} == {"preset", *keys}
    assert differ - keys - {"preset"} == {"tracking.experiment", "tracking.coverage_every"}
    assert all(
        mine[k] == (list(v) if isinstance(v, tuple) else v)
        for k, (v, _) in PRESETS["qdray-ant"].items()
    )
    assert all(why for _, why in PRESETS["qdray-ant"].values())
    own = flatten(tomllib.loads((ANT / f"qdray-ant-{variant}.toml").read_text()))
    assert not own.keys() & keys  # the file leaves them to the preset


@pytest.mark.parametrize("variant", ES_VARIANTS)
def test_the_one_machine_ant_maze_es_files_are_the_me_es_codes_under_the_qdray_ant_es_preset(
    variant,
):
    mine = flatten(to_dict(load_config(ANT / f"qdray-ant-{variant}.toml")))
    paper = flatten(to_dict(load_config(ANT / f"{variant}.toml")))
    differ = {k for k in paper if paper[k] != mine[k]}
    keys = set(PRESETS["qdray-ant-es"])
    # Only the preset's keys (the budget, the generation's size) and where the run logs differ:
    # sigma, Adam, the policy, k, the grid stay the ME-ES code's.
    assert differ == {"preset", *keys, "tracking.experiment", "tracking.coverage_every"}
    qd_td3 = load_config(ANT / "qdray-ant-qd-td3.toml")
    assert mine["tracking.experiment"] == qd_td3.tracking.experiment
    assert all(mine[k] == v for k, (v, _) in PRESETS["qdray-ant-es"].items())
    assert all(why for _, why in PRESETS["qdray-ant-es"].values())
    own = flatten(tomllib.loads((ANT / f"qdray-ant-{variant}.toml").read_text()))
    assert not own.keys() & keys  # the file leaves them to the preset
    # The budget is qdray-ant's, so the ES rows stand at the QD-TD3 rows' env steps.
    assert mine["qdrl.max_env_steps"] == PRESETS["qdray-ant"]["qdrl.max_env_steps"][0]
    assert mine["es.pairs"] % mine["es.batch_pairs"] == 0


def test_point_maze_files_leave_every_preset_key_to_the_preset():
    for variant in VARIANTS:
        own = flatten(tomllib.loads((EXPERIMENTS / f"{variant}.toml").read_text()))
        # qdray-ant is ANT-MAZE's, whose sizes POINT-MAZE's files set themselves.
        point = {
            k for name, keys in PRESETS.items() if not name.startswith("qdray-ant") for k in keys
        }
        assert not own.keys() & point, variant


def test_qdray_ant_walk_is_qdray_ant_with_the_shaped_reward_and_pink_noise():
    walk, ant = PRESETS["qdray-ant-walk"], PRESETS["qdray-ant"]
    assert {k: v for k, v in walk.items() if k in ant} == ant
    assert {k: value for k, (value, _) in walk.items() if k not in ant} == {
        "td3.reward_shaping": "potential",
        "rollout.noise_exponent": 1.0,
        "rollout.action_noise": 0.5,
    }
    cfg = load_config(ANT / "qdray-ant-qd-td3.toml", ["preset=qdray-ant-walk"])
    assert (cfg.td3.reward_shaping, cfg.rollout.noise_exponent, cfg.qdrl.n_actors) == (
        "potential",
        1.0,
        4,
    )
    assert cfg.rollout.noise_correlation == 0.0  # coloured noise refuses a correlation


def test_qdray_ant_walk_novelty_is_qdray_ant_walk_with_the_novelty_shaped():
    novelty, walk = PRESETS["qdray-ant-walk-novelty"], PRESETS["qdray-ant-walk"]
    assert {k: v for k, v in novelty.items() if k in walk} == walk
    assert {k: value for k, (value, _) in novelty.items() if k not in walk} == {
        "td3.novelty_shaping": "potential"
    }
    cfg = load_config(ANT / "qdray-ant-qd-td3.toml", ["preset=qdray-ant-walk-novelty"])
    assert (cfg.td3.novelty_shaping, cfg.td3.reward_shaping, cfg.qdrl.n_actors) == (
        "potential",
        "potential",
        4,
    )


def test_paper_walk_is_the_paper_with_the_walks_two_shapings_and_noise_only():
    walk, ant = PRESETS["qdray-ant-walk-novelty"], PRESETS["qdray-ant"]
    assert PRESETS["paper-walk"] == {k: v for k, v in walk.items() if k not in ant}
    # Over the paper's ANT-MAZE file: Table 3's sizes stay, the shaping and the noise come in.
    cfg = load_config(ANT / "qd-td3.toml", ["preset=paper-walk"])
    paper = load_config(ANT / "qd-td3.toml")
    assert (cfg.qdrl.n_actors, cfg.td3.actor_hidden, cfg.qdrl.gradient_steps_ratio) == (
        paper.qdrl.n_actors,
        paper.td3.actor_hidden,
        paper.qdrl.gradient_steps_ratio,
    )
    assert (cfg.td3.reward_shaping, cfg.rollout.noise_exponent, cfg.rollout.action_noise) == (
        "potential",
        1.0,
        0.5,
    )
    assert cfg.td3.novelty_shaping == "potential" and paper.td3.novelty_shaping == "none"
    assert paper.td3.reward_shaping != "potential" and paper.qdrl.n_actors == 20


def test_qdray_fast_is_the_qdray_preset_with_half_the_gradient_steps():
    fast, qdray = PRESETS["qdray-fast"], PRESETS["qdray"]
    assert {k: v for k, v in fast.items() if k != "qdrl.gradient_steps_ratio"} == qdray
    cfg = load_config(EXPERIMENTS / "qd-td3.toml", ["preset=qdray-fast"])
    assert cfg.qdrl.gradient_steps_ratio == 0.5
    assert load_config(EXPERIMENTS / "qd-td3.toml").qdrl.gradient_steps_ratio == 1.0  # Table 3


def test_a_files_keys_and_overrides_win_over_its_preset(tmp_path):
    path = tmp_path / "mine.toml"
    path.write_text('preset = "qdray"\n[rollout]\naction_noise = 0.3\n')
    cfg = load_config(path, ["qdrl.role_assignment=novelty_half"])
    assert cfg.rollout.action_noise == 0.3  # the file's own key
    assert cfg.qdrl.role_assignment == "novelty_half"  # the override
    assert cfg.rollout.noise_correlation == PRESETS["qdray"]["rollout.noise_correlation"][0]
    # A checkpoint's copy of the config reads back to the same config.
    assert load_config_text(to_toml(cfg)) == cfg
    with pytest.raises(ConfigError, match="preset: 'fast' is not allowed"):
        load_config(path, ["preset=fast"])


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
            ["env.max_episode_steps=50"],
            "env.max_episode_steps: qdray/PointMaze-v0 does not take it",
        ),
        (
            ["qdrl.n_actors=5"],
            "qdrl.n_actors: qd-td3 splits the population half/half, so N must be even",
        ),
        (["qdrl.gradient_steps_ratio=-1"], "qdrl.gradient_steps_ratio: must be >= 0"),
        (["env.reward=cubic"], "env.reward: 'cubic' is not allowed (allowed: distance, squared)"),
        (["env.id=qdray/Nowhere-v0"], "env.id: 'qdray/Nowhere-v0' is not allowed"),
        (["td3.gamma=1.5"], "td3.gamma: must be in (0, 1]"),
        (["td3=3"], "td3: expected a table"),
        (["td3.lr"], "expected key=value"),
        (["rollout.archive_episode=best"], "rollout.archive_episode: 'best' is not allowed"),
        (["qdrl.role_assignment=first"], "qdrl.role_assignment: 'first' is not allowed"),
        (["td3.batch_mode=each"], "td3.batch_mode: 'each' is not allowed"),
        (["qdrl.novelty_reference=grid"], "qdrl.novelty_reference: 'grid' is not allowed"),
        (["qdrl.novelty_transform=sqrt"], "qdrl.novelty_transform: 'sqrt' is not allowed"),
        (["qdrl.visited_cell=0"], "qdrl.visited_cell: must be > 0"),
        (["qdrl.novelty_scale=-1"], "qdrl.novelty_scale: must be > 0"),
        (["qdrl.reference_size=0"], "qdrl.reference_size: must be > 0"),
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


def test_the_environment_sets_the_learners_defaults(monkeypatch):
    monkeypatch.setenv("QDRAY_TORCH_THREADS", "3")
    monkeypatch.setenv("QDRAY_LEARNER_BACKEND", "compile")
    cfg = load_config(None)
    assert (cfg.runtime.torch_threads, cfg.runtime.learner_backend) == (3, "compile")
    assert load_config(None, ["runtime.torch_threads=2"]).runtime.torch_threads == 2
    monkeypatch.delenv("QDRAY_TORCH_THREADS")
    monkeypatch.delenv("QDRAY_LEARNER_BACKEND")
    cfg = load_config(None)
    assert (cfg.runtime.torch_threads, cfg.runtime.learner_backend) == (0, "auto")
    monkeypatch.setenv("QDRAY_TORCH_THREADS", "two")
    with pytest.raises(ConfigError, match="QDRAY_TORCH_THREADS: expected a whole number"):
        load_config(None)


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
    # ... and says what the qdray preset sets it to, from the preset itself.
    helps = {k: text for k, _, text in describe_keys()}
    for name, keys in PRESETS.items():
        for key, (value, _) in keys.items():
            assert f"[the {name} preset: {value!r}]" in helps[key], (name, key)


def test_parse_override():
    assert parse_override("a.b=3") == (["a", "b"], 3)
    assert parse_override("a=[1, 2]") == (["a"], [1, 2])
    assert parse_override("a=hello world") == (["a"], "hello world")


SWEEPS = sorted(EXPERIMENTS.parent.glob("*/table*.toml"))


@pytest.mark.parametrize("path", SWEEPS, ids=lambda p: f"{p.parent.name}/{p.stem}")
def test_every_table_sweep_loads_with_the_preset_its_name_says(path):
    from qdray.sweep import load_sweep

    sweep = load_sweep(path)
    stem = path.stem.removesuffix("-tuning").removesuffix("-confirmation")
    preset = next((p for p in ("qdray-fast", "qdray") if stem.endswith(p)), "paper")
    assert sweep.members and {m.cfg.preset for m in sweep.members} == {preset}
    seeds = {m.cfg.seed for m in sweep.members}
    if path.stem.endswith("-tuning"):
        assert seeds == {0, 1, 2, 3, 4}
    elif path.stem.endswith(("-confirmation", "qdray", "qdray-fast")):
        assert seeds == {100, 101, 102, 103, 104}
    if preset == "qdray-fast":
        assert {m.cfg.qdrl.gradient_steps_ratio for m in sweep.members} == {0.5}
