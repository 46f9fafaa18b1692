"""Shapes, gradients and invariances of the learned models' building blocks."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from selfpose.config import DetectorConfig, PoseModelConfig
from selfpose.geometry import axis_angle_to_matrix, quaternion_to_matrix
from selfpose.pose.cnn import RGBFeatureNet
from selfpose.pose.densefusion import DenseFusionNet
from selfpose.pose.detector import Detector, box_iou_xyxy, nms
from selfpose.pose.layers import (
    PointNorm,
    axis_angle_to_rotation,
    compose_pose,
    invert_pose,
    knn,
    masked_max,
    perturb_poses,
    quaternion_to_rotation,
    sample_pixel_features,
)
from selfpose.pose.posecnn import (
    CorrespondenceRefiner,
    PoseCNN6D,
    PoseRefiner,
    select_pose,
    weighted_kabsch,
    weighted_point_to_plane,
)
from selfpose.pose.randla import (
    AttentivePooling,
    DilatedResidualBlock,
    LocalSpatialEncoding,
    RandLANet,
    decimate,
)

torch.set_num_threads(1)
SMALL = PoseModelConfig(crop_size=32, max_points=64, randla_dims=(8, 16), knn=6, rgb_channels=8,
                        rgb_widths=(8, 8, 16), fusion_dims=(32, 16), refine_dims=(16, 32), baseline_points=48)


def _grads_ok(module: torch.nn.Module) -> None:
    grads = [p.grad for p in module.parameters() if p.requires_grad]
    assert grads and all(g is not None and torch.isfinite(g).all() for g in grads)
    assert any(float(g.abs().sum()) > 0 for g in grads)


def test_knn_matches_brute_force_and_skips_padding():
    g = torch.Generator().manual_seed(0)
    x = torch.rand(2, 50, 3, generator=g)
    mask = torch.ones(2, 50, dtype=torch.bool)
    mask[1, 30:] = False
    idx, dist = knn(x, x, 5, mask)
    d = torch.cdist(x[0], x[0])
    assert torch.equal(idx[0], d.topk(5, largest=False).indices)
    assert bool((idx[1] < 30).all())
    assert torch.allclose(dist[0, :, 0], torch.zeros(50), atol=2e-3)  # cdist uses the matmul form


def test_point_norm_and_masked_max_ignore_other_points():
    n = PointNorm(8)
    x = torch.randn(1, 10, 8)
    y = torch.cat([x, torch.randn(1, 5, 8) * 100], 1)
    assert torch.allclose(n(x), n(y)[:, :10], atol=1e-6)
    m = torch.tensor([[True, False, True]])
    v = torch.tensor([[[1.0], [9.0], [2.0]]])
    assert float(masked_max(v, m[..., None], 1)) == 2.0


def test_quaternion_to_rotation_matches_geometry():
    q = torch.randn(20, 4, dtype=torch.float64)
    R = quaternion_to_rotation(q)
    for i in range(20):
        qn = (q[i] / q[i].norm()).numpy()
        np.testing.assert_allclose(R[i].numpy(), quaternion_to_matrix(qn), atol=1e-9)
    assert torch.allclose(R @ R.transpose(-1, -2), torch.eye(3, dtype=torch.float64).expand(20, 3, 3), atol=1e-9)


def test_rgb_cnn_shape_and_gradients():
    net = RGBFeatureNet(8, (8, 8, 16))
    out = net(torch.rand(2, 3, 32, 32))
    assert out.shape == (2, 8, 16, 16)
    out.square().mean().backward()
    _grads_ok(net)
    pix = torch.tensor([[[0, 0], [15, 15]]]).expand(2, 2, 2)
    f = sample_pixel_features(out, pix)
    assert f.shape == (2, 2, 8) and torch.allclose(f[0, 1], out[0, :, 15, 15])


def test_randla_blocks_shapes_and_gradients():
    xyz, feats = torch.randn(2, 40, 3), torch.randn(2, 40, 4)
    idx, _ = knn(xyz, xyz, 6)
    assert LocalSpatialEncoding(4)(xyz, feats, idx).shape == (2, 40, 6, 8)
    assert AttentivePooling(8, 5)(torch.randn(2, 40, 6, 8)).shape == (2, 40, 5)
    blk = DilatedResidualBlock(4, 8)
    out = blk(xyz, feats, idx)
    assert out.shape == (2, 40, 16)
    out.sum().backward()
    _grads_ok(blk)


def test_randla_output_of_a_crop_does_not_depend_on_its_batch_mates():
    """A 37-point crop alone gives the same features as when batched beside a 64-point crop
    (padded to 64), whatever the padding holds."""
    torch.manual_seed(0)
    net = RandLANet(3, (8, 16, 16), k=6, decimation=4, out_dim=10).eval()
    a = torch.randn(1, 37, 3)
    alone = net(a, a, torch.ones(1, 37, dtype=torch.bool))
    assert alone.shape == (1, 37, 10)
    other = torch.randn(1, 64, 3)
    both = torch.cat([torch.cat([a, torch.zeros(1, 27, 3)], 1), other])
    mask = torch.ones(2, 64, dtype=torch.bool)
    mask[0, 37:] = False
    out = net(both, both, mask)
    assert out.shape == (2, 64, 10) and torch.isfinite(out).all()
    assert torch.allclose(out[0, :37], alone[0], atol=1e-5)
    assert torch.allclose(out[1:], net(other, other, torch.ones(1, 64, dtype=torch.bool)), atol=1e-5)
    # padding must not leak: changing padded values does not change the short crop's output
    both2 = both.clone()
    both2[0, 37:] = 50.0
    assert torch.allclose(net(both2, both2, mask)[0, :37], alone[0], atol=1e-5)


def test_decimate_keeps_each_samples_own_share():
    xyz = torch.arange(2 * 10 * 3, dtype=torch.float32).reshape(2, 10, 3)
    mask = torch.zeros(2, 10, dtype=torch.bool)
    mask[0, :9], mask[1, :3] = True, True
    x, m, f = decimate(xyz, mask, xyz[..., :1], 4)
    assert x.shape == (2, 3, 3) and f.shape == (2, 3, 1)  # ceil(9/4) = 3 slots
    assert m.tolist() == [[True, True, True], [True, False, False]]  # ceil(3/4) = 1 for the short one
    assert torch.equal(x, xyz[:, :3])
    with pytest.raises(ValueError):
        decimate(xyz, mask, xyz, 0)


def _pose_batch(n_points: int = 64, B: int = 2) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(1)
    pts = torch.randn(B, n_points, 3, generator=g) * 0.1 + torch.tensor([0, 0, 1.0])
    mask = torch.ones(B, n_points, dtype=torch.bool)
    mask[-1, n_points // 2 :] = False
    return {"rgb": torch.rand(B, 3, 32, 32, generator=g), "points": pts,
            "pix": torch.randint(0, 32, (B, n_points, 2), generator=g), "mask": mask,
            "obj_index": torch.tensor([0, 1][:B])}


@pytest.mark.parametrize("cls", [PoseCNN6D, DenseFusionNet])
def test_pose_nets_shapes_and_gradients(cls):
    net = cls(SMALL, n_objects=2)
    b = _pose_batch()
    out = net(b["rgb"], b["points"], b["pix"], b["mask"], b["obj_index"])
    assert out.R.shape == (2, 64, 3, 3) and out.t.shape == (2, 64, 3) and out.conf.shape == (2, 64)
    assert (out.seg_logit is not None) == (cls is PoseCNN6D)
    assert torch.allclose(torch.det(out.R), torch.ones(2, 64), atol=1e-4)
    assert bool(((out.conf > 0) & (out.conf < 1)).all())
    loss = out.t.square().mean() + out.R.sum() + out.conf.mean() + (out.seg_logit.mean() if out.seg_logit is not None else 0)
    loss.backward()
    _grads_ok(net)
    T, conf, target = select_pose(out, b["mask"])
    assert T.shape == (2, 4, 4) and conf.shape == (2,) and target.shape == (2, 64)
    assert not bool(target[1, 32:].any())


def test_refiner_shapes_gradients_and_composition():
    ref = PoseRefiner(8, (16, 32), n_objects=2)
    b = _pose_batch()
    T0 = torch.eye(4).repeat(2, 1, 1)
    T0[:, 2, 3] = 1.0
    Ts = ref.iterate(b["points"], torch.randn(2, 64, 8), b["mask"], T0, b["obj_index"], 2)
    assert len(Ts) == 2 and Ts[-1].shape == (2, 4, 4)
    # initialised near identity: the first step barely moves the estimate
    assert torch.allclose(Ts[0], T0, atol=0.05)
    Ts[-1].sum().backward()
    _grads_ok(ref)


def _box_surface(n: int, size=(0.3, 0.2, 0.1), seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """(n, 3) points on a cuboid's faces (object frame, m) and their (n, 3) unit normals."""
    g = torch.Generator().manual_seed(seed)
    half = torch.tensor(size) / 2
    axis = torch.randint(0, 3, (n,), generator=g)
    sign = torch.randint(0, 2, (n,), generator=g) * 2.0 - 1
    pts = (torch.rand(n, 3, generator=g) * 2 - 1) * half
    pts[torch.arange(n), axis] = sign * half[axis]
    nrm = torch.zeros(n, 3)
    nrm[torch.arange(n), axis] = sign
    return pts, nrm


@pytest.mark.parametrize("solver", ["point_to_plane", "point_to_point"])
def test_correspondence_refiner_starts_as_an_icp_step_and_has_gradients(solver):
    ref = CorrespondenceRefiner(8, (16, 32), n_objects=1, n_model_points=4000, solver=solver)
    q, n = _box_surface(4000)
    ref.set_model(0, q, n)
    T_true = torch.eye(4)[None].clone()
    T_true[0, :3, 3] = torch.tensor([0.05, -0.02, 1.2])
    obs, _ = _box_surface(300, seed=1)
    obs = obs[obs[:, 2] < 0.0499]  # the faces a camera at -z sees ... and the side faces
    points = (obs + T_true[0, :3, 3])[None]
    target = torch.ones(1, len(obs), dtype=torch.bool)
    colour = torch.zeros(1, len(obs), 8)
    T0 = T_true.clone()
    T0[0, :3, 3] += torch.tensor([0.004, -0.003, 0.006])  # 7.8 mm off
    T1, model_xyz = ref.step(points, colour, target, T0, torch.tensor([0]))
    assert model_xyz.shape == (1, len(obs), 3)
    err = lambda T: float((T[0, :3, 3] - T_true[0, :3, 3]).detach().norm())  # noqa: E731
    assert err(T1) < 0.8 * err(T0)  # untrained (c = 0, equal weights): one point-to-plane ICP step
    Ts = ref.iterate(points, colour, target, T0, torch.tensor([0]), 2)
    assert err(Ts[-1]) < err(T1)
    (Ts[-1][:, :3, 3].sum() + Ts[-1][:, :3, :3].sum()).backward()
    _grads_ok(ref)
    assert "model_xyz" in ref.state_dict()  # the surface travels with the checkpoint


@settings(max_examples=25, deadline=None)
@given(st.lists(st.floats(-3, 3), min_size=3, max_size=3), st.lists(st.floats(-1, 1), min_size=3, max_size=3),
       st.integers(0, 2**16))
def test_weighted_kabsch_recovers_a_rigid_transform(rotvec, t, seed):
    g = torch.Generator().manual_seed(seed)
    R = torch.as_tensor(axis_angle_to_matrix(rotvec), dtype=torch.float64)
    src = torch.randn(1, 40, 3, generator=g, dtype=torch.float64)
    dst = src @ R.T + torch.tensor(t, dtype=torch.float64)
    w = torch.rand(1, 40, generator=g, dtype=torch.float64) + 0.1
    outlier = dst.clone()
    outlier[0, :5] += 5.0  # points of zero weight do not count
    w[0, :5] = 0.0
    T = weighted_kabsch(src, outlier, w)[0]
    assert torch.allclose(T[:3, :3], R, atol=1e-6)
    assert torch.allclose(T[:3, 3], torch.tensor(t, dtype=torch.float64), atol=1e-6)


@settings(max_examples=25, deadline=None)
@given(st.lists(st.floats(-3, 3), min_size=3, max_size=3))
def test_axis_angle_to_rotation_matches_rodrigues_and_inverts(rotvec):
    w = torch.tensor([rotvec], dtype=torch.float64)
    R = axis_angle_to_rotation(w)[0]
    assert torch.allclose(R, torch.as_tensor(axis_angle_to_matrix(rotvec), dtype=torch.float64), atol=1e-9)
    T = compose_pose(R[None], torch.tensor([[0.1, -0.2, 0.3]], dtype=torch.float64))
    assert torch.allclose(invert_pose(T) @ T, torch.eye(4, dtype=torch.float64)[None], atol=1e-12)


def test_axis_angle_to_rotation_is_smooth_through_zero():
    w = torch.zeros(1, 3, dtype=torch.float64, requires_grad=True)
    R = axis_angle_to_rotation(w)
    assert torch.equal(R[0].detach(), torch.eye(3, dtype=torch.float64))
    R[0, 0, 1].backward()  # dR/dw at 0 is the skew matrix: d R01 / d w_z = -1
    assert torch.allclose(w.grad, torch.tensor([[0.0, 0.0, -1.0]], dtype=torch.float64))


@settings(max_examples=25, deadline=None)
@given(st.lists(st.floats(-0.3, 0.3), min_size=3, max_size=3), st.lists(st.floats(-0.05, 0.05), min_size=3, max_size=3),
       st.integers(0, 2**16))
def test_point_to_plane_steps_converge_to_the_rigid_transform(rotvec, t, seed):
    """Gauss-Newton point-to-plane on points of a box surface (planes that fix all 6 degrees of
    freedom): a few steps recover the motion; zero-weight outliers do not count."""
    q, n = _box_surface(400, seed=seed % 1000)
    q, n = q.double()[None], n.double()[None]
    R = torch.as_tensor(axis_angle_to_matrix(rotvec), dtype=torch.float64)
    T_true = compose_pose(R[None], torch.tensor([t], dtype=torch.float64))
    src = (q[0] - T_true[0, :3, 3]) @ R  # src = T_true^-1 q: the box surface moved away
    src = src[None].clone()
    w = torch.ones(1, 400, dtype=torch.float64)
    dst = q.clone()
    dst[0, :20] += 0.5  # outliers, weight 0
    w[0, :20] = 0.0
    T = torch.eye(4, dtype=torch.float64)[None]
    for _ in range(6):  # correspondences known (same index), as when the nearest points are right
        p = src @ T[0, :3, :3].T + T[0, :3, 3]
        T = weighted_point_to_plane(p, dst, n, w) @ T
    assert torch.allclose(T, T_true, atol=1e-6)


def test_point_to_plane_leaves_unconstrained_motion_at_zero():
    """Points on one plane fix only 3 degrees of freedom: sliding along it and turning about its
    normal stay (damped) zero, the gap along the normal is closed in one step."""
    g = torch.Generator().manual_seed(0)
    src = torch.cat([torch.rand(1, 100, 2, generator=g, dtype=torch.float64) - 0.5,
                     torch.zeros(1, 100, 1, dtype=torch.float64)], dim=-1)
    n = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64).expand(1, 100, 3)
    dst = src.clone()
    dst[..., 2] += 0.01
    T = weighted_point_to_plane(src, dst, n, torch.ones(1, 100, dtype=torch.float64))[0]
    assert torch.allclose(T[:3, :3], torch.eye(3, dtype=torch.float64), atol=1e-9)
    assert torch.allclose(T[:3, 3], torch.tensor([0.0, 0.0, 0.01], dtype=torch.float64), atol=1e-9)


def test_perturbed_poses_stay_within_the_angle_and_are_rigid():
    g = torch.Generator().manual_seed(0)
    T = torch.eye(4, dtype=torch.float64).repeat(500, 1, 1)
    T[:, 2, 3] = 1.0
    P = perturb_poses(T, 6.0, 0.01, generator=g)
    R = P[:, :3, :3]
    assert torch.allclose(R @ R.transpose(1, 2), torch.eye(3, dtype=torch.float64).expand(500, 3, 3), atol=1e-9)
    angle = torch.rad2deg(torch.arccos(((R.diagonal(dim1=1, dim2=2).sum(-1) - 1) / 2).clamp(-1, 1)))
    assert float(angle.max()) <= 6.0 + 1e-6 and float(angle.max()) > 5.0
    dt = P[:, :3, 3] - T[:, :3, 3]
    assert abs(float(dt.std()) - 0.01) < 0.002 and torch.equal(P[:, 3], T[:, 3])


def test_detector_shapes_gradients_and_nms():
    det = Detector(DetectorConfig(widths=(8, 8, 16, 16)), [1, 5])
    out = det(torch.rand(2, 3, 64, 96))
    assert out[8].shape == (2, 7, 8, 12) and out[16].shape == (2, 7, 4, 6)
    (out[8].sum() + out[16].sum()).backward()
    _grads_ok(det)
    boxes = torch.tensor([[0, 0, 10, 10], [1, 1, 11, 11], [50, 50, 60, 60]], dtype=torch.float32)
    keep = nms(boxes, torch.tensor([0.9, 0.8, 0.7]), 0.5)
    assert keep.tolist() == [0, 2]
    assert float(box_iou_xyxy(boxes[:1], boxes[:1])) == pytest.approx(1.0)


def test_top_k_vote_averages_the_most_confident_target_points():
    from selfpose.geometry import axis_angle_to_matrix
    from selfpose.pose.posecnn import PointPoseOutput

    g = torch.Generator().manual_seed(0)
    B, N = 2, 50
    R0 = torch.as_tensor(axis_angle_to_matrix([0.3, -0.2, 0.5]), dtype=torch.float32)
    noise = [torch.as_tensor(axis_angle_to_matrix(v), dtype=torch.float32)
             for v in (0.05 * torch.randn(B * N, 3, generator=g)).tolist()]
    R = (torch.stack(noise) @ R0).reshape(B, N, 3, 3)
    t = torch.tensor([0.1, -0.2, 1.5]) + 0.02 * torch.randn(B, N, 3, generator=g)
    conf = torch.rand(B, N, generator=g) * 0.5 + 0.25
    seg = torch.full((B, N), 5.0)
    seg[:, :10] = -5.0  # background points: never voted,
    R[:, :10] = torch.eye(3)  # however confident and wrong
    conf[:, :10] = 0.99
    out = PointPoseOutput(R, t, conf, seg, torch.zeros(B, N, 1))
    mask = torch.ones(B, N, dtype=torch.bool)
    T1, c1, _ = select_pose(out, mask, top_k=1)
    Tk, ck, target = select_pose(out, mask, top_k=32)
    assert not bool(target[:, :10].any())
    assert torch.allclose(c1, ck)
    assert torch.allclose(Tk[:, :3, :3] @ Tk[:, :3, :3].transpose(1, 2), torch.eye(3).expand(B, 3, 3), atol=1e-5)
    assert torch.allclose(torch.det(Tk[:, :3, :3]), torch.ones(B), atol=1e-5)
    err = lambda T: (T[:, :3, 3] - torch.tensor([0.1, -0.2, 1.5])).norm(dim=1)  # noqa: E731
    assert bool((err(Tk) < 0.01).all())
    assert float(err(Tk).mean()) < float(err(T1).mean())
    rot_err = lambda T: (T[:, :3, :3] - R0).norm(dim=(1, 2))  # noqa: E731
    assert bool((rot_err(Tk) < 0.05).all())


def test_nearest_model_point_is_the_brute_force_nearest_and_follows_the_model_buffer():
    """The k-d tree search gives exactly the brute-force nearest model point, per object,
    also after the model buffer changes (set_model, load_state_dict); NaN is searched at the origin."""
    g = torch.Generator().manual_seed(0)
    ref = CorrespondenceRefiner(8, (16, 32), n_objects=2, n_model_points=500)
    for i in range(2):
        ref.set_model(i, torch.randn(500, 3, generator=g) * 0.2, torch.nn.functional.normalize(torch.randn(500, 3), dim=1))
    p = torch.randn(3, 64, 3, generator=g) * 0.25
    oi = torch.tensor([0, 1, 0])
    assert torch.equal(ref.nearest_model_point(p, oi), torch.cdist(p, ref.model_xyz[oi]).argmin(-1))
    ref.set_model(0, torch.randn(500, 3, generator=g), torch.nn.functional.normalize(torch.randn(500, 3), dim=1))
    assert torch.equal(ref.nearest_model_point(p, oi), torch.cdist(p, ref.model_xyz[oi]).argmin(-1))
    other = CorrespondenceRefiner(8, (16, 32), n_objects=2, n_model_points=500)
    other.nearest_model_point(p, oi)  # trees built for the zero buffers, then the weights are loaded
    other.load_state_dict(ref.state_dict())
    assert torch.equal(other.nearest_model_point(p, oi), torch.cdist(p, ref.model_xyz[oi]).argmin(-1))
    p[1, 5] = float("nan")  # searched at the origin: a valid index
    assert int(ref.nearest_model_point(p, oi)[1, 5]) == int(ref.model_xyz[1].norm(dim=-1).argmin())


def test_refiner_perturbations_are_sized_to_each_objects_diameter():
    from selfpose.config import ROBOT_DIAMETER_M, TrainConfig, config_from_dict
    from selfpose.errors import InputError
    from selfpose.pose.train import refine_perturbations_m

    sigma = refine_perturbations_m(TrainConfig(), [ROBOT_DIAMETER_M, 0.05])
    assert sigma.tolist() == [0.008, pytest.approx(0.008 * 0.05 / ROBOT_DIAMETER_M, abs=1e-9)]  # robot: its former 8 mm
    assert refine_perturbations_m(TrainConfig(refine_perturb_m=0.01), [ROBOT_DIAMETER_M, 0.05]).tolist() == [0.01, 0.01]
    with pytest.raises(InputError, match="refine_perturb and refine_perturb_m both set"):
        config_from_dict({"pose": {"train": {"refine_perturb": 0.01, "refine_perturb_m": 0.01}}})
    # one batch of robot and 5 cm crops (obj_index 0, 1): each gets its own spread, as _refine_step draws it
    obj_index = torch.arange(1000) % 2
    T = torch.eye(4, dtype=torch.float64).repeat(1000, 1, 1)
    P = perturb_poses(T, 0.0, sigma[obj_index], generator=torch.Generator().manual_seed(0))
    dt = P[:, :3, 3]
    assert abs(float(dt[obj_index == 0].std()) - 0.008) < 0.0008
    assert abs(float(dt[obj_index == 1].std()) - 0.0005) < 0.00005  # 1 % of 5 cm, not the robot's 8 mm


def _seen_box_with_a_table(T_true: torch.Tensor, table_z_offset: float = 0.12) -> tuple[torch.Tensor, torch.Tensor]:
    """Camera-frame points (1, N, 3): the faces of a 0.3 x 0.2 x 0.1 m box at T_true that a
    camera at -z sees, plus a 0.5 m square of 'table' points ``table_z_offset`` behind its
    centre, all kept as target (a segmentation that let the support surface through)."""
    obs, _ = _box_surface(600, seed=1)
    obs = obs[obs[:, 2] < 0.0499]
    g = torch.Generator().manual_seed(2)
    table = torch.cat([(torch.rand(400, 2, generator=g) - 0.5) * 0.5, torch.full((400, 1), table_z_offset)], 1)
    points = torch.cat([obs, table]) + T_true[0, :3, 3]
    return points[None], torch.ones(1, len(points), dtype=torch.bool)


def test_the_refiners_gate_leaves_out_target_points_off_the_model():
    """Plain ICP steps (untrained: equal weights) on a box whose target includes a table:
    with a gate of 0.1 diameters the table points drop out and the steps reach the box;
    without one they pull it off."""
    T_true = torch.eye(4)[None].clone()
    T_true[0, :3, 3] = torch.tensor([0.05, -0.02, 1.2])
    points, target = _seen_box_with_a_table(T_true)
    T0 = T_true.clone()
    T0[0, :3, 3] += torch.tensor([0.004, -0.003, 0.006])
    err = {}
    for gate in (None, 0.1):
        ref = CorrespondenceRefiner(8, (16, 32), n_objects=1, n_model_points=4000, gate=gate)
        ref.set_model(0, *_box_surface(4000))
        with torch.no_grad():
            T = ref.iterate(points, torch.zeros(1, points.shape[1], 8), target, T0, torch.tensor([0]), 6)[-1]
        err[gate] = float((T[0, :3, 3] - T_true[0, :3, 3]).norm())
    assert err[0.1] < 0.001
    assert err[None] > 0.005


def test_the_refiners_gate_widens_to_keep_the_points_of_an_estimate_far_off():
    T_true = torch.eye(4)[None].clone()
    T_true[0, :3, 3] = torch.tensor([0.0, 0.0, 1.0])
    points, target = _seen_box_with_a_table(T_true)
    far = T_true.clone()
    far[0, :3, 3] += torch.tensor([0.0, 0.0, 0.5])  # every point over 0.1 diameters from the model
    gated = CorrespondenceRefiner(8, (16, 32), n_objects=1, n_model_points=4000, gate=0.1)
    plain = CorrespondenceRefiner(8, (16, 32), n_objects=1, n_model_points=4000)
    for r in (gated, plain):
        r.set_model(0, *_box_surface(4000))
    colour = torch.zeros(1, points.shape[1], 8)
    with torch.no_grad():
        assert torch.equal(gated(points, colour, target, far, torch.tensor([0])),
                           plain(points, colour, target, far, torch.tensor([0])))
    with pytest.raises(ValueError, match="gate must be positive"):
        CorrespondenceRefiner(8, (16, 32), n_objects=1, n_model_points=16, gate=0.0)


def test_the_refiners_diameters_come_from_its_surface_samples_and_follow_the_buffer():
    ref = CorrespondenceRefiner(8, (16, 32), n_objects=2, n_model_points=4000)
    ref.set_model(0, *_box_surface(4000))
    d = ref.diameters_m()
    assert float(d[0]) == pytest.approx(float(np.linalg.norm([0.3, 0.2, 0.1])), rel=0.03)
    assert float(d[1]) == 0.0  # unset
    ref.set_model(1, *_box_surface(4000, size=(0.05, 0.04, 0.03)))
    assert float(ref.diameters_m()[1]) == pytest.approx(float(np.linalg.norm([0.05, 0.04, 0.03])), rel=0.03)
