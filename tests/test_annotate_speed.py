"""The speed-ups of annotation stages 5-6: ordered thread map, single-threaded Open3D,
the smaller local-ICP target, the object-edge ICP subsample (small synthetic data)."""

from __future__ import annotations

import threading
import time

import numpy as np
import open3d as o3d
import pytest

from selfpose.annotate.icp import icp_target, multiscale_icp
from selfpose.annotate.modelset import PreparedModel
from selfpose.annotate.objectgraph import icp_subsample
from selfpose.annotate.registration import open3d_single_threaded, ordered_map, worker_pool
from selfpose.geometry import axis_angle_to_matrix, invert_transform, make_transform
from selfpose.io.models import ObjectModel


def box_model(n_points: int) -> PreparedModel:
    """A 20 x 10 x 6 cm box sampled with ``n_points`` points and exact face normals."""
    rng = np.random.default_rng(0)
    half = np.array([0.1, 0.05, 0.03])
    axis = rng.integers(0, 3, n_points)
    sign = rng.choice([-1.0, 1.0], n_points)
    pts = rng.uniform(-half, half, (n_points, 3))
    pts[np.arange(n_points), axis] = sign * half[axis]
    nrm = np.zeros((n_points, 3))
    nrm[np.arange(n_points), axis] = sign
    model = ObjectModel(1, pts[:8], np.zeros((0, 3), np.int32), np.zeros((8, 3)), nrm[:8],
                        float(2 * np.linalg.norm(half)))
    return PreparedModel(model, pts, nrm)


def test_ordered_map_keeps_the_items_order_whatever_the_timing():
    def slow_first(x: int) -> tuple[int, str]:
        time.sleep(0.02 if x == 0 else 0.0)
        return x * x, threading.current_thread().name

    got = ordered_map(slow_first, list(range(6)), workers=2)
    assert [v for v, _ in got] == [x * x for x in range(6)]
    assert len({name for _, name in got}) == 2  # really ran on two threads
    assert ordered_map(lambda x: x + 1, [1, 2, 3], workers=1) == [2, 3, 4]
    assert ordered_map(lambda x: x, [], workers=4) == []


def test_worker_pool_keeps_the_order_and_serves_every_map_with_the_same_threads():
    def slow_first(x: int) -> tuple[int, str]:
        time.sleep(0.02 if x % 3 == 0 else 0.0)
        return x * x, threading.current_thread().name

    names: set[str] = set()
    with worker_pool(2) as pool_map:
        for start in range(0, 30, 6):
            got = pool_map(slow_first, list(range(start, start + 6)))
            assert [v for v, _ in got] == [x * x for x in range(start, start + 6)]
            names |= {name for _, name in got}
        assert pool_map(lambda x: x, []) == []
    assert len(names) == 2  # five maps, two threads in all
    with worker_pool(1) as pool_map:
        assert pool_map(lambda x: (x, threading.current_thread().name), [4]) == [(4, threading.current_thread().name)]


def test_open3d_single_threaded_limits_and_restores():
    before = o3d.utility.get_max_threads()
    with open3d_single_threaded():
        assert o3d.utility.get_max_threads() == 1
    assert o3d.utility.get_max_threads() == before
    with pytest.raises(ValueError), open3d_single_threaded():
        raise ValueError("restored on errors too")
    assert o3d.utility.get_max_threads() == before
    with open3d_single_threaded():
        with open3d_single_threaded():
            pass
        assert o3d.utility.get_max_threads() == 1  # an inner (or another thread's) block ending keeps the limit
    assert o3d.utility.get_max_threads() == before


def test_icp_target_is_a_subset_with_the_exact_normals():
    m = box_model(3000)
    t = icp_target(m, 500)
    assert len(t.points) == 500
    np.testing.assert_array_equal(np.asarray(t.points), m.points[:500])
    np.testing.assert_array_equal(np.asarray(t.normals), m.normals[:500])
    assert icp_target(m, 5000) is m.o3d_cloud


def test_small_target_icp_recovers_the_pose_and_is_deterministic_on_threads():
    m = box_model(6000)
    rng = np.random.default_rng(1)
    T_true = make_transform(axis_angle_to_matrix(np.array([0.05, -0.08, 0.1])), np.array([0.01, -0.005, 0.008]))
    src = (m.points[3000:4500] + rng.normal(0, 0.0005, (1500, 3)))  # object frame, other samples than the target
    src_cam = src @ invert_transform(T_true)[:3, :3].T + invert_transform(T_true)[:3, 3]
    target = icp_target(m, 1000)

    def run(_: int) -> np.ndarray:
        return multiscale_icp(src_cam, target, np.eye(4), (0.04, 0.015, 0.005), (15, 10, 10), m.kdtree,
                              quality_target=m.o3d_cloud).T

    with open3d_single_threaded():
        Ts = ordered_map(run, list(range(4)), workers=2)
    err = Ts[0] @ invert_transform(T_true)
    assert np.linalg.norm(err[:3, 3]) < 2e-3
    assert all(np.array_equal(Ts[0], T) for T in Ts[1:])


@pytest.mark.parametrize(("n", "cap"), [(10, 20), (2000, 800), (801, 800), (800, 800)])
def test_icp_subsample_is_capped_and_spread(n: int, cap: int):
    pts = np.repeat(np.arange(n, dtype=float)[:, None], 3, axis=1)  # row i holds i
    sub = icp_subsample(pts, cap)
    assert len(sub) <= cap
    assert len(sub) >= min(n, cap) // 2
    step = np.diff(sub[:, 0])
    assert np.all(step == step[0])  # evenly strided from the first row to near the last
    assert sub[0, 0] == 0 and sub[-1, 0] >= n - 1 - step[0]
    if n <= cap:
        np.testing.assert_array_equal(sub, pts)


def test_facing_target_keeps_the_faces_towards_the_camera():
    from selfpose.annotate.icp import facing_target

    m = box_model(3000)
    T_cam_obj = make_transform(np.eye(3), [0.0, 0.0, 1.0])  # box 1 m in front, its -z face to the camera
    sub = facing_target(m.o3d_cloud, T_cam_obj, -0.3)
    n = np.asarray(sub.normals)
    assert 0 < len(n) < len(m.points)
    assert not (n[:, 2] > 0.99).any()  # the back face (+z, away from the camera) is gone
    assert (n[:, 2] < -0.99).any()  # the front face stays
    assert (np.abs(n[:, 0]) > 0.99).any()  # side faces seen edge-on stay within the margin
    everything = facing_target(m.o3d_cloud, T_cam_obj, -1.0)
    assert len(everything.points) == len(m.points)
