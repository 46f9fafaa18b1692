"""Stage 7, pose solution for each viewpoint (Eq. 3) with masks and boxes rendered from the
model: ``T_cami_obj = inv(T_world_cami) @ T_world_obj``.

Per frame and instance the model is ray-cast at the label pose (rays from K through pixel
centres the OpenCV way, as selfpose.render; cast only inside the model's projected box): ``mask`` is every model pixel, ``mask_visib`` the ones that pass
the BOP depth test against the observed depth (object depth <= observed + ``visib_delta_m``,
or no observed depth). An object partly out of view keeps its masks and boxes inside the
image, while ``px_count_all`` and ``visib_fract`` count its whole silhouette, outside the
image too (BOP's ``scene_gt_info``, on a canvas three times the image). Each label is checked against the observed depth and rejected, with
the reason, when the object is out of view, when too few visible pixels agree with the
sensor, or when the sensor sees through the labelled object. Quality fields: global ICP
fitness/RMSE, this view's local ICP fitness/RMSE, multi-view agreement (ADD between the
label and this view's local ICP pose, minimised over the object's symmetries: a view that
converged to a symmetric equivalent of the label agrees with it). A label is also rejected when the view's own confident
local ICP pose (fitness >= ``view_check_min_fitness``) is more than ``max_view_disagreement_m``
from it and explains the observed depth better (:func:`explains_depth_better`): a camera that
drifted along the object's surface passes the depth check. A local pose that is fit but wrong
(ICP pulled onto the support surface, or slid along the object) explains the depth worse than
an accurate label and vetoes nothing.

A label is also rejected when a frame near it in the capture (``refutation_window_frames``)
sees at least as much of the same instance and most of that frame's visible model pixels
see behind the object (:func:`refuted_by_neighbours`): the two cameras share the track's
drift, so a world pose that one frame's depth refutes is wrong in the other too, even where
only a sliver of the object is visible there and happens to agree with the depth.
"""

from __future__ import annotations

import shutil
import time
from collections.abc import Collection, Mapping, Sequence
from pathlib import Path

import numpy as np
import open3d as o3d
from numpy.typing import NDArray

from selfpose.annotate.boxes import projected_box
from selfpose.annotate.collect import frame_rows, load_frame
from selfpose.annotate.modelset import PreparedModel
from selfpose.annotate.records import StageRecord
from selfpose.annotate.registration import ordered_map
from selfpose.annotate.scale import focal_px, resolve_for_poses
from selfpose.annotate.select import manual_override
from selfpose.annotate.symmetry import symmetric_add
from selfpose.camera import camera_rays
from selfpose.config import AnnotateConfig
from selfpose.geometry import (
    invert_transform,
    transform_from_list,
    transform_points,
    transform_to_list,
)
from selfpose.io import bop
from selfpose.io.schemas import CAMERA_POSES, GLOBAL_POSE, LABELS, LOCAL_ICP
from selfpose.io.store import read_table, to_table, write_table
from selfpose.render import box_intrinsics, canvas_box, mask_bbox

NAN = float("nan")


class BoxRenderer:
    """Ray-casts one posed model (world frame) only inside a pixel box: rays through pixel
    centres from K (selfpose.camera.camera_rays, cached per K and size), OpenCV convention."""

    def __init__(self, vertices_world: NDArray, faces: NDArray) -> None:
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor(np.asarray(vertices_world, np.float32)),
                                 o3d.core.Tensor(np.asarray(faces, np.uint32)))
        self._rays: dict[tuple, NDArray] = {}

    def depth(self, K: NDArray, width: int, height: int, T_world_cam: NDArray, box: list[float] | None
              ) -> NDArray[np.float32]:
        """(H, W) float32 depth (m, 0 = background) of the model, computed inside ``box`` only."""
        out = np.zeros((height, width), np.float32)
        if box is None:
            return out
        key = (tuple(np.round(np.asarray(K).reshape(-1), 9)), width, height)
        if key not in self._rays:
            self._rays = {key: camera_rays(K, width, height)}
        x0, y0, w, h = (int(v) for v in box)
        d_cam = self._rays[key][y0:y0 + h, x0:x0 + w].reshape(-1, 3)
        rays = np.empty((len(d_cam), 6), np.float32)
        rays[:, :3] = T_world_cam[:3, 3]
        rays[:, 3:] = d_cam @ T_world_cam[:3, :3].T
        t = self.scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        out[y0:y0 + h, x0:x0 + w] = np.where(np.isfinite(t), t, 0.0).reshape(h, w)
        return out

    def silhouette_px(self, K: NDArray, T_world_cam: NDArray, box: tuple[int, int, int, int]) -> int:
        """Pixels of the model's silhouette inside the pixel box ``(x0, y0, x1, y1)`` (end
        exclusive), which may reach outside the image: rays through those pixel centres."""
        x0, y0, x1, y1 = box
        d_cam = camera_rays(box_intrinsics(K, box), x1 - x0, y1 - y0).reshape(-1, 3)
        rays = np.empty((len(d_cam), 6), np.float32)
        rays[:, :3] = T_world_cam[:3, 3]
        rays[:, 3:] = d_cam @ T_world_cam[:3, :3].T
        return int(np.isfinite(self.scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()).sum())


def truncated_box(model: PreparedModel, T_cam_obj: NDArray, K: NDArray, width: int, height: int
                  ) -> tuple[int, int, int, int] | None:
    """The model's projected box ``(x0, y0, x1, y1)`` (pixels, end exclusive, 2 px margin) on
    BOP's canvas of three times the image around it, when it reaches outside the image
    (None: inside the image, or nothing in front of the camera): :func:`selfpose.render.canvas_box`
    of the model's samples in front of the camera."""
    p = transform_points(T_cam_obj, model.points)
    return canvas_box(p[p[:, 2] > 1e-3], K, width, height, margin_px=2)


def with_truncation(chk: dict, n_silhouette_px: int) -> dict:
    """:func:`depth_check`'s result for an object that reaches outside the image, as BOP's
    ``scene_gt_info`` counts it: ``px_count_all`` is the whole silhouette (``n_silhouette_px``,
    in and outside the image) and ``visib_fract`` the visible pixels' share of it; the masks
    and boxes stay inside the image."""
    n_all = max(int(n_silhouette_px), chk["px_count_all"])
    return chk | {"px_count_all": n_all, "visib_fract": chk["px_count_visib"] / n_all if n_all else 0.0}


def depth_check(
    d_model: NDArray[np.float32], d_obs: NDArray[np.float32], cfg: AnnotateConfig
) -> dict:
    """Masks, counts and depth agreement of one rendered label against the observed depth."""
    full = d_model > 0
    valid = d_obs > 0
    visib = full & (~valid | (d_model - d_obs <= cfg.visib_delta_m))
    vv = visib & valid
    res = d_obs[vv] - d_model[vv]
    n_full_valid = int((full & valid).sum())
    see = full & valid & (d_obs > d_model + cfg.agree_tolerance_m)
    return {
        "mask": full, "mask_visib": visib,
        "px_count_all": int(full.sum()), "px_count_valid": n_full_valid, "px_count_visib": int(visib.sum()),
        "visib_fract": float(visib.sum() / full.sum()) if full.any() else 0.0,
        "depth_inlier_fraction": float(np.mean(np.abs(res) < cfg.agree_tolerance_m)) if len(res) else 0.0,
        "depth_see_through_fraction": float(see.sum() / n_full_valid) if n_full_valid else 0.0,
        "depth_median_abs_residual_m": float(np.median(np.abs(res))) if len(res) else NAN,
    }


def explains_depth_better(chk: dict, other: dict) -> bool:
    """Whether the pose behind :func:`depth_check` result ``chk`` agrees with the observed depth
    better than the one behind ``other``: at least as large a share of its visible pixels within
    ``agree_tolerance_m`` and a smaller median absolute residual (metres). A pose without visible
    observed pixels explains nothing."""
    if not np.isfinite(chk["depth_median_abs_residual_m"]):
        return False
    if not np.isfinite(other["depth_median_abs_residual_m"]):
        return True
    return (chk["depth_inlier_fraction"] >= other["depth_inlier_fraction"]
            and chk["depth_median_abs_residual_m"] < other["depth_median_abs_residual_m"])


def reject_reason(chk: dict, cfg: AnnotateConfig, view_fitness: float = NAN, view_disagreement_m: float = NAN,
                  view_chk: dict | None = None) -> str:
    """Why a rendered label must not be written ("" when it passes). ``view_fitness`` and
    ``view_disagreement_m`` (metres, ADD): the view's own converged local ICP pose nearest the
    label, its fitness and its distance to the label (NaN without one). ``view_chk``: that
    local pose's :func:`depth_check` against the same observed depth; the local pose vetoes the
    label only when it :func:`explains_depth_better` (None: not rendered, the local pose is
    taken to explain it better)."""
    if chk["px_count_all"] == 0 or not chk["mask"].any():
        return "object out of view"
    if not visible_enough(chk, cfg):
        return f"object barely visible ({chk['px_count_visib']} px, visib_fract {chk['visib_fract']:.2f})"
    if chk["depth_inlier_fraction"] < cfg.min_depth_inlier_fraction:
        return (f"label disagrees with observed depth: {chk['depth_inlier_fraction']:.2f} of visible px agree "
                f"(< {cfg.min_depth_inlier_fraction})")
    if chk["depth_see_through_fraction"] > cfg.max_see_through_fraction:
        return (f"label disagrees with observed depth: sensor sees behind the object on "
                f"{chk['depth_see_through_fraction']:.2f} of its px")
    if (view_fitness >= cfg.view_check_min_fitness and view_disagreement_m > cfg.max_view_disagreement_m
            and (view_chk is None or explains_depth_better(view_chk, chk))):
        return (f"label disagrees with the view's own local ICP pose: {1000 * view_disagreement_m:.1f} mm apart "
                f"(> {1000 * cfg.max_view_disagreement_m:.0f} mm, local ICP fitness {view_fitness:.2f}), which "
                "explains the observed depth better")
    return ""


# a frame refutes a label of its neighbours when fewer than this share of its own visible
# model pixels agree with its depth: the depth contradicts most of the object
REFUTING_MAX_INLIER_FRACTION = 0.5


def visible_enough(chk: dict, cfg: AnnotateConfig) -> bool:
    """Whether a label's :func:`depth_check` ``chk`` shows enough of the object to be checked:
    at least ``cfg.min_visib_px`` visible pixels and a visible share ``cfg.min_visib_fract``."""
    return chk["px_count_visib"] >= cfg.min_visib_px and chk["visib_fract"] >= cfg.min_visib_fract


def refutes(chk: dict, cfg: AnnotateConfig) -> bool:
    """Whether a label's :func:`depth_check` ``chk`` refutes its pose: the object is in view
    and :func:`visible_enough`, and fewer than :data:`REFUTING_MAX_INLIER_FRACTION` of its
    visible pixels agree with the observed depth."""
    return (chk["px_count_all"] > 0 and visible_enough(chk, cfg)
            and chk["depth_inlier_fraction"] < REFUTING_MAX_INLIER_FRACTION)


def refuted_by_neighbours(
    rows: Sequence[Mapping], refuting: Collection[tuple[int, int]], position: Mapping[int, int], window: int
) -> dict[tuple[int, int], str]:
    """The accepted labels that a nearby frame refutes.

    Args:
        rows: label rows (``frame_id``, ``instance``, ``accepted``, ``px_count_visib``).
        refuting: (frame_id, instance) of the rows whose own depth refutes the label pose
            (:func:`refutes`).
        position: {frame_id: index in capture order}.
        window: frames either side that are searched (0: none).

    Returns:
        {(frame_id, instance): reason} for each accepted row with a refuting row of the same
        instance at most ``window`` positions away that has at least as many visible pixels
        (the nearest such one is named).
    """
    if window <= 0 or not refuting:
        return {}
    by_instance: dict[int, list[tuple[int, int, int]]] = {}
    for r in rows:
        key = (int(r["frame_id"]), int(r["instance"]))
        if key in refuting:
            by_instance.setdefault(key[1], []).append((position[key[0]], key[0], int(r["px_count_visib"])))
    out = {}
    for r in rows:
        inst, fid = int(r["instance"]), int(r["frame_id"])
        if not r["accepted"] or inst not in by_instance:
            continue
        p = position[fid]
        near = [(abs(q - p), f) for q, f, px in by_instance[inst]
                if abs(q - p) <= window and px >= int(r["px_count_visib"])]
        if near:
            gap, f = min(near)
            out[(fid, inst)] = (f"label refuted by frame {f}, {gap} frames away: it sees at least as much of the "
                                f"object and its depth contradicts most of it")
    return out


def cropped_masks(mask: NDArray[np.bool_], mask_visib: NDArray[np.bool_], box: list[float]) -> tuple:
    """(row0, col0, mask crop, mask_visib crop): two (H, W) bool masks cut to ``box``
    (``mask``'s :func:`~selfpose.render.mask_bbox`, [x, y, w, h]; ``mask_visib`` lies inside
    ``mask``), to keep a capture's masks in memory until stage 7 has decided every label. An
    empty box ([-1, -1, -1, -1]) keeps nothing."""
    x, y, w, h = (int(v) for v in box)
    if w <= 0 or h <= 0:
        return 0, 0, mask[:0, :0], mask_visib[:0, :0]
    return y, x, mask[y:y + h, x:x + w].copy(), mask_visib[y:y + h, x:x + w].copy()


def uncropped_masks(cropped: tuple, shape: tuple[int, int]) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    """The two (H, W) = ``shape`` bool masks of :func:`cropped_masks`' result."""
    r0, c0, m, mv = cropped
    out = np.zeros(shape, dtype=bool), np.zeros(shape, dtype=bool)
    out[0][r0:r0 + m.shape[0], c0:c0 + m.shape[1]] = m
    out[1][r0:r0 + m.shape[0], c0:c0 + m.shape[1]] = mv
    return out


def view_depth_check(renderer: BoxRenderer, model: PreparedModel, T_world_obj: NDArray, T_cam_obj: NDArray,
                     K: NDArray, frame_row: dict, depth_obs: NDArray[np.float32], cfg: AnnotateConfig) -> dict:
    """:func:`depth_check` of the object at a view's own pose ``T_cam_obj`` (4x4, metres, e.g.
    its local ICP pose) against that view's observed depth (H, W), metres. ``renderer`` holds the
    model at the label pose ``T_world_obj``; it is cast from the camera pose that puts the object
    at ``T_cam_obj``: ``T_world_obj @ inv(T_cam_obj)``."""
    w, h = frame_row["width"], frame_row["height"]
    box = projected_box(model, T_cam_obj, K, w, h, 2)
    d = renderer.depth(K, w, h, T_world_obj @ invert_transform(T_cam_obj), box)
    return depth_check(d, depth_obs, cfg)


def instance_lengths(cfg: AnnotateConfig, insts: list[dict], cam_rows: Mapping[int, dict], rows_f: list[dict],
                     models: Mapping[int, PreparedModel]) -> dict[int, AnnotateConfig]:
    """{instance: ``cfg`` resolved for its object} for each accepted global_pose row, at the
    median depth of the object in the tracked cameras (``cam_rows`` by frame_id) and the
    frames' focal length (:mod:`selfpose.annotate.scale`)."""
    cams = [transform_from_list(c["T_world_cam"]) for c in cam_rows.values() if c["tracked"]]
    out = {}
    for g in insts:
        if g["accepted"] and cams and rows_f:
            T_wo = transform_from_list(g["T_world_obj"])
            out[int(g["instance"])] = resolve_for_poses(
                cfg, models[int(g["obj_id"])].model.diameter_m, [invert_transform(T) @ T_wo for T in cams],
                focal_px(rows_f))
    return out


def run_labels(
    frames_path: str | Path,
    camera_poses_path: str | Path,
    global_pose_path: str | Path,
    local_icp_path: str | Path,
    store_root: str | Path,
    out_dir: str | Path,
    cfg: AnnotateConfig,
    models: Mapping[int, PreparedModel],
    manual: Mapping[int, bool | dict[int, bool]] | None = None,
) -> StageRecord:
    """Stage 7: the labels table and the BOP labels in ``out_dir`` (scene_gt.json,
    scene_gt_info.json, mask/, mask_visib/, scene_camera.json with the camera poses used).
    ``manual``: the stage-4 override file (:func:`selfpose.annotate.select.read_selection_file`);
    a label it drops (``false``) is rejected as ``manual: dropped``, with its quality fields."""
    t0 = time.perf_counter()
    out_dir = Path(out_dir)
    rows_f = frame_rows(frames_path)
    cam_rows = {int(c["frame_id"]): c for c in read_table(camera_poses_path, CAMERA_POSES).to_pylist()}
    insts = read_table(global_pose_path, GLOBAL_POSE).to_pylist()
    loc: dict[int, list[dict]] = {}
    for r in read_table(local_icp_path, LOCAL_ICP).to_pylist():
        loc.setdefault(int(r["frame_id"]), []).append(r)
    renderers = {}
    for g in insts:
        if g["accepted"]:
            m = models[int(g["obj_id"])].model
            renderers[int(g["instance"])] = BoxRenderer(
                transform_points(transform_from_list(g["T_world_obj"]), m.vertices), m.faces)
    for sub in ("mask", "mask_visib"):
        shutil.rmtree(out_dir / sub, ignore_errors=True)
    cfgs = instance_lengths(cfg, insts, cam_rows, rows_f, models)
    def frame_labels(r: dict) -> tuple[int, bop.FrameCamera, list[dict], dict[int, tuple], set[tuple[int, int]]]:
        """One frame's label rows, its accepted labels' masks {row index: (mask, mask_visib)}
        and the (frame_id, instance) of its rows whose depth refutes their pose."""
        rows: list[dict] = []
        masks: dict[int, tuple] = {}
        refuting: set[tuple[int, int]] = set()
        fid = int(r["frame_id"])
        c = cam_rows.get(fid)
        K = np.asarray(r["cam_K"], dtype=np.float64).reshape(3, 3)
        tracked = c is not None and c["tracked"]
        T_wc = transform_from_list(c["T_world_cam"]) if tracked else None
        cam = bop.FrameCamera(K, float(r["depth_scale_m"]), T_wc)
        f = load_frame(r, cfg, with_rgb=False) if tracked and renderers else None
        for g in insts:
            T_wo = transform_from_list(g["T_world_obj"])
            row = {"scene_id": r["scene_id"], "frame_id": fid, "instance": g["instance"], "gt_id": -1,
                   "obj_id": g["obj_id"], "T_cam_obj": transform_to_list(np.eye(4)),
                   "bbox_obj": [-1.0] * 4, "bbox_visib": [-1.0] * 4, "px_count_all": 0, "px_count_valid": 0,
                   "px_count_visib": 0, "visib_fract": 0.0, "global_icp_fitness": g["fitness"],
                   "global_icp_rmse": g["inlier_rmse"], "local_icp_fitness": NAN, "local_icp_rmse": NAN,
                   "multiview_agreement_m": NAN, "depth_inlier_fraction": 0.0, "depth_see_through_fraction": 0.0,
                   "depth_median_abs_residual_m": NAN, "accepted": False, "reject_reason": ""}
            if not g["accepted"]:
                row["reject_reason"] = f"no global pose: {g['reject_reason']}"
                rows.append(row)
                continue
            if not tracked:
                row["reject_reason"] = f"no camera pose: {c['reject_reason'] if c else 'frame not tracked'}"
                rows.append(row)
                continue
            T_co = invert_transform(T_wc) @ T_wo
            row["T_cam_obj"] = transform_to_list(T_co)
            box = projected_box(models[int(g["obj_id"])], T_co, K, r["width"], r["height"], 2)
            d_model = renderers[int(g["instance"])].depth(K, r["width"], r["height"], T_wc, box)
            icfg = cfgs[int(g["instance"])]
            chk = depth_check(d_model, f.depth, icfg)
            model = models[int(g["obj_id"])]
            outside = truncated_box(model, T_co, K, r["width"], r["height"])
            if outside is not None:  # partly out of view: visib_fract over the whole silhouette
                chk = with_truncation(chk, renderers[int(g["instance"])].silhouette_px(K, T_wc, outside))
            same = [lr for lr in loc.get(fid, []) if int(lr["obj_id"]) == int(g["obj_id"]) and lr["converged"]]
            view_chk = None
            if same:
                adds_ = [symmetric_add(transform_from_list(lr["T_cam_obj"]), T_co, model.eval_points,
                                       model.symmetries) for lr in same]
                k = int(np.argmin(adds_))
                row.update(local_icp_fitness=same[k]["fitness"], local_icp_rmse=same[k]["inlier_rmse"],
                           multiview_agreement_m=float(adds_[k]))
                if same[k]["fitness"] >= icfg.view_check_min_fitness and adds_[k] > icfg.max_view_disagreement_m:
                    view_chk = view_depth_check(renderers[int(g["instance"])], model, T_wo,
                                                transform_from_list(same[k]["T_cam_obj"]), K, r, f.depth, icfg)
            if refutes(chk, icfg):
                refuting.add((fid, int(g["instance"])))
            row.update({k: v for k, v in chk.items() if k in LABELS.names})
            row["bbox_obj"] = [float(v) for v in mask_bbox(chk["mask"])]
            row["bbox_visib"] = [float(v) for v in mask_bbox(chk["mask_visib"])]
            reason = reject_reason(chk, icfg, row["local_icp_fitness"], row["multiview_agreement_m"], view_chk)
            if manual_override(manual, fid, int(g["obj_id"])) is False:
                reason = "manual: dropped" + (f" ({reason})" if reason else "")
            row["reject_reason"] = reason
            if not reason:
                row["accepted"] = True
                masks[len(rows)] = cropped_masks(chk["mask"], chk["mask_visib"], row["bbox_obj"])
            rows.append(row)
        return fid, cam, rows, masks, refuting

    # per frame on cfg.workers threads (ray casts and depth checks of distinct frames)
    per_frame = ordered_map(frame_labels, rows_f, cfg.workers)
    position = {int(r["frame_id"]): i for i, r in enumerate(rows_f)}
    refuted = refuted_by_neighbours([row for _, _, rs, _, _ in per_frame for row in rs],
                                    set().union(*(ref for *_, ref in per_frame)), position,
                                    cfg.refutation_window_frames)

    def write_frame(item: tuple) -> tuple[int, bop.FrameCamera, list[dict], list, list]:
        """The frame's rows with the refuted labels rejected, its accepted labels numbered
        (gt_id) with their masks written; (frame_id, camera, rows, GT instances, GT infos)."""
        fid, cam, rows_, masks, _ = item
        gts, infos = [], []
        for i, row in enumerate(rows_):
            if not row["accepted"]:
                continue
            why = refuted.get((fid, int(row["instance"])))
            if why:
                rows_[i] = {**row, "accepted": False, "reject_reason": why}
                continue
            gt_id = len(gts)
            row["gt_id"] = gt_id
            gts.append(bop.GtInstance(int(row["obj_id"]), transform_from_list(row["T_cam_obj"])))
            infos.append(bop.GtInfo([int(v) for v in row["bbox_obj"]], [int(v) for v in row["bbox_visib"]],
                                    row["px_count_all"], row["px_count_valid"], row["px_count_visib"],
                                    row["visib_fract"]))
            mask, mask_visib = uncropped_masks(masks[i], (int(rows_f[position[fid]]["height"]),
                                                          int(rows_f[position[fid]]["width"])))
            bop.write_mask(out_dir, fid, gt_id, mask, visib=False)
            bop.write_mask(out_dir, fid, gt_id, mask_visib, visib=True)
        return fid, cam, rows_, gts, infos

    # mask PNGs of distinct frames on cfg.workers threads
    rows, scene_gt, scene_info, cams_out = [], {}, {}, {}
    for fid, cam, frame_rows_, gts, infos in ordered_map(write_frame, per_frame, cfg.workers):
        cams_out[fid], scene_gt[fid], scene_info[fid] = cam, gts, infos
        rows += frame_rows_
    bop.write_scene_gt(out_dir / "scene_gt.json", scene_gt)
    bop.write_scene_gt_info(out_dir / "scene_gt_info.json", scene_info)
    bop.write_scene_camera(out_dir, cams_out)
    ref = write_table(store_root, "labels", to_table(rows, LABELS))
    n_acc = sum(r["accepted"] for r in rows)
    return StageRecord("labels", {"labels": ref}, time.perf_counter() - t0, len(rows_f),
                       {"n_labels": n_acc, "n_rejected": len(rows) - n_acc,
                        "n_frames_labelled": len({r["frame_id"] for r in rows if r["accepted"]})})
