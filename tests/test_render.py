"""Ray-cast renderer: depth lies on the true surface and pixels follow the integer-centre
convention of K (no half-pixel bias), checked by back-projecting rendered depth."""

from __future__ import annotations

import numpy as np
import pytest

from selfpose.camera import backproject_depth, project_points
from selfpose.geometry import (
    axis_angle_to_matrix,
    look_at,
    make_transform,
    transform_points,
)
from selfpose.render import SceneRenderer, mask_bbox, render_object_depth

W, H = 80, 60
K = np.array([[70.0, 0.0, 39.5], [0.0, 70.0, 29.5], [0.0, 0.0, 1.0]])


def box_mesh(lo, hi) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned box [lo, hi] (metres): 8 vertices, 12 outward-facing triangles."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    v = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    f = np.array(
        [
            [0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5],  # x = lo, x = hi
            [0, 4, 5], [0, 5, 1], [2, 3, 7], [2, 7, 6],  # y = lo, y = hi
            [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3],  # z = lo, z = hi
        ]
    )
    return v, f


def quad(corners) -> tuple[np.ndarray, np.ndarray]:
    return np.asarray(corners, float), np.array([[0, 1, 2], [0, 2, 3]])


def box_surface_distance(p: np.ndarray, lo, hi) -> np.ndarray:
    """Distance of (N, 3) points to the surface of the box [lo, hi]."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    c, e = (lo + hi) / 2, (hi - lo) / 2
    q = np.abs(p - c) - e
    outside = np.linalg.norm(np.maximum(q, 0), axis=1)
    inside = np.minimum(q.max(axis=1), 0)
    return np.abs(outside + inside)


def test_fronto_parallel_plane_depth_is_constant() -> None:
    r = SceneRenderer()
    r.add_mesh(*quad([[-5, -5, 2.0], [5, -5, 2.0], [5, 5, 2.0], [-5, 5, 2.0]]))
    out = r.render(K, W, H, np.eye(4))
    assert out.depth.shape == (H, W) and out.depth.dtype == np.float32
    assert np.all(out.geometry == 0)
    np.testing.assert_allclose(out.depth, 2.0, atol=1e-5)
    np.testing.assert_allclose(np.abs(out.normal_world[..., 2]), 1.0, atol=1e-6)


def test_tilted_plane_backprojects_onto_the_plane() -> None:
    # Plane through (0, 0, 2) with normal n, seen from a camera away from the origin.
    n = np.array([0.3, -0.2, 1.0])
    n /= np.linalg.norm(n)
    p0 = np.array([0.0, 0.0, 2.0])
    a = np.cross(n, [1.0, 0, 0])
    a /= np.linalg.norm(a)
    b = np.cross(n, a)
    corners = [p0 + 6 * (sa * a + sb * b) for sa, sb in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
    r = SceneRenderer()
    r.add_mesh(*quad(corners))
    T_world_cam = make_transform(axis_angle_to_matrix([0.1, -0.15, 0.05]), [0.2, -0.1, -0.3])
    out = r.render(K, W, H, T_world_cam)
    assert (out.depth > 0).all()
    pts_cam, _ = backproject_depth(out.depth, K)
    pts_world = transform_points(T_world_cam, pts_cam)
    np.testing.assert_allclose((pts_world - p0) @ n, 0.0, atol=1e-4)


def test_box_depth_lies_on_the_box_surface() -> None:
    lo, hi = [-0.3, -0.2, -0.15], [0.3, 0.25, 0.15]
    r = SceneRenderer()
    idx = r.add_mesh(*box_mesh(lo, hi))
    T_world_cam = look_at([1.2, -1.5, 0.9], [0.0, 0.0, 0.0])
    out = r.render(K, W, H, T_world_cam)
    m = out.mask(idx)
    assert 200 < m.sum() < W * H
    assert np.array_equal(m, out.depth > 0)
    assert np.all(out.primitive[m] >= 0) and np.all(out.primitive[~m] == -1)
    assert np.all(out.geometry[~m] == -1)
    pts_cam, _ = backproject_depth(out.depth, K)
    pts_world = transform_points(T_world_cam, pts_cam)
    assert box_surface_distance(pts_world, lo, hi).max() < 1e-4


def test_pixel_centre_convention_has_no_half_pixel_bias() -> None:
    # A fronto-parallel rectangle whose edges project to u in [20.25, 29.75] and
    # v in [10.25, 15.75]: under the integer-centre convention pixels 21..29 x 11..15 are hit
    # (rays through u + 0.5 would give 20..29 x 10..15 instead).
    z = 1.5
    u0, u1, v0, v1 = 20.25, 29.75, 10.25, 15.75

    def X(u: float) -> float:
        return (u - K[0, 2]) * z / K[0, 0]

    def Y(v: float) -> float:
        return (v - K[1, 2]) * z / K[1, 1]

    corners = np.array([[X(u0), Y(v0), z], [X(u1), Y(v0), z], [X(u1), Y(v1), z], [X(u0), Y(v1), z]])
    np.testing.assert_allclose(project_points(corners[:1], K), [[u0, v0]], atol=1e-12)
    r = SceneRenderer()
    idx = r.add_mesh(*quad(corners))
    out = r.render(K, W, H, np.eye(4))
    assert mask_bbox(out.mask(idx)) == [21, 11, 9, 5]


def test_thin_box_hits_exactly_the_pixel_its_centre_projects_to() -> None:
    # A 0.8 x 0.8 px square centred on the 3D point that projects to pixel (u, v) = (57, 13):
    # only that pixel's centre ray hits it.
    z = 2.0
    centre = np.array([(57 - K[0, 2]) * z / K[0, 0], (13 - K[1, 2]) * z / K[1, 1], z])
    np.testing.assert_allclose(project_points(centre[None], K), [[57.0, 13.0]], atol=1e-12)
    half = 0.4 * z / K[0, 0]
    corners = centre + np.array([[-half, -half, 0], [half, -half, 0], [half, half, 0], [-half, half, 0]])
    depth = render_object_depth(*quad(corners), np.eye(4), K, W, H)
    assert np.argwhere(depth > 0).tolist() == [[13, 57]]
    assert depth[13, 57] == pytest.approx(z, abs=1e-5)


def test_occlusion_and_geometry_indices() -> None:
    r = SceneRenderer()
    back = r.add_mesh(*quad([[-5, -5, 3.0], [5, -5, 3.0], [5, 5, 3.0], [-5, 5, 3.0]]))
    front = r.add_posed_mesh(*box_mesh([-0.2, -0.2, -0.2], [0.2, 0.2, 0.2]), make_transform(np.eye(3), [0, 0, 1.5]))
    out = r.render(K, W, H, np.eye(4))
    assert (back, front) == (0, 1)
    assert out.geometry[30, 40] == front and out.depth[30, 40] == pytest.approx(1.3, abs=1e-5)
    assert out.geometry[0, 0] == back and out.depth[0, 0] == pytest.approx(3.0, abs=1e-5)
    assert out.mask(front).sum() + out.mask(back).sum() == W * H


def test_render_object_depth_matches_posed_scene() -> None:
    v, f = box_mesh([-0.1, -0.1, -0.1], [0.1, 0.1, 0.1])
    T_cam_obj = make_transform(axis_angle_to_matrix([0.3, 0.5, -0.2]), [0.05, -0.02, 0.9])
    d1 = render_object_depth(v, f, T_cam_obj, K, W, H)
    T_world_cam = look_at([0.5, 0.4, -0.2], [0, 0, 1])
    r = SceneRenderer()
    r.add_posed_mesh(v, f, T_world_cam @ T_cam_obj)
    d2 = r.render(K, W, H, T_world_cam).depth
    np.testing.assert_allclose(d1, d2, atol=1e-4)
    assert (d1 > 0).sum() > 100


def test_mask_bbox() -> None:
    m = np.zeros((10, 12), dtype=bool)
    assert mask_bbox(m) == [-1, -1, -1, -1]
    m[2:5, 3:9] = True
    assert mask_bbox(m) == [3, 2, 6, 3]
    m[9, 11] = True
    assert mask_bbox(m) == [3, 2, 9, 8]
