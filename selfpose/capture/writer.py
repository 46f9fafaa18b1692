"""Writing an opened :class:`~selfpose.capture.frames.Capture` as a BOP scene (docs/architecture.md §3):
``rgb/NNNNNN.png`` (or ``.jpg``), ``depth/NNNNNN.png`` (uint16, the capture's units),
``scene_camera.json`` (``cam_K`` row-wise, ``depth_scale`` mm per unit, ``cam_R_w2c``/
``cam_t_w2c`` in mm where the frame has a device pose) and ``import_report.json`` (what was
read, what was skipped and why).

The scene is built in a temporary folder beside ``out`` and renamed to ``out`` at the end:
a failure leaves nothing at ``out``. An existing non-empty ``out`` is refused.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import sys
import tempfile
from collections import Counter
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from selfpose.capture.frames import Capture, Frame, PendingFrame, SkipFrame
from selfpose.errors import InputError

RGB_FORMATS = ("png", "jpg")
JPEG_QUALITY = 95


@dataclass(frozen=True)
class Registration:
    """How to register colour to depth: the colour camera's ``K_color`` (3, 3) and
    ``T_color_depth`` (4, 4, metres, depth-camera points to colour-camera points)."""

    K_color: NDArray[np.float64]
    T_color_depth: NDArray[np.float64]


def scene_camera_entry(K: NDArray[np.float64], depth_scale_m: float,
                       T_world_cam: NDArray[np.float64] | None) -> dict[str, list[float] | float]:
    """One frame's ``scene_camera.json`` entry: ``cam_K`` (9, row-wise), ``depth_scale`` (mm
    per unit) and, with a pose, ``cam_R_w2c`` = R^T and ``cam_t_w2c`` = -R^-1 t in mm for
    ``T_world_cam`` = [R | t].

    For a rotation R this is the usual world-to-camera inverse (what
    :func:`selfpose.io.bop.write_scene_camera` writes). Some data sets' rotations are not
    quite orthonormal (7-Scenes': singular values 0.9998-0.9999); this form makes the rigid
    inverse that BOP readers apply (R_c2w = R_w2c^T, t_c2w = -R_w2c^T t_w2c) give back the
    data set's pose exactly instead of one off by up to 0.4 mm."""
    e: dict[str, list[float] | float] = {"cam_K": [float(v) for v in np.asarray(K, dtype=np.float64).reshape(9)],
                                         "depth_scale": depth_scale_m * 1000.0}
    if T_world_cam is not None:
        R, t = np.asarray(T_world_cam[:3, :3], dtype=np.float64), np.asarray(T_world_cam[:3, 3], dtype=np.float64)
        e["cam_R_w2c"] = [float(v) for v in R.T.reshape(9)]
        e["cam_t_w2c"] = [float(v) for v in -np.linalg.solve(R, t) * 1000.0]
    return e


def check_out_dir(out: Path) -> None:
    """:class:`InputError` if ``out`` exists and is not an empty folder."""
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise InputError(out, "already exists and is not empty; give a new --out folder")


def _skip(pf: PendingFrame, kind: str, reason: str) -> dict[str, Any]:
    return {"frame": pf.name, "index": pf.index, "kind": kind, "reason": reason}


class _SceneBuilder:
    """Writes frames into the temporary scene folder ``root``."""

    def __init__(self, capture: Capture, root: Path, registration: Registration | None, rgb_format: str) -> None:
        self.c, self.root, self.reg, self.rgb_format = capture, root, registration, rgb_format
        self.size: tuple[int, int] | None = None  # (H, W) of the depth images
        self.cams: dict[str, dict[str, Any]] = {}
        self.sources: dict[str, str] = {}
        self.no_pose: list[dict[str, Any]] = []

    def _check_size(self, pf: PendingFrame, f: Frame) -> NDArray[np.uint8]:
        """The frame's colour in the depth camera, (H, W, 3) uint8: registered with the
        extrinsic if given; else the colour as it is, which must be the depth's size."""
        from selfpose.camera import Intrinsics

        H, W = f.depth.shape
        if self.size is None:
            Intrinsics(self.c.K, W, H).validate(f"{self.c.source} (intrinsics {self.c.info.get('intrinsics_from', '')})")
            self.size = (H, W)
        elif (H, W) != self.size:
            raise SkipFrame("size", f"depth {W}x{H} differs from the first frame's {self.size[1]}x{self.size[0]}")
        if self.reg is not None:
            from selfpose.capture.register import register_color_to_depth

            rgb, _ = register_color_to_depth(f.rgb, self.reg.K_color, f.depth * self.c.depth_scale_m,
                                             self.c.K, self.reg.T_color_depth)
            return rgb
        if f.rgb.shape[:2] != (H, W):
            where = f.rgb_file or f.depth_file or self.c.source
            raise InputError(where, f"colour {f.rgb.shape[1]}x{f.rgb.shape[0]} and depth {W}x{H} differ in size and no "
                                    "--depth-to-color extrinsic (with --color-K) was given to register colour to depth")
        return f.rgb

    def add(self, pf: PendingFrame, f: Frame) -> None:
        import cv2

        from selfpose.io import bop
        from selfpose.io.files import atomic_write_bytes, write_png

        rgb = self._check_size(pf, f)
        fid = pf.id
        copy_rgb = self.reg is None and f.rgb_file is not None and f.rgb_file.suffix.lower() in (".jpg", ".jpeg")
        if self.rgb_format == "jpg":
            dst = self.root / "rgb" / f"{fid:06d}.jpg"
            if copy_rgb:
                atomic_write_bytes(dst, Path(f.rgb_file).read_bytes())  # the source's JPEG, unchanged
            else:
                ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
                if not ok:
                    raise OSError(f"could not encode JPEG for {dst}")
                atomic_write_bytes(dst, buf.tobytes())
        else:
            write_png(bop.rgb_path(self.root, fid), rgb)
        if f.depth_file is not None:
            atomic_write_bytes(bop.depth_path(self.root, fid), Path(f.depth_file).read_bytes())  # same pixels
        else:
            write_png(bop.depth_path(self.root, fid), f.depth)
        self.cams[str(fid)] = scene_camera_entry(self.c.K, self.c.depth_scale_m, f.T_world_cam)
        self.sources[str(fid)] = pf.name
        if f.T_world_cam is None:
            self.no_pose.append({"frame": pf.name, "frame_id": fid, "reason": f.pose_note or "no pose"})


def write_scene(capture: Capture, out: Path, *, stride: int = 1, max_frames: int | None = None,
                   registration: Registration | None = None, rgb_format: str = "png",
                   progress: bool = True) -> dict[str, Any]:
    """Write ``capture`` as a BOP scene at ``out``; returns the report (also written as
    ``out/import_report.json``).

    Every ``stride``-th source frame is read (the first included), up to ``max_frames``
    frames written. A frame that cannot be used (unreadable image, no depth partner, depth
    all zero) is skipped and reported; bad input that concerns the whole capture (colour
    and depth of different sizes without a ``registration``, intrinsics that do not fit the
    images, no usable frame at all) is an :class:`InputError`, and nothing is left at ``out``.
    ``rgb_format`` ``jpg`` writes ``rgb/NNNNNN.jpg``, copying a JPEG source's bytes as they
    are (faster, no second compression); ``png`` (default) is lossless."""
    if stride < 1:
        raise InputError("--stride", f"must be >= 1, got {stride}")
    if max_frames is not None and max_frames < 1:
        raise InputError("--max-frames", f"must be >= 1, got {max_frames}")
    if rgb_format not in RGB_FORMATS:
        raise InputError("--rgb-format", f"must be png or jpg, got {rgb_format!r}")
    if registration is not None and capture.registered:
        raise InputError("--depth-to-color", f"a {capture.format} recording comes with depth already aligned to colour")
    check_out_dir(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.importing-", dir=out.parent))
    try:
        report = _build(capture, tmp, stride, max_frames, registration, rgb_format, progress)
        check_out_dir(out)  # again: something may have appeared meanwhile
        if out.exists():
            out.rmdir()
        os.rename(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return report


def _each(frames: Iterable[PendingFrame]) -> Iterator[PendingFrame]:
    """A generator over ``frames``: closing it closes a reader's generator (and its file)."""
    yield from frames


def _build(capture: Capture, tmp: Path, stride: int, max_frames: int | None, registration: Registration | None,
           rgb_format: str, progress: bool) -> dict[str, Any]:
    from tqdm import tqdm

    from selfpose.io.files import atomic_write_json

    b = _SceneBuilder(capture, tmp, registration, rgb_format)
    skipped = [dict(s) for s in capture.skipped]
    total = None
    if capture.total is not None:
        total = -(-capture.total // stride)
        total = min(total, max_frames) if max_frames else total
    n_read = 0
    # disable=None: the bar shows on a terminal only, never in a log or a pipe
    with contextlib.closing(_each(capture.frames)) as frames, \
            tqdm(total=total, desc="import", unit="frame", file=sys.stderr, disable=None if progress else True) as bar:
        for k, pf in enumerate(frames):
            if k % stride:
                continue
            n_read += 1
            try:
                f = pf.load()
                if not f.depth.any():
                    raise SkipFrame("zero_depth", "depth image has no reading (all zero)")
                b.add(pf, f)
            except SkipFrame as s:
                skipped.append(_skip(pf, s.kind, s.reason))
            bar.update(1)
            if max_frames is not None and len(b.cams) >= max_frames:
                break
    if not b.cams:
        first = f"; first: {skipped[0]['frame']}: {skipped[0]['reason']}" if skipped else ""
        raise InputError(capture.source, f"no frame could be imported ({len(skipped)} skipped{first})")
    atomic_write_json(tmp / "scene_camera.json", dict(sorted(b.cams.items(), key=lambda kv: int(kv[0]))))
    H, W = b.size or (0, 0)
    report = {
        "source": str(capture.source),
        "format": capture.format,
        "frames_written": len(b.cams),
        "frames_read": n_read,
        "frames_skipped": len(skipped),
        "frames_with_device_pose": len(b.cams) - len(b.no_pose),
        "stride": stride,
        "max_frames": max_frames,
        "image_size": [W, H],
        "cam_K": [float(v) for v in np.asarray(capture.K).reshape(9)],
        "depth_scale_mm": capture.depth_scale_m * 1000.0,
        "rgb_format": rgb_format,
        "registration": ("reprojected into the depth camera with --depth-to-color" if registration is not None
                         else capture.info.get("registration", "none: colour and depth used as they are")),
        "skipped_by_kind": dict(Counter(s["kind"] for s in skipped)),
        "skipped": skipped,
        "frames_without_pose": b.no_pose,
        "frame_sources": b.sources,
        "info": capture.info,
    }
    atomic_write_json(tmp / "import_report.json", report)
    return report


def report_lines(report: dict[str, Any], out: Path, limit: int = 10) -> list[str]:
    """A human summary of an import report: counts, then up to ``limit`` skipped frames."""
    lines = [f"imported {report['frames_written']} frames ({report['image_size'][0]}x{report['image_size'][1]}, "
             f"{report['frames_with_device_pose']} with device poses) from {report['source']} ({report['format']}) "
             f"into {out}; {report['frames_skipped']} skipped"
             + (f" ({', '.join(f'{k}: {v}' for k, v in report['skipped_by_kind'].items())})" if report["skipped"] else "")]
    for s in report["skipped"][:limit]:
        lines.append(f"  skipped {s['frame']}: {s['reason']}")
    if len(report["skipped"]) > limit:
        lines.append(f"  ... and {len(report['skipped']) - limit} more")
    n_np = len(report["frames_without_pose"])
    if n_np and report["frames_with_device_pose"]:
        lines.append(f"  {n_np} frames have no device pose (first: {report['frames_without_pose'][0]['reason']})")
    lines.append(f"report: {out / 'import_report.json'}")
    return lines
