"""Physics drops with MuJoCo: objects fall on a floor plane (world z = 0, z up) and settle.

Each object is a free body with one mesh geom built from its vertices; MuJoCo collides
with the convex hull of the vertices (and computes the inertia from it). The body frame
is the object frame, so a settled body's position and orientation are ``T_world_obj``.
"""

from __future__ import annotations

import mujoco
import numpy as np
from numpy.typing import ArrayLike, NDArray

from selfpose.geometry import (
    axis_angle_to_matrix,
    make_transform,
    matrix_to_quaternion,
    random_rotation,
)

TIMESTEP_S = 0.002
REST_SPEED = 2e-3  # m/s and rad/s: below this for REST_STEPS steps counts as at rest
REST_STEPS = 50


def _fmt(values: ArrayLike) -> str:
    return " ".join(f"{v:.6g}" for v in np.asarray(values, dtype=np.float64).reshape(-1))


def drop_mjcf(vertex_sets: list[NDArray[np.float64]], initial_poses: list[NDArray[np.float64]]) -> str:
    """MJCF text: a floor plane and one free body per object at its initial pose.

    vertex_sets: per object (N, 3) object-frame vertices, metres; initial_poses: (4, 4)
    ``T_world_obj``. Geoms use condim 6 (rolling friction) so balls and cylinders stop.
    """
    assets, bodies = [], []
    for i, (v, T) in enumerate(zip(vertex_sets, initial_poses, strict=True)):
        T = np.asarray(T, dtype=np.float64)
        assets.append(f'<mesh name="m{i}" vertex="{_fmt(v)}"/>')
        bodies.append(
            f'<body name="b{i}" pos="{_fmt(T[:3, 3])}" quat="{_fmt(matrix_to_quaternion(T[:3, :3]))}">'
            f'<freejoint/><geom type="mesh" mesh="m{i}" density="300"/></body>'
        )
    return (
        '<mujoco model="drop">'
        f'<option timestep="{TIMESTEP_S}" gravity="0 0 -9.81"/>'
        '<default><geom condim="6" friction="0.9 0.02 0.005" solref="0.004 1"/></default>'
        f"<asset>{''.join(assets)}</asset>"
        '<worldbody><geom name="floor" type="plane" size="0 0 0.05"/>'
        f"{''.join(bodies)}</worldbody></mujoco>"
    )


def settle(
    vertex_sets: list[NDArray[np.float64]], initial_poses: list[NDArray[np.float64]], max_steps: int
) -> tuple[list[NDArray[np.float64]], int]:
    """Simulate up to ``max_steps`` steps of 2 ms, stopping once every body has been at
    rest for 50 steps. Returns the settled (4, 4) ``T_world_obj`` of each object (metres,
    world z up, floor at z = 0) and the number of steps taken. Deterministic."""
    if not vertex_sets:
        return [], 0
    model = mujoco.MjModel.from_xml_string(drop_mjcf(vertex_sets, initial_poses))
    data = mujoco.MjData(model)
    calm = 0
    steps = 0
    while steps < max_steps and calm < REST_STEPS:
        mujoco.mj_step(model, data)
        steps += 1
        calm = calm + 1 if np.abs(data.qvel).max() < REST_SPEED else 0
    poses = [
        make_transform(data.xmat[b].reshape(3, 3).copy(), data.xpos[b].copy()) for b in range(1, model.nbody)
    ]
    return poses, steps


def random_drop_poses(
    rng: np.random.Generator,
    radii_m: list[float],
    upright: list[bool],
    spread_m: float = 0.9,
) -> list[NDArray[np.float64]]:
    """Initial poses for a drop: object 0 near the origin, the others on a ring around it
    (0.35 + radius .. spread_m + radius away), at staggered heights so nothing starts
    interpenetrating. ``upright[i]`` gives a random yaw and at most 15 deg tilt instead
    of a uniform random rotation. radii_m: bounding-sphere radius of each object."""
    poses = []
    placed: list[tuple[NDArray[np.float64], float]] = []
    for i, r in enumerate(radii_m):
        for _ in range(100):
            if i == 0:
                xy = rng.uniform(-0.05, 0.05, 2)
            else:
                a, d = rng.uniform(0, 2 * np.pi), rng.uniform(0.35, spread_m) + r + radii_m[0]
                xy = d * np.array([np.cos(a), np.sin(a)])
            if all(np.linalg.norm(xy - p) > r + q + 0.02 for p, q in placed):
                break
        placed.append((xy, r))
        if upright[i]:
            tilt = rng.normal(size=3) * np.array([1.0, 1.0, 0.0])
            tilt *= np.deg2rad(rng.uniform(0, 15)) / max(np.linalg.norm(tilt), 1e-9)
            R = axis_angle_to_matrix(tilt) @ axis_angle_to_matrix([0.0, 0.0, rng.uniform(0, 2 * np.pi)])
        else:
            R = random_rotation(rng)
        z = r + 0.02 + rng.uniform(0.0, 0.3)
        poses.append(make_transform(R, [xy[0], xy[1], z]))
    return poses


def drop_objects(
    vertex_sets: list[NDArray[np.float64]],
    rng: np.random.Generator,
    max_steps: int,
    upright: list[bool] | None = None,
) -> list[NDArray[np.float64]]:
    """Drop objects (per object (N, 3) object-frame vertices, metres) from random heights
    and orientations and return their settled (4, 4) ``T_world_obj``. Seeded by ``rng``."""
    radii = [float(np.linalg.norm(v, axis=1).max()) for v in vertex_sets]
    upright = upright if upright is not None else [False] * len(vertex_sets)
    poses, _ = settle(vertex_sets, random_drop_poses(rng, radii, upright), max_steps)
    return poses
