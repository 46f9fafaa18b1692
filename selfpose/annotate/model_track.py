"""Stage 6a, SLAM method "model": frame-to-model camera tracking with relocalisation.

Each frame is tracked against a TSDF model of the scene (Open3D ``t.pipelines.slam.Model``:
a VoxelBlockGrid that every tracked frame is integrated into). The model is ray-cast at a
constant-velocity prediction of the camera (the last step, repeated once per frame
interval: a dropped frame is a longer interval), and the frame's depth is registered to
that ray-cast view (Open3D ``track_frame_to_model``, point-to-plane, multi-scale). A step
is accepted when its overlap with the ray-cast view is high enough and it stays close to
the prediction; otherwise it is tried again from the last pose without motion.

A frame that fails both is relocalised (:func:`relocalise`): RGB-D odometry against the
stored keyframes (the most recent ones, the ones nearest the last pose, then the rest,
spread over the sequence), each candidate checked again against the model. A frame that
cannot be placed is recorded in ``lost`` with its reason and never gets a pose; the next
frame tries again, so a track is never lost from one frame to the end. A frame with too
little valid depth (a covered camera) is lost without a try.

Open3D runs single-threaded here (deterministic results).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import open3d as o3d
from numpy.typing import NDArray

from selfpose.annotate.collect import Frame
from selfpose.annotate.registration import open3d_single_threaded
from selfpose.annotate.slam import (
    CameraTrack,
    OdoFrame,
    odometry,
    odometry_scale,
    prepare_odometry_frame,
)
from selfpose.annotate.view_search import rotation_starts
from selfpose.config import AnnotateConfig
from selfpose.geometry import (
    axis_angle_to_matrix,
    invert_transform,
    make_transform,
    matrix_to_axis_angle,
    rotation_angle,
)

odo = o3d.t.pipelines.odometry


@dataclass
class Keyframe:
    """A tracked frame kept for relocalisation: its odometry images and ``T_world_cam``
    ((4, 4) float64, metres)."""

    frame_id: int
    odo: OdoFrame
    T_world_cam: NDArray[np.float64]


@dataclass
class Step:
    """One registration of a frame: ``T_world_cam`` ((4, 4) float64) or None, ``fitness``
    (share of the frame's pixels with a model correspondence) and the failure ``reason``."""

    T_world_cam: NDArray[np.float64] | None
    fitness: float
    reason: str = ""


def valid_depth_fraction(depth: NDArray[np.float32]) -> float:
    """Share of (H, W) depth pixels with a reading (> 0, finite)."""
    return float(np.mean(np.isfinite(depth) & (depth > 0))) if depth.size else 0.0


def pose_change(T_a: NDArray[np.float64], T_b: NDArray[np.float64]) -> tuple[float, float]:
    """(translation m, rotation deg) between two (4, 4) poses."""
    return (float(np.linalg.norm(T_a[:3, 3] - T_b[:3, 3])),
            float(np.rad2deg(rotation_angle(T_a[:3, :3], T_b[:3, :3]))))


class SceneModel:
    """The TSDF model and its ray-cast view for frames of one size (depth subsampled by
    ``scale``: K scales by 1/scale). Poses are ``T_world_cam``, (4, 4) float64, metres."""

    def __init__(self, K: NDArray[np.float64], shape: tuple[int, int], scale: int, cfg: AnnotateConfig) -> None:
        self.cfg = cfg
        self.scale = scale
        Ks = K.astype(np.float64).copy()
        Ks[:2] /= scale
        self.h, self.w = (shape[0] + scale - 1) // scale, (shape[1] + scale - 1) // scale
        dev = o3d.core.Device("CPU:0")
        Kt = o3d.core.Tensor(Ks)
        self.model = o3d.t.pipelines.slam.Model(cfg.model_voxel_m, cfg.model_block_resolution,
                                                cfg.model_block_count, o3d.core.Tensor(np.eye(4)), dev)
        self.input = o3d.t.pipelines.slam.Frame(self.h, self.w, Kt, dev)
        self.raycast = o3d.t.pipelines.slam.Frame(self.h, self.w, Kt, dev)
        self.criteria = [odo.OdometryConvergenceCriteria(n) for n in cfg.model_iterations]
        self.n_integrated = 0
        self._raycast_at: NDArray[np.float64] | None = None

    def set_frame(self, f: Frame) -> None:
        """Make ``f`` (depth (H, W) float32 metres, optional rgb: black without) the input frame."""
        d = np.ascontiguousarray(f.depth[:: self.scale, :: self.scale], dtype=np.float32)
        self.depth = d
        self.input.set_data_from_image("depth", o3d.t.geometry.Image(o3d.core.Tensor(d)))
        if f.rgb is not None:
            c = np.ascontiguousarray(f.rgb[:: self.scale, :: self.scale], dtype=np.float32) / 255.0
        else:  # integration needs a colour image; tracking reads depth only
            c = np.zeros((*d.shape, 3), dtype=np.float32)
        self.input.set_data_from_image("color", o3d.t.geometry.Image(o3d.core.Tensor(c)))

    def _raycast(self, T: NDArray[np.float64]) -> None:
        if self._raycast_at is not None and np.array_equal(self._raycast_at, T):
            return
        self.model.update_frame_pose(self.n_integrated, o3d.core.Tensor(T))
        self.model.synthesize_model_frame(self.raycast, 1.0, self.cfg.depth_min_m, self.cfg.model_depth_max_m,
                                          self.cfg.model_trunc_voxels, False)
        self._raycast_at = T.copy()

    def track(self, T_init: NDArray[np.float64]) -> Step:
        """Register the input frame to the model ray-cast at ``T_init``; a Step with the
        pose, or None and why (Open3D failed, diverged, too little overlap)."""
        self._raycast(T_init)
        try:
            res = self.model.track_frame_to_model(self.input, self.raycast, 1.0, self.cfg.model_depth_max_m,
                                                  self.cfg.model_depth_diff_m, odo.Method.PointToPlane,
                                                  self.criteria)
        except RuntimeError as err:
            return Step(None, 0.0, f"frame-to-model tracking failed: {str(err).strip()[:80]}")
        T = T_init @ res.transformation.numpy().astype(np.float64)
        fit = float(res.fitness)
        if not np.all(np.isfinite(T)):
            return Step(None, fit, "frame-to-model tracking diverged")
        if fit < self.cfg.model_min_fitness:
            return Step(None, fit, f"model overlap {fit:.2f} < {self.cfg.model_min_fitness}")
        return Step(T, fit)

    def agreement(self, T: NDArray[np.float64]) -> tuple[float, float]:
        """(coverage, agreement) of the input frame with the model ray-cast at ``T``: the
        share of the frame's depth pixels (up to ``cfg.model_depth_max_m``) where the model
        has a surface, and the share of those within ``cfg.relocalise_depth_tolerance_m``."""
        self._raycast(T)
        r = np.asarray(self.raycast.get_data_as_image("depth").as_tensor().numpy(), dtype=np.float32).reshape(
            self.depth.shape)
        have = (self.depth > 0) & (self.depth < self.cfg.model_depth_max_m)
        both = have & (r > 0)
        if not have.any() or not both.any():
            return 0.0, 0.0
        close = np.abs(self.depth[both] - r[both]) < self.cfg.relocalise_depth_tolerance_m
        return float(both.sum() / have.sum()), float(close.mean())

    def verified(self, cand: NDArray[np.float64], source: str) -> Step:
        """``cand`` registered to the model again and checked: it stays within
        ``cfg.model_max_step_m`` / ``model_max_step_deg`` of ``cand``, and the frame agrees
        with the model there (coverage and agreement at least ``cfg.relocalise_min_coverage``
        and ``cfg.relocalise_min_agreement``). A Step with fitness = agreement."""
        step = checked(self.track(cand), cand, 1, self.cfg)
        if step.T_world_cam is None:
            return Step(None, 0.0, f"{source}: {step.reason}")
        cov, agree = self.agreement(step.T_world_cam)
        if cov < self.cfg.relocalise_min_coverage or agree < self.cfg.relocalise_min_agreement:
            return Step(None, 0.0, f"{source}: disagrees with the model (coverage {cov:.2f}, agreement {agree:.2f})")
        return Step(step.T_world_cam, agree)

    def surface(self) -> o3d.geometry.PointCloud:
        """The model's surface points (world, metres), legacy cloud; cached until the next
        integration."""
        if getattr(self, "_surface_at", -1) != self.n_integrated:
            self._surface = self.model.extract_pointcloud().to_legacy()
            self._surface_at = self.n_integrated
        return self._surface

    def integrate(self, T: NDArray[np.float64]) -> None:
        """Fuse the input frame into the model at ``T``."""
        self.model.update_frame_pose(self.n_integrated, o3d.core.Tensor(T))
        self.model.integrate(self.input, 1.0, self.cfg.model_depth_max_m, self.cfg.model_trunc_voxels)
        self.n_integrated += 1
        self._raycast_at = None


def checked(step: Step, T_pred: NDArray[np.float64], steps: int, cfg: AnnotateConfig) -> Step:
    """``step`` unless its pose is implausibly far from the prediction ``T_pred`` (more
    than ``cfg.model_max_step_m`` / ``cfg.model_max_step_deg`` per frame interval)."""
    if step.T_world_cam is None:
        return step
    dt, dr = pose_change(step.T_world_cam, T_pred)
    if dt > cfg.model_max_step_m * steps or dr > cfg.model_max_step_deg * steps:
        return Step(None, step.fitness, f"implausible step: {dt:.2f} m / {dr:.0f} deg from the prediction")
    return step


def keyframe_order(keys: Sequence[Keyframe], T_last: NDArray[np.float64], n: int) -> list[Keyframe]:
    """At most ``n`` keyframes to relocalise against: the two latest, then the nearest to
    ``T_last`` (distance + 1 cm per degree), then the rest spread evenly over the sequence."""
    if len(keys) <= n:
        return list(keys)[::-1]
    chosen: list[int] = [len(keys) - 1, len(keys) - 2]
    dist = [sum(np.multiply(pose_change(k.T_world_cam, T_last), (1.0, 0.01))) for k in keys]
    for i in np.argsort(dist):
        if len(chosen) >= (n + 1) // 2 + 1:
            break
        if int(i) not in chosen:
            chosen.append(int(i))
    for i in np.linspace(0, len(keys) - 1, n).round().astype(int):
        if len(chosen) >= n:
            break
        if int(i) not in chosen:
            chosen.append(int(i))
    return [keys[i] for i in chosen]


def relocalise(f: Frame, cur: OdoFrame, model: SceneModel, keys: Sequence[Keyframe], T_last: NDArray[np.float64],
               cfg: AnnotateConfig, with_global: bool) -> Step:
    """Place the current frame (already the model's input): the last pose, then RGB-D
    odometry against keyframes (:func:`keyframe_order`; started from the last pose's offset
    and from the keyframe itself), then (``with_global``) the last pose turned by every
    rotation of :func:`~selfpose.annotate.view_search.rotation_starts`
    (``cfg.relocalise_search_deg``), then global registration of the frame to the model's
    surface (:func:`global_candidate`). Every candidate must pass
    :meth:`SceneModel.verified`; the first that reaches ``cfg.relocalise_accept_fitness``
    ends the search, else the best verified one wins."""
    best = model.verified(T_last, "from the last pose")
    reasons = [best.reason] if best.T_world_cam is None else []
    if best.fitness >= cfg.relocalise_accept_fitness:
        return best
    for k in keyframe_order(keys, T_last, cfg.relocalise_keyframes):
        for init in (invert_transform(k.T_world_cam) @ T_last, np.eye(4)):
            T, _, _, _ = odometry(cur, k.odo, init, cfg, with_information=False)
            if T is None:
                continue
            step = model.verified(k.T_world_cam @ T, f"keyframe {k.frame_id}")
            if step.T_world_cam is not None and step.fitness > best.fitness:
                best = step
            break  # a converged odometry from this keyframe: the other start adds nothing
        if best.fitness >= cfg.relocalise_accept_fitness:
            return best
    if with_global and best.T_world_cam is None:
        for R in rotation_starts(cfg.relocalise_search_deg, cfg.relocalise_search_step_deg):
            step = model.verified(T_last @ R, "turned start")
            if step.T_world_cam is not None and step.fitness > best.fitness:
                best = step
            if best.fitness >= cfg.relocalise_accept_fitness:
                return best
        if best.T_world_cam is not None:
            return best
        cand = global_candidate(f, model, cfg)
        if cand is not None:
            step = model.verified(cand, "global registration")
            if step.T_world_cam is not None:
                return step
            reasons.append(step.reason)
    if best.T_world_cam is None:
        return Step(None, 0.0, "relocalisation failed (" + "; ".join(reasons or ["no keyframe matches"]) + ")")
    return best


def fpfh_cloud(pcd: o3d.geometry.PointCloud, voxel: float) -> tuple[o3d.geometry.PointCloud, object]:
    """``pcd`` voxel-downsampled by ``voxel`` (metres), with normals and FPFH features."""
    down = pcd.voxel_down_sample(voxel)
    down.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * voxel, max_nn=30))
    feat = o3d.pipelines.registration.compute_fpfh_feature(
        down, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel, max_nn=100))
    return down, feat


def global_candidate(f: Frame, model: SceneModel, cfg: AnnotateConfig) -> NDArray[np.float64] | None:
    """T_world_cam ((4, 4)) of frame ``f`` by FPFH + RANSAC of its depth points against the
    model's surface (voxel ``cfg.relocalise_global_voxel_m``, fixed seed), or None."""
    reg = o3d.pipelines.registration
    v = cfg.relocalise_global_voxel_m
    surface = model.surface()
    if len(surface.points) < 100:
        return None
    if getattr(model, "_fpfh_at", -1) != model.n_integrated:
        model._fpfh = fpfh_cloud(surface, v)
        model._fpfh_at = model.n_integrated
    tgt, tgt_f = model._fpfh
    d = f.depth[:: model.scale, :: model.scale]
    m = (d > 0) & (d < cfg.model_depth_max_m)
    K = f.K.copy()
    K[:2] /= model.scale
    vv, uu = np.nonzero(m)
    z = d[m].astype(np.float64)
    pts = np.stack([(uu - K[0, 2]) * z / K[0, 0], (vv - K[1, 2]) * z / K[1, 1], z], axis=1)
    if len(pts) < 100:
        return None
    src, src_f = fpfh_cloud(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)), v)
    o3d.utility.random.seed(0)
    res = reg.registration_ransac_based_on_feature_matching(
        src, tgt, src_f, tgt_f, True, 1.5 * v, reg.TransformationEstimationPointToPoint(False), 3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(1.5 * v)],
        reg.RANSACConvergenceCriteria(cfg.relocalise_global_iterations, 0.999))
    if res.fitness <= 0:
        return None
    return np.asarray(res.transformation, dtype=np.float64).copy()


def velocity_power(vel: NDArray[np.float64], steps: int, damping: float = 1.0) -> NDArray[np.float64]:
    """The one-interval motion ``vel`` ((4, 4), T_prev_cam) scaled by ``damping`` (its
    rotation angle and translation) and applied ``steps`` times."""
    aa = matrix_to_axis_angle(vel[:3, :3]) * damping
    step = make_transform(axis_angle_to_matrix(aa), vel[:3, 3] * damping)
    return np.linalg.matrix_power(step, max(steps, 0))


def model_track(frames: Sequence[Frame], cfg: AnnotateConfig,
                progress: Callable[[int, int], None] | None = None) -> CameraTrack:
    """Frame-to-model tracking of ``frames`` (in capture order) with a constant-velocity
    prior and relocalisation (see the module doc). The first frame with enough depth is
    the world frame. The frame interval is the median frame-id step: a gap of k steps
    (dropped frames) is predicted as k steps of the last velocity."""
    if not frames:
        return CameraTrack({}, {}, {}, "slam")
    with open3d_single_threaded(), o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        return _model_track(frames, cfg, progress)


def _model_track(frames: Sequence[Frame], cfg: AnnotateConfig,
                 progress: Callable[[int, int], None] | None) -> CameraTrack:
    ids = [f.frame_id for f in frames]
    unit = max(1, int(np.median(np.diff(ids)))) if len(ids) > 1 else 1
    model = SceneModel(frames[0].K, frames[0].depth.shape, max(1, int(np.ceil(frames[0].depth.shape[1]
                                                                           / cfg.model_max_width))), cfg)
    oscale = odometry_scale(frames[0], cfg)
    poses: dict[int, NDArray[np.float64]] = {}
    fitness: dict[int, float] = {}
    lost: dict[int, str] = {}
    keys: list[Keyframe] = []
    T_last, last_id, vel, since_key, failed = np.eye(4), ids[0], np.eye(4), 0, 0
    for n, f in enumerate(frames):
        valid = valid_depth_fraction(f.depth)
        if valid < cfg.min_valid_depth_fraction:
            lost[f.frame_id] = f"no usable depth ({100 * valid:.1f} % of pixels)"
        else:
            model.set_frame(f)
            if not poses:
                step = Step(np.eye(4), 1.0)
            else:
                steps = max(1, round((f.frame_id - last_id) / unit))
                gap = steps > cfg.model_velocity_max_gap
                step = Step(None, 0.0, f"{steps} frame intervals since the last pose") if gap else _track_step(
                    model, T_last, vel, steps, cfg)
                if step.T_world_cam is None and cfg.relocalise:
                    cur = prepare_odometry_frame(f, oscale)
                    failed += 1
                    reloc = relocalise(f, cur, model, keys, T_last, cfg,
                                       with_global=(failed - 1) % cfg.relocalise_global_every == 0)
                    step = reloc if reloc.T_world_cam is not None else Step(None, step.fitness,
                                                                          f"{step.reason}; {reloc.reason}")

                if step.T_world_cam is not None:
                    vel = invert_transform(T_last) @ step.T_world_cam if steps == 1 else vel
                    if steps > cfg.model_velocity_max_gap:
                        vel = np.eye(4)
            if step.T_world_cam is None:
                lost[f.frame_id] = f"lost track: {step.reason}"
            else:
                failed = 0
                T_last, last_id = step.T_world_cam, f.frame_id
                poses[f.frame_id], fitness[f.frame_id] = T_last, step.fitness
                model.integrate(T_last)
                since_key -= 1
                if cfg.relocalise and since_key <= 0:
                    keys.append(Keyframe(f.frame_id, prepare_odometry_frame(f, oscale), T_last))
                    since_key = cfg.keyframe_stride
        if progress is not None:
            progress(n + 1, len(frames))
    return CameraTrack(poses, fitness, lost, "slam")


def _track_step(model: SceneModel, T_last: NDArray[np.float64], vel: NDArray[np.float64], steps: int,
                cfg: AnnotateConfig) -> Step:
    """The constant-velocity prediction's registration, checked; then from the last pose."""
    T_pred = T_last @ velocity_power(vel, steps, cfg.model_velocity_damping) if steps <= cfg.model_velocity_max_gap else T_last
    step = checked(model.track(T_pred), T_pred, steps, cfg)
    if step.T_world_cam is None and not np.array_equal(T_pred, T_last):
        again = checked(model.track(T_last), T_last, steps, cfg)
        step = again if again.T_world_cam is not None else step
    return step
