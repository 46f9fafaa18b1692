"""Losses of the paper: L = w1 L_ct + w2 L_s.

L_ct is DenseFusion's per-point ADD loss (ADD-S for symmetric objects) weighted by the
predicted confidence with the regulariser ``-w log c`` (w = 0.015 in DenseFusion);
L_s is a binary focal loss (gamma 2 by default) for target-vs-background per point.
All distances are metres; model points are in the object frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from selfpose.pose.layers import masked_mean


def point_distances(
    R: Tensor, t: Tensor, model_points: Tensor, T_gt: Tensor, symmetric: Tensor
) -> Tensor:
    """ADD (ADD-S where ``symmetric``) of per-point pose hypotheses, metres.

    R (B, N, 3, 3), t (B, N, 3), model_points (B, M, 3), T_gt (B, 4, 4), symmetric (B,) bool
    -> (B, N)."""
    pred = torch.einsum("bnij,bmj->bnmi", R, model_points) + t[:, :, None, :]
    gt = torch.einsum("bij,bmj->bmi", T_gt[:, :3, :3], model_points) + T_gt[:, None, :3, 3]
    d = (((pred - gt[:, None]) ** 2).sum(-1) + 1e-12).sqrt().mean(-1)
    if bool(symmetric.any()):
        s = symmetric.nonzero()[:, 0]
        B, N, M, _ = pred[s].shape
        nn_d = torch.cdist(gt[s][:, None].expand(B, N, M, 3).reshape(B * N, M, 3), pred[s].reshape(B * N, M, 3))
        d = d.clone()
        d[s] = nn_d.min(-1).values.mean(-1).reshape(B, N)
    return d


def pose_distance(T: Tensor, model_points: Tensor, T_gt: Tensor, symmetric: Tensor) -> Tensor:
    """ADD/ADD-S of one pose per sample: T (B, 4, 4) -> (B,) metres."""
    return point_distances(T[:, None, :3, :3], T[:, None, :3, 3], model_points, T_gt, symmetric)[:, 0]


def confidence_add_loss(
    dist: Tensor, conf: Tensor, target: Tensor, w: float = 0.015
) -> Tensor:
    """DenseFusion: mean over target points of ``d_i c_i - w log c_i``, then over the batch.

    dist, conf (B, N); target (B, N) bool (points on the object; the loss ignores others)."""
    per = dist * conf - w * torch.log(conf.clamp_min(1e-6))
    has = target.any(1)
    per_sample = masked_mean(per, target, dim=1)
    return per_sample[has].mean() if bool(has.any()) else per.sum() * 0.0


def focal_loss(logits: Tensor, labels: Tensor, mask: Tensor, gamma: float = 2.0) -> Tensor:
    """Binary focal loss (Lin et al. 2017), mean over valid entries.

    logits, labels (0/1) (B, N); mask (B, N) bool valid."""
    y = labels.to(logits.dtype)
    ce = F.binary_cross_entropy_with_logits(logits, y, reduction="none")
    p = torch.sigmoid(logits)
    p_t = p * y + (1 - p) * (1 - y)
    loss = ce * (1 - p_t).pow(gamma)
    return masked_mean(loss, mask, dim=(0, 1))


@dataclass
class LossParts:
    """total = w1 * ct + w2 * seg; ``add`` is the mean per-point ADD(-S) on target points (m)."""

    total: Tensor
    ct: Tensor
    seg: Tensor
    add: Tensor


def pose_loss(
    R: Tensor,
    t: Tensor,
    conf: Tensor,
    seg_logit: Tensor | None,
    seg_label: Tensor,
    mask: Tensor,
    model_points: Tensor,
    T_gt: Tensor,
    symmetric: Tensor,
    w: float = 0.015,
    gamma: float = 2.0,
    w1: float = 1.0,
    w2: float = 1.0,
    warmup: bool = False,
) -> LossParts:
    """L = w1 L_ct + w2 L_s for a batch; L_s is 0 when ``seg_logit`` is None (baseline).

    The pose term uses points labelled target (seg_label & mask); shapes as above.
    ``warmup``: L_ct is the plain mean per-point ADD with the confidence held out (c = 1),
    for the first epochs (TrainConfig.confidence_warmup_epochs)."""
    target = mask & seg_label.bool()
    dist = point_distances(R, t, model_points, T_gt, symmetric)
    if warmup:
        ct = confidence_add_loss(dist, torch.ones_like(conf), target, 0.0) + 0.0 * conf.sum()
    else:
        ct = confidence_add_loss(dist, conf, target, w)
    seg = focal_loss(seg_logit, seg_label, mask, gamma) if seg_logit is not None else ct * 0.0
    add = masked_mean(dist.detach(), target, dim=(0, 1))
    return LossParts(w1 * ct + w2 * seg, ct.detach(), seg.detach(), add)
