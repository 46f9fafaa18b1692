"""Camera paths: a head-mounted-like walk around a still object, random training views,
and device-like (drifting) camera poses.

All poses are OpenCV cameras ``T_world_cam`` (4, 4) float64 in a world frame with z up
and the floor at z = 0; distances in metres.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from selfpose.config import SimTrainConfig, StageConfig
from selfpose.geometry import axis_angle_to_matrix, look_at, make_transform
from selfpose.sim.sizing import (
    REFERENCE_DIAMETER_M,
    stage_height_m,
    stage_radius_m,
    train_distance_m,
)

STEP_HZ = 1.8  # walking cadence (steps per second)
FPS = 15.0  # default capture rate (StageConfig.capture_fps): frames per second of the walk
JERK_DECAY = 0.5  # a jerk's gaze offset is multiplied by this each frame


def head_mounted_trajectory(
    stage: StageConfig, target_world: ArrayLike, n_frames: int | None = None, diameter_m: float = REFERENCE_DIAMETER_M
) -> list[NDArray[np.float64]]:
    """Camera poses of a person walking an arc of ``stage.arc_deg`` around ``target_world`` (3,).

    The walking radius and eye height wander smoothly inside ``stage.radius_m`` and
    ``stage.height_m`` (derived from ``diameter_m``, metres, where None:
    :mod:`selfpose.sim.sizing`); the head bobs vertically (``stage.head_bob_m``) at the step
    frequency and sways sideways at half of it; the gaze aims at the target with a smooth
    random look jitter of about ``stage.look_jitter_deg``, then head turns and jerks
    (:func:`head_turns`) are added. Frames are ``1 / stage.capture_fps`` s apart. Seeded
    by ``stage.seed``. Returns ``n_frames`` (default ``stage.n_frames``) ``T_world_cam``.
    """
    n = stage.n_frames if n_frames is None else n_frames
    rng = np.random.default_rng(stage.seed)
    target = np.asarray(target_world, dtype=np.float64)
    t = np.arange(n) / stage.capture_fps
    s = np.linspace(0.0, 1.0, n)
    az0 = rng.uniform(0, 2 * np.pi)
    direction = rng.choice([-1.0, 1.0])
    # Azimuth progresses with a slightly uneven walking speed.
    speed = 1.0 + 0.25 * np.sin(2 * np.pi * (s * rng.uniform(0.5, 1.5) + rng.uniform()))
    progress = np.concatenate([[0.0], np.cumsum(speed[:-1])])
    progress = progress / max(progress[-1], 1e-9)
    az = az0 + direction * np.deg2rad(stage.arc_deg) * progress

    def wander(lo: float, hi: float) -> NDArray[np.float64]:
        k = rng.uniform(0.5, 2.0, 3)
        ph = rng.uniform(0, 2 * np.pi, 3)
        w = sum(np.sin(2 * np.pi * ki * s + p) for ki, p in zip(k, ph, strict=True)) / 3.0
        return lo + (hi - lo) * (0.5 + 0.5 * w)

    radius = wander(*stage_radius_m(stage, diameter_m))
    height = wander(*stage_height_m(stage, diameter_m))
    bob = stage.head_bob_m * np.sin(2 * np.pi * STEP_HZ * t + rng.uniform(0, 2 * np.pi))
    sway = 0.5 * stage.head_bob_m * np.sin(np.pi * STEP_HZ * t + rng.uniform(0, 2 * np.pi))
    jitter = _smooth_noise(rng, n, 3, stage.look_jitter_deg)
    turns = head_turns(stage, n)
    poses = []
    for i in range(n):
        radial = np.array([np.cos(az[i]), np.sin(az[i]), 0.0])
        tangent = np.array([-radial[1], radial[0], 0.0])
        eye = target + radius[i] * radial + tangent * sway[i]
        eye[2] = height[i] + bob[i]
        T = look_at(eye, target)
        T[:3, :3] = T[:3, :3] @ axis_angle_to_matrix(np.deg2rad(jitter[i]))
        if turns is not None:
            T[:3, :3] = T[:3, :3] @ axis_angle_to_matrix(np.deg2rad(turns[i]))
        poses.append(T)
    return poses


def head_turns(stage: StageConfig, n: int) -> NDArray[np.float64] | None:
    """(n, 3) gaze offsets (degrees, axis-angle in the camera frame: x pitch, y yaw) of head
    turns and jerks, or None when the stage has neither.

    Turns: yaw ``stage.head_turn_deg`` x sin(2 pi ``head_turn_hz`` t) and pitch half of it
    at 0.7 x the frequency, t in seconds at ``stage.capture_fps``. Jerks: each frame starts
    one with probability ``jerk_probability``, a gaze jump of ``jerk_deg`` in a random
    direction that decays by half each frame. Drawn from a stream seeded by (seed, 1), so
    the walk itself is the same with or without them."""
    if stage.head_turn_deg == 0 and (stage.jerk_deg == 0 or stage.jerk_probability == 0):
        return None
    rng = np.random.default_rng([stage.seed, 1])
    t = np.arange(n) / stage.capture_fps
    ph = rng.uniform(0, 2 * np.pi, 2)
    w = 2 * np.pi * stage.head_turn_hz
    out = np.zeros((n, 3))
    out[:, 1] = stage.head_turn_deg * np.sin(w * t + ph[0])
    out[:, 0] = 0.5 * stage.head_turn_deg * np.sin(0.7 * w * t + ph[1])
    starts = rng.random(n) < stage.jerk_probability
    angles = rng.uniform(0, 2 * np.pi, n)
    jerk = np.zeros(2)
    for i in range(n):
        jerk = JERK_DECAY * jerk
        if starts[i]:
            jerk = jerk + stage.jerk_deg * np.array([np.cos(angles[i]), np.sin(angles[i])])
        out[i, :2] += jerk
    return out


def _smooth_noise(rng: np.random.Generator, n: int, dims: int, sigma: float) -> NDArray[np.float64]:
    """(n, dims) low-pass filtered Gaussian noise with per-sample std ~ ``sigma``."""
    raw = rng.normal(size=(n + 16, dims))
    kernel = np.hanning(17)
    kernel /= np.sqrt((kernel**2).sum())
    out = np.stack([np.convolve(raw[:, d], kernel, mode="valid") for d in range(dims)], axis=1)
    return sigma * out[:n]


def random_training_cameras(
    cfg: SimTrainConfig, rng: np.random.Generator, target_world: ArrayLike, n: int, look_jitter_m: float = 0.08,
    diameter_m: float = REFERENCE_DIAMETER_M,
) -> list[NDArray[np.float64]]:
    """``n`` random ``T_world_cam`` looking at ``target_world`` (3,) from a distance in
    ``cfg.camera_distance_m`` (derived from ``diameter_m`` where None) and an elevation (degrees above the floor plane, seen from
    the target) in ``cfg.camera_elevation_deg``, any azimuth, a small random roll, and the
    look-at point jittered by ``look_jitter_m``."""
    target = np.asarray(target_world, dtype=np.float64)
    dist = train_distance_m(cfg, diameter_m)
    poses = []
    for _ in range(n):
        d = rng.uniform(*dist)
        el = np.deg2rad(rng.uniform(*cfg.camera_elevation_deg))
        az = rng.uniform(0, 2 * np.pi)
        eye = target + d * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        T = look_at(eye, target + rng.normal(scale=look_jitter_m, size=3))
        T[:3, :3] = T[:3, :3] @ axis_angle_to_matrix([0.0, 0.0, np.deg2rad(rng.normal(scale=5.0))])
        poses.append(T)
    return poses


def device_poses(
    gt_poses: list[NDArray[np.float64]], drift_m_per_frame: float, drift_deg_per_frame: float, seed: int
) -> list[NDArray[np.float64]]:
    """Device-like (e.g. headset VIO) camera poses: each GT ``T_world_cam`` composed with a
    random-walk drift ``D_k = D_{k-1} @ dD_k`` in the world frame (``T_dev = D_k @ T_gt``),
    per-frame steps of about ``drift_m_per_frame`` metres and ``drift_deg_per_frame`` degrees
    (isotropic Gaussian, per-axis sigma = step / sqrt(3)). Frame 0 has no drift."""
    rng = np.random.default_rng(seed)
    D = np.eye(4)
    out = []
    for k, T in enumerate(gt_poses):
        if k > 0:
            dt = rng.normal(scale=drift_m_per_frame / np.sqrt(3), size=3)
            dr = rng.normal(scale=np.deg2rad(drift_deg_per_frame) / np.sqrt(3), size=3)
            D = D @ make_transform(axis_angle_to_matrix(dr), dt)
        out.append(D @ np.asarray(T, dtype=np.float64))
    return out
