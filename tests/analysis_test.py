"""qdray.analysis and the analysis notebooks, on a small MLflow store made here: runs with the
tags, metrics and artifacts that qdray records, a few seeds per variant, both mazes, a sweep."""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from conftest import load_script

from qdray import analysis as qa
from qdray.summary import Curves

POINT, ANT = qa.POINT_MAZE, qa.ANT_MAZE
STEPS = [100, 200, 300, 400, 500]

# POINT-MAZE: final archive/best_return per (variant, seed); no Q-TD3 runs.
POINT_FINAL = {
    "qd-td3": {0: -30.0, 1: -28.0, 2: -29.0},
    "d-td3-pareto": {0: -40.0, 1: -30.0},
    "d-td3": {0: -150.0, 1: -50.0},
    "q-td3-pareto": {0: -128.0, 1: -128.0},
}
# ANT-MAZE: score/best curves at STEPS. The mean of QD-TD3's two curves first reaches -10 at
# step 400 (-8), although seed 0 gets there at 200 and seed 1 at 500.
ANT_SCORE = {
    "qd-td3": {0: [-30.0, -5.0, -5.0, -5.0, -5.0], 1: [-30.0, -30.0, -16.0, -11.0, -9.0]},
    "q-td3": {0: [-30.0, -27.0, -26.0, -26.0, -26.0], 1: [-30.0, -25.0, -24.0, -24.0, -24.0]},
}


def _make_run(
    client,
    exp_id,
    variant,
    env,
    seed,
    tmp,
    *,
    final=None,
    score=None,
    status="FINISHED",
    start=None,
    tags=None,
    env_steps=500,
):
    from mlflow.entities import Metric, Param

    run_tags = {
        "variant": variant,
        "env": env,
        "seed": str(seed),
        "qdray_version": "0.1.0",
        "git_commit": "0" * 40,
        **(tags or {}),
    }
    run = client.create_run(
        exp_id, run_name=f"{variant}-seed{seed}", tags=run_tags, start_time=start
    )
    rid = run.info.run_id
    metrics = []
    for i, step in enumerate(STEPS):
        metrics.append(Metric("env_steps", float(step), 0, step))
        metrics.append(Metric("iteration", float(i), 0, step))
        if final is not None:  # a curve rising to `final`
            metrics.append(Metric("archive/best_return", final - 10.0 * (4 - i), 0, step))
            metrics.append(Metric("return/best", final - 20.0, 0, step))
        if score is not None:
            metrics.append(Metric("score/best", score[i], 0, step))
            metrics.append(Metric("score/mean", score[i] - 5, 0, step))
    summary = {"env_steps": env_steps, "wall_s": 1.5, "best_return": (final or -100.0) + 1.0}
    metrics += [Metric(f"summary/{k}", float(v), 0, 0) for k, v in summary.items()]
    params = [Param("rollout.archive_episode", "noisy")]
    if variant == "qd-td3" and seed != 2:  # seed 2 stands for a run older than the knobs
        params.append(Param("qdrl.role_assignment", "by_novelty"))
        params += [Param("td3.batch_mode", "per_actor"), Param("preset", "paper")]
    client.log_batch(rid, metrics=metrics, params=params)
    folder = tmp / rid
    folder.mkdir()
    n = 6
    pd.DataFrame(
        {
            "outcome_0": np.linspace(-0.9, 0.9, n),
            "outcome_1": np.linspace(-0.9, 0.5, n),
            "quality": np.arange(n, dtype=float),
            "episode_return": np.arange(n, dtype=float),
            "novelty": np.ones(n),
            "iteration": np.arange(n),
            "id": np.arange(n),
        }
    ).to_csv(folder / "archive.csv", index=False)
    (folder / "summary.json").write_text(json.dumps(summary))
    (folder / "config.toml").write_text(f'seed = {seed}\n[qdrl]\nvariant = "{variant}"\n')
    for name in ("archive.csv", "summary.json", "config.toml"):
        client.log_artifact(rid, str(folder / name))
    client.set_terminated(rid, status=status)
    return rid


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    """The store's URI; its runs are described by POINT_FINAL and ANT_SCORE, plus: an older
    duplicate of QD-TD3 seed 0 on POINT-MAZE and a FAILED run (both left out of the tables), an
    experiment with only a failed run, and a sweep of two member runs under a parent run."""
    from mlflow.tracking import MlflowClient

    root = tmp_path_factory.mktemp("store")
    uri = f"sqlite:///{root / 'mlflow.db'}"
    client = MlflowClient(tracking_uri=uri)
    art = (root / "mlruns").as_uri()
    files = root / "files"
    files.mkdir()
    point = client.create_experiment("qdray-point-maze", artifact_location=art)
    ant = client.create_experiment("qdray-ant-maze", artifact_location=art)
    failed = client.create_experiment("only-failed", artifact_location=art)
    sweeps = client.create_experiment("qdray-sweeps", artifact_location=art)
    _make_run(client, point, "qd-td3", POINT, 0, files, final=-500.0, start=1_000)  # older
    for variant, seeds in POINT_FINAL.items():
        for seed, final in seeds.items():
            _make_run(client, point, variant, POINT, seed, files, final=final, start=10_000)
    _make_run(client, point, "qd-td3", POINT, 3, files, final=0.0, status="FAILED")
    for variant, seeds in ANT_SCORE.items():
        for seed, score in seeds.items():
            _make_run(client, ant, variant, ANT, seed, files, score=score)
    _make_run(client, failed, "qd-td3", POINT, 0, files, final=-1.0, status="FAILED")
    parent = client.create_run(sweeps, tags={"sweep_id": "sw1", "qdray.role": "sweep"})
    client.set_terminated(parent.info.run_id)
    for seed in (0, 1):
        member = {"qdray.role": "member", "mlflow.parentRunId": parent.info.run_id}
        member["qdray.member"] = f"qd-td3,seed={seed}"
        tags = {"sweep_id": "sw1", **member}
        _make_run(client, sweeps, "qd-td3", POINT, seed, files, final=-20.0 - seed, tags=tags)
        for lr in (0.001, 0.0003):  # sweep sw2: a grid over the learning rate too
            member["qdray.member"] = f"qd-td3,seed={seed},lr={lr}"
            tags = {"sweep_id": "sw2", **member}
            final = -40.0 - seed if lr == 0.001 else -60.0 - seed
            _make_run(client, sweeps, "qd-td3", POINT, seed, files, final=final, tags=tags)
    return uri


@pytest.fixture(scope="module")
def point_runs(store):
    return qa.load_runs("qdray-point-maze", tracking_uri=store)


@pytest.fixture(scope="module")
def ant_runs(store):
    return qa.load_runs("qdray-ant-maze", tracking_uri=store)


def test_load_runs_of_an_experiment(store, point_runs):
    # 9 finished runs of POINT_FINAL and the older duplicate; the FAILED run is left out.
    assert len(point_runs) == sum(len(s) for s in POINT_FINAL.values()) + 1
    assert set(point_runs["status"]) == {"FINISHED"}
    for col in ("run_id", "variant", "env", "seed", "archive/best_return", "summary/env_steps"):
        assert col in point_runs
    assert point_runs["seed"].dtype == "Int64"
    assert set(point_runs["env"]) == {POINT}
    everything = qa.load_runs("qdray-point-maze", tracking_uri=store, statuses=None)
    assert len(everything) == len(point_runs) + 1
    assert "FAILED" in set(everything["status"])
    both = qa.load_runs(["qdray-point-maze", "qdray-ant-maze", "absent"], tracking_uri=store)
    assert set(both["env"]) == {POINT, ANT}


def test_load_runs_of_a_sweep_leaves_the_parent_out(store):
    runs = qa.load_runs(sweep="sw1", tracking_uri=store)
    assert sorted(runs["seed"]) == [0, 1]
    assert set(runs["role"]) == {"member"}
    assert runs["parent_run_id"].notna().all()


def test_a_sweep_over_a_setting_gives_a_row_per_setting(store):
    assert qa.member_setting("qd-td3,seed=0,lr=0.001") == "lr=0.001"
    assert qa.member_setting("qd-td3,seed=3") == ""
    assert qa.member_setting("seed=1,variant=d-td3,tau=0.01") == "tau=0.01"
    assert qa.member_setting(None) == ""
    runs = qa.load_runs(sweep="sw2", tracking_uri=store)
    t = qa.table1(runs).data
    qd = t[t["variant"] == "qd-td3"].set_index("setting")
    assert qd["algorithm"].tolist() == ["QD-TD3 (lr=0.0003)", "QD-TD3 (lr=0.001)"]
    assert qd.loc["lr=0.001", "seeds"] == 2  # not deduplicated against the other setting
    assert qd.loc["lr=0.001", "return_mean"] == pytest.approx(-40.5)
    assert qd.loc["lr=0.0003", "return_mean"] == pytest.approx(-60.5)
    assert len(t) == 2 + len(qa.VARIANTS) - 1
    curves = qa.learning_curves(runs, "archive/best_return")
    assert sorted(set(curves["setting"])) == ["lr=0.0003", "lr=0.001"]


def test_no_runs_is_a_clear_error(store):
    with pytest.raises(qa.AnalysisError, match="no MLflow experiment named 'nope'"):
        qa.load_runs("nope", tracking_uri=store)
    with pytest.raises(qa.AnalysisError, match="no runs in sweep 'nope'"):
        qa.load_runs(sweep="nope", tracking_uri=store)
    with pytest.raises(qa.AnalysisError, match="no FINISHED runs in experiment 'only-failed'"):
        qa.load_runs("only-failed", tracking_uri=store)


def test_table1_rows_numbers_and_paper_columns(point_runs):
    t = qa.table1(point_runs)
    d = t.data.set_index("variant")
    assert list(d.index) == list(qa.VARIANTS)
    for col in (
        "opt_quality",
        "opt_diversity",
        "pareto_selection",
        "seeds",
        "return_mean",
        "return_std",
        "paper_return_mean",
        "paper_return_std",
    ):
        assert col in d
    for variant, seeds in POINT_FINAL.items():
        values = np.array(list(seeds.values()))
        assert d.loc[variant, "seeds"] == len(values)  # the older duplicate does not count
        assert d.loc[variant, "return_mean"] == pytest.approx(values.mean())
        assert d.loc[variant, "return_std"] == pytest.approx(values.std(ddof=0))
        assert d.loc[variant, "any_episode_return_mean"] == pytest.approx(values.mean() + 1)
    assert d.loc["qd-td3", "return_std"] == pytest.approx(math.sqrt(2 / 3))
    assert list(d["paper_return_mean"]) == [-29, -35, -111, -128, -128]
    assert list(d["paper_return_std"]) == [1, 3, 59, 0, 0]
    ticks = t.display.set_index("Algorithm")[["Opt. Quality", "Opt. Diversity", "Pareto selection"]]
    assert ticks.loc["QD-TD3"].tolist() == ["✓", "✓", "✓"]
    assert ticks.loc["D-TD3 + PARETO"].tolist() == ["X", "✓", "✓"]
    assert ticks.loc["D-TD3"].tolist() == ["X", "✓", "X"]
    assert ticks.loc["Q-TD3 + PARETO"].tolist() == ["✓", "X", "✓"]
    assert ticks.loc["Q-TD3"].tolist() == ["✓", "X", "X"]
    shown = t.display.set_index("Algorithm")
    assert shown.loc["QD-TD3", "Episode return (± std)"] == "-29.0 ± 0.8"
    assert shown.loc["QD-TD3", "Paper (± std)"] == "-29 ± 1"
    assert set(point_runs["archive_episode"]) == {"noisy"}
    assert "final archive, noisy episodes)" in t.notes[0]
    assert "Env steps a run: 500." in t.notes
    assert "QD-TD3's roles dealt: by_novelty and random (qdrl.role_assignment)." in t.notes
    assert "Preset: paper; batches: per_actor and shared (td3.batch_mode)." in t.notes


def test_table1_a_variant_without_runs_is_a_dash_row_with_a_note(point_runs):
    t = qa.table1(point_runs)
    row = t.display.set_index("Algorithm").loc["Q-TD3"]
    assert row["Episode return (± std)"] == qa.DASH
    assert row["Seeds"] == qa.DASH
    assert math.isnan(t.data.set_index("variant").loc["q-td3", "return_mean"])
    assert any("Q-TD3: no runs" in n for n in t.notes)
    assert any("older run" in n for n in t.notes)


def test_table2_ours_then_the_paper_quoted(ant_runs):
    t = qa.table2(ant_runs)
    d = t.data
    ours, quoted = d[d["source"] == "qdray"], d[d["source"] == "paper"]
    assert list(ours["variant"]) == ["qd-td3", "q-td3"]
    assert list(quoted["algorithm"]) == [
        "QD-TD3",
        "NS-ES",
        "NSR-ES",
        "NSRA-ES",
        "ME-ES-EXPLORE-EXPLOIT",
        "ME-ES-EXPLORE",
        "ME-ES-EXPLOIT",
        "Q-TD3",
    ]
    qd = ours.set_index("variant").loc["qd-td3"]
    assert qd["final_mean"] == pytest.approx(-7.0)  # last scores -5 and -9
    assert qd["final_std"] == pytest.approx(2.0)
    assert qd["sampled_steps"] == 500
    assert qd["steps_to_threshold"] == 400  # the mean curve's first step at -10 or above
    assert qd["seeds_reaching_threshold"] == 2
    assert qd["ratio_to_qd_td3"] == 1
    q = ours.set_index("variant").loc["q-td3"]
    assert q["final_mean"] == pytest.approx(-25.0)
    assert q["final_std"] == pytest.approx(1.0)
    assert math.isinf(q["steps_to_threshold"]) and math.isinf(q["ratio_to_qd_td3"])
    ns = quoted.set_index("algorithm").loc["NS-ES"]
    assert (ns["final_mean"], ns["final_std"], ns["sampled_steps"]) == (-9, 5.6, 1e10)
    assert (ns["steps_to_threshold"], ns["ratio_to_qd_td3"]) == (8e9, 16)
    assert math.isinf(quoted.set_index("algorithm").loc["NSR-ES", "steps_to_threshold"])
    shown = t.display
    assert (shown["Source"] == "quoted from the paper").sum() == len(qa.PAPER_TABLE2)
    assert shown["Algorithm"].iloc[2] == "QD-TD3 (paper)"
    assert shown["Steps to -10"].tolist()[:2] == ["4e2", "∞"]
    assert shown["Final Perf. (± std)"].iloc[0] == "-7.0 ± 2.0"


def test_table2_without_ant_runs_keeps_dash_rows(point_runs):
    t = qa.table2(point_runs)
    ours = t.display[t.display["Source"] == "qdray"]
    assert ours["Algorithm"].tolist() == ["QD-TD3", "Q-TD3"]
    assert (ours["Final Perf. (± std)"] == qa.DASH).all()
    assert any("QD-TD3: no runs" in n for n in t.notes)
    assert any("other environments left out" in n for n in t.notes)
    assert len(t.data) == 2 + len(qa.PAPER_TABLE2)


def test_mean_curve_on_a_common_grid():
    a = (np.array([0.0, 10.0, 20.0, 30.0]), np.array([0.0, 1.0, 2.0, 3.0]))
    b = (np.array([5.0, 15.0, 25.0]), np.array([10.0, 20.0, 30.0]))
    c = qa.mean_curve([a, b])
    # From the latest first step (5) to the earliest last step (25), at every recorded step.
    assert c["step"].tolist() == [5, 10, 15, 20, 25]
    # Previous value: a is 0 at 5, 1 at 10 and 15, 2 at 20 and 25; b is 10, 10, 20, 20, 30.
    assert c["mean"].tolist() == [5.0, 5.5, 10.5, 11.0, 16.0]
    assert c["std"].tolist() == [5.0, 4.5, 9.5, 9.0, 14.0]
    assert (c["seeds"] == 2).all()
    linear = qa.mean_curve([a, b], interpolation="linear")
    assert linear["mean"].tolist() == [5.25, 8.0, 10.75, 13.5, 16.25]
    everything = qa.mean_curve([a, b], span="all")
    assert everything["step"].iloc[-1] == 30 and everything["mean"].iloc[-1] == 16.5
    assert qa.first_step_at(c, 11.0) == 20
    assert math.isinf(qa.first_step_at(c, 100.0))
    assert math.isnan(qa.first_step_at(qa.mean_curve([]), 0.0))


def test_learning_curves_per_env_and_variant(store, point_runs):
    curves = qa.learning_curves(point_runs, "archive/best_return")
    assert set(curves["variant"]) == set(POINT_FINAL)
    last = curves.groupby("variant").tail(1).set_index("variant")
    assert (last["step"] == STEPS[-1]).all()
    assert last.loc["qd-td3", "mean"] == pytest.approx(-29.0)
    assert last.loc["qd-td3", "seeds"] == 3
    first = curves.groupby("variant").head(1).set_index("variant")
    assert first.loc["d-td3", "mean"] == pytest.approx(-100.0 - 40.0)
    assert qa.learning_curves(point_runs, "no/such_metric").empty


def test_representative_seed_is_the_median_one(point_runs):
    runs, _ = qa.latest_per_seed(point_runs)
    qd = runs[runs["variant"] == "qd-td3"]
    assert qa.representative_run(qd, "archive/best_return")["seed"] == 2  # -29 of -30, -28, -29
    assert qa.representative_run(qd, "absent")["seed"] == 0


def test_figures_are_written(tmp_path, point_runs, ant_runs):
    runs = pd.concat([point_runs, ant_runs], ignore_index=True)
    f3 = qa.figure3(runs, tmp_path / "f3.png")
    f5 = qa.figure5(runs, POINT, tmp_path / "f5.png", seeds={"d-td3": 1})
    for path in (f3, f5):
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(qa.AnalysisError, match="no run of d-td3 seed 7"):
        qa.figure5(runs, POINT, tmp_path / "f5.png", seeds={"d-td3": 7})
    with pytest.raises(qa.AnalysisError, match="no runs of"):
        qa.figure5(point_runs, ANT, tmp_path / "f5.png")


def test_source_from_env(monkeypatch):
    monkeypatch.delenv("QDRAY_SUMMARIES", raising=False)
    monkeypatch.delenv("QDRAY_SWEEP", raising=False)
    monkeypatch.delenv("QDRAY_EXPERIMENT", raising=False)
    assert qa.source_from_env("a") == {"experiment": "a"}
    monkeypatch.setenv("QDRAY_EXPERIMENT", "b, c")
    assert qa.source_from_env("a") == {"experiment": ["b", "c"]}
    monkeypatch.setenv("QDRAY_SWEEP", "sw")
    assert qa.source_from_env("a") == {"sweep": "sw"}
    monkeypatch.setenv("QDRAY_SUMMARIES", "results/a, results/b.json")
    assert qa.source_from_env("a") == {"summaries": ["results/a", "results/b.json"]}


def test_paired_notebooks_match_their_scripts():
    import jupytext

    for name in qa.NOTEBOOKS:
        script = jupytext.read(qa.REPO / "analysis" / f"{name}.py")
        notebook = jupytext.read(qa.REPO / "analysis" / f"{name}.ipynb")
        assert [c.source for c in script.cells] == [c.source for c in notebook.cells], name


def _csv(path: Path) -> pd.DataFrame:
    return pd.read_csv(path)


def test_notebooks_run_headless(store, tmp_path, monkeypatch):
    monkeypatch.delenv("QDRAY_SWEEP", raising=False)
    monkeypatch.delenv("QDRAY_EXPERIMENT", raising=False)
    monkeypatch.setenv("MLFLOW_TRACKING_URI", store)
    monkeypatch.setenv("QDRAY_ANALYSIS_OUT", str(tmp_path))
    results = qa.run_notebooks()
    assert results == {name: None for name in qa.NOTEBOOKS}
    t1 = _csv(tmp_path / "table1.csv")
    assert t1["variant"].tolist() == list(qa.VARIANTS)
    assert t1.set_index("variant").loc["qd-td3", "return_mean"] == pytest.approx(-29.0)
    md1 = (tmp_path / "table1.md").read_text()
    for variant in qa.VARIANTS:
        assert f"| {qa.LABELS[variant]} |" in md1
    t2 = _csv(tmp_path / "table2.csv")
    assert len(t2) == 2 + len(qa.PAPER_TABLE2)
    assert (t2["source"] == "paper").sum() == len(qa.PAPER_TABLE2)
    ours = t2[t2["source"] == "qdray"].set_index("variant")
    assert ours.loc["qd-td3", "steps_to_threshold"] == 400
    md2 = (tmp_path / "table2.md").read_text()
    assert "| NSRA-ES (paper) | quoted from the paper |" in md2
    for png in ("figure3.png", "figure5_point_maze.png", "figure5_ant_maze.png"):
        assert (tmp_path / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", png
    # Table 2's notebook: its per-seed-set table, Figure 3b, the coverage maps, and a store of
    # quick runs only (500 env steps each) says that their numbers mean nothing.
    for png in ("figure3b.png", "coverage_ant_maze.png"):
        assert (tmp_path / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", png
    seed_sets = _csv(tmp_path / "table2_seed_sets.csv")
    assert set(seed_sets["variant"]) == {"qd-td3", "q-td3"}
    assert set(seed_sets["seed_set"]) == {"tuning"}  # seeds 0 and 1 only
    per_seed = _csv(tmp_path / "table2_per_seed.csv")
    assert set(per_seed["variant"]) == {"qd-td3", "q-td3"} and set(per_seed["seed"]) == {0, 1}
    passed = per_seed[per_seed["measure"] == "iterations whose best passed -30"]
    assert passed.set_index(["variant", "seed"])["value"].to_dict() == {
        ("q-td3", 0): 4,
        ("q-td3", 1): 4,
        ("qd-td3", 0): 4,
        ("qd-td3", 1): 3,
    }
    executed = (tmp_path / "table2_ant_maze.ipynb").read_text()
    assert "QUICK RUNS ONLY" in executed and "their numbers mean nothing" in executed
    assert "logged no episode.gif" in executed  # the test runs log none
    for name in qa.NOTEBOOKS:
        assert (tmp_path / f"{name}.ipynb").exists()
    # Table 2 on POINT-MAZE: the store's QD-TD3 runs (no ES run there) and its pictures.
    md_es = (tmp_path / "table2_point_maze.md").read_text()
    assert "| QD-TD3 | final performance |" in md_es
    ratios_md = (tmp_path / "table2_point_maze_ratios.md").read_text()
    # The store's two QD-TD3 settings (one labelled by its preset), each rated against the other.
    assert "| QD-TD3 | QD-TD3 (preset paper) | ratio to QD-TD3 |" in ratios_md
    assert "| QD-TD3 (preset paper) | QD-TD3 | ratio to QD-TD3 |" in ratios_md
    assert "the ratios to each QD-TD3 setting" in ratios_md
    for png in ("figure_point_maze_es.png", "coverage_point_maze_es.png"):
        assert (tmp_path / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", png
    # A sweep: the POINT-MAZE table from its two members.
    out = tmp_path / "sweep"
    assert qa.run_notebooks(["table1_point_maze"], out=out, sweep="sw1") == {
        "table1_point_maze": None
    }
    t1 = _csv(out / "table1.csv").set_index("variant")
    assert t1.loc["qd-td3", "seeds"] == 2
    assert t1.loc["qd-td3", "return_mean"] == pytest.approx(-20.5)


def test_a_failing_notebook_is_reported_and_the_others_run(tmp_path):
    import jupytext

    for name, code in (("bad", "raise ValueError('no runs here')"), ("good", "x = 1")):
        nb = jupytext.reads(f"# %%\n{code}\n", fmt="py:percent")
        jupytext.write(nb, tmp_path / f"{name}.py", fmt="py:percent")
    results = qa.run_notebooks(["bad", "good"], out=tmp_path / "out", notebooks_dir=tmp_path)
    assert results["good"] is None
    assert results["bad"] == "ValueError: no runs here"
    assert (tmp_path / "out" / "bad.ipynb").exists()


def test_plot_coverage_still_writes_a_png(tmp_path):
    from qdray.envs import ENVS
    from qdray.plots import plot_coverage

    outcomes = np.array([[0.0, -0.9], [-0.5, 0.8], [0.5, 0.0]])
    path = plot_coverage(ENVS[POINT], outcomes, np.arange(3), tmp_path / "c" / "coverage.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def _script(name: str):
    return load_script(name)


def _point_maze_seeds():
    return _script("point_maze_seeds")


def test_seed_curves_read_each_summarys_mlflow_run(store, point_runs, tmp_path):
    script = _point_maze_seeds()
    rows = point_runs[point_runs["variant"] == "d-td3-pareto"]
    for _, run in rows.iterrows():
        summary = {
            "variant": run["variant"],
            "seed": int(run["seed"]),
            "mlflow_run_id": run["run_id"],
        }
        (tmp_path / f"d-td3-pareto-seed{run['seed']}.json").write_text(json.dumps(summary))
    data = script.curves([tmp_path], keys=("archive/best_return",), tracking_uri=store)
    assert sorted(set(data["run"])) == ["d-td3-pareto-seed0", "d-td3-pareto-seed1"]
    for seed, final in POINT_FINAL["d-td3-pareto"].items():  # the curve _make_run logged
        curve = data[data["seed"] == seed].sort_values("step")
        assert curve["step"].tolist() == STEPS
        assert curve["value"].tolist() == [final - 10.0 * (4 - i) for i in range(len(STEPS))]
    # return/best is flat (final - 20 at every step): its first and last steps are the curve.
    flat = script.curves([tmp_path], keys=("return/best",), tracking_uri=store)
    assert flat["step"].tolist() == [STEPS[0], STEPS[-1]] * 2
    assert flat["value"].tolist() == [
        f - 20.0 for f in POINT_FINAL["d-td3-pareto"].values() for _ in "ab"
    ]
    png = script.plot_curves(data, tmp_path / "curves.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_seed_curves_of_a_run_the_store_lacks_name_the_summary(store, tmp_path):
    script = _point_maze_seeds()
    summary = {"variant": "qd-td3", "seed": 0, "mlflow_run_id": "0" * 32}
    (tmp_path / "qd-td3-seed0.json").write_text(json.dumps(summary))
    with pytest.raises(SystemExit, match="qd-td3-seed0.json"):
        script.curves([tmp_path], tracking_uri=store)


def test_seed_table_counts_a_policy_at_the_goal_and_marks_older_summaries():
    script = _point_maze_seeds()
    base = {"variant": "qd-td3", "best_return": -45.0, "wall_s": 300.0}
    runs = {
        "qd-td3": [
            # Only a noisy exploration episode reached the goal: no policy did.
            {**base, "seed": 0, "goal_reached_at": None, "exploration_goal_reached_at": 1_550},
            {**base, "seed": 1, "goal_reached_at": 43_197, "exploration_goal_reached_at": 1_200},
        ],
        # An older summary: its goal step counted any episode.
        "d-td3-pareto": [{**base, "variant": "d-td3-pareto", "seed": 0, "goal_reached_at": 900}],
    }
    text = script.table(runs)
    rows = {line.split(" | ")[0].strip("| "): line for line in text.splitlines()}
    assert "| 1/2 | never, 43,197 |" in rows["qd-td3"]
    assert "| 1/1 † | 900 † |" in rows["d-td3-pareto"]
    assert text.splitlines()[-1] == script.ANY_EPISODE
    assert script.ANY_EPISODE not in script.table({"qd-td3": runs["qd-td3"]})


def _one_machine_run(client, exp, variant, seed, summary, params):
    from mlflow.entities import Metric, Param

    tags = {"variant": variant, "env": ANT, "seed": str(seed)}
    rid = client.create_run(exp, run_name=f"{variant}-seed{seed}", tags=tags).info.run_id
    metrics = [Metric(f"summary/{k}", float(v), 0, 0) for k, v in summary.items()]
    metrics.append(Metric("score/best", summary["best_score"], 0, 100))
    client.log_batch(rid, metrics=metrics, params=[Param(k, str(v)) for k, v in params.items()])
    client.set_terminated(rid)


def test_table2_seed_sets_gives_each_set_its_column_and_the_floor_its_rows(tmp_path):
    from mlflow.tracking import MlflowClient

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    client = MlflowClient(tracking_uri=uri)
    exp = client.create_experiment("one-machine", artifact_location=(tmp_path / "a").as_uri())
    preset = {"preset": "qdray-ant", "qdrl.max_env_steps": 6_000_000}
    trained = {**preset, "qdrl.gradient_steps_ratio": 0.05}
    base = {"env_steps": 6_000_000, "archive_coverage": 0.1, "wall_s": 5400.0}
    scores = {0: -28.0, 1: -32.0, 2: -27.0, 100: -29.0, 101: -26.0, 102: -40.0, 7: 0.0}
    for seed, score in scores.items():
        reached = {"steps_to_score_-30": 1e6 * (1 + seed % 3)} if score >= -30 else {}
        summary = {**base, "best_score": score, **reached}
        _one_machine_run(client, exp, "q-td3", seed, summary, trained)
    for seed in (0, 100):  # the floor: no gradient step, a short run
        floor = {**base, "env_steps": 240_000, "best_score": -59.0, "archive_coverage": 0.01}
        params = {**preset, "qdrl.max_env_steps": 240_000, "qdrl.gradient_steps_ratio": 0.0}
        _one_machine_run(client, exp, "qd-td3", seed, floor, params)
    t = qa.table2_seed_sets(qa.load_runs("one-machine", tracking_uri=uri))
    shown = t.display.set_index(["Algorithm", "Measure"])
    q = "Q-TD3 (preset qdray-ant, 6e6 steps)"
    floor = "QD-TD3 (untrained, preset qdray-ant, 2.4e5 steps)"
    tuning, confirmation = "tuning seeds 0, 1, 2", "confirmation seeds 100, 101, 102"
    # The floor's rows come first (the variants in the paper's order).
    assert t.display["Algorithm"].iloc[0] == floor
    assert shown.loc[(q, "best final distance"), tuning] == "-29.0 ± 2.2 (-28.0, -32.0, -27.0)"
    assert shown.loc[(q, "best final distance"), confirmation] == (
        "-31.7 ± 6.0 (-29.0, -26.0, -40.0)"
    )
    assert shown.loc[(q, "best final distance"), "Paper"] == "-26 ± 2"
    assert shown.loc[(q, "first reached -30"), tuning] == "2/3: 1e6, never, 3e6"
    assert shown.loc[(q, "first reached -30"), confirmation] == "2/3: 2e6, 3e6, never"
    assert shown.loc[(q, "first reached -20"), tuning] == "0/3: never, never, never"
    assert shown.loc[(q, "wall time, min"), tuning] == "90 ± 0 (90, 90, 90)"
    assert shown.loc[(floor, "best final distance"), tuning] == "-59.0"
    assert shown.loc[(floor, "best final distance"), "Paper"] == qa.DASH
    assert shown.loc[(floor, "archive coverage"), confirmation] == "0.01"
    assert any("seeds outside the sets left out: 7" in n for n in t.notes)
    assert any("2 of these runs are quick runs" in n for n in t.notes)  # the floor's
    # Runs already labelled (as the notebook passes them) give the same table.
    again = qa.table2_seed_sets(
        qa.with_budget_labels(qa.load_runs("one-machine", tracking_uri=uri))
    )
    pd.testing.assert_frame_equal(again.display, t.display)
    per_seed = t.data[(t.data["measure"] == "best final distance") & (t.data["variant"] == "q-td3")]
    assert sorted(per_seed["seed"]) == [0, 1, 2, 100, 101, 102]


def test_table2_per_seed_reads_the_histories_of_the_summaries_runs_from_their_store(tmp_path):
    """Summaries say which runs count; with_store gives them the store that holds their runs,
    and table2_per_seed reads each seed's histories from it (a run the store lacks reads –)."""
    from mlflow.entities import Metric, Param
    from mlflow.tracking import MlflowClient

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    client = MlflowClient(tracking_uri=uri)
    exp = client.create_experiment("one-machine", artifact_location=(tmp_path / "a").as_uri())
    settings = {"max_env_steps": 4_000, "gradient_steps_ratio": 0.1}
    folder = tmp_path / "summaries"
    # Four iterations of 1,000 env steps: seed 0 passes -30 twice, its best (-25) at 3,000.
    histories = {
        0: ([-59.5, -28.0, -25.0, -40.0], [0.01, 0.10, 0.20, 0.30], [0.5, 0.6, 0.7, 0.4]),
        100: ([-59.6, -59.2, -59.4, -45.0], [0.01, 0.01, 0.02, 0.05], None),
    }
    for seed, (best, coverage, at_bound) in histories.items():
        tags = {"variant": "qd-td3", "env": ANT, "seed": str(seed)}
        rid = client.create_run(exp, run_name=f"qd-td3-seed{seed}", tags=tags).info.run_id
        metrics = []
        for i, step in enumerate((1_000, 2_000, 3_000, 4_000)):
            metrics.append(Metric("score/best", best[i], 0, step))
            metrics.append(Metric("archive/coverage", coverage[i], 0, step))
            if at_bound is not None:  # seed 100 stands for a run older than the metric
                metrics.append(Metric("policy/at_bound", at_bound[i], 0, step))
        client.log_batch(rid, metrics=metrics, params=[Param("preset", "qdray-ant")])
        client.set_terminated(rid)
        reached = {"steps_to_score_-30": 2_000} if seed == 0 else {}
        summary = {
            "best_score": max(best),
            "archive_coverage": coverage[-1],
            "archive_size": 40 + seed,
            "wall_s": 600.0,
            **reached,
        }
        _summary_file(
            folder / f"qd-td3-seed{seed}.json",
            "qd-td3",
            seed,
            None,
            4_000,
            settings,
            env=ANT,
            **{**summary, "mlflow_run_id": rid, "preset": "qdray-ant"},
        )
    # A run whose store did not travel (its id is in no store here).
    _summary_file(
        folder / "qd-td3-seed101.json",
        "qd-td3",
        101,
        None,
        4_000,
        settings,
        env=ANT,
        best_score=-26.0,
        archive_size=7,
        preset="qdray-ant",
    )
    runs = qa.load_runs(summaries=[folder])
    # A store that does not exist is not made, and attaches nothing.
    missing = tmp_path / "none" / "mlflow.db"
    assert qa.with_store(runs, f"sqlite:///{missing}")["tracking_uri"].isna().all()
    assert not missing.exists()
    stored = qa.with_store(runs, uri)
    assert stored.set_index("seed")["tracking_uri"].to_dict() == {0: uri, 100: uri, 101: None}
    assert runs["tracking_uri"].isna().all()  # the rows given are left as they were

    t = qa.table2_per_seed(stored)
    shown = t.display.set_index("Measure")
    assert list(shown.columns[1:]) == [
        "seed 0 (tuning)",
        "seed 100 (confirmation)",
        "seed 101 (confirmation)",
    ]
    row = shown.loc["best final distance (the run's best, one episode)"]
    assert row.tolist()[1:] == ["-25.00, at 3e3", "-45.00, at 4e3", "-26.00"]
    assert shown.loc["first reached -30 / -20 / -10", "seed 0 (tuning)"] == "2e3 / never / never"
    passed = shown.loc["iterations whose best passed -30"]
    assert passed.tolist()[1:] == ["2 of 4", "0 of 4", qa.DASH]
    below = shown.loc["iterations whose best is below -59 (at the start)"]
    assert below.tolist()[1:] == ["25%", "75%", qa.DASH]
    coverage = shown.loc["archive coverage (10 × 10 grid), and at each quarter"]
    assert coverage["seed 0 (tuning)"] == "0.30 (0.01 at 1e3, 0.10 at 2e3, 0.20 at 3e3)"
    torques = shown.loc["archive episodes' torques at the bound, median over iterations"]
    assert torques.tolist()[1:] == ["55%", "not logged", qa.DASH]
    assert shown.loc["archive size"].tolist()[1:] == ["40", "140", "7"]
    assert any("1 of these runs has no metric history" in n for n in t.notes)
    # Table 2's final perf. is each seed's last score/best, here from the histories alone.
    t2 = qa.table2(stored)
    ours = t2.data[t2.data["source"] == "qdray"].set_index("variant")
    qd = ours.loc["qd-td3"]
    assert (qd["final_mean"], qd["final_std"]) == (pytest.approx(-42.5), pytest.approx(2.5))
    assert any("final perf. over 2 of its 3 seeds" in n for n in t2.notes)
    bare_t2 = qa.table2(runs).data
    assert bare_t2[bare_t2["source"] == "qdray"]["final_mean"].isna().all()
    # Without the store, every cell that needs a history reads –.
    bare = qa.table2_per_seed(runs).display.set_index("Measure")
    assert bare.loc["iterations whose best passed -30"].tolist()[1:] == [qa.DASH] * 3
    assert bare.loc["best final distance (the run's best, one episode)", "seed 0 (tuning)"] == (
        "-25.00"
    )


def _es_row(variant, seed, goal, score, steps, start=0):
    return {
        "run_id": f"{variant}-{seed}-{start}",
        "variant": variant,
        "env": qa.POINT_MAZE,
        "seed": seed,
        "setting": "",
        "start_time": pd.Timestamp(start, unit="s"),
        "summary/best_score": score,
        "summary/goal_reached_at": goal,
        "summary/env_steps": steps,
        "summary/archive_coverage": 0.25,
    }


def test_table2_point_maze_counts_ratios_and_bounds_by_hand():
    nan = float("nan")
    rows = [
        # QD-TD3: every seed at the goal; tuning mean 100, confirmation mean 200.
        _es_row("qd-td3", 0, 50.0, -0.05, 1000.0),
        _es_row("qd-td3", 1, 150.0, -0.05, 1000.0),
        _es_row("qd-td3", 100, 200.0, -0.05, 1000.0),
        _es_row("qd-td3", 101, nan, -0.5, 1000.0),
        # NS-ES: tuning seeds both at the goal (mean 1500: 15x); a confirmation seed that never
        # got there counts its budget, 10,000: a lower bound of 10,000 / 200 = 50x.
        _es_row("ns-es", 0, 1000.0, -0.05, 10_000.0),
        _es_row("ns-es", 1, 2000.0, -0.05, 10_000.0),
        _es_row("ns-es", 100, nan, -0.6, 10_000.0),
        # ME-ES explore: one tuning seed never at the goal: (3,000 + 10,000) / 2 over QD-TD3's
        # complete 100, a lower bound.
        _es_row("me-es-explore", 0, 3000.0, -0.05, 10_000.0),
        _es_row("me-es-explore", 1, nan, -0.6, 10_000.0),
        # An older ns-es run of seed 0 is left out for the latest one.
        _es_row("ns-es", 0, 1.0, 0.0, 10.0, start=-5),
        # A seed outside the sets is left out with a note.
        _es_row("ns-es", 7, 1.0, 0.0, 10.0),
    ]
    table = qa.table2_point_maze(pd.DataFrame(rows))
    shown = table.display.set_index(["Algorithm", "Measure"])
    tuning, confirmation = "tuning seeds 0, 1, 2", "confirmation seeds 100, 101, 102"
    assert shown.loc[("NS-ES", "ratio to QD-TD3"), tuning] == "15"
    # QD-TD3's confirmation mean counts seed 101's budget: (200 + 1000) / 2 = 600, a lower bound
    # of its own, and NS-ES's 10,000 is one too: no order can be said.
    assert shown.loc[("NS-ES", "ratio to QD-TD3"), confirmation] == "? 16.7"
    assert shown.loc[("QD-TD3", "ratio to QD-TD3"), confirmation] == "1"
    assert shown.loc[("QD-TD3", "ratio to QD-TD3"), tuning] == "1"
    assert shown.loc[("ME-ES-EXPLORE", "ratio to QD-TD3"), tuning] == "≥ 65"
    # No seed-by-seed ratio (seed k of two algorithms shares nothing), and no interval with
    # fewer than three seeds at the goal on a side.
    assert "ratio, seed by seed" not in set(table.display["Measure"])
    assert shown.loc[("NS-ES", "ratio to QD-TD3, 95% interval"), tuning] == qa.DASH
    assert shown.loc[("QD-TD3", "ratio to QD-TD3, 95% interval"), tuning] == qa.DASH
    assert shown.loc[("NS-ES", "steps to the goal"), tuning] == "2/2: 1e3, 2e3"
    assert shown.loc[("NS-ES", "steps to the goal"), confirmation].startswith("0/1: never")
    assert shown.loc[("NS-ES", "sampled steps"), tuning] == "1e4"
    assert shown.loc[("NS-ES", "archive coverage"), tuning].startswith("0.25 ± 0.00")
    assert any("outside the sets left out: 7" in n for n in table.notes)
    data = table.data
    kept = data[(data["variant"] == "ns-es") & (data["seed"] == 0)]
    assert kept["goal_reached_at"].tolist() == [1000.0]


def test_the_ratio_interval_resamples_each_side_on_its_own_by_enumeration():
    # Every resample of three seeds, each side drawn apart: the exact bootstrap distribution of
    # the ratio of the two means, and its 2.5% and 97.5% quantiles (the smallest ratio whose
    # share of the 27 x 27 outcomes reaches each).
    def exact(mine, reference):
        means = [
            [sum(c) / len(c) for c in itertools.product(side, repeat=len(side))]
            for side in (mine, reference)
        ]
        ratios = sorted(a / b for a in means[0] for b in means[1])
        n = len(ratios)
        return ratios[math.ceil(0.025 * n) - 1], ratios[math.ceil(0.975 * n) - 1]

    for mine, reference in (([1, 2, 3], [1, 2, 3]), ([1, 2, 3], [1, 1, 1]), ([4, 4, 9], [1, 2, 3])):
        lo, hi = qa.bootstrap_ratio_interval(mine, reference)
        want_lo, want_hi = exact(mine, reference)
        assert lo == pytest.approx(want_lo) and hi == pytest.approx(want_hi), (mine, reference)
    # Equal sides resampled together (paired by seed) would give 1 to 1; apart, 0.5 to 2.
    assert qa.bootstrap_ratio_interval([1, 2, 3], [1, 2, 3]) == pytest.approx((0.5, 2.0))
    assert math.isnan(qa.bootstrap_ratio_interval([1.0, float("nan")], [1.0])[0])


def test_table2_point_maze_gives_the_ratio_an_interval_with_three_seeds_at_the_goal():
    nan = float("nan")
    rows = [
        *(_es_row("qd-td3", s, g, -0.05, 1000.0) for s, g in ((0, 100.0), (1, 200.0), (2, 300.0))),
        *(_es_row("ns-es", s, g, -0.05, 1e4) for s, g in ((0, 1000.0), (1, 2000.0), (2, 3000.0))),
        # Two of three at the goal: no interval.
        *(_es_row("nsr-es", s, g, -0.05, 1e4) for s, g in ((0, 1000.0), (1, nan), (2, 3000.0))),
    ]
    table = qa.table2_point_maze(pd.DataFrame(rows))
    shown = table.display.set_index(["Algorithm", "Measure"])
    tuning = "tuning seeds 0, 1, 2"
    assert shown.loc[("NS-ES", "ratio to QD-TD3"), tuning] == "10"
    lo, hi = qa.bootstrap_ratio_interval([1000.0, 2000.0, 3000.0], [100.0, 200.0, 300.0])
    assert (lo, hi) == pytest.approx((5.0, 20.0))
    assert shown.loc[("NS-ES", "ratio to QD-TD3, 95% interval"), tuning] == "5 to 20"
    assert shown.loc[("NSR-ES", "ratio to QD-TD3"), tuning] == "≥ 23.3"
    assert shown.loc[("NSR-ES", "ratio to QD-TD3, 95% interval"), tuning] == qa.DASH
    assert shown.loc[("QD-TD3", "ratio to QD-TD3, 95% interval"), tuning] == qa.DASH


def test_table2_point_maze_takes_its_ratios_to_the_qdray_preset():
    nan = float("nan")
    paper, qdray = "preset paper, 2e6 steps", "preset qdray, 2e5 steps"

    def row(variant, seed, goal, steps, setting):
        return {**_es_row(variant, seed, goal, -0.05, steps), "setting": setting}

    rows = [
        # The paper's preset sorts first, but the ratios are to the qdray preset's runs.
        row("qd-td3", 0, nan, 2_000_000.0, paper),
        row("qd-td3", 1, 1_000_000.0, 2_000_000.0, paper),
        row("qd-td3", 0, 100_000.0, 200_000.0, qdray),
        row("qd-td3", 1, 300_000.0, 200_000.0, qdray),
        row("ns-es", 0, 4_000_000.0, 1e7, ""),
        row("ns-es", 1, 8_000_000.0, 1e7, ""),
    ]
    tuning = "tuning seeds 0, 1, 2"
    table = qa.table2_point_maze(pd.DataFrame(rows))
    shown = table.display.set_index(["Algorithm", "Measure"])
    # NS-ES: 6e6 over the qdray preset's 2e5; the paper's preset: (2e6 + 1e6) / 2 = 1.5e6 over
    # 2e5, a lower bound (its seed 0 never reached the goal).
    assert shown.loc[("NS-ES", "ratio to QD-TD3"), tuning] == "30"
    assert shown.loc[(f"QD-TD3 ({qdray})", "ratio to QD-TD3"), tuning] == "1"
    assert shown.loc[(f"QD-TD3 ({paper})", "ratio to QD-TD3"), tuning] == "≥ 7.5"
    assert f"Ratio to QD-TD3: to QD-TD3 ({qdray})." in table.notes
    # Asked for by name, the paper's preset is the reference.
    by_paper = qa.table2_point_maze(pd.DataFrame(rows), reference=paper)
    shown = by_paper.display.set_index(["Algorithm", "Measure"])
    assert shown.loc[("NS-ES", "ratio to QD-TD3"), tuning] == "≤ 4"
    with pytest.raises(qa.AnalysisError, match="no QD-TD3 runs with setting 'preset x'"):
        qa.table2_point_maze(pd.DataFrame(rows), reference="preset x")
    # The ratios to each QD-TD3 setting in turn, the reference's own row left out.
    ratios = qa.table2_point_maze_ratios(pd.DataFrame(rows)).display
    ratios = ratios.set_index(["reference", "Algorithm", "Measure"])
    assert ratios.loc[(f"QD-TD3 ({paper})", "NS-ES", "ratio to QD-TD3"), tuning] == "≤ 4"
    assert ratios.loc[(f"QD-TD3 ({qdray})", "NS-ES", "ratio to QD-TD3"), tuning] == "30"
    assert ratios.loc[(f"QD-TD3 ({qdray})", f"QD-TD3 ({paper})", "ratio to QD-TD3"), tuning] == (
        "≥ 7.5"
    )
    assert len(ratios) == 16  # two references, two other rows each, four measures
    assert qa.table2_point_maze_ratios(pd.DataFrame(rows[4:])).display.empty
    # A QD-TD3 setting whose runs are all outside the seed sets is no reference (nor a row).
    outside = [*rows, row("qd-td3", 7, 50_000.0, 100_000.0, "preset qdray, 1e5 steps")]
    assert len(qa.table2_point_maze_ratios(pd.DataFrame(outside)).display) == 16


def test_table2_point_maze_gives_the_ratio_on_both_counts_by_hand():
    """An ES run's env steps are its perturbations' and its mean's evaluations'; the ME-ES
    code's count, Table 2's, is the first. The ratio to QD-TD3 is given on each, QD-TD3's one
    count below both."""
    nan = float("nan")

    def es(seed, goal, steps, goal_p, steps_p):
        return {
            **_es_row("ns-es", seed, goal, -0.05, steps),
            "summary/goal_reached_at_in_perturbation_steps": goal_p,
            "summary/perturbation_env_steps": steps_p,
        }

    rows = [
        _es_row("qd-td3", 0, 100.0, -0.05, 1000.0),
        _es_row("qd-td3", 1, 300.0, -0.05, 1000.0),
        # Both at the goal: totals 2,000 and 6,000 (mean 4,000, 20x QD-TD3's 200), of which
        # the perturbations' 1,500 and 4,500 (mean 3,000, 15x).
        es(0, 2000.0, 2000.0, 1500.0, 1500.0),
        es(1, 6000.0, 6000.0, 4500.0, 4500.0),
        # Confirmation: a seed that never got there counts its budget on each count: 8,000
        # perturbation steps of 10,000 in all. QD-TD3 has none there: no ratio.
        es(100, nan, 10_000.0, nan, 8000.0),
    ]
    shown = qa.table2_point_maze(pd.DataFrame(rows)).display.set_index(["Algorithm", "Measure"])
    tuning, confirmation = "tuning seeds 0, 1, 2", "confirmation seeds 100, 101, 102"
    assert shown.loc[("NS-ES", "ratio to QD-TD3"), tuning] == "20"
    assert shown.loc[("NS-ES", "ratio to QD-TD3, perturbation steps"), tuning] == "15"
    assert shown.loc[("QD-TD3", "ratio to QD-TD3, perturbation steps"), tuning] == "1"
    assert shown.loc[("NS-ES", "sampled steps"), tuning] == "4e3"
    assert shown.loc[("NS-ES", "sampled steps, perturbations"), tuning] == "3e3"
    assert shown.loc[("NS-ES", "steps to the goal, perturbations"), tuning] == "2/2: 1.5e3, 4.5e3"
    assert shown.loc[("NS-ES", "sampled steps, perturbations"), confirmation] == "8e3"
    assert shown.loc[("NS-ES", "steps to the goal, perturbations"), confirmation] == ("0/1: never")
    assert shown.loc[("QD-TD3", "sampled steps, perturbations"), tuning] == qa.DASH
    # A run from before the two counts has the total alone.
    old = qa.table2_point_maze(pd.DataFrame([*rows[:2], _es_row("ns-es", 0, 2000.0, -0.05, 2e3)]))
    old = old.display.set_index(["Algorithm", "Measure"])
    assert old.loc[("NS-ES", "ratio to QD-TD3"), tuning] == "10"
    assert old.loc[("NS-ES", "ratio to QD-TD3, perturbation steps"), tuning] == qa.DASH
    assert old.loc[("NS-ES", "steps to the goal, perturbations"), tuning] == qa.DASH


def test_es_runs_are_labelled_with_their_population():
    runs = pd.DataFrame(
        [
            {
                "variant": "ns-es",
                "setting": "",
                "preset": "paper",
                "max_env_steps": 1e8,
                "es_pairs": 50.0,
                "gradient_steps_ratio": float("nan"),
            },
            {
                "variant": "ns-es",
                "setting": "",
                "preset": "paper",
                "max_env_steps": 1e8,
                "es_pairs": 500.0,
                "gradient_steps_ratio": float("nan"),
            },
            # QD-TD3's actor as the ES policy: every ES run from before the ME-ES code's network.
            {
                "variant": "ns-es",
                "setting": "",
                "preset": "paper",
                "max_env_steps": 1e8,
                "es_pairs": 50.0,
                "es_policy": "td3-actor",
                "gradient_steps_ratio": float("nan"),
            },
            # QD-TD3's runs log es.pairs too (every config has the key); it is not theirs.
            {
                "variant": "qd-td3",
                "setting": "",
                "preset": "qdray",
                "max_env_steps": 2e5,
                "es_pairs": 5000.0,
                "gradient_steps_ratio": 1.0,
            },
        ]
    )
    labelled = qa.with_budget_labels(runs)
    assert labelled["setting"].tolist() == [
        "50 pairs, preset paper, 1e8 steps",
        "500 pairs, preset paper, 1e8 steps",
        "50 pairs, QD-TD3's actor, preset paper, 1e8 steps",
        "preset qdray, 2e5 steps",
    ]
    assert len(qa.groups(labelled)) == 4


def _summary_file(path: Path, variant, seed, goal, steps, settings=None, **more) -> Path:
    summary = {
        "env_steps": steps,
        "goal_reached_at": goal,
        "best_score": -0.05 if goal is not None else -0.6,
        "archive_coverage": 0.5,
        "mlflow_run_id": f"{variant}{seed}",
        "variant": variant,
        "preset": "paper",
        "seed": seed,
        "env": qa.POINT_MAZE,
        **more,
    }
    if settings is not None:
        summary["settings"] = settings
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(summary))
    return path


def test_summaries_give_the_table_a_store_would(tmp_path):
    es = {"max_env_steps": 10_000, "es_pairs": 50}
    qd = {"max_env_steps": 1_000, "gradient_steps_ratio": 1.0}
    folder = tmp_path / "sweep"
    for seed, goal in ((0, 100), (1, 200), (100, 250)):
        _summary_file(folder / f"qd-td3-seed{seed}.json", "qd-td3", seed, goal, 1_000, qd)
    _summary_file(folder / "ns-es-seed0.json", "ns-es", 0, 3_000, 10_000, es)
    # The same variant run until it reached the goal: a row of its own, saying so.
    stopped = {**es, "max_env_steps": 30_000, "stop_at_goal": True}
    _summary_file(folder / "ns-es-seed2.json", "ns-es", 2, 4_000, 4_000, stopped)
    _summary_file(folder / "ns-es-seed1.json", "ns-es", 1, None, 10_000, es)
    # Another population of the same variant and seed, in a file given by name: a row of its own.
    other = _summary_file(
        tmp_path / "p500" / "ns-es-seed0.json", "ns-es", 0, 5_000, 10_000, {**es, "es_pairs": 500}
    )
    # Not a run's summary (the folder's other JSON): skipped.
    (folder / "notes.json").write_text(json.dumps({"what": "not a summary"}))
    archive = tmp_path / "out" / "archive.csv"
    archive.parent.mkdir()
    pd.DataFrame({"outcome_0": [0.1], "outcome_1": [0.2], "iteration": [0]}).to_csv(archive)
    _summary_file(
        folder / "ns-es-seed100.json",
        "ns-es",
        100,
        None,
        10_000,
        es,
        coverage_map=str(archive.parent / "coverage.png"),
    )

    # A run of the ME-ES code's network (its summary says so), its steps counted apart.
    _summary_file(
        tmp_path / "me-es" / "ns-es-seed0.json",
        "ns-es",
        0,
        2_000,
        10_000,
        {**es, "es_policy": "me-es"},
        perturbation_env_steps=8_000,
        evaluation_env_steps=2_000,
        goal_reached_at_in_perturbation_steps=1_600,
    )

    runs = qa.load_runs(summaries=[folder, other, tmp_path / "me-es"])
    assert len(runs) == 9
    assert runs.attrs["tracking_uri"] is None
    assert set(runs["env"]) == {qa.POINT_MAZE}
    labels = set(qa.with_budget_labels(runs)["setting"])
    # The summaries without es_policy are of QD-TD3's actor, as every ES run before it was.
    assert labels == {
        "preset paper, 1e3 steps",
        "50 pairs, preset paper, 1e4 steps",
        "50 pairs, QD-TD3's actor, preset paper, 1e4 steps",
        "500 pairs, QD-TD3's actor, preset paper, 1e4 steps",
        "50 pairs, QD-TD3's actor, preset paper, 3e4 steps, stopped at the goal",
    }
    shown = qa.table2_point_maze(runs).display.set_index(["Algorithm", "Measure"])
    tuning = "tuning seeds 0, 1, 2"
    p50 = "NS-ES (50 pairs, QD-TD3's actor, preset paper, 1e4 steps)"
    assert shown.loc[(p50, "steps to the goal"), tuning] == "1/2: 3e3, never"
    assert shown.loc[(p50, "ratio to QD-TD3, perturbation steps"), tuning] == qa.DASH
    p500 = "NS-ES (500 pairs, QD-TD3's actor, preset paper, 1e4 steps)"
    assert shown.loc[(p500, "steps to the goal"), tuning] == "1/1: 5e3"
    # The ME-ES network's run: 2,000 over QD-TD3's 100 in all, 1,600 of its perturbations'.
    mees = "NS-ES (50 pairs, preset paper, 1e4 steps)"
    assert shown.loc[(mees, "steps to the goal"), tuning] == "1/1: 2e3"
    assert shown.loc[(mees, "sampled steps, perturbations"), tuning] == "8e3"
    assert shown.loc[(mees, "steps to the goal, perturbations"), tuning] == "1/1: 1.6e3"

    # The archive is the file beside the summary's coverage map; none where that is absent.
    seed100 = runs[(runs["variant"] == "ns-es") & (runs["seed"] == 100)].iloc[0]
    assert qa.archive_table(seed100)["outcome_1"].tolist() == [0.2]
    assert qa.archive_table(runs[runs["seed"] == 1].iloc[0]) is None
    # No store, so no metric history: no curve rather than a failed read.
    assert qa.learning_curves(runs, "score/best_so_far").empty


def test_summaries_with_curves_files_give_curves_without_a_store(tmp_path):
    qd = {"max_env_steps": 3_000, "gradient_steps_ratio": 1.0}
    for seed, values in ((0, [-0.9, -0.5, -0.2]), (1, [-0.8, -0.8, -0.1])):
        path = _summary_file(tmp_path / f"qd-td3-seed{seed}.json", "qd-td3", seed, None, 3_000, qd)
        # a resumed run's curves file may hold an iteration twice: the later row counts
        rows = {
            "env_steps": [1_000, 2_000, 2_000, 3_000],
            "score/best": [values[0], 7.0, *values[1:]],
        }
        pd.DataFrame(rows).to_csv(path.with_name(f"{path.stem}.curves.csv"), index=False)
    _summary_file(tmp_path / "q-td3-seed0.json", "q-td3", 0, None, 3_000, qd)  # no curves file
    runs = qa.load_summaries(tmp_path)
    assert runs["tracking_uri"].isna().all()
    qd0 = runs[(runs["variant"] == "qd-td3") & (runs["seed"] == 0)].iloc[0]
    history = qa.metric_history(qd0, "score/best")
    assert history["step"].tolist() == [1_000, 2_000, 3_000]
    assert history["value"].tolist() == [-0.9, -0.5, -0.2]
    assert qa.metric_history(qd0, "archive/coverage").empty  # a metric the file lacks
    curves = qa.learning_curves(runs, "score/best")
    assert set(curves["variant"]) == {"qd-td3"}  # the run without a file has no curve
    assert curves["mean"].tolist() == pytest.approx([-0.85, -0.65, -0.15])


def test_summaries_before_their_settings_and_bad_paths(tmp_path):
    _summary_file(tmp_path / "a.json", "ns-es", 0, None, 10_000)  # no "settings": older summary
    runs = qa.load_summaries(tmp_path)
    assert np.isnan(runs.loc[0, "es_pairs"]) and np.isnan(runs.loc[0, "max_env_steps"])
    assert np.isnan(runs.loc[0, "summary/goal_reached_at"])
    assert qa.with_budget_labels(runs)["setting"].tolist() == ["QD-TD3's actor, preset paper"]
    with pytest.raises(qa.AnalysisError, match="no such file or folder"):
        qa.load_summaries(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(qa.AnalysisError, match="no run summaries in"):
        qa.load_summaries(tmp_path / "empty")
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(qa.AnalysisError, match="is not a summary"):
        qa.load_summaries(tmp_path)
    with pytest.raises(ValueError, match="give summaries"):
        qa.load_runs(experiment="x", summaries=[tmp_path])


def _fake_ant_run(name: Path, seed: int, best: float, bound: float, slope: float) -> None:
    """A probe's or a row's committed files (summary, curves, probe) at ``name``."""
    summary = {
        "best_score": best,
        "steps_to_score_-30": 180_000 if seed == 0 else None,
        "archive_coverage": 0.2,
        "env_steps": 1_020_000,
        "gradient_steps": 100_800,
        "wall_s": 1_200.0,
    }
    name.with_suffix(".json").write_text(json.dumps(summary))
    steps = np.arange(1, 16) * 12_000
    pd.DataFrame(
        {
            "env_steps": steps,
            # The last 10 iterations' median, not the first five's 0.9.
            "policy/at_bound": [0.9] * 5 + [bound] * 10,
            "policy/moved_mean": [1.0] * 5 + [30.0] * 10,
            "policy/moved_max": [35.0] * 15,
        }
    ).to_csv(name.with_suffix(".curves.csv"), index=False)
    noiseless = [{"saturated": bound / 2, "moved": 33.0}] * 4
    probe = {"slope_agreement": [slope] * 4, "noiseless": noiseless}
    name.with_suffix(".probe.json").write_text(json.dumps(probe))


def test_the_ant_probe_table_reads_each_runs_committed_files(tmp_path):
    script = _script("ant_probes")
    for seed, (best, bound, slope) in {0: (-25.0, 0.2, 0.1), 2: (-27.0, 0.4, 0.3)}.items():
        _fake_ant_run(tmp_path / f"shape-q-td3-seed{seed}", seed, best, bound, slope)
    (tmp_path / "noise.md").write_text("not a run")
    lines = script.table(tmp_path).splitlines()
    assert len(lines) == 3  # the header, its rule, one probe
    cells = [c.strip() for c in lines[2].strip("|").split("|")]
    assert cells[:3] == ["shape", "q-td3", "0, 2"]
    assert cells[3] == "30% (20%, 40%)"  # at the bound, the last 10 iterations
    assert cells[4] == "15% (10%, 20%)"  # played without noise
    assert cells[5] == "30.0 (30.0, 30.0)" and cells[8] == "0.20 (0.10, 0.30)"
    assert cells[9] == "-26.0 (-25.0, -27.0)" and cells[10] == "1/2: 0.18e6, never"


def test_a_presets_rows_take_the_probe_measures_under_its_folders_name_each_seed_set_apart(
    tmp_path,
):
    script = _script("ant_probes")
    rows = tmp_path / "qdray-ant-walk"
    rows.mkdir()
    _fake_ant_run(rows / "q-td3-seed0", 0, -25.0, 0.2, 0.1)
    _fake_ant_run(rows / "q-td3-seed100", 100, -27.0, 0.6, 0.3)
    _fake_ant_run(rows / "qd-td3-seed101", 101, -15.0, 0.4, 0.2)
    both = [line.split("|")[1:4] for line in script.table(rows).splitlines()[2:]]
    assert [[c.strip() for c in row] for row in both] == [
        ["qdray-ant-walk", "q-td3", "0, 100"],
        ["qdray-ant-walk", "qd-td3", "101"],
    ]
    confirmation = script.table(rows, seeds=script.CONFIRMATION).splitlines()[2:]
    cells = [[c.strip() for c in line.strip("|").split("|")] for line in confirmation]
    assert [c[:3] for c in cells] == [
        ["qdray-ant-walk", "q-td3", "100"],
        ["qdray-ant-walk", "qd-td3", "101"],
    ]
    assert cells[0][4] == "30% (30%)"  # the final generation without noise: 0.6 / 2
    tuning = script.table(rows, seeds=script.TUNING).splitlines()[2:]
    assert [line.split("|")[3].strip() for line in tuning] == ["0"]


def test_the_ant_probes_at_one_budget_read_each_runs_curves_up_to_it(tmp_path):
    script = _script("ant_probes")

    def curves(path: Path, iterations: int) -> None:
        steps = np.arange(1, iterations + 1) * 12_000
        pd.DataFrame(
            {
                "env_steps": steps,
                "policy/at_bound": np.where(steps <= 120_000, 0.8, 0.2),
                "policy/moved_mean": np.where(steps <= 120_000, 2.0, 30.0),
                "policy/moved_max": steps / 12_000,
                # Past -30 at 72,000, better still after the budget.
                "score/best_so_far": np.select([steps < 72_000, steps <= 150_000], [-50, -28], -20),
                "archive/coverage": steps / 1_200_000,
            }
        ).to_csv(path, index=False)

    probes, rows = tmp_path / "probes", tmp_path / "qdray-ant-walk"
    probes.mkdir(), rows.mkdir()
    curves(probes / "walk-novshape-qd-td3-seed0.curves.csv", 20)
    curves(probes / "walk-novshape-qd-td3-seed1.curves.csv", 8)  # ended at 96,000: left out
    curves(rows / "qd-td3-seed0.curves.csv", 20)
    lines = script.table_at([probes, rows], 120_000).splitlines()
    cells = [[c.strip() for c in line.strip("|").split("|")] for line in lines[4:]]
    # The measures of the first 10 iterations, not of the whole run (0.2, 30.0, -20, 0.2).
    want = ["80% (80%)", "2.0 (2.0)", "10.0 (10.0)", "-28.0 (-28.0)", "1/1: 0.07e6", "0.10 (0.10)"]
    assert cells == [
        ["walk-novshape", "qd-td3", "0", *want],
        ["qdray-ant-walk", "qd-td3", "0", *want],
    ]
    assert "120,000 env steps" in lines[0]


def test_the_ant_probes_rewrite_an_older_summary_from_its_folder(tmp_path, monkeypatch):
    import qdray.analysis.runs
    import qdray.policies

    script = _script("ant_probes")
    monkeypatch.setattr(script, "ROOT", tmp_path)  # the repository's root, the Makefile's cwd
    probes = tmp_path / "results" / "ant_maze" / "probes"
    probes.mkdir(parents=True)
    saved = probes / "shape-q-td3-seed0" / "checkpoints" / "abc" / "checkpoint.pt"
    base = {"env_steps": 1_000, "mlflow_run_id": "abc", "best_score": -25.0}
    older = {
        # As an older qdray wrote it: its checkpoint absolute, its coverage map from the root
        # (the Makefile's --out), the run's page; and as this script rewrote one before.
        "shape-q-td3-seed0": {
            **base,
            "mlflow_run_url": "http://127.0.0.1:5000/#/experiments/1/runs/abc",
            "coverage_map": "results/ant_maze/probes/shape-q-td3-seed0/coverage.png",
            "checkpoint": str(saved),
        },
        "shape-q-td3-seed1": {
            **base,
            "mlflow_run_url": None,
            "checkpoint": "results/ant_maze/probes/shape-q-td3-seed1/checkpoints/abc/checkpoint.pt",
        },
    }
    for name, summary in older.items():
        (probes / f"{name}.json").write_text(json.dumps(summary))
    now = {**base, "checkpoint": "shape-q-td3-seed2/checkpoints/abc/checkpoint.pt"}
    (probes / "shape-q-td3-seed2.json").write_text(json.dumps(now))

    monkeypatch.chdir(tmp_path.parent)  # not the root: the root is the script's
    assert script.normalise(probes / "shape-q-td3-seed0.json")
    assert json.loads((probes / "shape-q-td3-seed0.json").read_text()) == {
        **base,
        "coverage_map": "shape-q-td3-seed0/coverage.png",
        "checkpoint": "shape-q-td3-seed0/checkpoints/abc/checkpoint.pt",
    }
    assert script.normalise(probes / "shape-q-td3-seed1.json")
    rewritten = json.loads((probes / "shape-q-td3-seed1.json").read_text())
    assert rewritten["checkpoint"] == "shape-q-td3-seed1/checkpoints/abc/checkpoint.pt"
    assert "mlflow_run_url" not in rewritten
    # Written as qdray writes summaries now: left as it is.
    assert not script.normalise(probes / "shape-q-td3-seed0.json")
    assert not script.normalise(probes / "shape-q-td3-seed2.json")
    assert json.loads((probes / "shape-q-td3-seed2.json").read_text()) == now

    # The export reads the checkpoint the summary names, from its folder.
    read = []

    def report(path):
        read.append(Path(path))
        return {"slope_agreement": [0.1], "episodes": [], "env_steps": 1_000, "gradient_steps": 9}

    history = Curves()
    for i, (steps, best) in enumerate([(500, -30.0), (1_000, -25.0)]):
        history.add(i, steps, {"score/best": best})
    monkeypatch.setattr(qdray.policies, "report", report)
    monkeypatch.setattr(qdray.analysis.runs, "run_curves", lambda uri, run_id: history)
    assert script.export(probes / "shape-q-td3-seed0.json", tracking_uri="sqlite:///x.db")
    assert read == [saved]
    assert json.loads((probes / "shape-q-td3-seed0.probe.json").read_text())["slope_agreement"]


def test_the_ant_probes_keep_the_history_a_run_wrote_beside_its_summary(tmp_path, monkeypatch):
    import qdray.analysis.runs
    import qdray.policies

    script = _script("ant_probes")
    run = tmp_path / "shape-q-td3-seed0"
    summary = {"env_steps": 24_000, "mlflow_run_id": "abc", "checkpoint": "c/checkpoint.pt"}
    run.with_suffix(".json").write_text(json.dumps(summary))
    # qdray's own file: an iteration column and every metric, up to the summary's env steps.
    mine = pd.DataFrame(
        {"iteration": [0, 1], "env_steps": [12_000, 24_000], "score/best": [-50.0, -40.0]}
    )
    mine.to_csv(run.with_suffix(".curves.csv"), index=False)
    report = {"slope_agreement": [0.2], "episodes": [], "env_steps": 24_000, "gradient_steps": 9}
    monkeypatch.setattr(qdray.policies, "report", lambda path: report)

    def no_store(uri, run_id):
        raise AssertionError("the MLflow store was read")

    monkeypatch.setattr(qdray.analysis.runs, "run_curves", no_store)
    assert script.export(run.with_suffix(".json"))
    assert pd.read_csv(run.with_suffix(".curves.csv")).equals(mine)
    assert json.loads(run.with_suffix(".probe.json").read_text())["slope_agreement"] == [0.2]
    # One that stops short of the summary (the run went on) is the store's to replace.
    mine.iloc[:1].to_csv(run.with_suffix(".curves.csv"), index=False)
    run.with_suffix(".probe.json").unlink()
    with pytest.raises(AssertionError, match="store was read"):
        script.export(run.with_suffix(".json"))


def test_export_curves_writes_a_runs_history_from_its_mlflow_run(tmp_path):
    from mlflow.tracking import MlflowClient

    script = _script("export_curves")
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    client = MlflowClient(tracking_uri=uri)
    run_id = client.create_run(client.create_experiment("x")).info.run_id
    for i, (steps, best) in enumerate([(1_000, -50.0), (2_000, -40.5)]):
        client.log_metric(run_id, "iteration", i, step=steps)
        client.log_metric(run_id, "env_steps", steps, step=steps)
        client.log_metric(run_id, "score/best", best, step=steps)
        if i:  # a metric the first iteration does not log
            client.log_metric(run_id, "critic_loss/quality", 0.25, step=steps)
    client.log_metric(run_id, "summary/best_score", -40.5, step=2_000)  # once, at the end
    summary = tmp_path / "qd-td3-seed0.json"
    summary.write_text(json.dumps({"env_steps": 2_000, "mlflow_run_id": run_id}))

    written = script.export(summary, uri)
    curves = pd.read_csv(written)
    assert list(curves.columns) == ["iteration", "env_steps", "critic_loss/quality", "score/best"]
    assert curves["env_steps"].tolist() == [1_000, 2_000]
    assert curves["score/best"].tolist() == [-50.0, -40.5]
    assert np.isnan(curves["critic_loss/quality"].iloc[0])
    assert script.export(summary, uri) is None  # there already: left alone
    # A summary of another run (its env steps) is refused, the file left as it was.
    summary.write_text(json.dumps({"env_steps": 3_000, "mlflow_run_id": run_id}))
    with pytest.raises(SystemExit, match="not the run summarised"):
        script.export(summary, uri, force=True)


def test_the_ant_probes_split_a_qd_td3_generation_by_role_in_the_loops_order(tmp_path):
    script = _script("ant_probes")
    _fake_ant_run(tmp_path / "walk-q-td3-seed0", 0, -25.0, 0.2, 0.1)  # one role: no row
    _fake_ant_run(tmp_path / "walk-qd-td3-seed1", 1, -25.0, 0.2, 0.1)
    members = [  # the first half quality (walking), the second diversity (pinned)
        {"saturated": 0.2, "moved": 34.0},
        {"saturated": 0.4, "moved": 30.0},
        {"saturated": 0.7, "moved": 1.0},
        {"saturated": 0.9, "moved": 2.0},
    ]
    probe = tmp_path / "walk-qd-td3-seed1.probe.json"
    probe.write_text(json.dumps({"slope_agreement": [0.1], "noiseless": members}))
    lines = script.roles_table(tmp_path).splitlines()
    cells = [[c.strip() for c in line.strip("|").split("|")] for line in lines[4:]]
    assert cells == [["walk", "qd-td3", "1", "30%", "32.0", "80%", "1.5"]]
    assert script.roles("qd-td3", 4) == ["quality", "quality", "diversity", "diversity"]
    assert script.roles("q-td3", 2) == ["quality", "quality"]


def test_the_ant_probes_write_no_table_without_a_run_and_remove_a_stale_one(tmp_path, monkeypatch):
    script = _script("ant_probes")
    _fake_ant_run(tmp_path / "shape-q-td3-seed0", 0, -25.0, 0.2, 0.1)
    (tmp_path / "probes-confirmation.md").write_text("a table of an earlier run\n")
    monkeypatch.setattr(script, "figure", lambda directory: directory / "probes.png")
    monkeypatch.setattr("sys.argv", ["ant_probes.py", "--dir", str(tmp_path), "--table-only"])
    script.main()
    written = sorted(p.name for p in tmp_path.glob("probes*.md"))
    # No confirmation seed and no QD-TD3 among the runs: those two tables are not there.
    assert written == ["probes-seed0.md", "probes-tuning.md", "probes.md"]
    assert "| shape | q-td3 | 0 |" in (tmp_path / "probes-tuning.md").read_text()


def test_the_ant_budget_reads_every_row_at_the_first_iteration_past_each_budget(tmp_path):
    script = _script("ant_budget")
    es, qd, old = tmp_path / "qdray-ant-es", tmp_path / "qdray-ant-walk", tmp_path / "qdray-ant"
    for folder in (es, qd, old):
        folder.mkdir()

    def run(path: Path, steps, perturbations=None, best=None, cover=None, **summary) -> None:
        steps = np.asarray(steps)
        curves = {"env_steps": steps, "archive/coverage": cover, "score/best": best}
        if perturbations is not None:
            curves["es/perturbation_env_steps"] = perturbations
            # An ES run's first row has its best so far only.
            curves["score/best_so_far"] = [best[0], *[np.nan] * (len(steps) - 1)]
            curves["score/best"] = [np.nan, *best[1:]]
        pd.DataFrame(curves).to_csv(path.with_suffix(".curves.csv"), index=False)
        path.with_suffix(".json").write_text(json.dumps({"env_steps": int(steps[-1]), **summary}))

    # An ES run: 1.2e6 total (evaluations included) when its perturbations reach 1e6.
    run(
        es / "ns-es-seed0",
        [2e5, 7e5, 1.2e6, 4.1e6],
        [0, 6e5, 1e6, 3.6e6],
        best=[-60.0, -50.0, -55.0, -40.0],
        cover=[0.01, 0.02, 0.03, 0.05],
    )
    run(es / "ns-es-seed100", [2e5, 1.1e6], [0, 9e5], best=[-58.0, -57.0], cover=[0.01, 0.04])
    # QD-TD3: the row past 1e6 is the one that had played it, not the last below it.
    run(
        qd / "qd-td3-seed1",
        [9.96e5, 1.008e6, 4.008e6],
        best=[-30.0, -27.0, -40.0],
        cover=[0.1, 0.2, 0.3],
    )
    # A run from before curves were written: its end, at the budget it ended on, only.
    (old / "q-td3-seed2.json").write_text(
        json.dumps({"env_steps": 4_008_000, "best_score": -41.0, "archive_coverage": 0.09})
    )
    runs = script.load_runs([es, qd, old])
    assert sorted((r.folder, r.variant, r.seed) for r in runs) == [
        ("qdray-ant", "q-td3", 2),
        ("qdray-ant-es", "ns-es", 0),
        ("qdray-ant-es", "ns-es", 100),
        ("qdray-ant-walk", "qd-td3", 1),
    ]
    text = script.report(runs, budgets=(1_000_000, 4_000_000, 20_000_000))
    sections = text.split("## ")
    total_1e6 = next(s for s in sections if s.startswith("At 1,000,000 env steps: every"))
    assert "| NS-ES, `qdray-ant-es` | 0, 100 | -50.0 | -57.0 | 0.03 | 0.04 |" in total_1e6
    assert "| QD-TD3, `qdray-ant-walk` | 1 | -27.0 | not run | 0.20 | not run |" in total_1e6
    assert "Q-TD3" not in total_1e6
    total_4e6 = next(s for s in sections if s.startswith("At 4,000,000 env steps: every"))
    assert "| Q-TD3, `qdray-ant` | 2 | -41.0 | not run | 0.09 | not run |" in total_4e6
    assert "| NS-ES, `qdray-ant-es` | 0 | -40.0 | not run | 0.05 | not run |" in total_4e6
    # The perturbations' count: the ES rows alone, seed 100's run never had 1e6 of them.
    pert = next(s for s in sections if s.startswith("At 1,000,000 env steps: the ES rows"))
    assert "| NS-ES, `qdray-ant-es` | 0 | -50.0 | not run | 0.03 | not run |" in pert
    assert "QD-TD3, `qdray" not in pert
    # No run reached 2e7: no table for it; the paper's rows close the report.
    assert "20,000,000" not in text
    assert "| NSR-ES (the paper's) | 1e10 | -27 ± 0 | never |" in text
