"""Camera tracking on the real 7-Scenes kitchen frames 500-999 (``../shared/data``), in one
run: ours (each SLAM method of stage 6a: ``model``, frame-to-model with relocalisation, and
``odometry``, the odometry chain with loop closures and pose graph), Open3D frame-to-frame
RGB-D odometry, and Open3D's frame-to-model SLAM (``t.pipelines.slam.Model`` as in Open3D's
``t_reconstruction_system/dense_slam.py``: ray-cast at the last pose, no motion prior, no
recovery), at the same image size and voxel.

Variants of the sequence: the normal cadence; every 4th frame with 10 % of those dropped at
random (seed 0), about 7 deg per step; 50 frames covered (depth zeroed, colour black),
``covered50_early`` at 600-649 (in the part choices are made on) and ``covered50`` at
725-774 (the camera comes back 13 cm and 26 deg from where it was covered). Each
(variant, method) is tracked once over all 500 frames and scored (ATE after rigid
alignment, RPE between consecutive tracked frames) on all of them, on 500-749 (where the parameters and the default method were chosen) and on 750-999
(reported, nothing chosen there). Frames tracked count against the frames of the variant
that have depth (a covered frame cannot be placed: it must be in ``lost``); ms per frame is
wall time over all frames of the variant, on a shared machine (load in the header).

Beside ATE, each row has a check against the depth alone
(:mod:`selfpose.annotate.track_consistency`): how far point-to-plane ICP of frames 30 apart
moves the track's relative pose. The reference trajectory (KinectFusion) gets the same check
in rows of its own: it is a track too, good to about 2-3 cm (the data's README).

Results: ``benchmarks/results/tracking.{json,md}``. ``SELFPOSE_BENCH_TRACKING_METHODS``
(comma-separated method names) runs a subset.
"""

from __future__ import annotations

import os
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path

import numpy as np
import open3d as o3d

from benchmarks.common import write_results
from selfpose.annotate.camera_track import first_segment_only, track_accuracy
from selfpose.annotate.collect import Frame, clean_depth
from selfpose.annotate.registration import open3d_single_threaded
from selfpose.annotate.slam import CameraTrack, estimate_camera_poses, frame_to_frame_track
from selfpose.annotate.track_consistency import shift_summary, track_pair_shifts
from selfpose.capture.sevenscenes import open_sevenscenes
from selfpose.config import AnnotateConfig, load_config

REPO = Path(__file__).resolve().parents[1]
RAW = REPO.parent / "shared" / "data" / "7scenes_kitchen_raw_500_999"
CHOOSE, REPORT = (500, 749), (750, 999)
COVERS = {"covered50_early": (600, 650), "covered50": (725, 775)}  # frames [lo, hi) without depth


def load_kitchen(cfg: AnnotateConfig) -> tuple[list[Frame], dict[int, np.ndarray]]:
    """The 500 frames (depth metres, colour, the depth camera's K) with the existing 7-Scenes
    importer's reader, and the reference T_world_cam of each."""
    cap = open_sevenscenes(RAW, (None, None))
    frames, ref = [], {}
    for p in cap.frames:
        x = p.load()
        frames.append(Frame(p.id, x.rgb, clean_depth(x.depth.astype(np.float32) * np.float32(cap.depth_scale_m), cfg),
                            cap.K, None))
        ref[p.id] = x.T_world_cam
    return frames, ref


def variant(frames: list[Frame], name: str) -> list[Frame]:
    """The frames of a variant (copies where changed)."""
    if name == "normal":
        return frames
    if name == "stride4_drop10":
        rng = np.random.default_rng(0)
        return [f for f in frames[::4] if rng.random() >= 0.1]
    if name in COVERS:
        lo, hi = COVERS[name]
        return [Frame(f.frame_id, np.zeros_like(f.rgb), np.zeros_like(f.depth), f.K, None)
                if lo <= f.frame_id < hi else f for f in frames]
    raise ValueError(name)


def open3d_frame_to_model(frames: list[Frame], cfg: AnnotateConfig) -> CameraTrack:
    """Open3D's frame-to-model SLAM loop (dense_slam.py): integrate, ray-cast at the last
    pose, track the next frame; an Open3D failure leaves the frame out and the loop goes on
    from the last pose (the example would stop)."""
    scale = max(1, int(np.ceil(frames[0].depth.shape[1] / cfg.model_max_width)))
    K = frames[0].K.copy()
    K[:2] /= scale
    h, w = frames[0].depth[::scale, ::scale].shape
    dev, Kt = o3d.core.Device("CPU:0"), o3d.core.Tensor(K)
    slam = o3d.t.pipelines.slam
    poses, fit, lost = {}, {}, {}
    with open3d_single_threaded(), o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        model = slam.Model(cfg.model_voxel_m, 16, cfg.model_block_count, o3d.core.Tensor(np.eye(4)), dev)
        inp, ray = slam.Frame(h, w, Kt, dev), slam.Frame(h, w, Kt, dev)
        T = np.eye(4)
        for i, f in enumerate(frames):
            inp.set_data_from_image("depth", o3d.t.geometry.Image(o3d.core.Tensor(
                np.ascontiguousarray(f.depth[::scale, ::scale]))))
            inp.set_data_from_image("color", o3d.t.geometry.Image(o3d.core.Tensor(
                np.ascontiguousarray(f.rgb[::scale, ::scale], dtype=np.float32) / 255.0)))
            if i > 0:
                try:
                    r = model.track_frame_to_model(inp, ray, 1.0, cfg.model_depth_max_m, cfg.model_depth_diff_m)
                except RuntimeError as err:
                    lost[f.frame_id] = f"open3d: {str(err).strip()[:60]}"
                    continue
                T = T @ r.transformation.numpy()
                fit[f.frame_id] = float(r.fitness)
            poses[f.frame_id] = T.copy()
            model.update_frame_pose(i, o3d.core.Tensor(T))
            model.integrate(inp, 1.0, cfg.model_depth_max_m, cfg.model_trunc_voxels)
            model.synthesize_model_frame(ray, 1.0, cfg.depth_min_m, cfg.model_depth_max_m, cfg.model_trunc_voxels,
                                         False)
    return CameraTrack(poses, fit, lost, "open3d")


def methods(cfg: AnnotateConfig) -> dict[str, Callable[[list[Frame]], CameraTrack]]:
    model = cfg.model_copy(update={"slam_method": "model"})
    chain = cfg.model_copy(update={"slam_method": "odometry"})
    return {
        "ours: model": lambda fr: estimate_camera_poses(fr, model, "slam"),
        "ours: odometry": lambda fr: first_segment_only(estimate_camera_poses(fr, chain, "slam")),  # as track-camera
        "open3d frame-to-frame odometry": lambda fr: frame_to_frame_track(fr, cfg),
        "open3d frame-to-model": lambda fr: open3d_frame_to_model(fr, cfg),
    }


def score(track: CameraTrack, fr: list[Frame], ref: dict, lo: int, hi: int, cover: tuple[int, int] | None) -> dict:
    """Tracked / placeable frames and accuracy over frame ids [lo, hi]; ``cover``: the frames
    in [cover[0], cover[1]) have no depth."""
    ids = [f.frame_id for f in fr if lo <= f.frame_id <= hi]
    placeable = [i for i in ids if not (cover and cover[0] <= i < cover[1])]
    poses = {i: T for i, T in track.T_world_cam.items() if lo <= i <= hi}
    wrong = sorted(set(poses) - set(placeable))
    a = track_accuracy(poses, ref)
    return {"frames": len(ids), "placeable": len(placeable), "tracked": len(poses), "covered_given_a_pose": len(wrong),
            "ate_rmse_mm": round(1000 * a["ate_rmse_m"], 1), "rpe_mm": round(1000 * a["rpe_trans_m"], 2),
            "rpe_deg": round(a["rpe_rot_deg"], 2)}


def pair_shift_columns(fr: list[Frame], poses: dict[int, np.ndarray], lo: int, hi: int, clouds: dict) -> dict:
    """Median and 90th percentile (mm) of the correction pairwise ICP applies to the track's
    relative poses of frames 30 apart in [lo, hi] (:mod:`selfpose.annotate.track_consistency`):
    a check against the depth itself, which the reference trajectory takes too."""
    s = shift_summary(track_pair_shifts([f for f in fr if lo <= f.frame_id <= hi], poses, clouds=clouds))
    if not s["pairs"]:
        return {"pairs": 0, "pair_shift_mm": None, "pair_shift_p90_mm": None}
    return {"pairs": s["pairs"], "pair_shift_mm": round(s["median_shift_mm"], 1),
            "pair_shift_p90_mm": round(s["p90_shift_mm"], 1)}


def main() -> None:
    if not RAW.is_dir():
        print(f"bench_tracking: {RAW} not present; skipped", flush=True)
        return
    # 7-Scenes: colour and depth are not registered -> depth-only odometry terms; VGA tracked at 320 wide
    cfg = load_config().annotate.model_copy(update={"odometry_method": "point_to_plane", "odometry_max_width": 320})
    frames, ref = load_kitchen(cfg)
    only = [m for m in os.environ.get("SELFPOSE_BENCH_TRACKING_METHODS", "").split(",") if m]
    records = []
    segments = (("500-999", (500, 999)), ("500-749 (chosen on)", CHOOSE), ("750-999 (reported)", REPORT))
    for vname in ("normal", "stride4_drop10", "covered50_early", "covered50"):
        fr = variant(frames, vname)
        clouds: dict = {}
        if vname == "normal":  # the reference's own pairwise check (it has no ATE against itself)
            for seg, (lo, hi) in segments:
                rec = {"variant": vname, "method": "reference (KinectFusion)", "segment": seg,
                       **pair_shift_columns(fr, ref, lo, hi, clouds)}
                print(rec, flush=True)
                records.append(rec)
        for mname, fn in methods(cfg).items():
            if only and mname not in only:
                continue
            t0 = time.perf_counter()
            track = fn(fr)
            ms = 1000 * (time.perf_counter() - t0) / len(fr)
            reasons = Counter(r.split(" (")[0].split(":")[0] for r in track.lost.values())
            for seg, (lo, hi) in segments:
                rec = {"variant": vname, "method": mname, "segment": seg, **score(track, fr, ref, lo, hi, COVERS.get(vname)),
                       **pair_shift_columns(fr, track.T_world_cam, lo, hi, clouds),
                       "ms_per_frame": round(ms, 1), "lost_reasons": dict(reasons) if seg == "500-999" else {}}
                print(rec, flush=True)
                records.append(rec)
    cols = ["variant", "method", "segment", "frames", "tracked", "placeable", "covered_given_a_pose", "ate_rmse_mm", "rpe_mm",
            "rpe_deg", "pair_shift_mm", "pair_shift_p90_mm", "ms_per_frame"]
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(str(r.get(c, "")) for c in cols) + " |" for r in records]
    md = ("Real 7-Scenes kitchen frames 500-999 (`../shared/data/7scenes_kitchen_raw_500_999`), read with "
          "`selfpose/capture/sevenscenes.py`. Each (variant, method) is tracked once over all 500 frames; scored on "
          "all, on 500-749 (parameters and the default SLAM method were chosen there) and on 750-999 (reported "
          "only). Depth-only odometry terms (colour and depth are not registered), images at 320 x 240, TSDF voxel "
          f"{cfg.model_voxel_m} m for both frame-to-model rows. `placeable`: frames with depth (covered ones must be "
          "lost); `covered_given_a_pose` must be 0. ATE after rigid alignment; RPE between consecutive tracked "
          "frames; ms per frame is wall time on a 2-core machine shared with other jobs (see load), "
          "single-threaded Open3D. `pair_shift_mm` / `pair_shift_p90_mm`: median / 90th percentile of the "
          "correction that point-to-plane ICP of one frame's depth onto another's, 30 frames apart (every 10th "
          "frame), applies to the method's relative pose; a check against the depth alone, which the reference "
          "(KinectFusion) rows take too. The reference is itself such a track: where its own correction exceeds "
          "a method's, ATE against it cannot rank the two.\n\n" + "\n".join(lines) + "\n")
    write_results("tracking", records, md)


if __name__ == "__main__":
    main()
