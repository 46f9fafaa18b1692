"""BOP scene reader/writer (docs/architecture.md §3).

A scene folder holds ``rgb/NNNNNN.png``, ``depth/NNNNNN.png``, ``scene_camera.json``
and optionally ``scene_gt.json``, ``scene_gt_info.json``, ``mask/`` and
``mask_visib/`` (``IMID_GTID.png``). On disk lengths are millimetres; in memory
metres, poses as (4, 4) float64 ``T_cam_obj`` and camera poses as ``T_world_cam``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from selfpose.camera import Intrinsics, depth_from_png, depth_to_png
from selfpose.errors import InputError
from selfpose.geometry import invert_transform, make_transform
from selfpose.io.files import atomic_write_json, read_json, read_png, write_png

MM_PER_M = 1000.0


@dataclass
class FrameCamera:
    """Camera of one frame: K (3, 3), metres per depth unit, optional ``T_world_cam`` (4, 4)."""

    K: NDArray[np.float64]
    depth_scale_m: float
    T_world_cam: NDArray[np.float64] | None = None


@dataclass
class GtInstance:
    """One object instance in a frame: ``obj_id`` and ``T_cam_obj`` (4, 4) float64, metres."""

    obj_id: int
    T_cam_obj: NDArray[np.float64]


@dataclass
class GtInfo:
    """BOP ``scene_gt_info`` entry of one instance (pixels; boxes are [x, y, w, h])."""

    bbox_obj: list[int]
    bbox_visib: list[int]
    px_count_all: int
    px_count_valid: int
    px_count_visib: int
    visib_fract: float

    def to_json(self) -> dict:
        return {
            "bbox_obj": [int(v) for v in self.bbox_obj],
            "bbox_visib": [int(v) for v in self.bbox_visib],
            "px_count_all": int(self.px_count_all),
            "px_count_valid": int(self.px_count_valid),
            "px_count_visib": int(self.px_count_visib),
            "visib_fract": float(self.visib_fract),
        }


def _frame_key(path: Path, key: str) -> int:
    try:
        return int(key)
    except ValueError:
        raise InputError(path, f"frame key {key!r} is not an integer image id") from None


def _floats(path: Path, fid: int, entry: dict, key: str, n: int) -> NDArray[np.float64]:
    if key not in entry:
        raise InputError(path, f"frame {fid}: missing '{key}'")
    try:
        arr = np.asarray(entry[key], dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise InputError(path, f"frame {fid}: '{key}' is not a list of numbers") from None
    if arr.size != n or not np.all(np.isfinite(arr)):
        raise InputError(path, f"frame {fid}: '{key}' must be {n} finite numbers, got {arr.size}")
    return arr


def read_scene_camera(scene_dir: str | Path) -> dict[int, FrameCamera]:
    """Read ``scene_camera.json``: {frame_id: FrameCamera}, depth scale converted mm -> m and
    ``cam_R_w2c``/``cam_t_w2c`` (mm) into ``T_world_cam`` when present."""
    path = Path(scene_dir) / "scene_camera.json"
    raw = read_json(path)
    if not isinstance(raw, dict) or not raw:
        raise InputError(path, "scene_camera.json must be a non-empty mapping of frame ids")
    cams: dict[int, FrameCamera] = {}
    for key, entry in raw.items():
        fid = _frame_key(path, key)
        if not isinstance(entry, dict):
            raise InputError(path, f"frame {fid}: entry must be an object")
        K = _floats(path, fid, entry, "cam_K", 9).reshape(3, 3)
        scale_mm = float(entry.get("depth_scale", 1.0))
        if not np.isfinite(scale_mm) or scale_mm <= 0:
            raise InputError(path, f"frame {fid}: depth_scale must be > 0, got {scale_mm}")
        T_world_cam = None
        if "cam_R_w2c" in entry or "cam_t_w2c" in entry:
            R = _floats(path, fid, entry, "cam_R_w2c", 9).reshape(3, 3)
            t = _floats(path, fid, entry, "cam_t_w2c", 3) / MM_PER_M
            T_world_cam = invert_transform(make_transform(R, t))
        cams[fid] = FrameCamera(K=K, depth_scale_m=scale_mm / MM_PER_M, T_world_cam=T_world_cam)
    return dict(sorted(cams.items()))


def write_scene_camera(scene_dir: str | Path, cams: dict[int, FrameCamera]) -> Path:
    """Write ``scene_camera.json`` (depth_scale in mm per unit; camera poses as w2c in mm)."""
    out = {}
    for fid, c in sorted(cams.items()):
        e: dict = {"cam_K": [float(v) for v in np.asarray(c.K).reshape(9)], "depth_scale": c.depth_scale_m * MM_PER_M}
        if c.T_world_cam is not None:
            T_cam_world = invert_transform(c.T_world_cam)
            e["cam_R_w2c"] = [float(v) for v in T_cam_world[:3, :3].reshape(9)]
            e["cam_t_w2c"] = [float(v) for v in T_cam_world[:3, 3] * MM_PER_M]
        out[str(fid)] = e
    return atomic_write_json(Path(scene_dir) / "scene_camera.json", out)


def read_scene_gt(path: str | Path) -> dict[int, list[GtInstance]]:
    """Read a ``scene_gt.json``-format file: {frame_id: [GtInstance]} (metres)."""
    path = Path(path)
    raw = read_json(path)
    if not isinstance(raw, dict):
        raise InputError(path, "scene_gt.json must map frame ids to lists of instances")
    gt: dict[int, list[GtInstance]] = {}
    for key, insts in raw.items():
        fid = _frame_key(path, key)
        if not isinstance(insts, list):
            raise InputError(path, f"frame {fid}: expected a list of instances")
        out = []
        for inst in insts:
            if not isinstance(inst, dict) or "obj_id" not in inst:
                raise InputError(path, f"frame {fid}: instance lacks 'obj_id'")
            if not isinstance(inst["obj_id"], int) or isinstance(inst["obj_id"], bool):
                raise InputError(path, f"frame {fid}: obj_id must be an integer, got {inst['obj_id']!r}")
            R = _floats(path, fid, inst, "cam_R_m2c", 9).reshape(3, 3)
            t = _floats(path, fid, inst, "cam_t_m2c", 3) / MM_PER_M
            out.append(GtInstance(obj_id=int(inst["obj_id"]), T_cam_obj=make_transform(R, t)))
        gt[fid] = out
    return dict(sorted(gt.items()))


def write_scene_gt(path: str | Path, gt: dict[int, list[GtInstance]]) -> Path:
    """Write a ``scene_gt.json`` (translations in mm)."""
    out = {
        str(fid): [
            {
                "cam_R_m2c": [float(v) for v in i.T_cam_obj[:3, :3].reshape(9)],
                "cam_t_m2c": [float(v) for v in i.T_cam_obj[:3, 3] * MM_PER_M],
                "obj_id": int(i.obj_id),
            }
            for i in insts
        ]
        for fid, insts in sorted(gt.items())
    }
    return atomic_write_json(path, out)


def read_scene_gt_info(path: str | Path) -> dict[int, list[GtInfo]]:
    """Read ``scene_gt_info.json``: {frame_id: [GtInfo]}."""
    path = Path(path)
    raw = read_json(path)
    try:
        return {
            _frame_key(path, k): [GtInfo(**{f: e[f] for f in GtInfo.__dataclass_fields__}) for e in v]
            for k, v in sorted(raw.items(), key=lambda kv: _frame_key(path, kv[0]))
        }
    except (KeyError, TypeError, AttributeError) as err:
        raise InputError(path, f"malformed gt_info entry ({err})") from None


def write_scene_gt_info(path: str | Path, info: dict[int, list[GtInfo]]) -> Path:
    """Write ``scene_gt_info.json``."""
    return atomic_write_json(path, {str(k): [i.to_json() for i in v] for k, v in sorted(info.items())})


def rgb_path(scene_dir: str | Path, frame_id: int) -> Path:
    """``scene_dir/rgb/NNNNNN.png`` (``.jpg`` if only that exists)."""
    p = Path(scene_dir) / "rgb" / f"{frame_id:06d}.png"
    jpg = p.with_suffix(".jpg")
    return jpg if not p.exists() and jpg.exists() else p


def depth_path(scene_dir: str | Path, frame_id: int) -> Path:
    """``scene_dir/depth/NNNNNN.png``."""
    return Path(scene_dir) / "depth" / f"{frame_id:06d}.png"


def mask_path(scene_dir: str | Path, frame_id: int, gt_id: int, visib: bool) -> Path:
    """``scene_dir/mask[_visib]/IMID_GTID.png``."""
    return Path(scene_dir) / ("mask_visib" if visib else "mask") / f"{frame_id:06d}_{gt_id:06d}.png"


def read_rgb(scene_dir: str | Path, frame_id: int) -> NDArray[np.uint8]:
    """(H, W, 3) uint8 RGB of a frame."""
    return read_png(rgb_path(scene_dir, frame_id), color=True)


def read_depth(scene_dir: str | Path, frame_id: int, depth_scale_m: float) -> NDArray[np.float32]:
    """(H, W) float32 depth in metres of a frame (0 = missing)."""
    raw = read_png(depth_path(scene_dir, frame_id), color=False)
    if raw.dtype != np.uint16:
        raise InputError(depth_path(scene_dir, frame_id), f"depth PNG must be uint16, got {raw.dtype}")
    return depth_from_png(raw, depth_scale_m)


def write_rgb(scene_dir: str | Path, frame_id: int, rgb: NDArray[np.uint8]) -> Path:
    """Write ``rgb/NNNNNN.png`` atomically from (H, W, 3) uint8 RGB."""
    return write_png(rgb_path(scene_dir, frame_id), rgb)


def write_depth(scene_dir: str | Path, frame_id: int, depth_m: NDArray, depth_scale_m: float) -> Path:
    """Write ``depth/NNNNNN.png`` (uint16, ``depth_scale_m`` metres per unit) atomically."""
    return write_png(depth_path(scene_dir, frame_id), depth_to_png(depth_m, depth_scale_m))


def write_mask(scene_dir: str | Path, frame_id: int, gt_id: int, mask: NDArray, visib: bool) -> Path:
    """Write a (H, W) bool mask as a 0/255 uint8 PNG."""
    return write_png(mask_path(scene_dir, frame_id, gt_id, visib), np.asarray(mask, dtype=np.uint8) * 255)


def read_mask(scene_dir: str | Path, frame_id: int, gt_id: int, visib: bool) -> NDArray[np.bool_]:
    """(H, W) bool mask."""
    return read_png(mask_path(scene_dir, frame_id, gt_id, visib), color=False) > 127


def frame_intrinsics(cam: FrameCamera, width: int, height: int, source: str) -> Intrinsics:
    """Validated :class:`Intrinsics` of a frame of the given image size."""
    intr = Intrinsics(cam.K, width, height)
    intr.validate(source)
    return intr


def scene_frame_ids(scene_dir: str | Path) -> list[int]:
    """Frame ids listed in ``scene_camera.json``, sorted."""
    return list(read_scene_camera(scene_dir).keys())
