"""Support surfaces in a real captured scene, and where to stand an object on one.

The real depth frames are fused into one world point cloud with their reference camera
poses; RANSAC finds planes, each cut to its largest connected patch; a roughly horizontal
patch (normal within a tilt of the gravity estimate) holds the object. Gravity is unknown
in a capture: "up" is estimated from the cameras (a hand-held or head-mounted camera rolls
little, so its x axes are nearly horizontal: up is the direction most orthogonal to all of
them, signed like the cameras' mean -y axis; with too little spread in the x axes the
mean -y axis is used itself), then refined to the normal of the largest plane within
35 deg of it (``selfpose.sim.composite.UP_REFINE_DEG``) (floors and table tops are level).

All points and poses are world frame, metres; planes satisfy ``n . x + offset = 0`` with
``n`` the unit normal on the side the cameras look from (the "up" side).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from selfpose.config import NoiseConfig


def gravity_up(T_world_cams: ArrayLike) -> NDArray[np.float64]:
    """(3,) unit "up" in the world from (N, 4, 4) camera poses ``T_world_cam`` (OpenCV
    cameras, y down): the least-squares direction orthogonal to every camera x axis, signed
    to agree with the mean camera -y axis; the mean -y axis itself when the x axes do not
    pin it down (smallest two eigenvalues of their scatter within a factor 4)."""
    T = np.asarray(T_world_cams, dtype=np.float64).reshape(-1, 4, 4)
    mean_up = -T[:, :3, 1].mean(0)
    mean_up /= np.linalg.norm(mean_up)
    xs = T[:, :3, 0]
    w, V = np.linalg.eigh(xs.T @ xs)
    if w[1] < 4 * w[0] or len(T) < 3:
        return mean_up
    g = V[:, 0]
    return g * np.sign(g @ mean_up) if g @ mean_up != 0 else g


@dataclass
class Plane:
    """A planar patch: unit ``normal`` (3,) on the up side, ``offset`` (n . x + offset = 0,
    metres) and ``points`` (M, 3) its inlier points (world, metres, one connected patch)."""

    normal: NDArray[np.float64]
    offset: float
    points: NDArray[np.float64]

    def height(self, points: ArrayLike) -> NDArray[np.float64]:
        """Signed distance (metres, positive on the up side) of (N, 3) world points."""
        return np.asarray(points, dtype=np.float64) @ self.normal + self.offset

    def tilt_deg(self, up: ArrayLike) -> float:
        """Angle (degrees) between the normal and the (3,) unit ``up``."""
        return float(np.degrees(np.arccos(np.clip(self.normal @ np.asarray(up, dtype=np.float64), -1, 1))))

    def frame(self, up: ArrayLike) -> NDArray[np.float64]:
        """``T_world_plane`` (4, 4): z along the normal, origin at the patch centroid on the
        plane, x the projection of the world axis least aligned with ``up``."""
        n = self.normal
        c = self.points.mean(0)
        c = c - (c @ n + self.offset) * n
        a = np.eye(3)[int(np.argmin(np.abs(np.asarray(up, dtype=np.float64))))]
        x = a - (a @ n) * n
        x /= np.linalg.norm(x)
        T = np.eye(4)
        T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, np.cross(n, x), n, c
        return T


def segment_planes(
    points: ArrayLike,
    up: ArrayLike,
    distance_m: float,
    max_planes: int,
    min_points: int,
    cluster_m: float,
    seed: int = 0,
) -> list[Plane]:
    """Up to ``max_planes`` planar patches of a (N, 3) world cloud (metres), found one after
    the other by RANSAC (``distance_m`` inlier distance) and cut to their largest connected
    part (DBSCAN, ``cluster_m``); each patch's points leave the cloud before the next search.
    Normals are signed towards ``up`` (3,). Patches of fewer than ``min_points`` are dropped."""
    import open3d as o3d

    o3d.utility.random.seed(int(seed))
    up = np.asarray(up, dtype=np.float64)
    rest = np.asarray(points, dtype=np.float64)
    planes: list[Plane] = []
    for _ in range(max_planes * 2):  # a plane whose largest patch is too small still costs a try
        if len(planes) >= max_planes or len(rest) < max(min_points, 3):
            break
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(rest))
        (a, b, c, d), inl = pc.segment_plane(distance_m, 3, 500)
        inl = np.asarray(inl, dtype=np.int64)
        labels = np.asarray(pc.select_by_index(inl).cluster_dbscan(cluster_m, 4))
        if labels.max(initial=-1) < 0:
            rest = np.delete(rest, inl, axis=0)
            continue
        big = np.bincount(labels[labels >= 0]).argmax()
        patch = inl[labels == big]
        n = np.array([a, b, c], dtype=np.float64)
        scale = np.linalg.norm(n)
        n, d = n / scale, d / scale
        if n @ up < 0:
            n, d = -n, -d
        if len(patch) >= min_points:
            planes.append(Plane(n, float(d), rest[patch]))
        rest = np.delete(rest, patch, axis=0)
    return planes


def refine_up(planes: Sequence[Plane], up: ArrayLike, max_angle_deg: float) -> NDArray[np.float64]:
    """(3,) unit up: the normal of the plane with the most points among those within
    ``max_angle_deg`` of the camera estimate ``up`` (floors and table tops are level, and a
    short capture's cameras may not pin gravity down); ``up`` itself when none is."""
    up = np.asarray(up, dtype=np.float64)
    near = [p for p in planes if p.tilt_deg(up) <= max_angle_deg]
    return max(near, key=lambda p: len(p.points)).normal.copy() if near else up / np.linalg.norm(up)


def horizontal_planes(planes: Sequence[Plane], up: ArrayLike, max_tilt_deg: float) -> list[Plane]:
    """The planes whose normal is within ``max_tilt_deg`` of ``up``, most aligned first."""
    keep = [p for p in planes if p.tilt_deg(up) <= max_tilt_deg]
    return sorted(keep, key=lambda p: p.tilt_deg(up))


def fuse_points(
    depths_m: Sequence[NDArray[np.float32]],
    T_world_cams: Sequence[NDArray[np.float64]],
    K: ArrayLike,
    stride_px: int,
    voxel_m: float,
    max_depth_m: float,
) -> NDArray[np.float64]:
    """One (N, 3) world point cloud (metres) from (H, W) depth images (metres, 0 = missing)
    and their ``T_world_cam``: every ``stride_px``-th pixel up to ``max_depth_m``, back-projected
    at K (3, 3), then voxel-downsampled (``voxel_m``)."""
    import open3d as o3d

    from selfpose.camera import backproject_depth
    from selfpose.geometry import transform_points

    K = np.asarray(K, dtype=np.float64)
    chunks = []
    for d, T in zip(depths_m, T_world_cams, strict=True):
        sub = np.asarray(d, dtype=np.float32)[::stride_px, ::stride_px]
        Ks = K.copy()
        Ks[:2] /= stride_px
        pts, _ = backproject_depth(sub, Ks, mask=sub < max_depth_m)
        chunks.append(transform_points(T, pts))
    cloud = np.concatenate(chunks) if chunks else np.zeros((0, 3))
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud)).voxel_down_sample(voxel_m)
    return np.asarray(pc.points, dtype=np.float64)


def footprint_kernel(footprint_xy: ArrayLike, cell_m: float) -> NDArray[np.uint8]:
    """(k, k) uint8 kernel, odd k, centred: the cells that the convex hull of (N, 2)
    footprint points (plane frame xy, metres, centred on the placement) covers."""
    import cv2

    p = np.asarray(footprint_xy, dtype=np.float64) / cell_m
    r = int(np.ceil(np.abs(p).max())) + 1
    k = np.zeros((2 * r + 1, 2 * r + 1), dtype=np.uint8)
    hull = cv2.convexHull(np.round(p + r).astype(np.int32))
    cv2.fillConvexPoly(k, hull, 1)
    return k


def free_positions(
    plane: Plane,
    T_world_plane: NDArray[np.float64],
    cloud: ArrayLike,
    footprint_xy: ArrayLike,
    height_m: float,
    cell_m: float,
    clearance_m: float,
) -> NDArray[np.float64]:
    """(M, 2) plane-frame xy (metres) of placements whose footprint (the (N, 2) points
    ``footprint_xy`` around the placement) lies on the patch and is clear of clutter.

    A cell of ``cell_m`` is supported if a patch point falls in it (gaps of one cell
    closed); it is cluttered if a ``cloud`` (N, 3) point in it stands between
    ``clearance_m`` and ``height_m + clearance_m`` above the plane."""
    import cv2

    from selfpose.geometry import invert_transform, transform_points

    T_plane_world = invert_transform(T_world_plane)
    sup_xy = transform_points(T_plane_world, plane.points)[:, :2]
    kernel = footprint_kernel(footprint_xy, cell_m)
    pad = kernel.shape[0]
    lo = sup_xy.min(0) - pad * cell_m
    shape = tuple((np.ceil((sup_xy.max(0) + pad * cell_m - lo) / cell_m)).astype(int) + 1)

    def grid(xy: NDArray[np.float64]) -> NDArray[np.uint8]:
        g = np.zeros(shape, dtype=np.uint8)
        ij = np.floor((xy - lo) / cell_m).astype(int)
        ok = np.all((ij >= 0) & (ij < np.array(shape)), axis=1)
        g[ij[ok, 0], ij[ok, 1]] = 1
        return g

    support = cv2.morphologyEx(grid(sup_xy), cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))
    pc = transform_points(T_plane_world, cloud)
    above = (pc[:, 2] > clearance_m) & (pc[:, 2] < height_m + clearance_m)
    clutter = grid(pc[above, :2])
    # the kernel is indexed (x, y) like the grids; cv2 treats them alike as (row, col)
    ok = (cv2.erode(support, kernel, borderValue=0) > 0) & (cv2.dilate(clutter, kernel) == 0)
    i, j = np.nonzero(ok)
    return lo + (np.stack([i, j], axis=1) + 0.5) * cell_m


def visible_fraction(
    boxes_world: NDArray[np.float64],
    T_world_cams: Sequence[NDArray[np.float64]],
    depths_m: Sequence[NDArray[np.float32]],
    K: ArrayLike,
    margin_px: float,
    min_depth_m: float,
    occlusion_tolerance_m: float,
) -> NDArray[np.float64]:
    """(M,) share of the views in which a candidate object is seen well.

    ``boxes_world`` (M, 8, 3): each candidate's bounding-box corners (world, metres); a view
    (``T_world_cam``, (H, W) real depth in metres, K (3, 3)) sees a candidate well when all
    eight corners lie in front of the camera (beyond ``min_depth_m``) and inside the image
    by ``margin_px``, and the real depth at the projected box centre is missing or not in
    front of the centre by more than ``occlusion_tolerance_m``."""
    from selfpose.geometry import invert_transform

    K = np.asarray(K, dtype=np.float64)
    boxes = np.asarray(boxes_world, dtype=np.float64)
    centres = boxes.mean(1)
    seen = np.zeros(len(boxes), dtype=np.float64)
    for T, d in zip(T_world_cams, depths_m, strict=True):
        h, w = d.shape
        Tcw = invert_transform(T)
        pc = boxes @ Tcw[:3, :3].T + Tcw[:3, 3]
        z = pc[..., 2]
        front = np.all(z > min_depth_m, axis=1)
        uv = pc[..., :2] / np.maximum(z, 1e-6)[..., None] * K[[0, 1], [0, 1]] + K[:2, 2]
        inside = np.all((uv[..., 0] >= margin_px) & (uv[..., 0] <= w - 1 - margin_px)
                        & (uv[..., 1] >= margin_px) & (uv[..., 1] <= h - 1 - margin_px), axis=1)
        cc = centres @ Tcw[:3, :3].T + Tcw[:3, 3]
        cuv = cc[:, :2] / np.maximum(cc[:, 2:3], 1e-6) * K[[0, 1], [0, 1]] + K[:2, 2]
        iu = np.clip(np.rint(cuv[:, 0]).astype(int), 0, w - 1)
        iv = np.clip(np.rint(cuv[:, 1]).astype(int), 0, h - 1)
        real = d[iv, iu]
        clear = (real <= 0) | (real >= cc[:, 2] - occlusion_tolerance_m)
        seen += front & inside & clear
    return seen / max(len(depths_m), 1)


def upright_pose(
    T_world_plane: NDArray[np.float64], xy: ArrayLike, yaw_rad: float, vertices_obj: ArrayLike
) -> NDArray[np.float64]:
    """``T_world_obj`` (4, 4) of a model standing upright (its +z along the plane normal)
    at plane-frame ``xy`` (2,) metres, turned by ``yaw_rad`` about the normal: the centre of
    its xy bounding box over ``xy``, its lowest vertex (min z, (N, 3) object-frame metres)
    on the plane."""
    v = np.asarray(vertices_obj, dtype=np.float64)
    centre = np.array([(v[:, 0].max() + v[:, 0].min()) / 2, (v[:, 1].max() + v[:, 1].min()) / 2, v[:, 2].min()])
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    T_plane_obj = np.eye(4)
    T_plane_obj[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T_plane_obj[:3, 3] = np.array([xy[0], xy[1], 0.0]) - T_plane_obj[:3, :3] @ centre
    return np.asarray(T_world_plane, dtype=np.float64) @ T_plane_obj


def plane_depth_noise(
    depths_m: Sequence[NDArray[np.float32]],
    T_world_cams: Sequence[NDArray[np.float64]],
    K: ArrayLike,
    plane: Plane,
    band_m: float,
    min_pixels: int = 200,
) -> list[tuple[float, float]]:
    """Per view, (median depth z, robust axial sigma) in metres of the real depth on the
    support plane: pixels within ``band_m`` of ``plane`` and near its patch get a plane fitted
    in that view alone (so the reference pose error does not count), refitted four times on
    the pixels within 3 sigma (what lies on the surface is not noise); sigma is 1.4826 x the
    median absolute depth residual along the rays. Views with fewer than ``min_pixels`` such
    pixels are left out."""
    from selfpose.camera import backproject_depth
    from selfpose.geometry import transform_points

    K = np.asarray(K, dtype=np.float64)
    c = plane.points.mean(0)
    radius = float(np.percentile(np.linalg.norm(plane.points - c, axis=1), 95))
    out = []
    for d, T in zip(depths_m, T_world_cams, strict=True):
        pts, _ = backproject_depth(d, K)
        pw = transform_points(T, pts)
        sel = (np.abs(plane.height(pw)) < band_m) & (np.linalg.norm(pw - c, axis=1) < radius)
        p = pts[sel]
        if len(p) < min_pixels:
            continue
        keep = np.ones(len(p), dtype=bool)
        for _ in range(4):  # refit on the inliers: things lying on the surface are not noise
            m = p[keep].mean(0)
            n = np.linalg.svd(p[keep] - m, full_matrices=False)[2][2]
            r = p[:, 2] - (n @ m) / ((p / p[:, 2:3]) @ n)
            sigma = 1.4826 * np.median(np.abs(r[keep] - np.median(r[keep])))
            keep = np.abs(r - np.median(r[keep])) < max(3 * sigma, 1e-3)
            if keep.sum() < min_pixels:
                break
        else:
            out.append((float(np.median(p[keep, 2])), float(sigma)))
    return out


def fit_axial_base(samples: Sequence[tuple[float, float]], noise: NoiseConfig) -> float:
    """``axial_base_m`` (metres) that makes :func:`selfpose.sim.noise.axial_sigma` match the
    measured (z, sigma) ``samples`` with ``noise.axial_quadratic`` kept: the median of
    sigma - quadratic (z - 0.4)^2, at least 0.0005 m; ``noise.axial_base_m`` without samples."""
    if not samples:
        return float(noise.axial_base_m)
    z, s = np.asarray(samples, dtype=np.float64).T
    return float(max(5e-4, np.median(s - noise.axial_quadratic * (z - 0.4) ** 2)))
