"""Evaluation of a trained model on labelled BOP scenes (the round's before/after steps)."""

from __future__ import annotations

from pathlib import Path

from selfpose.io.models import load_models
from selfpose.pose.data import read_bop_frames
from selfpose.pose.evaluate import evaluate_detection, evaluate_pose, write_evaluation
from selfpose.pose.inference import PoseEstimator


def evaluate_checkpoint(
    pose_checkpoint: str | Path,
    detector_checkpoint: str | Path | None,
    dataset_dir: str | Path,
    scenes: list[str],
    out_dir: str | Path,
    max_frames: int | None = None,
) -> dict:
    """ADD(-S), < 2 cm and AUC of a pose checkpoint (with its detector's boxes, or the
    labelled visible boxes when there is no detector) on ``scenes`` of ``dataset_dir``.

    Writes ``out_dir/metrics.json`` and ``accuracy_curve.png``; returns the summary
    (``n``, ``acc_2cm`` 0-1, ``auc`` 0-100, ...) with ``metrics_path``, ``curve_path``,
    ``boxes`` and, with a detector, ``detection`` (AP50, mean IoU)."""
    est = PoseEstimator.load(pose_checkpoint, detector_checkpoint)
    use_gt = est.detector is None
    models = load_models(Path(dataset_dir) / "models")
    frames = list(read_bop_frames(dataset_dir, scenes, max_frames))
    res = evaluate_pose(est, frames, models, use_gt_boxes=use_gt)
    extra = {"checkpoint": str(pose_checkpoint), "scenes": scenes, "boxes": "gt" if use_gt else "detector",
             "kind": est.system.kind}
    if est.detector is not None:
        extra["detection"] = evaluate_detection(est, frames)
    path = write_evaluation(out_dir, {est.system.kind: res}, extra)
    summary = dict(res.summary())
    summary.update(metrics_path=str(path), curve_path=str(Path(out_dir) / "accuracy_curve.png"),
                   boxes=extra["boxes"], detection=extra.get("detection"), n_frames=len(frames))
    return summary
