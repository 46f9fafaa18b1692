"""Microsoft 7-Scenes layout: ``frame-NNNNNN.color.(jpg|png)``, ``frame-NNNNNN.depth.png``
(uint16 millimetres, 0 = no reading; 65535, the original release's "no reading", is read
as 0), ``frame-NNNNNN.pose.txt`` (4x4 camera-to-world, metres) and
``camera-intrinsics.txt`` (3x3 K of the depth camera) in one folder.

Frame ids are the numbers in the file names. Colour and depth come from different
cameras of the Kinect and are not registered to each other; both are 640x480 and are
imported as they are. Poses are read as given (the reference trajectory's rotations are
orthonormal only to about 1e-4, and are not re-orthonormalised).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from selfpose.capture.calib import resolve_k
from selfpose.capture.frames import Capture, Frame, PendingFrame, SkipFrame, load_color, load_depth

FORMAT = "7scenes"
DEPTH_SCALE_M = 0.001
_DEPTH_RE = re.compile(r"^frame-(\d+)\.depth\.png$")
_INVALID_DEPTH = 65535


def is_sevenscenes(src: Path) -> bool:
    """Whether ``src`` is a folder of ``frame-*.depth.png`` files."""
    return src.is_dir() and any(_DEPTH_RE.match(p.name) for p in src.glob("frame-*.depth.png"))


def read_pose_file(path: Path) -> NDArray[np.float64]:
    """(4, 4) float64 camera-to-world pose from a 7-Scenes ``pose.txt``; :class:`SkipFrame`
    (kind ``no_pose``) if unreadable, not 4x4 or not finite."""
    try:
        T = np.loadtxt(path, dtype=np.float64)
    except (OSError, ValueError) as err:
        raise SkipFrame("no_pose", f"{path.name}: unreadable pose ({err})") from None
    if T.shape != (4, 4) or not np.all(np.isfinite(T)) or not np.allclose(T[3], [0, 0, 0, 1]):
        raise SkipFrame("no_pose", f"{path.name}: not a finite 4x4 rigid transform")
    return T


def frame_pose(src: Path, num: str) -> NDArray[np.float64]:
    """(4, 4) float64 camera-to-world pose of frame ``num`` (its file name's digits) from its
    ``pose.txt``; :class:`SkipFrame` (kind ``no_pose``) if missing or unusable."""
    pose_file = src / f"frame-{num}.pose.txt"
    if not pose_file.is_file():
        raise SkipFrame("no_pose", f"{pose_file.name} not found")
    return read_pose_file(pose_file)


def _load(src: Path, num: str) -> Frame:
    depth_file = src / f"frame-{num}.depth.png"
    color_file = next((src / f"frame-{num}.color.{e}" for e in ("jpg", "png")
                       if (src / f"frame-{num}.color.{e}").is_file()), src / f"frame-{num}.color.jpg")
    rgb = load_color(color_file)
    depth = load_depth(depth_file)
    if (depth == _INVALID_DEPTH).any():
        depth = np.where(depth == _INVALID_DEPTH, 0, depth).astype(np.uint16)
        depth_file = None  # changed: the writer must encode it again
    T, note = None, None
    try:
        T = frame_pose(src, num)
    except SkipFrame as s:
        note = s.reason
    return Frame(rgb=rgb, depth=depth, T_world_cam=T, pose_note=note,
                 rgb_file=color_file if color_file.suffix == ".jpg" else None, depth_file=depth_file)


def open_sevenscenes(src: Path, given_k: tuple[NDArray[np.float64] | None, str | None]) -> Capture:
    """The frames of a 7-Scenes folder, in frame-number order. K: the user's (``--K``,
    ``--intrinsics``) or ``camera-intrinsics.txt``."""
    K, k_from = resolve_k(given_k, src / "camera-intrinsics.txt", "give --K fx,fy,cx,cy or --intrinsics FILE")
    nums = sorted((m.group(1) for p in src.iterdir() if (m := _DEPTH_RE.match(p.name))), key=int)
    frames = [PendingFrame(index=int(n), name=f"frame-{n}", load=lambda n=n: _load(src, n),
                           read_pose=lambda n=n: frame_pose(src, n)) for n in nums]
    return Capture(format=FORMAT, source=src, K=K, depth_scale_m=DEPTH_SCALE_M, frames=frames,
                   total=len(frames), info={"intrinsics_from": k_from, "pose": "frame-*.pose.txt (camera-to-world)"})
