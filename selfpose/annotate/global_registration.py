"""Global registration of a model to the fused multi-view cloud, without an initial pose.

Stage 6's first estimate of ``T_world_obj`` comes from the per-view poses (stage 3 + local
ICP). When the pose model is weak (a champion trained on the simulation alone, before any
fine-tuning), too few views converge and that estimate fails. Then the object is found
once per scene instead: the segmented points of every tracked view are fused in the world
frame, the floor plane and stray clusters are removed, and the model is registered to
that cloud by FPFH feature matching (Open3D features) and a seeded RANSAC over the
matches (deterministic: same input, same pose), the best hypotheses refined by ICP and
ranked by how well the fused points fit the model.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
import open3d as o3d
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from selfpose.camera import backproject_depth
from selfpose.geometry import fit_rigid_transforms, invert_transform, transform_points

_REG = o3d.pipelines.registration


@dataclass(frozen=True)
class Hypothesis:
    """A registration result: ``T_world_obj`` (4, 4), fitness (share of the fused points
    within one feature voxel of the model) and the ICP inlier RMSE (metres)."""

    T_world_obj: NDArray[np.float64]
    fitness: float
    inlier_rmse: float


def fuse_segmented_views(
    views: Iterable[tuple[NDArray[np.float32], NDArray[np.float64], NDArray[np.bool_], NDArray[np.float64]]],
    voxel_m: float,
) -> NDArray[np.float64]:
    """World-frame points (M, 3) of ``views`` = (depth (H, W) m, K (3, 3), mask (H, W) bool,
    T_world_cam (4, 4)), voxel-downsampled."""
    pts = [transform_points(T, backproject_depth(d, K, m)[0]) for d, K, m, T in views]
    pts = [p for p in pts if len(p)]
    if not pts:
        return np.zeros((0, 3))
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.concatenate(pts)))
    return np.asarray(pcd.voxel_down_sample(voxel_m).points)


CLUSTER_VOXELS_PER_EPS = 3  # the cloud is clustered at this many voxels per DBSCAN radius


def cluster_labels(points: NDArray[np.float64], eps_m: float, min_points: int) -> NDArray[np.int64]:
    """DBSCAN (Open3D) cluster labels of (N, 3) points, metres, -1 for noise: computed on the
    cloud voxelised at ``eps_m / CLUSTER_VOXELS_PER_EPS``, each point taking its nearest voxel
    centre's label (``min_points`` counts voxel centres). The clusters of a fused cloud much
    denser than ``eps_m`` at a fraction of DBSCAN's cost on every point; a cloud no denser
    than that voxel is clustered as it is."""
    if len(points) == 0:
        return np.zeros(0, dtype=np.int64)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    coarse = pcd.voxel_down_sample(eps_m / CLUSTER_VOXELS_PER_EPS)
    if len(coarse.points) >= 0.8 * len(points):
        return np.asarray(pcd.cluster_dbscan(eps_m, min_points), dtype=np.int64)
    labels = np.asarray(coarse.cluster_dbscan(eps_m, min_points), dtype=np.int64)
    _, nearest = cKDTree(np.asarray(coarse.points)).query(points, k=1)
    return labels[nearest]


def clean_object_cloud(points: NDArray[np.float64], diameter_m: float, plane_distance_m: float,
                       cluster_eps_m: float, min_points: int = 10) -> NDArray[np.float64]:
    """Drop the dominant plane when it is wider than the object (a floor or table that the
    segmentation let in, not a face of the object), then keep the Euclidean clusters
    (:func:`cluster_labels`) near the largest one: the object, without stray segments.
    Deterministic (seeded)."""
    if len(points) < min_points:
        return points
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    o3d.utility.random.seed(0)
    _, inliers = pcd.segment_plane(plane_distance_m, 3, 500)
    plane = points[inliers]
    if len(plane) and np.linalg.norm(plane.max(0) - plane.min(0)) > 1.5 * diameter_m:
        pcd = pcd.select_by_index(inliers, invert=True)
    if len(pcd.points) < min_points:
        return np.asarray(pcd.points)
    pts = np.asarray(pcd.points)
    labels = cluster_labels(pts, cluster_eps_m, min_points)
    if (labels >= 0).sum() == 0:
        return pts
    biggest = np.bincount(labels[labels >= 0]).argmax()
    centre = pts[labels == biggest].mean(0)
    keep = [k for k in np.unique(labels[labels >= 0])
            if np.linalg.norm(pts[labels == k].mean(0) - centre) < 0.75 * diameter_m]
    return pts[np.isin(labels, keep)]


def _fpfh(points: NDArray[np.float64], voxel_m: float) -> tuple[o3d.geometry.PointCloud, NDArray[np.float64]]:
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points)).voxel_down_sample(voxel_m)
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2.5 * voxel_m, max_nn=30))
    feat = _REG.compute_fpfh_feature(pcd, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel_m, max_nn=100))
    return pcd, np.asarray(feat.data).T


def ransac_hypotheses(
    model_points: NDArray[np.float64], scene_points: NDArray[np.float64], voxel_m: float,
    iterations: int = 20000, n_best: int = 8, seed: int = 0,
) -> list[NDArray[np.float64]]:
    """Pose hypotheses ``T_scene_model`` (best first) from FPFH matches and a seeded RANSAC.

    Matches: mutual nearest neighbours in FPFH space (all nearest neighbours, both ways,
    when fewer than 30 are mutual). RANSAC: triples of matches with consistent edge
    lengths, Kabsch fits, scored by the number of matches within 1.5 voxels."""
    src, fs = _fpfh(model_points, voxel_m)
    dst, fd = _fpfh(scene_points, voxel_m)
    ps, pd = np.asarray(src.points), np.asarray(dst.points)
    if len(ps) < 3 or len(pd) < 3:
        return []
    _, s2d = cKDTree(fd).query(fs, k=1)
    _, d2s = cKDTree(fs).query(fd, k=1)
    mutual = np.nonzero(d2s[s2d] == np.arange(len(ps)))[0]
    if len(mutual) >= 30:  # mutual nearest neighbours in feature space: a higher inlier ratio
        pairs = np.stack([mutual, s2d[mutual]], 1)
    else:
        pairs = np.unique(np.concatenate([np.stack([np.arange(len(ps)), s2d], 1),
                                          np.stack([d2s, np.arange(len(pd))], 1)]), axis=0)
    A, B = ps[pairs[:, 0]], pd[pairs[:, 1]]
    rng = np.random.default_rng(seed)
    best: list[tuple[int, NDArray[np.float64]]] = []
    batch = 500
    for _ in range(max(1, iterations // batch)):
        idx = rng.integers(0, len(pairs), size=(batch, 3))
        Pa, Pb = A[idx], B[idx]
        la = np.linalg.norm(Pa - np.roll(Pa, 1, axis=1), axis=2)
        lb = np.linalg.norm(Pb - np.roll(Pb, 1, axis=1), axis=2)
        ok = np.all(np.minimum(la, lb) > 0.9 * np.maximum(la, lb), axis=1) & np.all(la > 2 * voxel_m, axis=1)
        if not ok.any():
            continue
        T = fit_rigid_transforms(Pa[ok], Pb[ok])
        moved = np.einsum("bij,nj->bni", T[:, :3, :3], A) + T[:, None, :3, 3]
        score = (np.linalg.norm(moved - B[None], axis=2) < 1.5 * voxel_m).sum(1)
        for k in np.argsort(-score)[:n_best]:
            best.append((int(score[k]), T[k]))
        best = sorted(best, key=lambda st: -st[0])[: 4 * n_best]
    return _distinct([T for _, T in best], voxel_m)[:n_best]


def _distinct(Ts: list[NDArray[np.float64]], voxel_m: float) -> list[NDArray[np.float64]]:
    """Drop hypotheses within 10 degrees and 2 voxels of a better one."""
    out: list[NDArray[np.float64]] = []
    for T in Ts:
        if all(np.linalg.norm(T[:3, 3] - U[:3, 3]) > 2 * voxel_m
               or np.arccos(np.clip((np.trace(T[:3, :3].T @ U[:3, :3]) - 1) / 2, -1, 1)) > np.deg2rad(10)
               for U in out):
            out.append(T)
    return out


def register_globally(
    model_points: NDArray[np.float64], scene_points: NDArray[np.float64], refine, voxel_m: float,
    iterations: int = 20000, n_best: int = 8, seed: int = 0,
) -> list[Hypothesis]:
    """Hypotheses for ``T_world_obj`` of a model (points (N, 3), object frame) in a world
    cloud (M, 3), each refined by ``refine(T_world_obj) -> (T, fitness, rmse)`` (stage 6's
    ICP of the fused cloud to the model), best first by the share of fused points within
    ``voxel_m`` of the model, then RMSE."""
    hyps = []
    for T in ransac_hypotheses(model_points, scene_points, voxel_m, iterations, n_best, seed):
        T_ref, fit, rmse = refine(T)
        share = model_fit(model_points, scene_points, T_ref, voxel_m)
        hyps.append(Hypothesis(T_ref, share, float(rmse)))
    return sorted(hyps, key=lambda h: (-round(h.fitness, 3), h.inlier_rmse))


def model_fit(model_points: NDArray[np.float64], scene_points: NDArray[np.float64],
              T_world_obj: NDArray[np.float64], threshold_m: float) -> float:
    """Share of scene points within ``threshold_m`` of the model placed at ``T_world_obj``."""
    if len(scene_points) == 0:
        return 0.0
    d, _ = cKDTree(model_points).query(transform_points(invert_transform(T_world_obj), scene_points), k=1)
    return float(np.mean(d < threshold_m))
