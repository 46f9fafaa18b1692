"""Point-to-plane ICP against a target with a prebuilt KD-tree (numpy + scipy), and with
projective data association against a ray-cast model (:func:`projective_icp`).

Open3D's ``registration_icp`` rebuilds the target's KD-tree on every call; registering
hundreds of frames to one scene map that way costs ~50 ms a call. Here the tree is built
once and each Gauss-Newton step is a vectorised query plus a 6x6 solve.

Also the per-frame parallelism the annotation stages share: :func:`ordered_map` runs a pure
per-item function on a few threads (Open3D, scipy's KD-tree queries and numpy's large
kernels release the GIL) and returns the results in the items' order, and
:func:`open3d_single_threaded` keeps each Open3D call on its calling thread, so that its
reductions, and with them the results, do not depend on thread timing.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass
from typing import TypeVar

import numpy as np
import open3d as o3d
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from selfpose.camera import camera_rays
from selfpose.geometry import axis_angle_to_matrix, make_transform
from selfpose.render import box_intrinsics

A = TypeVar("A")
B = TypeVar("B")


_single = {"depth": 0, "before": 0}
_single_lock = threading.Lock()


@contextmanager
def open3d_single_threaded() -> Iterator[None]:
    """Inside the block Open3D uses one thread per call (process-wide limit, restored when the
    last of overlapping blocks, from any thread, exits). Open3D's multi-threaded reductions
    (ICP, odometry, pose graphs) sum in an order that depends on thread timing, so their
    results differ in the last bits run to run; single-threaded calls, several in parallel
    from :func:`ordered_map`, are deterministic and about as fast on few cores."""
    with _single_lock:
        if _single["depth"] == 0:
            _single["before"] = o3d.utility.get_max_threads()
            o3d.utility.set_max_threads(1)
        _single["depth"] += 1
    try:
        yield
    finally:
        with _single_lock:
            _single["depth"] -= 1
            if _single["depth"] == 0:
                # get_max_threads reports the hardware concurrency when no limit was set: restore "no limit"
                before = _single["before"]
                o3d.utility.set_max_threads(0 if before >= (os.cpu_count() or 1) else before)


def ordered_map(fn: Callable[[A], B], items: Sequence[A], workers: int) -> list[B]:
    """``[fn(x) for x in items]`` computed on up to ``workers`` threads; the results are in
    the items' order whatever the threads' timing (``fn`` must not depend on shared mutable
    state). ``workers`` <= 1 runs in the calling thread."""
    with worker_pool(min(workers, len(items))) as pool_map:
        return pool_map(fn, items)


@contextmanager
def worker_pool(workers: int) -> Iterator[Callable[[Callable[[A], B], Sequence[A]], list[B]]]:
    """A map like :func:`ordered_map` whose ``workers`` threads start once and serve every
    call inside the ``with`` block (for many short maps in a row); the mapped function must
    not itself map on the same pool."""
    if workers <= 1:
        yield lambda fn, items: [fn(x) for x in items]
        return
    with ThreadPoolExecutor(max_workers=workers) as ex:
        yield lambda fn, items: [fn(x) for x in items] if len(items) <= 1 else list(ex.map(fn, items))


@dataclass
class IndexedTarget:
    """Target surface: (M, 3) points, (M, 3) unit normals, a KD-tree over the points."""

    points: NDArray[np.float64]
    normals: NDArray[np.float64]
    tree: cKDTree

    @staticmethod
    def build(points: NDArray, normals: NDArray) -> IndexedTarget:
        p = np.asarray(points, dtype=np.float64)
        return IndexedTarget(p, np.asarray(normals, dtype=np.float64), cKDTree(p))


def tukey_point_to_plane_step(
    p: NDArray[np.float64], n: NDArray[np.float64], r: NDArray[np.float64], k: float
) -> NDArray[np.float64] | None:
    """One Gauss-Newton step of point-to-plane ICP: (6,) [rotation vector, translation] that
    moves the (N, 3) points ``p`` onto the planes (unit normals ``n``) they are ``r`` (N,)
    in front of, Tukey-weighted with k = ``k`` metres; None with fewer than 6 inliers."""
    w = np.where(np.abs(r) < k, (1 - (r / k) ** 2) ** 2, 0.0)
    if (w > 0).sum() < 6:
        return None
    J = np.concatenate([np.cross(p, n), n], axis=1)
    try:
        return -np.linalg.solve((J * w[:, None]).T @ J + 1e-9 * np.eye(6), (J * w[:, None]).T @ r)
    except np.linalg.LinAlgError:
        return None


def point_to_plane_icp(
    source: NDArray[np.float64],
    target: IndexedTarget,
    T_init: NDArray[np.float64],
    thresholds: Sequence[float],
    iterations: int = 10,
    min_step: float = 2e-5,
) -> tuple[NDArray[np.float64], float, float]:
    """Register (N, 3) ``source`` to ``target``; returns (T_target_source (4, 4), fitness,
    inlier RMSE m). Per scale, correspondences are nearest neighbours within the threshold,
    weighted with a Tukey kernel (k = threshold) on the point-to-plane residual. Fitness is
    the share of source points within the last threshold (point-to-plane, nearest point
    within 3 x threshold)."""
    src = np.asarray(source, dtype=np.float64)
    T = np.asarray(T_init, dtype=np.float64).copy()
    if len(src) == 0:
        return T, 0.0, float("nan")
    for thr in thresholds:
        for _ in range(iterations):
            p = src @ T[:3, :3].T + T[:3, 3]
            d, idx = target.tree.query(p, distance_upper_bound=3 * thr)
            ok = np.isfinite(d)
            if ok.sum() < 6:
                break
            p, q, n = p[ok], target.points[idx[ok]], target.normals[idx[ok]]
            x = tukey_point_to_plane_step(p, n, np.einsum("nd,nd->n", p - q, n), thr)
            if x is None:
                break
            T = make_transform(axis_angle_to_matrix(x[:3]), x[3:]) @ T
            if np.linalg.norm(x) < min_step:
                break
    p = src @ T[:3, :3].T + T[:3, 3]
    d, idx = target.tree.query(p, distance_upper_bound=3 * thresholds[-1])
    ok = np.isfinite(d)
    r = np.full(len(p), np.inf)
    r[ok] = np.abs(np.einsum("nd,nd->n", p[ok] - target.points[idx[ok]], target.normals[idx[ok]]))
    inl = r < thresholds[-1]
    rmse = float(np.sqrt(np.mean(r[inl] ** 2))) if inl.any() else float("nan")
    return T, float(inl.mean()), rmse


class ModelRaycaster:
    """Ray-casts one object model's mesh (object frame, metres) with Open3D's
    RaycastingScene: the data association of :func:`projective_icp`. Built (and committed,
    so that threads may cast at once) on construction."""

    def __init__(self, vertices: NDArray, faces: NDArray) -> None:
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor(np.asarray(vertices, np.float32)),
                                 o3d.core.Tensor(np.asarray(faces, np.uint32)))
        self.cast(np.zeros((1, 3)), np.array([[0.0, 0.0, 1.0]]))

    def cast(self, origins: NDArray, directions: NDArray) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """First hits of (N, 3) rays (object frame): (N,) ray parameter t (inf = no hit, in
        units of the direction's length) and (N, 3) unit face normals of the hits."""
        rays = np.concatenate([np.broadcast_to(origins, directions.shape), directions], axis=1)
        ans = self.scene.cast_rays(o3d.core.Tensor(rays.astype(np.float32)), nthreads=1)
        return ans["t_hit"].numpy().astype(np.float64), ans["primitive_normals"].numpy().astype(np.float64)

    def depth(self, K: NDArray, width: int, height: int, T_cam_obj: NDArray, box: Sequence[float] | None
              ) -> NDArray[np.float32]:
        """(height, width) float32 depth (metres, 0 = no model) of the model placed at
        ``T_cam_obj`` (4, 4), cast through the pixel centres of ``box`` ([x, y, w, h], pixels;
        None: an empty image) only, with intrinsics ``K`` (3, 3)."""
        out = np.zeros((height, width), np.float32)
        if box is None:
            return out
        x0, y0, w, h = (int(v) for v in box)
        d_cam = camera_rays(box_intrinsics(K, (x0, y0, x0 + w, y0 + h)), w, h).reshape(-1, 3)  # the box's rays only
        T_obj_cam = np.linalg.inv(np.asarray(T_cam_obj, dtype=np.float64))
        t, _ = self.cast(T_obj_cam[:3, 3], d_cam @ T_obj_cam[:3, :3].T)  # rays with z = 1: t is the depth
        out[y0:y0 + h, x0:x0 + w] = np.where(np.isfinite(t), t, 0.0).reshape(h, w)
        return out


def projective_residuals(
    points_cam: NDArray[np.float64], caster: ModelRaycaster, T_obj_cam: NDArray[np.float64]
) -> tuple[NDArray[np.bool_], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Projective data association of (N, 3) camera-frame depth points at ``T_obj_cam``:
    (hit (N,) bool: the pixel's ray meets the model, p (M, 3) the hitting points and n (M, 3)
    the hit faces' normals, both object frame, r (M,) signed point-to-plane residuals, m)."""
    d = (points_cam / points_cam[:, 2:3]) @ T_obj_cam[:3, :3].T
    t, n = caster.cast(T_obj_cam[:3, 3], d)
    hit = np.isfinite(t)
    p = points_cam[hit] @ T_obj_cam[:3, :3].T + T_obj_cam[:3, 3]
    q = T_obj_cam[:3, 3] + d[hit] * t[hit, None]
    return hit, p, n[hit], np.einsum("nd,nd->n", p - q, n[hit])


def projective_icp(
    points_cam: NDArray[np.float64],
    caster: ModelRaycaster,
    T_obj_cam: NDArray[np.float64],
    thresholds: Sequence[float],
    iterations: int = 5,
    min_step: float = 2e-5,
) -> tuple[NDArray[np.float64], float, float]:
    """Point-to-plane ICP of a depth image's (N, 3) camera-frame points to a model with
    projective data association: each point's partner is where its own camera ray hits the
    model at the current pose (ray-cast, not the nearest model point). The sensor's noise
    lies along that ray, so the partner is on the surface the pixel sees and the estimate
    is unbiased; nearest-point association lets noisy points near edges pick other faces,
    which shifts a single view's pose by millimetres at 2-3 m (noise ~1 cm).

    Per scale, Tukey weights (k = threshold) on the point-to-plane residual. Returns
    (T_obj_cam (4, 4), fitness = share of points hitting the model within the last
    threshold, inlier RMSE m)."""
    P = np.asarray(points_cam, dtype=np.float64)
    T = np.asarray(T_obj_cam, dtype=np.float64).copy()
    if len(P) == 0:
        return T, 0.0, float("nan")
    for thr in thresholds:
        for _ in range(iterations):
            _, p, n, r = projective_residuals(P, caster, T)
            x = tukey_point_to_plane_step(p, n, r, thr)
            if x is None:
                break
            T = make_transform(axis_angle_to_matrix(x[:3]), x[3:]) @ T
            if np.linalg.norm(x) < min_step:
                break
    _, _, _, r = projective_residuals(P, caster, T)
    inl = np.abs(r) < thresholds[-1]
    rmse = float(np.sqrt(np.mean(r[inl] ** 2))) if inl.any() else float("nan")
    return T, float(inl.sum() / len(P)), rmse


def information_matrix(points: NDArray[np.float64]) -> NDArray[np.float64]:
    """(6, 6) information of a registration from its (N, 3) inlier points in the frame of the
    pose-graph edge's source node: Open3D's edge misalignment ``X^-1 T_target^-1 T_source`` is a
    motion of that frame. Sum of G^T G with G = [-[p]x, I]."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    G = np.zeros((len(p), 3, 6))
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    G[:, 0, 1], G[:, 0, 2] = z, -y
    G[:, 1, 0], G[:, 1, 2] = -z, x
    G[:, 2, 0], G[:, 2, 1] = y, -x
    G[:, :, 3:] = np.eye(3)
    return np.einsum("nki,nkj->ij", G, G)
