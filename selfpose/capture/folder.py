"""A plain folder: colour images in ``rgb/`` (or ``color/``, ``colour/``), uint16 depth PNGs
in ``depth/``, paired by file stem (``rgb/0001.jpg`` with ``depth/0001.png``), in natural
order of the stems (numbers as numbers). Frame ids are positions in that order. The
intrinsics are the depth camera's: ``--K``/``--intrinsics`` or ``camera.txt`` in the folder;
the depth scale is ``--depth-scale-mm`` (default 1 mm per unit). No camera poses.
"""

from __future__ import annotations

import re
from pathlib import Path

from numpy.typing import NDArray

from selfpose.capture.calib import resolve_k
from selfpose.capture.frames import Capture, Frame, PendingFrame, load_color, load_depth
from selfpose.errors import InputError

FORMAT = "folder"
COLOR_DIRS = ("rgb", "color", "colour")
COLOR_EXTS = (".png", ".jpg", ".jpeg")
INTRINSICS_FILE = "camera.txt"


def color_dir(src: Path) -> Path | None:
    """The colour subfolder of ``src``, if any."""
    return next((src / d for d in COLOR_DIRS if (src / d).is_dir()), None)


def is_folder(src: Path) -> bool:
    """Whether ``src`` has a colour subfolder and ``depth/``."""
    return src.is_dir() and color_dir(src) is not None and (src / "depth").is_dir()


def _natural(stem: str) -> list:
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", stem)]


def _load(c: Path, d: Path) -> Frame:
    return Frame(rgb=load_color(c), depth=load_depth(d),
                 rgb_file=c if c.suffix.lower() in (".jpg", ".jpeg") else None, depth_file=d, pose_note="folder format has no poses")


def open_folder(src: Path, given_k: tuple[NDArray | None, str | None], depth_scale_m: float | None = None) -> Capture:
    """The frames of an image folder (see the module docstring)."""
    cdir = color_dir(src)
    if cdir is None or not (src / "depth").is_dir():
        raise InputError(src, f"expected a colour folder ({'/, '.join(COLOR_DIRS)}/) and depth/")
    K, k_from = resolve_k(given_k, src / INTRINSICS_FILE,
                          f"give --K fx,fy,cx,cy or --intrinsics FILE, or write 'fx fy cx cy' into {INTRINSICS_FILE}")
    colors = {p.stem: p for p in cdir.iterdir() if p.suffix.lower() in COLOR_EXTS}
    depths = {p.stem: p for p in (src / "depth").iterdir() if p.suffix.lower() == ".png"}
    stems = sorted(set(colors) & set(depths), key=_natural)
    frames = [PendingFrame(i, f"{cdir.name}/{colors[s].name}", lambda s=s: _load(colors[s], depths[s]))
              for i, s in enumerate(stems)]
    skipped = [{"frame": f"{cdir.name}/{colors[s].name}", "kind": "unmatched", "reason": "no depth image with this name"}
               for s in sorted(set(colors) - set(depths), key=_natural)]
    skipped += [{"frame": f"depth/{depths[s].name}", "kind": "unmatched", "reason": "no colour image with this name"}
                for s in sorted(set(depths) - set(colors), key=_natural)]
    return Capture(format=FORMAT, source=src, K=K, depth_scale_m=depth_scale_m or 0.001, frames=frames,
                   total=len(frames), skipped=skipped, info={"intrinsics_from": k_from})
