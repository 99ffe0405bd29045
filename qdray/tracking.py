"""MLflow logging of a run: params, tags, per-iteration metrics with env steps as the step,
the config and the summary as artifacts.

The store is ``MLFLOW_TRACKING_URI`` when it is set, else ``sqlite:///<cwd>/mlflow.db`` with
artifacts under ``<cwd>/mlruns`` (absolute, so Ray workers that start in another folder write to
the same store). The store is reached once before the run starts, so a wrong URI fails in seconds.
"""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Any

from qdray import __version__
from qdray.config import ExperimentConfig, flatten, to_dict, to_toml

#: The tags of every qdray run: its variant, environment id and seed, where its checkpoints are,
#: and its provenance (qdray's version, the git commit of the source tree).
VARIANT_TAG = "variant"
ENV_TAG = "env"
SEED_TAG = "seed"
CHECKPOINT_TAG = "checkpoint_dir"
VERSION_TAG = "qdray_version"
COMMIT_TAG = "git_commit"
#: Tags of a sweep's runs: the sweep's name, the run's role in it ("sweep" for the parent run,
#: "member"), and a member's key (its config, seed and settings).
SWEEP_TAG = "sweep_id"
ROLE_TAG = "qdray.role"
MEMBER_TAG = "qdray.member"
#: MLflow's kind of an experiment, set on every experiment qdray makes or reuses: a classic
#: ("machine learning") one, not a GenAI one. The 3.18 UI does not go by it when it opens an
#: experiment (its GenAI / Model training switch decides, see :data:`ML_VIEW`); its code reads
#: this tag only where that switch is turned off, which 3.18's build never is. It keeps the kind
#: on record for a UI that reads it.
EXPERIMENT_KIND_TAG = "mlflow.experimentKind"
EXPERIMENT_KIND = "custom_model_development"
#: The query that opens a page of the MLflow 3.18 UI in its "Model training" view. Without it the
#: UI takes the view the browser last chose with the switch at the top left (kept in the
#: browser's localStorage), at first "GenAI", whatever the experiment's tags say: an experiment
#: opened from the list in the GenAI view lands on its GenAI overview, not on its runs table. The
#: experiments list keeps the query in its own address but not in its links, so a link to the
#: list does not help; a link to the runs table does.
ML_VIEW = "workflowType=machine_learning"


class TrackingError(RuntimeError):
    """The tracking store cannot be used."""


def tracking_uri() -> str:
    """The tracking URI in force, local paths made absolute."""
    uri = os.environ.get("MLFLOW_TRACKING_URI", "")
    if not uri:
        return f"sqlite:///{Path.cwd() / 'mlflow.db'}"
    if uri.startswith("sqlite:///") and not uri.startswith("sqlite:////"):
        return f"sqlite:///{Path(uri[len('sqlite:///') :]).resolve()}"
    return uri


def git_commit() -> str | None:
    """The commit of the qdray source tree, when it is a git checkout."""
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=Path(__file__).parent,
            capture_output=True,
            text=True,
            timeout=5,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None if out.returncode == 0 else None


@contextlib.contextmanager
def store_lock(uri: str):
    """Held while a process first touches a local sqlite store: MLflow creates and migrates a
    new database on first use, and two processes doing that at once fail (runs started side by
    side on a fresh folder). Other stores need no lock."""
    if not uri.startswith("sqlite:///"):
        yield
        return
    import fcntl

    db = Path(uri[len("sqlite:///") :])
    db.parent.mkdir(parents=True, exist_ok=True)
    with open(db.with_name(db.name + ".lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


def client_for(uri: str):
    """An MlflowClient of the store at ``uri`` (whose construction creates a new local store)."""
    from mlflow.tracking import MlflowClient

    with store_lock(uri):
        return MlflowClient(tracking_uri=uri)


def experiment_id(client, uri: str, name: str) -> str:
    """The id of experiment ``name`` in the store at ``uri``, created when it is new (its artifacts
    beside a local store, in ``mlruns/``).

    Raises:
        TrackingError: the store cannot be reached.
    """
    with store_lock(uri):
        try:
            exp = client.get_experiment_by_name(name)
        except Exception as err:  # any failure to reach the store means the same to the user
            raise TrackingError(f"MLflow tracking store {uri} cannot be reached: {err}") from None
        if exp is not None:
            if exp.tags.get(EXPERIMENT_KIND_TAG) is None:
                client.set_experiment_tag(exp.experiment_id, EXPERIMENT_KIND_TAG, EXPERIMENT_KIND)
            return exp.experiment_id
        location = None
        if uri.startswith("sqlite:///"):
            location = (Path(uri[len("sqlite:///") :]).parent / "mlruns").as_uri()
        try:
            return client.create_experiment(
                name, artifact_location=location, tags={EXPERIMENT_KIND_TAG: EXPERIMENT_KIND}
            )
        except Exception:
            # On a tracking server, another run starting at the same time may have made it.
            exp = client.get_experiment_by_name(name)
            if exp is None:
                raise
            return exp.experiment_id


def runs_table_url(run_url: str) -> str:
    """The runs table, in the UI's Model training view (:data:`ML_VIEW`), of the experiment of the
    run whose page is ``run_url`` (:meth:`Tracker.run_url`). The table is the page's parent: the
    command line has only the run's page (the summary's ``mlflow_run_url``) to go by."""
    page = run_url.split("?", 1)[0].rstrip("/")
    return f"{page.rsplit('/', 1)[0]}?{ML_VIEW}"


def provenance_tags() -> dict[str, str]:
    """The tags every qdray run and sweep carries: the qdray version and, in a git checkout,
    the commit."""
    tags = {VERSION_TAG: __version__}
    if commit := git_commit():
        tags[COMMIT_TAG] = commit
    return tags


@contextlib.contextmanager
def _fail_fast():
    """MLflow's HTTP retries off and a short timeout while inside, where the user set neither;
    the process's environment is as it was afterwards. 30 s: a port where nothing listens is
    refused at once, and a tracking server of one worker on a busy machine (a sweep logging to
    it, every core taken) took over 10 s to answer its first request."""
    defaults = {"MLFLOW_HTTP_REQUEST_MAX_RETRIES": "0", "MLFLOW_HTTP_REQUEST_TIMEOUT": "30"}
    added = [k for k in defaults if k not in os.environ]
    os.environ.update({k: defaults[k] for k in added})
    try:
        yield
    finally:
        for k in added:
            os.environ.pop(k, None)


class Tracker:
    """One MLflow run. ``log_iteration`` buffers; the buffer is flushed every few seconds and at
    the end, so the store is not touched on every iteration."""

    def __init__(
        self, cfg: ExperimentConfig, tags: dict[str, str] | None = None, uri: str | None = None
    ):
        self.cfg = cfg
        self.extra_tags = tags or {}
        self.uri = uri or tracking_uri()
        self.run_id: str | None = None
        self.experiment_id: str | None = None
        self._pending: list[Any] = []
        # A resumed run: per metric, the last step the run logged before it stopped. The run
        # plays those steps again from its checkpoint (with the same numbers), and they are not
        # logged twice.
        self._logged_until: dict[str, int] = {}
        self._last_flush = time.monotonic()

    def start(self) -> str:
        """Checks the store, creates the experiment if needed, starts the run; returns its id."""
        from mlflow.entities import Param

        self.client = client_for(self.uri)
        # The first contact fails fast on a store that is not there (no retries, a 10 s
        # timeout, unless the user set them); later calls keep MLflow's retries, so that a
        # long run rides out a server's hiccup.
        with _fail_fast():
            exp_id = experiment_id(self.client, self.uri, self.cfg.tracking.experiment)
        c = self.cfg
        run_name = c.tracking.run_name or f"{c.qdrl.variant}-seed{c.seed}"
        tags = {
            VARIANT_TAG: c.qdrl.variant,
            ENV_TAG: c.env.id,
            SEED_TAG: str(c.seed),
            **provenance_tags(),
            **self.extra_tags,
        }
        run = self.client.create_run(exp_id, run_name=run_name, tags=tags)
        self.run_id = run.info.run_id
        self.experiment_id = exp_id
        params = [Param(k, str(v)) for k, v in flatten(to_dict(c)).items()]
        for i in range(0, len(params), 100):  # MLflow takes at most 100 params per batch
            self.client.log_batch(self.run_id, params=params[i : i + 100])
        self.log_text(to_toml(c), "config.toml")
        return self.run_id

    def resume(self, run_id: str) -> str:
        """Logs into an existing run (a resumed one) from now on. The steps of each metric that
        the run logged before it stopped (after its last checkpoint, say) are not logged again:
        a metric keeps one value per step."""
        self.client = client_for(self.uri)
        try:
            run = self.client.get_run(run_id)
        except Exception as err:
            raise TrackingError(f"MLflow run {run_id} in {self.uri}: {err}") from None
        self._logged_until = {
            key: max(m.step for m in self.client.get_metric_history(run_id, key))
            for key in run.data.metrics
        }
        self.client.update_run(run_id, status="RUNNING")
        self.run_id = run_id
        self.experiment_id = run.info.experiment_id
        return run_id

    def run_url(self) -> str | None:
        """The run's page in the MLflow UI: on a tracking server (an http(s) URI), that server's;
        for a local sqlite store, the page of ``mlflow ui`` on that store at its default
        127.0.0.1:5000 (``make mlflow-ui`` for ./mlflow.db); None for other stores."""
        page = f"#/experiments/{self.experiment_id}/runs/{self.run_id}"
        if self.uri.startswith(("http://", "https://")):
            return f"{self.uri.rstrip('/')}/{page}"
        if self.uri.startswith("sqlite:///"):
            return f"http://127.0.0.1:5000/{page}"
        return None

    def runs_table_url(self) -> str | None:
        """The runs table of the run's experiment in the UI (:func:`runs_table_url`)."""
        url = self.run_url()
        return runs_table_url(url) if url else None

    def artifact_location(self, name: str) -> str:
        """Where the run's artifact ``name`` is kept: a path on this machine for a local artifact
        store, else its URI (``mlflow-artifacts:/...`` on a tracking server)."""
        from urllib.parse import unquote, urlparse

        uri = f"{self.client.get_run(self.run_id).info.artifact_uri.rstrip('/')}/{name}"
        parsed = urlparse(uri)
        if parsed.scheme == "file":
            return unquote(parsed.path)
        return uri

    def set_tag(self, key: str, value: str) -> None:
        self.client.set_tag(self.run_id, key, value)

    def log_iteration(self, env_steps: int, metrics: dict[str, float], iteration: int) -> None:
        from mlflow.entities import Metric

        now = int(time.time() * 1000)
        values = {"iteration": float(iteration), "env_steps": float(env_steps), **metrics}
        for key, value in values.items():
            if env_steps > self._logged_until.get(key, -1):
                self._pending.append(Metric(key, float(value), now, env_steps))
        if time.monotonic() - self._last_flush >= self.cfg.tracking.flush_every_s:
            self.flush()

    def flush(self) -> None:
        if self.run_id is None:
            return
        for i in range(0, len(self._pending), 1000):
            self.client.log_batch(self.run_id, metrics=self._pending[i : i + 1000])
        self._pending = []
        self._last_flush = time.monotonic()

    def log_text(self, text: str, name: str) -> None:
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / name
            path.write_text(text)
            self.log_artifact(path)

    def log_artifact(self, path: str | Path, artifact_path: str | None = None) -> None:
        """Logs the file ``path`` into the run (under ``artifact_path``, a folder of the run)."""
        self.client.log_artifact(self.run_id, str(path), artifact_path)

    def finish(self, summary: dict[str, Any] | None, status: str = "FINISHED") -> None:
        """Flushes, logs the summary (metrics ``summary/*`` and ``summary.json``), ends the run."""
        if self.run_id is None:
            return
        self.flush()
        if summary is not None:
            from mlflow.entities import Metric

            now = int(time.time() * 1000)
            # At the run's final env step: a run extended to a larger budget (a sweep's) logs its
            # new summary at a later step, and each summary metric keeps one value per step.
            step = int(summary.get("env_steps") or 0)
            metrics = [
                Metric(f"summary/{k}", float(v), now, step)
                for k, v in summary.items()
                if isinstance(v, int | float)
                and not isinstance(v, bool)
                and step > self._logged_until.get(f"summary/{k}", -1)
            ]
            if metrics:
                self.client.log_batch(self.run_id, metrics=metrics)
            self.log_text(json.dumps(summary, indent=2), "summary.json")
        self.client.set_terminated(self.run_id, status=status)
