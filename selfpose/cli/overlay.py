"""``selfpose overlay``: track the object frame by frame and draw the AR assembly guidance.

Writes to OUT: ``tables/online_poses/<version>.parquet`` (pose and quality per frame),
``overlay.mp4`` (OpenCV, mp4v), ``contact_sheet.png`` (zoomed frames) and
``summary.json`` (quality shares, latency, and accuracy against scene_gt.json if any).
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path
from typing import TYPE_CHECKING

import typer

from selfpose.cli.app import app
from selfpose.config import load_config
from selfpose.errors import InputError

if TYPE_CHECKING:  # the online modules import OpenCV and Open3D: loaded by the command, not the CLI
    import cv2
    import numpy as np

    from selfpose.online.api import OverlaySession

SHEET_TILES = 8
TILE_WIDTH = 480


def step_schedule(n_frames: int, n_steps: int, step: int | None) -> list[int | None]:
    """Guidance step (0-based) drawn on each frame: ``step`` throughout, or (None) the steps
    in turn over equal stretches of the sequence."""
    if n_steps == 0:
        return [None] * n_frames
    if step is not None:
        return [step] * n_frames
    return [min(i * n_steps // max(n_frames, 1), n_steps - 1) for i in range(n_frames)]


def object_crop(session: OverlaySession, T_cam_obj, K, w: int, h: int, margin: float = 0.3) -> tuple[int, int, int, int]:
    """Image region around the object at ``T_cam_obj`` grown by ``margin`` per side, with the
    image's aspect ratio, inside the image (the whole image if the object is not in it)."""
    from selfpose.online.tracker import image_roi

    roi = image_roi(session.tracker.geometry, T_cam_obj, K, w, h)
    if roi is None:
        return 0, 0, w, h
    u0, v0, u1, v1 = roi
    cu, cv = (u0 + u1) / 2, (v0 + v1) / 2
    half_w = max((u1 - u0) / 2, (v1 - v0) / 2 * w / h) * (1 + 2 * margin)
    half_w = min(max(half_w, w / 8), w / 2)
    half_h = half_w * h / w
    cu = min(max(cu, half_w), w - half_w)
    cv = min(max(cv, half_h), h - half_h)
    return int(round(cu - half_w)), int(round(cv - half_h)), int(round(cu + half_w)), int(round(cv + half_h))


class _Mp4:
    """An mp4v video written to a temp file beside ``path`` and renamed on close."""

    def __init__(self, path: Path, fps: float) -> None:
        self.path = path
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(suffix=".mp4", dir=path.parent)
        os.close(fd)
        self.tmp = Path(tmp)
        self.fps = fps
        self.writer: cv2.VideoWriter | None = None

    def write(self, rgb: np.ndarray) -> None:
        import cv2

        if self.writer is None:
            h, w = rgb.shape[:2]
            self.writer = cv2.VideoWriter(str(self.tmp), cv2.VideoWriter_fourcc(*"mp4v"), self.fps, (w, h))
            if not self.writer.isOpened():
                raise InputError(self.path, "OpenCV could not open an mp4v video writer")
        self.writer.write(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))

    def close(self) -> None:
        if self.writer is not None:
            self.writer.release()
            os.replace(self.tmp, self.path)
        else:
            self.tmp.unlink(missing_ok=True)


@app.command()
def overlay(
    scene_dir: Path = typer.Argument(..., help="BOP scene folder (rgb/, depth/, scene_camera.json)"),
    models: Path = typer.Option(..., "--models", help="BOP models folder (mm)"),
    guidance: Path = typer.Option(..., "--guidance", help="guidance YAML (README: Guidance files)"),
    out: Path = typer.Option(..., "--out", help="output folder"),
    checkpoint: Path | None = typer.Option(
        None, "--checkpoint", help="6DPoseCNN checkpoint for (re)detection; default: GT-free registration"
    ),
    step: int | None = typer.Option(None, "--step", min=1, help="guidance step to show (1-based); default: each in turn"),
    camera_poses: str = typer.Option(
        "device", "--camera-poses", help="device: use scene_camera.json camera poses as motion prior; none: vision only"
    ),
    config: Path | None = typer.Option(None, "--config", help="YAML config (its 'online' section)"),
    max_frames: int | None = typer.Option(None, "--max-frames", min=1, help="process only the first N frames"),
    fps: float = typer.Option(15.0, "--fps", min=1.0, help="MP4 frame rate"),
    sheet: Path | None = typer.Option(None, "--sheet", help="also copy the contact sheet PNG here"),
) -> None:
    """Track the object frame by frame (ICP from the previous pose, detection when lost) and
    draw the guidance onto each frame: Parquet poses, MP4, contact sheet, summary.json."""
    import cv2
    import numpy as np

    from selfpose.geometry import transform_to_list
    from selfpose.io.bop import read_depth, read_rgb, read_scene_camera, read_scene_gt
    from selfpose.io.files import atomic_write_json, write_png
    from selfpose.io.schemas import ONLINE_POSES
    from selfpose.io.store import to_table, write_table
    from selfpose.online.api import OverlaySession, make_estimator
    from selfpose.online.guidance import load_guidance
    from selfpose.online.overlay import contact_sheet, draw_overlay, guidance_pixel_errors

    if camera_poses not in ("device", "none"):
        raise InputError("--camera-poses", f"must be 'device' or 'none', got {camera_poses!r}")
    cfg = load_config(config).online
    spec = load_guidance(guidance)
    if step is not None and not spec.steps:
        raise InputError(guidance, "--step given but the guidance has no steps")
    if step is not None and step > len(spec.steps):
        raise InputError(guidance, f"--step {step}: the guidance has {len(spec.steps)} steps")
    from selfpose.io.models import load_models

    all_models = load_models(models)
    if spec.obj_id not in all_models:
        raise InputError(guidance, f"obj_id {spec.obj_id} is not in {models} (has {sorted(all_models)})")
    model = all_models[spec.obj_id]
    estimator, est_name = make_estimator([model], checkpoint, cfg)
    session = OverlaySession(model, spec, estimator, cfg, scale=2)

    cams = read_scene_camera(scene_dir)
    fids = list(cams)[: max_frames or None]
    gt_path = scene_dir / "scene_gt.json"
    gt = read_scene_gt(gt_path) if gt_path.is_file() else None
    steps = step_schedule(len(fids), len(spec.steps), None if step is None else step - 1)
    scene_id = scene_dir.name
    video = _Mp4(out / "overlay.mp4", fps)
    rows, errors, tiles, captions = [], [], [], []
    sheet_at = set(np.linspace(0, len(fids) - 1, min(SHEET_TILES, len(fids))).round().astype(int).tolist())
    t_start = time.perf_counter()
    try:
        for i, fid in enumerate(fids):
            cam = cams[fid]
            rgb = read_rgb(scene_dir, fid)
            depth = read_depth(scene_dir, fid, cam.depth_scale_m)
            T_wc = cam.T_world_cam if camera_poses == "device" else None
            res = session.process(rgb, depth, cam.K, step=steps[i], draw=True, T_world_cam=T_wc)
            assert res.overlay is not None
            video.write(res.overlay)
            tr = res.track
            rows.append(
                {
                    "scene_id": scene_id, "frame_id": fid, "obj_id": model.obj_id,
                    "T_cam_obj": None if res.T_cam_obj is None else transform_to_list(res.T_cam_obj),
                    "quality": res.quality, "reason": tr.reason, "fitness": tr.fitness,
                    "inlier_rmse_m": tr.inlier_rmse if np.isfinite(tr.inlier_rmse) else None,
                    "depth_agreement": tr.check.agreement, "visible_fraction": tr.check.visible_fraction,
                    "latency_s": tr.latency_s, "detect_s": tr.detect_s, "step": steps[i],
                }
            )
            if gt is not None and res.T_cam_obj is not None:
                inst = [g for g in gt.get(fid, []) if g.obj_id == model.obj_id]
                if inst:
                    errors.append(float(np.nanmedian(guidance_pixel_errors(spec, res.T_cam_obj, inst[0].T_cam_obj, cam.K))))
            if i in sheet_at:
                h, w = rgb.shape[:2]
                crop = object_crop(session, res.T_cam_obj, cam.K, w, h) if res.T_cam_obj is not None else (0, 0, w, h)
                tiles.append(draw_overlay(rgb, spec, model, res.T_cam_obj, cam.K, steps[i], res.quality,
                                          f"{tr.latency_s * 1000:.0f} ms", TILE_WIDTH / (crop[2] - crop[0]), crop))
                tiles[-1] = cv2.resize(tiles[-1], (TILE_WIDTH, int(round(TILE_WIDTH * h / w))))
                captions.append(f"frame {fid}")
    finally:
        video.close()
    seconds = time.perf_counter() - t_start
    ref = write_table(out / "tables", "online_poses", to_table(rows, ONLINE_POSES))
    write_png(out / "contact_sheet.png", contact_sheet(tiles, 4, captions))
    if sheet is not None:
        write_png(sheet, contact_sheet(tiles, 4, captions))
    q = [r["quality"] for r in rows]
    lat = np.array([r["latency_s"] for r in rows])
    tracked_lat = np.array([r["latency_s"] for r in rows if r["quality"] == "tracked"])
    summary = {
        "scene_id": scene_id, "frames": len(rows), "estimator": est_name, "camera_poses": camera_poses,
        "quality_counts": {k: q.count(k) for k in ("tracked", "redetected", "lost")},
        "fallback_share": (len(q) - q.count("tracked")) / max(len(q), 1),
        "latency_ms_median": float(np.median(lat) * 1000) if len(lat) else None,
        "tracking_latency_ms_median": float(np.median(tracked_lat) * 1000) if len(tracked_lat) else None,
        "wall_s": seconds,
        "guidance_px_error_median": float(np.median(errors)) if errors else None,
        "poses_table": str(ref.path),
    }
    atomic_write_json(out / "summary.json", summary)
    typer.echo(
        f"{len(rows)} frames: {summary['quality_counts']}, tracking median "
        f"{summary['tracking_latency_ms_median'] or float('nan'):.1f} ms"
        + (f", guidance error median {summary['guidance_px_error_median']:.2f} px" if errors else "")
        + f"; wrote {out / 'overlay.mp4'}, {out / 'contact_sheet.png'}, {ref.path}"
    )
