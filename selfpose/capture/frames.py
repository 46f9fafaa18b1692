"""What every capture reader hands the scene writer: a :class:`Capture` of lazily loaded
frames, each a :class:`Frame` or a :class:`SkipFrame` with the reason it cannot be used.

Frames: colour (Hc, Wc, 3) uint8 RGB in the colour camera; depth (H, W) uint16 in the
capture's raw units (``depth_scale_m`` metres per unit, 0 = no reading) in the depth
camera, whose K is the scene's; camera poses ``T_world_cam`` (4, 4) float64, metres,
mapping depth-camera points into the world (docs/architecture.md §2).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from selfpose.errors import InputError


class SkipFrame(Exception):
    """One frame cannot be imported (the rest can): ``kind`` is a short category for the
    report (``unreadable``, ``unmatched``, ``zero_depth``, ...), ``reason`` one line."""

    def __init__(self, kind: str, reason: str) -> None:
        self.kind = kind
        self.reason = reason
        super().__init__(reason)


@dataclass
class Frame:
    """One RGB-D frame as read.

    ``rgb`` (Hc, Wc, 3) uint8 RGB; ``depth`` (H, W) uint16 raw units, 0 = no reading;
    ``T_world_cam`` (4, 4) float64 or None (no device pose), with ``pose_note`` saying why
    when None. ``rgb_file``/``depth_file``: source files that hold exactly these pixels
    (a JPEG colour image; a uint16 depth PNG in the capture's units), which the writer may
    copy byte for byte instead of encoding the arrays again."""

    rgb: NDArray[np.uint8]
    depth: NDArray[np.uint16]
    T_world_cam: NDArray[np.float64] | None = None
    pose_note: str | None = None
    rgb_file: Path | None = None
    depth_file: Path | None = None


@dataclass
class PendingFrame:
    """A frame not loaded yet: ``index`` is its position in the source (the BOP frame id
    unless ``frame_id`` is given), ``name`` what the report calls it, ``load()`` reads it
    (raising :class:`SkipFrame` if it cannot be used). ``read_pose()``, where the reader
    can tell the device pose without the images, gives that (4, 4) float64
    ``T_world_cam`` or raises :class:`SkipFrame` (kind ``no_pose``, or why the frame cannot
    be used); None: only ``load()`` tells."""

    index: int
    name: str
    load: Callable[[], Frame]
    frame_id: int | None = None
    read_pose: Callable[[], NDArray[np.float64]] | None = None

    @property
    def id(self) -> int:
        return self.index if self.frame_id is None else self.frame_id


@dataclass
class Capture:
    """A capture opened by a reader.

    ``K`` (3, 3) float64: intrinsics of the depth camera (the scene's camera), pixels;
    ``depth_scale_m``: metres per raw depth unit; ``frames``: the pending frames in source
    order; ``total``: how many there are, if known (for the progress bar); ``skipped``:
    entries dropped before they became frames (e.g. depth images no colour image matched),
    each ``{"frame", "kind", "reason"}``; ``registered``: colour already registered to
    depth by the sensor's SDK; ``info``: format details for the report."""

    format: str
    source: Path
    K: NDArray[np.float64]
    depth_scale_m: float
    frames: Iterable[PendingFrame]
    total: int | None = None
    skipped: list[dict[str, Any]] = field(default_factory=list)
    registered: bool = False
    info: dict[str, Any] = field(default_factory=dict)


def known_pose(T_world_cam: NDArray[np.float64] | None, note: str | None) -> NDArray[np.float64]:
    """``T_world_cam`` (4, 4) float64 as given; :class:`SkipFrame` (kind ``no_pose``, reason
    ``note``) if it is None."""
    if T_world_cam is None:
        raise SkipFrame("no_pose", note or "no device pose")
    return T_world_cam


def rgbd_from_arrays(color: Any, depth: Any, source: str | Path) -> tuple[NDArray[np.uint8], NDArray[np.uint16]]:
    """Colour and depth arrays from a sensor SDK (Open3D's readers) as a frame's pixels.

    ``color``: (H, W, 3) RGB or (H, W, 4) RGBA uint8 (alpha dropped); ``depth``: (H, W) or
    (H, W, 1) uint16. Both must have the same size (the SDK aligned depth to colour).
    Returns contiguous (H, W, 3) uint8 and (H, W) uint16 copies; anything else is an
    :class:`InputError` naming ``source``."""
    c = np.asarray(color)
    d = np.asarray(depth)
    if d.ndim == 3 and d.shape[2] == 1:
        d = d[..., 0]
    if c.dtype != np.uint8 or c.ndim != 3 or c.shape[2] not in (3, 4):
        raise InputError(source, f"colour frame must be (H, W, 3|4) uint8, got {c.shape} {c.dtype}")
    if d.dtype != np.uint16 or d.ndim != 2:
        raise InputError(source, f"depth frame must be (H, W) uint16, got {d.shape} {d.dtype}")
    if c.shape[:2] != d.shape:
        raise InputError(source, f"colour {c.shape[1]}x{c.shape[0]} and depth {d.shape[1]}x{d.shape[0]} "
                                 "frames differ in size (depth not aligned to colour)")
    return np.ascontiguousarray(c[..., :3]), np.ascontiguousarray(d)


def load_color(path: Path) -> NDArray[np.uint8]:
    """(H, W, 3) uint8 RGB of a colour image file (PNG, JPEG); :class:`SkipFrame` if it is
    missing or unreadable."""
    from selfpose.io.files import read_png

    try:
        return read_png(path, color=True)
    except InputError as err:
        raise SkipFrame("unreadable", f"{path.name}: {err.problem}") from None


def load_depth(path: Path) -> NDArray[np.uint16]:
    """(H, W) uint16 raw units of a depth PNG; :class:`SkipFrame` if it is missing,
    unreadable or not 16-bit single channel."""
    from selfpose.io.files import read_png

    try:
        d = read_png(path, color=False)
    except InputError as err:
        raise SkipFrame("unreadable", f"{path.name}: {err.problem}") from None
    if d.dtype != np.uint16:
        raise SkipFrame("unreadable", f"{path.name}: depth image must be 16-bit, got {d.dtype}")
    return d
