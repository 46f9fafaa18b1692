"""Real RGB-D sequences used as the backgrounds of composited stages.

Two layouts are read: a BOP scene folder (``rgb/``, ``depth/``, ``scene_camera.json`` with
``cam_R_w2c``/``cam_t_w2c`` on every frame, as ``selfpose import`` writes it) and the raw
Microsoft 7-Scenes layout (``frame-NNNNNN.color.jpg``, ``frame-NNNNNN.depth.png`` in mm,
``frame-NNNNNN.pose.txt`` camera-to-world in metres, ``camera-intrinsics.txt``).

Pose rotations are re-orthonormalised on reading (:func:`orthonormalized`). Colour is
treated as aligned to depth at the depth camera's K (7-Scenes colour and depth
come from different, unregistered cameras; the BOP scenes made from that data set are used
the same way). Depth is metres, 0 = no reading; poses are ``T_world_cam`` (4, 4) float64.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from selfpose.errors import InputError

_SEVEN_DEPTH = re.compile(r"^frame-(\d+)\.depth\.png$")
SEVEN_SCENES_INVALID = 65535  # the original release's "no reading"


@dataclass
class RealSequence:
    """A real RGB-D sequence with reference camera poses.

    ``K`` (3, 3) float64 of the depth camera at ``width`` x ``height`` pixels;
    ``frame_ids`` in capture order; ``poses`` {frame id: ``T_world_cam`` (4, 4)}, metres;
    ``layout`` is ``"bop"`` or ``"7scenes"``.
    """

    source: Path
    layout: str
    K: NDArray[np.float64]
    width: int
    height: int
    depth_scale_m: float
    frame_ids: list[int]
    poses: dict[int, NDArray[np.float64]]

    def read(self, frame_id: int) -> tuple[NDArray[np.uint8], NDArray[np.float32]]:
        """(H, W, 3) uint8 RGB and (H, W) float32 depth in metres (0 = missing) of one
        frame at the source resolution; the colour image is resized to the depth size if
        it differs (colour taken as aligned to depth)."""
        import cv2

        from selfpose.io.files import read_png

        if self.layout == "bop":
            from selfpose.io.bop import depth_path, rgb_path

            rgb_file, depth_file = rgb_path(self.source, frame_id), depth_path(self.source, frame_id)
        else:
            rgb_file = self.source / f"frame-{frame_id:06d}.color.jpg"
            if not rgb_file.is_file():
                rgb_file = rgb_file.with_suffix(".png")
            depth_file = self.source / f"frame-{frame_id:06d}.depth.png"
        rgb = read_png(rgb_file, color=True)
        raw = read_png(depth_file, color=False)
        if raw.dtype != np.uint16 or raw.ndim != 2:
            raise InputError(depth_file, f"depth image must be 16-bit single channel, got {raw.dtype}")
        if self.layout == "7scenes":
            raw = np.where(raw == SEVEN_SCENES_INVALID, 0, raw)
        if raw.shape != (self.height, self.width):
            raise InputError(depth_file, f"depth is {raw.shape[1]}x{raw.shape[0]}, expected {self.width}x{self.height}")
        if rgb.shape[:2] != raw.shape:
            rgb = cv2.resize(rgb, (self.width, self.height), interpolation=cv2.INTER_AREA)
        return rgb, raw.astype(np.float32) * np.float32(self.depth_scale_m)


def orthonormalized(T: NDArray[np.float64]) -> NDArray[np.float64]:
    """(4, 4) rigid transform with the rotation of ``T`` projected onto the nearest rotation
    (SVD); 7-Scenes' reference rotations are orthonormal only to about 1e-4, and a pose
    written as w2c and read back must give the same camera."""
    U, _, Vt = np.linalg.svd(T[:3, :3])
    R = U @ Vt
    if np.linalg.det(R) < 0:
        R = U @ np.diag([1.0, 1.0, -1.0]) @ Vt
    out = np.asarray(T, dtype=np.float64).copy()
    out[:3, :3] = R
    out[3] = [0, 0, 0, 1]
    return out


def _open_bop(src: Path) -> RealSequence:
    from selfpose.io.bop import depth_path, read_scene_camera

    cams = read_scene_camera(src)
    missing = [fid for fid, c in cams.items() if c.T_world_cam is None]
    if missing:
        raise InputError(src / "scene_camera.json", f"{len(missing)} frames (first {missing[0]}) lack cam_R_w2c/cam_t_w2c: "
                         "a composited stage needs the capture's camera poses")
    first = next(iter(cams))
    from selfpose.io.files import read_png

    h, w = read_png(depth_path(src, first), color=False).shape[:2]
    c0 = cams[first]
    return RealSequence(src, "bop", np.asarray(c0.K, dtype=np.float64), w, h, c0.depth_scale_m, list(cams),
                        {fid: orthonormalized(c.T_world_cam) for fid, c in cams.items()})


def _open_sevenscenes(src: Path) -> RealSequence:
    intr = src / "camera-intrinsics.txt"
    if not intr.is_file():
        raise InputError(intr, "camera-intrinsics.txt not found (the depth camera's 3x3 K)")
    try:
        K = np.loadtxt(intr, dtype=np.float64).reshape(3, 3)
    except ValueError as err:
        raise InputError(intr, f"not a 3x3 matrix ({err})") from None
    ids = sorted(int(m.group(1)) for p in src.iterdir() if (m := _SEVEN_DEPTH.match(p.name)))
    poses = {}
    for fid in ids:
        pf = src / f"frame-{fid:06d}.pose.txt"
        try:
            T = np.loadtxt(pf, dtype=np.float64)
        except (OSError, ValueError) as err:
            raise InputError(pf, f"unreadable camera pose ({err})") from None
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise InputError(pf, "camera pose is not a finite 4x4 matrix")
        poses[fid] = orthonormalized(T)
    from selfpose.io.files import read_png

    h, w = read_png(src / f"frame-{ids[0]:06d}.depth.png", color=False).shape[:2]
    return RealSequence(src, "7scenes", K, w, h, 0.001, ids, poses)


def open_sequence(path: str | Path) -> RealSequence:
    """Open a BOP scene folder (``scene_camera.json``) or a raw 7-Scenes folder
    (``frame-*.depth.png``) as a :class:`RealSequence`; :class:`InputError` otherwise."""
    src = Path(path)
    if not src.is_dir():
        raise InputError(src, "background capture folder not found")
    if (src / "scene_camera.json").is_file():
        return _open_bop(src)
    if any(_SEVEN_DEPTH.match(p.name) for p in src.glob("frame-*.depth.png")):
        return _open_sevenscenes(src)
    raise InputError(src, "not a BOP scene (scene_camera.json) nor a 7-Scenes folder (frame-*.depth.png)")


def downscale_intrinsics(K: NDArray[np.float64], factor: int) -> NDArray[np.float64]:
    """K (3, 3) of an image downscaled by an integer ``factor`` in blocks of factor x factor
    pixels, pixel centres kept in the OpenCV convention: u' = (u + 0.5) / f - 0.5."""
    Ks = np.asarray(K, dtype=np.float64).copy()
    Ks[0, 0] /= factor
    Ks[1, 1] /= factor
    Ks[0, 2] = (Ks[0, 2] + 0.5) / factor - 0.5
    Ks[1, 2] = (Ks[1, 2] + 0.5) / factor - 0.5
    return Ks


def downscale_rgbd(
    rgb: NDArray[np.uint8], depth_m: NDArray[np.float32], factor: int, jump_m: float
) -> tuple[NDArray[np.uint8], NDArray[np.float32]]:
    """Downscale (H, W, 3) uint8 RGB and (H, W) float32 depth (m, 0 = missing) by an integer
    ``factor`` (H, W divisible by it). Colour: block mean. Depth per block: the mean of its
    valid readings, or their minimum (the nearer surface) where they spread more than
    ``jump_m`` (no flying pixels between surfaces); 0 where none is valid."""
    if factor == 1:
        return rgb, depth_m
    import cv2

    h, w = depth_m.shape
    hs, ws = h // factor, w // factor
    rgb_s = cv2.resize(rgb, (ws, hs), interpolation=cv2.INTER_AREA)
    blocks = np.asarray(depth_m, dtype=np.float32)[: hs * factor, : ws * factor]
    blocks = blocks.reshape(hs, factor, ws, factor).transpose(0, 2, 1, 3).reshape(hs, ws, factor * factor)
    valid = blocks > 0
    n = valid.sum(-1)
    mean = np.where(n > 0, blocks.sum(-1) / np.maximum(n, 1), 0.0)
    lo = np.where(valid, blocks, np.inf).min(-1)
    hi = np.where(valid, blocks, -np.inf).max(-1)
    out = np.where(n == 0, 0.0, np.where(hi - lo > jump_m, lo, mean))
    return rgb_s, out.astype(np.float32)
