"""Global registration of the model to a fused multi-view cloud (stage 6 without a usable
initial pose): finds the pose from scratch, deterministically."""

from __future__ import annotations

import numpy as np
import pytest

from selfpose.annotate.global_registration import (
    clean_object_cloud,
    fuse_segmented_views,
    model_fit,
    register_globally,
)
from selfpose.annotate.icp import multiscale_icp
from selfpose.annotate.modelset import prepare_models
from selfpose.camera import Intrinsics
from selfpose.geometry import axis_angle_to_matrix, invert_transform, look_at, make_transform
from selfpose.metrics import add
from selfpose.render import SceneRenderer
from selfpose.sim.scene import SHIPPED_MODELS_DIR


@pytest.fixture(scope="module")
def scene():
    pm = prepare_models(SHIPPED_MODELS_DIR, 20000)[1]
    T_world_obj = make_transform(axis_angle_to_matrix([0, 0, 2.1]), [0.3, -0.2, 0.125])
    K = Intrinsics.from_fov(160, 144, 126).K
    r = SceneRenderer()
    r.add_posed_mesh(pm.model.vertices, pm.model.faces, T_world_obj)
    floor = np.array([[-3, -3, 0], [3, -3, 0], [3, 3, 0], [-3, 3, 0]], float)
    r.add_mesh(floor, np.array([[0, 1, 2], [0, 2, 3]]))
    views = []
    for az in np.linspace(0, 2 * np.pi, 10, endpoint=False):
        eye = np.array([0.3 + 1.5 * np.cos(az), -0.2 + 1.5 * np.sin(az), 1.2])
        T_wc = look_at(eye, T_world_obj[:3, 3])
        res = r.render(K, 160, 144, T_wc)
        views.append((res.depth, K, res.mask(0), T_wc))
    return pm, T_world_obj, views


def _refiner(pm, P):
    def refine(T):
        res = multiscale_icp(P, pm.o3d_cloud, invert_transform(T), (0.03, 0.01, 0.004), (15, 10, 10), pm.kdtree)
        return invert_transform(res.T), res.fitness, res.inlier_rmse
    return refine


def test_registration_finds_the_pose_without_an_initial_guess(scene) -> None:
    pm, T_gt, views = scene
    P = clean_object_cloud(fuse_segmented_views(views, 0.006), pm.model.diameter_m, 0.01, 0.03)
    hyps = register_globally(pm.points, P, _refiner(pm, P), 0.015, iterations=10000)
    assert hyps, "no hypothesis"
    best = hyps[0]
    assert add(best.T_world_obj, T_gt, pm.eval_points) < 0.005
    assert model_fit(pm.points, P, best.T_world_obj, 0.01) > 0.95
    again = register_globally(pm.points, P, _refiner(pm, P), 0.015, iterations=10000)
    np.testing.assert_allclose(again[0].T_world_obj, best.T_world_obj, atol=1e-12)


def test_floor_is_removed_but_not_the_objects_faces(scene) -> None:
    pm, T_gt, views = scene
    with_floor = [(d, K, d > 0, T) for d, K, _, T in views]  # a segmentation that lets the floor in
    P = fuse_segmented_views(with_floor, 0.006)
    cleaned = clean_object_cloud(P, pm.model.diameter_m, 0.01, 0.03)
    assert model_fit(pm.points, cleaned, T_gt, 0.01) > 0.9
    only_object = clean_object_cloud(fuse_segmented_views(views, 0.006), pm.model.diameter_m, 0.01, 0.03)
    assert len(only_object) > 0.95 * len(fuse_segmented_views(views, 0.006))


def test_cluster_labels_on_a_dense_cloud_match_dbscan_on_every_point():
    """Two 10 cm squares 5 cm apart, sampled every 2 mm, and a stray point: two clusters and
    noise, as DBSCAN on all the points gives them."""
    import open3d as o3d

    from selfpose.annotate.global_registration import cluster_labels

    g = np.arange(0, 0.1, 0.002)
    sq = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    a = np.c_[sq, np.zeros(len(sq))]
    b = a + [0.15, 0, 0]
    pts = np.concatenate([a, b, [[0.5, 0.5, 0.5]]])
    labels = cluster_labels(pts, 0.015, 10)
    full = np.asarray(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)).cluster_dbscan(0.015, 10))
    assert labels[-1] == -1 and full[-1] == -1
    assert len(set(labels[: len(a)])) == 1 and len(set(labels[len(a):-1])) == 1
    assert labels[0] != labels[len(a)] and labels[0] >= 0 and labels[len(a)] >= 0
    assert len(cluster_labels(np.zeros((0, 3)), 0.015, 10)) == 0
