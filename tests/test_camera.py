"""Pinhole camera: pixel-centre convention, back-projection, projection, depth PNG units,
and the real 7-Scenes kitchen sequence read through the BOP reader."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from selfpose.camera import (
    Intrinsics,
    backproject_depth,
    camera_rays,
    depth_from_png,
    depth_to_png,
    pixel_grid,
    project_points,
)
from selfpose.errors import InputError
from selfpose.io.bop import read_depth, read_scene_camera, scene_frame_ids

K_SMALL = np.array([[100.0, 0, 31.5], [0, 110.0, 23.5], [0, 0, 1]])


def test_from_fov_puts_principal_point_at_image_centre() -> None:
    intr = Intrinsics.from_fov(64, 48, 100.0)
    np.testing.assert_allclose(intr.K, [[100, 0, 31.5], [0, 100, 23.5], [0, 0, 1]])
    intr.validate()


def test_camera_rays_go_through_pixel_centres() -> None:
    rays = camera_rays(K_SMALL, 64, 48)
    assert rays.shape == (48, 64, 3)
    np.testing.assert_allclose(rays[..., 2], 1.0)
    # Pixel (u, v) = (31.5, 23.5) would be the axis; integer pixel (0, 0) is at -31.5 px.
    np.testing.assert_allclose(rays[0, 0], [-31.5 / 100.0, -23.5 / 110.0, 1.0])
    np.testing.assert_allclose(rays[10, 40], [(40 - 31.5) / 100.0, (10 - 23.5) / 110.0, 1.0])
    # A ray scaled to depth z projects back onto its own integer pixel.
    uv = project_points(rays.reshape(-1, 3) * 2.5, K_SMALL)
    u, v = pixel_grid(64, 48)
    np.testing.assert_allclose(uv, np.stack([u.ravel(), v.ravel()], axis=1), atol=1e-9)


def test_project_points_hand_value() -> None:
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    np.testing.assert_allclose(project_points([[0.1, -0.2, 2.0]], K), [[345.0, 190.0]])


def test_backproject_skips_missing_and_masked_pixels() -> None:
    depth = np.zeros((4, 5), dtype=np.float32)
    depth[1, 2] = 2.0
    depth[3, 4] = 1.0
    depth[0, 0] = np.nan
    depth[2, 2] = -1.0
    pts, pix = backproject_depth(depth, K_SMALL)
    np.testing.assert_array_equal(pix, [[1, 2], [3, 4]])  # (v, u) order
    np.testing.assert_allclose(pts[0], [(2 - 31.5) * 2.0 / 100.0, (1 - 23.5) * 2.0 / 110.0, 2.0])
    mask = np.zeros((4, 5), dtype=bool)
    mask[3, 4] = True
    pts_m, pix_m = backproject_depth(depth, K_SMALL, mask)
    np.testing.assert_array_equal(pix_m, [[3, 4]])
    assert pts_m.shape == (1, 3) and pts_m[0, 2] == 1.0


@settings(max_examples=30, deadline=None)
@given(
    st.integers(0, 2**32 - 1),
    st.floats(50.0, 800.0),
    st.floats(50.0, 800.0),
    st.floats(0.0, 1.0),
    st.floats(0.0, 1.0),
)
def test_backproject_then_project_returns_pixel_centres(
    seed: int, fx: float, fy: float, cx_frac: float, cy_frac: float
) -> None:
    w, h = 40, 30
    K = np.array([[fx, 0, cx_frac * (w - 1)], [0, fy, cy_frac * (h - 1)], [0, 0, 1]])
    rng = np.random.default_rng(seed)
    depth = rng.uniform(0.2, 6.0, size=(h, w))
    depth[rng.random((h, w)) < 0.2] = 0.0
    pts, pix = backproject_depth(depth, K)
    uv = project_points(pts, K)
    np.testing.assert_allclose(uv[:, 0], pix[:, 1], atol=1e-8)
    np.testing.assert_allclose(uv[:, 1], pix[:, 0], atol=1e-8)
    np.testing.assert_allclose(pts[:, 2], depth[pix[:, 0], pix[:, 1]])


def test_depth_png_units_round_trip() -> None:
    scale = 0.0001  # 0.1 mm per unit
    raw = np.array([[0, 1, 12345, 65535]], dtype=np.uint16)
    metres = depth_from_png(raw, scale)
    assert metres.dtype == np.float32
    np.testing.assert_allclose(metres, [[0.0, 0.0001, 1.2345, 6.5535]], rtol=1e-6)
    np.testing.assert_array_equal(depth_to_png(metres, scale), raw)
    # Missing stays missing; beyond range saturates instead of wrapping.
    out = depth_to_png(np.array([[np.nan, -0.5, 7.0, 0.00004]]), scale)
    np.testing.assert_array_equal(out, [[0, 0, 65535, 0]])


def test_validate_rejects_bad_intrinsics() -> None:
    good = np.array([[252.0, 0, 159.5], [0, 252.0, 143.5], [0, 0, 1]])
    Intrinsics(good, 320, 288).validate()
    with pytest.raises(InputError, match="centre of the 120x100 image"):
        Intrinsics(good, 120, 100).validate("cam.json")
    with pytest.raises(InputError, match="3x3"):
        Intrinsics(np.eye(2), 320, 288).validate()
    bad = good.copy()
    bad[0, 0] = -1
    with pytest.raises(InputError, match="pinhole"):
        Intrinsics(bad, 320, 288).validate()
    with pytest.raises(InputError) as err:
        Intrinsics(good, 120, 100).validate("scene/scene_camera.json")
    assert str(err.value).startswith("scene/scene_camera.json: ")


# -- real data: the 7-Scenes kitchen sequence in BOP layout -------------------------


def test_kitchen_camera(kitchen_scene: Path) -> None:
    cams = read_scene_camera(kitchen_scene)
    ids = scene_frame_ids(kitchen_scene)
    assert ids == sorted(cams) and len(ids) >= 10
    cam = cams[ids[0]]
    assert cam.K[0, 0] == 585.0 and cam.K[1, 1] == 585.0
    assert cam.K[0, 2] == 320.0 and cam.K[1, 2] == 240.0
    assert cam.depth_scale_m == pytest.approx(0.001)
    Intrinsics(cam.K, 640, 480).validate(str(kitchen_scene))


def test_kitchen_depth_backprojects_exactly(kitchen_scene: Path) -> None:
    cams = read_scene_camera(kitchen_scene)
    fid = next(iter(cams))
    cam = cams[fid]
    depth = read_depth(kitchen_scene, fid, cam.depth_scale_m)
    assert depth.shape == (480, 640) and depth.dtype == np.float32
    valid = depth > 0
    assert valid.mean() > 0.5
    # A kitchen seen by a Kinect: depths between ~0.4 m and ~5 m.
    assert 0.3 < np.percentile(depth[valid], 1) and np.percentile(depth[valid], 99) < 6.0
    assert 0.8 < np.median(depth[valid]) < 4.0
    pts, pix = backproject_depth(depth, cam.K)
    assert len(pts) == valid.sum()
    uv = project_points(pts, cam.K)
    np.testing.assert_allclose(uv, pix[:, ::-1].astype(np.float64), atol=1e-6)
    np.testing.assert_array_equal(np.round(uv).astype(np.int64), pix[:, ::-1])


def test_intrinsics_of_another_resolution_are_rejected() -> None:
    """K of a 320x288 sensor on a 160x144 image: cx = 159.5 lies inside the small image but
    at its edge, which no real camera has."""
    from selfpose.camera import Intrinsics
    from selfpose.errors import InputError

    K = Intrinsics.from_fov(320, 288, 252).K
    with pytest.raises(InputError, match="mismatch"):
        Intrinsics(K, 160, 144).validate("scene_camera.json")
    Intrinsics(K, 320, 288).validate()
