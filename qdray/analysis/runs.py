"""Reading qdray's runs from an MLflow store: which runs (an experiment, several, a sweep), one
row a run with its tags, settings and last metrics, metric histories, a run's archive table."""

from __future__ import annotations

import functools
import os
import tempfile
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from qdray.config import ES_VARIANTS
from qdray.config import VARIANTS as _VARIANT_KINDS
from qdray.envs import ANT_MAZE_ID as ANT_MAZE
from qdray.envs import ENVS
from qdray.envs import POINT_MAZE_ID as POINT_MAZE
from qdray.paper import LABELS
from qdray.summary import Curves, curves_path, read_curves
from qdray.tracking import (
    COMMIT_TAG,
    ENV_TAG,
    MEMBER_TAG,
    ROLE_TAG,
    SEED_TAG,
    SWEEP_TAG,
    VARIANT_TAG,
    VERSION_TAG,
)

#: The variants in the paper's order (Table 1's rows).
VARIANTS = tuple(_VARIANT_KINDS)
ENV_LABELS = {POINT_MAZE: "POINT-MAZE", ANT_MAZE: "ANT-MAZE"}
DEFAULT_EXPERIMENTS = {POINT_MAZE: "qdray-point-maze", ANT_MAZE: "qdray-ant-maze"}

#: The recorded number that Table 1 reports as the final episode return (see ``table1``).
TABLE1_METRIC = "archive/best_return"
#: The score of ANT-MAZE's Table 2 and Figure 3b: minus the smallest final distance to the goal
#: over the generation.
SCORE_METRIC = "score/best"
#: Table 2's "steps to -10" (the environment registry's score threshold).
THRESHOLD = ENVS[ANT_MAZE].score_threshold
#: Standard deviations over seeds are population ones (numpy's default).
STD_DDOF = 0
#: The label of an ES run whose policy was QD-TD3's actor (``es.policy = "td3-actor"``, and every
#: ES run from before the knob), beside those of the ME-ES code's network, the default.
ES_TD3_ACTOR = "QD-TD3's actor"

DASH = "–"
REPO = Path(__file__).resolve().parents[2]


class AnalysisError(RuntimeError):
    """The runs asked for cannot be analysed (no such experiment, no runs)."""


def default_tracking_uri() -> str:
    """The store the analysis reads: ``MLFLOW_TRACKING_URI`` when set, else the ``mlflow.db`` that
    ``qdray run`` writes in its working folder, looked for in the working folder and then its
    parents (a notebook opened in ``analysis/`` finds the repository's). When there is none, the
    working folder's (as a run started here would write it)."""
    from qdray.tracking import tracking_uri

    if os.environ.get("MLFLOW_TRACKING_URI"):
        return tracking_uri()
    here = Path.cwd().resolve()
    for folder in (here, *here.parents):
        if (folder / "mlflow.db").is_file():
            return f"sqlite:///{folder / 'mlflow.db'}"
    return tracking_uri()


def source_from_env(default_experiment: str | Sequence[str]) -> dict:
    """The runs a notebook analyses: ``{"summaries": [...]}`` when ``QDRAY_SUMMARIES`` (summary
    files or folders, comma-separated) is set, else ``{"sweep": QDRAY_SWEEP}`` when that is set,
    else ``{"experiment": QDRAY_EXPERIMENT or default_experiment}``; a comma-separated
    ``QDRAY_EXPERIMENT`` names several experiments."""
    summaries = os.environ.get("QDRAY_SUMMARIES", "").strip()
    if summaries:
        return {"summaries": [p.strip() for p in summaries.split(",") if p.strip()]}
    sweep = os.environ.get("QDRAY_SWEEP", "").strip()
    if sweep:
        return {"sweep": sweep}
    names = os.environ.get("QDRAY_EXPERIMENT", "").strip()
    if not names:
        return {"experiment": default_experiment}
    parts = [n.strip() for n in names.split(",") if n.strip()]
    return {"experiment": parts[0] if len(parts) == 1 else parts}


def output_dir() -> Path:
    """Where the notebooks write: ``QDRAY_ANALYSIS_OUT``, else ``analysis/output/``."""
    out = Path(os.environ.get("QDRAY_ANALYSIS_OUT") or REPO / "analysis" / "output")
    out.mkdir(parents=True, exist_ok=True)
    return out


def _path_list(paths: str | Path | Sequence[str | Path]) -> list[str | Path]:
    return [paths] if isinstance(paths, str | Path) else list(paths)


def describe_source(experiment=None, sweep=None, summaries=None) -> str:
    if summaries is not None:
        return "summaries " + ", ".join(str(p) for p in _path_list(summaries))
    if sweep is not None:
        return f"sweep {sweep!r}"
    names = [experiment] if isinstance(experiment, str) else list(experiment or [])
    return "experiment " + ", ".join(repr(n) for n in names)


@functools.lru_cache(maxsize=8)
def _client(uri: str):
    """One client per store: every metric history of a table reads through it (building a client
    takes the store's lock)."""
    from qdray.tracking import client_for

    return client_for(uri)


def _search(client, experiment_ids: list[str], filter_string: str = "") -> list:
    runs, token = [], None
    while True:
        page = client.search_runs(
            experiment_ids, filter_string=filter_string, max_results=1000, page_token=token
        )
        runs.extend(page)
        token = page.token
        if not token:
            return runs


_TAGS = {
    VARIANT_TAG: "variant",
    ENV_TAG: "env",
    SEED_TAG: "seed",
    SWEEP_TAG: "sweep_id",
    ROLE_TAG: "role",
    "mlflow.parentRunId": "parent_run_id",
    MEMBER_TAG: "member",
    VERSION_TAG: "qdray_version",
    COMMIT_TAG: "git_commit",
}


def load_runs(
    experiment: str | Sequence[str] | None = None,
    sweep: str | None = None,
    tracking_uri: str | None = None,
    statuses: Iterable[str] | None = ("FINISHED",),
    summaries: str | Path | Sequence[str | Path] | None = None,
) -> pd.DataFrame:
    """The runs of one or more experiments (by name), or the member runs of a sweep (tag
    ``sweep_id``; the sweep's parent run is left out), one row a run; or, given ``summaries``,
    the runs of those summary files and folders (:func:`load_summaries`: no store is read).

    Columns: ``run_id``, ``run_name``, ``experiment``, ``status``, ``start_time``, the tags
    ``variant``, ``env``, ``seed`` (an integer), ``sweep_id``, ``role``, ``parent_run_id``,
    ``qdray_version``, ``git_commit``, ``member`` (a sweep member's key), ``setting`` (see
    :func:`member_setting`), ``tracking_uri``, the params ``archive_episode`` (which episode gave
    the archive its returns: ``noisy`` or ``noiseless``) and ``role_assignment`` (how QD-TD3's
    roles were dealt; ``random`` for runs older than the knob), ``batch_mode`` (``per_actor`` or
    ``shared``; ``shared`` for runs older than the knob), ``preset`` (``paper``, ``qdray``,
    ``qdray-fast``; none for runs older than presets), the params ``max_env_steps`` and
    ``gradient_steps_ratio`` (floats; NaN where absent), ``es_pairs`` (an ES run's mirrored pairs
    an iteration, ``es.pairs``; NaN where absent), ``es_policy`` (an ES run's policy,
    ``es.policy``: ``me-es`` or ``td3-actor``, which every ES run from before the knob played;
    None for the others), ``stop_at_goal`` (whether the run ended at the
    goal rather than at its budget, ``qdrl.stop_at_goal``), and one column per metric holding its
    last value (``summary/best_return``, ``archive/best_return``, ``score/best``, ...).

    Args:
        experiment: an experiment name, or several; names that do not exist are skipped as long as
            one exists.
        sweep: a sweep id instead (searched in every experiment of the store).
        tracking_uri: the store; default :func:`default_tracking_uri`.
        statuses: the run statuses kept (default finished runs only); None keeps every run.

    Raises:
        AnalysisError: no experiment of that name, or no run of the wanted statuses.
    """
    if summaries is not None:
        if experiment is not None or sweep is not None:
            raise ValueError("load_runs: give summaries, an experiment name or a sweep id")
        return load_summaries(summaries)
    if (experiment is None) == (sweep is None):
        raise ValueError("load_runs: give an experiment name or a sweep id")
    uri = tracking_uri or default_tracking_uri()
    client = _client(uri)
    what = describe_source(experiment, sweep)
    experiments = {e.experiment_id: e.name for e in client.search_experiments()}
    if sweep is not None:
        found = _search(client, list(experiments), f"tags.{SWEEP_TAG} = '{sweep}'")
    else:
        names = [experiment] if isinstance(experiment, str) else list(experiment)
        ids = [i for i, n in experiments.items() if n in names]
        if not ids:
            raise AnalysisError(
                f"no MLflow experiment named {', '.join(map(repr, names))} in {uri} "
                f"(experiments there: {', '.join(sorted(experiments.values())) or 'none'})"
            )
        found = _search(client, ids)
    rows = []
    for run in found:
        tags = run.data.tags
        if tags.get(ROLE_TAG) == "sweep":
            continue
        row = {
            "run_id": run.info.run_id,
            "run_name": run.info.run_name,
            "experiment": experiments.get(run.info.experiment_id, run.info.experiment_id),
            "status": run.info.status,
            "start_time": pd.to_datetime(run.info.start_time, unit="ms"),
        }
        row.update({col: tags.get(tag) for tag, col in _TAGS.items()})
        row["tracking_uri"] = uri
        row["archive_episode"] = run.data.params.get("rollout.archive_episode")
        # Runs from before the knob dealt QD-TD3's roles at random.
        row["role_assignment"] = run.data.params.get("qdrl.role_assignment", "random")
        # Runs from before per-actor batches shared one batch a step; before presets, none.
        row["batch_mode"] = run.data.params.get("td3.batch_mode", "shared")
        row["preset"] = run.data.params.get("preset")
        # The budget and the gradient ratio (0: an untrained floor run), for the tables' labels.
        for key in ("qdrl.max_env_steps", "qdrl.gradient_steps_ratio"):
            value = run.data.params.get(key)
            row[key.split(".", 1)[1]] = float(value) if value is not None else np.nan
        # An ES run's population (mirrored pairs an iteration), for its label.
        pairs = run.data.params.get("es.pairs")
        row["es_pairs"] = float(pairs) if pairs is not None else np.nan
        row["es_policy"] = _es_policy(tags.get("variant"), run.data.params.get("es.policy"))
        # A run that ended at the goal rather than at its budget (qdrl.stop_at_goal).
        row["stop_at_goal"] = run.data.params.get("qdrl.stop_at_goal") == "True"
        row.update(run.data.metrics)
        rows.append(row)
    if not rows:
        raise AnalysisError(f"no runs in {what} of {uri}")
    runs = pd.DataFrame(rows)
    if statuses is not None:
        keep = set(statuses)
        kept = runs[runs["status"].isin(keep)]
        if kept.empty:
            found_statuses = ", ".join(sorted(runs["status"].unique()))
            raise AnalysisError(
                f"no {'/'.join(sorted(keep))} runs in {what} of {uri} "
                f"({len(runs)} runs there: {found_statuses})"
            )
        runs = kept
    runs = runs.copy()
    runs["seed"] = pd.to_numeric(runs["seed"], errors="coerce").astype("Int64")
    runs["setting"] = [member_setting(m) for m in runs["member"]]
    runs = runs.sort_values(["env", "variant", "seed", "start_time"], na_position="last")
    runs = runs.reset_index(drop=True)
    runs.attrs["source"] = what
    runs.attrs["tracking_uri"] = uri
    return runs


def _es_policy(variant: str | None, policy: str | None) -> str | None:
    """An ES run's ``es.policy``: QD-TD3's actor for a run from before the knob (every ES run
    then played it); None for a run of another family."""
    if variant not in ES_VARIANTS:
        return None
    return policy or "td3-actor"


def load_summaries(paths: str | Path | Sequence[str | Path]) -> pd.DataFrame:
    """The runs of summary files instead of an MLflow store: the JSON that ``qdray run --summary``
    writes (``make point-maze-seeds`` keeps them beside the results they make, where a store may
    not travel), one row a run with :func:`load_runs`'s columns where a summary has them.

    ``paths`` are summary files or folders of them (``*.json``, not recursive; files without a
    ``variant`` and a ``seed`` are skipped). Each number of the summary becomes ``summary/<key>``;
    ``env`` and the label's settings (``max_env_steps``, ``gradient_steps_ratio``, ``es_pairs``,
    ``stop_at_goal``) come from its ``settings`` (NaN, or False, in summaries written before they
    were). A row has no store (``tracking_uri`` is None): its metric histories (curves, the
    tables' per-seed cells) come from the curves file beside its summary (``curves_file``,
    :func:`qdray.summary.curves_path`; none where the summary has none) unless
    :func:`with_store` attaches the store that holds its run; its artifacts
    (:func:`run_artifact`, ``archive.csv``) are the files of its ``out_dir``, the folder of its
    ``coverage_map`` (the run's ``--out``; a relative path is from the summary's folder,
    :func:`qdray.summary.read_summary`), where that is on this machine. ``experiment`` is the
    folder's name; ``start_time`` the file's modification time, which orders the runs
    :func:`latest_per_seed` keeps.

    Raises:
        AnalysisError: a path that does not exist, or no summary in any of them.
    """
    import json

    from qdray.summary import from_file

    given = _path_list(paths)
    files = []
    for p in map(Path, given):
        if p.is_dir():
            files.extend(sorted(p.glob("*.json")))
        elif p.is_file():
            files.append(p)
        else:
            raise AnalysisError(f"load_summaries: no such file or folder: {p}")
    rows = []
    for f in files:
        try:
            summary = json.loads(f.read_text())
        except (OSError, json.JSONDecodeError) as err:
            raise AnalysisError(f"load_summaries: {f} is not a summary ({err})") from err
        if not isinstance(summary, dict) or "variant" not in summary or "seed" not in summary:
            continue
        summary = from_file(summary, f.parent)  # its paths from its folder
        settings = summary.get("settings") or {}
        coverage_map = summary.get("coverage_map")
        row = {
            "run_id": summary.get("mlflow_run_id"),
            "run_name": f.stem,
            "experiment": f.parent.name,
            "status": "FINISHED",
            "start_time": pd.to_datetime(f.stat().st_mtime, unit="s"),
            **{col: None for col in _TAGS.values()},
            "variant": summary["variant"],
            "env": summary.get("env"),
            "seed": summary["seed"],
            "tracking_uri": None,
            "archive_episode": None,
            "role_assignment": None,
            "batch_mode": None,
            "preset": summary.get("preset"),
            "out_dir": str(Path(coverage_map).parent) if coverage_map else None,
            # Its metric history where no store holds the run (_history): the curves file
            # beside the summary, committed with it.
            "curves_file": str(curves_path(f)) if curves_path(f).is_file() else None,
        }
        for key in ("max_env_steps", "gradient_steps_ratio", "es_pairs"):
            value = settings.get(key)
            row[key] = float(value) if value is not None else np.nan
        row["es_policy"] = _es_policy(summary["variant"], settings.get("es_policy"))
        row["stop_at_goal"] = bool(settings.get("stop_at_goal", False))
        for key, value in summary.items():
            if isinstance(value, int | float) and not isinstance(value, bool):
                row[f"summary/{key}"] = float(value)
            elif value is None:
                row[f"summary/{key}"] = np.nan
        rows.append(row)
    what = describe_source(summaries=given)
    if not rows:
        raise AnalysisError(f"no run summaries in {what}")
    runs = pd.DataFrame(rows)
    runs["seed"] = pd.to_numeric(runs["seed"], errors="coerce").astype("Int64")
    runs["setting"] = ""
    runs = runs.sort_values(["env", "variant", "seed", "start_time"], na_position="last")
    runs = runs.reset_index(drop=True)
    runs.attrs["source"] = what
    runs.attrs["tracking_uri"] = None
    return runs


def with_store(runs: pd.DataFrame, tracking_uri: str | None = None) -> pd.DataFrame:
    """``runs`` with a store attached to the rows of :func:`load_summaries` whose run it holds
    (the summary's ``mlflow_run_id``): their metric histories (curves,
    :func:`~qdray.analysis.tables.table2_per_seed`) and artifacts are then read from it, while
    the summaries still say which runs count. The run's last metric values fill the metric
    columns the summary left empty (``score/best``, ...), as :func:`load_runs` gives them. The
    store is ``tracking_uri``, default :func:`default_tracking_uri`. Rows that have a store
    already, or whose run the store does not hold, are left as they are; a SQLite store whose
    file does not exist is not created."""
    from mlflow.exceptions import MlflowException

    out = runs.copy()
    uri = tracking_uri or default_tracking_uri()
    if uri.startswith("sqlite:///") and not Path(uri[len("sqlite:///") :]).is_file():
        return out
    client = _client(uri)
    metrics = {}
    for i, row in out.iterrows():
        if isinstance(row.get("tracking_uri"), str) or not isinstance(row.get("run_id"), str):
            continue
        try:
            metrics[i] = client.get_run(row["run_id"]).data.metrics
        except MlflowException:  # not a run of this store
            continue
        out.at[i, "tracking_uri"] = uri
    found = pd.DataFrame.from_dict(metrics, orient="index")
    for key in found.columns:
        out[key] = out[key].fillna(found[key]) if key in out else found[key]
    return out


def member_setting(member: str | None) -> str:
    """What sets a sweep member apart besides its config and seed: its key (tag
    ``qdray.member``, e.g. ``qd-td3,seed=0,lr=0.001``) without the config file's name, the seed and
    the variant (``lr=0.001``); ``""`` for a run outside a sweep or a sweep over seeds only."""
    if not isinstance(member, str):
        return ""
    parts = [p for p in member.split(",") if "=" in p]
    return ",".join(p for p in parts if p.split("=", 1)[0] not in ("seed", "variant"))


def _with_setting(runs: pd.DataFrame) -> pd.DataFrame:
    if "setting" in runs:
        return runs.assign(setting=runs["setting"].fillna(""))
    return runs.assign(setting="")


def latest_per_seed(runs: pd.DataFrame) -> tuple[pd.DataFrame, list[str]]:
    """One run per (env, variant, setting, seed), the latest started; and a note when any were
    dropped."""
    runs = _with_setting(runs).sort_values("start_time")
    key = ["env", "variant", "setting", "seed"]
    kept = runs.drop_duplicates(key, keep="last")
    notes = []
    if len(kept) < len(runs):
        notes.append(
            f"{len(runs) - len(kept)} older run(s) of an (env, variant, setting, seed) already "
            "present were left out; the latest run of each counts."
        )
    return kept.sort_values(key), notes


def short_steps(x: float) -> str:
    """Env steps as the paper writes them: ``6e6`` for 6,000,000, ``2.4e5`` for 240,000 (and
    ``400`` below a thousand)."""
    text = f"{x:.2g}"
    if "e" not in text:
        return f"{x:,.0f}"
    mantissa, exponent = text.split("e")
    return f"{mantissa}e{int(exponent)}"


def with_budget_labels(runs: pd.DataFrame) -> pd.DataFrame:
    """``runs`` with each run's preset and budget added to its ``setting`` (``preset qdray-ant,
    6e6 steps``; an ES run's population first, ``500 pairs, preset paper, 1e8 steps``, and
    ``QD-TD3's actor`` after it for an ES run that played QD-TD3's actor instead of the ME-ES
    code's network, ``es_policy``; ``stopped
    at the goal`` after the budget of a run that ends there, ``qdrl.stop_at_goal``), and
    ``untrained`` for a run of no gradient steps (``gradient_steps_ratio`` 0: the floor of
    untrained policies): runs of one variant at different presets or budgets, which
    one experiment may hold, are then rows and curves of their own, each saying what it ran.
    Each label is built from the run's sweep setting (its ``member`` key), so labelling twice
    gives the same labels."""
    runs = _with_setting(runs)
    settings = []
    for r in runs.itertuples():
        own = member_setting(getattr(r, "member", None)) if "member" in runs else r.setting
        parts = [own] if own else []
        ratio = getattr(r, "gradient_steps_ratio", np.nan)
        if ratio == 0:
            parts.insert(0, "untrained")
        pairs = getattr(r, "es_pairs", np.nan)
        if r.variant in ES_VARIANTS and isinstance(pairs, float) and not np.isnan(pairs):
            parts.append(f"{int(pairs)} pairs")
        if r.variant in ES_VARIANTS and getattr(r, "es_policy", None) == "td3-actor":
            parts.append(ES_TD3_ACTOR)
        preset = getattr(r, "preset", None)
        if isinstance(preset, str) and preset:
            parts.append(f"preset {preset}")
        budget = getattr(r, "max_env_steps", np.nan)
        if isinstance(budget, float) and not np.isnan(budget):
            parts.append(f"{short_steps(budget)} steps")
        if getattr(r, "stop_at_goal", False) is True:
            parts.append("stopped at the goal")
        settings.append(", ".join(parts))
    return runs.assign(setting=settings)


def label(variant: str, setting: str = "") -> str:
    """The paper's name of a variant, with the sweep setting when there is one."""
    name = LABELS.get(variant, variant)
    return f"{name} ({setting})" if setting else name


def groups(runs: pd.DataFrame, required: Iterable[str] = ()) -> list[tuple[str, str]]:
    """The (variant, setting) pairs of ``runs`` in the paper's order (then other variants by
    name; settings by name, none first); each ``required`` variant is there, as ``(variant, "")``
    when it has no runs."""
    runs = _with_setting(runs)
    present = set(zip(runs["variant"], runs["setting"], strict=True))
    present = {(v, s) for v, s in present if isinstance(v, str)}
    present |= {(v, "") for v in required if not any(p[0] == v for p in present)}
    order = {v: i for i, v in enumerate(VARIANTS)}
    return sorted(present, key=lambda p: (order.get(p[0], len(order)), p[0], p[1]))


@functools.lru_cache(maxsize=4096)
def _history(
    uri: str | None, run_id: str, key: str, curves_file: str | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """One metric's history of one run: from its store ``uri``, else from its ``curves_file``
    (a row of :func:`load_summaries` that no store holds: the curves file beside its summary),
    else empty. Steps are env steps; a step logged twice (a resumed run) keeps its later value."""
    if not isinstance(uri, str):
        if isinstance(curves_file, str):
            return _file_history(curves_file, key)
        return np.array([], dtype=float), np.array([], dtype=float)
    metrics = _client(uri).get_metric_history(run_id, key)
    if not metrics:
        return np.zeros(0), np.zeros(0)
    # A resumed run may log a step twice: the later value counts.
    last: dict[int, tuple[int, float]] = {}
    for m in metrics:
        if m.step not in last or m.timestamp >= last[m.step][0]:
            last[m.step] = (m.timestamp, m.value)
    steps = np.array(sorted(last), dtype=float)
    return steps, np.array([last[int(s)][1] for s in steps], dtype=float)


def _file_history(path: str, key: str) -> tuple[np.ndarray, np.ndarray]:
    """``key``'s history in the curves file ``path``: the rows that logged it, by env steps
    (a curves file holds each iteration once, but for a row thinned out of a long run)."""
    columns = _read_curves_cached(path, os.stat(path).st_mtime_ns)
    values = columns.get(key)
    if values is None:
        return np.zeros(0), np.zeros(0)
    last = {
        float(step): float(v)
        for step, v in zip(columns["env_steps"], values, strict=True)
        if step is not None and v is not None
    }
    steps = np.array(sorted(last), dtype=float)
    return steps, np.array([last[s] for s in steps], dtype=float)


@functools.lru_cache(maxsize=64)
def _read_curves_cached(path: str, mtime_ns: int) -> dict[str, list[float | None]]:
    """A curves file read once per version (a table reads each run's several metrics)."""
    return read_curves(path)


def metric_history(run: pd.Series | dict, key: str) -> pd.DataFrame:
    """The history of one metric of one run (a row of :func:`load_runs`): columns ``step``
    (env steps) and ``value``, sorted by step."""
    steps, values = _history(run["tracking_uri"], run["run_id"], key, run.get("curves_file"))
    return pd.DataFrame({"step": steps, "value": values})


#: What MLflow holds of a run that is not a per-iteration metric: the summary's values, logged
#: once at the end.
NOT_PER_ITERATION = ("summary/",)


def run_curves(uri: str, run_id: str) -> Curves:
    """A run's per-iteration metrics from its MLflow run, as the run's own :class:`Curves`
    holds them (the curves file a run writes beside its summary), its rows by env steps, the
    step of every qdray metric; a step logged twice (a resumed run) keeps its later value."""
    keys = [
        k for k in _client(uri).get_run(run_id).data.metrics if not k.startswith(NOT_PER_ITERATION)
    ]
    rows: dict[int, dict[str, float]] = {}
    for key in keys:
        for step, value in zip(*_history(uri, run_id, key), strict=True):
            rows.setdefault(int(step), {})[key] = float(value)
    curves = Curves()
    for step in sorted(rows):
        metrics = rows[step]
        iteration = int(metrics.pop("iteration", len(curves.rows)))
        metrics.pop("env_steps", None)
        curves.add(iteration, step, metrics)
    return curves


def _metric(runs: pd.DataFrame, key: str) -> pd.Series:
    return runs[key] if key in runs else pd.Series(np.nan, index=runs.index)


def archive_table(run: pd.Series | dict) -> pd.DataFrame | None:
    """The ``archive.csv`` artifact of a run (a row of :func:`load_runs` or
    :func:`load_summaries`), None when it has none."""
    with tempfile.TemporaryDirectory() as tmp:
        local = run_artifact(run, "archive.csv", tmp)
        return None if local is None else pd.read_csv(local)


def run_artifact(run: pd.Series | dict, name: str, directory: str | Path) -> Path | None:
    """Downloads the artifact ``name`` of a run (a row of :func:`load_runs`) into ``directory``
    (e.g. ``episode.gif``, the best member's episode an ANT-MAZE run logs); None when the run
    has none. For a row of :func:`load_summaries` (no store), the file of that name in the run's
    ``out_dir``, where it is on this machine, else None; nothing is copied."""
    from mlflow.exceptions import MlflowException

    if not isinstance(run.get("tracking_uri"), str):
        out_dir = run.get("out_dir")
        local = Path(out_dir) / name if isinstance(out_dir, str) else None
        return local if local is not None and local.is_file() else None

    client = _client(run["tracking_uri"])
    Path(directory).mkdir(parents=True, exist_ok=True)
    try:
        return Path(client.download_artifacts(run["run_id"], name, str(directory)))
    except MlflowException as err:
        if err.error_code == "RESOURCE_DOES_NOT_EXIST":  # a run that logged none
            return None
        raise


def representative_run(runs: pd.DataFrame, metric: str) -> pd.Series:
    """The run whose ``metric`` is nearest the median over the runs (the lowest seed on ties or
    when no run has the metric): the paper shows "the most representative" seed."""
    runs = runs.sort_values("seed")
    values = _metric(runs, metric)
    if values.notna().any():
        distance = (values - values.median()).abs()
        return runs.loc[distance.idxmin()]
    return runs.iloc[0]
