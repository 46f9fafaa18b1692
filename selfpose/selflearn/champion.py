"""The registered models a round starts from: download the ``champion`` (or any alias)
detector and 6DPoseCNN of a set of objects from the MLflow registry."""

from __future__ import annotations

import json
from pathlib import Path

from selfpose import registry
from selfpose.errors import InputError
from selfpose.io.files import atomic_write_json, file_digest


def fetch_models(obj_ids: list[int], alias: str, download_dir: Path) -> dict:
    """Write the ``alias`` versions of ``selfpose-pose-obj..`` and ``selfpose-detector-obj..``
    to ``download_dir/{pose,detector}.pt``; returns paths and versions.

    Raises InputError naming the registry when the pose model has no such alias (run
    ``selfpose bootstrap`` first)."""
    out: dict = {"alias": alias}
    download_dir.mkdir(parents=True, exist_ok=True)
    for kind in ("pose", "detector"):
        name = registry.model_name(kind, obj_ids)
        ref = registry.get_alias(name, alias)
        if ref is None:
            if kind == "detector":
                out.update(detector_checkpoint=None, detector_version=None)
                continue
            raise InputError(
                registry.tracking_uri(),
                f"no '{alias}' version of registered model {name}: run `selfpose bootstrap` for these objects first",
            )
        path = download_version(ref, download_dir / f"{kind}.pt")
        out[f"{kind}_checkpoint"] = str(path)
        out[f"{kind}_version"] = ref.version
        out[f"{kind}_name"] = name
    return out


def download_version(ref: registry.ModelVersionRef, dst: Path) -> Path:
    """The checkpoint of registered version ``ref`` at ``dst``, downloaded only when ``dst``
    does not hold it yet: a registered version is immutable, so ``dst`` plus a note of the
    version and the file's digest (``dst.version.json``) is a cache of it."""
    note = dst.with_suffix(".version.json")
    key = {"name": ref.name, "version": ref.version, "source": ref.source}
    if dst.is_file() and note.is_file():
        try:
            kept = json.loads(note.read_text())
        except ValueError:
            kept = {}
        if kept.get("version_of") == key and kept.get("digest") == file_digest(dst):
            return dst
    path = registry.download_checkpoint(ref.source, dst)
    atomic_write_json(note, {"version_of": key, "digest": file_digest(path)})
    return path


class LearnedAnnotator:
    """The trained detector + 6DPoseCNN as annotation stages 2 and 3
    (:class:`selfpose.annotate.protocols.BoxDetector` and ``PosePredictor``).

    Stage 2 takes the detector's boxes; stage 3 crops each of them and predicts the pose,
    confidence and the segmentation mask with the pose network and its refiner."""

    def __init__(self, pose_checkpoint: str | Path, detector_checkpoint: str | Path | None = None) -> None:
        from selfpose.pose.inference import PoseEstimator

        self.estimator = PoseEstimator.load(pose_checkpoint, detector_checkpoint)

    def detect(self, rgb, depth_m, K):  # noqa: ANN001 - the protocol documents the arrays
        """Detector boxes of one frame, as annotation detections."""
        from selfpose.annotate.protocols import Detection

        return [Detection(d.obj_id, [float(v) for v in d.bbox], float(d.score)) for d in self.estimator.detect(rgb)]

    def predict(self, rgb, depth_m, K, detections=()):  # noqa: ANN001
        """Pose, confidence, mask and box per detection (the detector runs if none are given)."""
        return self.predict_frames([(rgb, depth_m, K, detections)])[0]

    def predict_frames(self, frames):  # noqa: ANN001
        """:meth:`predict` for several frames, ``(rgb, depth_m, K, detections)`` each, their
        crops batched through the network (:meth:`PoseEstimator.predict_frames`)."""
        from selfpose.annotate.protocols import PoseHypothesis

        jobs = [(rgb, depth_m, K, [(d.obj_id, list(d.bbox)) for d in dets] if dets else None, None)
                for rgb, depth_m, K, dets in frames]
        return [[PoseHypothesis(p.obj_id, p.T_cam_obj, float(p.confidence) * float(p.score), p.mask, list(p.bbox))
                 for p in preds] for preds in self.estimator.predict_frames(jobs)]
