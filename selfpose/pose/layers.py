"""Building blocks shared by the pose networks and the detector (pure torch).

Point tensors are channels-last: points (B, N, 3), features (B, N, C), with a
validity mask (B, N) bool for padded batches (pad-and-mask: valid points first,
padding after). Normalisation never mixes points: :class:`PointNorm` normalises
each point over its own channel groups, so padding and the point count do not
change any valid point's output.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn


def groups_for(channels: int, max_groups: int = 8) -> int:
    """Largest divisor of ``channels`` that is <= ``max_groups`` (GroupNorm group count)."""
    for g in range(min(max_groups, channels), 0, -1):
        if channels % g == 0:
            return g
    return 1


class ConvGN(nn.Sequential):
    """Conv2d (no bias) + GroupNorm + LeakyReLU; ``(B, Cin, H, W) -> (B, Cout, H/s, W/s)``."""

    def __init__(self, cin: int, cout: int, k: int = 3, stride: int = 1) -> None:
        super().__init__(
            nn.Conv2d(cin, cout, k, stride=stride, padding=k // 2, bias=False),
            nn.GroupNorm(groups_for(cout), cout),
            nn.LeakyReLU(0.1, inplace=True),
        )


class PointNorm(nn.Module):
    """Normalisation of each point over its own channels: ``(..., C) -> (..., C)``.

    GroupNorm with one group per point (i.e. LayerNorm over channels), so it never mixes
    points: padding and the point count cannot change a valid point's output."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(channels)

    def forward(self, x: Tensor) -> Tensor:
        return self.norm(x)


class PointMLP(nn.Module):
    """Per-point Linear + PointNorm + LeakyReLU layers: ``(..., Cin) -> (..., dims[-1])``.

    ``last_act=False`` leaves the last layer linear (for heads)."""

    def __init__(self, cin: int, dims: list[int] | tuple[int, ...], last_act: bool = True) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        for i, d in enumerate(dims):
            layers.append(nn.Linear(cin, d, bias=not (last_act or i < len(dims) - 1)))
            if last_act or i < len(dims) - 1:
                layers += [PointNorm(d), nn.LeakyReLU(0.1, inplace=True)]
            cin = d
        self.net = nn.Sequential(*layers)

    def forward(self, x: Tensor) -> Tensor:
        return self.net(x)


def knn(query: Tensor, support: Tensor, k: int, support_mask: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """k nearest support points of each query point (Euclidean, brute force).

    query (B, M, 3), support (B, N, 3), support_mask (B, N) bool (False = padding, never
    chosen). Always k neighbours: where a sample has fewer than k valid support points,
    the nearest one fills the rest, so the result does not depend on how far the support
    is padded. Returns (idx (B, M, k) long, dist (B, M, k) metres), nearest first.
    """
    d = torch.cdist(query, support)
    if support_mask is not None:  # in place where no gradient flows: no second (B, M, N) tensor
        fill = d.masked_fill if d.requires_grad else d.masked_fill_
        d = fill(~support_mask[:, None, :], float("inf"))
    if d.shape[-1] < k:
        d = F.pad(d, (0, k - d.shape[-1]), value=float("inf"))
    dist, idx = torch.topk(d, k, dim=-1, largest=False)
    bad = ~torch.isfinite(dist)  # padding, or slots past the support: the nearest valid point instead
    if bad.any():
        idx = torch.where(bad, idx[..., :1].expand_as(idx), idx)
        dist = torch.where(bad, dist[..., :1].expand_as(dist), dist)
    return idx, dist


def gather_points(x: Tensor, idx: Tensor) -> Tensor:
    """Gather per-point rows: x (B, N, C), idx (B, ...) long -> (B, ..., C)."""
    B, _, C = x.shape
    flat = idx.reshape(B, -1)
    out = torch.gather(x, 1, flat[..., None].expand(B, flat.shape[1], C))
    return out.reshape(*idx.shape, C)


def masked_mean(x: Tensor, mask: Tensor, dim: int) -> Tensor:
    """Mean of x over ``dim`` where mask (broadcastable, bool) is True; 0 where none is."""
    m = mask.to(x.dtype)
    return (x * m).sum(dim) / m.sum(dim).clamp_min(1.0)


def masked_max(x: Tensor, mask: Tensor, dim: int) -> Tensor:
    """Max of x over ``dim`` where mask is True (0 where none is)."""
    neg = torch.finfo(x.dtype).min
    out = x.masked_fill(~mask, neg).amax(dim)
    return torch.where(out == neg, torch.zeros_like(out), out)


def quaternion_to_rotation(q: Tensor) -> Tensor:
    """Unit quaternions (..., 4) as (w, x, y, z) -> rotation matrices (..., 3, 3) (normalised first)."""
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-8)
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
            2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
            2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    ).reshape(*q.shape[:-1], 3, 3)


def axis_angle_to_rotation(w: Tensor) -> Tensor:
    """Rotation vectors (..., 3) (axis times angle, radians) -> rotation matrices (..., 3, 3)
    (Rodrigues' formula; smooth through the zero rotation)."""
    th2 = (w * w).sum(-1, keepdim=True)[..., None]
    th = (th2 + 1e-20).sqrt()
    x, y, z = w.unbind(-1)
    zero = torch.zeros_like(x)
    K = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=-1).reshape(*w.shape[:-1], 3, 3)
    small = th2 < 1e-8  # Taylor series of sin(th)/th and (1 - cos(th))/th^2 near zero
    a = torch.where(small, 1 - th2 / 6, torch.sin(th) / th)
    b = torch.where(small, 0.5 - th2 / 24, (1 - torch.cos(th)) / th2.clamp_min(1e-20))
    eye = torch.eye(3, dtype=w.dtype, device=w.device).expand_as(K)
    return eye + a * K + b * (K @ K)


def invert_pose(T: Tensor) -> Tensor:
    """Inverse of rigid transforms T (..., 4, 4): [R^T | -R^T t]."""
    Rt = T[..., :3, :3].transpose(-1, -2)
    return compose_pose(Rt, -(Rt @ T[..., :3, 3:4])[..., 0])


def perturb_poses(T: Tensor, max_angle_deg: float, sigma_m: float | Tensor,
                  generator: torch.Generator | None = None) -> Tensor:
    """Random pose errors around T (B, 4, 4): a rotation about the object's origin by an angle
    uniform in [0, max_angle_deg] about a uniform random axis (camera frame), and a Gaussian
    translation with ``sigma_m`` metres per axis (one for all, or (B,) one per pose). Returns
    (B, 4, 4)."""
    B = T.shape[0]
    axis = torch.randn(B, 3, generator=generator, dtype=T.dtype)
    axis = axis / axis.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    angle = torch.rand(B, 1, generator=generator, dtype=T.dtype) * torch.pi * max_angle_deg / 180.0
    dR = quaternion_to_rotation(torch.cat([(angle / 2).cos(), (angle / 2).sin() * axis], dim=-1))
    sigma = sigma_m[:, None].to(T.dtype) if isinstance(sigma_m, Tensor) else sigma_m
    dt = torch.randn(B, 3, generator=generator, dtype=T.dtype) * sigma
    return compose_pose(dR @ T[:, :3, :3], T[:, :3, 3] + dt)


def compose_pose(R: Tensor, t: Tensor) -> Tensor:
    """R (..., 3, 3), t (..., 3) -> homogeneous (..., 4, 4)."""
    T = torch.zeros(*R.shape[:-2], 4, 4, dtype=R.dtype, device=R.device)
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def sample_pixel_features(feat: Tensor, pix: Tensor) -> Tensor:
    """Per-point features from a feature map: feat (B, C, H, W), pix (B, N, 2) long (row, col)
    in feature-map pixels -> (B, N, C)."""
    B, C, H, W = feat.shape
    lin = (pix[..., 0].clamp(0, H - 1) * W + pix[..., 1].clamp(0, W - 1)).long()
    flat = feat.reshape(B, C, H * W)
    return torch.gather(flat, 2, lin[:, None, :].expand(B, C, lin.shape[1])).transpose(1, 2)
