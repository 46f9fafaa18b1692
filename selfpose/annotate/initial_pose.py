"""Stage 3, initial pose and semantic segmentation: from a pose model (a
:class:`~selfpose.annotate.protocols.PosePredictor`) or from an initial-poses file
(``--init-poses``, scene_gt.json format).

Without a predicted mask, the object mask is derived from the model at the initial pose and
the observed depth: the pixels inside the object's box whose back-projected depth point lies
within ``seg_distance_m`` of the posed model surface (the object's own lengths,
:mod:`selfpose.annotate.scale`).
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from selfpose.annotate.boxes import projected_box
from selfpose.annotate.collect import frame_rows, load_frame
from selfpose.annotate.masks import encode_mask
from selfpose.annotate.modelset import PreparedModel
from selfpose.annotate.protocols import Detection, PosePredictor
from selfpose.annotate.records import StageRecord
from selfpose.annotate.registration import ordered_map
from selfpose.annotate.scale import focal_px, resolve_by_object, resolve_lengths
from selfpose.camera import backproject_depth
from selfpose.config import AnnotateConfig
from selfpose.errors import InputError
from selfpose.geometry import invert_transform, transform_points, transform_to_list
from selfpose.io.bop import GtInstance
from selfpose.io.schemas import DETECTIONS, PREDICTIONS
from selfpose.io.store import read_table, to_table, write_table
from selfpose.metrics import box_iou

MIN_RANGE_M = 0.05  # a predicted pose nearer than this (or behind the camera) is sized as at this depth


def segment_by_model(
    depth: NDArray[np.float32],
    K: NDArray[np.float64],
    model: PreparedModel,
    T_cam_obj: NDArray[np.float64],
    box: list[float] | None,
    distance_m: float,
) -> NDArray[np.bool_]:
    """(H, W) bool mask: valid-depth pixels inside ``box`` ([x, y, w, h]) whose 3D point lies
    within ``distance_m`` of the model surface placed at ``T_cam_obj``."""
    mask = np.zeros(depth.shape, dtype=bool)
    if box is None or box[2] <= 0 or box[3] <= 0:
        return mask
    x0, y0, w, h = (int(round(v)) for v in box)
    roi = np.zeros(depth.shape, dtype=bool)
    roi[max(y0, 0) : y0 + h, max(x0, 0) : x0 + w] = True
    pts, pix = backproject_depth(depth, K, roi)
    if len(pts) == 0:
        return mask
    d, _ = model.kdtree.query(transform_points(invert_transform(T_cam_obj), pts), distance_upper_bound=distance_m)
    near = np.isfinite(d)
    mask[pix[near, 0], pix[near, 1]] = True
    return mask


def _best_box(dets: list[dict], obj_id: int, ref_box: list[float] | None) -> list[float] | None:
    """The stage-2 box of ``obj_id`` that best overlaps ``ref_box`` (or ``ref_box``)."""
    cands = [d["bbox"] for d in dets if d["obj_id"] == obj_id]
    if not cands:
        return ref_box
    if ref_box is None:
        return None
    ious = [box_iou(c, ref_box) for c in cands]
    return cands[int(np.argmax(ious))] if max(ious) > 0 else ref_box


def run_initial_pose(
    frames_path: str | Path,
    detections_path: str | Path,
    store_root: str | Path,
    cfg: AnnotateConfig,
    models: Mapping[int, PreparedModel],
    *,
    init_poses: Mapping[int, list[GtInstance]] | None = None,
    predictor: PosePredictor | None = None,
) -> StageRecord:
    """Stage 3: the predictions table (pose, confidence, box, mask as PNG bytes)."""
    t0 = time.perf_counter()
    rows_f = frame_rows(frames_path)
    dets_all = read_table(detections_path, DETECTIONS).to_pylist()
    by_frame: dict[int, list[dict]] = {}
    for d in dets_all:
        by_frame.setdefault(int(d["frame_id"]), []).append(d)
    if init_poses is None and predictor is None:
        raise InputError("--init-poses", "stage 3 needs initial poses or a trained pose model")

    cfgs = resolve_by_object(cfg, {oid: m.model.diameter_m for oid, m in models.items()},
                             ((i.obj_id, i.T_cam_obj) for insts in init_poses.values() for i in insts),
                             focal_px(rows_f)) if init_poses is not None and rows_f else {}

    def frame_predictions(r: dict) -> list[dict]:
        fid = int(r["frame_id"])
        f = load_frame(r, cfg, with_rgb=predictor is not None)
        dets = by_frame.get(fid, [])
        if init_poses is not None:
            preds = [(i.obj_id, i.T_cam_obj, 1.0, None, None) for i in init_poses.get(fid, []) if i.obj_id in models]
        else:
            rgb = f.rgb if f.rgb is not None else np.zeros((*f.depth.shape, 3), np.uint8)
            dd = [Detection(int(d["obj_id"]), list(d["bbox"]), float(d["score"])) for d in dets]
            preds = [(p.obj_id, np.asarray(p.T_cam_obj, float), float(p.confidence), p.mask, p.bbox)
                     for p in predictor.predict(rgb, f.depth, f.K, dd) if p.obj_id in models]
        out = []
        for k, (oid, T, conf, mask, box) in enumerate(preds):
            model = models[oid]
            # lengths of this object: at its scene range (given poses) or at this pose's own
            ocfg = cfgs.get(oid) or resolve_lengths(cfg, model.model.diameter_m, max(float(T[2, 3]), MIN_RANGE_M),
                                                    float(f.K[0, 0]))
            if box is None:
                proj = projected_box(model, T, f.K, r["width"], r["height"], ocfg.box_margin_px)
                box = _best_box(dets, oid, proj)
            if mask is None:
                mask = segment_by_model(f.depth, f.K, model, T, box, ocfg.seg_distance_m)
            mask = np.asarray(mask, dtype=bool)
            out.append({
                "scene_id": r["scene_id"], "frame_id": fid, "inst_id": k, "obj_id": oid,
                "T_cam_obj": transform_to_list(T), "confidence": conf,
                "bbox": [float(v) for v in box] if box is not None else [-1.0, -1.0, -1.0, -1.0],
                "mask_png": encode_mask(mask), "mask_px": int(mask.sum()),
                "mask_valid_depth_px": int((mask & (f.depth > 0)).sum()),
                "source": "init_poses" if init_poses is not None else "model",
            })
        return out

    for m in models.values():  # built here, not lazily inside the worker threads
        _ = m.kdtree
    # per frame on cfg.workers threads (a learned predictor runs its own torch threads: one at a time)
    per_frame = ordered_map(frame_predictions, rows_f, cfg.workers if predictor is None else 1)
    out = [p for preds in per_frame for p in preds]
    ref = write_table(store_root, "predictions", to_table(out, PREDICTIONS))
    return StageRecord("initial_pose", {"predictions": ref}, time.perf_counter() - t0, len(rows_f),
                       {"n_predictions": len(out)})
