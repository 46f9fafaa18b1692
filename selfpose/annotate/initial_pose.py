"""Stage 3, initial pose and semantic segmentation: from a pose model (a
:class:`~selfpose.annotate.protocols.PosePredictor`) or from an initial-poses file
(``--init-poses``, scene_gt.json format).

Without a predicted mask, the object mask is derived from the model at the initial pose and
the observed depth: the pixels inside the object's box whose back-projected depth point lies
within ``seg_distance_m`` of the posed model surface (the object's own lengths,
:mod:`selfpose.annotate.scale`), less the points of the surface it stands on: the dominant
plane of the depth around the object (RANSAC, a band of ``support_plane_sigmas`` depth-noise
sigmas), when that plane is wider than the object. A small object's segmentation distance
otherwise takes in the table around its base, and ICP then fits the table.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from selfpose.annotate.boxes import projected_box
from selfpose.annotate.collect import Frame, frame_rows, load_frame
from selfpose.annotate.masks import encode_mask
from selfpose.annotate.modelset import PreparedModel
from selfpose.annotate.protocols import Detection, PosePredictor
from selfpose.annotate.records import StageRecord
from selfpose.annotate.registration import ordered_map
from selfpose.annotate.scale import depth_sigma_m, focal_px, resolve_by_object, resolve_lengths
from selfpose.camera import backproject_depth
from selfpose.config import AnnotateConfig
from selfpose.errors import InputError
from selfpose.geometry import invert_transform, transform_points, transform_to_list
from selfpose.io.bop import GtInstance
from selfpose.io.schemas import DETECTIONS, PREDICTIONS
from selfpose.io.store import read_table, to_table, write_table
from selfpose.metrics import box_iou

PREDICT_FRAMES_AT_ONCE = 8
"""Frames stage 3 hands a learned predictor at once (its crops batched: on CPU a batch costs far
less per crop than one crop alone)."""
MIN_RANGE_M = 0.05  # a predicted pose nearer than this (or behind the camera) is sized as at this depth


PLANE_REGION_GROWTH = 0.5  # the support plane is fitted in the box grown by this share of its size per side
PLANE_MIN_EXTENT = 1.5  # a plane wider than this many object diameters is a support, not a face of the object
PLANE_ITERATIONS = 200  # RANSAC hypotheses
PLANE_SAMPLE_POINTS = 4000  # hypotheses are scored on at most this many points (seeded subsample)


def _box_roi(shape: tuple[int, ...], box: list[float], grow: float = 0.0) -> NDArray[np.bool_]:
    """(H, W) bool: the pixels of ``box`` ([x, y, w, h]) grown by ``grow`` x its size per side."""
    x0, y0, w, h = (int(round(v)) for v in box)
    gx, gy = int(round(grow * w)), int(round(grow * h))
    x0, y0, x1, y1 = x0 - gx, y0 - gy, x0 + w + gx, y0 + h + gy
    roi = np.zeros(shape[:2], dtype=bool)
    roi[max(y0, 0) : max(y1, 0), max(x0, 0) : max(x1, 0)] = True
    return roi


def dominant_plane(points: NDArray[np.float64], distance_m: float, seed: int = 0,
                   iterations: int = PLANE_ITERATIONS) -> NDArray[np.bool_]:
    """(N,) bool inliers of the plane with most of the (N, 3) ``points`` (metres) within
    ``distance_m``: RANSAC over 3-point hypotheses scored on a seeded subsample, then the
    plane refitted (least squares) to its inliers. Seeded numpy, so deterministic on the
    annotation's worker threads (Open3D's ``segment_plane`` draws from one global generator)."""
    n = len(points)
    if n < 3:
        return np.zeros(n, dtype=bool)
    rng = np.random.default_rng(seed)
    sample = points[rng.choice(n, PLANE_SAMPLE_POINTS, replace=False)] if n > PLANE_SAMPLE_POINTS else points
    tri = sample[rng.integers(0, len(sample), (iterations, 3))]
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(normals, axis=1)
    ok = norm > 1e-12
    if not ok.any():
        return np.zeros(n, dtype=bool)
    normals, tri = normals[ok] / norm[ok, None], tri[ok]
    offsets = -np.einsum("hd,hd->h", normals, tri[:, 0])
    scores = (np.abs(sample @ normals.T + offsets) < distance_m).sum(0)
    best = int(np.argmax(scores))
    inl = np.abs(points @ normals[best] + offsets[best]) < distance_m
    if inl.sum() >= 3:  # refit: the plane through the inliers' centroid, normal = least-variance axis
        c = points[inl].mean(0)
        normal = np.linalg.svd(points[inl] - c, full_matrices=False)[2][-1]
        inl = np.abs((points - c) @ normal) < distance_m
    return inl


def support_plane_pixels(depth: NDArray[np.float32], K: NDArray[np.float64], box: list[float],
                         distance_m: float, diameter_m: float) -> NDArray[np.bool_]:
    """(H, W) bool: the pixels on the surface the object stands on. The dominant plane of the
    depth points in ``box`` ([x, y, w, h]) grown by :data:`PLANE_REGION_GROWTH` per side
    (:func:`dominant_plane`, inlier band ``distance_m``), kept only when its inliers span more
    than :data:`PLANE_MIN_EXTENT` x ``diameter_m`` (a face of the object cannot); none else."""
    pts, pix = backproject_depth(depth, K, _box_roi(depth.shape, box, PLANE_REGION_GROWTH))
    out = np.zeros(depth.shape, dtype=bool)
    inl = dominant_plane(pts, distance_m)
    if inl.sum() < 3 or np.linalg.norm(pts[inl].max(0) - pts[inl].min(0)) <= PLANE_MIN_EXTENT * diameter_m:
        return out
    out[pix[inl, 0], pix[inl, 1]] = True
    return out


def support_band_m(cfg: AnnotateConfig, range_m: float) -> float | None:
    """The support plane's inlier band (metres) at depth ``range_m``: ``support_plane_sigmas``
    x the depth noise sigma there (None when the config keeps the plane)."""
    if cfg.support_plane_sigmas is None:
        return None
    return cfg.support_plane_sigmas * depth_sigma_m(max(range_m, MIN_RANGE_M), cfg.depth_noise)


def segment_by_model(
    depth: NDArray[np.float32],
    K: NDArray[np.float64],
    model: PreparedModel,
    T_cam_obj: NDArray[np.float64],
    box: list[float] | None,
    distance_m: float,
    plane_distance_m: float | None = None,
) -> NDArray[np.bool_]:
    """(H, W) bool mask: valid-depth pixels inside ``box`` ([x, y, w, h]) whose 3D point lies
    within ``distance_m`` of the model surface placed at ``T_cam_obj``; with
    ``plane_distance_m`` (metres), less the pixels of the support plane around the object
    (:func:`support_plane_pixels` with that inlier band)."""
    mask = np.zeros(depth.shape, dtype=bool)
    if box is None or box[2] <= 0 or box[3] <= 0:
        return mask
    roi = _box_roi(depth.shape, box)
    if plane_distance_m is not None:
        roi &= ~support_plane_pixels(depth, K, box, plane_distance_m, model.model.diameter_m)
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


def predicted_frames(rows_f: list[dict], by_frame: Mapping[int, list[dict]], every: int) -> list[dict]:
    """The frame rows stage 3 runs the pose model on: of the frames with a stage-2 box, in
    frame order, the first and every ``every``-th after it. Raises ValueError for
    ``every`` < 1."""
    if every < 1:
        raise ValueError(f"every must be at least 1, got {every}")
    boxed = [r for r in sorted(rows_f, key=lambda r: int(r["frame_id"])) if by_frame.get(int(r["frame_id"]))]
    return boxed[::every]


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

    def predictor_input(r: dict) -> tuple:
        """A frame row's (rgb, depth, K, stage-2 detections) for the predictor, and the frame."""
        f = load_frame(r, cfg, with_rgb=True)
        rgb = f.rgb if f.rgb is not None else np.zeros((*f.depth.shape, 3), np.uint8)
        dd = [Detection(int(d["obj_id"]), list(d["bbox"]), float(d["score"])) for d in by_frame.get(f.frame_id, [])]
        return (rgb, f.depth, f.K, dd), f

    def predicted_rows(rows: list[dict]) -> list[list[dict]]:
        """The learned predictor on ``rows``, all at once when it takes several frames."""
        inputs = [predictor_input(r) for r in rows]
        if hasattr(predictor, "predict_frames"):
            hyps = predictor.predict_frames([x for x, _ in inputs])
        else:
            hyps = [predictor.predict(*x) for x, _ in inputs]
        return [frame_predictions(r, f, [(p.obj_id, np.asarray(p.T_cam_obj, float), float(p.confidence), p.mask,
                                           p.bbox) for p in hs if p.obj_id in models])
                for r, (_, f), hs in zip(rows, inputs, hyps, strict=True)]

    def given_rows(r: dict) -> list[dict]:
        fid = int(r["frame_id"])
        preds = [(i.obj_id, i.T_cam_obj, 1.0, None, None) for i in init_poses.get(fid, []) if i.obj_id in models]
        return frame_predictions(r, load_frame(r, cfg, with_rgb=False), preds)

    def frame_predictions(r: dict, f: Frame, preds: list[tuple]) -> list[dict]:
        """The predictions rows of frame row ``r`` (loaded: ``f``) from its hypotheses ``preds``,
        (obj_id, T_cam_obj, confidence, mask or None, box or None) each."""
        fid = int(r["frame_id"])
        dets = by_frame.get(fid, [])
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
                mask = segment_by_model(f.depth, f.K, model, T, box, ocfg.seg_distance_m,
                                        support_band_m(cfg, float(T[2, 3])))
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

    todo = predicted_frames(rows_f, by_frame, cfg.predict_every) if predictor is not None else rows_f
    for m in models.values():  # built here, not lazily inside the worker threads
        _ = m.kdtree
    if init_poses is not None:  # per frame on cfg.workers threads
        per_frame = ordered_map(given_rows, todo, cfg.workers)
    else:  # a learned predictor runs its own torch threads: one group of frames at a time
        n = PREDICT_FRAMES_AT_ONCE
        per_frame = [rows for k in range(0, len(todo), n) for rows in predicted_rows(todo[k:k + n])]
    out = [p for preds in per_frame for p in preds]
    ref = write_table(store_root, "predictions", to_table(out, PREDICTIONS))
    return StageRecord("initial_pose", {"predictions": ref}, time.perf_counter() - t0, len(rows_f),
                       {"n_predictions": len(out), "n_frames_predicted": len(todo)})
