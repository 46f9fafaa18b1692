"""Contact sheet of generated frames: RGB, colourised depth and the target mask overlay."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from selfpose.io.bop import read_depth, read_mask, read_rgb, read_scene_camera, scene_frame_ids
from selfpose.io.files import write_png


def colorize_depth(depth_m: NDArray, max_m: float = 4.5) -> NDArray[np.uint8]:
    """(H, W) metres to (H, W, 3) uint8 RGB (turbo colour map, missing depth black)."""
    d = np.clip(np.asarray(depth_m, dtype=np.float64) / max_m, 0, 1)
    img = cv2.applyColorMap((d * 255).astype(np.uint8), cv2.COLORMAP_TURBO)[..., ::-1].copy()
    img[np.asarray(depth_m) <= 0] = 0
    return img


def frame_tile(scene_dir: str | Path, frame_id: int) -> NDArray[np.uint8]:
    """(H, 3 W, 3) uint8 RGB: the frame's RGB | depth | RGB with all gt masks in green
    (visible part bright, occluded part dark)."""
    scene_dir = Path(scene_dir)
    cam = read_scene_camera(scene_dir)[frame_id]
    rgb = read_rgb(scene_dir, frame_id)
    depth = read_depth(scene_dir, frame_id, cam.depth_scale_m)
    over = rgb.astype(np.float64) * 0.5
    g = 0
    while (scene_dir / "mask" / f"{frame_id:06d}_{g:06d}.png").exists():
        full = read_mask(scene_dir, frame_id, g, visib=False)
        vis = read_mask(scene_dir, frame_id, g, visib=True)
        over[full & ~vis] = [0, 90, 0]
        over[vis] = 0.4 * over[vis] + np.array([0, 160, 0])
        g += 1
    return np.concatenate([rgb, colorize_depth(depth), np.clip(over, 0, 255).astype(np.uint8)], axis=1)


def contact_sheet(
    scene_dirs: list[str | Path], out_path: str | Path, frames_per_scene: int = 2
) -> Path:
    """Write a PNG with ``frames_per_scene`` evenly spaced frames of each scene (centred in
    the sequence), one row per frame (RGB | depth | mask overlay). Returns ``out_path``."""
    rows = []
    for sd in scene_dirs:
        ids = scene_frame_ids(sd)
        pick = np.unique(((np.arange(frames_per_scene) + 0.5) / frames_per_scene * len(ids)).astype(int))
        rows += [frame_tile(sd, ids[i]) for i in pick]
    width = max(r.shape[1] for r in rows)
    rows = [np.pad(r, ((0, 2), (0, width - r.shape[1]), (0, 0)), constant_values=255) for r in rows]
    return write_png(out_path, np.concatenate(rows, axis=0))
