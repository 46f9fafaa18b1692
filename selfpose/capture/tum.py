"""TUM RGB-D layout: ``rgb.txt`` and ``depth.txt`` (``timestamp path`` per line, paths
relative to the folder, ``#`` comments), optional ``groundtruth.txt`` (``timestamp tx ty tz
qx qy qz qw``, camera-to-world, metres), and the images they name.

Each colour image is one frame (frame id = its line's position in ``rgb.txt``), paired
one-to-one with the nearest depth image within a tolerance (default 20 ms; pairs are taken
closest first, as TUM's ``associate.py`` does). The pose is the ground truth at the depth
image's time: interpolated (linear position, slerp rotation) between the two samples
around it when they are at most two tolerances apart, else the nearest sample within the
tolerance, else none (reported). Depth is in units of 1/5000 m (0.2 mm) unless told.
TUM's files carry no intrinsics: give ``--K``/``--intrinsics`` or put ``fx fy cx cy`` in
``camera.txt`` beside ``rgb.txt``.
"""

from __future__ import annotations

from functools import partial
from pathlib import Path
from typing import NoReturn

import numpy as np
from numpy.typing import NDArray

from selfpose.capture.calib import resolve_k
from selfpose.capture.frames import (
    Capture,
    Frame,
    PendingFrame,
    SkipFrame,
    known_pose,
    load_color,
    load_depth,
)
from selfpose.errors import InputError
from selfpose.geometry import make_transform, quaternion_to_matrix

FORMAT = "tum"
DEPTH_SCALE_M = 1.0 / 5000.0
DEFAULT_TOLERANCE_S = 0.02
INTRINSICS_FILE = "camera.txt"


def is_tum(src: Path) -> bool:
    """Whether ``src`` is a folder with ``rgb.txt`` and ``depth.txt``."""
    return src.is_dir() and (src / "rgb.txt").is_file() and (src / "depth.txt").is_file()


def _lines(path: Path) -> list[tuple[int, list[str]]]:
    if not path.is_file():
        raise InputError(path, "file not found")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as err:
        raise InputError(path, f"cannot read ({err})") from None
    return [(i, ln.split()) for i, ln in enumerate(text.splitlines(), 1) if ln.strip() and not ln.lstrip().startswith("#")]


def read_image_list(path: Path) -> list[tuple[float, str]]:
    """``[(timestamp s, relative path)]`` of an ``rgb.txt``/``depth.txt``, in file order."""
    out = []
    for n, parts in _lines(path):
        try:
            out.append((float(parts[0]), parts[1]))
        except (ValueError, IndexError):
            raise InputError(path, f"line {n}: expected 'timestamp filename'") from None
    return out


def read_groundtruth(path: Path) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """``groundtruth.txt`` as (N,) times s, (N, 3) positions m, (N, 4) unit quaternions
    [w, x, y, z], sorted by time."""
    rows = []
    for n, parts in _lines(path):
        try:
            vals = [float(v) for v in parts[:8]]
        except ValueError:
            vals = []
        if len(vals) != 8 or not np.all(np.isfinite(vals)) or np.linalg.norm(vals[4:8]) < 1e-9:
            raise InputError(path, f"line {n}: expected 'timestamp tx ty tz qx qy qz qw' (finite numbers)")
        rows.append(vals)
    if not rows:
        raise InputError(path, "no poses in the file")
    a = np.asarray(sorted(rows), dtype=np.float64)
    q = a[:, [7, 4, 5, 6]]
    return a[:, 0], a[:, 1:4], q / np.linalg.norm(q, axis=1, keepdims=True)


def associate(times_a: NDArray[np.float64], times_b: NDArray[np.float64], tolerance_s: float) -> dict[int, int]:
    """One-to-one pairs {index in a: index in b} with |t_a - t_b| <= tolerance, closest first."""
    tb = np.asarray(times_b, dtype=np.float64)
    order = np.argsort(tb)
    tb_sorted = tb[order]
    cands = []
    for i, t in enumerate(np.asarray(times_a, dtype=np.float64)):
        lo = np.searchsorted(tb_sorted, t - tolerance_s, side="left")
        hi = np.searchsorted(tb_sorted, t + tolerance_s, side="right")
        cands += [(abs(t - tb_sorted[k]), i, int(order[k])) for k in range(lo, hi)]
    pairs: dict[int, int] = {}
    used: set[int] = set()
    for _, i, j in sorted(cands):
        if i not in pairs and j not in used:
            pairs[i] = j
            used.add(j)
    return pairs


def slerp(q0: NDArray[np.float64], q1: NDArray[np.float64], a: float) -> NDArray[np.float64]:
    """Spherical interpolation of unit quaternions (4,) at fraction ``a`` in [0, 1]."""
    d = float(np.dot(q0, q1))
    if d < 0:
        q1, d = -q1, -d
    if d > 0.9995:
        q = q0 + a * (q1 - q0)
        return q / np.linalg.norm(q)
    th = np.arccos(d)
    return (np.sin((1 - a) * th) * q0 + np.sin(a * th) * q1) / np.sin(th)


def pose_at(times: NDArray[np.float64], pos: NDArray[np.float64], quat: NDArray[np.float64], t: float,
            tolerance_s: float) -> tuple[NDArray[np.float64] | None, str]:
    """(4, 4) ``T_world_cam`` at time ``t`` from sorted ground truth (see the module
    docstring), with how it was found; (None, reason) if no sample is close enough."""
    n = len(times)
    i = int(np.searchsorted(times, t, side="left"))
    if i < n and times[i] == t:
        return make_transform(quaternion_to_matrix(quat[i]), pos[i]), "exact"
    if 0 < i < n and times[i] - times[i - 1] <= 2 * tolerance_s:
        a = (t - times[i - 1]) / (times[i] - times[i - 1])
        p = (1 - a) * pos[i - 1] + a * pos[i]
        return make_transform(quaternion_to_matrix(slerp(quat[i - 1], quat[i], a)), p), "interpolated"
    near = [k for k in (i - 1, i) if 0 <= k < n]
    k = min(near, key=lambda k: abs(times[k] - t))
    if abs(times[k] - t) <= tolerance_s:
        return make_transform(quaternion_to_matrix(quat[k]), pos[k]), "nearest"
    return None, f"no ground-truth pose within {tolerance_s * 1000:g} ms of depth time {t:.6f}"


def _load(src: Path, rgb_rel: str, depth_rel: str, pose: NDArray[np.float64] | None, note: str | None) -> Frame:
    rgb_file, depth_file = src / rgb_rel, src / depth_rel
    rgb = load_color(rgb_file)
    depth = load_depth(depth_file)
    return Frame(rgb=rgb, depth=depth, T_world_cam=pose, pose_note=note,
                 rgb_file=rgb_file if rgb_file.suffix.lower() in (".jpg", ".jpeg") else None, depth_file=depth_file)


def _unmatched(reason: str) -> NoReturn:
    raise SkipFrame("unmatched", reason)


def open_tum(src: Path, given_k: tuple[NDArray[np.float64] | None, str | None], tolerance_s: float = DEFAULT_TOLERANCE_S,
             depth_scale_m: float | None = None) -> Capture:
    """The frames of a TUM RGB-D folder (see the module docstring)."""
    K, k_from = resolve_k(given_k, src / INTRINSICS_FILE,
                          "TUM RGB-D files carry no intrinsics: give --K fx,fy,cx,cy or --intrinsics FILE, "
                          f"or write 'fx fy cx cy' into {INTRINSICS_FILE} beside rgb.txt")
    rgb = read_image_list(src / "rgb.txt")
    depth = read_image_list(src / "depth.txt")
    pairs = associate(np.array([t for t, _ in rgb]), np.array([t for t, _ in depth]), tolerance_s)
    gt_path = src / "groundtruth.txt"
    gt = read_groundtruth(gt_path) if gt_path.is_file() else None
    tol_ms = f"{tolerance_s * 1000:g} ms"
    frames = []
    for i, (t, rel) in enumerate(rgb):
        name = f"rgb {t:.6f} ({rel})"
        if i not in pairs:
            unmatched = partial(_unmatched, f"no depth image within {tol_ms} of this colour image")
            frames.append(PendingFrame(i, name, unmatched, read_pose=unmatched))
            continue
        td, drel = depth[pairs[i]]
        pose, note = None, "no groundtruth.txt"
        if gt is not None:
            pose, how = pose_at(*gt, td, tolerance_s)
            note = how if pose is None else None
        frames.append(PendingFrame(i, name, lambda r=rel, d=drel, p=pose, n=note: _load(src, r, d, p, n),
                                   read_pose=lambda p=pose, n=note: known_pose(p, n)))
    matched = set(pairs.values())
    skipped = [{"frame": f"depth {t:.6f} ({rel})", "kind": "unmatched",
                "reason": f"no colour image within {tol_ms} of this depth image"}
               for j, (t, rel) in enumerate(depth) if j not in matched]
    info = {"intrinsics_from": k_from, "tolerance_ms": tolerance_s * 1000, "groundtruth": gt is not None}
    return Capture(format=FORMAT, source=src, K=K, depth_scale_m=depth_scale_m or DEPTH_SCALE_M, frames=frames,
                   total=len(frames), skipped=skipped, info=info)
