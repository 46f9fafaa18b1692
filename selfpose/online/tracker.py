"""Per-frame 6DoF tracking of one object for the online phase.

Each frame: if the previous frame's pose is good, refine it with point-to-plane ICP
(Open3D) of the frame's depth points near the object against the model; check the
result against the measured depth (how much of the model's silhouette the depth
image confirms, ICP fitness and RMSE). If the track is lost, or there is no previous
pose, ask the per-frame estimator (the 6DPoseCNN, or the GT-free registration
estimator of :mod:`selfpose.online.registration`) to detect the object, refine that
with ICP and check it the same way.

Frames: ``T_cam_obj`` (4, 4) float64 maps object points (metres) into the OpenCV
camera frame; depth images are (H, W) float32 metres (0 = missing), K is (3, 3).

The tracker's distances and pixel minimums are sized for its object at the range of the pose
being checked (:func:`selfpose.annotate.scale.resolve_online`, docs/architecture.md §8); the
model's target spacing for its diameter once.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal, Protocol, runtime_checkable

import numpy as np
import open3d as o3d
from numpy.typing import ArrayLike, NDArray

from selfpose.annotate.scale import diameter_length_m, resolve_online
from selfpose.config import OnlineConfig
from selfpose.geometry import invert_transform, transform_points
from selfpose.io.models import ObjectModel

Quality = Literal["tracked", "redetected", "lost"]
QUALITIES: tuple[Quality, ...] = ("tracked", "redetected", "lost")

_REG = o3d.pipelines.registration
MIN_RANGE_M = 0.05  # a pose nearer than this (or behind the camera) is sized as at this depth


def sized_for(cfg: OnlineConfig, diameter_m: float, T_cam_obj: ArrayLike, K: ArrayLike) -> OnlineConfig:
    """``cfg`` resolved (metres, pixels) for an object of ``diameter_m`` at the depth of
    ``T_cam_obj`` (4, 4; at least :data:`MIN_RANGE_M`) seen through ``K`` (3, 3)."""
    z = float(np.asarray(T_cam_obj, dtype=np.float64)[2, 3])
    return resolve_online(cfg, diameter_m, max(z, MIN_RANGE_M) if np.isfinite(z) else MIN_RANGE_M,
                          float(np.asarray(K, dtype=np.float64)[0, 0]))


def model_spacing_m(cfg: OnlineConfig, diameter_m: float) -> float:
    """The ICP target's point spacing (metres) for an object of ``diameter_m``."""
    return diameter_length_m(cfg.model_spacing, cfg.model_spacing_m, diameter_m)


@runtime_checkable
class PosePrediction(Protocol):
    """What a per-frame estimator returns per instance (``selfpose.pose.inference.PoseEstimate`` and
    ``selfpose.online.registration.RegistrationPrediction`` fit)."""

    obj_id: int
    T_cam_obj: NDArray[np.float64]
    confidence: float


@runtime_checkable
class FrameEstimator(Protocol):
    """A per-frame pose estimator: detect-and-estimate, and refine from an initial pose.

    ``predict`` returns every instance it finds in one RGB-D frame (rgb (H, W, 3) uint8,
    depth (H, W) float32 metres, K (3, 3)); ``refine`` improves a given ``T_cam_obj``.
    """

    def predict(self, rgb: NDArray[np.uint8], depth_m: NDArray[np.float32], K: NDArray[np.float64]) -> Sequence[PosePrediction]: ...

    def refine(
        self,
        rgb: NDArray[np.uint8],
        depth_m: NDArray[np.float32],
        K: NDArray[np.float64],
        obj_id: int,
        T_cam_obj: NDArray[np.float64],
    ) -> NDArray[np.float64]: ...


def sphere_directions(n: int) -> NDArray[np.float64]:
    """(n, 3) unit vectors spread evenly over the sphere (Fibonacci lattice)."""
    i = np.arange(n) + 0.5
    phi = np.arccos(1 - 2 * i / n)
    theta = np.pi * (1 + 5**0.5) * i
    return np.stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)], axis=1)


def visible_surface_cloud(
    scene: o3d.t.geometry.RaycastingScene, diameter_m: float, spacing_m: float, n_views: int = 60
) -> o3d.geometry.PointCloud:
    """Points (object frame, metres) with unit normals on the part of a mesh that can be
    seen from outside, at about ``spacing_m`` apart.

    Parallel rays from ``n_views`` directions hit only outer surfaces, so faces hidden
    inside overlapping primitives (which uniform area sampling would waste points on,
    and which bias point-to-plane ICP) are left out. Voxel-thinned to ``spacing_m``.
    """
    step = spacing_m / 2
    n = int(np.ceil(diameter_m / step)) + 1
    g = (np.arange(n) - (n - 1) / 2) * step
    gu, gv = (a.reshape(-1, 1) for a in np.meshgrid(g, g))
    pts, nrm = [], []
    for d in sphere_directions(n_views):
        a = np.cross(d, [0.0, 0.0, 1.0] if abs(d[2]) < 0.9 else [1.0, 0.0, 0.0])
        a /= np.linalg.norm(a)
        b = np.cross(d, a)
        origins = -d * diameter_m + gu * a + gv * b
        rays = np.concatenate([origins, np.broadcast_to(d, origins.shape)], axis=1).astype(np.float32)
        ans = scene.cast_rays(o3d.core.Tensor(rays))
        t = ans["t_hit"].numpy()
        hit = np.isfinite(t)
        pts.append(origins[hit] + t[hit, None] * d)
        nrm.append(ans["primitive_normals"].numpy()[hit])
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.concatenate(pts)))
    cloud.normals = o3d.utility.Vector3dVector(np.concatenate(nrm).astype(np.float64))
    cloud = cloud.voxel_down_sample(spacing_m)
    normals = np.asarray(cloud.normals)
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    cloud.normals = o3d.utility.Vector3dVector(normals)
    return cloud


@dataclass
class ModelGeometry:
    """What tracking needs of one model, built once: ICP target cloud (object frame, with
    normals), a ray-casting scene of the mesh in the object frame, the bbox corners."""

    obj_id: int
    cloud: o3d.geometry.PointCloud
    scene: o3d.t.geometry.RaycastingScene
    bbox_min: NDArray[np.float64]
    bbox_max: NDArray[np.float64]
    diameter_m: float

    @staticmethod
    def from_model(model: ObjectModel, spacing_m: float = 0.012, n_views: int = 60) -> ModelGeometry:
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(
            o3d.core.Tensor(model.vertices.astype(np.float32)), o3d.core.Tensor(model.faces.astype(np.uint32))
        )
        return ModelGeometry(
            obj_id=model.obj_id,
            cloud=visible_surface_cloud(scene, float(model.diameter_m), spacing_m, n_views),
            scene=scene,
            bbox_min=model.vertices.min(0),
            bbox_max=model.vertices.max(0),
            diameter_m=float(model.diameter_m),
        )

    def corners(self) -> NDArray[np.float64]:
        """(8, 3) bbox corners, object frame."""
        lo, hi = self.bbox_min, self.bbox_max
        return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])


def image_roi(
    geom: ModelGeometry, T_cam_obj: ArrayLike, K: ArrayLike, width: int, height: int, margin_px: int = 4
) -> tuple[int, int, int, int] | None:
    """Pixel box ``(u0, v0, u1, v1)`` (exclusive ends) holding the model's projection at the
    pose, clipped to the image; the whole image if the bbox crosses the camera plane;
    None if it projects entirely outside the image or lies behind the camera."""
    c = transform_points(T_cam_obj, geom.corners())
    if np.all(c[:, 2] <= 1e-3):
        return None
    if np.any(c[:, 2] <= 1e-3):
        return 0, 0, width, height
    K = np.asarray(K, dtype=np.float64)
    uv = (c[:, :2] / c[:, 2:3]) @ K[:2, :2].T + K[:2, 2]
    u0, v0 = np.floor(uv.min(0)).astype(int) - margin_px
    u1, v1 = np.ceil(uv.max(0)).astype(int) + margin_px + 1
    u0, v0, u1, v1 = max(u0, 0), max(v0, 0), min(u1, width), min(v1, height)
    if u0 >= u1 or v0 >= v1:
        return None
    return int(u0), int(v0), int(u1), int(v1)


def _roi_grid(roi: tuple[int, int, int, int], stride: int) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    u0, v0, u1, v1 = roi
    v, u = np.mgrid[v0:v1:stride, u0:u1:stride]
    return u.reshape(-1), v.reshape(-1)


def render_model_depth_at(
    geom: ModelGeometry, T_cam_obj: ArrayLike, K: ArrayLike, u: NDArray[np.int64], v: NDArray[np.int64]
) -> NDArray[np.float32]:
    """Model depth (metres along the optical axis, 0 = background) at pixels (u, v) (N,),
    ray-cast in the object frame through pixel centres (docs/architecture.md §2)."""
    T_obj_cam = invert_transform(T_cam_obj)
    K = np.asarray(K, dtype=np.float64)
    d_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones(len(u))], axis=1)
    rays = np.empty((len(u), 6), dtype=np.float32)
    rays[:, :3] = T_obj_cam[:3, 3]
    rays[:, 3:] = d_cam @ T_obj_cam[:3, :3].T
    t = geom.scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    return np.where(np.isfinite(t), t, 0.0).astype(np.float32)


@dataclass(frozen=True)
class DepthCheck:
    """How well the measured depth confirms a pose, on a pixel grid of stride ``s``.

    model_px: model-silhouette pixels in the image (counted at full resolution, ~n*s^2);
    valid_fraction: share of those with measured depth; agreement: share of valid ones
    with |measured - model| < tol; visible_fraction: agreeing share of all model pixels.
    """

    model_px: int
    valid_fraction: float
    agreement: float
    visible_fraction: float


def depth_check(
    geom: ModelGeometry, T_cam_obj: ArrayLike, depth_m: NDArray[np.float32], K: ArrayLike, tol_m: float, stride: int
) -> DepthCheck:
    """Compare the model rendered at the pose with the measured depth (see :class:`DepthCheck`)."""
    h, w = depth_m.shape
    roi = image_roi(geom, T_cam_obj, K, w, h)
    if roi is None:
        return DepthCheck(0, 0.0, 0.0, 0.0)
    u, v = _roi_grid(roi, stride)
    model = render_model_depth_at(geom, T_cam_obj, K, u, v)
    sil = model > 0
    n = int(sil.sum())
    if n == 0:
        return DepthCheck(0, 0.0, 0.0, 0.0)
    meas = depth_m[v[sil], u[sil]]
    valid = np.isfinite(meas) & (meas > 0)
    agree = valid & (np.abs(meas - model[sil]) < tol_m)
    n_valid = int(valid.sum())
    return DepthCheck(
        model_px=n * stride * stride,
        valid_fraction=n_valid / n,
        agreement=float(agree.sum()) / max(n_valid, 1),
        visible_fraction=float(agree.sum()) / n,
    )


def frame_points_near(
    geom: ModelGeometry,
    T_cam_obj: ArrayLike,
    depth_m: NDArray[np.float32],
    K: ArrayLike,
    margin_m: float,
    stride: int,
    max_points: int,
) -> NDArray[np.float64]:
    """(N, 3) camera-frame depth points inside the model's bbox at the pose, grown by
    ``margin_m``; read on a stride grid of the object's image box, at most ``max_points``
    (evenly thinned, deterministic)."""
    h, w = depth_m.shape
    roi = image_roi(geom, T_cam_obj, K, w, h)
    if roi is None:
        return np.zeros((0, 3))
    u, v = _roi_grid(roi, stride)
    z = depth_m[v, u].astype(np.float64)
    ok = np.isfinite(z) & (z > 0)
    u, v, z = u[ok], v[ok], z[ok]
    K = np.asarray(K, dtype=np.float64)
    pts = np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], axis=1)
    p_obj = transform_points(invert_transform(T_cam_obj), pts)
    inside = np.all((p_obj >= geom.bbox_min - margin_m) & (p_obj <= geom.bbox_max + margin_m), axis=1)
    pts = pts[inside]
    if len(pts) > max_points:
        pts = pts[np.linspace(0, len(pts) - 1, max_points).astype(np.int64)]
    return pts


@dataclass(frozen=True)
class IcpResult:
    """ICP outcome: refined ``T_cam_obj``, fitness (share of frame points matched within the
    last distance), inlier RMSE (metres), number of frame points used."""

    T_cam_obj: NDArray[np.float64]
    fitness: float
    inlier_rmse: float
    n_points: int


def icp_refine(
    geom: ModelGeometry,
    points_cam: NDArray[np.float64],
    T_cam_obj_init: ArrayLike,
    distances_m: Sequence[float],
    iterations: int,
) -> IcpResult:
    """Point-to-plane ICP (Open3D, Tukey-robust) of frame points (source, camera frame)
    against the model cloud with normals (target, object frame), coarse to fine over
    ``distances_m``; returns the refined object pose in the camera."""
    T_init = np.asarray(T_cam_obj_init, dtype=np.float64)
    if len(points_cam) < 10:
        return IcpResult(T_init, 0.0, float("inf"), len(points_cam))
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points_cam))
    T_obj_cam = invert_transform(T_init)
    res = None
    for d in distances_m:
        est = _REG.TransformationEstimationPointToPlane(_REG.TukeyLoss(k=float(d)))
        crit = _REG.ICPConvergenceCriteria(relative_fitness=1e-6, relative_rmse=1e-6, max_iteration=int(iterations))
        res = _REG.registration_icp(src, geom.cloud, float(d), T_obj_cam, est, crit)
        T_obj_cam = np.asarray(res.transformation, dtype=np.float64)
    assert res is not None
    rmse = float(res.inlier_rmse) if res.fitness > 0 else float("inf")
    return IcpResult(invert_transform(T_obj_cam), float(res.fitness), rmse, len(points_cam))


@dataclass(frozen=True)
class TrackStep:
    """One frame's tracking outcome.

    T_cam_obj: (4, 4) pose, or None when lost; quality: tracked | redetected | lost;
    latency_s: wall time of the whole step (detection included); detect_s: time spent in
    the estimator; fitness / inlier_rmse (metres) of the last ICP; check: depth check of
    the accepted (or last tried) pose; reason: why the track was lost (on lost and
    redetected frames; '' on tracked ones).
    """

    T_cam_obj: NDArray[np.float64] | None
    quality: Quality
    latency_s: float
    detect_s: float
    fitness: float
    inlier_rmse: float
    check: DepthCheck
    reason: str = ""


@dataclass
class Tracker:
    """Frame-to-frame tracker of one object (see the module docstring).

    Call :meth:`step` once per frame, in order; :meth:`reset` forgets the track.
    """

    model: ObjectModel
    estimator: FrameEstimator | None
    config: OnlineConfig = field(default_factory=OnlineConfig)
    refine_with_estimator: bool = False

    def __post_init__(self) -> None:
        self.geometry = ModelGeometry.from_model(self.model, model_spacing_m(self.config, self.model.diameter_m))
        self._T: NDArray[np.float64] | None = None
        self._T_before: NDArray[np.float64] | None = None  # pose two frames back, if tracked
        self._cam_prev: NDArray[np.float64] | None = None  # last frame's device T_world_cam
        self._lost_for = 0

    def reset(self) -> None:
        """Forget the previous pose: the next frame starts with detection."""
        self._T = None
        self._T_before = None
        self._cam_prev = None
        self._lost_for = 0

    @property
    def pose(self) -> NDArray[np.float64] | None:
        """The last accepted ``T_cam_obj`` (None if lost)."""
        return None if self._T is None else self._T.copy()

    def predicted_pose(self, T_world_cam: NDArray[np.float64] | None = None) -> NDArray[np.float64] | None:
        """This frame's ``T_cam_obj`` predicted from the last accepted pose: carried by the
        device's camera motion when this and the last frame have a device ``T_world_cam``
        (a still object: T_cam_obj = inv(T_world_cam) @ T_world_cam_prev @ T_prev), else by
        constant velocity from the last two accepted poses (the last pose alone if one)."""
        if self._T is None:
            return None
        if T_world_cam is not None and self._cam_prev is not None:
            return invert_transform(T_world_cam) @ self._cam_prev @ self._T
        if self._T_before is None:
            return self._T.copy()
        return self._T @ invert_transform(self._T_before) @ self._T

    def _accept(self, T: NDArray[np.float64] | None) -> None:
        self._T_before = self._T if T is not None else None
        self._T = T

    def _verify(self, depth_m, K, T, c: OnlineConfig, levels: Sequence[float]) -> tuple[IcpResult, DepthCheck, str]:
        """ICP from ``T`` over ``levels`` and the quality gates, ``c`` resolved for the object."""
        margin = max(c.crop_margin_m, levels[0])
        pts = frame_points_near(self.geometry, T, depth_m, K, margin, c.roi_stride, c.max_source_points)
        icp = icp_refine(self.geometry, pts, T, levels, c.icp_iterations)
        check = depth_check(self.geometry, icp.T_cam_obj, depth_m, K, c.agree_tol_m, c.roi_stride)
        reason = ""
        if check.model_px < c.min_visible_px:
            reason = f"object out of view ({check.model_px} model px)"
        elif check.agreement < c.min_agreement:
            reason = f"depth disagrees ({check.agreement:.2f} agreeing)"
        elif icp.fitness < c.min_fitness:
            reason = f"ICP fitness {icp.fitness:.2f}"
        elif icp.inlier_rmse > c.max_rmse_m:
            reason = f"ICP RMSE {icp.inlier_rmse * 1000:.1f} mm"
        return icp, check, reason

    def step(
        self,
        rgb: NDArray[np.uint8],
        depth_m: NDArray[np.float32],
        K: ArrayLike,
        T_world_cam: ArrayLike | None = None,
    ) -> TrackStep:
        """Track one frame: rgb (H, W, 3) uint8, depth (H, W) float32 metres, K (3, 3), and
        optionally the device's camera pose ``T_world_cam`` (4, 4; e.g. a headset's head
        tracking, drift allowed) used only to predict the motion since the last frame."""
        t0 = time.perf_counter()
        cam = None if T_world_cam is None else np.asarray(T_world_cam, dtype=np.float64)
        T_pred = self.predicted_pose(cam)
        self._cam_prev = cam
        K = np.asarray(K, dtype=np.float64)
        depth_m = np.asarray(depth_m, dtype=np.float32)
        detect_s = 0.0
        icp: IcpResult | None = None
        check = DepthCheck(0, 0.0, 0.0, 0.0)
        reason = "no previous pose"
        if self._T is not None:
            # The predicted pose first; if that fails, the last pose with a
            # wider capture range; only then the (slow) detector.
            c = sized_for(self.config, self.geometry.diameter_m, T_pred, K)
            starts = [(T_pred, c.icp_distances_m)]
            if self._T_before is not None:
                starts.append((self._T, (2 * c.icp_distances_m[0], *c.icp_distances_m)))
            for T0, levels in starts:
                if self.refine_with_estimator and self.estimator is not None:
                    td = time.perf_counter()
                    T0 = np.asarray(self.estimator.refine(rgb, depth_m, K, self.model.obj_id, T0), dtype=np.float64)
                    detect_s += time.perf_counter() - td
                icp, check, reason = self._verify(depth_m, K, T0, c, levels)
                if not reason:
                    self._accept(icp.T_cam_obj)
                    return TrackStep(icp.T_cam_obj, "tracked", time.perf_counter() - t0, detect_s,
                                     icp.fitness, icp.inlier_rmse, check)
            self._accept(None)
            self._lost_for = 0
        if self.estimator is not None and self._lost_for % self.config.redetect_every == 0:
            td = time.perf_counter()
            preds = [p for p in self.estimator.predict(rgb, depth_m, K) if int(p.obj_id) == self.model.obj_id]
            detect_s += time.perf_counter() - td
            for p in sorted(preds, key=lambda p: -float(p.confidence)):
                T0 = np.asarray(p.T_cam_obj, dtype=np.float64)
                c = sized_for(self.config, self.geometry.diameter_m, T0, K)
                icp, check, why = self._verify(depth_m, K, T0, c, c.icp_distances_m)
                if not why:
                    self._accept(icp.T_cam_obj)
                    self._lost_for = 0
                    return TrackStep(icp.T_cam_obj, "redetected", time.perf_counter() - t0, detect_s,
                                     icp.fitness, icp.inlier_rmse, check, reason)
                reason = f"detection rejected: {why}"
            if not preds:
                reason = "nothing detected"
        self._lost_for += 1
        fit, rmse = (icp.fitness, icp.inlier_rmse) if icp is not None else (0.0, float("inf"))
        return TrackStep(None, "lost", time.perf_counter() - t0, detect_s, fit, rmse, check, reason)
