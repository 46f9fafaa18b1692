"""Stage 6a, camera poses: from the device (``scene_camera.json``) or from RGB-D SLAM.

SLAM: RGB-D odometry between consecutive frames (Open3D's tensor odometry steps over a
repeatable pyramid, :mod:`selfpose.annotate.rgbd_odometry`; hybrid intensity and depth by
default, point-to-plane needs depth only, so it also works where RGB and depth are not
registered), loop-closure edges between keyframes that the odometry places close together
(and at least ``loop_closure_min_gap`` frames apart in capture order, so a piece relocalised
after lost frames is tied to the frames before the gap; kept where the later frame's depth
agrees with the earlier one's, ``loop_closure_min_agreement``), pose-graph optimisation
(Open3D, Levenberg-Marquardt with edge pruning), then rounds of frame-to-map refinement:
every frame is registered (point-to-plane ICP) to a voxelised map fused from all frames at
their current poses. Device poses get the same refinement (it removes their drift).

Each odometry step starts from a constant-velocity prediction and is checked against the
two frames' matched ORB keypoints (:mod:`selfpose.annotate.features`): a result that the
keypoints' motion does not agree with is redone from that motion, which reaches the head
turns, jerks and dropped frames that put the prediction out of odometry's reach. It is
also checked against the objects' stage-2 detections (:mod:`selfpose.annotate.anchors`): a
step that carries an object's box away from the object's box in the next frame (a floor
sliding under odometry) is redone from a start that carries it there. A frame
whose step fails (too little overlap, implausible motion, disagreement with the keypoints,
an exception) is tried against the frame before, then relocalised against keyframes from
the keypoints' motion; if that fails too it is "lost" and recorded with the reason, and the
next frame tries again. A frame that disagrees with the map after refinement is rejected
too. Frames without colour, and point-to-plane odometry, use no keypoints. With one
frame the camera is the world frame.

Open3D runs single-threaded during tracking (deterministic results). With two or more
``cfg.workers`` the two halves of the sequence are tracked by two odometry chains at once
and joined by one odometry step; the edges' information matrices and the frames'
preparation run on the other threads.
"""

from __future__ import annotations

import re
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import open3d as o3d
from numpy.typing import NDArray

from selfpose.annotate.anchors import ObjectAnchor, anchor_error, anchored_start, frame_anchors
from selfpose.annotate.collect import Frame, frame_rows, load_frame
from selfpose.annotate.features import (
    FeatureMotion,
    Keypoints3D,
    feature_agreement,
    feature_motion,
    frame_keypoints,
)
from selfpose.annotate.records import StageRecord
from selfpose.annotate.registration import (
    IndexedTarget,
    open3d_single_threaded,
    ordered_map,
    point_to_plane_icp,
)
from selfpose.annotate.rgbd_odometry import (
    block_average,
    block_average_depth,
    block_intrinsics,
    image_pyramid,
    multi_scale_odometry,
    pyramid_levels,
)
from selfpose.annotate.view_search import depth_agreement, rotation_starts
from selfpose.camera import backproject_depth
from selfpose.config import AnnotateConfig
from selfpose.geometry import invert_transform, rotation_angle, transform_to_list
from selfpose.io.schemas import CAMERA_POSES, DETECTIONS
from selfpose.io.store import read_table, to_table, write_table

odo = o3d.t.pipelines.odometry
reg = o3d.pipelines.registration
GREY_WEIGHTS = np.array([0.299, 0.587, 0.114], dtype=np.float32)  # Open3D's RGBToGray weights
ODOMETRY_BLOCK_DEPTH_M = 0.07  # odometry's depth outlier distance: a block averages within it
Boxes = Mapping[int, Sequence[tuple[int, list[float]]]]  # frame_id -> [(obj_id, [x, y, w, h])], stage 2's

@dataclass
class CameraTrack:
    """Camera poses of a sequence: ``T_world_cam`` {frame_id: (4, 4)} for tracked frames,
    ``fitness`` {frame_id: float}, ``lost`` {frame_id: reason}, ``source`` (device|slam|identity),
    ``segments`` {frame_id: segment} of the tracked frames (absent: segment 0). The poses of
    one segment share a world frame; a segment that SLAM started after lost frames
    (``cfg.new_segment_after``) has its own, tied to no other segment's."""

    T_world_cam: dict[int, NDArray[np.float64]]
    fitness: dict[int, float]
    lost: dict[int, str]
    source: str
    segments: dict[int, int] = field(default_factory=dict)

    def segment_of(self, frame_id: int) -> int:
        """The segment of tracked frame ``frame_id`` (0 unless SLAM started others)."""
        return self.segments.get(frame_id, 0)


@dataclass
class OdoFrame:
    """A frame prepared for odometry: block-reduced ``depth_m`` (H, W) float32 metres (0
    invalid), ``intensity`` (H, W) float32 in [0, 1] (grey from RGB, or the normalised depth
    where the frame has no colour), ``depth`` the same depth as an Open3D image, ``K`` of
    the reduced image, ``keypoints`` (from the full-resolution frame) or None, ``anchors``
    the objects' detections (:mod:`selfpose.annotate.anchors`, full resolution); its image
    pyramids are kept once built (:meth:`pyramid`)."""

    frame_id: int
    depth_m: NDArray[np.float32]
    intensity: NDArray[np.float32]
    depth: o3d.t.geometry.Image
    K: o3d.core.Tensor
    keypoints: Keypoints3D | None = None
    anchors: dict[int, ObjectAnchor] = field(default_factory=dict)  # obj_id -> its stage-2 box (anchors.py)
    _pyramids: dict = field(default_factory=dict, repr=False, compare=False)

    def pyramid(self, n_levels: int, depth_max: float, with_intensity: bool) -> list:
        """The frame's :func:`~selfpose.annotate.rgbd_odometry.image_pyramid` (finest first),
        built once per setting: a frame is the source of one step and the target of the
        next, and retries and loop closures use it again."""
        key = (n_levels, depth_max, with_intensity)
        if key not in self._pyramids:
            self._pyramids[key] = image_pyramid(self.depth_m, self.intensity if with_intensity else None, n_levels,
                                                depth_max)
        return self._pyramids[key]


def prepare_odometry_frame(f: Frame, scale: int, n_keypoints: int = 0, max_depth_m: float = np.inf) -> OdoFrame:
    """Reduce by ``scale``, averaging blocks (:func:`~selfpose.annotate.rgbd_odometry.block_average_depth`
    within ``ODOMETRY_BLOCK_DEPTH_M``, the grey image by its block mean; K by
    :func:`~selfpose.annotate.rgbd_odometry.block_intrinsics`). ``n_keypoints`` > 0 and a
    colour image: also its ORB keypoints, from the full-resolution frame, with depth up to
    ``max_depth_m``."""
    d = block_average_depth(f.depth, scale, ODOMETRY_BLOCK_DEPTH_M)
    if f.rgb is not None:
        grey = block_average(f.rgb.astype(np.float32) @ GREY_WEIGHTS / 255.0, scale)
    else:
        grey = np.clip(d / max(float(d.max()), 1e-6), 0, 1)
    K = block_intrinsics(f.K, scale)
    keypoints = (frame_keypoints(f.rgb, f.depth, f.K, n_keypoints, max_depth_m)
                 if n_keypoints > 0 and f.rgb is not None else None)
    return OdoFrame(f.frame_id, d, np.ascontiguousarray(grey, dtype=np.float32),
                    o3d.t.geometry.Image(o3d.core.Tensor(d)), o3d.core.Tensor(K), keypoints)


def odometry_scale(f: Frame, cfg: AnnotateConfig) -> int:
    """The integer subsampling that brings frame ``f`` to at most ``cfg.odometry_max_width``."""
    return max(1, int(np.ceil(f.depth.shape[1] / cfg.odometry_max_width)))


def prepare_odometry_frames(frames: Sequence[Frame], cfg: AnnotateConfig, keypoints: bool = False,
                            boxes: Boxes | None = None) -> dict[int, OdoFrame]:
    """{frame_id: frame prepared for odometry} at the first frame's :func:`odometry_scale`,
    prepared on ``cfg.workers`` threads; ``keypoints``: with ``cfg.odometry_features`` ORB
    keypoints each; ``boxes`` {frame_id: [(obj_id, [x, y, w, h])]}: the stage-2 detections,
    which become the frames' object anchors (:func:`~selfpose.annotate.anchors.frame_anchors`)."""
    if not frames:
        return {}
    scale = odometry_scale(frames[0], cfg)
    n_keypoints = cfg.odometry_features if keypoints else 0
    boxes = boxes or {}

    def prepare(f: Frame) -> OdoFrame:
        o = prepare_odometry_frame(f, scale, n_keypoints, cfg.odometry_max_depth_m)
        if boxes.get(f.frame_id):
            o.anchors = frame_anchors(f.depth, f.K, boxes[f.frame_id])
        return o

    with open3d_single_threaded():
        prepared = ordered_map(prepare, frames, cfg.workers)
    return {f.frame_id: p for f, p in zip(frames, prepared, strict=True)}


def odometry(
    src: OdoFrame, dst: OdoFrame, init: NDArray[np.float64], cfg: AnnotateConfig, with_information: bool = True,
    predicted: bool = False,
) -> tuple[NDArray[np.float64] | None, float, NDArray[np.float64] | None, str]:
    """RGB-D odometry of ``src`` into ``dst``: (T_dst_src or None, fitness, (6, 6) information
    (None when not ``with_information``: see :func:`odometry_information`), failure reason or "").
    ``predicted``: ``init`` is a prediction (constant velocity, or the matched keypoints'
    motion), and a result farther from it than ``cfg.odometry_max_deviation_m`` has failed."""
    n = len(cfg.odometry_iterations)
    K = src.K.numpy()
    method = cfg.odometry_method
    colour = method != "point_to_plane"
    try:
        res = multi_scale_odometry(
            pyramid_levels(src.pyramid(n, cfg.odometry_max_depth_m, colour), K, method, "source"),
            pyramid_levels(dst.pyramid(n, cfg.odometry_max_depth_m, colour), K, method, "target"),
            init, cfg.odometry_iterations, method)
    except RuntimeError as err:
        text = re.sub(r"\x1b\[[0-9;]*m", "", str(err)).strip()  # Open3D colours its messages
        return None, 0.0, None, f"odometry failed: {(text.splitlines() or [''])[0][:80]}"
    T, fit = res.T, res.fitness
    if not np.all(np.isfinite(T)):
        return None, fit, None, "odometry diverged"
    if fit < cfg.odometry_min_fitness:
        return None, fit, None, f"odometry overlap {fit:.2f} < {cfg.odometry_min_fitness}"
    deviation = float(np.linalg.norm(T[:3, 3] - init[:3, 3]))
    if deviation > cfg.odometry_max_motion_m:
        return None, fit, None, f"implausible motion {np.linalg.norm(T[:3, 3]):.2f} m"
    if predicted and deviation > cfg.odometry_max_deviation_m:
        return None, fit, None, f"{deviation:.2f} m from its prediction"
    return T, fit, odometry_information(src, dst, T, cfg) if with_information else None, ""


def odometry_information(src: OdoFrame, dst: OdoFrame, T_dst_src: NDArray[np.float64], cfg: AnnotateConfig,
                         fallback: float = 1.0) -> NDArray[np.float64]:
    """(6, 6) information of the odometry edge ``src`` -> ``dst`` at ``T_dst_src`` (Open3D,
    from the depth images); ``fallback`` x identity where Open3D cannot compute it."""
    try:
        info = odo.compute_odometry_information_matrix(
            src.depth, dst.depth, src.K, o3d.core.Tensor(T_dst_src), 0.02, 1.0, cfg.odometry_max_depth_m).numpy()
    except RuntimeError:
        info = np.eye(6) * fallback
    return info.astype(np.float64)


def frame_points(f: Frame, stride: int) -> NDArray[np.float64]:
    """(N, 3) camera-frame points of every ``stride``-th depth pixel (metres)."""
    m = np.zeros(f.depth.shape, dtype=bool)
    m[::stride, ::stride] = True
    return backproject_depth(f.depth, f.K, m)[0]


def slam_track(frames: Sequence[Frame], cfg: AnnotateConfig,
               progress: Callable[[int, int], None] | None = None, boxes: Boxes | None = None) -> CameraTrack:
    """Odometry chain + loop closures + pose graph (no refinement; see :func:`refine_track`);
    ``boxes``: the objects' detections, which check the odometry steps (:func:`anchored_odometry`)."""
    if not frames:
        return CameraTrack({}, {}, {}, "slam")
    with open3d_single_threaded(), ThreadPoolExecutor(max_workers=max(1, cfg.workers - 1)) as pool:
        return _slam_track(frames, cfg, pool, progress, boxes)


@dataclass
class Chain:
    """Frame-to-frame odometry over a run of frames: ``poses`` relative to the run's first
    frame, ``fitness``, ``lost`` reasons, ``edges`` (src, dst, T_dst_src, information
    future, uncertain), ``tracked`` frame ids in order, and the last step's ``velocity``
    (``moving`` once it was measured)."""

    poses: dict[int, NDArray[np.float64]]
    fitness: dict[int, float]
    lost: dict[int, str]
    edges: list
    tracked: list[int]
    velocity: NDArray[np.float64]
    moving: bool = False  # the velocity was measured (not the identity of a chain's start)
    segments: dict[int, int] = field(default_factory=dict)  # tracked frame -> segment (absent: 0)

    def segment_of(self, frame_id: int) -> int:
        return self.segments.get(frame_id, 0)


def uses_keypoints(cfg: AnnotateConfig) -> bool:
    """The chain matches keypoints: ``cfg.odometry_features`` > 0 and an odometry method
    that reads colour (point-to-plane is the choice where colour and depth are not
    registered, and keypoints lifted with such depth would be misplaced)."""
    return cfg.odometry_features > 0 and cfg.odometry_method != "point_to_plane"


KEYPOINTS_PER_INLIER = 4  # frames with this many keypoints per required inlier are textured enough to match


def keypoint_motion(src: OdoFrame, dst: OdoFrame, cfg: AnnotateConfig) -> FeatureMotion | None:
    """The motion of ``src`` into ``dst`` from their matched keypoints, or None (no
    keypoints, or too few matches agree)."""
    if src.keypoints is None or dst.keypoints is None:
        return None
    return feature_motion(src.keypoints, dst.keypoints, cfg.odometry_feature_tolerance_m,
                          cfg.odometry_feature_min_inliers)


def keypoint_rich(f: OdoFrame, cfg: AnnotateConfig) -> bool:
    """Frame ``f`` has enough keypoints (``KEYPOINTS_PER_INLIER`` per required inlier) that two
    such frames that overlap match."""
    return f.keypoints is not None and len(f.keypoints.points) >= KEYPOINTS_PER_INLIER * cfg.odometry_feature_min_inliers


def keypoints_allow(motion: FeatureMotion | None, src: OdoFrame, dst: OdoFrame, T_dst_src: NDArray[np.float64],
                    cfg: AnnotateConfig) -> bool:
    """The frames' matched keypoints do not contradict ``T_dst_src``: their motion
    (:func:`keypoint_motion` of ``src`` into ``dst``) keeps at least
    ``cfg.odometry_feature_min_agreement`` of its matches under it, or they have no motion
    and are not both keypoint-rich (:func:`keypoint_rich`: then they do not overlap)."""
    if motion is None:
        return not (keypoint_rich(src, cfg) and keypoint_rich(dst, cfg))
    return feature_agreement(motion, T_dst_src) >= cfg.odometry_feature_min_agreement


def checked_odometry(src: OdoFrame, dst: OdoFrame, init: NDArray[np.float64], cfg: AnnotateConfig,
                     predicted: bool = False) -> tuple[NDArray[np.float64] | None, float, str]:
    """:func:`odometry` from ``init`` (``predicted``: a motion prior), checked against the
    frames' matched keypoints: a result that fails or keeps less than
    ``cfg.odometry_feature_min_agreement`` of their motion's matches is redone from that
    motion, and kept if it agrees. Two frames rich in keypoints whose matches agree on no
    motion do not overlap: the step fails. Returns (T_dst_src or None, fitness, failure reason)."""
    T, fit, _, reason = odometry(src, dst, init, cfg, with_information=False, predicted=predicted)
    motion = keypoint_motion(src, dst, cfg)
    if motion is None:
        if T is not None and keypoint_rich(src, cfg) and keypoint_rich(dst, cfg):  # no motion explains the matches
            return None, fit, (f"no motion agrees with the matched keypoints ({len(src.keypoints.points)} and "
                               f"{len(dst.keypoints.points)} keypoints)")
        return T, fit, reason
    if T is not None and feature_agreement(motion, T) >= cfg.odometry_feature_min_agreement:
        return T, fit, ""
    T2, fit2, reason2 = odometry_from_keypoints(src, dst, motion, cfg)
    if T2 is not None:
        return T2, fit2, ""
    return None, fit, reason or reason2


ANCHOR_GAIN = 0.5  # a redo from the anchored start is kept when it brings the anchors at least this much closer


def anchored_odometry(src: OdoFrame, dst: OdoFrame, T_dst_src: NDArray[np.float64], fit: float,
                      init: NDArray[np.float64], cfg: AnnotateConfig) -> tuple[NDArray[np.float64], float]:
    """An accepted step ``T_dst_src`` checked against the objects' detections: when it
    carries the source frame's anchors more than ``cfg.odometry_anchor_check`` box sizes from
    the destination's boxes (:func:`~selfpose.annotate.anchors.anchor_error`; a plane slides
    under odometry), it is redone (:func:`checked_odometry`) from the start that carries them
    there (:func:`~selfpose.annotate.anchors.anchored_start`, with the rotation of ``init``,
    then none), and the redo that brings them closest is kept if it cuts the distance by
    ``ANCHOR_GAIN``. A failed step is not redone this way: a start placed by the anchors
    lands near them whatever the motion, so only a step that odometry accepted is evidence
    to weigh them against. Frames without a common anchor keep the step. Returns
    (T_dst_src, fitness)."""
    e0 = anchor_error(T_dst_src, src.anchors, dst.anchors) if cfg.odometry_anchor_check > 0 else None
    if e0 is None or e0 <= cfg.odometry_anchor_check:
        return T_dst_src, fit
    best, best_e = (T_dst_src, fit), ANCHOR_GAIN * e0
    for R in (init[:3, :3], np.eye(3)):
        start = anchored_start(R, src.anchors, dst.anchors)
        T, f, _ = checked_odometry(src, dst, start, cfg)
        e = anchor_error(T, src.anchors, dst.anchors) if T is not None else None
        if e is not None and e <= best_e:
            best, best_e = (T, f), e
            if e <= cfg.odometry_anchor_check:
                break
    return best


def odometry_from_keypoints(src: OdoFrame, dst: OdoFrame, motion: FeatureMotion, cfg: AnnotateConfig
                            ) -> tuple[NDArray[np.float64] | None, float, str]:
    """:func:`odometry` started from the keypoints' ``motion`` (a prediction it must stay
    near), kept when it keeps at least ``cfg.odometry_feature_min_agreement`` of the
    motion's matches. Returns (T_dst_src or None, fitness, failure reason)."""
    T, fit, _, reason = odometry(src, dst, motion.T_b_a, cfg, with_information=False, predicted=True)
    if T is None:
        return None, fit, reason
    agreement = feature_agreement(motion, T)
    if agreement < cfg.odometry_feature_min_agreement:
        return None, fit, f"odometry keeps {agreement:.2f} of the matched keypoints (< {cfg.odometry_feature_min_agreement})"
    return T, fit, ""


def chain_keyframes(tracked: Sequence[int], cfg: AnnotateConfig) -> list[int]:
    """Keyframes to relocalise against: every ``cfg.keyframe_stride``-th of the ``tracked``
    frame ids counted back from the last, at most ``cfg.relocalise_keyframes`` of them,
    spread evenly from the most recent to the first."""
    keys = list(tracked[::-cfg.keyframe_stride])
    if len(keys) > cfg.relocalise_keyframes:
        keys = [keys[i] for i in np.unique(np.linspace(0, len(keys) - 1, cfg.relocalise_keyframes).round().astype(int))]
    return keys


def relocalise_in_chain(fid: int, c: Chain, odf: dict, cfg: AnnotateConfig
                        ) -> tuple[int, NDArray[np.float64], float] | None:
    """Place frame ``fid`` against the chain's keyframes (:func:`chain_keyframes` of the
    tracked frames but the last two, which were tried): odometry from their matched
    keypoints' motion, kept when it agrees with it. Returns (keyframe id, T_key_cam,
    fitness) or None."""
    if odf[fid].keypoints is None:
        return None
    for key in chain_keyframes(c.tracked[:-2], cfg):
        motion = keypoint_motion(odf[fid], odf[key], cfg)
        if motion is None:
            continue
        T, fit, _ = odometry_from_keypoints(odf[fid], odf[key], motion, cfg)
        if T is not None:
            return key, T, fit
    return None


def depth_agreement_of(src: OdoFrame, dst: OdoFrame, T_dst_src: NDArray[np.float64], cfg: AnnotateConfig) -> float:
    """The share of ``src``'s depth landing on ``dst``'s that agrees with it at ``T_dst_src``
    (:func:`~selfpose.annotate.view_search.depth_agreement` within ``cfg.relocalise_depth_tolerance_m``)."""
    return depth_agreement(src.depth_m, src.K.numpy(), dst.depth_m, dst.K.numpy(), T_dst_src,
                           cfg.relocalise_depth_tolerance_m)[1]


def relocalise_by_rotation(fid: int, c: Chain, odf: dict, cfg: AnnotateConfig
                           ) -> tuple[int, NDArray[np.float64], float] | None:
    """Place frame ``fid`` by depth alone: odometry into the last tracked frame, then into
    the chain's keyframes (:func:`chain_keyframes` of the others), each started from the last
    tracked pose and from it turned by every rotation of
    :func:`~selfpose.annotate.view_search.rotation_starts` (``cfg.relocalise_search_deg``,
    ``cfg.relocalise_search_step_deg``). A result counts when the frame's depth agrees with
    the target's (:func:`~selfpose.annotate.view_search.depth_agreement` within
    ``cfg.relocalise_depth_tolerance_m``) for at least ``cfg.relocalise_min_agreement`` of the
    pixels that land on it and the frames' keypoints do not contradict it
    (:func:`keypoints_allow`: depth alone cannot tell a slide along a floor); the best one of
    the first target that has one is returned as
    (target id, T_target_cam, agreement), else None. A frame with less than
    ``cfg.min_valid_depth_fraction`` valid depth is not tried."""
    src = odf[fid]
    if float((src.depth_m > 0).mean()) < cfg.min_valid_depth_fraction:
        return None
    starts = [np.eye(4), *rotation_starts(cfg.relocalise_search_deg, cfg.relocalise_search_step_deg)]
    if len(starts) == 1:
        return None
    last = c.tracked[-1]
    for key in [last, *chain_keyframes(c.tracked[:-1], cfg)]:
        dst = odf[key]
        T_key_last = invert_transform(c.poses[key]) @ c.poses[last]
        best: tuple[NDArray[np.float64], float] | None = None
        motion = keypoint_motion(src, dst, cfg)
        for R in starts:
            T, _, _, _ = odometry(src, dst, T_key_last @ R, cfg, with_information=False)
            if T is None:
                continue
            agree = depth_agreement_of(src, dst, T, cfg)
            if (agree >= cfg.relocalise_min_agreement and (best is None or agree > best[1])
                    and keypoints_allow(motion, src, dst, T, cfg)):
                best = (T, agree)
        if best is not None:
            return key, best[0], best[1]
    return None


def odometry_chain(ids: Sequence[int], odf: dict, cfg: AnnotateConfig, pool: ThreadPoolExecutor,
                   tick: Callable[[], None] | None = None, velocity: NDArray[np.float64] | None = None) -> Chain:
    """Track ``ids`` in order from the first one (identity), constant-velocity starts (from
    ``velocity``, T_prev_cam of one step, at first), each step checked against matched
    keypoints (:func:`checked_odometry`; a frame without keypoints whose step spans lost
    frames must agree with the target's depth, as in :func:`relocalise_by_rotation`). A
    failed step is retried against the tracked frame before, then relocalised against
    keyframes (``cfg.relocalise``): from matched keypoints (:func:`relocalise_in_chain`),
    then by depth alone (:func:`relocalise_by_rotation`) on the first failed frame with
    depth in a row and every ``cfg.relocalise_global_every``-th after it; then the frame is
    lost (the next frame tries again). The ``cfg.new_segment_after``-th failed frame with
    depth in a row starts a new segment instead (:func:`start_segment`). A frame placed
    from another one joins that one's segment."""
    c = Chain({ids[0]: np.eye(4)}, {ids[0]: 1.0}, {}, [], [ids[0]], np.eye(4) if velocity is None else velocity,
              velocity is not None)
    index = {fid: k for k, fid in enumerate(ids)}
    failed = 0
    pending: list[int] = []  # the failed frames with depth since the last placed one
    for k, fid in enumerate(ids[1:], start=1):
        reason = ""
        for prev in c.tracked[-1:-3:-1]:  # the last tracked frame, then the one before
            steps = k - index[prev]  # constant velocity over the frames between
            init = np.linalg.matrix_power(invert_transform(c.velocity), steps)
            T, fit, reason = checked_odometry(odf[fid], odf[prev], init, cfg, predicted=c.moving)
            if T is not None:
                T, fit = anchored_odometry(odf[fid], odf[prev], T, fit, init, cfg)
            if T is not None and steps > 1 and odf[fid].keypoints is None:  # across lost frames, unchecked so far
                agree = depth_agreement_of(odf[fid], odf[prev], T, cfg)
                if agree < cfg.relocalise_min_agreement:
                    T, reason = None, f"disagrees with the depth of frame {prev} ({agree:.2f} agrees)"
            if T is not None:
                place_from(c, fid, prev, T, fit, odf, cfg, pool)
                if steps == 1:
                    c.velocity, c.moving = invert_transform(T), True
                failed, pending = 0, []
                break
        else:
            placed = relocalise_in_chain(fid, c, odf, cfg) if cfg.relocalise else None
            with_depth = float((odf[fid].depth_m > 0).mean()) >= cfg.min_valid_depth_fraction
            failed += with_depth  # in a row, with depth
            if placed is None and cfg.relocalise and failed and (failed - 1) % cfg.relocalise_global_every == 0:
                placed = relocalise_by_rotation(fid, c, odf, cfg)
            if placed is not None:
                key, T, fit = placed
                place_from(c, fid, key, T, fit, odf, cfg, pool)
                c.velocity, c.moving = np.eye(4), False  # no motion prior across the gap
                failed, pending = 0, []
            elif with_depth and cfg.new_segment_after and failed >= cfg.new_segment_after:
                start_segment(c, fid, pending, odf, cfg, pool, index)
                failed, pending = 0, []
            else:
                c.lost[fid] = f"lost track: {reason}"
                if with_depth:
                    pending.append(fid)
        if tick is not None:
            tick()
    return c


def place_from(c: Chain, fid: int, ref: int, T_ref_cam: NDArray[np.float64], fit: float, odf: dict,
               cfg: AnnotateConfig, pool: ThreadPoolExecutor) -> None:
    """Frame ``fid`` placed in the chain at ``c.poses[ref] @ T_ref_cam``, in ``ref``'s segment,
    with its odometry edge (information computed on ``pool``)."""
    c.poses[fid] = c.poses[ref] @ T_ref_cam
    c.fitness[fid] = fit
    c.edges.append((fid, ref, T_ref_cam, pool.submit(odometry_information, odf[fid], odf[ref], T_ref_cam, cfg), False))
    if c.segment_of(ref):
        c.segments[fid] = c.segment_of(ref)
    c.tracked.append(fid)


def start_segment(c: Chain, fid: int, pending: Sequence[int], odf: dict, cfg: AnnotateConfig,
                  pool: ThreadPoolExecutor, index: Mapping[int, int]) -> None:
    """Frame ``fid``, which no step or relocalisation placed, starts a new segment of the
    chain at the last tracked pose (a guess: the segment has its own world frame, which
    stage 6b ties to the object, :func:`selfpose.annotate.fusion.tie_segments_to_object`),
    fitness 1 (it defines the segment's frame), without a motion prior. The ``pending``
    failed frames before it are then placed backwards from it (:func:`place_backwards`)."""
    seg = max(c.segments.values(), default=0) + 1
    c.poses[fid] = c.poses[c.tracked[-1]].copy()
    c.fitness[fid] = 1.0
    c.segments[fid] = seg
    c.tracked.append(fid)
    c.velocity, c.moving = np.eye(4), False
    place_backwards(c, fid, pending, odf, cfg, pool, index)


def place_backwards(c: Chain, fid: int, pending: Sequence[int], odf: dict, cfg: AnnotateConfig,
                    pool: ThreadPoolExecutor, index: Mapping[int, int]) -> None:
    """The ``pending`` failed frames just before the placed frame ``fid`` (capture order),
    placed backwards from it: each by odometry into the frame after it (identity start,
    checked as every step, and its depth must agree with that frame's as a relocalisation's,
    ``cfg.relocalise_min_agreement``), until one fails or is not the frame right before.
    Placed frames leave ``c.lost``; ``c.tracked`` stays in capture order (``index``: position
    by frame id). Used where a segment starts only: after an ordinary step, frames placed
    backwards across a jerk bent the track (docs/experiments.md, 2026-12-24 late)."""
    nxt = fid
    for p in reversed(list(pending)):
        if index[nxt] - index[p] != 1:  # only the frames right before it, one step at a time
            break
        T, fit, _ = checked_odometry(odf[p], odf[nxt], np.eye(4), cfg)
        if T is None or depth_agreement_of(odf[p], odf[nxt], T, cfg) < cfg.relocalise_min_agreement:
            break
        place_from(c, p, nxt, T, fit, odf, cfg, pool)
        c.lost.pop(p, None)
        nxt = p
    if nxt != fid:
        c.tracked.sort(key=index.__getitem__)


def join_chains(a: Chain, b: Chain, odf: dict, cfg: AnnotateConfig, pool: ThreadPoolExecutor) -> Chain | None:
    """``b`` appended to ``a`` by one checked odometry step from a's last tracked frame
    (constant velocity) or the one before; None when neither step works."""
    first = b.tracked[0]
    for back, prev in enumerate(a.tracked[-1:-3:-1]):
        init = np.linalg.matrix_power(invert_transform(a.velocity), back + 1)
        T, fit, _ = checked_odometry(odf[first], odf[prev], init, cfg, predicted=a.moving)
        if T is not None:
            T_w_b = a.poses[prev] @ T
            edge = (first, prev, T, pool.submit(odometry_information, odf[first], odf[prev], T, cfg), False)
            return Chain(a.poses | {f: T_w_b @ P for f, P in b.poses.items()},
                         a.fitness | b.fitness | {first: fit}, a.lost | b.lost, a.edges + [edge] + b.edges,
                         a.tracked + b.tracked, b.velocity, b.moving, appended_segments(a, prev, b))
    return None


def appended_segments(a: Chain, ref: int, b: Chain) -> dict[int, int]:
    """The segments of chain ``b`` appended to ``a`` from a's frame ``ref``: b's first
    segment continues ref's, its later ones are numbered after a's."""
    top = max(a.segments.values(), default=0)
    out = dict(a.segments)
    for f in b.tracked:
        seg = a.segment_of(ref) if b.segment_of(f) == 0 else top + b.segment_of(f)
        if seg:
            out[f] = seg
    return out


def _slam_track(frames: Sequence[Frame], cfg: AnnotateConfig, pool: ThreadPoolExecutor,
                progress: Callable[[int, int], None] | None, boxes: Boxes | None = None) -> CameraTrack:
    """:func:`slam_track`; the chain's information matrices are computed on ``pool`` meanwhile.
    With ``cfg.workers`` >= 2 the two halves of the sequence are tracked concurrently, then
    joined by one odometry step; sequentially from the first half's end if that fails or if
    the second half lost most of its frames (its first frame was bad)."""
    odf = prepare_odometry_frames(frames, cfg, keypoints=uses_keypoints(cfg), boxes=boxes)
    ids = [f.frame_id for f in frames]
    done = [0]

    def tick() -> None:
        done[0] += 1
        if progress is not None:
            progress(done[0], len(ids))

    half = len(ids) // 2
    if cfg.workers >= 2 and half >= 8:
        with ThreadPoolExecutor(max_workers=1) as second:
            later = second.submit(odometry_chain, ids[half:], odf, cfg, pool, tick)
            chain = odometry_chain(ids[:half], odf, cfg, pool, tick)
            b = later.result()
            joined = join_chains(chain, b, odf, cfg, pool) if len(b.lost) < len(b.tracked) else None
        chain = joined if joined is not None else odometry_chain_from(chain, ids[half:], odf, cfg, pool)
    else:
        chain = odometry_chain(ids, odf, cfg, pool, tick)
    poses, fitness, lost, edges, tracked = chain.poses, chain.fitness, chain.lost, chain.edges, chain.tracked
    # loop closures between keyframes the chain puts close together (in one segment's frame)
    keys = tracked[:: cfg.loop_closure_stride]
    unit = max(1, int(np.median(np.diff(ids)))) if len(ids) > 1 else 1  # the capture's frame-id step
    for a_i, a in enumerate(keys):
        for b in keys[a_i + 1:]:
            if abs(b - a) / unit < cfg.loop_closure_min_gap or chain.segment_of(a) != chain.segment_of(b):
                continue
            T_ab = invert_transform(poses[a]) @ poses[b]
            ang = np.rad2deg(rotation_angle(np.eye(3), T_ab[:3, :3]))
            if np.linalg.norm(T_ab[:3, 3]) > cfg.loop_closure_max_distance_m or ang > cfg.loop_closure_max_angle_deg:
                continue
            closure = loop_closure(odf[b], odf[a], T_ab, cfg)
            if closure is not None:
                edges.append((b, a, *closure, True))
    edges = [(a, b, T, info.result() if isinstance(info, Future) else info, unc) for a, b, T, info, unc in edges]
    for seg in sorted(set(chain.segment_of(f) for f in tracked)):  # each segment's graph on its own
        mine = [f for f in tracked if chain.segment_of(f) == seg]
        seg_edges = [e for e in edges if chain.segment_of(e[0]) == seg]
        if any(e[4] for e in seg_edges):
            poses |= optimise_pose_graph(mine, poses, seg_edges)
    return CameraTrack(poses, fitness, lost, "slam", dict(chain.segments))


def loop_closure(src: OdoFrame, dst: OdoFrame, T_dst_src: NDArray[np.float64], cfg: AnnotateConfig
                 ) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
    """A loop-closure edge of keyframe ``src`` into the earlier keyframe ``dst``: odometry
    from the chain's ``T_dst_src``, kept when the frames' matched keypoints agree with it
    (at least ``cfg.odometry_feature_min_agreement`` of their motion's matches) and at least
    ``cfg.loop_closure_min_agreement`` of ``src``'s depth landing on ``dst``'s agrees with it
    (:func:`depth_agreement_of`). Returns (T_dst_src (4, 4), information (6, 6)) or None."""
    T, _, _, _ = odometry(src, dst, T_dst_src, cfg, with_information=False)
    if T is None:
        return None
    motion = keypoint_motion(src, dst, cfg)
    if motion is not None and feature_agreement(motion, T) < cfg.odometry_feature_min_agreement:
        return None
    if depth_agreement_of(src, dst, T, cfg) < cfg.loop_closure_min_agreement:
        return None
    return T, odometry_information(src, dst, T, cfg)  # only for the closures kept


def odometry_chain_from(a: Chain, ids: Sequence[int], odf: dict, cfg: AnnotateConfig,
                        pool: ThreadPoolExecutor) -> Chain:
    """``a`` continued over ``ids`` sequentially (the fall-back when two chains do not join)."""
    b = odometry_chain([a.tracked[-1], *ids], odf, cfg, pool, velocity=a.velocity if a.moving else None)
    T = a.poses[a.tracked[-1]]
    return Chain(a.poses | {f: T @ P for f, P in b.poses.items()}, a.fitness | {f: v for f, v in b.fitness.items()
                 if f != a.tracked[-1]}, a.lost | b.lost, a.edges + b.edges, a.tracked + b.tracked[1:], b.velocity,
                 b.moving, appended_segments(a, a.tracked[-1], b))


def optimise_pose_graph(
    ids: Sequence[int], poses: dict[int, NDArray], edges: Sequence[tuple[int, int, NDArray, NDArray, bool]]
) -> dict[int, NDArray[np.float64]]:
    """Open3D pose-graph optimisation; nodes are T_world_cam, edges T_dst_src. Node ids[0] fixed."""
    index = {fid: i for i, fid in enumerate(ids)}
    pg = reg.PoseGraph()
    for fid in ids:
        pg.nodes.append(reg.PoseGraphNode(poses[fid]))
    for s, t, T, info, unc in edges:
        pg.edges.append(reg.PoseGraphEdge(index[s], index[t], T, info, uncertain=unc))
    opt = reg.GlobalOptimizationOption(max_correspondence_distance=0.03, edge_prune_threshold=0.25,
                                       preference_loop_closure=1.0, reference_node=0)
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        reg.global_optimization(pg, reg.GlobalOptimizationLevenbergMarquardt(),
                                reg.GlobalOptimizationConvergenceCriteria(), opt)
    return {fid: np.asarray(pg.nodes[index[fid]].pose).copy() for fid in ids}


def build_map(frames: Sequence[Frame], poses: dict[int, NDArray], cfg: AnnotateConfig,
              skip: int | None = None) -> o3d.geometry.PointCloud:
    """World-frame voxel map (with normals) of the frames' depth at ``poses``."""
    chunks = [frame_points(f, cfg.map_pixel_stride) @ poses[f.frame_id][:3, :3].T + poses[f.frame_id][:3, 3]
              for f in frames if f.frame_id in poses and f.frame_id != skip]
    pts = np.concatenate(chunks) if chunks else np.zeros((0, 3))
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)).voxel_down_sample(cfg.map_voxel_m)
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3 * cfg.map_voxel_m, max_nn=20))
    return pcd


def refine_track(frames: Sequence[Frame], track: CameraTrack, cfg: AnnotateConfig) -> CameraTrack:
    """``cfg.refine_camera_poses`` rounds of frame-to-map point-to-plane ICP (see module doc)."""
    poses = dict(track.T_world_cam)
    fitness = dict(track.fitness)
    lost = dict(track.lost)
    if len(poses) < 2:
        return track
    thr = cfg.map_icp_threshold_m
    pts = {f.frame_id: np.asarray(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(
        frame_points(f, cfg.map_pixel_stride))).voxel_down_sample(cfg.map_source_voxel_m).points) for f in frames}
    for seg in sorted(set(track.segment_of(f) for f in poses)):  # each segment against its own map
        mine = {fid: T for fid, T in poses.items() if track.segment_of(fid) == seg}
        ref_id = next(iter(mine))
        for _ in range(cfg.refine_camera_poses if len(mine) > 1 else 0):
            world = build_map(frames, mine, cfg)
            target = IndexedTarget.build(np.asarray(world.points), np.asarray(world.normals))
            new = {}
            for fid, T in mine.items():
                new[fid], fitness[fid], _ = point_to_plane_icp(pts[fid], target, T, thr, cfg.map_icp_iterations)
            # keep the segment's frame where it was: re-anchor on its first frame
            anchor = mine[ref_id] @ invert_transform(new[ref_id])
            mine = {fid: anchor @ T for fid, T in new.items()}
        poses |= mine
    for fid in list(poses):
        if fitness[fid] < cfg.odometry_min_fitness:
            lost[fid] = f"lost track: disagrees with the map (fitness {fitness[fid]:.2f})"
            del poses[fid]
    return CameraTrack(poses, fitness, lost, track.source, {f: s for f, s in track.segments.items() if f in poses})


def device_track(frames: Sequence[Frame]) -> CameraTrack:
    """Camera poses as the device gave them in scene_camera.json."""
    poses = {f.frame_id: f.T_world_cam for f in frames if f.T_world_cam is not None}
    lost = {f.frame_id: "no device camera pose in scene_camera.json" for f in frames if f.T_world_cam is None}
    return CameraTrack(poses, {k: 1.0 for k in poses}, lost, "device")


def track_to_rows(scene_id: str, frame_ids: Sequence[int], track: CameraTrack) -> list[dict]:
    """Rows of the camera_poses table (schema CAMERA_POSES) for every frame id."""
    rows = []
    for fid in frame_ids:
        T = track.T_world_cam.get(fid)
        rows.append({"scene_id": scene_id, "frame_id": fid,
                     "T_world_cam": transform_to_list(T) if T is not None else None,
                     "source": track.source if len(frame_ids) > 1 else "identity", "tracked": T is not None,
                     "fitness": float(track.fitness.get(fid, 0.0)), "reject_reason": track.lost.get(fid, ""),
                     "segment": track.segment_of(fid) if T is not None else None})
    return rows


def segments_from_rows(rows: Sequence[dict]) -> dict[int, int]:
    """{frame_id: segment} of the tracked camera_poses rows in a segment other than 0 (the
    inverse of :func:`track_to_rows`' ``segment`` column; absent or null: segment 0)."""
    return {int(r["frame_id"]): int(r["segment"]) for r in rows if r["tracked"] and r.get("segment")}


def estimate_camera_poses(frames: Sequence[Frame], cfg: AnnotateConfig, source: str,
                          progress: Callable[[int, int], None] | None = None, boxes: Boxes | None = None
                          ) -> CameraTrack:
    """Camera poses of a sequence from ``source`` ("slam" or "device"), then refined. SLAM
    by ``cfg.slam_method``: the odometry chain (:func:`slam_track`, its steps checked against
    the objects' detections ``boxes`` where given) or frame-to-model tracking
    (:func:`selfpose.annotate.model_track.model_track`)."""
    if len(frames) == 1:
        return CameraTrack({frames[0].frame_id: np.eye(4)}, {frames[0].frame_id: 1.0}, {}, "identity")
    if source == "device":
        track = device_track(frames)
    elif cfg.slam_method == "model":
        from selfpose.annotate.model_track import model_track

        track = model_track(frames, cfg, progress)
    else:
        track = slam_track(frames, cfg, progress, boxes)
    return refine_track(frames, track, cfg)


def run_camera_poses(
    frames_path: str | Path, store_root: str | Path, cfg: AnnotateConfig, source: str | None = None,
    progress: Callable[[int, int], None] | None = None, detections_path: str | Path | None = None,
) -> StageRecord:
    """Stage 6a: the camera_poses table (all accepted frames; lost ones with the reason);
    ``detections_path``: stage 2's table, whose boxes check the SLAM steps."""
    t0 = time.perf_counter()
    rows_f = frame_rows(frames_path)
    source = source or cfg.camera_poses
    frames = ordered_map(lambda r: load_frame(r, cfg, with_rgb=cfg.odometry_method != "point_to_plane"), rows_f,
                         cfg.workers)
    boxes: dict[int, list[tuple[int, list[float]]]] = {}
    if detections_path is not None:
        for d in read_table(detections_path, DETECTIONS).to_pylist():
            boxes.setdefault(int(d["frame_id"]), []).append((int(d["obj_id"]), list(d["bbox"])))
    track = estimate_camera_poses(frames, cfg, source, progress, boxes)
    scene_id = rows_f[0]["scene_id"] if rows_f else ""
    rows = track_to_rows(scene_id, [f.frame_id for f in frames], track)
    ref = write_table(store_root, "camera_poses", to_table(rows, CAMERA_POSES))
    return StageRecord("camera_poses", {"camera_poses": ref}, time.perf_counter() - t0, len(frames),
                       {"n_tracked": len(track.T_world_cam), "n_lost": len(track.lost), "source": source,
                        "n_frames_with_boxes": len(boxes)})


def frame_to_frame_track(frames: Sequence[Frame], cfg: AnnotateConfig) -> CameraTrack:
    """Plain frame-to-frame Open3D RGB-D odometry (identity start, no fallback, no loop
    closure, no refinement): the baseline ``track-camera`` is compared against."""
    if not frames:
        return CameraTrack({}, {}, {}, "odometry")
    scale = odometry_scale(frames[0], cfg)
    prev = prepare_odometry_frame(frames[0], scale)
    poses = {frames[0].frame_id: np.eye(4)}
    lost: dict[int, str] = {}
    fitness = {frames[0].frame_id: 1.0}
    T_w = np.eye(4)
    for f in frames[1:]:
        cur = prepare_odometry_frame(f, scale)
        T, fit, _, reason = odometry(cur, prev, np.eye(4), cfg)
        if T is None:
            lost[f.frame_id] = f"lost track: {reason}"
        else:
            T_w = T_w @ T
            poses[f.frame_id] = T_w.copy()
            fitness[f.frame_id] = fit
            prev = cur
    return CameraTrack(poses, fitness, lost, "odometry")
