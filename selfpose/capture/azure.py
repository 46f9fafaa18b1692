"""Azure Kinect ``.mkv`` recordings (Matroska files written by the Azure Kinect SDK's
``k4arecorder``), read through Open3D's ``o3d.io.AzureKinectMKVReader``.

The reader decodes each capture and transforms depth into the colour camera (the SDK's
``k4a_transformation``): frames come out registered at the colour size, with the colour
camera's intrinsics from the recording's calibration as the scene's K, depth in
millimetres. Frame ids are positions in the recording; captures missing colour or depth
are skipped and reported. No camera poses.

Open3D loads the SDK's ``libk4a``/``libk4arecord`` at run time; where they are not
installed no ``.mkv`` can be read, and the import says so in one line.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from selfpose.capture.frames import Capture, Frame, PendingFrame, SkipFrame, rgbd_from_arrays
from selfpose.errors import InputError

FORMAT = "azure-mkv"
EBML_MAGIC = b"\x1a\x45\xdf\xa3"
DEPTH_SCALE_M = 0.001


def check_mkv_header(path: Path) -> None:
    """:class:`InputError` unless ``path`` is a file that starts with a Matroska (EBML) header."""
    if not path.is_file():
        raise InputError(path, "file not found")
    with open(path, "rb") as f:
        head = f.read(4)
    if head != EBML_MAGIC:
        raise InputError(path, "not an Azure Kinect .mkv recording (no Matroska header)")


def frame_from_rgbd(color: object, depth: object, source: str | Path) -> Frame:
    """One frame from the arrays of an Open3D RGBD image of the reader: ``color`` (H, W, 3)
    uint8 RGB (or RGBA), ``depth`` (H, W[, 1]) uint16 millimetres, already aligned to colour.
    A capture without one of them (None or empty) is a :class:`SkipFrame`."""
    if color is None or depth is None or np.asarray(color).size == 0 or np.asarray(depth).size == 0:
        raise SkipFrame("unreadable", "capture without a colour or a depth image")
    rgb, d = rgbd_from_arrays(color, depth, source)
    return Frame(rgb=rgb, depth=d, pose_note="an Azure Kinect .mkv has no camera poses")


def _frames(reader, path: Path) -> Iterator[PendingFrame]:
    try:
        i = 0
        while not reader.is_eof():
            rgbd = reader.next_frame()
            c = None if rgbd is None else np.asarray(rgbd.color)
            d = None if rgbd is None else np.asarray(rgbd.depth)
            yield PendingFrame(i, f"capture {i}", lambda c=c, d=d: frame_from_rgbd(c, d, path))
            i += 1
    finally:
        reader.close()


def open_mkv(path: Path, given_k: tuple[NDArray[np.float64] | None, str | None]) -> Capture:
    """The frames of an Azure Kinect ``.mkv``; ``given_k`` replaces the recording's colour
    intrinsics if given."""
    check_mkv_header(path)
    import open3d as o3d

    reader = o3d.io.AzureKinectMKVReader()
    try:
        ok = reader.open(str(path))
    except RuntimeError as err:
        msg = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        if "libk4a" in msg:
            raise InputError(path, "cannot read Azure Kinect recordings here: Open3D needs the Azure Kinect "
                                   "SDK's libk4arecord.so, which is not installed") from None
        raise InputError(path, f"Open3D's Azure Kinect reader failed ({msg})") from None
    if not ok:
        raise InputError(path, "Open3D's Azure Kinect reader could not open it (damaged file, or not a k4arecorder file)")
    meta = reader.get_metadata()
    K = np.asarray(meta.intrinsics.intrinsic_matrix, dtype=np.float64)
    k_from = "recording calibration (colour camera)"
    if given_k[0] is not None:
        K, k_from = given_k[0], str(given_k[1])
    info = {"intrinsics_from": k_from, "stream_length_us": int(meta.stream_length_usec),
            "registration": "depth transformed to colour by the Azure Kinect SDK"}
    return Capture(format=FORMAT, source=path, K=K, depth_scale_m=DEPTH_SCALE_M, frames=_frames(reader, path),
                   registered=True, info=info)
