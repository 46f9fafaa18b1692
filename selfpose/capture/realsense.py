"""Intel RealSense ``.bag`` recordings (ROS 1 bag files written by librealsense), read
through Open3D's ``o3d.t.io.RSBagReader``.

The reader plays the first colour and depth streams back and aligns depth to colour
(librealsense's ``rs2::align``): frames come out registered, at the colour stream's size,
with the colour stream's intrinsics (its metadata) as the scene's K. The depth scale is
the bag's depth units (metadata ``depth_scale``, units per metre, float32 in librealsense:
read back to 7 significant digits). Frame ids are positions in playback order. Playback
drops the first frameset and any it cannot pair; the report counts what came out against
``stream_length * fps``. A bag has no camera poses here.

librealsense 2.58 and later record ROS 2 bags (``.db3``, SQLite), which the librealsense
inside Open3D 0.20 cannot play: such a file is refused with a line saying so.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from selfpose.capture.frames import Capture, Frame, PendingFrame, rgbd_from_arrays
from selfpose.errors import InputError

FORMAT = "realsense-bag"
ROSBAG_MAGIC = b"#ROSBAG V2.0"
SQLITE_MAGIC = b"SQLite format 3\x00"


def check_bag_header(path: Path) -> None:
    """:class:`InputError` unless ``path`` is a file that starts like a ROS 1 bag."""
    if not path.is_file():
        raise InputError(path, "file not found")
    with open(path, "rb") as f:
        head = f.read(16)
    if head.startswith(SQLITE_MAGIC):
        raise InputError(path, "a ROS 2 (.db3, SQLite) recording, written by librealsense >= 2.58; "
                               "Open3D's RealSense reader plays ROS 1 .bag files only")
    if not head.startswith(ROSBAG_MAGIC):
        raise InputError(path, "not a RealSense .bag recording (no ROS bag header)")


def depth_scale_from_metadata(units_per_m: float, source: Path) -> float:
    """Metres per depth unit from Open3D's metadata ``depth_scale`` (units per metre)."""
    if not np.isfinite(units_per_m) or units_per_m <= 0:
        raise InputError(source, f"the bag's depth scale is not usable ({units_per_m})")
    return float(f"{1.0 / units_per_m:.7g}")


def _frames(reader, path: Path) -> Iterator[PendingFrame]:
    import open3d as o3d

    quiet = o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error)
    quiet.__enter__()  # Open3D logs "EOF reached" at info level
    try:
        i = 0
        while not reader.is_eof():
            im = reader.next_frame()
            if im.is_empty():
                break
            ts = reader.get_timestamp()
            rgb, depth = rgbd_from_arrays(np.asarray(im.color), np.asarray(im.depth), path)
            yield PendingFrame(i, f"frame {i} at {ts} us", lambda c=rgb, d=depth: Frame(
                rgb=c, depth=d, pose_note="a .bag has no camera poses"))
            i += 1
    finally:
        reader.close()
        quiet.__exit__(None, None, None)


def open_bag(path: Path, given_k: tuple[NDArray[np.float64] | None, str | None]) -> Capture:
    """The frames of a RealSense ``.bag``; ``given_k`` (``--K``/``--intrinsics``) replaces the
    bag's colour intrinsics if given."""
    check_bag_header(path)
    import open3d as o3d

    reader = o3d.t.io.RSBagReader()
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        try:
            ok = reader.open(str(path))
        except RuntimeError as err:
            raise InputError(path, f"librealsense could not play it ({str(err).strip().splitlines()[0]})") from None
    if not ok:
        raise InputError(path, "librealsense could not play it (damaged file, or no colour and depth stream)")
    meta = reader.metadata
    K = np.asarray(meta.intrinsics.intrinsic_matrix, dtype=np.float64)
    k_from = "bag metadata (colour stream)"
    if given_k[0] is not None:
        K, k_from = given_k[0], str(given_k[1])
    expected = int(round(meta.stream_length_usec * meta.fps / 1e6))
    info = {"intrinsics_from": k_from, "device": meta.device_name, "serial_number": meta.serial_number,
            "fps": meta.fps, "stream_length_us": int(meta.stream_length_usec),
            "frames_expected_from_length": expected, "color_format": meta.color_format,
            "registration": "depth aligned to colour by librealsense"}
    return Capture(format=FORMAT, source=path, K=K, depth_scale_m=depth_scale_from_metadata(meta.depth_scale, path),
                   frames=_frames(reader, path), total=expected or None, registered=True, info=info)
