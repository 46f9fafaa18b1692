"""Stage 5, local ICP optimisation (Eq. 1): each selected view's segmented depth points are
registered to the object model, starting from the initial pose.

Source: the view's segmented points (camera frame, voxel-downsampled); target: points
sampled on the model with its exact normals (object frame), so the point-to-plane error
uses good normals everywhere. Multi-scale (shrinking correspondence distance) with a Tukey
robust kernel (Open3D). The estimate is ``T_cam_obj = inv(T_obj_cam)``.

Open3D rebuilds the target's KD-tree on every call, so the ICP target is a subset of the
model samples (``icp_target_points``, exact normals); the fitness / RMSE gates are measured
against all samples. Frames are processed on ``cfg.workers`` threads with single-threaded
Open3D calls (deterministic, see :func:`~selfpose.annotate.registration.ordered_map`).
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import open3d as o3d
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from selfpose.annotate.collect import frame_rows, load_frame
from selfpose.annotate.masks import decode_mask
from selfpose.annotate.modelset import PreparedModel
from selfpose.annotate.records import StageRecord
from selfpose.annotate.registration import open3d_single_threaded, ordered_map
from selfpose.annotate.scale import resolve_for_rows
from selfpose.camera import backproject_depth
from selfpose.config import AnnotateConfig
from selfpose.geometry import invert_transform, transform_from_list, transform_to_list
from selfpose.io.schemas import LOCAL_ICP, PREDICTIONS, SELECTION
from selfpose.io.store import read_table, to_table, write_table

reg = o3d.pipelines.registration


@dataclass
class IcpResult:
    """T_target_source (4, 4), fitness (share of source points with a correspondence within
    the last threshold), inlier RMSE (metres), number of source points."""

    T: NDArray[np.float64]
    fitness: float
    inlier_rmse: float
    n_points: int


def multiscale_icp(
    source_pts: NDArray[np.float64],
    target: o3d.geometry.PointCloud,
    T_init: NDArray[np.float64],
    thresholds: Sequence[float],
    iterations: Sequence[int],
    target_tree: cKDTree | None = None,
    quality_target: o3d.geometry.PointCloud | None = None,
    voxels: Sequence[float | None] | None = None,
) -> IcpResult:
    """Point-to-plane ICP of (N, 3) ``source_pts`` onto ``target`` (which must have normals),
    Tukey kernel with k = the scale's threshold; returns the final transform and quality,
    measured against ``quality_target`` (default ``target``; ``target_tree`` is a KD-tree
    over the quality target's points) with the last scale's source points. ``voxels``: per
    scale, the source is voxel-downsampled by this (metres; None: as given), coarse scales
    on fewer points."""
    full = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(source_pts, dtype=np.float64)))
    T = np.asarray(T_init, dtype=np.float64).copy()
    src = full
    for k, (thr, it) in enumerate(zip(thresholds, iterations, strict=True)):
        v = voxels[k] if voxels is not None else None
        src = full.voxel_down_sample(v) if v else full
        est = reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=thr))
        res = reg.registration_icp(src, target, thr, T, est, reg.ICPConvergenceCriteria(max_iteration=it))
        T = np.asarray(res.transformation)
    qt = quality_target if quality_target is not None else target
    fitness, rmse = point_to_plane_quality(np.asarray(src.points), qt, T, thresholds[-1], target_tree)
    return IcpResult(T, fitness, rmse, len(src.points))


def point_to_plane_quality(
    source_pts: NDArray[np.float64],
    target: o3d.geometry.PointCloud,
    T: NDArray[np.float64],
    threshold: float,
    target_tree: cKDTree | None = None,
) -> tuple[float, float]:
    """(fitness, inlier RMSE in metres) of ``T @ source`` against ``target``, measured along the
    target normals: a sparse sample of a surface gives point-to-point distances of half its
    spacing even at the exact pose, the point-to-plane residual does not. A point is an
    inlier if its nearest target point lies within 3 x ``threshold`` and its residual along
    that point's normal within ``threshold``."""
    tp, tn = np.asarray(target.points), np.asarray(target.normals)
    tree = target_tree if target_tree is not None else cKDTree(tp)
    p = source_pts @ T[:3, :3].T + T[:3, 3]
    if len(p) == 0:
        return 0.0, float("nan")
    _, idx = tree.query(p)
    diff = p - tp[idx]
    near = np.linalg.norm(diff, axis=1) < 3 * threshold
    res = np.abs(np.einsum("nd,nd->n", diff, tn[idx]))
    inl = near & (res < threshold)
    if not inl.any():
        return 0.0, float("nan")
    return float(inl.mean()), float(np.sqrt(np.mean(res[inl] ** 2)))


def icp_target(model: PreparedModel, n_points: int) -> o3d.geometry.PointCloud:
    """Open3D ICP target: the first ``n_points`` of the model's samples (object frame, metres;
    the samples are i.i.d. area-weighted, so this is a uniform subsample) with their exact
    normals; all samples when ``n_points`` >= their number."""
    if n_points >= len(model.points):
        return model.o3d_cloud
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(model.points[:n_points]))
    pcd.normals = o3d.utility.Vector3dVector(model.normals[:n_points])
    return pcd


def facing_target(
    target: o3d.geometry.PointCloud, T_cam_obj: NDArray[np.float64], min_cos: float
) -> o3d.geometry.PointCloud:
    """The part of an ICP target (object frame, with normals) that faces the camera at the
    pose ``T_cam_obj`` (4, 4): points whose normal makes a cosine above ``min_cos`` with the
    direction to the camera. A negative ``min_cos`` keeps a margin of faces seen edge-on, for
    an initial pose some degrees off. The back of the object cannot match the view's points;
    dropping it halves the KD-tree Open3D builds on every call, and removes wrong matches."""
    P, N = np.asarray(target.points), np.asarray(target.normals)
    R, t = T_cam_obj[:3, :3], T_cam_obj[:3, 3]
    to_cam = -(P @ R.T + t)
    cos = np.einsum("nd,nd->n", N @ R.T, to_cam) / np.maximum(np.linalg.norm(to_cam, axis=1), 1e-9)
    keep = cos > min_cos
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P[keep]))
    pcd.normals = o3d.utility.Vector3dVector(N[keep])
    return pcd


def local_icp(
    depth: NDArray[np.float32],
    K: NDArray[np.float64],
    mask: NDArray[np.bool_],
    model: PreparedModel,
    T_cam_obj_init: NDArray[np.float64],
    cfg: AnnotateConfig,
    target: o3d.geometry.PointCloud | None = None,
) -> tuple[NDArray[np.float64], IcpResult | None, str]:
    """Eq. 1 for one view: (T_cam_obj, ICP result or None, reject reason or ""). ``target``:
    the ICP target (default :func:`icp_target` with ``cfg.icp_target_points``), of which only
    the part facing the camera at the initial pose is used (:func:`facing_target`, unless
    ``cfg.icp_facing_min_cos`` is None); fitness and RMSE are measured against all model samples.
    ``cfg``: resolved for this object (:func:`selfpose.annotate.scale.resolve_lengths`)."""
    pts, _ = backproject_depth(depth, K, mask)
    if len(pts) >= cfg.icp_min_points:
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)).voxel_down_sample(cfg.icp_voxel_m)
        pts = np.asarray(pcd.points)
    if len(pts) < cfg.icp_min_points:
        return T_cam_obj_init, None, f"too few segmented depth points ({len(pts)} < {cfg.icp_min_points})"
    if target is None:
        target = icp_target(model, cfg.icp_target_points)
    if cfg.icp_facing_min_cos is not None:
        target = facing_target(target, T_cam_obj_init, cfg.icp_facing_min_cos)
    res = multiscale_icp(pts, target, invert_transform(T_cam_obj_init), cfg.icp_thresholds_m,
                         cfg.icp_iterations, model.kdtree, quality_target=model.o3d_cloud,
                         voxels=cfg.icp_scale_voxels_m)
    T = invert_transform(res.T)
    if not np.all(np.isfinite(T)):
        return T_cam_obj_init, None, "ICP diverged (non-finite pose)"
    if res.fitness < cfg.icp_min_fitness:
        return T, res, f"ICP failed: fitness {res.fitness:.2f} < {cfg.icp_min_fitness}"
    if res.inlier_rmse > cfg.icp_max_rmse_m:
        return T, res, f"ICP failed: inlier RMSE {res.inlier_rmse * 1000:.1f} mm > {cfg.icp_max_rmse_m * 1000:.1f}"
    return T, res, ""


def icp_row(pred: dict, T: NDArray[np.float64], res: IcpResult | None, reason: str) -> dict:
    """The local_icp table row (schema LOCAL_ICP) of one prediction row and its ICP outcome."""
    return {
        "scene_id": pred["scene_id"], "frame_id": int(pred["frame_id"]), "inst_id": pred["inst_id"],
        "obj_id": pred["obj_id"], "T_cam_obj_init": pred["T_cam_obj"], "T_cam_obj": transform_to_list(T),
        "fitness": res.fitness if res else 0.0, "inlier_rmse": res.inlier_rmse if res else float("nan"),
        "n_points": res.n_points if res else 0, "converged": reason == "", "reject_reason": reason,
    }


def run_local_icp(
    frames_path: str | Path,
    predictions_path: str | Path,
    selection_path: str | Path,
    store_root: str | Path,
    cfg: AnnotateConfig,
    models: Mapping[int, PreparedModel],
) -> StageRecord:
    """Stage 5: the local_icp table, one row per selected prediction; each object's ICP
    lengths resolved at its median range over the scene (:mod:`selfpose.annotate.scale`)."""
    t0 = time.perf_counter()
    rows_f = {int(r["frame_id"]): r for r in frame_rows(frames_path)}
    sel = {(int(s["frame_id"]), int(s["inst_id"])) for s in read_table(selection_path, SELECTION).to_pylist()
           if s["selected"]}
    preds = [p for p in read_table(predictions_path, PREDICTIONS).to_pylist()
             if (int(p["frame_id"]), int(p["inst_id"])) in sel]
    cfgs = resolve_for_rows(cfg, {oid: m.model.diameter_m for oid, m in models.items()}, preds, rows_f.values())
    targets = {oid: icp_target(m, cfg.icp_target_points) for oid, m in models.items()}
    for m in models.values():  # built once here, not lazily inside the worker threads
        _ = m.kdtree, m.o3d_cloud
    by_frame: dict[int, list[dict]] = {}
    for p in preds:
        by_frame.setdefault(int(p["frame_id"]), []).append(p)

    def frame_icp(fid: int) -> list[dict]:
        f = load_frame(rows_f[fid], cfg, with_rgb=False)
        rows = []
        for p in by_frame[fid]:
            oid = int(p["obj_id"])
            T, res, reason = local_icp(f.depth, f.K, decode_mask(p["mask_png"]), models[oid],
                                       transform_from_list(p["T_cam_obj"]), cfgs[oid], targets[oid])
            rows.append(icp_row(p, T, res, reason))
        return rows

    with open3d_single_threaded():
        per_frame = ordered_map(frame_icp, list(by_frame), cfg.workers)
    out = [r for rows in per_frame for r in rows]
    ref = write_table(store_root, "local_icp", to_table(out, LOCAL_ICP))
    return StageRecord("local_icp", {"local_icp": ref}, time.perf_counter() - t0, len({r["frame_id"] for r in out}),
                       {"n_converged": sum(r["converged"] for r in out)})
