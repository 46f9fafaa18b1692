"""``selfpose track-camera``: camera tracking alone (stage 6a on a whole scene), with its
accuracy against ``groundtruth_camera_poses.json`` when the scene has one."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from selfpose.annotate.collect import frame_rows, load_frame
from selfpose.annotate.slam import CameraTrack, segments_from_rows
from selfpose.config import AnnotateConfig
from selfpose.errors import InputError
from selfpose.geometry import transform_from_list
from selfpose.io import bop
from selfpose.io.files import read_json
from selfpose.io.schemas import CAMERA_POSES
from selfpose.io.store import read_table
from selfpose.metrics import ate_rmse, rpe


def read_reference_trajectory(scene_dir: str | Path) -> dict[int, np.ndarray] | None:
    """``groundtruth_camera_poses.json`` ({frame_id: {"T_world_cam": 16 floats}}) or None."""
    p = Path(scene_dir) / "groundtruth_camera_poses.json"
    if not p.is_file():
        return None
    raw = read_json(p)
    try:
        return {int(k): transform_from_list(v["T_world_cam"] if isinstance(v, dict) else v) for k, v in raw.items()}
    except (KeyError, TypeError, ValueError):
        raise InputError(p, "expected {frame_id: {\"T_world_cam\": 16 numbers}}") from None


def track_accuracy(poses: dict[int, np.ndarray], ref: dict[int, np.ndarray]) -> dict:
    """ATE RMSE (m, after rigid alignment) and RPE (delta 1: m, deg) over the frames both have."""
    ids = sorted(set(poses) & set(ref))
    E = np.array([poses[i] for i in ids])
    G = np.array([ref[i] for i in ids])
    t, r = rpe(E, G) if len(ids) > 1 else (0.0, 0.0)
    return {"n_frames": len(ids), "ate_rmse_m": ate_rmse(E, G) if len(ids) > 1 else 0.0,
            "rpe_trans_m": t, "rpe_rot_deg": r}


def camera_track_from_table(path: str | Path) -> CameraTrack:
    """A :class:`CameraTrack` read back from a camera_poses table."""
    rows = read_table(path, CAMERA_POSES).to_pylist()
    poses = {int(r["frame_id"]): transform_from_list(r["T_world_cam"]) for r in rows if r["tracked"]}
    return CameraTrack(poses, {int(r["frame_id"]): r["fitness"] for r in rows},
                       {int(r["frame_id"]): r["reject_reason"] for r in rows if not r["tracked"]},
                       rows[0]["source"] if rows else "slam", segments_from_rows(rows))


def first_segment_only(track: CameraTrack) -> CameraTrack:
    """``track`` without the frames of its later segments (SLAM restarted after lost frames,
    each in a world frame of its own that only an object ties back): those become lost, with
    the reason. Camera tracking alone has nothing to tie them with."""
    later = {f: s for f, s in track.segments.items() if s != 0 and f in track.T_world_cam}
    if not later:
        return track
    lost = dict(track.lost) | {f: f"lost track: in track segment {s}, started after lost frames and tied to no "
                                  "earlier frame" for f, s in later.items()}
    return CameraTrack({f: T for f, T in track.T_world_cam.items() if f not in later}, dict(track.fitness), lost,
                       track.source)


def write_tracked_scene_camera(frames_path: str | Path, track: CameraTrack, out_dir: str | Path,
                               cfg: AnnotateConfig) -> Path:
    """``out_dir/scene_camera.json`` of the accepted frames with cam_R_w2c/cam_t_w2c of the
    tracked ones."""
    cams = {}
    for r in frame_rows(frames_path):
        fid = int(r["frame_id"])
        cams[fid] = bop.FrameCamera(np.asarray(r["cam_K"]).reshape(3, 3), float(r["depth_scale_m"]),
                                    track.T_world_cam.get(fid))
    return bop.write_scene_camera(out_dir, cams)


def load_frames(frames_path: str | Path, cfg: AnnotateConfig) -> list:
    """Accepted frames of a frames table, loaded."""
    return [load_frame(r, cfg, with_rgb=cfg.odometry_method != "point_to_plane") for r in frame_rows(frames_path)]
