"""Projective-association ICP (the object observations of stage 6): a ray-cast cuboid seen
obliquely from 2.4 m with Kinect-like noise along the rays (small synthetic data)."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest

from selfpose.annotate.objectgraph import icp_subsample
from selfpose.annotate.registration import (
    IndexedTarget,
    ModelRaycaster,
    point_to_plane_icp,
    projective_icp,
)
from selfpose.camera import backproject_depth, camera_rays
from selfpose.geometry import axis_angle_to_matrix, invert_transform, make_transform
from selfpose.metrics import add
from selfpose.sim.robot import make_robot_model

K = np.array([[250.0, 0, 160], [0, 250.0, 144], [0, 0, 1]])
W, H = 320, 288


def cuboid() -> tuple[np.ndarray, np.ndarray]:
    """A 60 x 50 x 25 cm box mesh centred at the origin (object frame): vertices, faces."""
    box = o3d.geometry.TriangleMesh.create_box(0.6, 0.5, 0.25).translate((-0.3, -0.25, -0.125))
    return np.asarray(box.vertices), np.asarray(box.triangles)


def view(caster: ModelRaycaster, T_cam_obj: np.ndarray, sigma_m: float, seed: int) -> np.ndarray:
    """Camera-frame points (N, 3) of the box's depth image, with Gaussian noise along each ray."""
    T_oc = invert_transform(T_cam_obj)
    rays = camera_rays(K, W, H).reshape(-1, 3)
    t, _ = caster.cast(T_oc[:3, 3], rays @ T_oc[:3, :3].T)
    depth = np.where(np.isfinite(t), t, 0.0).reshape(H, W)
    depth[depth > 0] += np.random.default_rng(seed).normal(0, sigma_m, int((depth > 0).sum()))
    return backproject_depth(depth, K)[0]


def oblique_pose() -> np.ndarray:
    """The box 2.4 m ahead, seen from above at about 35 degrees."""
    return make_transform(axis_angle_to_matrix(np.array([-2.2, 0.3, 0.2])), np.array([0.05, -0.02, 2.4]))


def start_pose(T: np.ndarray, seed: int) -> np.ndarray:
    """``T`` moved by about 1 degree and 8 mm in the object frame."""
    rng = np.random.default_rng(seed)
    return T @ make_transform(axis_angle_to_matrix(rng.normal(0, np.deg2rad(1.0), 3)), rng.normal(0, 0.008, 3))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_projective_icp_recovers_the_pose_from_noise_free_depth(seed: int):
    V, F = cuboid()
    caster = ModelRaycaster(V, F)
    T = oblique_pose()
    P = view(caster, T, 0.0, seed)
    T_oc, fit, rmse = projective_icp(P, caster, invert_transform(start_pose(T, seed)), (0.04, 0.015), 10)
    surface = np.concatenate([V, (V[F[:, 0]] + V[F[:, 1]] + V[F[:, 2]]) / 3])
    assert add(invert_transform(T_oc), T, surface) < 2e-4
    assert fit > 0.99 and rmse < 1e-4


def test_projective_icp_is_not_biased_by_noise_along_the_rays_as_nearest_points_are():
    """The robot model (wheels, thin parts) with 9 mm noise along the rays (a Kinect at 2.4 m):
    the nearest model sample of a noisy point near an edge is often on another face, which
    shifts nearest-point ICP by millimetres; the ray's own hit is on the face the pixel sees."""
    robot = make_robot_model()
    V, F = robot.vertices, robot.faces
    caster = ModelRaycaster(V, F)
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(V), o3d.utility.Vector3iVector(F))
    mesh.compute_triangle_normals()
    samples = mesh.sample_points_uniformly(20000, use_triangle_normal=True)
    target = IndexedTarget.build(np.asarray(samples.points), np.asarray(samples.normals))
    pts = target.points[::10]
    T = oblique_pose()
    err_proj, err_near = [], []
    for seed in range(6):
        P = view(caster, T, 0.009, seed)
        T0 = invert_transform(start_pose(T, seed))
        T_p, fit, _ = projective_icp(P, caster, T0, (0.04, 0.015), 10)
        T_n, _, _ = point_to_plane_icp(icp_subsample(P, 4000), target, T0, (0.04, 0.015), 10)
        assert fit > 0.8
        err_proj.append(add(invert_transform(T_p), T, pts))
        err_near.append(add(invert_transform(T_n), T, pts))
    assert np.mean(err_proj) < 1.2e-3
    assert np.mean(err_proj) < 0.4 * np.mean(err_near)


def test_projective_icp_without_points_keeps_the_start():
    V, F = cuboid()
    T0 = invert_transform(oblique_pose())
    T, fit, rmse = projective_icp(np.zeros((0, 3)), ModelRaycaster(V, F), T0, (0.015,))
    np.testing.assert_array_equal(T, T0)
    assert fit == 0.0 and np.isnan(rmse)
