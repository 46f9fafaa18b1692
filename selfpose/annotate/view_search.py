"""Relocalisation by depth alone: rotated starts around a known camera pose, and the depth
check that decides whether a placed frame agrees with the view it was placed against.

A camera that is covered, or turned fast, comes back near where it was but turned: a head
turns about the neck far more than it walks in the time of a few frames. Dense registration
(odometry or frame-to-model) converges from a start within about 10 deg of the truth, so a
lost frame is registered from a grid of starts rotated about the last camera centre (yaw
about the camera's y axis, pitch about its x axis), and a result is kept only where the
frame's depth agrees with the view it was registered to. This needs no colour, so it works
where keypoints cannot (depth-only captures, colour not registered to depth, dark frames).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from selfpose.camera import backproject_depth, project_points
from selfpose.geometry import axis_angle_to_matrix, make_transform


def rotation_starts(half_range_deg: tuple[float, float], step_deg: float) -> list[NDArray[np.float64]]:
    """Camera rotations to start a registration from, nearest first, the identity excluded.

    Args:
        half_range_deg: (yaw, pitch) half-ranges in degrees: yaw about the camera's y axis
            in [-yaw, yaw], pitch about its x axis in [-pitch, pitch].
        step_deg: grid spacing in degrees, > 0.

    Returns:
        list of (4, 4) float64 transforms T_last_start (rotation only, zero translation),
        ordered by rotation angle; empty when both half-ranges are below ``step_deg``.

    Raises:
        ValueError: a negative half-range or a step that is not positive.
    """
    yaw, pitch = half_range_deg
    if yaw < 0 or pitch < 0:
        raise ValueError(f"rotation half-ranges must be >= 0, got {half_range_deg}")
    if step_deg <= 0:
        raise ValueError(f"step_deg must be > 0, got {step_deg}")
    yaws = step_deg * np.arange(-int(yaw // step_deg), int(yaw // step_deg) + 1)
    pitches = step_deg * np.arange(-int(pitch // step_deg), int(pitch // step_deg) + 1)
    grid = [(p, y) for y in yaws for p in pitches if (y, p) != (0.0, 0.0)]
    grid.sort(key=lambda py: (np.hypot(*py), py[1], py[0]))
    return [make_transform(axis_angle_to_matrix(np.radians([p, y, 0.0])), np.zeros(3)) for p, y in grid]


def depth_agreement(depth_src: NDArray[np.float32], K_src: NDArray[np.float64], depth_dst: NDArray[np.float32],
                    K_dst: NDArray[np.float64], T_dst_src: NDArray[np.float64], tolerance_m: float
                    ) -> tuple[float, float]:
    """How well a source depth image agrees with a target depth image at a relative pose.

    Every valid source pixel is back-projected, moved into the target camera and projected
    into the target image (nearest pixel).

    Args:
        depth_src: (H, W) float32, metres, 0 where invalid; source camera.
        K_src: (3, 3) intrinsics of ``depth_src``.
        depth_dst: (H', W') float32, metres, 0 where invalid; target camera.
        K_dst: (3, 3) intrinsics of ``depth_dst``.
        T_dst_src: (4, 4) pose of the source camera in the target camera, metres.
        tolerance_m: a projected point within this depth of the target's depth agrees.

    Returns:
        (coverage, agreement): the share of valid source pixels that land on valid target
        depth, and the share of those within ``tolerance_m``; (0, 0) when none land.
    """
    pts, _ = backproject_depth(depth_src, K_src)
    if len(pts) == 0:
        return 0.0, 0.0
    p = pts @ T_dst_src[:3, :3].T + T_dst_src[:3, 3]
    p = p[p[:, 2] > 1e-3]  # in front of the target camera
    uv = np.round(project_points(p, K_dst)).astype(np.int64)
    h, w = depth_dst.shape
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    d = depth_dst[uv[inside, 1], uv[inside, 0]]
    have = d > 0
    if not have.any():
        return 0.0, 0.0
    close = np.abs(d[have] - p[inside, 2][have]) < tolerance_m
    return float(have.sum() / len(pts)), float(close.mean())
