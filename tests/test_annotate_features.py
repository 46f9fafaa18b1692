"""Camera motion from matched ORB keypoints (selfpose/annotate/features.py) and its use in
the odometry chain (selfpose/annotate/slam.py: checked steps, relocalisation)."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from selfpose.annotate import slam
from selfpose.annotate.collect import Frame
from selfpose.annotate.features import (
    Keypoints3D,
    feature_agreement,
    feature_motion,
    frame_keypoints,
    match_keypoints,
)
from selfpose.annotate.registration import open3d_single_threaded
from selfpose.config import AnnotateConfig
from selfpose.geometry import (
    axis_angle_to_matrix,
    invert_transform,
    look_at,
    make_transform,
    rotation_angle,
)

CFG = AnnotateConfig()
W, H, F = 320, 240, 260.0
K = np.array([[F, 0, (W - 1) / 2], [0, F, (H - 1) / 2], [0, 0, 1]])


def _texture(seed: int = 0, n: int = 512) -> np.ndarray:
    """(n, n, 3) uint8 blotches of several sizes: ORB finds corners at every scale."""
    rng = np.random.default_rng(seed)
    img = np.zeros((n, n, 3))
    for cells in (8, 32, 128):
        coarse = rng.uniform(0, 255, (cells, cells, 3))
        img += np.kron(coarse, np.ones((n // cells, n // cells, 1))) / 3
    return img.astype(np.uint8)


TEXTURE = _texture()
PLANE_M = 4.0  # the textured floor z = 0 spans [-2, 2] m in x and y


def render_floor(T_world_cam: np.ndarray, frame_id: int) -> Frame:
    """A frame of the textured floor (z = 0 in the world) seen from ``T_world_cam``:
    ray-plane intersections, nearest-texel colour, no noise. Rays that miss it: depth 0."""
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    rays = np.stack([(u - K[0, 2]) / F, (v - K[1, 2]) / F, np.ones_like(u, dtype=float)], -1)
    d_world = rays @ T_world_cam[:3, :3].T
    o = T_world_cam[:3, 3]
    s = -o[2] / np.where(np.abs(d_world[..., 2]) > 1e-9, d_world[..., 2], np.nan)  # metres along the ray (z_cam)
    hit = o[:2] + s[..., None] * d_world[..., :2]
    ok = (s > 0) & np.all(np.abs(hit) < PLANE_M / 2, axis=-1)
    n = TEXTURE.shape[0]
    ij = np.clip(((hit + PLANE_M / 2) / PLANE_M * n).astype(int), 0, n - 1)
    rgb = np.where(ok[..., None], TEXTURE[ij[..., 1].clip(0), ij[..., 0].clip(0)], 0).astype(np.uint8)
    depth = np.where(ok, s, 0.0).astype(np.float32)
    return Frame(frame_id, rgb, depth, K.copy(), None)


def camera(yaw_deg: float, x: float = 0.0) -> np.ndarray:
    """T_world_cam 1.2 m above the floor, looking down at 60 deg, turned by ``yaw_deg``."""
    yaw = np.deg2rad(yaw_deg)
    eye = np.array([x, -0.8, 1.2])
    return look_at(eye, eye + np.array([np.sin(yaw), np.cos(yaw), -1.4]), up=(0.0, 0.0, 1.0))


def _synthetic_keypoints(seed: int, n: int = 120) -> Keypoints3D:
    rng = np.random.default_rng(seed)
    return Keypoints3D(rng.uniform([-1, -1, 1], [1, 1, 3], (n, 3)),
                       rng.integers(0, 256, (n, 32), dtype=np.uint8))


def test_feature_motion_recovers_a_rigid_motion_among_outliers():
    a = _synthetic_keypoints(0)
    T = make_transform(axis_angle_to_matrix([0.1, -0.25, 0.05]), [0.2, -0.1, 0.15])
    pts_b = a.points @ T[:3, :3].T + T[:3, 3]
    rng = np.random.default_rng(1)
    outlier = rng.random(len(pts_b)) < 0.3
    pts_b[outlier] += rng.uniform(-0.5, 0.5, (outlier.sum(), 3))
    b = Keypoints3D(pts_b, a.descriptors[::-1][::-1].copy())
    m = feature_motion(a, b, tolerance_m=0.01, min_inliers=15)
    assert m is not None
    assert np.allclose(m.T_b_a, T, atol=1e-9)
    assert len(m.inliers_a) == int((~outlier).sum())
    assert feature_agreement(m, T) == 1.0
    off = make_transform(T[:3, :3], T[:3, 3] + [0.1, 0, 0])  # 10 cm off: no match stays within 1 cm
    assert feature_agreement(m, off) == 0.0
    assert feature_motion(a, b, tolerance_m=0.01, min_inliers=len(a.points)) is None  # too few agree


def test_match_keypoints_pairs_identical_descriptors_and_empty_frames_give_no_matches():
    a = _synthetic_keypoints(2, n=40)
    order = np.random.default_rng(3).permutation(40)
    b = Keypoints3D(a.points[order] + 1.0, a.descriptors[order])
    P, Q = match_keypoints(a, b)
    assert len(P) == 40 and np.allclose(Q - P, 1.0)
    empty = Keypoints3D(np.zeros((0, 3)), np.zeros((0, 32), np.uint8))
    assert len(match_keypoints(a, empty)[0]) == 0
    assert feature_motion(a, empty, 0.01, 3) is None


def test_frame_keypoints_lift_pixels_with_their_depth():
    f = render_floor(camera(0.0), 0)
    kp = frame_keypoints(f.rgb, f.depth, f.K, 500, 4.0)
    assert len(kp.points) > 100 and kp.descriptors.shape == (len(kp.points), 32)
    # every lifted keypoint lies on the floor (z = 0 in the world)
    world = kp.points @ camera(0.0)[:3, :3].T + camera(0.0)[:3, 3]
    assert np.abs(world[:, 2]).max() < 0.02
    near = frame_keypoints(f.rgb, f.depth, f.K, 500, 1.5)  # farther depth is dropped
    assert len(near.points) < len(kp.points) and near.points[:, 2].max() <= 1.5
    with pytest.raises(ValueError, match="same size"):
        frame_keypoints(f.rgb[:10], f.depth, f.K, 500, 4.0)


def _prepared(frames: list[Frame]) -> dict[int, slam.OdoFrame]:
    return slam.prepare_odometry_frames(frames, CFG, keypoints=True)


def test_checked_odometry_recovers_a_step_its_prior_puts_out_of_reach():
    T0, T1 = camera(0.0), camera(14.0, x=0.12)  # a 14 deg head turn and a 12 cm step
    odf = _prepared([render_floor(T0, 0), render_floor(T1, 1)])
    truth = invert_transform(T0) @ T1  # T_0_1
    wrong = make_transform(axis_angle_to_matrix([0, np.deg2rad(-10), 0]), [-0.1, 0, 0])  # a prior the other way
    with open3d_single_threaded():
        T, _, reason = slam.checked_odometry(odf[1], odf[0], wrong, CFG)
    assert reason == "" and T is not None
    assert np.linalg.norm(T[:3, 3] - truth[:3, 3]) < 0.01
    assert np.rad2deg(rotation_angle(T[:3, :3], truth[:3, :3])) < 0.5
    off = CFG.model_copy(update={"odometry_features": 0})  # without keypoints: the prior's result stands or fails
    odf_plain = slam.prepare_odometry_frames([render_floor(T0, 0), render_floor(T1, 1)], off)
    with open3d_single_threaded():
        T_plain, _, _ = slam.checked_odometry(odf_plain[1], odf_plain[0], wrong, off)
    assert T_plain is None or np.linalg.norm(T_plain[:3, 3] - truth[:3, 3]) > 0.03


def test_a_covered_camera_is_relocalised_when_the_view_comes_back():
    yaws = [0, 2, 4, 6, 8, 10, 10, 10, 10, 34, 36, 38]  # frames 6-8 covered, then a 24 deg jump
    cams = [camera(y, x=0.01 * k) for k, y in enumerate(yaws)]
    frames = [render_floor(T, k) for k, T in enumerate(cams)]
    for k in (6, 7, 8):
        frames[k] = Frame(k, np.zeros_like(frames[k].rgb), np.zeros_like(frames[k].depth), K.copy(), None)
    odf = _prepared(frames)
    with open3d_single_threaded(), ThreadPoolExecutor(1) as pool:
        chain = slam.odometry_chain(list(range(len(frames))), odf, CFG, pool)
    assert sorted(chain.lost) == [6, 7, 8]
    assert all(r.startswith("lost track") for r in chain.lost.values())
    assert chain.tracked == [0, 1, 2, 3, 4, 5, 9, 10, 11]
    for k in chain.tracked:
        truth = invert_transform(cams[0]) @ cams[k]
        assert np.linalg.norm(chain.poses[k][:3, 3] - truth[:3, 3]) < 0.02, k
    no_reloc = CFG.model_copy(update={"relocalise": False, "odometry_features": 0})
    odf_plain = slam.prepare_odometry_frames(frames, no_reloc)
    with open3d_single_threaded(), ThreadPoolExecutor(1) as pool:
        plain = slam.odometry_chain(list(range(len(frames))), odf_plain, no_reloc, pool)
    placed_well = [k for k in plain.tracked if k > 8 and np.linalg.norm(
        plain.poses[k][:3, 3] - (invert_transform(cams[0]) @ cams[k])[:3, 3]) < 0.02]
    assert len(placed_well) < 3  # the chain alone does not bring those frames back right


def test_a_frame_that_returns_to_an_early_view_is_placed_against_a_keyframe():
    yaws = [8 * k for k in range(13)] + [4]  # a 96 deg turn in 8 deg steps, then back to the start
    cams = [camera(y) for y in yaws]
    frames = [render_floor(T, k) for k, T in enumerate(cams)]
    cfg = CFG.model_copy(update={"keyframe_stride": 3, "relocalise_keyframes": 4})
    odf = slam.prepare_odometry_frames(frames, cfg, keypoints=True)
    ids = list(range(len(frames)))
    with open3d_single_threaded(), ThreadPoolExecutor(1) as pool:
        chain = slam.odometry_chain(ids, odf, cfg, pool)
        off = slam.odometry_chain(ids, odf, cfg.model_copy(update={"relocalise": False}), pool)
    assert chain.tracked == ids
    truth = invert_transform(cams[0]) @ cams[13]
    assert np.linalg.norm(chain.poses[13][:3, 3] - truth[:3, 3]) < 0.02
    assert chain.edges[-1][1] in (1, 4, 7, 10)  # its edge is to a keyframe, not to the last two frames
    assert 13 in off.lost  # against the last two frames alone it fails


def test_keypoints_are_used_only_where_odometry_reads_colour():
    assert slam.uses_keypoints(CFG)
    assert not slam.uses_keypoints(CFG.model_copy(update={"odometry_method": "point_to_plane"}))
    assert not slam.uses_keypoints(CFG.model_copy(update={"odometry_features": 0}))
    f = render_floor(camera(0.0), 0)
    grey = slam.prepare_odometry_frames([Frame(0, None, f.depth, K.copy(), None)], CFG, keypoints=True)
    assert grey[0].keypoints is None  # no colour: no keypoints


def test_relocalisation_by_depth_alone_is_vetoed_by_keypoints_that_match_no_motion():
    T0, T1 = camera(0.0), camera(10.0)
    f0, f1 = render_floor(T0, 0), render_floor(T1, 1)
    other = Frame(1, _texture(seed=7)[:H, :W], f1.depth, K.copy(), None)  # the same floor, painted otherwise
    chain = slam.Chain({0: np.eye(4)}, {0: 1.0}, {}, [], [0], np.eye(4))
    odf = slam.prepare_odometry_frames([f0, other], CFG, keypoints=True)
    assert slam.keypoint_rich(odf[0], CFG) and slam.keypoint_rich(odf[1], CFG)
    with open3d_single_threaded():
        assert slam.relocalise_by_rotation(1, chain, odf, CFG) is None  # rich in keypoints, none agree
        odf[1].keypoints = None  # by depth alone a floor lets the frame slide: it is placed
        assert slam.relocalise_by_rotation(1, chain, odf, CFG) is not None
        same = slam.prepare_odometry_frames([f0, f1], CFG, keypoints=True)
        placed = slam.relocalise_by_rotation(1, chain, same, CFG)  # keypoints that agree let it through
    assert placed is not None
    truth = invert_transform(T0) @ T1
    assert np.rad2deg(rotation_angle(placed[1][:3, :3], truth[:3, :3])) < 1.0
