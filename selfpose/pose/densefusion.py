"""DenseFusion-style baseline (Wang et al. 2019), scaled to this CPU.

Differences from 6DPoseCNN on purpose (the paper's Table 3): a fixed number of points
sampled from a segmentation mask (it needs one), PointNet per-point geometry, an
average-pooled global feature concatenated to every point, no segmentation head in the
pose net. As in DenseFusion the mask comes from a separate segmentation net
(:class:`PointSegmentationNet`, trained first on the same crops), and the pose net is
trained and run on points sampled among those it segments (:func:`sample_segmented`), so
training and test see the same mask source. The refiner is DenseFusion's
(:class:`selfpose.pose.posecnn.PoseRefiner`: the points moved into the estimate's frame,
a PointNet regressing a residual pose, iterated; trained after the net, the net frozen).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from selfpose.config import PoseModelConfig
from selfpose.pose.cnn import RGBFeatureNet
from selfpose.pose.layers import PointMLP, masked_max, masked_mean, sample_pixel_features
from selfpose.pose.posecnn import PointHeads, PointPoseOutput, normalise_points


class DenseFusionNet(nn.Module):
    """forward(rgb (B,3,S,S), points (B,N,3) m camera frame, drawn from the object's mask (its
    segmenter's, :class:`PointSegmentationNet`), N = ``baseline_points``, pix (B,N,2) long,
    mask (B,N) bool (all True), obj_index (B,)) -> PointPoseOutput (seg None)."""

    has_segmentation = False

    def __init__(self, cfg: PoseModelConfig, n_objects: int) -> None:
        super().__init__()
        self.cfg, self.n_objects = cfg, n_objects
        c = cfg.rgb_channels
        self.cnn = RGBFeatureNet(c, cfg.rgb_widths)
        self.geo1, self.col1 = PointMLP(3, [32]), PointMLP(c, [32])
        self.geo2, self.col2 = PointMLP(32, [64]), PointMLP(32, [64])
        self.glob = PointMLP(128, [128, 256])
        self.fusion = PointMLP(64 + 128 + 256, list(cfg.fusion_dims))
        self.heads = PointHeads(cfg.fusion_dims[-1], n_objects, segmentation=False)

    def forward(self, rgb: Tensor, points: Tensor, pix: Tensor, mask: Tensor, obj_index: Tensor) -> PointPoseOutput:
        colour = sample_pixel_features(self.cnn(rgb), pix // RGBFeatureNet.stride)
        xyz, _, scale = normalise_points(points, mask)
        g1, c1 = self.geo1(xyz), self.col1(colour)
        g2, c2 = self.geo2(g1), self.col2(c1)
        pf1, pf2 = torch.cat([g1, c1], -1), torch.cat([g2, c2], -1)
        glob = masked_mean(self.glob(pf2), mask[..., None], dim=1)
        f = self.fusion(torch.cat([pf1, pf2, glob[:, None, :].expand(-1, points.shape[1], -1)], -1))
        R, t, conf, _ = self.heads(f, obj_index, points, scale)
        return PointPoseOutput(R, t, conf, None, colour)


class PointSegmentationNet(nn.Module):
    """The baseline's own segmentation (DenseFusion's separate segmentation net, per point and
    scaled down): colour features of its own small CNN sampled at each depth point, with the
    point's normalised position (camera frame, centred on the valid points, RMS radius 1) and
    raw colour, a per-point MLP, max+mean pooled features of the valid points concatenated back,
    and one target-vs-background logit per object.

    forward(rgb (B,3,S,S) in [0,1], points (B,N,3) m camera frame, pix (B,N,2) long crop pixel
    (row, col), mask (B,N) bool valid, obj_index (B,) long) -> logits (B, N) (padding: any value)."""

    def __init__(self, cfg: PoseModelConfig, n_objects: int) -> None:
        super().__init__()
        c, (d1, d2) = cfg.rgb_channels, cfg.baseline_seg_dims
        self.n_objects = n_objects
        self.cnn = RGBFeatureNet(c, cfg.rgb_widths)
        self.point_mlp = PointMLP(3 + 3 + c, [d1, d2])
        self.head = PointMLP(d2 + 2 * d2, [d1, n_objects], last_act=False)

    def forward(self, rgb: Tensor, points: Tensor, pix: Tensor, mask: Tensor, obj_index: Tensor) -> Tensor:
        if points.ndim != 3 or points.shape[-1] != 3 or mask.shape != points.shape[:2]:
            raise ValueError(f"points (B, N, 3) and mask (B, N) expected, got {tuple(points.shape)}, "
                             f"{tuple(mask.shape)}")
        colour = sample_pixel_features(self.cnn(rgb), pix // RGBFeatureNet.stride)
        xyz, _, _ = normalise_points(points, mask)
        f = self.point_mlp(torch.cat([xyz, sample_pixel_features(rgb, pix), colour], dim=-1))
        m = mask[..., None]
        g = torch.cat([masked_max(f, m, 1), masked_mean(f, m, 1)], dim=-1)
        logits = self.head(torch.cat([f, g[:, None, :].expand(-1, f.shape[1], -1)], dim=-1))
        return logits[torch.arange(len(obj_index)), :, obj_index]


def segmented_target(logits: Tensor, mask: Tensor, threshold: float) -> Tensor:
    """(B, N) bool: valid points whose target probability sigmoid(logit) exceeds ``threshold``;
    a crop with none keeps all its valid points (as :func:`~selfpose.pose.posecnn.select_pose`)."""
    if logits.shape != mask.shape:
        raise ValueError(f"logits {tuple(logits.shape)} and mask {tuple(mask.shape)} differ")
    target = mask & (torch.sigmoid(logits) > threshold)
    return torch.where((target.sum(1) == 0)[:, None], mask, target)


def sample_segmented(target: Tensor, n: int, generator: torch.Generator | None = None) -> Tensor:
    """Indices (B, n) long of ``n`` points drawn per crop among its ``target`` (B, N) bool
    points: without replacement where there are at least n, else with replacement (all of
    them once, the rest drawn). A crop with no target point draws index 0 (its caller gives
    such a crop its valid points first, :func:`segmented_target`)."""
    if target.ndim != 2 or n < 1:
        raise ValueError(f"target (B, N) and n >= 1 expected, got {tuple(target.shape)}, n={n}")
    out = torch.zeros(target.shape[0], n, dtype=torch.long)
    for b in range(target.shape[0]):
        idx = torch.nonzero(target[b].cpu(), as_tuple=False)[:, 0]
        k = len(idx)
        if k == 0:
            continue
        if k >= n:
            out[b] = idx[torch.randperm(k, generator=generator)[:n]]
        else:
            extra = idx[torch.randint(k, (n - k,), generator=generator)]
            out[b] = torch.cat([idx[torch.randperm(k, generator=generator)], extra])
    return out.to(target.device)


def gather_crop_points(batch: dict[str, Tensor], index: Tensor) -> dict[str, Tensor]:
    """The batch with its per-point fields (points, pix, labels where present) gathered at
    ``index`` (B, n) long, and ``mask`` all True (B, n): the baseline's segmented input. The
    other fields are the batch's."""
    b = torch.arange(index.shape[0], device=index.device)[:, None]
    out = dict(batch)
    for key in ("points", "pix", "labels"):
        if key in batch:
            out[key] = batch[key][b, index]
    out["mask"] = torch.ones(index.shape, dtype=torch.bool, device=index.device)
    return out
