"""Inference API: one RGB-D frame in, per detected object a pose, confidence, mask and box.

Consumed by the annotation module (stage 2: :meth:`PoseEstimator.detect`; stage 3:
:meth:`PoseEstimator.predict`, several frames at once :meth:`PoseEstimator.predict_frames`) and by online tracking (:meth:`PoseEstimator.refine`,
which refines a given initial pose). Poses are ``T_cam_obj`` (4, 4) float64 in metres,
camera frame OpenCV; boxes BOP [x, y, w, h] pixels; masks (H, W) bool.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from numpy.typing import ArrayLike, NDArray
from scipy.ndimage import distance_transform_edt

from selfpose.camera import project_points
from selfpose.errors import InputError
from selfpose.geometry import transform_points
from selfpose.pose.checkpoint import (
    DETECTOR_FORMAT,
    POSE_FORMAT,
    PoseSystem,
    detector_from_checkpoint,
    load_checkpoint,
    pose_system_from_checkpoint,
)
from selfpose.pose.data import Crop, make_crop
from selfpose.pose.detector import Detection, Detector, decode_detections, prepare_images

MAX_BATCH_CROPS = 16
"""Crops the pose net and refiner take at once in :meth:`PoseEstimator.predict_frames`."""


@dataclass
class PoseEstimate:
    """One object in a frame: ``T_cam_obj`` (4, 4) float64 m; confidence in (0, 1) (the pose
    head's); mask (H, W) bool (points segmented as target, filled to their pixel
    neighbourhood); bbox [x, y, w, h] pixels (the detector's or the given one); score: the
    detector's score (1.0 for given boxes)."""

    obj_id: int
    T_cam_obj: NDArray[np.float64]
    confidence: float
    mask: NDArray[np.bool_]
    bbox: list[float]
    score: float = 1.0


@dataclass
class _CropJob:
    """One box of :meth:`PoseEstimator.predict_frames`: its frame's index, obj_id, box
    [x, y, w, h] px, detector score, given (H, W) mask or None, and its crop."""

    frame: int
    obj_id: int
    box: list[float]
    score: float
    mask: NDArray[np.bool_] | None
    crop: Crop


def _check_frame(rgb: NDArray, depth_m: NDArray, K: NDArray) -> None:
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise InputError("rgb", f"expected (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
    if depth_m.shape != rgb.shape[:2]:
        raise InputError("depth", f"shape {depth_m.shape} differs from the rgb image {rgb.shape[:2]}")
    if K.shape != (3, 3):
        raise InputError("K", f"expected (3, 3), got {K.shape}")


class PoseEstimator:
    """Detector + pose net + refiner, on CPU (or ``device``), in eval mode.

    Build with :meth:`load` (checkpoint files) or from objects. ``detector`` may be None
    when boxes are always given."""

    def __init__(self, system: PoseSystem, detector: Detector | None, meta: dict | None = None,
                 device: str = "cpu") -> None:
        self.system = system.eval().to(device)
        self.detector = detector.eval().to(device) if detector is not None else None
        self.meta = meta or {}
        self.device = device
        self.mcfg = system.mcfg
        self.model_points = {int(k): np.asarray(v) for k, v in self.meta.get("model_points", {}).items()}
        self.diameters = {int(k): float(v) for k, v in self.meta.get("diameters", {}).items()}
        # the checkpoint's validation decided whether the refiner improves its poses (train.refiner_helps)
        self.use_refiner = bool(self.meta.get("use_refiner", True))

    @classmethod
    def load(cls, pose_checkpoint: str | Path, detector_checkpoint: str | Path | None = None,
             device: str = "cpu") -> PoseEstimator:
        """Load ``pose.pt`` and a detector checkpoint (default: ``detector.pt`` beside it, if present)."""
        pose_checkpoint = Path(pose_checkpoint)
        if pose_checkpoint.is_dir():
            pose_checkpoint = pose_checkpoint / "pose.pt"
        ck = load_checkpoint(pose_checkpoint, POSE_FORMAT)
        if detector_checkpoint is None and (pose_checkpoint.parent / "detector.pt").is_file():
            detector_checkpoint = pose_checkpoint.parent / "detector.pt"
        det = detector_from_checkpoint(load_checkpoint(detector_checkpoint, DETECTOR_FORMAT)) \
            if detector_checkpoint is not None else None
        return cls(pose_system_from_checkpoint(ck), det, {k: v for k, v in ck.items() if k not in ("net", "refiner")},
                   device)

    @property
    def obj_ids(self) -> list[int]:
        return list(self.system.obj_ids)

    @torch.no_grad()
    def detect(self, rgb: ArrayLike) -> list[Detection]:
        """Detector boxes of one (H, W, 3) uint8 frame (pixels of that frame), best first."""
        if self.detector is None:
            raise InputError("detector", "this estimator was loaded without a detector checkpoint")
        import cv2

        rgb = np.asarray(rgb)
        s = self.detector.cfg.input_scale
        h, w = rgb.shape[:2]
        small = cv2.resize(rgb, (round(w * s), round(h * s)), interpolation=cv2.INTER_AREA) if s != 1 else rgb
        out = self.detector(prepare_images([small]).to(self.device))
        dets = decode_detections({k: v.cpu() for k, v in out.items()}, self.detector.cfg, self.detector.obj_ids, s)[0]
        return [d for d in dets if d.obj_id in self.system.obj_ids]

    def _crop(self, rgb: NDArray, depth: NDArray, K: NDArray, obj_id: int, box: list[float],
              mask: NDArray[np.bool_] | None = None, points: int | None = None) -> Crop:
        """The crop of ``box``, its depth points in a seeded random order (the same crop for the
        same frame): up to ``points`` (default ``max_points``), inside ``mask`` if given (an
        oracle mask: the baseline only). A baseline with a learned segmentation picks its
        ``baseline_points`` among them itself (:meth:`PoseSystem.segment`); an old
        (``depth_gate``) baseline takes ``baseline_points`` inside ``mask`` or its depth gate."""
        rng = np.random.default_rng(0)
        m = self.mcfg
        if self.system.kind == "densefusion" and self.system.segmenter is None:
            gate = np.asarray(mask, dtype=bool) if mask is not None else self._depth_gate(depth, box, obj_id)
            c = make_crop(rgb, depth, K, box, m.crop_size, m.box_margin, 4 * m.baseline_points, rng, point_mask=gate)
            if len(c.points):
                sel = rng.choice(len(c.points), m.baseline_points, replace=len(c.points) < m.baseline_points)
                c = Crop(c.rgb, c.points[sel], c.pix[sel], c.image_pix[sel], None, c.square)
            return c
        pm = np.asarray(mask, dtype=bool) if mask is not None and self.system.kind == "densefusion" else None
        return make_crop(rgb, depth, K, box, m.crop_size, m.box_margin, points or m.max_points, rng, point_mask=pm)

    def _point_region(self, depth: NDArray, box: list[float], obj_id: int,
                      mask: NDArray[np.bool_] | None) -> NDArray[np.bool_] | None:
        """(H, W) bool pixels the baseline's crop points were restricted to (the given mask, or an
        old baseline's depth gate), which bound its mask image; None when they were not."""
        if self.system.kind != "densefusion":
            return None
        if mask is not None:
            return np.asarray(mask, dtype=bool)
        return self._depth_gate(depth, box, obj_id) if self.system.segmenter is None else None

    def _depth_gate(self, depth: NDArray, box: list[float], obj_id: int) -> NDArray[np.bool_]:
        """An old (``depth_gate``) baseline's mask: box pixels whose depth lies within half a
        diameter of the median depth of the box's central half."""
        x, y, w, h = box
        H, W = depth.shape
        cx0, cx1 = int(max(0, x + w / 4)), int(min(W, x + 3 * w / 4 + 1))
        cy0, cy1 = int(max(0, y + h / 4)), int(min(H, y + 3 * h / 4 + 1))
        centre = depth[cy0:cy1, cx0:cx1]
        centre = centre[centre > 0]
        gate = np.zeros_like(depth, dtype=bool)
        if centre.size == 0:
            return gate
        z = float(np.median(centre))
        r = 0.5 * self.diameters.get(obj_id, 0.5)
        x0, x1, y0, y1 = int(max(0, x)), int(min(W, x + w + 1)), int(max(0, y)), int(min(H, y + h + 1))
        sub = depth[y0:y1, x0:x1]
        gate[y0:y1, x0:x1] = (sub > 0) & (np.abs(sub - z) < r)
        return gate

    def _batch(self, crops: list[Crop], obj_ids: list[int], presegmented: bool = False) -> dict[str, torch.Tensor]:
        """Collated crops (see :class:`PoseSystem`); ``presegmented``: their points are the
        object's already (given masks), so a baseline's segmenter is skipped."""
        n = max(max(len(c.points) for c in crops), 1)
        B = len(crops)
        S = self.mcfg.crop_size
        b = {"rgb": torch.zeros(B, 3, S, S), "points": torch.zeros(B, n, 3), "pix": torch.zeros(B, n, 2, dtype=torch.long),
             "mask": torch.zeros(B, n, dtype=torch.bool),
             "obj_index": torch.tensor([self.system.obj_ids.index(o) for o in obj_ids])}
        for i, c in enumerate(crops):
            k = len(c.points)
            b["rgb"][i] = torch.from_numpy(c.rgb.transpose(2, 0, 1).astype(np.float32) / 255.0)
            b["points"][i, :k] = torch.from_numpy(c.points)
            b["pix"][i, :k] = torch.from_numpy(c.pix)
            b["mask"][i, :k] = True
        out = {k: v.to(self.device) for k, v in b.items()}
        if presegmented:
            out["presegmented"] = torch.tensor(True)
        return out

    def _crop_mask(self, crop: Crop, target: NDArray[np.bool_], depth: NDArray, box: list[float], obj_id: int,
                   mask: NDArray[np.bool_] | None) -> NDArray[np.bool_]:
        """(H, W) bool mask image of a crop of ``box`` whose (n,) points ``target`` were segmented
        as the object: :meth:`_mask_image` within the crop's :meth:`_point_region`."""
        return self._mask_image(crop, target, depth, self._point_region(depth, box, obj_id, mask))

    @staticmethod
    def _mask_image(crop: Crop, target: NDArray[np.bool_], depth: NDArray,
                    region: NDArray[np.bool_] | None = None) -> NDArray[np.bool_]:
        """Full-resolution mask: each valid depth pixel of the crop square takes the label of
        the nearest sampled point (pixel distance), within ``region`` (H, W) bool if given (the
        pixels the points were drawn from: points all labelled target would otherwise fill the
        whole square, background included)."""
        H, W = depth.shape
        out = np.zeros((H, W), dtype=bool)
        if len(crop.points) == 0:
            return out
        x0, y0, side = crop.square
        u0, u1 = max(0, int(np.ceil(x0))), min(W, int(np.floor(x0 + side)) + 1)
        v0, v1 = max(0, int(np.ceil(y0))), min(H, int(np.floor(y0 + side)) + 1)
        lab = np.zeros((v1 - v0, u1 - u0), dtype=np.int8)
        vv, uu = crop.image_pix[:, 0] - v0, crop.image_pix[:, 1] - u0
        lab[vv, uu] = np.where(target, 1, -1)
        _, (iv, iu) = distance_transform_edt(lab == 0, return_indices=True)
        full = lab[iv, iu] == 1
        out[v0:v1, u0:u1] = full & (depth[v0:v1, u0:u1] > 0)
        return out & region if region is not None else out

    @torch.no_grad()
    def predict(
        self, rgb: ArrayLike, depth_m: ArrayLike, K: ArrayLike,
        boxes: list[tuple[int, list[float]]] | None = None, refine: bool = True,
        masks: list[NDArray[np.bool_]] | None = None,
    ) -> list[PoseEstimate]:
        """Poses of the objects in one frame.

        rgb (H, W, 3) uint8; depth_m (H, W) float32 metres (0 = missing); K (3, 3).
        ``refine``: apply the refiner and re-crop (when the checkpoint's validation found that
        the refiner helps, ``use_refiner``). ``boxes``: [(obj_id, [x, y, w, h])] to use instead
        of the detector. ``masks``: one (H, W) bool object mask per box, an oracle
        segmentation for the DenseFusion-style baseline (its points are drawn inside it instead
        of among those its segmenter picks), ignored by 6DPoseCNN. Crops with no depth point
        are dropped. One :class:`PoseEstimate` per kept box."""
        return self.predict_frames([(rgb, depth_m, K, boxes, masks)], refine)[0]

    @torch.no_grad()
    def predict_frames(
        self,
        frames: Sequence[tuple[ArrayLike, ArrayLike, ArrayLike, list[tuple[int, list[float]]] | None,
                               list[NDArray[np.bool_]] | None]],
        refine: bool = True,
    ) -> list[list[PoseEstimate]]:
        """:meth:`predict` for several frames, each ``(rgb, depth_m, K, boxes, masks)`` as there
        (``boxes`` None: the detector's; ``masks`` None: none). The crops of all frames go
        through the pose net, the refiner and the re-crops together, at most
        :data:`MAX_BATCH_CROPS` at once: on CPU a batch costs far less per crop than one crop
        alone. Each crop is seeded by itself and GroupNorm normalises each sample, so a frame's
        6DPoseCNN poses are those it gets alone, up to float rounding (a baseline's learned
        segmenter draws its points from one generator per batch). One list per frame."""
        arrays, jobs = [], []
        for fi, (rgb, depth_m, K, boxes, masks) in enumerate(frames):
            rgb, depth, K = np.asarray(rgb), np.asarray(depth_m, dtype=np.float32), np.asarray(K, dtype=np.float64)
            _check_frame(rgb, depth, K)
            if masks is not None and (boxes is None or len(masks) != len(boxes)):
                raise InputError("masks", "give one mask per given box")
            arrays.append((rgb, depth, K))
            if boxes is None:
                cand = [(d.obj_id, d.bbox, d.score, None) for d in self.detect(rgb)]
            else:
                ms = masks if masks is not None else [None] * len(boxes)
                cand = [(int(o), list(map(float, b)), 1.0, m) for (o, b), m in zip(boxes, ms, strict=True)
                        if int(o) in self.system.obj_ids]
            for o, b, sc, m in cand:
                c = self._crop(rgb, depth, K, o, b, m)
                if len(c.points) >= 4:
                    jobs.append(_CropJob(fi, o, b, sc, m, c))
        use_refiner = refine and self.use_refiner
        outs = self._run_crops([j.crop for j in jobs], [j.obj_id for j in jobs], [j.mask is not None for j in jobs],
                               refine=use_refiner)
        preds = []
        for j, (T, conf, target) in zip(jobs, outs, strict=True):
            _, depth, _ = arrays[j.frame]
            preds.append(PoseEstimate(j.obj_id, T, conf, self._crop_mask(j.crop, target, depth, j.box, j.obj_id, j.mask),
                                      j.box, j.score))
        if use_refiner:
            preds = self._recrop(arrays, jobs, preds)
        out: list[list[PoseEstimate]] = [[] for _ in frames]
        for j, p in zip(jobs, preds, strict=True):
            out[j.frame].append(p)
        return out

    def _run_crops(self, crops: list[Crop], obj_ids: list[int], presegmented: list[bool], refine: bool = True,
                   T_init: list[NDArray[np.float64]] | None = None, iterations: int | None = None
                   ) -> list[tuple[NDArray[np.float64], float, NDArray[np.bool_]]]:
        """:meth:`PoseSystem.run` over ``crops`` in batches of at most :data:`MAX_BATCH_CROPS`
        (crops with and without a given mask, ``presegmented``, in batches of their own), from
        the net's poses or ``T_init`` ((4, 4) each). Per crop, in order: (T_cam_obj (4, 4)
        float64 m, confidence, (n,) bool its points segmented as target)."""
        res: list = [None] * len(crops)
        for flag in (False, True):
            idx = [i for i, f in enumerate(presegmented) if f == flag]
            for k in range(0, len(idx), MAX_BATCH_CROPS):
                part = idx[k:k + MAX_BATCH_CROPS]
                batch = self._batch([crops[i] for i in part], [obj_ids[i] for i in part], presegmented=flag)
                T0 = None if T_init is None else torch.as_tensor(
                    np.stack([T_init[i] for i in part]).astype(np.float32)).to(self.device)
                est = self.system.run(batch, refine=refine, T_init=T0, iterations=iterations,
                                      generator=torch.Generator().manual_seed(0))
                for b, i in enumerate(part):
                    res[i] = (est["T"][b].double().cpu().numpy(), float(est["conf"][b]),
                              est["target"][b, :len(crops[i].points)].cpu().numpy())
        return res

    def _recrop(self, arrays: list[tuple[NDArray, NDArray, NDArray]], jobs: list[_CropJob],
                preds: list[PoseEstimate]) -> list[PoseEstimate]:
        """``mcfg.recrop_iterations`` times: crop around the model projected at each current
        estimate (a box as tight as the labelled boxes the net trained on), with
        ``mcfg.recrop_points`` depth points, and run the segmentation and the refiner from
        that estimate (both models; a job's ``mask``: the baseline's given oracle mask), all
        crops batched. A prediction keeps its box and score (the detection); one whose crop
        has no depth points, or whose model is not stored, keeps its estimate from then on."""
        preds = list(preds)
        active = [p.obj_id in self.model_points for p in preds]
        for _ in range(self.mcfg.recrop_iterations):
            todo = []
            for i, (j, p) in enumerate(zip(jobs, preds, strict=True)):
                if not active[i]:
                    continue
                rgb, depth, K = arrays[j.frame]
                box = self.box_from_pose(p.obj_id, p.T_cam_obj, K, depth.shape)
                crop = self._crop(rgb, depth, K, p.obj_id, box, mask=j.mask, points=self.mcfg.recrop_points) \
                    if box[2] >= 2 and box[3] >= 2 else None
                if crop is None or len(crop.points) < 4:
                    active[i] = False
                    continue
                todo.append((i, box, crop))
            outs = self._run_crops([c for _, _, c in todo], [preds[i].obj_id for i, _, _ in todo],
                                   [jobs[i].mask is not None for i, _, _ in todo],
                                   T_init=[preds[i].T_cam_obj for i, _, _ in todo])
            for (i, box, crop), (T, conf, target) in zip(todo, outs, strict=True):
                _, depth, _ = arrays[jobs[i].frame]
                mask_img = self._crop_mask(crop, target, depth, box, preds[i].obj_id, jobs[i].mask)
                preds[i] = PoseEstimate(preds[i].obj_id, T, conf, mask_img, preds[i].bbox, preds[i].score)
        return preds

    def box_from_pose(self, obj_id: int, T_cam_obj: ArrayLike, K: ArrayLike, shape: tuple[int, int]) -> list[float]:
        """Box [x, y, w, h] of the stored model points projected with ``T_cam_obj``, clipped to the image."""
        if obj_id not in self.model_points:
            raise InputError("checkpoint", f"no model points stored for obj_id {obj_id}")
        pts = transform_points(T_cam_obj, self.model_points[obj_id])
        pts = pts[pts[:, 2] > 1e-3]
        if len(pts) == 0:
            return [0.0, 0.0, 0.0, 0.0]
        uv = project_points(pts, K)
        H, W = shape
        x0, y0 = np.clip(uv.min(0), 0, [W - 1, H - 1])
        x1, y1 = np.clip(uv.max(0), 0, [W - 1, H - 1])
        return [float(x0), float(y0), float(x1 - x0 + 1), float(y1 - y0 + 1)]

    @torch.no_grad()
    def refine(
        self, rgb: ArrayLike, depth_m: ArrayLike, K: ArrayLike, obj_id: int, T_init: ArrayLike,
        box: list[float] | None = None, iterations: int | None = None, points: int | None = None,
        mask: NDArray[np.bool_] | None = None,
    ) -> PoseEstimate | None:
        """Refine a given initial pose (tracking): crop around ``box`` (default: the model
        projected with T_init) with up to ``points`` depth points (default ``max_points``),
        segment (6DPoseCNN's head, the baseline's segmenter, or ``mask``: a given (H, W)
        oracle mask for the baseline), run the refiner from T_init. None when the crop has
        no depth point."""
        rgb, depth, K = np.asarray(rgb), np.asarray(depth_m, dtype=np.float32), np.asarray(K, dtype=np.float64)
        _check_frame(rgb, depth, K)
        if obj_id not in self.system.obj_ids:
            raise InputError("obj_id", f"{obj_id} is not one of this model's objects {self.system.obj_ids}")
        box = box if box is not None else self.box_from_pose(obj_id, T_init, K, depth.shape)
        crop = self._crop(rgb, depth, K, obj_id, box, mask=mask, points=points)
        if len(crop.points) < 4:
            return None
        (T, conf, target), = self._run_crops([crop], [obj_id], [mask is not None],
                                             T_init=[np.asarray(T_init, dtype=np.float64)], iterations=iterations)
        return PoseEstimate(obj_id, T, conf, self._crop_mask(crop, target, depth, box, obj_id, mask), box)
