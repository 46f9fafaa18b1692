"""GT-free pose estimator by global registration: FPFH features + RANSAC (Open3D) of each
model against the frame's depth cloud, then point-to-plane ICP.

It needs no training, so it serves as the fall-back per-frame estimator of the online
tracker (:class:`selfpose.online.tracker.FrameEstimator`) when no trained 6DPoseCNN is
available. Geometry only: it cannot tell apart poses related by a model symmetry.

Lengths are each model's own (:func:`selfpose.annotate.scale.resolve_online`): before a
pose is known, at the frame's median depth; ICP and its checks at the found pose's depth.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import open3d as o3d
from numpy.typing import NDArray

from selfpose.camera import backproject_depth
from selfpose.config import OnlineConfig
from selfpose.io.models import ObjectModel
from selfpose.online.tracker import (
    MIN_RANGE_M,
    ModelGeometry,
    depth_check,
    frame_points_near,
    icp_refine,
    model_spacing_m,
    sized_for,
)

_REG = o3d.pipelines.registration


@dataclass(frozen=True)
class RegistrationPrediction:
    """One instance found by registration: ``T_cam_obj`` (4, 4); confidence in [0, 1] is the
    share of the model's silhouette that the measured depth confirms."""

    obj_id: int
    T_cam_obj: NDArray[np.float64]
    confidence: float


def _fpfh(pcd: o3d.geometry.PointCloud, voxel: float) -> o3d.pipelines.registration.Feature:
    return _REG.compute_fpfh_feature(pcd, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel, max_nn=100))


class RegistrationEstimator:
    """Detect-and-estimate by FPFH + RANSAC, refine by ICP (implements ``FrameEstimator``)."""

    def __init__(self, models: Sequence[ObjectModel], config: OnlineConfig | None = None) -> None:
        self.config = config or OnlineConfig()
        self._geoms = {m.obj_id: ModelGeometry.from_model(m, model_spacing_m(self.config, m.diameter_m))
                       for m in models}
        self._model_feats: dict[tuple[int, float], tuple[o3d.geometry.PointCloud, _REG.Feature]] = {}

    def _model_features(self, oid: int, voxel_m: float) -> tuple[o3d.geometry.PointCloud, _REG.Feature]:
        """Model ``oid``'s cloud downsampled by ``voxel_m`` with normals, and its FPFH (cached)."""
        key = (oid, voxel_m)
        if key not in self._model_feats:
            down = self._geoms[oid].cloud.voxel_down_sample(voxel_m)
            down.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2.5 * voxel_m, max_nn=30))
            self._model_feats[key] = (down, _fpfh(down, voxel_m))
        return self._model_feats[key]

    def _sized(self, oid: int, depth_m: NDArray[np.float32], K: NDArray[np.float64]) -> OnlineConfig:
        """The config resolved for model ``oid`` at the frame's median valid depth (within
        ``registration.max_range_m``): its range before a pose is known."""
        z = depth_m[(depth_m > 0) & (depth_m < self.config.registration.max_range_m)]
        T = np.eye(4)
        T[2, 3] = float(np.median(z)) if z.size else MIN_RANGE_M
        return sized_for(self.config, self._geoms[oid].diameter_m, T, K)

    def _scene_cloud(self, depth_m: NDArray[np.float32], K: NDArray[np.float64],
                     c: OnlineConfig) -> o3d.geometry.PointCloud:
        """The frame's depth points (camera frame), downsampled, less the dominant plane, with
        normals: lengths of ``c`` (resolved for one model)."""
        r = c.registration
        d = np.where(depth_m < r.max_range_m, depth_m, 0).astype(np.float32)
        pts, _ = backproject_depth(d, K)
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)).voxel_down_sample(r.voxel_m)
        if r.remove_plane and len(pcd.points) > 50:
            _, inliers = pcd.segment_plane(r.plane_distance_m, 3, 500, probability=0.9999)
            if len(inliers) > 0.15 * len(pcd.points):
                pcd = pcd.select_by_index(inliers, invert=True)
        pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2.5 * r.voxel_m, max_nn=30))
        pcd.orient_normals_towards_camera_location(np.zeros(3))
        return pcd

    def predict(
        self, rgb: NDArray[np.uint8], depth_m: NDArray[np.float32], K: NDArray[np.float64]
    ) -> list[RegistrationPrediction]:
        """Poses of each model in one frame (at most one instance per model).

        rgb is unused (geometry only); depth (H, W) float32 metres; K (3, 3)."""
        K = np.asarray(K, dtype=np.float64)
        depth_m = np.asarray(depth_m, dtype=np.float32)
        scenes: dict[tuple[float, float], tuple[o3d.geometry.PointCloud, _REG.Feature]] = {}
        out = []
        for oid, geom in self._geoms.items():
            c = self._sized(oid, depth_m, K)
            r = c.registration
            key = (r.voxel_m, r.plane_distance_m)
            if key not in scenes:
                cloud = self._scene_cloud(depth_m, K, c)
                scenes[key] = (cloud, _fpfh(cloud, r.voxel_m))
            scene, scene_feat = scenes[key]
            if len(scene.points) < 30:
                continue
            model_down, model_feat = self._model_features(oid, r.voxel_m)
            best: tuple[float, NDArray[np.float64]] | None = None
            for attempt in range(r.attempts):
                o3d.utility.random.seed(r.seed + attempt)
                res = _REG.registration_ransac_based_on_feature_matching(
                    model_down, scene, model_feat, scene_feat, True, 1.5 * r.voxel_m,
                    _REG.TransformationEstimationPointToPoint(False), 3,
                    [_REG.CorrespondenceCheckerBasedOnEdgeLength(0.9),
                     _REG.CorrespondenceCheckerBasedOnDistance(1.5 * r.voxel_m)],
                    _REG.RANSACConvergenceCriteria(r.ransac_iterations, r.ransac_confidence),
                )
                T = np.asarray(res.transformation, dtype=np.float64)
                T = self._refine_geom(geom, depth_m, K, T)
                ct = sized_for(self.config, geom.diameter_m, T, K)
                score = depth_check(geom, T, depth_m, K, ct.agree_tol_m, ct.roi_stride).visible_fraction
                if best is None or score > best[0]:
                    best = (score, T)
            assert best is not None
            if best[0] > 0:
                out.append(RegistrationPrediction(oid, best[1], float(best[0])))
        return out

    def _refine_geom(self, geom: ModelGeometry, depth_m, K, T_cam_obj: NDArray[np.float64]) -> NDArray[np.float64]:
        c = sized_for(self.config, geom.diameter_m, T_cam_obj, K)
        pts = frame_points_near(geom, T_cam_obj, depth_m, K, c.crop_margin_m, c.roi_stride, c.max_source_points)
        return icp_refine(geom, pts, T_cam_obj, c.icp_distances_m, c.icp_iterations).T_cam_obj

    def refine(
        self,
        rgb: NDArray[np.uint8],
        depth_m: NDArray[np.float32],
        K: NDArray[np.float64],
        obj_id: int,
        T_cam_obj: NDArray[np.float64],
    ) -> NDArray[np.float64]:
        """ICP of model ``obj_id`` from ``T_cam_obj`` (4, 4) against the frame's depth."""
        return self._refine_geom(self._geoms[obj_id], np.asarray(depth_m, np.float32),
                                 np.asarray(K, np.float64), np.asarray(T_cam_obj, np.float64))


__all__ = ["RegistrationEstimator", "RegistrationPrediction"]
