"""The command line: a run logs to MLflow and writes its summary; bad input writes nothing."""

import json
import os
from pathlib import Path

import pytest
from conftest import SMOKE, mlflow_client, no_offscreen_gl

from qdray.cli import closing_lines, main, preset_line
from qdray.config import ES_VARIANTS, PRESETS, load_config
from qdray.summary import read_summary


@pytest.mark.slow  # an embedded Ray
def test_run_logs_to_mlflow_and_writes_the_summary(workdir, capsys):
    rc = main(
        [
            "run",
            str(SMOKE),
            "--seed",
            "1",
            "--max-env-steps",
            "4000",
            "--summary",
            "out/s.json",
            "--set",
            "tracking.coverage_every=1",
        ]
    )
    assert rc == 0
    summary = json.loads((workdir / "out" / "s.json").read_text())
    assert {"env_steps", "best_return", "goal_reached_at", "wall_s", "mlflow_run_id"} <= set(
        summary
    )
    assert summary["env_steps"] >= 4000
    out = capsys.readouterr()
    assert "done:" in out.out and summary["mlflow_run_id"] in out.out
    assert "it " in out.err  # progress lines

    client = mlflow_client(workdir)
    run = client.get_run(summary["mlflow_run_id"])
    assert run.info.status == "FINISHED"
    assert run.data.params["qdrl.variant"] == "qd-td3"
    assert run.data.params["seed"] == "1"
    assert run.data.tags["variant"] == "qd-td3"
    history = client.get_metric_history(run.info.run_id, "archive/size")
    assert len(history) >= 2
    assert [m.step for m in history] == sorted(m.step for m in history)
    assert history[-1].step == summary["env_steps"]  # env steps are the step axis
    metrics = set(run.data.metrics)
    for key in (
        "return/best",
        "return/mean",
        "archive/size",
        "archive/coverage",
        "pareto/front_size",
        "critic_loss/quality",
        "critic_loss/diversity",
        "actor_loss/quality",
        "env_steps",
        "gradient_steps",
        "score/best",
        "time/update_s",
        "time/rollout_s",
        "time/archive_s",
        "summary/best_return",
    ):
        assert key in metrics, key
    artifacts = {a.path for a in client.list_artifacts(run.info.run_id)}
    assert {"config.toml", "summary.json", "archive.csv", "coverage.png"} <= artifacts
    assert {a.path for a in client.list_artifacts(run.info.run_id, "checkpoint")} == {
        "checkpoint/checkpoint.pt"
    }
    maps = {a.path for a in client.list_artifacts(run.info.run_id, "coverage")}
    assert maps == {f"coverage/iteration_{i:06d}.png" for i in range(1, summary["iterations"] + 1)}


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--set", "td3.lrr=1"], "unknown key 'td3.lrr'"),
        (["--set", "qdrl.n_actors=3"], "N must be even"),
        (["--set", "qdrl.gradient_steps_ratio=-0.5"], "must be >= 0"),
        (["--set", "td3.batch_size=1.5"], "expected an integer"),
    ],
)
def test_bad_input_is_one_line_and_writes_nothing(workdir, capsys, extra, message):
    rc = main(["run", str(SMOKE), "--summary", "s.json", *extra])
    assert rc == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1
    assert list(workdir.iterdir()) == []  # no mlflow.db, no mlruns/, no summary


def test_unreachable_tracking_store_fails_before_the_run(workdir, monkeypatch, capsys):
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "http://127.0.0.1:9")  # discard port: nothing listens
    for name in ("MLFLOW_HTTP_REQUEST_MAX_RETRIES", "MLFLOW_HTTP_REQUEST_TIMEOUT"):
        monkeypatch.delenv(name, raising=False)
    rc = main(["run", str(SMOKE), "--summary", "s.json"])
    assert rc == 2
    assert "cannot be reached" in capsys.readouterr().err
    assert not (workdir / "s.json").exists()
    # The fail-fast settings of the first contact do not stay in the process's environment.
    assert "MLFLOW_HTTP_REQUEST_MAX_RETRIES" not in os.environ
    assert "MLFLOW_HTTP_REQUEST_TIMEOUT" not in os.environ


@pytest.mark.slow  # three runs in subprocesses
def test_runs_started_together_on_a_fresh_store_all_succeed(tmp_path):
    # MLflow creates and migrates a new sqlite store on first use; runs side by side must not
    # trip over each other doing it.
    import os
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k != "MLFLOW_TRACKING_URI"}
    qdray = Path(sys.executable).parent / "qdray"
    procs = [
        subprocess.Popen(
            [qdray, "run", SMOKE, "--local", "--quiet", "--seed", str(seed)]
            + ["--max-env-steps", "800", "--set", "tracking.coverage_every=0"],
            cwd=tmp_path,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        for seed in range(3)
    ]
    outputs = [p.communicate(timeout=300)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0, 0], outputs

    client = mlflow_client(tmp_path)
    exp = client.get_experiment_by_name("qdray-smoke")
    assert len(client.search_runs([exp.experiment_id])) == 3


def test_an_ant_maze_run_logs_a_picture_of_its_best_episode(workdir_with_store, capsys):
    workdir = workdir_with_store
    ant = SMOKE.parents[1] / "ant_maze" / "quick.toml"
    rc = main(
        ["run", str(ant), "--local", "--quiet", "--max-env-steps", "200", "--summary", "s.json"]
        + ["--set", "qdrl.n_actors=2", "--set", "env.max_episode_steps=50"]
    )
    assert rc == 0
    summary = json.loads((workdir / "s.json").read_text())

    client = mlflow_client(workdir)
    artifacts = {a.path for a in client.list_artifacts(summary["mlflow_run_id"])}
    # Where offscreen OpenGL is missing the run says so in one line and logs no picture.
    no_gl = "qdray: no episode picture: " in capsys.readouterr().err
    assert ("episode.gif" in artifacts) != no_gl
    assert summary["steps_to_threshold"] is None and -62 < summary["best_score"] < -58
    assert summary["steps_to_score_-30"] is None and summary["steps_to_score_-20"] is None
    # Its archive holds outcomes near the start: a cell or two of the 10 x 10 grid.
    assert summary["archive_coverage"] in (0.01, 0.02)
    run = client.get_run(summary["mlflow_run_id"])
    assert run.data.metrics["summary/archive_coverage"] == summary["archive_coverage"]
    if no_gl:
        no_offscreen_gl("the run logged no episode.gif")


def test_presets_lists_each_preset_with_its_reasons(capsys):
    assert main(["presets"]) == 0
    out = capsys.readouterr().out
    blocks = {b.split(":", 1)[0]: b for b in out.split("\n") if b and not b.startswith(" ")}
    es_head = next(b for b in blocks if b.startswith("the ES family"))
    names = {"paper", "qdray", "qdray-fast", "qdray-ant", "qdray-ant-walk", "paper-walk"}
    names |= {"qdray-ant-walk-novelty", "qdray-ant-es"}
    assert set(blocks) == names | {es_head}
    fast = out[out.index("qdray-fast:") : out.index("qdray-ant:")].splitlines()
    # A preset that holds another whole names it and lists only its own keys.
    assert fast[0] == "qdray-fast: the qdray preset and"
    assert [line.split()[0] for line in fast[1:]] == ["qdrl.gradient_steps_ratio"]
    qdray = out[out.index("qdray:") : out.index("qdray-fast:")].splitlines()
    assert len(qdray) == 1 + 6 and "rollout.action_noise = 0.7" in qdray[1]
    ant = out[out.index("qdray-ant:") : out.index("qdray-ant-walk:")].splitlines()
    assert ant[0].startswith("qdray-ant: experiments/ant_maze/qdray-ant-*.toml, the paper's")
    assert [line.split()[0] for line in ant[1:]] == list(PRESETS["qdray-ant"])
    walk = out[out.index("qdray-ant-walk:") : out.index("qdray-ant-walk-novelty:")].splitlines()
    assert walk[0] == "qdray-ant-walk: the qdray-ant preset and"
    own = [k for k in PRESETS["qdray-ant-walk"] if k not in PRESETS["qdray-ant"]]
    assert [line.split()[0] for line in walk[1:]] == own
    novelty = out[out.index("qdray-ant-walk-novelty:") : out.index("paper-walk:")].splitlines()
    assert novelty[0] == "qdray-ant-walk-novelty: the qdray-ant-walk preset and"
    assert [line.split()[0] for line in novelty[1:]] == ["td3.novelty_shaping"]
    # paper-walk is over the paper's defaults, not a preset of qdray's: it lists its keys whole.
    paper_walk = out[out.index("paper-walk:") : out.index("qdray-ant-es:")].splitlines()
    assert paper_walk[0].startswith("paper-walk: the paper's defaults")
    assert [line.split()[0] for line in paper_walk[1:]] == list(PRESETS["paper-walk"])
    assert set(PRESETS["paper-walk"]) == {*own, "td3.novelty_shaping"}
    # qdray-ant-es is over the ME-ES code's ANT-MAZE files, which it names, and lists its keys.
    es_ant = out[out.index("qdray-ant-es:") : out.index("the ES family")].splitlines()
    assert es_ant[0].startswith("qdray-ant-es: experiments/ant_maze/qdray-ant-<ES variant>.toml")
    assert [line.split()[0] for line in es_ant[1:]] == list(PRESETS["qdray-ant-es"])
    # The ES family: one line per variant, naming its config on each maze and the one-machine
    # ANT-MAZE one (files that exist).
    es = out[out.index("the ES family") :].splitlines()[1:]
    assert [line.split()[0] for line in es] == list(ES_VARIANTS)
    for line in es:
        paths = line.split(None, 1)[1].split(", ")
        assert len(paths) == 3 and paths[2].endswith(f"qdray-ant-{line.split()[0]}.toml")
        for path in paths:
            assert (SMOKE.parents[2] / path).is_file(), path


QD_TD3 = SMOKE.parent / "qd-td3.toml"


def test_the_first_line_names_the_preset_and_the_other_one():
    fast = preset_line(load_config(QD_TD3, preset="qdray-fast"))
    assert fast.startswith("qdray: preset qdray-fast (qdray's choices with half the gradient")
    assert "--preset paper (make run PRESET=paper) for the paper's algorithm" in fast
    assert "sets its own" not in fast
    ant = preset_line(load_config(SMOKE.parents[1] / "ant_maze" / "qdray-ant-q-td3.toml"))
    assert ant.startswith("qdray: preset qdray-ant (the paper's ANT-MAZE algorithm sized for")
    assert "experiments/ant_maze/qd-td3.toml and q-td3.toml run the paper's sizes" in ant
    paper = preset_line(load_config(QD_TD3))
    assert paper.startswith("qdray: preset paper (the paper's algorithm")
    assert "--preset qdray-fast" in paper
    # A key of the preset that the file or --set changes is named.
    mine = preset_line(load_config(QD_TD3, ["rollout.action_noise=0.3"], preset="qdray"))
    assert "sets its own rollout.action_noise" in mine


def _summary(**values):
    base = {
        "env_steps": 200_000,
        "best_return": -45.85,
        "goal_reached_at": None,
        "exploration_goal_reached_at": 1_550,
        "best_score": -0.3,
        "steps_to_threshold": None,
        "coverage_map": "/runs/coverage.png",
        "mlflow_run_url": "http://127.0.0.1:5000/#/experiments/1/runs/abc",
        "mlflow_run_id": "abc",
    }
    return {**base, **values}


def test_the_last_lines_say_whether_a_policy_reached_the_goal(workdir):
    cfg = load_config(QD_TD3, preset="qdray")
    lines = closing_lines(_summary(), cfg)
    # Only an exploration episode reached the goal: no policy did, and it says which did.
    assert lines[0] == (
        "qdray: no policy reached the goal in 200,000 env steps; an exploration episode, its "
        "noise included, did at 1,550"
    )
    assert lines[1] == (
        "qdray: best return -45.85; the paper's QD-TD3 on POINT-MAZE: -29 ± 1 (Table 1)"
    )
    assert lines[2] == "qdray: coverage map: /runs/coverage.png"
    assert lines[3].startswith("qdray: MLflow run: http://127.0.0.1:5000/#/experiments/1/runs/abc")
    assert "make mlflow-ui" in lines[3]  # the store of this folder, which make mlflow-ui serves
    reached = closing_lines(_summary(goal_reached_at=43_197, best_return=-26.1), cfg)
    assert reached[0] == (
        "qdray: a policy reached the goal at 43,197 env steps (an archive episode ended in it)"
    )
    d = load_config(SMOKE.parent / "d-td3-pareto.toml")
    assert "the paper's D-TD3 + PARETO on POINT-MAZE: -35 ± 3" in closing_lines(_summary(), d)[1]
    # ANT-MAZE's episodes never end at the goal: Table 2's threshold and score instead.
    ant = closing_lines(
        _summary(best_score=-12.5), load_config(SMOKE.parents[1] / "ant_maze/qd-td3.toml")
    )
    assert ant[:2] == [
        "qdray: the best score first reached -30 never, -20 never, -10 never",
        "qdray: best score -12.50; the paper's QD-TD3 on ANT-MAZE: -10 ± 10.1 (Table 2)",
    ]
    marks = {"steps_to_score_-30": 1_200_000, "steps_to_score_-20": 3_000_000}
    ant = closing_lines(
        _summary(best_score=-12.5, **marks, **{"steps_to_score_-10": None}),
        load_config(SMOKE.parents[1] / "ant_maze/q-td3.toml"),
    )
    assert ant[0] == (
        "qdray: the best score first reached -30 at 1,200,000 env steps, -20 at 3,000,000 env "
        "steps, -10 never"
    )
    # A summary from before the marks: the threshold's own step.
    older = closing_lines(
        _summary(best_score=-9.0, steps_to_threshold=5_000_000),
        load_config(SMOKE.parents[1] / "ant_maze/q-td3.toml"),
    )
    assert older[0] == (
        "qdray: the best score first reached -30 never, -20 never, -10 at 5,000,000 env steps"
    )


def test_a_run_starts_with_its_preset_and_ends_with_where_its_results_are(
    workdir_with_store, capsys
):
    workdir = workdir_with_store
    args = ["run", str(SMOKE), "--local", "--max-env-steps", "800", "--summary", "s.json"]
    assert main([*args, "--preset", "qdray-fast"]) == 0
    summary = json.loads((workdir / "s.json").read_text())
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("qdray: preset qdray-fast (")
    assert summary["preset"] == "qdray-fast"
    assert {"goal_reached_at", "exploration_goal_reached_at"} <= set(summary)
    # What the analysis labels it with when it reads the summary alone (load_summaries).
    assert summary["env"] == "qdray/PointMaze-v0"
    assert summary["settings"]["max_env_steps"] == 800
    assert "es_pairs" not in summary["settings"]
    run_id = summary["mlflow_run_id"]
    client = mlflow_client(workdir)
    exp_id = client.get_run(run_id).info.experiment_id
    url = f"http://127.0.0.1:5000/#/experiments/{exp_id}/runs/{run_id}"
    # The console names the run's page; the summary file, which travels without the store, not.
    assert f"qdray: MLflow run: {url} (`make mlflow-ui` serves it)" in out
    assert "mlflow_run_url" not in summary
    # The coverage map is the run's artifact, a file in the folder's store: the file names it
    # from its own folder, the console and read_summary as this machine's path.
    assert summary["coverage_map"].startswith("mlruns/")
    where = read_summary(workdir / "s.json")["coverage_map"]
    assert Path(where).is_absolute() and Path(where).is_file()
    assert f"qdray: coverage map: {where}" in out
    assert any(line.startswith("qdray: best return ") for line in out)
    # --quiet: the summary line only.
    assert main([*args, "--quiet"]) == 0
    assert [line.split(":")[0] for line in capsys.readouterr().out.splitlines()] == ["done"]


def test_a_tracking_servers_run_page_is_on_that_server():
    from qdray.tracking import Tracker

    tracker = Tracker(load_config(SMOKE), uri="http://mlflow.example:5000/")
    tracker.run_id, tracker.experiment_id = "abc", "7"
    assert tracker.run_url() == "http://mlflow.example:5000/#/experiments/7/runs/abc"
    local = Tracker(load_config(SMOKE), uri="sqlite:////tmp/x/mlflow.db")
    local.run_id, local.experiment_id = "abc", "7"
    assert local.run_url() == "http://127.0.0.1:5000/#/experiments/7/runs/abc"
