"""Compact YOLO-style single-stage detector, anchor-free (FCOS/YOLOX-like), pure torch.

A GroupNorm conv backbone, a light top-down fusion, and one head per stride (8, 16)
predicting per cell an objectness logit, class logits and box distances (l, t, r, b)
from the cell centre. Positives: cells whose centre lies inside a GT box and within
``center_radius`` strides of its centre. Decoding thresholds objectness x class
scores and runs greedy NMS (torch). Boxes are BOP [x, y, w, h] in image pixels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from numpy.typing import NDArray
from torch import Tensor, nn

from selfpose.config import DetectorConfig
from selfpose.pose.layers import ConvGN

SUPPORTED_STRIDES = (8, 16)


@dataclass
class Detection:
    """One detected object: class index (into the detector's obj_ids), obj_id, score in (0, 1),
    bbox [x, y, w, h] in pixels of the input image."""

    class_index: int
    obj_id: int
    score: float
    bbox: list[float]


class Detector(nn.Module):
    """forward(images (B, 3, H, W) float [0, 1], H and W multiples of 16) -> one raw map
    (B, 5 + n_classes, H/s, W/s) per stride s: [objectness, classes..., l, t, r, b]."""

    def __init__(self, cfg: DetectorConfig, obj_ids: list[int]) -> None:
        super().__init__()
        for s in cfg.strides:
            if s not in SUPPORTED_STRIDES:
                raise ValueError(f"detector stride {s} not in {SUPPORTED_STRIDES}")
        self.cfg, self.obj_ids, self.n_classes = cfg, list(obj_ids), len(obj_ids)
        w0, w1, w2, w3 = cfg.widths
        self.stem = nn.Sequential(ConvGN(3, w0, stride=2), ConvGN(w0, w1, stride=2), ConvGN(w1, w1))
        self.c8 = nn.Sequential(ConvGN(w1, w2, stride=2), ConvGN(w2, w2))
        self.c16 = nn.Sequential(ConvGN(w2, w3, stride=2), ConvGN(w3, w3))
        self.lat8 = ConvGN(w2 + w3, w2)
        n_out = 5 + self.n_classes
        self.heads = nn.ModuleDict()
        for s in cfg.strides:
            c = w2 if s == 8 else w3
            head = nn.Sequential(ConvGN(c, c), nn.Conv2d(c, n_out, 1))
            with torch.no_grad():
                head[-1].bias.zero_()
                head[-1].bias[0] = -4.0  # objectness prior ~0.02
            self.heads[str(s)] = head

    def forward(self, images: Tensor) -> dict[int, Tensor]:
        x = (images - 0.45) / 0.25
        f8 = self.c8(self.stem(x))
        f16 = self.c16(f8)
        feats = {16: f16, 8: self.lat8(torch.cat([f8, F.interpolate(f16, size=f8.shape[-2:], mode="nearest")], 1))}
        return {s: self.heads[str(s)](feats[s]) for s in self.cfg.strides}


def input_scale_for(cfg: DetectorConfig, object_px: float | None) -> float:
    """The net's input scale for objects about ``object_px`` pixels across (longer box side, in
    the full-resolution image; None: unknown): ``cfg.input_scale``, raised (to at most 1) so
    that such an object spans ``cfg.min_object_strides`` cells of the finest head stride.

    An object narrower than about two cells of stride 8 gets one positive cell or none and a
    feature that mixes it with its surroundings: at input_scale 0.5 a 20 px object is 10 px in
    the net, about one cell (docs/experiments.md)."""
    if cfg.min_object_strides is None or object_px is None or not object_px > 0:
        return cfg.input_scale
    return float(min(1.0, max(cfg.input_scale, cfg.min_object_strides * min(cfg.strides) / object_px)))


def cell_centres(h: int, w: int, stride: int) -> Tensor:
    """(h * w, 2) pixel (x, y) centres of the cells of a stride-``stride`` map (row-major)."""
    ys, xs = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    return torch.stack([(xs.reshape(-1) + 0.5) * stride - 0.5, (ys.reshape(-1) + 0.5) * stride - 0.5], 1).float()


def decode_boxes(raw_ltrb: Tensor, centres: Tensor, stride: int) -> Tensor:
    """raw (..., 4) distances (log units of stride) and centres (..., 2) -> xyxy boxes (..., 4)."""
    d = torch.exp(raw_ltrb.clamp(-6, 6)) * stride
    return torch.cat([centres - d[..., :2], centres + d[..., 2:]], -1)


def box_iou_xyxy(a: Tensor, b: Tensor) -> Tensor:
    """Pairwise IoU of xyxy boxes a (N, 4), b (M, 4) -> (N, M)."""
    lt = torch.maximum(a[:, None, :2], b[None, :, :2])
    rb = torch.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = (rb - lt).clamp_min(0).prod(-1)
    area_a = (a[:, 2:] - a[:, :2]).clamp_min(0).prod(-1)
    area_b = (b[:, 2:] - b[:, :2]).clamp_min(0).prod(-1)
    return inter / (area_a[:, None] + area_b[None, :] - inter).clamp_min(1e-9)


def giou_loss(pred: Tensor, target: Tensor) -> Tensor:
    """1 - GIoU of matched xyxy boxes (N, 4) -> (N,)."""
    lt = torch.maximum(pred[:, :2], target[:, :2])
    rb = torch.minimum(pred[:, 2:], target[:, 2:])
    inter = (rb - lt).clamp_min(0).prod(-1)
    ap = (pred[:, 2:] - pred[:, :2]).clamp_min(0).prod(-1)
    at = (target[:, 2:] - target[:, :2]).clamp_min(0).prod(-1)
    union = ap + at - inter
    iou = inter / union.clamp_min(1e-9)
    hull = (torch.maximum(pred[:, 2:], target[:, 2:]) - torch.minimum(pred[:, :2], target[:, :2])).prod(-1)
    return 1 - iou + (hull - union) / hull.clamp_min(1e-9)


def nms(boxes: Tensor, scores: Tensor, iou_threshold: float) -> Tensor:
    """Greedy non-maximum suppression: xyxy boxes (K, 4), scores (K,) -> kept indices, best first."""
    order = scores.argsort(descending=True)
    iou = box_iou_xyxy(boxes[order], boxes[order])
    suppressed = torch.zeros(len(order), dtype=torch.bool)
    keep = []
    for i in range(len(order)):
        if suppressed[i]:
            continue
        keep.append(i)
        suppressed |= iou[i] > iou_threshold
    return order[torch.as_tensor(keep, dtype=torch.long)]


def detector_targets(
    boxes: list[Tensor], classes: list[Tensor], shape: tuple[int, int], stride: int, radius: float
) -> tuple[Tensor, Tensor, Tensor]:
    """Per-cell targets of one stride: positive (B, HW) bool, xyxy box (B, HW, 4), class (B, HW) long.

    boxes: per image (k, 4) [x, y, w, h]; a cell shared by two boxes takes the smaller one."""
    h, w = shape[0] // stride, shape[1] // stride
    centres = cell_centres(h, w, stride)
    B = len(boxes)
    pos = torch.zeros(B, h * w, dtype=torch.bool)
    tbox = torch.zeros(B, h * w, 4)
    tcls = torch.zeros(B, h * w, dtype=torch.long)
    for i, (bx, cl) in enumerate(zip(boxes, classes, strict=True)):
        if len(bx) == 0:
            continue
        xyxy = torch.cat([bx[:, :2], bx[:, :2] + bx[:, 2:]], 1)
        c = bx[:, :2] + bx[:, 2:] / 2
        inside = (centres[:, None, :] >= xyxy[None, :, :2]).all(-1) & (centres[:, None, :] <= xyxy[None, :, 2:]).all(-1)
        near = ((centres[:, None, :] - c[None]).abs() <= radius * stride).all(-1)
        ok = inside & near
        # always give each box its centre cell
        ci = ((c[:, 1] + 0.5) / stride).long().clamp(0, h - 1) * w + ((c[:, 0] + 0.5) / stride).long().clamp(0, w - 1)
        ok[ci, torch.arange(len(bx))] = True
        area = (bx[:, 2] * bx[:, 3])[None].expand_as(ok).masked_fill(~ok, float("inf"))
        best = area.argmin(1)
        has = ok.any(1)
        pos[i] = has
        tbox[i] = xyxy[best]
        tcls[i] = cl[best]
    return pos, tbox, tcls


def detector_loss(
    outputs: dict[int, Tensor], boxes: list[Tensor], classes: list[Tensor], cfg: DetectorConfig, shape: tuple[int, int]
) -> Tensor:
    """Focal objectness + BCE class (positives) + 2 x GIoU (positives), normalised by positives."""
    total_obj, total_cls, total_box, n_pos = 0.0, 0.0, 0.0, 0
    for s, out in outputs.items():
        B, C, h, w = out.shape
        o = out.permute(0, 2, 3, 1).reshape(B, h * w, C)
        pos, tbox, tcls = detector_targets(boxes, classes, shape, s, cfg.center_radius)
        obj_t = pos.float()
        ce = F.binary_cross_entropy_with_logits(o[..., 0], obj_t, reduction="none")
        p = torch.sigmoid(o[..., 0])
        p_t = p * obj_t + (1 - p) * (1 - obj_t)
        alpha = 0.25 * obj_t + 0.75 * (1 - obj_t)
        total_obj = total_obj + (alpha * ce * (1 - p_t) ** 2).sum()
        if pos.any():
            op = o[pos]
            onehot = F.one_hot(tcls[pos], C - 5).float()
            total_cls = total_cls + F.binary_cross_entropy_with_logits(op[:, 1 : C - 4], onehot, reduction="sum")
            centres = cell_centres(h, w, s)[None].expand(B, -1, -1)[pos]
            total_box = total_box + giou_loss(decode_boxes(op[:, C - 4 :], centres, s), tbox[pos]).sum()
            n_pos += int(pos.sum())
    n = max(n_pos, 1)
    return (total_obj + total_cls + 2.0 * total_box) / n


@torch.no_grad()
def decode_detections(
    outputs: dict[int, Tensor], cfg: DetectorConfig, obj_ids: list[int], scale: float,
    score_threshold: float | None = None,
) -> list[list[Detection]]:
    """Raw maps -> per image detections (score-thresholded, per-class NMS, best first), boxes
    divided by ``scale`` (back to input-image pixels)."""
    thr = cfg.score_threshold if score_threshold is None else score_threshold
    B = next(iter(outputs.values())).shape[0]
    all_boxes, all_scores = [], []
    for s, out in outputs.items():
        _, C, h, w = out.shape
        o = out.permute(0, 2, 3, 1).reshape(B, h * w, C)
        centres = cell_centres(h, w, s)[None].expand(B, -1, -1)
        all_boxes.append(decode_boxes(o[..., C - 4 :], centres, s))
        all_scores.append(torch.sigmoid(o[..., :1]) * torch.sigmoid(o[..., 1 : C - 4]))
    boxes, scores = torch.cat(all_boxes, 1), torch.cat(all_scores, 1)
    result = []
    for b in range(B):
        dets: list[Detection] = []
        for c in range(scores.shape[-1]):
            sc = scores[b, :, c]
            ok = sc > thr
            if not ok.any():
                continue
            bx, sc = boxes[b][ok], sc[ok]
            top = sc.argsort(descending=True)[:200]
            bx, sc = bx[top], sc[top]
            for k in nms(bx, sc, cfg.nms_iou).tolist():
                x0, y0, x1, y1 = (bx[k] / scale).tolist()
                dets.append(Detection(c, obj_ids[c], float(sc[k]), [x0, y0, x1 - x0, y1 - y0]))
        dets.sort(key=lambda d: -d.score)
        result.append(dets[: cfg.max_detections])
    return result


def prepare_images(images: list[NDArray[np.uint8]]) -> Tensor:
    """Stack (h, w, 3) uint8 images into (B, 3, H16, W16) float in [0, 1], each at the top
    left, zero-padded to the largest height and width rounded up to multiples of 16 (images
    of two sensors can share a batch; a box keeps its pixel coordinates)."""
    if not images:
        raise ValueError("prepare_images needs at least one image")
    H = -(-max(im.shape[0] for im in images) // 16) * 16
    W = -(-max(im.shape[1] for im in images) // 16) * 16
    t = torch.zeros(len(images), 3, H, W)
    for i, im in enumerate(images):
        h, w = im.shape[:2]
        t[i, :, :h, :w] = torch.from_numpy(np.ascontiguousarray(im.transpose(2, 0, 1))).float() / 255.0
    return t


def average_precision(
    dets: list[list[Detection]], gts: list[tuple[NDArray, NDArray]], n_classes: int, iou_threshold: float = 0.5
) -> tuple[float, float]:
    """(AP at ``iou_threshold`` averaged over classes present, mean best IoU per GT box).

    dets per image; gts per image (boxes (k, 4) xywh, classes (k,)). VOC all-point interpolation."""
    from selfpose.metrics import box_iou

    aps, ious = [], []
    for c in range(n_classes):
        recs = []
        n_gt = 0
        for d_img, (gb, gc) in zip(dets, gts, strict=True):
            g = [b for b, k in zip(gb, gc, strict=True) if k == c]
            n_gt += len(g)
            dc = [d for d in d_img if d.class_index == c]
            for b in g:
                ious.append(max((box_iou(d.bbox, b) for d in dc), default=0.0))
            used = [False] * len(g)
            for d in dc:
                best, bi = 0.0, -1
                for j, b in enumerate(g):
                    iou = box_iou(d.bbox, b)
                    if iou > best and not used[j]:
                        best, bi = iou, j
                tp = best >= iou_threshold
                if tp:
                    used[bi] = True
                recs.append((d.score, tp))
        if n_gt == 0:
            continue
        recs.sort(key=lambda r: -r[0])
        tp = np.cumsum([r[1] for r in recs]) if recs else np.zeros(0)
        fp = np.cumsum([not r[1] for r in recs]) if recs else np.zeros(0)
        rec = tp / n_gt
        prec = tp / np.maximum(tp + fp, 1e-9)
        mrec = np.concatenate([[0.0], rec, [1.0]])
        mpre = np.concatenate([[0.0], prec, [0.0]])
        mpre = np.maximum.accumulate(mpre[::-1])[::-1]
        i = np.nonzero(mrec[1:] != mrec[:-1])[0]
        aps.append(float(np.sum((mrec[i + 1] - mrec[i]) * mpre[i + 1])))
    return (float(np.mean(aps)) if aps else 0.0), (float(np.mean(ious)) if ious else 0.0)
