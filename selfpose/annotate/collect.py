"""Stage 1, data collection: read a BOP scene into the frames table.

Every frame is validated (readable RGB and uint16 depth PNGs, image size consistent with
the intrinsics, enough depth in range); a bad frame is kept in the table with
``accepted = False`` and the reason. A bad scene file (``scene_camera.json``) is an
:class:`~selfpose.errors.InputError`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
from numpy.typing import NDArray

from selfpose.annotate.records import StageRecord
from selfpose.camera import Intrinsics
from selfpose.config import AnnotateConfig
from selfpose.errors import InputError
from selfpose.geometry import transform_from_list, transform_to_list
from selfpose.io import bop
from selfpose.io.files import read_png
from selfpose.io.schemas import FRAMES
from selfpose.io.store import read_table, to_table, write_table


@dataclass
class Frame:
    """One accepted frame, loaded: rgb (H, W, 3) uint8 or None, depth (H, W) float32 metres
    (out-of-range set to 0), K (3, 3), T_world_cam (4, 4) from the device or None."""

    frame_id: int
    rgb: NDArray[np.uint8] | None
    depth: NDArray[np.float32]
    K: NDArray[np.float64]
    T_world_cam: NDArray[np.float64] | None


def clean_depth(depth: NDArray, cfg: AnnotateConfig) -> NDArray[np.float32]:
    """(H, W) metres with NaN/inf and values outside [depth_min_m, depth_max_m] set to 0."""
    d = np.nan_to_num(np.asarray(depth, dtype=np.float32), nan=0.0, posinf=0.0, neginf=0.0)
    d[(d < cfg.depth_min_m) | (d > cfg.depth_max_m)] = 0.0
    return d


def validate_frame(
    scene_dir: Path, fid: int, cam: bop.FrameCamera, cfg: AnnotateConfig
) -> tuple[dict, NDArray[np.float32] | None]:
    """Check one frame's files. Returns its frames-table row and the cleaned depth (None if
    rejected). Never raises for a bad frame: the reason goes into ``reject_reason``."""
    rp, dp = bop.rgb_path(scene_dir, fid), bop.depth_path(scene_dir, fid)
    row = {
        "scene_id": scene_dir.name,
        "frame_id": fid,
        "rgb_path": str(rp),
        "depth_path": str(dp),
        "width": 0,
        "height": 0,
        "cam_K": [float(v) for v in cam.K.reshape(9)],
        "depth_scale_m": cam.depth_scale_m,
        "T_world_cam": None if cam.T_world_cam is None else transform_to_list(cam.T_world_cam),
        "valid_depth_fraction": 0.0,
        "accepted": False,
        "reject_reason": "",
    }
    if not dp.is_file():
        row["reject_reason"] = "depth image missing"
        return row, None
    try:
        raw = read_png(dp, color=False)
    except InputError as err:
        row["reject_reason"] = f"depth image unreadable: {err.problem}"
        return row, None
    if raw.dtype != np.uint16:
        row["reject_reason"] = f"depth image is {raw.dtype}, not uint16"
        return row, None
    h, w = raw.shape
    row["width"], row["height"] = w, h
    try:
        Intrinsics(cam.K, w, h).validate(str(dp))
    except InputError as err:
        row["reject_reason"] = f"intrinsics do not fit the image: {err.problem}"
        return row, None
    if rp.is_file():
        try:
            rgb = read_png(rp, color=True)
        except InputError as err:
            row["reject_reason"] = f"rgb image unreadable: {err.problem}"
            return row, None
        if rgb.shape[:2] != (h, w):
            row["reject_reason"] = f"rgb size {rgb.shape[1]}x{rgb.shape[0]} differs from depth {w}x{h}"
            return row, None
    else:
        row["rgb_path"] = ""
    depth = clean_depth(raw.astype(np.float32) * np.float32(cam.depth_scale_m), cfg)
    frac = float((depth > 0).mean())
    row["valid_depth_fraction"] = frac
    if frac < cfg.min_valid_depth_fraction:
        row["reject_reason"] = f"too little valid depth ({frac:.3f} < {cfg.min_valid_depth_fraction})"
        return row, None
    row["accepted"] = True
    return row, depth


def collect_frames(scene_dir: str | Path, cfg: AnnotateConfig) -> pa.Table:
    """Frames table (schema FRAMES) of a BOP scene; raises InputError for a bad scene file."""
    scene_dir = Path(scene_dir)
    if not scene_dir.is_dir():
        raise InputError(scene_dir, "scene directory not found")
    cams = bop.read_scene_camera(scene_dir)
    rows = [validate_frame(scene_dir, fid, cam, cfg)[0] for fid, cam in cams.items()]
    return to_table(rows, FRAMES)


def run_collect(scene_dir: str | Path, store_root: str | Path, cfg: AnnotateConfig) -> StageRecord:
    """Stage 1: write the frames table; ``frames`` counts accepted frames."""
    t0 = time.perf_counter()
    table = collect_frames(scene_dir, cfg)
    ref = write_table(store_root, "frames", table)
    n_ok = int(np.sum(table.column("accepted").to_numpy(zero_copy_only=False)))
    return StageRecord("collect", {"frames": ref}, time.perf_counter() - t0, n_ok,
                       {"n_frames": table.num_rows, "n_rejected": table.num_rows - n_ok})


def frame_rows(frames_path: str | Path, accepted_only: bool = True) -> list[dict]:
    """Rows of a frames table as dicts (accepted ones only by default)."""
    rows = read_table(frames_path, FRAMES).to_pylist()
    return [r for r in rows if r["accepted"] or not accepted_only]


def load_frame(row: dict, cfg: AnnotateConfig, with_rgb: bool = True) -> Frame:
    """Load an accepted frame's images (validated in stage 1) as a :class:`Frame`."""
    raw = read_png(row["depth_path"], color=False)
    depth = clean_depth(raw.astype(np.float32) * np.float32(row["depth_scale_m"]), cfg)
    rgb = read_png(row["rgb_path"], color=True) if with_rgb and row["rgb_path"] else None
    T = None if row["T_world_cam"] is None else transform_from_list(row["T_world_cam"])
    return Frame(int(row["frame_id"]), rgb, depth, np.asarray(row["cam_K"], dtype=np.float64).reshape(3, 3), T)
