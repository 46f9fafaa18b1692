"""MLflow tracking with explicit run ids (no thread-local active run).

Prefect tasks run in worker threads, where MLflow's fluent ``active_run`` is not the
flow's: every function here takes the run id it writes to and uses the client API.
Nested runs are ordinary runs tagged with ``mlflow.parentRunId``.
"""

from __future__ import annotations

import json
import math
import re
import subprocess
import time
from pathlib import Path
from typing import Any

from selfpose.registry import client

PARENT_TAG = "mlflow.parentRunId"
RUN_NAME_TAG = "mlflow.runName"


def experiment_id(name: str) -> str:
    """Id of experiment ``name``, created if missing."""
    c = client()
    exp = c.get_experiment_by_name(name)
    return exp.experiment_id if exp is not None else c.create_experiment(name)


def start_run(experiment: str, name: str, parent_run_id: str | None = None, tags: dict[str, str] | None = None) -> str:
    """Create a run (nested under ``parent_run_id`` if given) in experiment ``experiment``; returns its id."""
    t = {RUN_NAME_TAG: name, **(tags or {})}
    if parent_run_id:
        t[PARENT_TAG] = parent_run_id
    return client().create_run(experiment_id(experiment), tags=t, run_name=name).info.run_id


def end_run(run_id: str, failed: bool = False) -> None:
    """Mark a run FINISHED (or FAILED)."""
    client().set_terminated(run_id, status="FAILED" if failed else "FINISHED")


def flatten(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested dict to dotted keys (``{"a": {"b": 1}} -> {"a.b": 1}``)."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten(v, key + "."))
        else:
            out[key] = v
    return out


def log_params(run_id: str, params: dict[str, Any]) -> None:
    """Log (flattened) params; values are JSON-encoded and cut to MLflow's 6000 characters."""
    from mlflow.entities import Param

    items = [
        Param(k, (v if isinstance(v, str) else json.dumps(v, default=str))[:6000]) for k, v in flatten(params).items()
    ]
    c = client()
    for i in range(0, len(items), 100):
        c.log_batch(run_id, params=items[i : i + 100])


def log_metrics(run_id: str, metrics: dict[str, Any], step: int = 0) -> None:
    """Log the finite numeric values of ``metrics`` (flattened) at ``step``."""
    from mlflow.entities import Metric

    ts = int(time.time() * 1000)
    items = [
        Metric(metric_name(k), float(v), ts, step)
        for k, v in flatten(metrics).items()
        if isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(float(v))
    ]
    c = client()
    for i in range(0, len(items), 500):
        c.log_batch(run_id, metrics=items[i : i + 500])


def metric_name(key: str) -> str:
    """``key`` with the characters MLflow refuses in metric names replaced by ``_``."""
    return re.sub(r"[^A-Za-z0-9_\-. :/]", "_", key)[:250]


def set_tags(run_id: str, tags: dict[str, Any]) -> None:
    """Set string tags on a run."""
    c = client()
    for k, v in tags.items():
        c.set_tag(run_id, k, str(v))


def log_artifact(run_id: str, path: str | Path, artifact_path: str | None = None) -> None:
    """Log a file or a folder (recursively) as artifacts of ``run_id``."""
    p = Path(path)
    c = client()
    if p.is_dir():
        c.log_artifacts(run_id, str(p), artifact_path)
    elif p.is_file():
        c.log_artifact(run_id, str(p), artifact_path)


def log_dataset(run_id: str, name: str, source: str | Path, digest: str, context: str) -> None:
    """Record a dataset (e.g. the labels Parquet table) as an MLflow input of ``run_id``:
    its path as the source and its content digest, with context (``train``/``test``)."""
    from mlflow.data.dataset_source_registry import resolve_dataset_source
    from mlflow.data.meta_dataset import MetaDataset
    from mlflow.entities import DatasetInput, InputTag

    ds = MetaDataset(resolve_dataset_source(str(source)), name=name, digest=digest[:36])
    client().log_inputs(
        run_id, datasets=[DatasetInput(ds._to_mlflow_entity(), tags=[InputTag("mlflow.data.context", context)])]
    )


def git_commit(repo: str | Path | None = None) -> str:
    """The checkout's commit hash (with ``-dirty`` if it has uncommitted changes), or ``unknown``."""
    cwd = str(repo or Path(__file__).resolve().parents[2])
    try:
        sha = subprocess.run(["git", "rev-parse", "HEAD"], cwd=cwd, capture_output=True, text=True, check=True)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=cwd,
                               capture_output=True, text=True, check=True)
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return sha.stdout.strip() + ("-dirty" if dirty.stdout.strip() else "")


def run_url(run_id: str) -> str:
    """A link to the run for the MLflow UI (``mlflow ui`` on its default port for local stores)."""
    from selfpose.registry import tracking_uri

    uri = tracking_uri()
    base = uri if uri.startswith("http") else "http://127.0.0.1:5000"
    exp = client().get_run(run_id).info.experiment_id
    return f"{base.rstrip('/')}/#/experiments/{exp}/runs/{run_id}"
