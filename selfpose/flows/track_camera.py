"""Prefect flow: camera tracking alone (``selfpose track-camera``)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from prefect import flow
from prefect.artifacts import create_markdown_artifact

from selfpose.annotate.camera_track import (
    camera_track_from_table,
    first_segment_only,
    read_reference_trajectory,
    track_accuracy,
    write_tracked_scene_camera,
)
from selfpose.annotate.pipeline import store_root
from selfpose.annotate.records import StageRecord
from selfpose.config import AnnotateConfig, load_config
from selfpose.errors import InputError
from selfpose.io.files import atomic_write_json
from selfpose.tasks.annotate import STAGE_TASKS, track_consistency_task


@flow(name="track-camera", validate_parameters=False)
def track_camera_flow(scene_dir: str, out_dir: str, config_path: str | None = None,
                      cfg: AnnotateConfig | None = None, source: str = "slam") -> dict[str, Any]:
    """Track the camera through ``scene_dir``; writes the camera_poses table,
    ``scene_camera.json`` (cam_R_w2c/cam_t_w2c) and ``tracking.json`` to ``out_dir``:
    accuracy against the scene's reference trajectory where it has one, and, with or
    without one, the track's pairwise check against the frames' depth (``consistency``)."""
    cfg = cfg if cfg is not None else load_config(config_path).annotate
    if not Path(scene_dir).is_dir():
        raise InputError(scene_dir, "scene directory not found")
    st = str(store_root(out_dir))
    r1 = StageRecord.from_json(STAGE_TASKS["collect"](scene_dir=str(Path(scene_dir).resolve()), store_root=st, cfg=cfg))
    r6 = StageRecord.from_json(STAGE_TASKS["camera_poses"](frames=r1.tables["frames"].to_json(), store_root=st,
                                                           cfg=cfg, source=source))
    track = first_segment_only(camera_track_from_table(r6.tables["camera_poses"].path))
    write_tracked_scene_camera(r1.tables["frames"].path, track, out_dir, cfg)
    consistency = track_consistency_task(frames=r1.tables["frames"].to_json(),
                                         camera_poses=r6.tables["camera_poses"].to_json(), cfg=cfg)
    ref = read_reference_trajectory(scene_dir)
    out = {"scene_id": Path(scene_dir).name, "source": source, "n_frames": r1.frames,
           "n_tracked": len(track.T_world_cam), "lost": {str(k): v for k, v in track.lost.items()},
           "seconds": round(r6.seconds, 3), "camera_poses": r6.tables["camera_poses"].to_json(),
           "accuracy": track_accuracy(track.T_world_cam, ref) if ref else None, "consistency": consistency}
    atomic_write_json(Path(out_dir) / "tracking.json", out)
    acc = out["accuracy"]
    md = f"# Camera tracking of `{out['scene_id']}`\n\n{out['n_tracked']}/{out['n_frames']} frames tracked " \
         f"in {out['seconds']} s.\n"
    if acc:
        md += f"\nATE RMSE {acc['ate_rmse_m'] * 1000:.1f} mm, RPE {acc['rpe_trans_m'] * 1000:.1f} mm / " \
              f"{acc['rpe_rot_deg']:.2f} deg per frame.\n"
    if consistency["pairs"]:
        md += f"\nAgainst the frames' own depth: ICP of frames 30 apart moves the track's relative pose by " \
              f"{consistency['median_shift_mm']:.1f} mm (median; 90th percentile " \
              f"{consistency['p90_shift_mm']:.1f} mm) over {consistency['pairs']} pairs.\n"
    create_markdown_artifact(md, key="track-camera-" + "".join(c if c.isalnum() else "-" for c in out["scene_id"].lower()))
    return out
