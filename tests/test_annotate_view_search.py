"""Relocalisation by depth alone (selfpose/annotate/view_search.py) and its use by both SLAM
methods: the odometry chain (slam.relocalise_by_rotation) and frame-to-model tracking
(model_track.relocalise), on a ray-traced room seen by a depth-only camera."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from selfpose.annotate import slam
from selfpose.annotate.collect import Frame
from selfpose.annotate.model_track import model_track
from selfpose.annotate.registration import open3d_single_threaded
from selfpose.annotate.view_search import depth_agreement, rotation_starts
from selfpose.config import AnnotateConfig
from selfpose.geometry import invert_transform, look_at, rotation_angle

W, H, F = 320, 240, 260.0
K = np.array([[F, 0, (W - 1) / 2], [0, F, (H - 1) / 2], [0, 0, 1]])
ROOM = (np.array([-1.6, -1.6, 0.0]), np.array([1.6, 1.6, 2.4]))  # seen from inside
BOXES = [(np.array([-1.2, 0.6, 0.0]), np.array([-0.6, 1.2, 0.9])),  # solid blocks on the floor
         (np.array([0.3, 0.8, 0.0]), np.array([1.1, 1.5, 0.5])),
         (np.array([1.0, -0.4, 0.0]), np.array([1.5, 0.2, 1.3])),
         (np.array([-1.5, -0.9, 0.0]), np.array([-1.1, -0.2, 0.7]))]
DEPTH_ONLY = AnnotateConfig(odometry_method="point_to_plane")


def _slabs(o: np.ndarray, d: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (lo - o) / d, (hi - o) / d
    return np.nanmax(np.minimum(t1, t2), axis=-1), np.nanmin(np.maximum(t1, t2), axis=-1)


def render_room(T_world_cam: np.ndarray, frame_id: int) -> Frame:
    """A depth-only frame ((H, W) float32 metres, no colour) of a 3.2 x 3.2 x 2.4 m room with four
    blocks on its floor, ray-traced from ``T_world_cam``; no noise."""
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    rays = np.stack([(u - K[0, 2]) / F, (v - K[1, 2]) / F, np.ones_like(u, dtype=float)], -1)
    d = rays @ T_world_cam[:3, :3].T  # z_cam = 1 along each ray: t is the depth
    o = T_world_cam[:3, 3]
    t = _slabs(o, d, *ROOM)[1]  # leaving the room: its walls, floor or ceiling
    for lo, hi in BOXES:
        near, far = _slabs(o, d, lo, hi)
        t = np.where((near > 0) & (near < far) & (near < t), near, t)
    return Frame(frame_id, None, t.astype(np.float32), K.copy(), None)


def camera(yaw_deg: float, x: float = 0.0) -> np.ndarray:
    """T_world_cam at head height near the room's middle, looking along +y turned by ``yaw_deg``, 20 deg down."""
    yaw = np.deg2rad(yaw_deg)
    eye = np.array([x, -1.0, 1.5])
    return look_at(eye, eye + np.array([np.sin(yaw), np.cos(yaw), -0.36]), up=(0.0, 0.0, 1.0))


def covered_turn(yaws: list[float]) -> tuple[list[np.ndarray], list[Frame]]:
    """Camera poses (1 cm a frame along x, 6 cm more after the cover) and their frames, the
    three frames before the last three covered (no depth)."""
    n = len(yaws)
    cams = [camera(y, x=0.01 * min(k, n - 7) + (0.06 if k >= n - 3 else 0.0)) for k, y in enumerate(yaws)]
    frames = [render_room(T, k) for k, T in enumerate(cams)]
    for k in range(n - 6, n - 3):
        frames[k] = Frame(k, None, np.zeros_like(frames[k].depth), K.copy(), None)
    return cams, frames


def _errors(T: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    return float(np.linalg.norm(T[:3, 3] - truth[:3, 3])), float(np.rad2deg(rotation_angle(T[:3, :3], truth[:3, :3])))


def test_rotation_starts_are_the_grid_nearest_first_without_the_identity():
    starts = rotation_starts((20.0, 10.0), 10.0)
    assert len(starts) == 5 * 3 - 1
    angles = [np.rad2deg(rotation_angle(np.eye(3), T[:3, :3])) for T in starts]
    assert angles == sorted(angles) and angles[0] == pytest.approx(10.0) and angles[-1] > 20.0
    assert all(np.allclose(T[:3, 3], 0) for T in starts)
    assert rotation_starts((5.0, 0.0), 10.0) == []
    with pytest.raises(ValueError):
        rotation_starts((-1.0, 0.0), 10.0)
    with pytest.raises(ValueError):
        rotation_starts((10.0, 10.0), 0.0)


def test_depth_agreement_is_full_at_the_true_pose_and_falls_when_it_is_off():
    T0, T1 = camera(0.0), camera(8.0, x=0.05)
    f0, f1 = render_room(T0, 0), render_room(T1, 1)
    truth = invert_transform(T0) @ T1
    cov, agree = depth_agreement(f1.depth, K, f0.depth, K, truth, 0.02)
    assert cov > 0.8 and agree > 0.97
    off = truth.copy()
    off[:3, 3] += [0.0, 0.0, 0.15]
    assert depth_agreement(f1.depth, K, f0.depth, K, off, 0.02)[1] < 0.5
    assert depth_agreement(np.zeros_like(f1.depth), K, f0.depth, K, truth, 0.02) == (0.0, 0.0)


def test_a_depth_only_chain_relocalises_a_turned_camera_after_it_was_covered():
    cams, frames = covered_turn([0, 3, 6, 9, 12, 12, 12, 12, 36, 38, 40])  # back 24 deg on
    ids = list(range(len(frames)))
    odf = slam.prepare_odometry_frames(frames, DEPTH_ONLY)
    off = DEPTH_ONLY.model_copy(update={"relocalise_search_deg": (0.0, 0.0)})
    with open3d_single_threaded(), ThreadPoolExecutor(1) as pool:
        chain = slam.odometry_chain(ids, odf, DEPTH_ONLY, pool)
        plain = slam.odometry_chain(ids, odf, off, pool)
    assert sorted(chain.lost) == [5, 6, 7]
    for k in chain.tracked:
        dt, dr = _errors(chain.poses[k], invert_transform(cams[0]) @ cams[k])
        assert dt < 0.02 and dr < 1.0, (k, dt, dr)
    assert chain.edges[[e[0] for e in chain.edges].index(8)][1] == 4  # placed against the last frame before
    assert 8 in plain.lost or _errors(plain.poses[8], invert_transform(cams[0]) @ cams[8])[0] > 0.02


def test_frame_to_model_tracking_relocalises_a_turned_camera_after_it_was_covered():
    cams, frames = covered_turn([0, 4, 8, 12, 16, 20, 20, 20, 20, 44, 46, 48])  # back 24 deg on
    # the model has seen a 20 deg arc: less than half of the new view is on it
    cfg = DEPTH_ONLY.model_copy(update={"slam_method": "model", "relocalise_min_coverage": 0.4})
    track = model_track(frames, cfg)
    off = model_track(frames, cfg.model_copy(update={"relocalise_search_deg": (0.0, 0.0)}))
    assert sorted(track.lost) == [6, 7, 8]
    P = track.T_world_cam
    for k in (9, 10, 11):  # placed right relative to the last frame before the cover
        dt, dr = _errors(invert_transform(P[5]) @ P[k], invert_transform(cams[5]) @ cams[k])
        assert dt < 0.02 and dr < 1.0, (k, dt, dr)
    assert 9 in off.lost


def test_loop_closures_are_sought_across_lost_frames(monkeypatch):
    """Keyframes apart in capture order are loop-closure candidates even when the frames
    between them were lost, so a relocalised piece is tied to the frames before the gap by
    more than its one relocalisation edge."""
    cams, frames = covered_turn([0, 2, 4, 6, 8, 10, 12, 12, 12, 12, 16, 18, 20])
    cfg = DEPTH_ONLY.model_copy(update={"loop_closure_stride": 2, "loop_closure_min_gap": 6, "workers": 1})
    seen: list[tuple[int, int]] = []
    optimise = slam.optimise_pose_graph

    def spy(tracked, poses, edges):
        seen.extend((a, b) for a, b, _, _, uncertain in edges if uncertain)
        return optimise(tracked, poses, edges)

    monkeypatch.setattr(slam, "optimise_pose_graph", spy)
    track = slam.slam_track(frames, cfg)
    assert sorted(track.lost) == [7, 8, 9]
    # keyframes (every 2nd tracked frame) 0, 2, 4, 6 | 11: 4 and 11 are 4 tracked frames apart
    # (< 6) but 7 frames apart in capture order
    assert (11, 4) in seen, seen
    for k in (10, 11, 12):
        dt, dr = _errors(invert_transform(track.T_world_cam[0]) @ track.T_world_cam[k], invert_transform(cams[0]) @ cams[k])
        assert dt < 0.02 and dr < 1.0, (k, dt, dr)


def test_a_loop_closure_whose_depth_disagrees_is_not_kept(monkeypatch):
    """A loop closure where odometry settled on a wrong motion (here: its result moved 12 cm along the view)
    is dropped by the depth check; the same closure at the right motion is kept."""
    T0, T1 = camera(0.0), camera(10.0, x=0.08)
    odf = slam.prepare_odometry_frames([render_room(T0, 0), render_room(T1, 1)], DEPTH_ONLY)
    truth = invert_transform(T0) @ T1
    with open3d_single_threaded():
        kept = slam.loop_closure(odf[1], odf[0], truth, DEPTH_ONLY)
    assert kept is not None and _errors(kept[0], truth)[0] < 0.01
    odometry = slam.odometry

    def settles_off(src, dst, init, cfg, **kw):
        T, fit, info, reason = odometry(src, dst, init, cfg, **kw)
        wrong = T.copy()
        wrong[:3, 3] += [0.0, 0.0, 0.12]
        return wrong, fit, info, reason

    monkeypatch.setattr(slam, "odometry", settles_off)
    with open3d_single_threaded():
        assert slam.loop_closure(odf[1], odf[0], truth, DEPTH_ONLY) is None
        assert slam.loop_closure(odf[1], odf[0], truth,
                                 DEPTH_ONLY.model_copy(update={"loop_closure_min_agreement": 0.0})) is not None
