"""MLflow tracking with explicit run ids (no thread-local active run).

Prefect tasks run in worker threads, where MLflow's fluent ``active_run`` is not the
flow's: every function here takes the run id it writes to and uses the client API.
Nested runs are ordinary runs tagged with ``mlflow.parentRunId``.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
import subprocess
import time
from pathlib import Path
from typing import Any

from selfpose.registry import client, tracking_uri

PARENT_TAG = "mlflow.parentRunId"
RUN_NAME_TAG = "mlflow.runName"


_experiment_ids: dict[tuple[str, str], str] = {}


def experiment_id(name: str) -> str:
    """Id of experiment ``name``, created if missing (looked up once per process and tracking URI)."""
    key = (tracking_uri(), name)
    if key not in _experiment_ids:
        c = client()
        exp = c.get_experiment_by_name(name)
        _experiment_ids[key] = exp.experiment_id if exp is not None else c.create_experiment(name)
    return _experiment_ids[key]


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


def param_items(params: dict[str, Any]) -> list:
    """MLflow ``Param`` entities of (flattened) params; values JSON-encoded, cut to 6000 characters."""
    from mlflow.entities import Param

    return [Param(k, (v if isinstance(v, str) else json.dumps(v, default=str))[:6000])
            for k, v in flatten(params).items()]


def log_params(run_id: str, params: dict[str, Any]) -> None:
    """Log (flattened) params, 100 per batch (MLflow's limit)."""
    items = param_items(params)
    c = client()
    for i in range(0, len(items), 100):
        c.log_batch(run_id, params=items[i : i + 100])


def log_metrics(run_id: str, metrics: dict[str, Any], step: int = 0) -> None:
    """Log the finite numeric values of ``metrics`` (flattened) at ``step``."""
    log_metric_steps(run_id, [(step, metrics)])


def log_metric_steps(run_id: str, steps: list[tuple[int, dict[str, Any]]]) -> None:
    """Log ``(step, metrics)`` pairs (each flattened, finite numbers only) in as few batches
    as MLflow takes (1000 values each): a training history is one or two calls, not one per epoch."""
    items = metric_items(steps)
    c = client()
    for i in range(0, len(items), 1000):
        c.log_batch(run_id, metrics=items[i : i + 1000])


def metric_items(steps: list[tuple[int, dict[str, Any]]]) -> list:
    """MLflow ``Metric`` entities of ``(step, metrics)`` pairs (flattened, finite numbers only)."""
    from mlflow.entities import Metric

    ts = int(time.time() * 1000)
    return [
        Metric(metric_name(k), float(v), ts, step)
        for step, metrics in steps
        for k, v in flatten(metrics).items()
        if isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(float(v))
    ]


def metric_name(key: str) -> str:
    """``key`` with the characters MLflow refuses in metric names replaced by ``_``."""
    return re.sub(r"[^A-Za-z0-9_\-. :/]", "_", key)[:250]


def set_tags(run_id: str, tags: dict[str, Any]) -> None:
    """Set string tags on a run (one batch)."""
    from mlflow.entities import RunTag

    if tags:
        client().log_batch(run_id, tags=[RunTag(k, str(v)) for k, v in tags.items()])


def log_artifact(run_id: str, path: str | Path, artifact_path: str | None = None) -> None:
    """Log a file or a folder (recursively) as artifacts of ``run_id``."""
    p = Path(path)
    c = client()
    if p.is_dir():
        c.log_artifacts(run_id, str(p), artifact_path)
    elif p.is_file():
        c.log_artifact(run_id, str(p), artifact_path)


ARTIFACTS_KEY_TAG = "selfpose.artifacts_key"
ARTIFACTS_RUN_TAG = "selfpose.artifacts_run_id"
ARTIFACTS_URI_TAG = "selfpose.artifacts_uri"
CACHED_TAG = "selfpose.cached"
NOTE_TAG = "mlflow.note.content"


def artifacts_key(paths: list[str | Path]) -> str:
    """A key of files as they are on disk now: the path, size and modification time of each
    (of each file under a folder). The files a cached step made keep their key; a step that
    ran again writes them anew, and they get a new one."""
    h = hashlib.sha256()
    for path in paths:
        p = Path(path).resolve()
        files = sorted(q for q in p.rglob("*") if q.is_file()) if p.is_dir() else [p]
        for f in files:
            st = f.stat() if f.exists() else None
            h.update(f"{f}:{st.st_size if st else -1}:{st.st_mtime_ns if st else -1};".encode())
    return h.hexdigest()


def log_step_artifacts(run_id: str, paths: list[str], cached: bool) -> str:
    """Log the files a step made into ``run_id``, once: when the step's result came from the
    cache (``cached``) and an earlier run of the experiment logged exactly these files (same
    :func:`artifacts_key`), ``run_id`` records that and links to that run's artifacts instead
    of uploading them again. Returns the id of the run that holds the artifacts."""
    paths = [str(p) for p in paths if p and Path(p).exists()]
    if not paths:
        return run_id
    key = artifacts_key(paths)
    c = client()
    if cached:
        exp = c.get_run(run_id).info.experiment_id
        hits = c.search_runs([exp], f"tags.`{ARTIFACTS_KEY_TAG}` = '{key}'", max_results=1,
                             order_by=["attributes.start_time ASC"])
        if hits and hits[0].info.run_id != run_id:
            src = hits[0].info
            set_tags(run_id, {CACHED_TAG: "true", ARTIFACTS_RUN_TAG: src.run_id, ARTIFACTS_URI_TAG: src.artifact_uri,
                              NOTE_TAG: f"Cached step: its results came from Prefect's cache, and its artifacts "
                                        f"({', '.join(Path(p).name for p in paths)}) are those of the run that made "
                                        f"them, [{src.run_id}]({run_url(src.run_id, src.experiment_id)})."})
            return src.run_id
    for p in paths:
        log_artifact(run_id, p)
    set_tags(run_id, {ARTIFACTS_KEY_TAG: key, CACHED_TAG: str(cached).lower()})
    return run_id


def log_run(run_id: str, params: dict | None = None, metrics: dict | None = None,
            artifacts: list[str] | None = None, tags: dict | None = None,
            history: dict[str, list[dict]] | None = None, end: bool = True,
            step_artifacts: list[str | None] | None = None, cached: bool = False,
            datasets: list[dict] | None = None) -> str:
    """Log params, metrics, per-epoch history (metrics with ``step`` = epoch), tags, dataset
    inputs (``{"name", "table", "context"}``, ``table`` a table reference) and artifact files
    into ``run_id``; finish the run if ``end``.

    ``artifacts`` are uploaded every time. ``step_artifacts`` are the files the step's task
    made: when its result came from the cache (``cached``) and an earlier run logged exactly
    these files, the run links to that run's artifacts instead (:func:`log_step_artifacts`)."""
    from mlflow.entities import RunTag

    steps = [(0, metrics)] if metrics else []
    for model, epochs in (history or {}).items():
        for e in epochs:
            step = int(e.get("epoch", 0)) + (1000 if e.get("stage") == "refine" else 0)
            steps.append((step, {f"{model}.{k}": v for k, v in e.items() if k not in ("epoch",)}))
    ps, ms = param_items(params or {}), metric_items(steps)
    ts = [RunTag(k, str(v)) for k, v in (tags or {}).items()]
    if len(ps) <= 100 and len(ts) <= 100 and len(ps) + len(ms) + len(ts) <= 1000:
        if ps or ms or ts:  # one batch (one database transaction) within MLflow's limits
            client().log_batch(run_id, metrics=ms, params=ps, tags=ts)
    else:
        if params:
            log_params(run_id, params)
        if steps:
            log_metric_steps(run_id, steps)
        if tags:
            set_tags(run_id, tags)
    for d in datasets or []:
        log_dataset(run_id, d["name"], d["table"]["path"], d["table"]["version"], d["context"])
    for a in artifacts or []:
        log_artifact(run_id, a)
    if step_artifacts:
        log_step_artifacts(run_id, [a for a in step_artifacts if a], cached)
    if end:
        end_run(run_id)
    return run_id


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


def run_url(run_id: str, experiment_id: str | None = None) -> str:
    """A link to the run for the MLflow UI (``mlflow ui`` on its default port for local stores)."""
    from selfpose.registry import tracking_uri

    uri = tracking_uri()
    base = uri if uri.startswith("http") else "http://127.0.0.1:5000"
    exp = experiment_id or client().get_run(run_id).info.experiment_id
    return f"{base.rstrip('/')}/#/experiments/{exp}/runs/{run_id}"
