"""Which reader a source needs (``--format auto`` looks at what is there) and opening it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from selfpose.capture import azure, folder, realsense, sevenscenes, tum
from selfpose.capture.frames import Capture
from selfpose.errors import InputError

FORMATS = (sevenscenes.FORMAT, tum.FORMAT, realsense.FORMAT, azure.FORMAT, folder.FORMAT)


def detect_format(src: Path) -> str:
    """The format of ``src``: a ``.bag`` or ``.mkv`` file by its suffix; a folder by its
    files (``rgb.txt`` + ``depth.txt``: TUM; ``frame-*.depth.png``: 7-Scenes; a colour
    folder + ``depth/``: folder)."""
    if not src.exists():
        raise InputError(src, "source not found")
    if src.is_file():
        suffix = src.suffix.lower()
        if suffix == ".bag":
            return realsense.FORMAT
        if suffix == ".mkv":
            return azure.FORMAT
        raise InputError(src, f"cannot tell the format of a {suffix or 'suffix-less'} file; "
                              "expected .bag (RealSense) or .mkv (Azure Kinect), or give --format")
    if tum.is_tum(src):
        return tum.FORMAT
    if sevenscenes.is_sevenscenes(src):
        return sevenscenes.FORMAT
    if folder.is_folder(src):
        return folder.FORMAT
    raise InputError(src, "cannot tell the format: no rgb.txt + depth.txt (TUM), frame-*.depth.png (7-Scenes) "
                          "or rgb/ + depth/ (folder); give --format")


def open_capture(src: Path, fmt: str, given_k: tuple[NDArray[np.float64] | None, str | None] = (None, None),
                 depth_scale_m: float | None = None, tolerance_s: float = tum.DEFAULT_TOLERANCE_S) -> Capture:
    """Open ``src`` as ``fmt`` (``auto`` or one of :data:`FORMATS`). ``given_k`` is the
    user's K and where it came from (it overrides what the format carries);
    ``depth_scale_m`` overrides the format's depth scale where it has none of its own
    (TUM, folder); ``tolerance_s`` is TUM's timestamp tolerance."""
    if fmt == "auto":
        fmt = detect_format(src)
    elif fmt not in FORMATS:
        raise InputError("--format", f"unknown format {fmt!r}; expected auto or one of {', '.join(FORMATS)}")
    if not src.exists():
        raise InputError(src, "source not found")
    if fmt in (realsense.FORMAT, azure.FORMAT):
        if depth_scale_m is not None:
            raise InputError("--depth-scale-mm", f"a {fmt} recording carries its own depth scale")
        return realsense.open_bag(src, given_k) if fmt == realsense.FORMAT else azure.open_mkv(src, given_k)
    if not src.is_dir():
        raise InputError(src, f"the {fmt} format is a folder, not a file")
    if fmt == sevenscenes.FORMAT:
        if depth_scale_m is not None:
            raise InputError("--depth-scale-mm", "7-Scenes depth is in millimetres; the option does not apply")
        return sevenscenes.open_sevenscenes(src, given_k)
    if fmt == tum.FORMAT:
        return tum.open_tum(src, given_k, tolerance_s=tolerance_s, depth_scale_m=depth_scale_m)
    return folder.open_folder(src, given_k, depth_scale_m=depth_scale_m)
