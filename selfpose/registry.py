"""MLflow model registry helpers: checkpoints as state_dict artifacts, versions, the
``champion`` alias and the promotion decision.

Tracking and registry live where ``MLFLOW_TRACKING_URI`` says (default: the SQLite
store ``sqlite:///mlflow.db`` in the working directory). Run ids are always passed
explicitly: MLflow's active run is thread-local and Prefect tasks run in threads.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

CHAMPION = "champion"
DEFAULT_TRACKING_URI = "sqlite:///mlflow.db"
STATE_DICT_FILE = "state_dict.pth"  # the file name mlflow.pytorch.log_state_dict gives a state_dict


def tracking_uri() -> str:
    """The tracking URI in force: ``MLFLOW_TRACKING_URI`` or the local SQLite default."""
    return os.environ.get("MLFLOW_TRACKING_URI", DEFAULT_TRACKING_URI)


def client_modules() -> list[str]:
    """The MLflow modules a :func:`client` on :func:`tracking_uri` loads (for importing them
    up front): MLflow, and the SQLAlchemy stores for a database URI."""
    scheme = tracking_uri().split(":", 1)[0].split("+", 1)[0]
    db = scheme in ("sqlite", "postgresql", "mysql", "mssql")
    return ["mlflow"] + (["mlflow.store.tracking.sqlalchemy_store", "mlflow.store.model_registry.sqlalchemy_store"]
                         if db else [])


def client():
    """An :class:`mlflow.MlflowClient` on :func:`tracking_uri` (imported lazily: MLflow is slow to import)."""
    import mlflow
    from mlflow import MlflowClient

    uri = tracking_uri()
    mlflow.set_tracking_uri(uri)
    return MlflowClient(tracking_uri=uri, registry_uri=uri)


def model_name(kind: str, obj_ids: list[int] | tuple[int, ...]) -> str:
    """Registered model name for a model kind (``detector``, ``pose``, ``baseline``) and the
    objects it knows, e.g. ``selfpose-pose-obj000001``."""
    ids = "-".join(f"{i:06d}" for i in sorted(obj_ids))
    return f"selfpose-{kind}-obj{ids}"


def log_checkpoint(run_id: str, checkpoint: dict[str, Any], artifact_path: str) -> str:
    """Log a checkpoint dict (``state_dict`` plus config and data hashes) into run ``run_id``
    as an MLflow state_dict artifact (``ARTIFACT_PATH/state_dict.pth``, the layout of
    ``mlflow.pytorch.log_state_dict``), without touching the thread's active run.
    Returns its ``runs:/`` URI."""
    import tempfile

    import torch

    c = client()
    with tempfile.TemporaryDirectory() as tmp:
        torch.save(checkpoint, Path(tmp) / STATE_DICT_FILE)
        c.log_artifacts(run_id, tmp, artifact_path)
    return f"runs:/{run_id}/{artifact_path}"


def download_checkpoint(source: str, dst: str | Path) -> Path:
    """Write the checkpoint file logged by :func:`log_checkpoint` at ``source`` (a version's
    source, ``runs:/`` or ``models:/``) to ``dst`` as it is, without loading it (no torch).

    The file is replaced only when its bytes differ, so a file that already holds this
    checkpoint keeps its content digest (and the caches keyed on it)."""
    import tempfile

    from selfpose.io.files import atomic_write_bytes, file_digest

    dst = Path(dst)
    with tempfile.TemporaryDirectory() as tmp:
        src = download_source(source, tmp) / STATE_DICT_FILE
        if not (dst.is_file() and file_digest(dst) == file_digest(src)):
            atomic_write_bytes(dst, src.read_bytes())
    return dst


def load_checkpoint(uri: str) -> dict[str, Any]:
    """Load a checkpoint dict logged by :func:`log_checkpoint` from a ``runs:/`` or
    ``models:/`` URI (or a model version's source)."""
    import mlflow.pytorch

    client()
    return mlflow.pytorch.load_state_dict(uri, map_location="cpu")


@dataclass(frozen=True)
class ModelVersionRef:
    """A registered model version: name, version number, source URI, run id."""

    name: str
    version: int
    source: str
    run_id: str | None


def register_version(name: str, source: str, run_id: str, tags: dict[str, str] | None = None) -> ModelVersionRef:
    """Register ``source`` (a ``runs:/RUN/PATH`` URI) as a new version of ``name``."""
    from mlflow.exceptions import MlflowException

    c = client()
    try:
        c.create_registered_model(name)
    except MlflowException as err:
        if "already exists" not in str(err).lower() and "RESOURCE_ALREADY_EXISTS" not in str(err):
            raise
    mv = c.create_model_version(name, source=source, run_id=run_id, tags=tags or {})
    return ModelVersionRef(name=name, version=int(mv.version), source=mv.source, run_id=mv.run_id)


def get_alias(name: str, alias: str = CHAMPION) -> ModelVersionRef | None:
    """The version of ``name`` that ``alias`` points at, or None if either is missing."""
    from mlflow.exceptions import MlflowException

    c = client()
    try:
        mv = c.get_model_version_by_alias(name, alias)
    except MlflowException:
        return None
    return ModelVersionRef(name=name, version=int(mv.version), source=mv.source, run_id=mv.run_id)


def set_alias(name: str, version: int, alias: str = CHAMPION) -> None:
    """Point ``alias`` of ``name`` at ``version``."""
    client().set_registered_model_alias(name, alias, str(version))


def tag_version(ref: ModelVersionRef, tags: dict[str, str]) -> None:
    """Set tags on a model version (e.g. the promotion decision and its reason)."""
    c = client()
    for k, v in tags.items():
        c.set_model_version_tag(ref.name, str(ref.version), k, v)


@dataclass(frozen=True)
class PromotionDecision:
    """Whether a candidate replaces the champion, and why (one sentence)."""

    promote: bool
    reason: str


def decide_promotion(champion_auc: float | None, candidate_auc: float, min_gain: float = 0.0) -> PromotionDecision:
    """Promote only if the candidate's test AUC beats the champion's by more than ``min_gain``.

    With no champion yet, the candidate is promoted. NaN candidates never are.
    """
    if candidate_auc != candidate_auc:  # NaN
        return PromotionDecision(False, "candidate AUC is NaN")
    if champion_auc is None:
        return PromotionDecision(True, f"no champion yet; candidate AUC {candidate_auc:.2f}")
    gain = candidate_auc - champion_auc
    if gain > min_gain:
        return PromotionDecision(
            True, f"test AUC improved {champion_auc:.2f} -> {candidate_auc:.2f} (+{gain:.2f} > {min_gain:.2f})"
        )
    return PromotionDecision(
        False, f"test AUC did not improve enough: {champion_auc:.2f} -> {candidate_auc:.2f} ({gain:+.2f} <= {min_gain:.2f})"
    )


def download_source(source: str, dst: str | Path | None = None) -> Path:
    """Download a version's artifact folder locally; returns the local path."""
    import mlflow.artifacts

    client()
    return Path(mlflow.artifacts.download_artifacts(artifact_uri=source, dst_path=None if dst is None else str(dst)))


def find_version_by_tag(name: str, key: str, value: str) -> ModelVersionRef | None:
    """The newest version of ``name`` with tag ``key`` = ``value``, or None."""
    from mlflow.exceptions import MlflowException

    c = client()
    try:
        versions = c.search_model_versions(f"name = '{name}'")
    except MlflowException:
        return None
    hits = [v for v in versions if (v.tags or {}).get(key) == value]
    if not hits:
        return None
    v = max(hits, key=lambda v: int(v.version))
    return ModelVersionRef(name=name, version=int(v.version), source=v.source, run_id=v.run_id)
