"""Annotation module benchmark (issue 3): label accuracy and annotation rate on the synthetic
captured stages (SLAM and drifting device camera poses), camera tracking on the real 7-Scenes
kitchen against plain frame-to-frame Open3D odometry.

Protocol: each stage of :func:`benchmarks.common.protocol_stages` (389 / 415 / 429 frames, 320x288 noisy depth)
is simulated once into ``$SELFPOSE_BENCH_DIR`` (default ``outputs/bench_annotate``); initial
poses are the ground truth perturbed by exactly 15 deg and 2 cm (geometry.perturb_pose,
seeded); stages 1-7 run with ``configs/default.yaml``'s annotate section, camera poses from
SLAM and from the device. ``SELFPOSE_BENCH_STAGES`` (comma list) limits the stages.
Results: ``benchmarks/results/annotate.{json,md}``.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

from benchmarks.common import markdown, protocol_stages, write_results
from selfpose.annotate.camera_track import (
    first_segment_only,
    read_reference_trajectory,
    track_accuracy,
)
from selfpose.annotate.collect import frame_rows, load_frame, run_collect
from selfpose.annotate.pipeline import AnnotateInputs, run_annotation
from selfpose.annotate.slam import estimate_camera_poses, frame_to_frame_track
from selfpose.config import load_config
from selfpose.geometry import perturb_pose
from selfpose.io import bop

REPO = Path(__file__).resolve().parent.parent
KITCHEN = REPO.parent / "shared" / "data" / "7scenes_kitchen_seq"


def _dataset(work: Path, names: list[str]) -> dict[str, Path]:
    from selfpose.sim.scene import generate_stage, install_models

    cfg = load_config()
    ds = work / "dataset"
    models = install_models(ds)
    out = {}
    for stage in protocol_stages():
        if stage.name not in names:
            continue
        sd = ds / "scenes" / stage.name
        if not (sd / "scene_gt_info.json").is_file():
            t0 = time.perf_counter()
            generate_stage(cfg, stage, models, ds)
            print(f"simulated {stage.name} ({stage.n_frames} frames) in {time.perf_counter() - t0:.0f} s", flush=True)
        out[stage.name] = sd
    return out


def _init_poses(scene_dir: Path, path: Path, seed: int) -> Path:
    rng = np.random.default_rng(seed)
    gt = bop.read_scene_gt(scene_dir / "scene_gt.json")
    bop.write_scene_gt(path, {f: [bop.GtInstance(i.obj_id, perturb_pose(i.T_cam_obj, rng, 15.0, 0.02)) for i in v]
                              for f, v in gt.items()})
    return path


def bench_stages(work: Path, names: list[str]) -> list[dict]:
    cfg = load_config().annotate
    recs = []
    for k, (name, sd) in enumerate(_dataset(work, names).items()):
        init = _init_poses(sd, work / "init" / f"{name}.json", 100 + k)
        for mode in ("slam", "device"):
            out = work / "runs" / f"{name}_{mode}"
            s = run_annotation(AnnotateInputs(sd, sd.parent.parent / "models", out, init_poses=init,
                                              camera_poses=mode), cfg)
            a = s["accuracy"] or {}
            sec = {st["stage"]: st["seconds"] for st in s["stages"]}
            rec = {"stage": name, "camera_poses": mode, "frames": s["stage_extra"]["collect"]["n_frames"],
                   "labelled": s["frames_labelled"],
                   "median_add_mm": None if a.get("median_add_m") is None else 1000 * a["median_add_m"],
                   "share_add_lt_1cm": a.get("share_add_below_1cm"), "mean_box_iou": a.get("mean_box_iou"),
                   "label_auc": a.get("label_auc"), "wrong_labels": a.get("n_wrong_labels"),
                   "frames_per_min_2_7": s["frames_per_min_stages_2_7"],
                   "seconds_2_7": s["seconds_stages_2_7"]} | {f"s_{st}": v for st, v in sec.items()}
            print(rec, flush=True)
            recs.append(rec)
    return recs


def bench_kitchen(work: Path) -> list[dict]:
    if not KITCHEN.is_dir():
        return []
    recs = []
    for method in ("point_to_plane", "hybrid"):
        # 7-Scenes is a VGA (640 x 480) Kinect: tracked at 320 wide, both methods alike (the default
        # odometry_max_width, 160, is sized for the 320 x 288 helmet sensor of the stages)
        cfg = load_config().annotate.model_copy(update={"odometry_method": method, "odometry_max_width": 320})
        r1 = run_collect(KITCHEN, work / "kitchen" / "tables", cfg)
        frames = [load_frame(r, cfg) for r in frame_rows(r1.ref("frames").path)]
        ref = read_reference_trajectory(KITCHEN)
        for name in ("frame-to-frame odometry", "track-camera"):
            t0 = time.perf_counter()
            tr = frame_to_frame_track(frames, cfg) if name.startswith("frame") else first_segment_only(
                estimate_camera_poses(frames, cfg, "slam"))
            sec = time.perf_counter() - t0
            a = track_accuracy(tr.T_world_cam, ref)
            rec = {"sequence": "7scenes_kitchen_seq", "method": name, "odometry": method, "tracked": a["n_frames"],
                   "ate_rmse_mm": 1000 * a["ate_rmse_m"], "rpe_mm": 1000 * a["rpe_trans_m"],
                   "rpe_deg": a["rpe_rot_deg"], "seconds": sec}
            print(rec, flush=True)
            recs.append(rec)
    return recs


def main() -> None:
    work = Path(os.environ.get("SELFPOSE_BENCH_DIR", REPO / "outputs" / "bench_annotate"))
    names = os.environ.get("SELFPOSE_BENCH_STAGES", "stage1,stage2,stage3").split(",")
    kitchen = bench_kitchen(work)
    stages = bench_stages(work, names)
    stage_cols = ["stage", "camera_poses", "frames", "labelled", "median_add_mm", "share_add_lt_1cm",
                  "mean_box_iou", "label_auc", "wrong_labels", "frames_per_min_2_7", "seconds_2_7", "s_collect", "s_detect_boxes",
                  "s_initial_pose", "s_select", "s_local_icp", "s_camera_poses", "s_fusion", "s_labels"]
    md = ("## Labels on the synthetic captured stages (init poses 15 deg / 2 cm off)\n\n"
          + markdown(stages, stage_cols)
          + "\n\nTargets: median ADD <= 3 mm, share ADD < 1 cm >= 0.98, mean box IoU >= 0.98, label AUC >= 98.5, "
            ">= 600 frames/min for stages 2-7. wrong_labels: accepted labels further than 1 cm or 3 % of the "
            "diameter from the ground truth (or with none), at any visibility. s_* = seconds per stage (Table 2 rows).\n\n"
          + "## Camera tracking, 7-Scenes kitchen (50 frames)\n\n"
          + markdown(kitchen, ["sequence", "method", "odometry", "tracked", "ate_rmse_mm", "rpe_mm", "rpe_deg",
                               "seconds"]))
    write_results("annotate", [{"kind": "stage", **r} for r in stages] + [{"kind": "tracking", **r} for r in kitchen],
                  md)
    print(md)


if __name__ == "__main__":
    main()
