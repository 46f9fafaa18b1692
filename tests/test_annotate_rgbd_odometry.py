"""The repeatable multi-scale RGB-D odometry (selfpose/annotate/rgbd_odometry.py)."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest
from annotate_scene import make_scene

from selfpose.annotate import collect
from selfpose.annotate.registration import open3d_single_threaded
from selfpose.annotate.rgbd_odometry import (
    multi_scale_odometry,
    odometry_levels,
    pyr_down_depth,
    pyr_down_intensity,
)
from selfpose.annotate.slam import prepare_odometry_frame
from selfpose.config import AnnotateConfig
from selfpose.geometry import invert_transform

CFG = AnnotateConfig()


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    """Two frames of the synthetic orbit ~1.7 deg apart, prepared for odometry, and the
    true T_first_second (4, 4)."""
    tmp = tmp_path_factory.mktemp("odo")
    sc = make_scene(tmp, n_frames=16, arc_deg=25.0, seed=3)
    rows = collect.frame_rows(collect.run_collect(sc.scene_dir, tmp / "store", CFG).ref("frames").path)
    f0, f1 = (collect.load_frame(rows[k], CFG) for k in (0, 1))
    return prepare_odometry_frame(f1, 1), prepare_odometry_frame(f0, 1), invert_transform(sc.cams[0]) @ sc.cams[1]


def _solve(src, dst, method, init=None):
    K = src.K.numpy()
    n = len(CFG.odometry_iterations)
    return multi_scale_odometry(odometry_levels(src.depth_m, src.intensity, K, n, method, "source", 4.0),
                                odometry_levels(dst.depth_m, dst.intensity, K, n, method, "target", 4.0),
                                np.eye(4) if init is None else init, CFG.odometry_iterations, method)


def test_pyr_down_depth_averages_within_the_threshold_only():
    d = np.full((8, 8), 1.0, dtype=np.float32)
    d[:, 4:] = 2.0  # a step of 1 m: no average across it
    d[0, 0] = np.nan
    out = pyr_down_depth(d, 0.14)
    assert out.shape == (4, 4)
    assert np.isnan(out[0, 0])  # an invalid centre stays invalid
    assert np.allclose(out[:, 1], 1.0) and np.allclose(out[:, 2], 2.0)  # the two sides of the step
    ramp = np.tile(np.linspace(1.0, 1.07, 8, dtype=np.float32), (8, 1))
    assert np.allclose(pyr_down_depth(ramp, 0.14)[1:3, 1:3], ramp[2:6:2, 2:6:2], atol=1e-6)  # a plane stays a plane


def test_pyr_down_intensity_keeps_a_constant_image_at_the_border():
    out = pyr_down_intensity(np.full((7, 9), 0.4, dtype=np.float32))
    assert out.shape == (3, 4) and np.allclose(out, 0.4)
    with pytest.raises(ValueError, match="must be"):
        pyr_down_intensity(np.zeros((2, 2, 3), dtype=np.float32))


@pytest.mark.parametrize("method", ["point_to_plane", "hybrid"])
def test_odometry_agrees_with_open3d_and_repeats_bit_for_bit(pair, method):
    src, dst, T_true = pair
    with open3d_single_threaded():
        first = _solve(src, dst, method)
        junk = [o3d.core.Tensor(np.full((300, 300, 3), 7.0 + k, np.float32)) for k in range(8)]
        del junk  # recycled memory must not change the result
        again = [_solve(src, dst, method) for _ in range(3)]
        rgbd = [o3d.t.geometry.RGBDImage(o3d.t.geometry.Image(o3d.core.Tensor(np.repeat(f.intensity[..., None], 3, 2))),
                                         f.depth) for f in (src, dst)]
        ref = o3d.t.pipelines.odometry.rgbd_odometry_multi_scale(
            rgbd[0], rgbd[1], src.K, o3d.core.Tensor(np.eye(4)), 1.0, 4.0,
            [o3d.t.pipelines.odometry.OdometryConvergenceCriteria(n) for n in CFG.odometry_iterations],
            {"point_to_plane": o3d.t.pipelines.odometry.Method.PointToPlane,
             "hybrid": o3d.t.pipelines.odometry.Method.Hybrid}[method]).transformation.numpy()
    assert all(np.array_equal(first.T, r.T) for r in again)
    if method == "point_to_plane":  # the flat-shaded fixture has no texture for the intensity term
        assert np.linalg.norm(first.T[:3, 3] - T_true[:3, 3]) < 0.005
    assert np.linalg.norm(first.T[:3, 3] - ref[:3, 3]) < 0.003  # Open3D's own multi-scale loop, same steps
    assert 0.3 < first.fitness <= 1.0


def test_bad_arguments_are_value_errors(pair):
    src, dst, _ = pair
    K = src.K.numpy()
    with pytest.raises(ValueError, match="method"):
        odometry_levels(src.depth_m, src.intensity, K, 3, "colour", "source", 4.0)
    with pytest.raises(ValueError, match="intensity"):
        odometry_levels(src.depth_m, None, K, 3, "hybrid", "source", 4.0)
    lv = odometry_levels(src.depth_m, src.intensity, K, 3, "hybrid", "source", 4.0)
    with pytest.raises(ValueError, match="agree"):
        multi_scale_odometry(lv, lv, np.eye(4), (10, 6), "hybrid")


def test_a_frame_keeps_its_pyramid_and_odometry_over_it_is_unchanged(pair):
    from selfpose.annotate.rgbd_odometry import image_pyramid, pyramid_levels

    src, dst, _ = pair
    first = src.pyramid(3, 4.0, True)
    assert src.pyramid(3, 4.0, True) is first  # built once
    assert src.pyramid(3, 4.0, False)[0][1] is None  # point-to-plane: no intensity pyramid
    direct = image_pyramid(src.depth_m, src.intensity, 3, 4.0)
    assert all(np.array_equal(a, b, equal_nan=True) for (a, _), (b, _) in zip(first, direct, strict=True))
    K = src.K.numpy()
    with open3d_single_threaded():
        cached = multi_scale_odometry(pyramid_levels(first, K, "hybrid", "source"),
                                      pyramid_levels(dst.pyramid(3, 4.0, True), K, "hybrid", "target"),
                                      np.eye(4), CFG.odometry_iterations, "hybrid")
        plain = _solve(src, dst, "hybrid")
    assert np.array_equal(cached.T, plain.T)


def test_block_average_depth_averages_each_block_without_mixing_across_an_edge():
    from selfpose.annotate.rgbd_odometry import block_average_depth

    d = np.full((4, 6), 2.0, dtype=np.float32)
    d[0, 0] = 1.0  # one near pixel in the first block: the other three's surface is kept
    d[2:, 2:4] = np.array([[1.0, 1.02], [1.01, 1.03]], dtype=np.float32)  # a near block: its mean
    d[2:, 4] = 0.0  # half of the last block invalid: the other half counts
    d[0, 4:] = 0.0  # three of a block's four pixels invalid: the one left is the block (a quarter counts)
    d[1, 4] = 0.0
    out = block_average_depth(d, 2, 0.07)
    assert out.shape == (2, 3)
    assert np.isclose(out[0, 0], 2.0)  # not mixed with the 1.0 m pixel
    assert np.isclose(out[1, 1], 1.015) and np.isclose(out[0, 1], 2.0) and np.isclose(out[1, 2], 2.0)
    assert np.isclose(out[0, 2], 2.0)
    sparse = np.zeros((4, 4), np.float32)
    sparse[0, 0] = 1.0  # one of sixteen pixels: under a quarter, the block is invalid
    assert block_average_depth(sparse, 4, 0.07)[0, 0] == 0.0
    assert np.array_equal(block_average_depth(np.zeros((4, 4), np.float32), 2, 0.07), np.zeros((2, 2)))
    assert np.array_equal(block_average_depth(d, 1, 0.07), d)
    with pytest.raises(ValueError, match="scale"):
        block_average_depth(d, 0, 0.07)


def test_block_intrinsics_project_a_point_to_its_block():
    from selfpose.annotate.rgbd_odometry import block_intrinsics

    K = np.array([[500.0, 0, 319.5], [0, 510.0, 239.5], [0, 0, 1]])
    X = np.array([0.3, -0.2, 1.7])
    for s in (2, 3, 4):
        u = K @ X / X[2]
        v = block_intrinsics(K, s) @ X / X[2]
        assert np.allclose(v[:2], (u[:2] - (s - 1) / 2) / s)  # pixel centres of the blocks
