"""Online phase on synthetic captured stages with ground truth, 320x288 (issue 6 targets).

- guidance error: median image distance (px) between the guidance markers projected with
  the tracked pose and with the true pose (all markers, frames with a pose); target <= 5;
- jitter: on a still-camera stage (same camera pose, fresh sensor noise each frame), RMS
  over markers and frames of the marker error's deviation from its mean; target < 1 px;
- latency: per-frame tracking step, median over tracked frames (target <= 33 ms) and
  over all frames; the share of frames that fell back to detection (redetected or lost).

Runs with the device camera poses as motion prior and vision only, with the GT-free
registration estimator for (re)detection. Writes ``results/overlay.{json,md}``.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from benchmarks.common import markdown, write_results
from selfpose.config import StageConfig, named_config
from selfpose.io.bop import read_depth, read_rgb, read_scene_camera, read_scene_gt
from selfpose.io.models import load_models
from selfpose.online.api import OverlaySession, make_estimator
from selfpose.online.guidance import load_guidance
from selfpose.online.overlay import guidance_pixel_errors, project_object_points
from selfpose.sim.scene import SHIPPED_MODELS_DIR, generate_stage

GUIDANCE = Path(__file__).resolve().parent.parent / "data" / "guidance" / "scout_mini.yaml"
N_WALK = 150
N_STILL = 30


def run_scene(scene: Path, use_device: bool) -> dict:
    cfg = named_config("default").online
    spec = load_guidance(GUIDANCE)
    model = load_models(SHIPPED_MODELS_DIR)[spec.obj_id]
    session = OverlaySession(model, spec, make_estimator([model], None, cfg)[0], cfg)
    cams = read_scene_camera(scene)
    gt = read_scene_gt(scene / "scene_gt.json")
    errs, devs, q, lat = [], [], [], []
    for fid, cam in cams.items():
        rgb, depth = read_rgb(scene, fid), read_depth(scene, fid, cam.depth_scale_m)
        res = session.process(rgb, depth, cam.K, draw=False, T_world_cam=cam.T_world_cam if use_device else None)
        q.append(res.quality)
        lat.append((res.quality, res.latency_s))
        if res.T_cam_obj is None:
            continue
        T_gt = next(g.T_cam_obj for g in gt[fid] if g.obj_id == spec.obj_id)
        errs.append(guidance_pixel_errors(spec, res.T_cam_obj, T_gt, cam.K))
        pts = spec.point_table().points_obj
        devs.append(project_object_points(pts, res.T_cam_obj, cam.K)[0] - project_object_points(pts, T_gt, cam.K)[0])
    e = np.concatenate(errs) if errs else np.array([np.nan])
    d = np.stack(devs) if devs else np.zeros((1, 1, 2))
    jitter = float(np.sqrt(np.nanmean(np.sum((d - np.nanmean(d, axis=0)) ** 2, axis=2))))
    tracked = [s for k, s in lat if k == "tracked"]
    return {
        "frames": len(q),
        "px_error_median": float(np.nanmedian(e)),
        "px_error_p95": float(np.nanpercentile(e, 95)),
        "jitter_px_rms": jitter,
        "latency_ms_tracked_median": float(np.median(tracked) * 1000) if tracked else float("nan"),
        "latency_ms_all_median": float(np.median([s for _, s in lat]) * 1000),
        "fallback_share": (len(q) - q.count("tracked")) / len(q),
        "fallback_share_after_first": (len(q) - 1 - q[1:].count("tracked")) / max(len(q) - 1, 1),
        "lost": q.count("lost"),
        "redetected": q.count("redetected"),
    }


def main() -> None:
    cfg = named_config("default")
    base = cfg.sim.stages[0]
    walk = base.model_copy(update={"n_frames": N_WALK, "arc_deg": base.arc_deg * N_WALK / base.n_frames})
    still = StageConfig(
        name="still", n_frames=N_STILL, seed=5, radius_m=(1.4, 1.4), height_m=(1.3, 1.3), arc_deg=1e-3,
        head_bob_m=0.0, look_jitter_deg=0.0, appearance=base.appearance,
        device_drift_m_per_frame=0.0, device_drift_deg_per_frame=0.0,
    )
    records = []
    with tempfile.TemporaryDirectory() as tmp, threadpool_limits(1, "blas"):
        for stage, label in ((walk, f"{walk.name} walk, first {N_WALK} frames"), (still, "still camera")):
            scene = generate_stage(cfg, stage, SHIPPED_MODELS_DIR, tmp)
            for use_device in (True, False):
                r = run_scene(scene, use_device)
                r.update(scene=label, motion_prior="device poses" if use_device else "vision only")
                records.append(r)
                print(r, flush=True)
    cols = ["scene", "motion_prior", "frames", "px_error_median", "px_error_p95", "jitter_px_rms",
            "latency_ms_tracked_median", "latency_ms_all_median", "fallback_share", "fallback_share_after_first"]
    write_results("overlay", records, markdown(records, cols))


if __name__ == "__main__":
    main()
