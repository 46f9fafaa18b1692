"""Stage 6b, point-cloud fusion and global ICP optimisation (Eq. 2).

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
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import open3d as o3d
from numpy.typing import NDArray

from selfpose.annotate.collect import frame_rows, load_frame
from selfpose.annotate.global_registration import (
    clean_object_cloud,
    fuse_segmented_views,
    register_globally,
)
from selfpose.annotate.icp import multiscale_icp, point_to_plane_quality
from selfpose.annotate.masks import decode_mask
from selfpose.annotate.modelset import PreparedModel
from selfpose.annotate.objectgraph import refine_with_objects
from selfpose.annotate.records import StageRecord
from selfpose.annotate.registration import open3d_single_threaded, ordered_map
from selfpose.annotate.slam import prepare_odometry_frames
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
from selfpose.metrics import add


def group_instances(T_world: list[NDArray[np.float64]], diameter_m: float) -> list[int]:
    """Instance index per world estimate (greedy: joins the first group whose running mean
    position is within half the diameter)."""
    centres: list[NDArray] = []
    counts: list[int] = []
    out = []
    for T in T_world:
        t = T[:3, 3]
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
    T_world: list[NDArray[np.float64]], rot_deg: float, trans_m: float
) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """Consensus of (M) 4x4 estimates: (T_world_obj, inlier mask (M,))."""
    Ts = np.asarray(T_world)
    R, t = Ts[:, :3, :3], Ts[:, :3, 3]

    def agree(Rc, tc):
        ang = np.rad2deg(np.arccos(np.clip((np.einsum("ij,mij->m", Rc, R) - 1) / 2, -1, 1)))
        return (ang < rot_deg) & (np.linalg.norm(t - tc, axis=1) < trans_m)

    sub = np.linspace(0, len(Ts) - 1, min(len(Ts), 60)).astype(int)
    votes = [agree(R[i], t[i]).sum() for i in sub]
    seed = sub[int(np.argmax(votes))]
    Rc, tc = R[seed], t[seed]
    inl = agree(Rc, tc)
    for _ in range(3):
        Rc = average_rotations(R[inl])
        tc = np.median(t[inl], axis=0)
        new = agree(Rc, tc)
        if not new.any():
            break
        if np.array_equal(new, inl):
            break
        inl = new
    return make_transform(Rc, tc), inl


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


def register_from_scratch(preds: list[dict], masks: Mapping, cams: Mapping[int, NDArray], rows_f: Mapping,
                          frame_cache: dict, model: PreparedModel, cfg: AnnotateConfig):
    """Stage 6 without usable per-view poses: fuse the segmented points of every tracked view
    with a prediction, clean the cloud (floor, strays), register the model globally
    (selfpose.annotate.global_registration), then Eq. 2 on the points near the model.

    Returns (T_first, T_world_obj, fitness, RMSE, views_pts, fused cloud), or None when too
    few points or no hypothesis."""
    views, per_view = [], []
    for p in preds:
        fid = int(p["frame_id"])
        f = frame_cache.get(fid) or frame_cache.setdefault(fid, load_frame(rows_f[fid], cfg))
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
    confirms when its local pose is within ``cfg.max_view_disagreement_m`` (ADD) of the label
    ``inv(T_world_cam) @ T_world_obj`` that stage 7 would write. NaN share when n is 0."""
    T_wo = transform_from_list(g["T_world_obj"])
    per_view: dict[int, list[NDArray]] = {}
    for r in loc:
        fid = int(r["frame_id"])
        if int(r["obj_id"]) != int(g["obj_id"]) or fid not in cams or r["fitness"] < cfg.view_check_min_fitness:
            continue
        T_co = transform_from_list(r["T_cam_obj"])
        if np.linalg.norm((cams[fid] @ T_co)[:3, 3] - T_wo[:3, 3]) < 0.5 * model.model.diameter_m:
            per_view.setdefault(fid, []).append(T_co)
    if not per_view:
        return float("nan"), 0
    ok = [min(add(T, invert_transform(cams[fid]) @ T_wo, model.eval_points) for T in Ts) <= cfg.max_view_disagreement_m
          for fid, Ts in per_view.items()]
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
    """Stage 6b: fused_cloud and global_pose tables, ``out_dir/fused_cloud.ply``. Open3D runs
    single-threaded (per-frame work on ``cfg.workers`` threads): the results do not depend on
    thread timing."""
    t0 = time.perf_counter()
    rows_f = {int(r["frame_id"]): r for r in frame_rows(frames_path)}
    cam_rows = read_table(camera_poses_path, CAMERA_POSES).to_pylist()
    cams = {int(c["frame_id"]): transform_from_list(c["T_world_cam"]) for c in cam_rows if c["tracked"]}
    device = any(c["tracked"] and c["source"].startswith("device") for c in cam_rows)
    motion_weight = cfg.graph_motion_weight_device if device else cfg.graph_motion_weight_slam
    loc = [r for r in read_table(local_icp_path, LOCAL_ICP).to_pylist()
           if r["converged"] and int(r["frame_id"]) in cams]
    preds = read_table(predictions_path, PREDICTIONS).select(
        ["frame_id", "inst_id", "obj_id", "confidence", "mask_png"]).to_pylist()
    masks = {(int(p["frame_id"]), int(p["inst_id"])): p["mask_png"] for p in preds}
    scene_id = next(iter(rows_f.values()))["scene_id"] if rows_f else ""
    pose_rows, cloud_p, cloud_c, cloud_n = [], [], [], []
    frame_cache: dict = {}
    per_instance: dict[int, tuple] = {}
    instance = 0
    for oid in sorted({int(r["obj_id"]) for r in loc}):
        model = models[oid]
        views = [r for r in loc if int(r["obj_id"]) == oid]
        Tw = [cams[int(r["frame_id"])] @ transform_from_list(r["T_cam_obj"]) for r in views]
        groups = group_instances(Tw, model.model.diameter_m)
        for g in sorted(set(groups)):
            idx = [i for i, gi in enumerate(groups) if gi == g]
            T_first, inl = robust_pose([Tw[i] for i in idx], cfg.outlier_rotation_deg, cfg.outlier_translation_m)
            def view_points(r: dict, model: PreparedModel = model) -> tuple[int, NDArray, NDArray, object]:
                """(frame_id, the view's depth points near the model at its local pose, their colours, frame)."""
                fid = int(r["frame_id"])
                f = frame_cache.get(fid) or load_frame(rows_f[fid], cfg)
                P, pix = backproject_depth(f.depth, f.K, decode_mask(masks[(fid, int(r["inst_id"]))]))
                d, _ = model.kdtree.query(transform_points(invert_transform(transform_from_list(r["T_cam_obj"])), P),
                                          distance_upper_bound=cfg.fusion_distance_m)
                near = np.isfinite(d)
                return fid, P[near], (f.rgb[pix[near, 0], pix[near, 1]] / 255.0 if f.rgb is not None
                                      else np.full((near.sum(), 3), 0.5)), f

            views_pts = []  # the inlier views' points, on cfg.workers threads, in view order
            for fid, P, C, f in ordered_map(view_points, [views[i] for i, ok in zip(idx, inl, strict=True) if ok],
                                            cfg.workers):
                frame_cache.setdefault(fid, f)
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
            pose_rows.append({
                "scene_id": scene_id, "instance": instance, "obj_id": oid,
                "T_world_obj_first": transform_to_list(T_first), "T_world_obj": transform_to_list(T_final),
                "n_views": int(inl.sum()), "n_outlier_views": int((~inl).sum()), "fitness": fit,
                "inlier_rmse": rmse, "n_fused_points": n_pts, "accepted": reason == "", "reject_reason": reason,
            })
            per_instance[instance] = (model, views_pts, pcd)
            instance += 1
    def fall_back(force: set[int]) -> None:
        """Global registration for each object whose per-view consensus is weak (or in ``force``):
        it replaces the object's accepted instances (pose_rows and per_instance updated)."""
        nonlocal instance
        for oid in sorted({int(p["obj_id"]) for p in preds} & set(models)):
            best: dict[int, dict] = {}  # the most confident prediction of the object per tracked view
            for p in preds:
                fid = int(p["frame_id"])
                if int(p["obj_id"]) == oid and fid in cams and p["confidence"] > best.get(fid, {}).get("confidence", -1):
                    best[fid] = p
            mine = [best[f] for f in sorted(best)]
            if not mine or (oid not in force and any(
                    g["obj_id"] == oid and g["accepted"] and g["fitness"] >= cfg.global_min_fitness
                    and g["n_views"] >= cfg.global_fallback_view_share * len(mine) for g in pose_rows)):
                continue
            got = register_from_scratch(mine, masks, cams, rows_f, frame_cache, models[oid], cfg)
            if got is None:
                continue
            T_first, T_final, fit, rmse, views_pts, pcd = got
            why = "labels confirmed by too few views" if oid in force else "weak view consensus"
            for g in pose_rows:  # the per-view consensus gives way to the global registration
                if g["obj_id"] == oid and g["accepted"]:
                    g.update(accepted=False, reject_reason=f"replaced by global registration ({why})")
            pose_rows.append({
                "scene_id": scene_id, "instance": instance, "obj_id": oid,
                "T_world_obj_first": transform_to_list(T_first), "T_world_obj": transform_to_list(T_final),
                "n_views": len(views_pts), "n_outlier_views": len(mine) - len(views_pts), "fitness": fit,
                "inlier_rmse": rmse, "n_fused_points": len(pcd.points), "accepted": True, "reject_reason": "",
            })
            per_instance[instance] = (models[oid], views_pts, pcd)
            instance += 1

    def refine_jointly() -> tuple[dict[int, NDArray], int]:
        """Joint refinement of cameras and objects from the tracked cameras, then the final
        fusion and Eq. 2 with the refined cameras (pose_rows and per_instance updated):
        (refined T_world_cam per frame, number of object observations)."""
        cams_refined, n_obs = dict(cams), 0
        graph_in = [(g["instance"], models[g["obj_id"]], transform_from_list(g["T_world_obj"]))
                    for g in pose_rows if g["accepted"] and g["fitness"] >= cfg.graph_min_fitness]
        if not (cfg.object_pose_graph and graph_in and len(cams) > 1):
            return cams_refined, n_obs
        frames = ordered_map(lambda fid: frame_cache.get(fid) or load_frame(rows_f[fid], cfg, with_rgb=False),
                             sorted(cams), cfg.workers)
        od, infos = prepare_odometry_frames(frames, cfg), {}
        priors: dict[int, list] = {}  # the converged local ICP poses: rescue starts independent of the track
        for r in loc:
            priors.setdefault(int(r["frame_id"]), []).append(transform_from_list(r["T_cam_obj"]))
        for k in range(cfg.graph_rounds):
            cams_refined, objs, obs = refine_with_objects(frames, cams_refined, graph_in, cfg, wide=k == 0,
                                                          odometry_frames=od, motion_weight=motion_weight,
                                                          motion_information_cache=infos, priors=priors)
            graph_in = [(i, m, objs[i]) for i, m, _ in graph_in]
        for g in pose_rows:
            if g["instance"] in objs:
                model, views_pts, _ = per_instance[g["instance"]]
                pcd = fuse_views(views_pts, cams_refined, cfg)
                if cfg.graph_reregister:
                    T, fit, rmse = register_model(pcd, model, objs[g["instance"]], cfg)
                else:  # the graph's object node is consistent with the refined cameras: keep it
                    T = objs[g["instance"]]
                    fit, rmse = point_to_plane_quality(np.asarray(pcd.points), model.o3d_cloud, invert_transform(T),
                                                       cfg.global_icp_thresholds_m[-1], model.kdtree)
                per_instance[g["instance"]] = (model, views_pts, pcd)
                g.update(T_world_obj=transform_to_list(T), fitness=fit, inlier_rmse=rmse, n_fused_points=len(pcd.points))
        return cams_refined, len(obs)

    if cfg.global_registration_fallback:
        fall_back(set())
    cams_refined, n_obs = refine_jointly()
    # A global pose that too few of its views' own confident local ICP poses confirm (the
    # track drifted): the global registration gets a chance; the better-confirmed one is kept.
    shares = {g["instance"]: confirmed_view_share(g, loc, cams_refined, models[g["obj_id"]], cfg)
              for g in pose_rows if g["accepted"]}
    weak = {g["obj_id"] for g in pose_rows if g["accepted"] and shares[g["instance"]][1] >= cfg.view_check_min_views
            and shares[g["instance"]][0] < cfg.min_confirmed_view_share}
    if cfg.global_registration_fallback and weak:
        saved = ([dict(g) for g in pose_rows], dict(per_instance), instance, cams_refined, n_obs)
        fall_back(weak)
        cams_refined, n_obs = refine_jointly()
        new = {g["instance"]: confirmed_view_share(g, loc, cams_refined, models[g["obj_id"]], cfg)
               for g in pose_rows if g["accepted"] and g["instance"] not in shares}
        old_best = {oid: max(shares[g["instance"]][0] for g in saved[0] if g["accepted"] and g["obj_id"] == oid)
                    for oid in weak}
        new_best = {oid: max((new[g["instance"]][0] for g in pose_rows if g["instance"] in new and g["obj_id"] == oid),
                             default=-1.0) for oid in weak}
        if all(new_best[oid] > old_best[oid] for oid in weak):
            shares |= new
        else:  # the global registration is confirmed no better: the consensus stays
            rows_before, inst_before, instance, cams_refined, n_obs = saved
            pose_rows[:] = rows_before
            per_instance.clear()
            per_instance.update(inst_before)
    for g in pose_rows:
        if g["instance"] in shares:
            share, n_conf = shares[g["instance"]]
            g.update(confirmed_view_share=share, n_confident_views=n_conf)
    for g in pose_rows:
        if g["accepted"] and g["fitness"] < cfg.global_min_fitness:
            g["accepted"] = False
            g["reject_reason"] = f"global ICP failed: fitness {g['fitness']:.2f} < {cfg.global_min_fitness}"
        model, views_pts, pcd = per_instance[g["instance"]]
        if len(pcd.points):
            pn = estimate_cloud_normals(pcd, cfg)
            cams_c = np.mean([cams_refined[fid][:3, 3] for fid, _, _ in views_pts], axis=0)
            pn[np.einsum("nd,nd->n", pn, cams_c - np.asarray(pcd.points)) < 0] *= -1
            cloud_p.append(np.asarray(pcd.points))
            cloud_c.append(np.asarray(pcd.colors))
            cloud_n.append(pn)
    for c in cam_rows:
        fid = int(c["frame_id"])
        if fid in cams_refined:
            c["T_world_cam"] = transform_to_list(cams_refined[fid])
            if cfg.object_pose_graph and n_obs:
                c["source"] = f"{c['source']}+objects"
    ref_cr = write_table(store_root, "camera_poses_refined", to_table(cam_rows, CAMERA_POSES))
    P = np.concatenate(cloud_p) if cloud_p else np.zeros((0, 3))
    C = (np.concatenate(cloud_c) * 255).round().astype(np.uint8) if cloud_c else np.zeros((0, 3), np.uint8)
    N = np.concatenate(cloud_n) if cloud_n else np.zeros((0, 3))
    cloud = {c: P[:, i].astype(np.float32) for i, c in enumerate("xyz")}
    cloud |= {c: C[:, i] for i, c in enumerate("rgb")}
    cloud |= {c: N[:, i].astype(np.float32) for i, c in enumerate(("nx", "ny", "nz"))}
    ref_c = write_table(store_root, "fused_cloud", to_table(cloud, FUSED_CLOUD))
    ref_g = write_table(store_root, "global_pose", to_table(pose_rows, GLOBAL_POSE))
    ply = write_ply(Path(out_dir) / "fused_cloud.ply", P, C, N)
    return StageRecord("fusion", {"fused_cloud": ref_c, "global_pose": ref_g, "camera_poses_refined": ref_cr},
                       time.perf_counter() - t0,
                       len({int(r["frame_id"]) for r in loc}),
                       {"n_instances": len(pose_rows), "n_fused_points": len(P), "ply": str(ply),
                        "n_object_observations": n_obs})
