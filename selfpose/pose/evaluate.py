"""Evaluation of the learned models with the fixed metrics (docs/architecture.md §6) and the
paper's plots: accuracy-threshold curves (Fig. 6) and loss curves (Fig. 4).

A GT instance with no prediction of its object counts as missed (error = inf, which
ADD < 2 cm and AUC treat as a failure).
"""

from __future__ import annotations

import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from selfpose import metrics
from selfpose.io.files import atomic_write_bytes, atomic_write_json
from selfpose.io.models import ObjectModel, load_models
from selfpose.pose.data import Frame, read_bop_frames
from selfpose.pose.inference import PoseEstimator

if TYPE_CHECKING:
    from selfpose.config import AnnotateConfig
    from selfpose.pose.depth_refine import DepthRefiner


def summarise_errors(errors: Sequence[float]) -> dict[str, float]:
    """n, share < 2 cm (0-1), VOCap AUC (0-100), mean and median of the finite errors (m)."""
    e = np.asarray(errors, dtype=np.float64)
    fin = e[np.isfinite(e)]
    return {
        "n": int(e.size),
        "acc_2cm": metrics.accuracy_below(e),
        "auc": metrics.vocap_auc(e),
        "mean_m": float(fin.mean()) if fin.size else float("inf"),
        "median_m": float(np.median(fin)) if fin.size else float("inf"),
        "missed": int((~np.isfinite(e)).sum()),
    }


@dataclass
class PoseEvalResult:
    """Per-instance records (scene_id, frame_id, obj_id, error_m (ADD or ADD-S, inf if missed),
    metric, rot_err_deg, trans_err_m, confidence, box_iou; with a depth refiner also
    error_icp_m and icp_reason) and the summary of the errors."""

    records: list[dict[str, Any]] = field(default_factory=list)
    seconds_per_frame: float = 0.0

    @property
    def errors(self) -> np.ndarray:
        """(n,) ADD(-S) of the network's poses, metres (inf: missed)."""
        return np.array([r["error_m"] for r in self.records], dtype=np.float64)

    @property
    def errors_icp(self) -> np.ndarray | None:
        """(n,) ADD(-S) after depth ICP refinement, metres; None without a depth refiner."""
        if not self.records or "error_icp_m" not in self.records[0]:
            return None
        return np.array([r["error_icp_m"] for r in self.records], dtype=np.float64)

    def summary(self) -> dict[str, Any]:
        """Summary of the network's errors; with a depth refiner also ``icp_*`` figures."""
        s: dict[str, Any] = summarise_errors(self.errors)
        if (e_icp := self.errors_icp) is not None:
            s.update({f"icp_{k}": v for k, v in summarise_errors(e_icp).items() if k != "n"})
            s["icp_kept_network_pose"] = sum(bool(r.get("icp_reason")) for r in self.records)
        ious = [r["box_iou"] for r in self.records]
        s["mean_box_iou"] = float(np.mean(ious)) if ious else 0.0
        s["seconds_per_frame"] = self.seconds_per_frame
        s["metric"] = sorted({r["metric"] for r in self.records})
        return s


def evaluate_pose(
    estimator: PoseEstimator,
    frames: Iterable[Frame],
    models: dict[int, ObjectModel],
    use_gt_boxes: bool = False,
    refine: bool = True,
    n_model_points: int = 1000,
    use_gt_masks: bool = False,
    depth_refiner: DepthRefiner | None = None,
    min_visib_fract: float = metrics.MIN_TARGET_VISIB_FRACT,
) -> PoseEvalResult:
    """Run the estimator on every frame (detector boxes, or GT visible boxes with
    ``use_gt_boxes``; ``use_gt_masks`` also hands the GT visible masks to the baseline, an
    oracle segmentation in place of its own)
    and score each GT instance of the estimator's objects: ADD, or ADD-S for symmetric
    models, on ``n_model_points`` surface points. With ``depth_refiner`` each prediction
    is also ICP-refined on the depth and scored again (``error_icp_m``).

    The instances scored are BOP's evaluation targets: visible in the frame (a non-empty
    visible box) and, where ``scene_gt_info`` gave it, at least ``min_visib_fract`` of the
    projected model visible (BOP's 0.1). A frame with a target counts whatever the
    estimator returns: a target it finds nothing for is a miss (error inf)."""
    if not 0.0 <= min_visib_fract <= 1.0:
        raise ValueError(f"min_visib_fract must be in [0, 1], got {min_visib_fract}")
    pts = {o: m.sample_points(n_model_points, seed=123) for o, m in models.items()}
    res = PoseEvalResult()
    n_frames, t_total = 0, 0.0
    for f in frames:
        insts = [i for i in f.instances if i.obj_id in estimator.obj_ids and i.box[2] > 0
                 and (i.visib_fract is None or i.visib_fract >= min_visib_fract)]
        if not insts:
            continue
        boxes = [(i.obj_id, i.box) for i in insts] if use_gt_boxes or use_gt_masks else None
        masks = [i.mask_visib for i in insts] if use_gt_masks else None
        t0 = time.perf_counter()
        preds = estimator.predict(f.rgb, f.depth_m, f.K, boxes=boxes, refine=refine, masks=masks)
        t_total += time.perf_counter() - t0
        n_frames += 1
        used: set[int] = set()
        for inst in insts:
            cand = [(k, p) for k, p in enumerate(preds) if p.obj_id == inst.obj_id and k not in used]
            sym = models[inst.obj_id].symmetric
            rec = {"scene_id": f.scene_id, "frame_id": int(f.frame_id), "obj_id": int(inst.obj_id),
                   "metric": "ADD-S" if sym else "ADD"}
            if not cand:
                rec.update(error_m=float("inf"), rot_err_deg=float("nan"), trans_err_m=float("nan"),
                           confidence=0.0, box_iou=0.0)
            else:
                k, p = max(cand, key=lambda kp: metrics.box_iou(kp[1].bbox, inst.box) + 1e-3 * kp[1].score)
                used.add(k)
                rec.update(error_m=metrics.pose_error(p.T_cam_obj, inst.T_cam_obj, pts[inst.obj_id], sym),
                           rot_err_deg=metrics.rotation_error_deg(p.T_cam_obj, inst.T_cam_obj),
                           trans_err_m=metrics.translation_error(p.T_cam_obj, inst.T_cam_obj),
                           confidence=p.confidence, box_iou=metrics.box_iou(p.bbox, inst.box))
            if depth_refiner is not None:
                if cand:
                    q, why = depth_refiner.refine(p, f.depth_m, f.K)
                    rec.update(error_icp_m=metrics.pose_error(q.T_cam_obj, inst.T_cam_obj, pts[inst.obj_id], sym),
                               icp_reason=why)
                else:
                    rec.update(error_icp_m=float("inf"), icp_reason="missed")
            res.records.append(rec)
    res.seconds_per_frame = t_total / max(n_frames, 1)
    return res


def evaluate_detection(estimator: PoseEstimator, frames: Iterable[Frame], min_visible_px: int = 30) -> dict[str, float]:
    """Box AP50 and mean best IoU per GT visible box of the estimator's detector (full-frame pixels)."""
    from selfpose.pose.detector import average_precision

    dets, gts = [], []
    for f in frames:
        dets.append(estimator.detect(f.rgb))
        keep = [i for i in f.instances if i.obj_id in estimator.obj_ids and int(i.mask_visib.sum()) >= min_visible_px]
        gts.append((np.array([i.box for i in keep], float).reshape(-1, 4),
                    np.array([estimator.detector.obj_ids.index(i.obj_id) for i in keep], int)))
    ap50, miou = average_precision(dets, gts, len(estimator.detector.obj_ids))
    return {"ap50": ap50, "mean_iou": miou, "n_frames": len(gts)}


def _png(fig: Any, path: Path) -> Path:
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    return atomic_write_bytes(path, buf.getvalue())


def plot_accuracy_curves(curves: dict[str, Sequence[float]], path: str | Path, title: str = "") -> Path:
    """Accuracy vs ADD(-S) threshold 0-10 cm for each labelled error list (paper Fig. 6), PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 4))
    for label, errs in curves.items():
        thr, acc = metrics.accuracy_threshold_curve(errs)
        ax.plot(thr * 100, acc * 100, label=f"{label} (AUC {metrics.vocap_auc(errs):.1f})")
    ax.axvline(2.0, color="grey", lw=0.8, ls="--")
    ax.set_xlabel("ADD(-S) threshold (cm)")
    ax.set_ylabel("accuracy (%)")
    ax.set_xlim(0, 10)
    ax.set_ylim(0, 100)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    ax.set_title(title or "accuracy-threshold curve")
    out = _png(fig, Path(path))
    plt.close(fig)
    return out


def plot_loss_curves(histories: dict[str, list[dict[str, Any]]], path: str | Path) -> Path:
    """Training loss per epoch for each stage of each labelled run, and validation ADD (paper Fig. 4), PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a1, a2) = plt.subplots(1, 2, figsize=(9, 3.6))
    for label, hist in histories.items():
        for stage in ("predict", "refine", "detect"):
            h = [r for r in hist if r["stage"] == stage]
            if not h:
                continue
            x = np.arange(len(h))
            a1.plot(x, [r["train_loss"] for r in h], marker=".", label=f"{label} {stage}")
            key = "add_refined" if stage == "refine" else "add_init"
            vals = [r["metrics"].get(key) for r in h]
            if stage != "detect" and all(v is not None for v in vals):
                a2.plot(x, np.asarray(vals) * 100, marker=".", label=f"{label} {stage}")
    a1.set_xlabel("epoch")
    a1.set_ylabel("training loss")
    a1.set_yscale("log")
    a1.grid(alpha=0.3)
    a1.legend(fontsize=7)
    a2.set_xlabel("epoch")
    a2.set_ylabel("validation mean ADD (cm)")
    a2.grid(alpha=0.3)
    a2.legend(fontsize=7)
    out = _png(fig, Path(path))
    plt.close(fig)
    return out


def write_evaluation(out_dir: str | Path, results: dict[str, PoseEvalResult], extra: dict[str, Any] | None = None,
                     histories: dict[str, list[dict[str, Any]]] | None = None) -> Path:
    """Write ``metrics.json`` (summaries, per-instance records, ``extra``), ``accuracy_curve.png``
    and, given histories, ``loss_curve.png`` into ``out_dir``; returns the JSON path."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    payload = {"summary": {k: r.summary() for k, r in results.items()},
               "records": {k: r.records for k, r in results.items()}, **(extra or {})}
    path = atomic_write_json(out_dir / "metrics.json", _jsonable(payload))
    curves = {k: r.errors for k, r in results.items()}
    curves |= {f"{k} + depth ICP": r.errors_icp for k, r in results.items() if r.errors_icp is not None}
    plot_accuracy_curves(curves, out_dir / "accuracy_curve.png")
    if histories:
        plot_loss_curves(histories, out_dir / "loss_curve.png")
    return path


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, float | np.floating):
        v = float(x)
        return v if np.isfinite(v) else ("inf" if v > 0 else "-inf") if not np.isnan(v) else None
    if isinstance(x, np.integer):
        return int(x)
    return x


def evaluate_checkpoint(
    pose_checkpoint: str | Path,
    detector_checkpoint: str | Path | None,
    dataset_dir: str | Path,
    scenes: list[str],
    out_dir: str | Path,
    max_frames: int | None = None,
    use_gt_boxes: bool = False,
    depth_icp: AnnotateConfig | None = None,
) -> dict:
    """ADD(-S), < 2 cm and AUC of a pose checkpoint (with its detector's boxes, or the
    labelled visible boxes when there is no detector) on ``scenes`` of ``dataset_dir``.
    With ``depth_icp`` (the ICP settings) the poses are also refined by depth ICP and
    scored again: ``icp_auc``, ``icp_acc_2cm``, ... beside the network's figures.

    Writes ``out_dir/metrics.json`` and ``accuracy_curve.png``; returns the summary
    (``n``, ``acc_2cm`` 0-1, ``auc`` 0-100, ...) with ``metrics_path``, ``curve_path``,
    ``boxes`` and, with a detector, ``detection`` (AP50, mean IoU)."""
    est = PoseEstimator.load(pose_checkpoint, detector_checkpoint)
    use_gt = use_gt_boxes or est.detector is None
    models = load_models(Path(dataset_dir) / "models")
    frames = list(read_bop_frames(dataset_dir, scenes, max_frames))
    refiner = None
    if depth_icp is not None:
        from selfpose.pose.depth_refine import DepthRefiner

        refiner = DepthRefiner.from_models_dir(Path(dataset_dir) / "models", depth_icp)
    res = evaluate_pose(est, frames, models, use_gt_boxes=use_gt, depth_refiner=refiner)
    extra = {"checkpoint": str(pose_checkpoint), "scenes": scenes, "boxes": "gt" if use_gt else "detector",
             "kind": est.system.kind}
    if est.detector is not None:
        extra["detection"] = evaluate_detection(est, frames)
    path = write_evaluation(out_dir, {est.system.kind: res}, extra, {est.system.kind: est.meta.get("history", [])})
    summary = dict(res.summary())
    summary.update(metrics_path=str(path), curve_path=str(Path(out_dir) / "accuracy_curve.png"),
                   boxes=extra["boxes"], detection=extra.get("detection"), n_frames=len(frames),
                   kind=est.system.kind)
    return summary
