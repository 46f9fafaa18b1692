"""DenseFusion-style baseline (Wang et al. 2019), scaled to this CPU.

Differences from 6DPoseCNN on purpose (the paper's Table 3): a fixed number of points
sampled from a segmentation mask (it needs one), PointNet per-point geometry, an
average-pooled global feature concatenated to every point, no segmentation head.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from selfpose.config import PoseModelConfig
from selfpose.pose.cnn import RGBFeatureNet
from selfpose.pose.layers import PointMLP, masked_mean, sample_pixel_features
from selfpose.pose.posecnn import PointHeads, PointPoseOutput, normalise_points


class DenseFusionNet(nn.Module):
    """forward(rgb (B,3,S,S), points (B,N,3) m camera frame, all on the object mask, N fixed,
    pix (B,N,2) long, mask (B,N) bool (all True), obj_index (B,)) -> PointPoseOutput (seg None)."""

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
