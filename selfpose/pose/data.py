"""Training and test data of the learned models, read from BOP scenes (docs/architecture.md §3).

A :class:`Frame` is one RGB-D image with its GT instances. Pose samples are crops: the
box (GT visible box, jittered in training, or a detector box) grown to a square, the RGB
resized to ``crop_size``, and the depth points inside it (camera frame, metres) with
their crop pixel and target/background label (from ``mask_visib``). Batches are
pad-and-mask: each sample's points in random order, padded to the batch's largest
count, with a (B, N) validity mask.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from numpy.typing import NDArray
from torch.utils.data import Dataset

from selfpose.config import PoseModelConfig, TrainConfig
from selfpose.errors import InputError
from selfpose.io import bop
from selfpose.io.models import ObjectModel
from selfpose.render import mask_bbox


@dataclass
class Instance:
    """One object in a frame: ``T_cam_obj`` (4, 4) m, visible mask (H, W) bool, visible box [x, y, w, h];
    ``visib_fract``: its visible share of the projected model (BOP ``scene_gt_info``; None: not known)."""

    obj_id: int
    T_cam_obj: NDArray[np.float64]
    mask_visib: NDArray[np.bool_]
    box: list[int]
    visib_fract: float | None = None


@dataclass
class Frame:
    """One RGB-D frame: rgb (H, W, 3) uint8, depth_m (H, W) float32 metres (0 = missing), K (3, 3)."""

    rgb: NDArray[np.uint8]
    depth_m: NDArray[np.float32]
    K: NDArray[np.float64]
    instances: list[Instance]
    scene_id: str = ""
    frame_id: int = 0
    T_world_cam: NDArray[np.float64] | None = None


def list_scenes(dataset_dir: str | Path) -> list[str]:
    """Scene ids under ``DATASET/scenes`` (sorted); InputError if there are none."""
    d = Path(dataset_dir) / "scenes"
    scenes = sorted(p.name for p in d.iterdir() if (p / "scene_camera.json").is_file()) if d.is_dir() else []
    if not scenes:
        raise InputError(d, "no BOP scenes (folders with scene_camera.json)")
    return scenes


def read_bop_frames(
    dataset_dir: str | Path, scenes: Iterable[str], max_frames: int | None = None, stride: int = 1
) -> Iterator[Frame]:
    """Frames with GT of the given scenes (lazy): needs ``scene_gt.json`` and ``mask_visib/``.

    ``max_frames`` caps the frames per scene (evenly spread when ``stride`` is 1)."""
    for sid in scenes:
        sdir = Path(dataset_dir) / "scenes" / sid
        if not (sdir / "scene_camera.json").is_file():
            raise InputError(sdir, "not a BOP scene (no scene_camera.json)")
        gt_path = sdir / "scene_gt.json"
        if not gt_path.is_file():
            raise InputError(gt_path, "missing: training and evaluation need ground truth")
        cams = bop.read_scene_camera(sdir)
        gt = bop.read_scene_gt(gt_path)
        info_path = sdir / "scene_gt_info.json"
        info = bop.read_scene_gt_info(info_path) if info_path.is_file() else {}
        fids = [f for f in cams if f in gt][::stride]
        if max_frames is not None and len(fids) > max_frames:
            fids = [fids[i] for i in np.linspace(0, len(fids) - 1, max_frames).round().astype(int)]
        for fid in fids:
            cam = cams[fid]
            rgb = bop.read_rgb(sdir, fid)
            depth = bop.read_depth(sdir, fid, cam.depth_scale_m)
            insts = []
            for g, inst in enumerate(gt[fid]):
                mp = bop.mask_path(sdir, fid, g, visib=True)
                if not mp.is_file():
                    raise InputError(mp, "missing visible mask")
                m = bop.read_mask(sdir, fid, g, visib=True)
                vf = info[fid][g].visib_fract if g < len(info.get(fid, ())) else None
                insts.append(Instance(inst.obj_id, inst.T_cam_obj, m, mask_bbox(m), vf))
            yield Frame(rgb, depth, cam.K, insts, sid, fid, cam.T_world_cam)


def dataset_digest(dataset_dir: str | Path, scenes: Iterable[str]) -> dict[str, str]:
    """Per scene a sha256 (16 hex) over its JSON files and its image names and sizes (fast)."""
    out = {}
    for sid in scenes:
        sdir = Path(dataset_dir) / "scenes" / sid
        h = hashlib.sha256()
        for p in sorted(sdir.rglob("*")):
            if p.is_file():
                h.update(str(p.relative_to(sdir)).encode())
                h.update(p.read_bytes() if p.suffix == ".json" else str(p.stat().st_size).encode())
        out[sid] = h.hexdigest()[:16]
    return out


@dataclass
class Crop:
    """A square crop: rgb (S, S, 3) uint8; points (n, 3) float32 camera frame (m) in random
    order; pix (n, 2) int64 crop pixel (row, col); image_pix (n, 2) int64 (v, u);
    labels (n,) bool target (None without a mask); square (x0, y0, side) image pixels."""

    rgb: NDArray[np.uint8]
    points: NDArray[np.float32]
    pix: NDArray[np.int64]
    image_pix: NDArray[np.int64]
    labels: NDArray[np.bool_] | None
    square: tuple[float, float, float]


def square_of_box(box: Iterable[float], margin: float) -> tuple[float, float, float]:
    """(x0, y0, side) of the square centred on box [x, y, w, h], side = max(w, h) * (1 + 2 margin)."""
    x, y, w, h = (float(v) for v in box)
    side = max(w, h, 4.0) * (1 + 2 * margin)
    return x + w / 2 - side / 2, y + h / 2 - side / 2, side


def make_crop(
    rgb: NDArray[np.uint8],
    depth_m: NDArray[np.float32],
    K: NDArray[np.float64],
    box: Iterable[float],
    crop_size: int,
    margin: float,
    n_points: int,
    rng: np.random.Generator,
    label_mask: NDArray[np.bool_] | None = None,
    point_mask: NDArray[np.bool_] | None = None,
) -> Crop:
    """Crop the image and the depth points of the square around ``box`` (see :class:`Crop`).

    Keeps at most ``n_points`` points (random subset). ``point_mask`` (H, W) restricts
    the points (the baseline's segmentation mask)."""
    H, W = depth_m.shape
    x0, y0, side = square_of_box(box, margin)
    a = crop_size / side
    M = np.array([[a, 0, -a * x0], [0, a, -a * y0]], dtype=np.float64)
    crop_rgb = cv2.warpAffine(rgb, M, (crop_size, crop_size), flags=cv2.INTER_LINEAR, borderValue=(0, 0, 0))
    u0, u1 = max(0, math.ceil(x0)), min(W, math.floor(x0 + side) + 1)
    v0, v1 = max(0, math.ceil(y0)), min(H, math.floor(y0 + side) + 1)
    sub = depth_m[v0:v1, u0:u1]
    valid = np.isfinite(sub) & (sub > 0)
    if point_mask is not None:
        valid &= point_mask[v0:v1, u0:u1]
    vv, uu = np.nonzero(valid)
    if len(vv) > n_points:
        keep = rng.choice(len(vv), n_points, replace=False)
    else:
        keep = rng.permutation(len(vv))
    vv, uu = vv[keep] + v0, uu[keep] + u0
    z = depth_m[vv, uu].astype(np.float64)
    pts = np.stack([(uu - K[0, 2]) * z / K[0, 0], (vv - K[1, 2]) * z / K[1, 1], z], axis=1).astype(np.float32)
    pix = np.stack([(vv - y0) * a, (uu - x0) * a], axis=1)
    pix = np.clip(np.floor(pix), 0, crop_size - 1).astype(np.int64)
    labels = label_mask[vv, uu].astype(bool) if label_mask is not None else None
    return Crop(crop_rgb, pts, pix, np.stack([vv, uu], 1).astype(np.int64), labels, (x0, y0, side))


def hue_rotation(angle_rad: float) -> NDArray[np.float64]:
    """(3, 3) rotation of RGB colours about the grey axis (1, 1, 1) / sqrt(3) by ``angle_rad``:
    a hue shift that keeps each colour's grey level."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    k, q = (1 - c) / 3, s / np.sqrt(3)
    return np.array([[c + k, k - q, k + q], [k + q, c + k, k - q], [k - q, k + q, c + k]])


def color_augment(rgb: NDArray, rng: np.random.Generator, tcfg: TrainConfig) -> NDArray[np.float32]:
    """Random hue rotation, saturation and colour temperature (``tcfg.hue_jitter_deg``,
    ``saturation_jitter``, ``temperature_jitter``) of an (..., 3) RGB image in [0, 1]; the
    simulation renders one object appearance, the captured stages do not."""
    out = np.asarray(rgb, dtype=np.float32)
    if tcfg.hue_jitter_deg > 0:
        out = out @ hue_rotation(np.deg2rad(rng.uniform(-tcfg.hue_jitter_deg, tcfg.hue_jitter_deg))).T.astype(np.float32)
    if tcfg.saturation_jitter > 0:
        grey = out.mean(axis=-1, keepdims=True)
        out = grey + (out - grey) * np.float32(1 + rng.uniform(-tcfg.saturation_jitter, tcfg.saturation_jitter))
    if tcfg.temperature_jitter > 0:
        t = rng.uniform(-tcfg.temperature_jitter, tcfg.temperature_jitter)
        out = out * np.array([1 + t, 1.0, 1 - t], dtype=np.float32)
    return np.clip(out, 0, 1).astype(np.float32)


def jitter_box(box: list[int], amount: float, rng: np.random.Generator) -> list[float]:
    """Box [x, y, w, h] shifted and scaled by up to ``amount`` of its size (detector-like error)."""
    x, y, w, h = (float(v) for v in box)
    dx, dy = rng.uniform(-amount, amount, 2) * (w, h)
    sw, sh = np.exp(rng.uniform(-amount, amount, 2))
    cx, cy = x + w / 2 + dx, y + h / 2 + dy
    return [cx - w * sw / 2, cy - h * sh / 2, w * sw, h * sh]


@dataclass
class CropItem:
    """A training/test crop with its GT: obj_id, T_cam_obj (4, 4) m, and provenance."""

    crop: Crop
    obj_id: int
    T_cam_obj: NDArray[np.float64]
    scene_id: str
    frame_id: int


def build_crop_items(
    frames: Iterable[Frame],
    mcfg: PoseModelConfig,
    tcfg: TrainConfig,
    seed: int,
    train: bool,
    obj_ids: Iterable[int] | None = None,
) -> list[CropItem]:
    """Crops of every GT instance (of ``obj_ids``; all if None) with >= min_points target points.

    In training each instance gives ``crops_per_instance`` crops with jittered boxes; a
    pool of 2 x max_points points is kept so each epoch resamples them."""
    rng = np.random.default_rng(seed)
    keep_ids = set(obj_ids) if obj_ids is not None else None
    items = []
    for f in frames:
        for inst in f.instances:
            if (keep_ids is not None and inst.obj_id not in keep_ids) or inst.box[2] <= 0:
                continue
            for _ in range(tcfg.crops_per_instance if train else 1):
                box = jitter_box(inst.box, tcfg.box_jitter, rng) if train else inst.box
                c = make_crop(f.rgb, f.depth_m, f.K, box, mcfg.crop_size, mcfg.box_margin,
                              2 * mcfg.max_points, rng, label_mask=inst.mask_visib)
                if c.labels is not None and int(c.labels.sum()) >= mcfg.min_points:
                    items.append(CropItem(c, inst.obj_id, inst.T_cam_obj, f.scene_id, f.frame_id))
    return items


class PoseCropDataset(Dataset):
    """Crops as tensors for :class:`~selfpose.pose.posecnn.PoseCNN6D` (variable point count,
    up to max_points) or, with ``baseline=True``, the DenseFusion-style net (exactly
    baseline_points points drawn from the target mask, with replacement).

    Item: dict rgb (3, S, S) float [0, 1], points (n, 3), pix (n, 2) long, labels (n,) float,
    obj_index () long, T_gt (4, 4), model_points (M, 3) object frame, symmetric () bool."""

    def __init__(
        self,
        items: list[CropItem],
        models: dict[int, ObjectModel],
        obj_ids: list[int],
        mcfg: PoseModelConfig,
        tcfg: TrainConfig,
        train: bool,
        baseline: bool = False,
        seed: int = 0,
    ) -> None:
        self.items, self.obj_ids, self.mcfg, self.tcfg = items, list(obj_ids), mcfg, tcfg
        self.train, self.baseline, self.seed, self.epoch = train, baseline, seed, 0
        self.model_points = {
            o: torch.as_tensor(models[o].sample_points(mcfg.loss_model_points, seed=o), dtype=torch.float32)
            for o in self.obj_ids
        }
        self.symmetric = {o: bool(models[o].symmetric) for o in self.obj_ids}

    def __len__(self) -> int:
        return len(self.items)

    def set_epoch(self, epoch: int) -> None:
        """Reseed the per-item resampling and augmentation for ``epoch`` (deterministic)."""
        self.epoch = epoch

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        it = self.items[i]
        rng = np.random.default_rng((self.seed, self.epoch if self.train else 0, i))
        c = it.crop
        labels = c.labels if c.labels is not None else np.ones(len(c.points), bool)
        if self.baseline:
            pool = np.nonzero(labels)[0]
            sel = rng.choice(pool, self.mcfg.baseline_points, replace=len(pool) < self.mcfg.baseline_points)
        else:
            sel = rng.permutation(len(c.points))[: self.mcfg.max_points]
        pts = c.points[sel].astype(np.float32)
        rgb = c.rgb.astype(np.float32) / 255.0
        if self.train:
            cj = self.tcfg.color_jitter
            gain = 1 + rng.uniform(-cj, cj) + rng.uniform(-cj / 3, cj / 3, 3)
            rgb = np.clip((rgb - 0.5) * (1 + rng.uniform(-cj, cj)) + 0.5, 0, 1) * gain
            rgb = color_augment(np.clip(rgb, 0, 1), rng, self.tcfg)
            pts = pts + rng.normal(0, self.tcfg.depth_noise_m, pts.shape).astype(np.float32)
        return {
            "rgb": torch.from_numpy(np.ascontiguousarray(rgb.transpose(2, 0, 1))).float(),
            "points": torch.from_numpy(pts),
            "pix": torch.from_numpy(c.pix[sel]),
            "labels": torch.from_numpy(labels[sel].astype(np.float32)),
            "obj_index": torch.tensor(self.obj_ids.index(it.obj_id)),
            "T_gt": torch.as_tensor(it.T_cam_obj, dtype=torch.float32),
            "model_points": self.model_points[it.obj_id],
            "symmetric": torch.tensor(self.symmetric[it.obj_id]),
        }


def collate_pose(batch: list[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """Pad-and-mask collation: per-point fields padded to the largest n, ``mask`` (B, N) bool."""
    n_max = max(len(b["points"]) for b in batch)
    out: dict[str, torch.Tensor] = {}
    B = len(batch)
    mask = torch.zeros(B, n_max, dtype=torch.bool)
    for key in ("points", "pix", "labels"):
        first = batch[0][key]
        pad = torch.zeros((B, n_max, *first.shape[1:]), dtype=first.dtype)
        for i, b in enumerate(batch):
            pad[i, : len(b[key])] = b[key]
        out[key] = pad
    for i, b in enumerate(batch):
        mask[i, : len(b["points"])] = True
    out["mask"] = mask
    for key in ("rgb", "obj_index", "T_gt", "model_points", "symmetric"):
        out[key] = torch.stack([b[key] for b in batch])
    return out


@dataclass
class DetectionItem:
    """A detector sample: image (h, w, 3) uint8 at the detector's scale, boxes (k, 4) float
    [x, y, w, h] in those pixels, classes (k,) long (index into obj_ids)."""

    image: NDArray[np.uint8]
    boxes: NDArray[np.float32]
    classes: NDArray[np.int64]


def object_size_px(frames: Iterable[Frame], obj_ids: list[int], min_visible_px: int = 30) -> float | None:
    """The median longer side (pixels) of the GT boxes of ``obj_ids`` in ``frames`` (instances
    with at least ``min_visible_px`` visible pixels, as the detector trains on); None if none."""
    sides = [max(float(i.box[2]), float(i.box[3])) for f in frames for i in f.instances
             if i.obj_id in obj_ids and int(i.mask_visib.sum()) >= min_visible_px]
    return float(np.median(sides)) if sides else None


def build_detection_items(
    frames: Iterable[Frame], obj_ids: list[int], scale: float, min_visible_px: int = 30
) -> list[DetectionItem]:
    """Frames resized by ``scale`` with their visible GT boxes (instances under ``min_visible_px``
    visible pixels are left out)."""
    items = []
    for f in frames:
        H, W = f.depth_m.shape
        img = cv2.resize(f.rgb, (round(W * scale), round(H * scale)), interpolation=cv2.INTER_AREA)
        boxes, cls = [], []
        for inst in f.instances:
            if inst.obj_id in obj_ids and int(inst.mask_visib.sum()) >= min_visible_px:
                boxes.append(np.asarray(inst.box, np.float32) * scale)
                cls.append(obj_ids.index(inst.obj_id))
        items.append(DetectionItem(img, np.asarray(boxes, np.float32).reshape(-1, 4), np.asarray(cls, np.int64)))
    return items
