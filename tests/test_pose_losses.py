"""The losses against the fixed metric definitions (selfpose.metrics)."""

from __future__ import annotations

import numpy as np
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from selfpose import metrics
from selfpose.geometry import make_transform, random_rotation
from selfpose.pose.losses import (
    confidence_add_loss,
    focal_loss,
    point_distances,
    pose_distance,
    pose_loss,
)

torch.set_num_threads(1)


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_point_distances_equal_add_and_adds(seed):
    rng = np.random.default_rng(seed)
    x = rng.normal(0, 0.1, (30, 3))
    T_gt = make_transform(random_rotation(rng), rng.normal(0, 1, 3))
    T_est = [make_transform(random_rotation(rng), rng.normal(0, 1, 3)) for _ in range(3)]
    R = torch.tensor(np.stack([T[:3, :3] for T in T_est]))[None]
    t = torch.tensor(np.stack([T[:3, 3] for T in T_est]))[None]
    xt, Tg = torch.tensor(x)[None], torch.tensor(T_gt)[None]
    d = point_distances(R, t, xt, Tg, torch.tensor([False]))[0]
    ds = point_distances(R, t, xt, Tg, torch.tensor([True]))[0]
    for i, T in enumerate(T_est):
        assert abs(float(d[i]) - metrics.add(T, T_gt, x)) < 1e-6
        assert abs(float(ds[i]) - metrics.adds(T, T_gt, x)) < 1e-6
        assert float(ds[i]) <= float(d[i]) + 1e-9


def test_pose_distance_zero_at_gt():
    T = torch.eye(4)[None]
    assert float(pose_distance(T, torch.randn(1, 10, 3), T, torch.tensor([False]))) < 1e-5


def test_confidence_loss_formula_and_target_mask():
    d = torch.tensor([[0.1, 0.2, 5.0]])
    c = torch.tensor([[0.5, 0.25, 0.9]])
    target = torch.tensor([[True, True, False]])
    expect = np.mean([0.1 * 0.5 - 0.015 * np.log(0.5), 0.2 * 0.25 - 0.015 * np.log(0.25)])
    assert abs(float(confidence_add_loss(d, c, target, 0.015)) - expect) < 1e-6


def test_focal_loss_reduces_to_bce_and_downweights_easy():
    logits = torch.tensor([[3.0, -3.0, 0.2]])
    labels = torch.tensor([[1.0, 0.0, 1.0]])
    mask = torch.ones(1, 3, dtype=torch.bool)
    bce = torch.nn.functional.binary_cross_entropy_with_logits(logits, labels)
    assert torch.allclose(focal_loss(logits, labels, mask, gamma=0.0), bce)
    assert float(focal_loss(logits, labels, mask, gamma=2.0)) < float(bce)
    mask[0, 2] = False
    assert float(focal_loss(logits, labels, mask, 2.0)) < 1e-3


def test_pose_loss_combines_terms():
    B, N, M = 2, 6, 5
    R = torch.eye(3).expand(B, N, 3, 3)
    t = torch.zeros(B, N, 3, requires_grad=True)
    conf = torch.full((B, N), 0.5, requires_grad=True)
    seg = torch.zeros(B, N, requires_grad=True)
    labels = torch.ones(B, N)
    mask = torch.ones(B, N, dtype=torch.bool)
    T_gt = torch.eye(4).repeat(B, 1, 1)
    T_gt[:, 0, 3] = 0.1
    parts = pose_loss(R, t, conf, seg, labels, mask, torch.randn(B, M, 3), T_gt, torch.tensor([False, False]),
                      w1=1.0, w2=2.0)
    assert abs(float(parts.add) - 0.1) < 1e-5
    assert abs(float(parts.total.detach()) - (float(parts.ct) + 2.0 * float(parts.seg))) < 1e-6
    parts.total.backward()
    assert t.grad is not None and float(t.grad[:, :, 0].sum()) < 0  # moving +x lowers the loss


def test_warmup_is_plain_mean_add_without_confidence():
    B, N, M = 1, 4, 6
    R = torch.eye(3).expand(B, N, 3, 3)
    t = torch.zeros(B, N, 3)
    t[0, :, 1] = torch.tensor([0.0, 0.1, 0.2, 0.3])
    conf = torch.full((B, N), 0.3, requires_grad=True)
    mask = torch.ones(B, N, dtype=torch.bool)
    parts = pose_loss(R, t, conf, None, torch.ones(B, N), mask, torch.randn(B, M, 3), torch.eye(4)[None],
                      torch.tensor([False]), warmup=True)
    assert abs(float(parts.ct) - 0.15) < 1e-5
    parts.total.backward()
    assert float(conf.grad.abs().sum()) == 0.0
