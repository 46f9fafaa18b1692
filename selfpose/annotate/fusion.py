"""Stage 6b, point-cloud fusion and global ICP optimisation (Eq. 2).

0. Where the object left the view and came back, each run of views has its cameras
   re-anchored onto the best-seen run's object pose (:mod:`selfpose.annotate.object_runs`).
1. Every converged local-ICP view of a tracked camera gives a world estimate
   ``T_world_obj = T_world_cam @ T_cam_obj``; estimates of one ``obj_id`` are grouped into
   physical instances by position (closer than half the object's diameter).
2. Robust first estimate per instance: the medoid view (most views agreeing with it), then
   views farther than ``outlier_rotation_deg`` / ``outlier_translation_m`` from the consensus
   are outliers; rotations of the inliers are averaged (chordal mean), translations too.
3. The segmented points of all inlier views (depth points within ``fusion_distance_m`` of the
   model at the view's local pose) are fused in the world frame (voxel grid) with colours.
4. The model is registered to the fused cloud (multi-scale point-to-plane ICP, Tukey kernel,
   Open3D), from the first estimate: ``T_world_obj`` (Eq. 2).
5. Cameras and objects are refined jointly (the objects as landmarks). An instance whose
   labels too few of its views' own confident local ICP poses confirm (a drifted track) gets
   the global-registration fall-back; the better-confirmed of the two is kept.
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import open3d as o3d
from numpy.typing import NDArray

from selfpose.annotate.collect import Frame, frame_rows, load_frame
from selfpose.annotate.global_registration import (
    clean_object_cloud,
    fuse_segmented_views,
    register_globally,
)
from selfpose.annotate.icp import multiscale_icp, point_to_plane_quality
from selfpose.annotate.masks import decode_mask
from selfpose.annotate.modelset import PreparedModel
from selfpose.annotate.object_runs import anchor_corrections, apply_corrections, best_views
from selfpose.annotate.objectgraph import observation_rejected, refine_with_objects
from selfpose.annotate.records import StageRecord
from selfpose.annotate.registration import open3d_single_threaded, ordered_map
from selfpose.annotate.scale import resolve_for_rows
from selfpose.annotate.slam import OdoFrame, prepare_odometry_frames, segments_from_rows
from selfpose.annotate.symmetry import (
    NO_SYMMETRY,
    Symmetries,
    canonical_representative,
    canonical_representatives,
    symmetric_add,
)
from selfpose.camera import backproject_depth
from selfpose.config import AnnotateConfig
from selfpose.geometry import (
    average_rotations,
    invert_transform,
    make_transform,
    transform_from_list,
    transform_points,
    transform_to_list,
)
from selfpose.io.files import atomic_write_bytes
from selfpose.io.schemas import CAMERA_POSES, FUSED_CLOUD, GLOBAL_POSE, LOCAL_ICP, PREDICTIONS
from selfpose.io.store import read_table, to_table, write_table


def group_instances(T_world: list[NDArray[np.float64]], diameter_m: float,
                    centre: NDArray[np.float64] | None = None) -> list[int]:
    """Instance index per world estimate (greedy: joins the first group whose running mean
    position is within half the diameter). The position is that of ``centre`` (3,), an
    object-frame point in metres (default the origin; for a symmetric object the point its
    symmetries leave in place, so that views turned by a symmetry group together)."""
    centres: list[NDArray] = []
    counts: list[int] = []
    out = []
    for T in T_world:
        t = T[:3, 3] if centre is None else T[:3, :3] @ centre + T[:3, 3]
        d = [np.linalg.norm(t - c) for c in centres]
        if d and min(d) < 0.5 * diameter_m:
            k = int(np.argmin(d))
            centres[k] = (centres[k] * counts[k] + t) / (counts[k] + 1)
            counts[k] += 1
        else:
            k = len(centres)
            centres.append(t.copy())
            counts.append(1)
        out.append(k)
    return out


def robust_pose(
    T_world: list[NDArray[np.float64]], rot_deg: float, trans_m: float, syms: Symmetries = NO_SYMMETRY
) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """Consensus of (M) 4x4 estimates ``T_world_obj`` (metres): (T_world_obj, inlier mask (M,)).

    The medoid (the sampled estimate most others agree with: rotation within ``rot_deg``
    degrees, translation within ``trans_m``) seeds it; the inliers' rotations are averaged
    (chordal mean) and translations (median) up to three times. With ``syms``, each estimate
    is first replaced by its symmetric equivalent nearest the current consensus
    (:func:`~selfpose.annotate.symmetry.canonical_representatives`), so views that differ
    only by a symmetry agree; the average is over those representatives."""
    Ts = np.asarray(T_world)

    def agree(T_c: NDArray) -> tuple[NDArray[np.bool_], NDArray]:
        reps, ang = canonical_representatives(Ts, T_c, syms)
        return (ang < rot_deg) & (np.linalg.norm(reps[:, :3, 3] - T_c[:3, 3], axis=1) < trans_m), reps

    sub = np.linspace(0, len(Ts) - 1, min(len(Ts), 60)).astype(int)
    votes = [agree(Ts[i])[0].sum() for i in sub]
    seed = sub[int(np.argmax(votes))]
    T_c = Ts[seed]
    inl, reps = agree(T_c)
    for _ in range(3):
        T_c = make_transform(average_rotations(reps[inl, :3, :3]), np.median(reps[inl, :3, 3], axis=0))
        new, new_reps = agree(T_c)
        if not new.any():
            break
        if np.array_equal(new, inl):
            break
        inl, reps = new, new_reps
    return T_c, inl


def fuse_views(views_pts: list[tuple[int, NDArray, NDArray]], cams: Mapping[int, NDArray],
               cfg: AnnotateConfig) -> o3d.geometry.PointCloud:
    """World-frame voxel cloud (colours; normals: :func:`estimate_cloud_normals`) of per-view (frame_id, camera-frame points
    (N, 3), colours (N, 3) in [0, 1]) at the camera poses ``cams``."""
    pcd = o3d.geometry.PointCloud()
    pts = [transform_points(cams[fid], P) for fid, P, _ in views_pts if fid in cams]
    if pts:
        pcd.points = o3d.utility.Vector3dVector(np.concatenate(pts))
        pcd.colors = o3d.utility.Vector3dVector(np.concatenate([c for fid, _, c in views_pts if fid in cams]))
        pcd = pcd.voxel_down_sample(cfg.fusion_voxel_m)
    return pcd


def estimate_cloud_normals(pcd: o3d.geometry.PointCloud, cfg: AnnotateConfig) -> NDArray[np.float64]:
    """(N, 3) unit normals of a fused cloud (radius 4 voxels, at most 30 neighbours)."""
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=4 * cfg.fusion_voxel_m, max_nn=30))
    return np.asarray(pcd.normals)


def register_model(pcd: o3d.geometry.PointCloud, model: PreparedModel, T_world_obj: NDArray,
                   cfg: AnnotateConfig) -> tuple[NDArray[np.float64], float, float]:
    """Eq. 2: ICP of the fused cloud to the model from ``T_world_obj``; (T_world_obj, fitness, RMSE m)."""
    if len(pcd.points) < cfg.icp_min_points:
        return T_world_obj, 0.0, float("nan")
    res = multiscale_icp(np.asarray(pcd.points), model.o3d_cloud, invert_transform(T_world_obj),
                         cfg.global_icp_thresholds_m, cfg.global_icp_iterations, model.kdtree,
                         voxels=cfg.global_icp_scale_voxels_m)
    return invert_transform(res.T), res.fitness, res.inlier_rmse


def register_from_scratch(preds: list[dict], masks: Mapping, cams: Mapping[int, NDArray], frames: FrameCache,
                          model: PreparedModel, cfg: AnnotateConfig):
    """Stage 6 without usable per-view poses: fuse the segmented points of every tracked view
    with a prediction, clean the cloud (floor, strays), register the model globally
    (selfpose.annotate.global_registration), then Eq. 2 on the points near the model.

    Returns (T_first, T_world_obj, fitness, RMSE, views_pts, fused cloud), or None when too
    few points or no hypothesis."""
    views, per_view = [], []
    for p in preds:
        fid = int(p["frame_id"])
        f = frames.get(fid)
        m = decode_mask(masks[(fid, int(p["inst_id"]))])
        views.append((f.depth, f.K, m, cams[fid]))
        per_view.append((fid, f, m))
    scene = clean_object_cloud(fuse_segmented_views(views, cfg.fusion_voxel_m), model.model.diameter_m,
                               cfg.global_registration_plane_m, cfg.global_registration_cluster_m)
    if len(scene) < cfg.icp_min_points:
        return None
    coarse = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(scene)).voxel_down_sample(
        0.8 * cfg.global_registration_voxel_m)
    pts = np.asarray(coarse.points)

    def refine(T: NDArray) -> tuple[NDArray, float, float]:
        res = multiscale_icp(pts, model.o3d_cloud, invert_transform(T), cfg.global_icp_thresholds_m[:2],
                             cfg.global_icp_iterations[:2], model.kdtree)
        return invert_transform(res.T), res.fitness, res.inlier_rmse

    hyps = register_globally(model.points, pts, refine, cfg.global_registration_voxel_m,
                             cfg.global_registration_iterations, seed=cfg.seed)
    if not hyps:
        return None
    T_first = T_final = hyps[0].T_world_obj
    # Eq. 2 twice: the views' points near the model, first within a wide band around the
    # registration's pose, then within the fusion distance around the refined one.
    for band in (3 * cfg.fusion_distance_m, cfg.fusion_distance_m):
        views_pts = []
        for fid, f, m in per_view:
            P, pix = backproject_depth(f.depth, f.K, m)
            d, _ = model.kdtree.query(transform_points(invert_transform(T_final) @ cams[fid], P),
                                      distance_upper_bound=band)
            near = np.isfinite(d)
            if near.sum() >= cfg.icp_min_points // 4:
                views_pts.append((fid, P[near], f.rgb[pix[near, 0], pix[near, 1]] / 255.0 if f.rgb is not None
                                  else np.full((near.sum(), 3), 0.5)))
        pcd = fuse_views(views_pts, cams, cfg)
        T_final, fit, rmse = register_model(pcd, model, T_final, cfg)
    return T_first, T_final, fit, rmse, views_pts, pcd


def confirmed_view_share(g: Mapping, loc: list[dict], cams: Mapping[int, NDArray], model: PreparedModel,
                         cfg: AnnotateConfig) -> tuple[float, int]:
    """How many of an instance's views confirm its global pose: (share, n). The views are those
    with a converged local ICP pose of the object at least ``cfg.view_check_min_fitness`` fit,
    within half the object's diameter of the instance in the world frame (n of them); a view
    confirms when its local pose is within ``cfg.max_view_disagreement_m`` (ADD, minimised over
    the object's symmetries: :func:`~selfpose.annotate.symmetry.symmetric_add`) of the label
    ``inv(T_world_cam) @ T_world_obj`` that stage 7 would write. NaN share when n is 0."""
    T_wo = transform_from_list(g["T_world_obj"])
    per_view: dict[int, list[NDArray]] = {}
    for r in loc:
        fid = int(r["frame_id"])
        if int(r["obj_id"]) != int(g["obj_id"]) or fid not in cams or r["fitness"] < cfg.view_check_min_fitness:
            continue
        T_co = transform_from_list(r["T_cam_obj"])
        c = model.symmetries.fixed_point
        if np.linalg.norm((cams[fid] @ T_co - T_wo)[:3, :] @ np.append(c, 1.0)) < 0.5 * model.model.diameter_m:
            per_view.setdefault(fid, []).append(T_co)
    if not per_view:
        return float("nan"), 0
    ok = [min(symmetric_add(T, invert_transform(cams[fid]) @ T_wo, model.eval_points, model.symmetries)
              for T in Ts) <= cfg.max_view_disagreement_m for fid, Ts in per_view.items()]
    return float(np.mean(ok)), len(ok)


def write_ply(path: str | Path, points: NDArray, colors: NDArray, normals: NDArray) -> Path:
    """Write a coloured point cloud with normals (metres) as a binary PLY, atomically."""
    n = len(points)
    header = ("ply\nformat binary_little_endian 1.0\n"
              f"element vertex {n}\nproperty float x\nproperty float y\nproperty float z\n"
              "property float nx\nproperty float ny\nproperty float nz\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")
    rec = np.zeros(n, dtype=[("p", "<f4", 3), ("n", "<f4", 3), ("c", "u1", 3)])
    rec["p"], rec["n"], rec["c"] = points, normals, colors
    return atomic_write_bytes(path, header.encode() + rec.tobytes())


@dataclass(frozen=True)
class FusionInputs:
    """What stage 6b reads, as records (from the frames, camera_poses, local_icp and
    predictions tables; :func:`read_fusion_inputs`).

    ``frames``: accepted frames table rows by frame_id. ``camera_rows``: every camera_poses
    row. ``cams``: ``T_world_cam`` (4x4 float64, metres; camera frame -> world frame) of the
    tracked frames. ``local_icp``: converged local ICP rows of tracked frames (``T_cam_obj``
    as 16 row-major floats, metres). ``predictions``: frame_id, inst_id, obj_id, T_cam_obj,
    confidence, mask_png of every prediction. ``device``: a tracked camera pose comes from the device.
    ``segments``: the SLAM track segment of each tracked frame (absent: 0; each segment has
    its own world frame until :func:`tie_segments_to_object`)."""

    scene_id: str
    frames: Mapping[int, dict]
    camera_rows: Sequence[dict]
    cams: Mapping[int, NDArray[np.float64]]
    local_icp: Sequence[dict]
    predictions: Sequence[dict]
    device: bool
    segments: Mapping[int, int] = field(default_factory=dict)

    @property
    def masks(self) -> dict[tuple[int, int], bytes]:
        """PNG-encoded (H, W) masks by (frame_id, inst_id)."""
        return {(int(p["frame_id"]), int(p["inst_id"])): p["mask_png"] for p in self.predictions}


class FrameCache:
    """Loaded frames by frame_id (a memo: loading a frame twice gives the same arrays)."""

    def __init__(self, rows: Mapping[int, dict], cfg: AnnotateConfig) -> None:
        self._rows, self._cfg, self._frames = rows, cfg, {}

    def peek(self, fid: int, with_rgb: bool = True) -> Frame:
        """The cached frame, or a freshly loaded one that is not kept (thread-safe)."""
        return self._frames.get(fid) or load_frame(self._rows[fid], self._cfg, with_rgb=with_rgb)

    def keep(self, fid: int, frame: Frame) -> None:
        """Cache ``frame`` unless one is cached already (the calling thread only)."""
        self._frames.setdefault(fid, frame)

    def get(self, fid: int) -> Frame:
        """The cached frame, loaded (with RGB) and kept on first use."""
        return self._frames.get(fid) or self._frames.setdefault(fid, load_frame(self._rows[fid], self._cfg))


ViewPoints = tuple[int, NDArray[np.float64], NDArray[np.float64]]
"""One view's segmented points: (frame_id, (N, 3) camera-frame points in metres, (N, 3)
RGB colours in [0, 1])."""


@dataclass(frozen=True)
class FusedInstance:
    """The data behind one global_pose row: its object's model, the views' points that were
    fused and the fused world-frame cloud (voxelised, metres)."""

    model: PreparedModel
    views_pts: list[ViewPoints]
    cloud: o3d.geometry.PointCloud


@dataclass(frozen=True)
class FusionState:
    """Stage 6b's state between steps; each step returns a new one and leaves its input as it
    was. ``rows``: global_pose rows (instance ``i`` is ``rows[i]``). ``fused``: the data
    behind each row, by instance. ``cams``: current ``T_world_cam`` (4x4, metres) by frame_id.
    ``n_obs``: object observations of the last joint refinement (0: none ran). ``observed``:
    {instance: frames} in which the joint refinement observed each of its landmarks (the
    most over its tries; an instance that was no landmark is absent)."""

    rows: list[dict]
    fused: dict[int, FusedInstance]
    cams: dict[int, NDArray[np.float64]]
    n_obs: int = 0
    shares: dict[int, tuple[float, int]] = field(default_factory=dict)
    observed: dict[int, int] = field(default_factory=dict)

    def copy_rows(self) -> list[dict]:
        """The rows as new dicts (their values are replaced, never mutated, by the steps)."""
        return [dict(g) for g in self.rows]


def pose_row(scene_id: str, instance: int, obj_id: int, T_first: NDArray, T_final: NDArray, n_views: int,
             n_outlier_views: int, fitness: float, inlier_rmse: float, n_fused_points: int,
             reject_reason: str = "") -> dict:
    """One global_pose row; ``T_first``/``T_final`` are 4x4 ``T_world_obj`` (metres), the
    first estimate and Eq. 2's; accepted when there is no ``reject_reason``."""
    return {
        "scene_id": scene_id, "instance": instance, "obj_id": obj_id,
        "T_world_obj_first": transform_to_list(T_first), "T_world_obj": transform_to_list(T_final),
        "n_views": n_views, "n_outlier_views": n_outlier_views, "fitness": fitness,
        "inlier_rmse": inlier_rmse, "n_fused_points": n_fused_points, "accepted": reject_reason == "",
        "reject_reason": reject_reason,
    }


def view_points(r: dict, model: PreparedModel, frames: FrameCache, masks: Mapping[tuple[int, int], bytes],
                cfg: AnnotateConfig) -> tuple[int, NDArray, NDArray, Frame]:
    """(frame_id, the view's masked depth points (N, 3, camera frame, metres) within
    ``cfg.fusion_distance_m`` of the model at the local ICP pose ``r["T_cam_obj"]``, their
    colours (N, 3) in [0, 1] (grey without RGB), the frame). Reads the cache only."""
    fid = int(r["frame_id"])
    f = frames.peek(fid)
    P, pix = backproject_depth(f.depth, f.K, decode_mask(masks[(fid, int(r["inst_id"]))]))
    d, _ = model.kdtree.query(transform_points(invert_transform(transform_from_list(r["T_cam_obj"])), P),
                              distance_upper_bound=cfg.fusion_distance_m)
    near = np.isfinite(d)
    return fid, P[near], (f.rgb[pix[near, 0], pix[near, 1]] / 255.0 if f.rgb is not None
                          else np.full((near.sum(), 3), 0.5)), f


def consensus_instances(inp: FusionInputs, models: Mapping[int, PreparedModel], frames: FrameCache,
                        cfg: AnnotateConfig, cfgs: Mapping[int, AnnotateConfig] | None = None) -> FusionState:
    """Steps 1-4: the local ICP views' world estimates grouped into instances per object, each
    instance's robust first estimate, the fused cloud of its inlier views and Eq. 2 from it.
    An instance in fewer than ``cfg.min_instance_views`` views, or with too few fused points,
    is rejected (its first estimate kept). ``cfgs``: each object's own lengths (obj_id ->
    resolved config, :mod:`selfpose.annotate.scale`; default ``cfg`` for all)."""
    cams, masks = inp.cams, inp.masks
    rows: list[dict] = []
    fused: dict[int, FusedInstance] = {}
    scene_cfg = cfg
    for oid in sorted({int(r["obj_id"]) for r in inp.local_icp}):
        model = models[oid]
        cfg = (cfgs or {}).get(oid, scene_cfg)
        views = [r for r in inp.local_icp if int(r["obj_id"]) == oid]
        Tw = [cams[int(r["frame_id"])] @ transform_from_list(r["T_cam_obj"]) for r in views]
        syms = model.symmetries
        groups = group_instances(Tw, model.model.diameter_m, None if syms.trivial else syms.fixed_point)
        for g in sorted(set(groups)):
            idx = [i for i, gi in enumerate(groups) if gi == g]
            T_first, inl = robust_pose([Tw[i] for i in idx], cfg.outlier_rotation_deg, cfg.outlier_translation_m,
                                       syms)
            views_pts: list[ViewPoints] = []  # the inlier views' points, on cfg.workers threads, in view order
            for fid, P, C, f in ordered_map(lambda r, model=model, cfg=cfg: view_points(r, model, frames, masks, cfg),
                                            [views[i] for i, ok in zip(idx, inl, strict=True) if ok], cfg.workers):
                frames.keep(fid, f)
                views_pts.append((fid, P, C))
            pcd = fuse_views(views_pts, cams, cfg)
            n_pts = len(pcd.points)
            reason, T_final, fit, rmse = "", T_first, 0.0, float("nan")
            if int(inl.sum()) < cfg.min_instance_views:
                reason = f"seen in {int(inl.sum())} views (< {cfg.min_instance_views}): a false detection"
            elif n_pts < cfg.icp_min_points:
                reason = f"too few fused points ({n_pts})"
            else:
                T_final, fit, rmse = register_model(pcd, model, T_first, cfg)
            rows.append(pose_row(inp.scene_id, len(rows), oid, T_first, T_final, int(inl.sum()), int((~inl).sum()),
                                 fit, rmse, n_pts, reason))
            fused[len(rows) - 1] = FusedInstance(model, views_pts, pcd)
    return FusionState(rows, fused, dict(cams))


def best_prediction_per_view(predictions: Sequence[dict], obj_id: int, cams: Mapping[int, NDArray]) -> list[dict]:
    """The most confident prediction of ``obj_id`` in each tracked view, in frame order."""
    best: dict[int, dict] = {}
    for p in predictions:
        fid = int(p["frame_id"])
        if int(p["obj_id"]) == obj_id and fid in cams and p["confidence"] > best.get(fid, {}).get("confidence", -1):
            best[fid] = p
    return [best[f] for f in sorted(best)]


def consensus_is_strong(rows: Sequence[dict], obj_id: int, n_views: int, cfg: AnnotateConfig) -> bool:
    """An accepted instance of ``obj_id`` fits (``cfg.global_min_fitness``) and is seen in at
    least ``cfg.global_fallback_view_share`` of the ``n_views`` views with a prediction."""
    return any(g["obj_id"] == obj_id and g["accepted"] and g["fitness"] >= cfg.global_min_fitness
               and g["n_views"] >= cfg.global_fallback_view_share * n_views for g in rows)


def better_confirmed(kept: Sequence[dict], new: Mapping, inp: FusionInputs, model: PreparedModel,
                     cfg: AnnotateConfig) -> bool:
    """Whether one of the ``kept`` instance rows is confirmed by a larger share of its
    confident views (:func:`confirmed_view_share` at ``inp.cams``) than the ``new`` row; an
    instance without confident views counts as confirmed by none."""
    def share(g: Mapping) -> float:
        s, _ = confirmed_view_share(g, inp.local_icp, inp.cams, model, cfg)
        return 0.0 if np.isnan(s) else s

    return max(share(g) for g in kept) > share(new)


def with_global_fallback(state: FusionState, inp: FusionInputs, models: Mapping[int, PreparedModel],
                         frames: FrameCache, cfg: AnnotateConfig, force: frozenset[int] = frozenset(),
                         cfgs: Mapping[int, AnnotateConfig] | None = None,
                         registrations: dict[int, tuple | None] | None = None) -> FusionState:
    """Global registration (:func:`register_from_scratch`, at the unrefined cameras
    ``inp.cams``) for each object whose per-view consensus is weak, or that is in ``force``:
    a new accepted instance replaces the object's accepted ones (rejected, with the reason).
    For a weak consensus (not forced) the registration replaces it only when it fits the fused
    points better (higher Eq. 2 fitness than every accepted instance of the object) and is not
    worse confirmed by the confident views (:func:`better_confirmed`): a weak consensus is
    still the better pose where the registration fits worse, or where a model that fits part
    of the cloud in a wrong pose scores the higher fitness. ``cfgs``: each object's own
    lengths (default ``cfg`` for all). ``registrations``: {obj_id: register_from_scratch's
    result}, filled here and read back, so that a later call with the same inputs (the
    retry of :func:`retry_weakly_confirmed`) does not register the object again."""
    rows, fused = state.copy_rows(), dict(state.fused)
    masks = inp.masks
    scene_cfg = cfg
    for oid in sorted({int(p["obj_id"]) for p in inp.predictions} & set(models)):
        cfg = (cfgs or {}).get(oid, scene_cfg)
        mine = best_prediction_per_view(inp.predictions, oid, inp.cams)
        if not mine or (oid not in force and consensus_is_strong(rows, oid, len(mine), cfg)):
            continue
        if registrations is not None and oid in registrations:
            got = registrations[oid]
        else:
            got = register_from_scratch(mine, masks, inp.cams, frames, models[oid], cfg)
            if registrations is not None:
                registrations[oid] = got
        if got is None:
            continue
        T_first, T_final, fit, rmse, views_pts, pcd = got
        new = pose_row(inp.scene_id, len(rows), oid, T_first, T_final, len(views_pts), len(mine) - len(views_pts),
                       fit, rmse, len(pcd.points))
        kept = [g for g in rows if g["obj_id"] == oid and g["accepted"]]
        if oid not in force and kept and (fit <= max(g["fitness"] for g in kept)
                                          or better_confirmed(kept, new, inp, models[oid], cfg)):
            continue
        why = "labels confirmed by too few views" if oid in force else "weak view consensus"
        for i, g in enumerate(rows):  # the per-view consensus gives way to the global registration
            if g["obj_id"] == oid and g["accepted"]:
                rows[i] = {**g, "accepted": False, "reject_reason": f"replaced by global registration ({why})"}
        rows.append(new)
        fused[len(rows) - 1] = FusedInstance(models[oid], views_pts, pcd)
    return replace(state, rows=rows, fused=fused)


def refuted_by_views(g: Mapping, inp: FusionInputs, model: PreparedModel, cfg: AnnotateConfig) -> bool:
    """Whether at least ``cfg.min_instance_views`` confident views check the instance row
    ``g`` at the tracked cameras ``inp.cams`` and none of them confirms it
    (:func:`confirmed_view_share`): the rule by which :func:`final_pose_rows` rejects an
    instance, applied before the joint refinement."""
    return no_view_confirms(*confirmed_view_share(g, inp.local_icp, inp.cams, model, cfg), cfg)


def no_view_confirms(share: float, n_confident: int, cfg: AnnotateConfig) -> bool:
    """At least ``cfg.min_instance_views`` confident views checked an instance and none of
    them confirmed it (``share`` 0): a false instance."""
    return n_confident >= cfg.min_instance_views and share == 0.0


def refine_jointly(state: FusionState, inp: FusionInputs, models: Mapping[int, PreparedModel],
                   frames: FrameCache, cfg: AnnotateConfig) -> FusionState:
    """Joint refinement of cameras and objects (the objects as landmarks,
    :func:`selfpose.annotate.objectgraph.refine_with_objects`) from the tracked cameras
    ``inp.cams``, then each instance fused again at the refined cameras with its fitness (and
    with ``cfg.graph_reregister`` Eq. 2, always for an instance outside the graph) there.

    The landmarks are the accepted instances at least ``cfg.graph_min_fitness`` fit, except
    one that its confident views refute at the tracked cameras (:func:`refuted_by_views`)
    unless it is its object's instance seen in most views. A
    refinement that breaks one of them (:func:`breaks_landmarks`: its fitness falls below
    ``cfg.global_min_fitness``) is dropped: one false instance fitted to the clutter can pull
    every camera away. It is then tried once more with only each object's instance seen in
    most views, its rescue starts only from the views of its consensus. Without the graph
    (disabled, no instance fit for it, one camera, or both tries break a landmark) the
    cameras are ``inp.cams`` and ``n_obs`` 0. Either way ``observed`` counts the frames each
    landmark was observed in, over the tries run."""
    fit = [(g["instance"], models[g["obj_id"]], transform_from_list(g["T_world_obj"]))
           for g in state.rows if g["accepted"] and g["fitness"] >= cfg.graph_min_fitness]
    unrefined = replace(state, cams=dict(inp.cams), n_obs=0)
    if not (cfg.object_pose_graph and fit and len(inp.cams) > 1):
        return unrefined
    most_seen = {}
    for i, m, T in fit:
        oid = m.model.obj_id
        if oid not in most_seen or state.rows[i]["n_views"] > state.rows[most_seen[oid][0]]["n_views"]:
            most_seen[oid] = (i, m, T)
    kept = {i for i, _, _ in most_seen.values()}
    graph_in = [(i, m, T) for i, m, T in fit if i in kept or not refuted_by_views(state.rows[i], inp, m, cfg)]
    loaded = ordered_map(lambda fid: frames.peek(fid, with_rgb=False), sorted(inp.cams), cfg.workers)
    od, infos = prepare_odometry_frames(loaded, cfg), {}
    observed: dict[int, int] = {}
    for landmarks, consensus_priors in ((graph_in, False), (list(most_seen.values()), True)):
        refined = refined_with_landmarks(state, inp, landmarks, loaded, od, infos, cfg, consensus_priors)
        observed |= {i: max(n, observed.get(i, 0)) for i, n in refined.observed.items()}
        if not breaks_landmarks(refined.rows, state.rows, {i for i, _, _ in landmarks}, cfg.global_min_fitness):
            return replace(refined, observed=observed)
    return replace(unrefined, observed=observed)


def refined_with_landmarks(state: FusionState, inp: FusionInputs,
                           landmarks: list[tuple[int, PreparedModel, NDArray]], loaded: Sequence[Frame],
                           od: Mapping[int, OdoFrame], infos: dict, cfg: AnnotateConfig,
                           consensus_priors: bool = False) -> FusionState:
    """:func:`refine_jointly`'s graph with ``landmarks`` (instance, model, T_world_obj) over the
    ``loaded`` frames (``od`` prepared for odometry, ``infos`` the motion edges' cache), and
    every instance fused again at the refined cameras. The graph's rescue starts, independent
    of the track, are the converged local ICP poses; with ``consensus_priors`` only those of
    the views that agreed with a landmark (its consensus inliers: the others may have fitted
    the clutter)."""
    inliers = ({(fid, m.model.obj_id) for i, m, _ in landmarks for fid, _, _ in state.fused[i].views_pts}
               if consensus_priors else None)
    priors: dict[tuple[int, int], list] = {}
    for r in inp.local_icp:
        key = (int(r["frame_id"]), int(r["obj_id"]))
        if inliers is None or key in inliers:
            priors.setdefault(key, []).append(transform_from_list(r["T_cam_obj"]))
    motion_weight = cfg.graph_motion_weight_device if inp.device else cfg.graph_motion_weight_slam
    cams_refined: dict[int, NDArray] = dict(inp.cams)
    graph_in = list(landmarks)
    for k in range(cfg.graph_rounds):
        cams_refined, objs, obs = refine_with_objects(loaded, cams_refined, graph_in, cfg, wide=k == 0,
                                                      odometry_frames=od, motion_weight=motion_weight,
                                                      motion_information_cache=infos, priors=priors,
                                                      segments=inp.segments)
        graph_in = [(i, m, objs[i]) for i, m, _ in graph_in]
    rows, fused = state.copy_rows(), dict(state.fused)
    for g in rows:
        inst = fused.get(g["instance"])
        if inst is None or not (g["instance"] in objs or g["accepted"]):
            continue
        model = inst.model
        pcd = fuse_views(inst.views_pts, cams_refined, cfg)
        T = objs.get(g["instance"], transform_from_list(g["T_world_obj"]))
        if cfg.graph_reregister or g["instance"] not in objs:
            T, fit, rmse = register_model(pcd, model, T, cfg)
        else:  # the graph's object node is consistent with the refined cameras: keep it
            fit, rmse = point_to_plane_quality(np.asarray(pcd.points), model.o3d_cloud, invert_transform(T),
                                               cfg.global_icp_thresholds_m[-1], model.kdtree)
        fused[g["instance"]] = FusedInstance(model, inst.views_pts, pcd)
        g.update(T_world_obj=transform_to_list(T), fitness=fit, inlier_rmse=rmse, n_fused_points=len(pcd.points))
    observed = Counter(o.instance for o in obs)  # one observation per frame and instance
    return replace(state, rows=rows, fused=fused, cams=cams_refined, n_obs=len(obs),
                   observed={i: observed[i] for i, _, _ in landmarks})


def breaks_landmarks(after: Sequence[dict], before: Sequence[dict], instances: set[int], min_fitness: float) -> bool:
    """Whether a step broke one of ``instances``: its global_pose row fitted its fused points at
    least ``min_fitness`` (Eq. 2 fitness, the acceptance gate) ``before`` the step and less
    ``after`` it."""
    fit_before = {g["instance"]: g["fitness"] for g in before if g["instance"] in instances}
    return any(g["fitness"] < min_fitness <= fit_before.get(g["instance"], -1.0)
               for g in after if g["instance"] in instances)


def view_shares(state: FusionState, inp: FusionInputs, models: Mapping[int, PreparedModel], cfg: AnnotateConfig,
                skip: Mapping[int, object] | set[int] = frozenset()) -> dict[int, tuple[float, int]]:
    """:func:`confirmed_view_share` at ``state.cams`` of each accepted instance not in ``skip``."""
    return {g["instance"]: confirmed_view_share(g, inp.local_icp, state.cams, models[g["obj_id"]], cfg)
            for g in state.rows if g["accepted"] and g["instance"] not in skip}


def weakly_confirmed_objects(state: FusionState, cfg: AnnotateConfig,
                             shares: Mapping[int, tuple[float, int]] | None = None) -> set[int]:
    """Objects with an accepted instance that at least ``cfg.view_check_min_views`` confident
    views check and fewer than ``cfg.min_confirmed_view_share`` of them confirm (by
    ``shares``, default ``state.shares``: {instance: (share, n)})."""
    shares = state.shares if shares is None else shares
    return {g["obj_id"] for g in state.rows if g["accepted"] and g["instance"] in shares
            and shares[g["instance"]][1] >= cfg.view_check_min_views
            and shares[g["instance"]][0] < cfg.min_confirmed_view_share}


def depth_checked_views(loc: Sequence[dict], frames: FrameCache, models: Mapping[int, PreparedModel],
                        cfg: AnnotateConfig, cfgs: Mapping[int, AnnotateConfig] | None = None) -> list[dict]:
    """The confident local ICP rows of ``loc`` (fitness >= ``cfg.view_check_min_fitness``) whose
    own pose passes stage 7's depth checks in their frame
    (:func:`~selfpose.annotate.objectgraph.observation_rejected`, with each object's lengths from
    ``cfgs``): a confident pose pulled onto the table or the clutter explains the depth worse."""
    out = []
    for r in loc:
        oid = int(r["obj_id"])
        if r["fitness"] < cfg.view_check_min_fitness or oid not in models:
            continue
        f = frames.peek(int(r["frame_id"]), with_rgb=False)
        if not observation_rejected(f, models[oid], transform_from_list(r["T_cam_obj"]), (cfgs or {}).get(oid, cfg)):
            out.append(r)
    return out


def retry_weakly_confirmed(state: FusionState, inp: FusionInputs, models: Mapping[int, PreparedModel],
                           frames: FrameCache, cfg: AnnotateConfig,
                           cfgs: Mapping[int, AnnotateConfig] | None = None,
                           registrations: dict[int, tuple | None] | None = None) -> FusionState:
    """A global pose that too few of its views' own confident local ICP poses confirm (the
    track drifted; with ``cfg.view_check_depth`` counting only the views whose pose passes
    stage 7's depth checks, :func:`depth_checked_views`): the global registration gets a chance for its object (with its own
    lengths from ``cfgs``, and the ``registrations`` already made: :func:`with_global_fallback`),
    then the joint refinement runs again. The new state is kept only if, for every such
    object, its new instances' best share beats its old accepted instances' best; otherwise
    ``state``."""
    weak = weakly_confirmed_objects(state, cfg)
    if weak and cfg.view_check_depth:  # the views against it must explain their own depth
        checked = depth_checked_views([r for r in inp.local_icp if int(r["obj_id"]) in weak], frames, models, cfg, cfgs)
        weak = weakly_confirmed_objects(state, cfg, {
            g["instance"]: confirmed_view_share(g, checked, state.cams, models[g["obj_id"]], cfg)
            for g in state.rows if g["accepted"] and g["obj_id"] in weak})
    if not (cfg.global_registration_fallback and weak):
        return state
    tried = refine_jointly(with_global_fallback(state, inp, models, frames, cfg, frozenset(weak), cfgs,
                                                registrations), inp, models, frames, cfg)
    new = view_shares(tried, inp, models, cfg, skip=state.shares)
    old_best = {oid: max(state.shares[g["instance"]][0] for g in state.rows if g["accepted"] and g["obj_id"] == oid)
                for oid in weak}
    new_best = {oid: max((new[g["instance"]][0] for g in tried.rows if g["instance"] in new and g["obj_id"] == oid),
                         default=-1.0) for oid in weak}
    if all(new_best[oid] > old_best[oid] for oid in weak):
        return replace(tried, shares=state.shares | new, observed=state.observed | tried.observed)
    return state  # the global registration is confirmed no better: the consensus stays


def final_pose_rows(state: FusionState, cfg: AnnotateConfig) -> list[dict]:
    """The global_pose rows: each checked instance's ``confirmed_view_share`` and
    ``n_confident_views``; an accepted instance below ``cfg.global_min_fitness`` rejected, and
    one that at least ``cfg.min_instance_views`` confident views check and none of them
    confirms (its pose contradicts every view that sees it well: an instance of false
    detections fitted to the clutter around them), and, with ``cfg.graph_depth_check``, a
    landmark that the joint refinement observed in fewer than ``cfg.min_instance_views``
    frames (the frames that see where it stands do not show it).
    A symmetric object's ``T_world_obj`` is the symmetric equivalent nearest its first
    estimate (the views' consensus), the one pose every view's label is expressed in."""
    rows = state.copy_rows()
    for g in rows:
        syms = state.fused[g["instance"]].model.symmetries
        if not syms.trivial:
            g["T_world_obj"] = transform_to_list(canonical_representative(
                transform_from_list(g["T_world_obj"]), transform_from_list(g["T_world_obj_first"]), syms))
    for g in rows:
        if g["instance"] in state.shares:
            share, n_conf = state.shares[g["instance"]]
            g.update(confirmed_view_share=share, n_confident_views=n_conf)
    for g in rows:
        if g["accepted"] and g["fitness"] < cfg.global_min_fitness:
            g["accepted"] = False
            g["reject_reason"] = f"global ICP failed: fitness {g['fitness']:.2f} < {cfg.global_min_fitness}"
        share, n_conf = state.shares.get(g["instance"], (float("nan"), 0))
        if g["accepted"] and no_view_confirms(share, n_conf, cfg):
            g["accepted"] = False
            g["reject_reason"] = f"no confident view confirms the global pose (0 of {n_conf})"
        n_seen = state.observed.get(g["instance"])
        if g["accepted"] and cfg.graph_depth_check and n_seen is not None and n_seen < cfg.min_instance_views:
            g["accepted"] = False
            g["reject_reason"] = (f"the pose graph observed it in {n_seen} frames (< {cfg.min_instance_views}): "
                                  "a false detection")
    return rows


def fused_cloud_arrays(state: FusionState, cfg: AnnotateConfig
                       ) -> tuple[NDArray[np.float64], NDArray[np.uint8], NDArray[np.float64]]:
    """The fused clouds of every instance (in row order) in the world frame: points (N, 3)
    metres, colours (N, 3) uint8, unit normals (N, 3) oriented towards the mean position of
    the instance's cameras (``state.cams``)."""
    cloud_p, cloud_c, cloud_n = [], [], []
    for g in state.rows:
        inst = state.fused[g["instance"]]
        pcd = inst.cloud
        if len(pcd.points):
            pn = estimate_cloud_normals(pcd, cfg)
            cams_c = np.mean([state.cams[fid][:3, 3] for fid, _, _ in inst.views_pts], axis=0)
            pn[np.einsum("nd,nd->n", pn, cams_c - np.asarray(pcd.points)) < 0] *= -1
            cloud_p.append(np.asarray(pcd.points))
            cloud_c.append(np.asarray(pcd.colors))
            cloud_n.append(pn)
    P = np.concatenate(cloud_p) if cloud_p else np.zeros((0, 3))
    C = (np.concatenate(cloud_c) * 255).round().astype(np.uint8) if cloud_c else np.zeros((0, 3), np.uint8)
    N = np.concatenate(cloud_n) if cloud_n else np.zeros((0, 3))
    return P, C, N


def refined_camera_rows(inp: FusionInputs, state: FusionState, cfg: AnnotateConfig) -> list[dict]:
    """The camera_poses rows with ``state.cams`` as ``T_world_cam`` (the source gets
    ``+objects`` where the object pose graph refined them)."""
    rows = [dict(c) for c in inp.camera_rows]
    for c in rows:
        fid = int(c["frame_id"])
        if fid in state.cams:
            c["T_world_cam"] = transform_to_list(state.cams[fid])
            if cfg.object_pose_graph and state.n_obs:
                c["source"] = f"{c['source']}+objects"
    return rows


@dataclass(frozen=True)
class FusionResult:
    """Stage 6b's output records: global_pose and camera_poses_refined rows, the fused cloud
    (world frame: points (N, 3) metres, colours (N, 3) uint8, normals (N, 3)), object
    observations of the joint refinement and frames with a converged view."""

    pose_rows: list[dict]
    camera_rows: list[dict]
    points: NDArray[np.float64]
    colors: NDArray[np.uint8]
    normals: NDArray[np.float64]
    n_obs: int
    n_frames: int


def anchor_object(inp: FusionInputs, models: Mapping[int, PreparedModel]) -> int | None:
    """The object with the most converged local ICP views (None without one)."""
    n_views = Counter(int(r["obj_id"]) for r in inp.local_icp if int(r["obj_id"]) in models)
    return max(sorted(n_views), key=n_views.__getitem__) if n_views else None


def tie_segments_to_object(inp: FusionInputs, models: Mapping[int, PreparedModel],
                           cfgs: Mapping[int, AnnotateConfig], cfg: AnnotateConfig) -> FusionInputs:
    """``inp`` with every SLAM track segment in one world frame, tied by the object.

    Each segment's converged local ICP views of the :func:`anchor_object` give its consensus
    ``T_seg_obj`` (:func:`robust_pose`, that object's gates from ``cfgs``, default ``cfg``);
    the segment with the most consensus views is the anchor, and every other segment's cameras
    move by ``C = T_world_obj @ inv(T_seg_obj)`` (the consensus's symmetric equivalent nearest
    the anchor's). A segment with fewer than ``min_instance_views`` consensus views cannot be
    tied: its frames lose their camera pose (camera row not tracked, with the reason) and
    their views. Unchanged with one segment."""
    seg_of = {f: inp.segments.get(f, 0) for f in inp.cams}
    oid = anchor_object(inp, models)
    if len(set(seg_of.values())) < 2 or oid is None:
        return inp
    ocfg, syms = cfgs.get(oid, cfg), models[oid].symmetries
    views = best_views(inp.local_icp, oid)
    consensus: dict[int, tuple[NDArray[np.float64], int]] = {}
    for seg in sorted(set(seg_of.values())):
        Ts = [inp.cams[f] @ T for f, T in views if seg_of[f] == seg]
        if Ts:
            T, inl = robust_pose(Ts, ocfg.outlier_rotation_deg, ocfg.outlier_translation_m, syms)
            consensus[seg] = (T, int(np.sum(inl)))
    anchor = max(sorted(consensus), key=lambda k: consensus[k][1]) if consensus else None
    cams, untied = dict(inp.cams), {}
    for f, seg in seg_of.items():
        n = consensus.get(seg, (None, 0))[1]
        if seg == anchor:
            continue
        if anchor is not None and n >= ocfg.min_instance_views:
            T_anchor = consensus[anchor][0]
            cams[f] = T_anchor @ invert_transform(canonical_representative(consensus[seg][0], T_anchor, syms)) @ cams[f]
        else:
            del cams[f]
            untied[f] = (f"lost track: track segment {seg} (restarted after lost frames) not tied to the object: "
                         f"{n} consensus views (< {ocfg.min_instance_views})")
    rows = [c | {"tracked": False, "T_world_cam": None, "reject_reason": untied[int(c["frame_id"])]}
            if int(c["frame_id"]) in untied else c for c in inp.camera_rows]
    return replace(inp, cams=cams, camera_rows=rows,
                   local_icp=[r for r in inp.local_icp if int(r["frame_id"]) in cams])


def anchored_to_object(inp: FusionInputs, models: Mapping[int, PreparedModel], cfgs: Mapping[int, AnnotateConfig],
                       cfg: AnnotateConfig) -> FusionInputs:
    """``inp`` with its tracked cameras re-anchored run by run onto the object with the most
    converged local ICP views (:mod:`selfpose.annotate.object_runs`; that object's lengths
    from ``cfgs``, default ``cfg``); unchanged when its runs agree or it has one run."""
    oid = anchor_object(inp, models)
    if oid is None:
        return inp
    ocfg, syms = cfgs.get(oid, cfg), models[oid].symmetries
    corr = anchor_corrections(
        best_views(inp.local_icp, oid), inp.cams, ocfg.object_run_gap, ocfg.min_instance_views,
        ocfg.outlier_rotation_deg, ocfg.outlier_translation_m, 0.5 * models[oid].model.diameter_m, syms,
        consensus=lambda Ts: robust_pose(Ts, ocfg.outlier_rotation_deg, ocfg.outlier_translation_m, syms),
        max_span=ocfg.object_run_span)
    return replace(inp, cams=apply_corrections(inp.cams, corr)) if corr else inp


def fuse_scene(inp: FusionInputs, models: Mapping[int, PreparedModel], cfg: AnnotateConfig) -> FusionResult:
    """Stage 6b over records: consensus instances, the global-registration fall-back for weak
    consensus, the joint refinement, the confirmed-view check (with its retry), the final
    acceptance and the fused cloud. Lengths (:mod:`selfpose.annotate.scale`): each object's own
    in its consensus and fall-back registration, the most predicted object's in the joint steps."""
    cfgs = resolve_for_rows(cfg, {oid: m.model.diameter_m for oid, m in models.items()}, inp.predictions,
                            inp.frames.values())
    if cfgs:  # the joint steps use the lengths of the object with most predictions
        n_pred = Counter(int(p["obj_id"]) for p in inp.predictions if int(p["obj_id"]) in cfgs)
        cfg = cfgs[max(sorted(n_pred), key=n_pred.__getitem__)]
    inp = tie_segments_to_object(inp, models, cfgs or {}, cfg)
    if cfg.anchor_object_runs:
        inp = anchored_to_object(inp, models, cfgs or {}, cfg)
    frames = FrameCache(inp.frames, cfg)
    state = consensus_instances(inp, models, frames, cfg, cfgs)
    registrations: dict[int, tuple | None] = {}  # each object registered from scratch once
    if cfg.global_registration_fallback:
        state = with_global_fallback(state, inp, models, frames, cfg, cfgs=cfgs, registrations=registrations)
    state = refine_jointly(state, inp, models, frames, cfg)
    state = replace(state, shares=view_shares(state, inp, models, cfg))
    state = retry_weakly_confirmed(state, inp, models, frames, cfg, cfgs, registrations)
    P, C, N = fused_cloud_arrays(state, cfg)
    return FusionResult(final_pose_rows(state, cfg), refined_camera_rows(inp, state, cfg), P, C, N, state.n_obs,
                        len({int(r["frame_id"]) for r in inp.local_icp}))


def read_fusion_inputs(frames_path: str | Path, predictions_path: str | Path, local_icp_path: str | Path,
                       camera_poses_path: str | Path) -> FusionInputs:
    """Stage 6b's input tables as :class:`FusionInputs`."""
    rows_f = {int(r["frame_id"]): r for r in frame_rows(frames_path)}
    cam_rows = read_table(camera_poses_path, CAMERA_POSES).to_pylist()
    cams = {int(c["frame_id"]): transform_from_list(c["T_world_cam"]) for c in cam_rows if c["tracked"]}
    loc = [r for r in read_table(local_icp_path, LOCAL_ICP).to_pylist()
           if r["converged"] and int(r["frame_id"]) in cams]
    preds = read_table(predictions_path, PREDICTIONS).select(
        ["frame_id", "inst_id", "obj_id", "T_cam_obj", "confidence", "mask_png"]).to_pylist()
    return FusionInputs(next(iter(rows_f.values()))["scene_id"] if rows_f else "", rows_f, cam_rows, cams, loc,
                        preds, any(c["tracked"] and c["source"].startswith("device") for c in cam_rows),
                        segments_from_rows(cam_rows))


@open3d_single_threaded()
def run_fusion(
    frames_path: str | Path,
    predictions_path: str | Path,
    local_icp_path: str | Path,
    camera_poses_path: str | Path,
    store_root: str | Path,
    out_dir: str | Path,
    cfg: AnnotateConfig,
    models: Mapping[int, PreparedModel],
) -> StageRecord:
    """Stage 6b's adapter: reads the tables, :func:`fuse_scene`, writes the fused_cloud,
    global_pose and camera_poses_refined tables and ``out_dir/fused_cloud.ply``. Open3D runs
    single-threaded (per-frame work on ``cfg.workers`` threads): the results do not depend on
    thread timing."""
    t0 = time.perf_counter()
    res = fuse_scene(read_fusion_inputs(frames_path, predictions_path, local_icp_path, camera_poses_path),
                     models, cfg)
    ref_cr = write_table(store_root, "camera_poses_refined", to_table(res.camera_rows, CAMERA_POSES))
    P, C, N = res.points, res.colors, res.normals
    cloud = {c: P[:, i].astype(np.float32) for i, c in enumerate("xyz")}
    cloud |= {c: C[:, i] for i, c in enumerate("rgb")}
    cloud |= {c: N[:, i].astype(np.float32) for i, c in enumerate(("nx", "ny", "nz"))}
    ref_c = write_table(store_root, "fused_cloud", to_table(cloud, FUSED_CLOUD))
    ref_g = write_table(store_root, "global_pose", to_table(res.pose_rows, GLOBAL_POSE))
    ply = write_ply(Path(out_dir) / "fused_cloud.ply", P, C, N)
    return StageRecord("fusion", {"fused_cloud": ref_c, "global_pose": ref_g, "camera_poses_refined": ref_cr},
                       time.perf_counter() - t0, res.n_frames,
                       {"n_instances": len(res.pose_rows), "n_fused_points": len(P), "ply": str(ply),
                        "n_object_observations": res.n_obs})
