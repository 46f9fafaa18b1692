"""RandLA-Net encoder-decoder (Hu et al. 2020) for variable point counts, in torch.

Local spatial encoding, attentive pooling and dilated residual blocks at each level;
random sampling between levels; nearest-neighbour upsampling with skip connections.

Variable sizes by pad-and-mask: points (B, N, 3) come in random order with each
sample's valid points first (mask (B, N) bool). Random sampling by ``decimation`` r
keeps, of a sample with n_l valid points at level l, its first ceil(n_l / r) points, a
uniform random subset because the order is random (:func:`decimate`). The level's slots
are as many as its largest sample keeps; padding never enters a neighbourhood (kNN
skips it), so a sample's output does not depend on what it is batched with.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from selfpose.pose.layers import PointMLP, PointNorm, gather_points, knn


class LocalSpatialEncoding(nn.Module):
    """Relative position encoding of each point's k neighbours, concatenated with their features.

    xyz (B, N, 3), feats (B, N, d), idx (B, N, k) -> (B, N, k, 2d)."""

    def __init__(self, d: int) -> None:
        super().__init__()
        self.mlp = PointMLP(10, [d])

    def forward(self, xyz: Tensor, feats: Tensor, idx: Tensor) -> Tensor:
        nb = gather_points(xyz, idx)
        c = xyz[:, :, None, :].expand_as(nb)
        rel = c - nb
        enc = self.mlp(torch.cat([c, nb, rel, rel.norm(dim=-1, keepdim=True)], dim=-1))
        return torch.cat([enc, gather_points(feats, idx)], dim=-1)


class AttentivePooling(nn.Module):
    """Softmax attention over the k neighbours, then a shared MLP: (B, N, k, cin) -> (B, N, cout)."""

    def __init__(self, cin: int, cout: int) -> None:
        super().__init__()
        self.score = nn.Linear(cin, cin, bias=False)
        self.mlp = PointMLP(cin, [cout])

    def forward(self, x: Tensor) -> Tensor:
        w = torch.softmax(self.score(x), dim=2)
        return self.mlp((w * x).sum(dim=2))


class DilatedResidualBlock(nn.Module):
    """Two LSE + attentive-pooling units (receptive field of about k^2 points) with a shortcut.

    xyz (B, N, 3), feats (B, N, cin), idx (B, N, k) -> (B, N, 2 d_out)."""

    def __init__(self, cin: int, d_out: int) -> None:
        super().__init__()
        h = max(d_out // 2, 2)
        self.mlp1 = PointMLP(cin, [h])
        self.lse1 = LocalSpatialEncoding(h)
        self.pool1 = AttentivePooling(2 * h, h)
        self.lse2 = LocalSpatialEncoding(h)
        self.pool2 = AttentivePooling(2 * h, d_out)
        self.mlp2 = nn.Sequential(nn.Linear(d_out, 2 * d_out, bias=False), PointNorm(2 * d_out))
        self.shortcut = nn.Sequential(nn.Linear(cin, 2 * d_out, bias=False), PointNorm(2 * d_out))
        self.out_dim = 2 * d_out

    def forward(self, xyz: Tensor, feats: Tensor, idx: Tensor) -> Tensor:
        f = self.mlp1(feats)
        f = self.pool1(self.lse1(xyz, f, idx))
        f = self.pool2(self.lse2(xyz, f, idx))
        return F.leaky_relu(self.mlp2(f) + self.shortcut(feats), 0.2)


def decimate(xyz: Tensor, mask: Tensor, feats: Tensor, r: int) -> tuple[Tensor, Tensor, Tensor]:
    """Random sampling between levels, per sample: keep the first ceil(n_b / r) valid points
    of each sample b (n_b = its valid count, at least one kept).

    Args:
        xyz: (B, N, 3) coordinates, valid points of each sample first.
        mask: (B, N) bool, True for valid points.
        feats: (B, N, C) per-point features.
        r: decimation ratio, >= 1.
    Returns:
        (xyz (B, M, 3), mask (B, M) bool, feats (B, M, C)) with M = max_b ceil(n_b / r).
    """
    if r < 1:
        raise ValueError(f"decimation ratio must be >= 1, got {r}")
    keep = torch.clamp((mask.sum(dim=1) + r - 1) // r, min=1)  # (B,) ceil(n_b / r)
    m = int(keep.max())
    new_mask = torch.arange(m, device=mask.device)[None, :] < keep[:, None]
    return xyz[:, :m], new_mask & mask[:, :m], feats[:, :m]


class RandLANet(nn.Module):
    """Encoder-decoder giving per-point features for a variable number of points.

    forward(xyz (B, N, 3), feats (B, N, in_dim), mask (B, N) bool) -> (B, N, out_dim).
    Coordinates should be roughly unit scale (centre and scale them first).
    """

    def __init__(
        self, in_dim: int, dims: tuple[int, ...] = (16, 32, 64), k: int = 12, decimation: int = 4, out_dim: int = 32
    ) -> None:
        super().__init__()
        self.k, self.decimation = k, decimation
        self.fc0 = PointMLP(in_dim, [8])
        self.encoders = nn.ModuleList()
        cin = 8
        skips = []
        for d in dims:
            blk = DilatedResidualBlock(cin, d)
            self.encoders.append(blk)
            skips.append(blk.out_dim)
            cin = blk.out_dim
        self.middle = PointMLP(cin, [cin])
        self.decoders = nn.ModuleList()
        for s in reversed(skips[:-1]):
            self.decoders.append(PointMLP(cin + s, [s]))
            cin = s
        self.head = PointMLP(cin, [out_dim])
        self.out_dim = out_dim

    def forward(self, xyz: Tensor, feats: Tensor, mask: Tensor) -> Tensor:
        f = self.fc0(feats)
        levels: list[tuple[Tensor, Tensor, Tensor]] = []
        for i, enc in enumerate(self.encoders):
            idx, _ = knn(xyz, xyz, self.k, mask)
            f = enc(xyz, f, idx)
            levels.append((xyz, mask, f))
            if i < len(self.encoders) - 1:
                xyz, mask, f = decimate(xyz, mask, f, self.decimation)
        f = self.middle(f)
        for dec, (xyz_l, mask_l, skip) in zip(self.decoders, reversed(levels[:-1]), strict=True):
            up, _ = knn(xyz_l, xyz, 1, mask)
            f = dec(torch.cat([gather_points(f, up[..., 0]), skip], dim=-1))
            xyz, mask = xyz_l, mask_l
        return self.head(f)
