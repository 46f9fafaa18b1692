"""Camera paths: head-mounted walk, random training views, device drift."""

from __future__ import annotations

import numpy as np

from selfpose.config import SimTrainConfig, StageConfig
from selfpose.geometry import invert_transform, rotation_angle
from selfpose.sim.trajectory import device_poses, head_mounted_trajectory, random_training_cameras

TARGET = np.array([0.3, -0.2, 0.125])


def _look_angle_deg(T: np.ndarray, target: np.ndarray) -> float:
    d = target - T[:3, 3]
    return float(np.degrees(np.arccos(np.clip(T[:3, 2] @ d / np.linalg.norm(d), -1, 1))))


def test_head_mounted_walk_stays_in_range_and_looks_at_target() -> None:
    st = StageConfig(name="s", n_frames=200, seed=4, radius_m=(0.9, 2.2), height_m=(1.2, 1.7), arc_deg=300)
    poses = head_mounted_trajectory(st, TARGET)
    assert len(poses) == 200
    eyes = np.stack([T[:3, 3] for T in poses])
    horiz = np.linalg.norm(eyes[:, :2] - TARGET[:2], axis=1)
    assert horiz.min() >= 0.9 - 0.02 and horiz.max() <= 2.2 + 0.02
    assert eyes[:, 2].min() >= 1.2 - st.head_bob_m - 1e-9 and eyes[:, 2].max() <= 1.7 + st.head_bob_m + 1e-9
    assert max(_look_angle_deg(T, TARGET) for T in poses) < 4 * st.look_jitter_deg
    # The walk covers about arc_deg of azimuth, smoothly.
    az = np.unwrap(np.arctan2(eyes[:, 1] - TARGET[1], eyes[:, 0] - TARGET[0]))
    assert abs(abs(az[-1] - az[0]) - np.deg2rad(300)) < np.deg2rad(5)
    assert np.linalg.norm(np.diff(eyes, axis=0), axis=1).max() < 0.1
    # Head bob: vertical motion at the step frequency, not flat.
    assert np.std(np.diff(eyes[:, 2])) > 1e-3
    for T in poses:
        np.testing.assert_allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-9)
        assert T[2, 1] < 0  # image y (down) points roughly down in the world: upright camera


def test_training_cameras_distance_and_elevation() -> None:
    cfg = SimTrainConfig(camera_distance_m=(0.8, 2.5), camera_elevation_deg=(15, 70))
    poses = random_training_cameras(cfg, np.random.default_rng(0), TARGET, 100, look_jitter_m=0.0)
    for T in poses:
        d = T[:3, 3] - TARGET
        assert 0.8 - 1e-9 <= np.linalg.norm(d) <= 2.5 + 1e-9
        el = np.degrees(np.arcsin(d[2] / np.linalg.norm(d)))
        assert 15 - 1e-6 <= el <= 70 + 1e-6
        assert _look_angle_deg(T, TARGET) < 1e-3


def test_device_drift_is_a_bounded_random_walk() -> None:
    st = StageConfig(name="s", n_frames=100, seed=1)
    gt = head_mounted_trajectory(st, TARGET)
    dev = device_poses(gt, 0.001, 0.05, seed=2)
    np.testing.assert_allclose(dev[0], gt[0])
    errs = [np.linalg.norm(invert_transform(g) @ d - np.eye(4)) for g, d in zip(gt, dev, strict=True)]
    assert errs[-1] > errs[1] > 0
    rot = [np.degrees(rotation_angle(g[:3, :3], d[:3, :3])) for g, d in zip(gt, dev, strict=True)]
    assert 0 < rot[-1] < 0.05 * 100 * 3  # a random walk stays well inside the linear bound
    assert device_poses(gt, 0.0, 0.0, seed=2)[50].tolist() == gt[50].tolist()
