"""Real RGB-D sequences used as the backgrounds of composited stages.

A capture in any layout ``selfpose import`` reads (7-Scenes, TUM RGB-D, RealSense ``.bag``,
Azure Kinect ``.mkv``, image folder) is opened by its reader in :mod:`selfpose.capture`; a
BOP scene folder (``rgb/``, ``depth/``, ``scene_camera.json`` with ``cam_R_w2c``/
``cam_t_w2c``, as ``selfpose import`` writes it) through :mod:`selfpose.io.bop`. Both become
a :class:`~selfpose.capture.frames.Capture`, and :func:`sequence_from_capture` keeps the
frames with a device pose (only those can be composited; the others are listed with the
reason in :attr:`RealSequence.skipped`).

Pose rotations are re-orthonormalised here (:func:`orthonormalized`; the readers give them
as the data set has them). Colour is treated as aligned to depth at the depth camera's K
(7-Scenes colour and depth come from different, unregistered cameras; the BOP scenes made
from that data set are used the same way). Depth is metres, 0 = no reading; poses are
``T_world_cam`` (4, 4) float64, metres.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from selfpose.capture.frames import (
    Capture,
    Frame,
    PendingFrame,
    SkipFrame,
    known_pose,
    load_color,
    load_depth,
)
from selfpose.capture.tum import DEFAULT_TOLERANCE_S
from selfpose.errors import InputError
from selfpose.geometry import nearest_rotation

BOP_FORMAT = "bop"
_BOP_NO_POSE = "no cam_R_w2c/cam_t_w2c in scene_camera.json"


@dataclass
class RealSequence:
    """A real RGB-D sequence with reference camera poses.

    ``K`` (3, 3) float64 of the depth camera at ``width`` x ``height`` pixels;
    ``frame_ids``: the frames with a device pose, in capture order; ``poses`` {frame id:
    ``T_world_cam`` (4, 4)}, metres, rotations orthonormalised; ``format``: ``"bop"`` or
    the capture reader's format (``"7scenes"``, ``"tum"``, ...); ``frames`` {frame id: its
    pending frame}; ``skipped``: capture entries that cannot be composited, each
    ``{"frame", "kind", "reason"}`` and ``"index"`` where it is a frame (``kind``
    ``no_pose`` for a frame without a device pose)."""

    source: Path
    format: str
    K: NDArray[np.float64]
    width: int
    height: int
    depth_scale_m: float
    frame_ids: list[int]
    poses: dict[int, NDArray[np.float64]]
    frames: dict[int, PendingFrame] = field(repr=False, default_factory=dict)
    skipped: list[dict[str, Any]] = field(default_factory=list)

    def load(self, frame_id: int) -> Frame:
        """The frame as its reader gives it; :class:`InputError` naming it if it is unreadable."""
        pf = self.frames[frame_id]
        try:
            return pf.load()
        except SkipFrame as s:
            raise InputError(self.source, f"{pf.name}: {s.reason}") from None

    def read(self, frame_id: int) -> tuple[NDArray[np.uint8], NDArray[np.float32]]:
        """(H, W, 3) uint8 RGB and (H, W) float32 depth in metres (0 = missing) of one
        frame at the source resolution; the colour image is resized to the depth size if
        it differs (colour taken as aligned to depth)."""
        import cv2

        f = self.load(frame_id)
        if f.depth.shape != (self.height, self.width):
            raise InputError(f.depth_file or self.source, f"depth of {self.frames[frame_id].name} is "
                             f"{f.depth.shape[1]}x{f.depth.shape[0]}, expected {self.width}x{self.height}")
        rgb = f.rgb
        if rgb.shape[:2] != f.depth.shape:
            rgb = cv2.resize(rgb, (self.width, self.height), interpolation=cv2.INTER_AREA)
        return rgb, f.depth.astype(np.float32) * np.float32(self.depth_scale_m)


def orthonormalized(T: NDArray[np.float64]) -> NDArray[np.float64]:
    """(4, 4) rigid transform with the rotation of ``T`` projected onto the nearest rotation
    (SVD); 7-Scenes' reference rotations are orthonormal only to about 1e-4, and a pose
    written as w2c and read back must give the same camera."""
    out = np.asarray(T, dtype=np.float64).copy()
    out[:3, :3] = nearest_rotation(out[:3, :3])
    out[3] = [0, 0, 0, 1]
    return out


def device_pose(pf: PendingFrame) -> NDArray[np.float64]:
    """(4, 4) float64 ``T_world_cam`` of a pending frame as its reader gives it, read
    without the images where the reader can (``read_pose``), else by loading the frame;
    :class:`SkipFrame` (kind ``no_pose``, or why the frame cannot be used) if it has none."""
    if pf.read_pose is not None:
        return pf.read_pose()
    f = pf.load()
    return known_pose(f.T_world_cam, f.pose_note)


def open_bop_scene(src: Path, given_k: tuple[NDArray[np.float64] | None, str | None] = (None, None)) -> Capture:
    """A BOP scene folder as a :class:`Capture`: frames in frame-id order, K (the user's, if
    given, else the first frame's ``cam_K``) and depth scale of the first frame, device
    poses from ``cam_R_w2c``/``cam_t_w2c``."""
    from selfpose.io.bop import depth_path, read_scene_camera, rgb_path

    cams = read_scene_camera(src)
    c0 = next(iter(cams.values()))
    K, k_from = np.asarray(c0.K, dtype=np.float64), str(src / "scene_camera.json")
    if given_k[0] is not None:
        K, k_from = given_k[0], str(given_k[1])

    def load(fid: int) -> Frame:
        rgb_file, depth_file = rgb_path(src, fid), depth_path(src, fid)
        return Frame(rgb=load_color(rgb_file), depth=load_depth(depth_file), T_world_cam=cams[fid].T_world_cam,
                     pose_note=None if cams[fid].T_world_cam is not None else _BOP_NO_POSE,
                     rgb_file=rgb_file, depth_file=depth_file)

    frames = [PendingFrame(fid, f"frame {fid}", lambda fid=fid: load(fid),
                           read_pose=lambda fid=fid: known_pose(cams[fid].T_world_cam, _BOP_NO_POSE)) for fid in cams]
    return Capture(format=BOP_FORMAT, source=src, K=K, depth_scale_m=c0.depth_scale_m, frames=frames,
                   total=len(frames), info={"intrinsics_from": k_from})


def sequence_from_capture(capture: Capture) -> RealSequence:
    """The frames of ``capture`` with a device pose as a :class:`RealSequence` (the image
    size is the first such frame's depth size); the others go to ``skipped``.
    :class:`InputError` if no frame has a device pose."""
    poses: dict[int, NDArray[np.float64]] = {}
    frames: dict[int, PendingFrame] = {}
    skipped = [dict(s) for s in capture.skipped]
    it = iter(capture.frames)
    try:
        for pf in it:
            try:
                T = device_pose(pf)
            except SkipFrame as s:
                skipped.append({"frame": pf.name, "index": pf.index, "kind": s.kind, "reason": s.reason})
                continue
            poses[pf.id] = orthonormalized(T)
            frames[pf.id] = pf
    finally:
        close = getattr(it, "close", None)
        if close is not None:
            close()  # a reader's generator (a .bag, an .mkv) closes its file
    if not poses:
        why = next((e for e in skipped if e["kind"] == "no_pose"), skipped[0] if skipped else None)
        first = f"; first: {why['frame']}: {why['reason']}" if why else ""
        raise InputError(capture.source, f"no frame has a device pose ({len(skipped)} skipped{first}): a composited "
                         "stage needs the capture's camera poses (selfpose track-camera tracks them on the imported "
                         "scene)")
    seq = RealSequence(capture.source, capture.format, np.asarray(capture.K, dtype=np.float64), 0, 0,
                       capture.depth_scale_m, list(poses), poses, frames, skipped)
    seq.height, seq.width = seq.load(seq.frame_ids[0]).depth.shape
    return seq


def is_bop_scene(src: Path) -> bool:
    """Whether ``src`` is a folder with a ``scene_camera.json``."""
    return src.is_dir() and (src / "scene_camera.json").is_file()


def open_sequence(
    path: str | Path, fmt: str = "auto", given_k: tuple[NDArray[np.float64] | None, str | None] = (None, None),
    depth_scale_m: float | None = None, tolerance_s: float = DEFAULT_TOLERANCE_S,
) -> RealSequence:
    """Open a BOP scene folder (``scene_camera.json``) or any capture ``selfpose import``
    reads as a :class:`RealSequence` (:func:`sequence_from_capture`). ``fmt`` is ``auto``,
    ``bop`` or one of :data:`selfpose.capture.formats.FORMATS`; ``given_k``,
    ``depth_scale_m`` and ``tolerance_s`` are as in
    :func:`selfpose.capture.formats.open_capture` (``--K``/``--intrinsics``,
    ``--depth-scale-mm``, ``--tolerance-ms``). :class:`InputError` on anything else."""
    from selfpose.capture.formats import detect_format, open_capture

    src = Path(path)
    if fmt == "auto" and is_bop_scene(src):
        fmt = BOP_FORMAT
    if fmt == BOP_FORMAT:
        if not is_bop_scene(src):
            raise InputError(src, "not a BOP scene folder (no scene_camera.json)")
        if depth_scale_m is not None:
            raise InputError("--depth-scale-mm", "a BOP scene carries its own depth scale")
        return sequence_from_capture(open_bop_scene(src, given_k))
    if fmt == "auto" and src.is_dir():
        try:
            fmt = detect_format(src)
        except InputError as err:
            raise InputError(src, f"not a BOP scene (no scene_camera.json) and {err.problem}") from None
    return sequence_from_capture(open_capture(src, fmt, given_k, depth_scale_m, tolerance_s))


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
