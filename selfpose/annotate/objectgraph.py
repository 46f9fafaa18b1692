"""Joint refinement of camera poses and object poses: a pose graph with the objects as
landmarks (part of stage 6).

Nodes: the tracked cameras that observe an object, the track's ends and segment changes
(``T_world_cam``; the cameras between them follow them along the track) and each object
instance (``T_world_obj``). Edges: consecutive camera nodes (the relative motion of the
track, certain, weighted by the chained RGB-D odometry information of its steps' depth
images) and camera-object observations: each
view's model-to-depth ICP started from the current Eq. 3 prediction (a few millimetres
off, so it converges where the 15-degree initial pose did not), kept only where a label at
its pose would pass stage 7's depth checks (:func:`observation_rejected`), and marked
uncertain so that wrong observations are pruned by Open3D's line process. Optimised with Levenberg-Marquardt;
device or SLAM drift is removed where the object is seen.

The per-frame work (observations, motion-edge information) runs on ``cfg.workers`` threads
with single-threaded Open3D calls; results are in frame order, independent of thread timing.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import open3d as o3d
from numpy.typing import NDArray

from selfpose.annotate.boxes import projected_box
from selfpose.annotate.collect import Frame
from selfpose.annotate.initial_pose import segment_by_model
from selfpose.annotate.labels import depth_check, reject_reason
from selfpose.annotate.modelset import PreparedModel
from selfpose.annotate.registration import (
    IndexedTarget,
    information_matrix,
    open3d_single_threaded,
    ordered_map,
    point_to_plane_icp,
    projective_icp,
    worker_pool,
)
from selfpose.annotate.slam import OdoFrame, odometry_information, prepare_odometry_frames
from selfpose.annotate.symmetry import canonical_representative, canonical_representatives
from selfpose.camera import backproject_depth
from selfpose.config import AnnotateConfig
from selfpose.geometry import average_rotations, invert_transform, make_transform, transform_points

reg = o3d.pipelines.registration
SEGMENT_JOIN_WEIGHT = 1e-3  # share of a motion edge's information kept between two SLAM track segments


@dataclass
class Observation:
    """One camera-object ICP: frame, instance, T_cam_obj (4, 4), fitness, inlier RMSE (m)."""

    frame_id: int
    instance: int
    T_cam_obj: NDArray[np.float64]
    fitness: float
    rmse: float
    information: NDArray[np.float64]


def icp_subsample(points: NDArray[np.float64], max_points: int) -> NDArray[np.float64]:
    """At most ``max_points`` of (N, 3) ``points``: every ceil(N / max_points)-th one (a fixed,
    deterministic subsample; voxel-downsampled points are in no spatial order)."""
    step = max(1, -(-len(points) // max_points))
    return points[::step]


def observe(f: Frame, model: PreparedModel, target: IndexedTarget, T_pred: NDArray[np.float64],
            cfg: AnnotateConfig, wide: bool = False
            ) -> tuple[NDArray[np.float64], float, float, NDArray[np.float64]] | None:
    """ICP of the model to the frame's depth from ``T_pred`` (T_cam_obj); None if it fails.
    ``cfg.graph_association``: projective (every segmented pixel, partners ray-cast on the
    mesh, :func:`~selfpose.annotate.registration.projective_icp`) or nearest (voxelised,
    subsampled points, nearest model samples).
    ``wide``: the first round's larger segmentation distance and ICP scales (predictions from
    unrefined cameras may be centimetres off). The ICP uses at most ``graph_icp_max_points``
    of the voxelised points; the edge's information uses all of them. With
    ``cfg.graph_depth_check`` a pose that :func:`observation_rejected` rejects is None. The pose returned is
    the symmetric equivalent of the ICP's nearest ``T_pred``
    (:func:`~selfpose.annotate.symmetry.canonical_representative`)."""
    h, w = f.depth.shape
    box = projected_box(model, T_pred, f.K, w, h, 4)
    seg = cfg.graph_first_seg_distance_m if wide else cfg.graph_seg_distance_m
    thresholds = cfg.graph_first_icp_thresholds_m if wide else cfg.graph_icp_thresholds_m
    mask = segment_by_model(f.depth, f.K, model, T_pred, box, seg)
    pts, _ = backproject_depth(f.depth, f.K, mask)
    if len(pts) < cfg.icp_min_points:
        return None
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)).voxel_down_sample(cfg.graph_voxel_m)
    src = np.asarray(pcd.points)
    if cfg.graph_association == "projective":
        thresholds = cfg.graph_first_projective_thresholds_m if wide else cfg.graph_projective_thresholds_m
        T_oc, fit, rmse = projective_icp(pts, model.raycaster, invert_transform(T_pred), thresholds,
                                         cfg.graph_icp_iterations)
    else:
        T_oc, fit, rmse = point_to_plane_icp(icp_subsample(src, cfg.graph_icp_max_points), target,
                                             invert_transform(T_pred), thresholds, cfg.graph_icp_iterations)
    if fit < cfg.icp_min_fitness or not np.all(np.isfinite(T_oc)):
        return None
    if cfg.graph_depth_check and observation_rejected(f, model, invert_transform(T_oc), cfg):
        return None
    # a symmetric object's ICP slides freely along its symmetries (a can turns about its axis):
    # the edge keeps the equivalent nearest the prediction, so the views' edges agree
    T_co = canonical_representative(invert_transform(T_oc), T_pred, model.symmetries)
    # the edge's misalignment is Open3D's X^-1 T_target^-1 T_source, a motion of the source
    # node's frame (the object's): its information comes from the points in that frame
    return T_co, fit, rmse, information_matrix(transform_points(invert_transform(T_co), src)) * cfg.graph_object_weight


def observation_rejected(f: Frame, model: PreparedModel, T_cam_obj: NDArray[np.float64], cfg: AnnotateConfig) -> str:
    """Why the object at an observation's pose ``T_cam_obj`` (4, 4, metres) must not constrain
    the graph ("" when it may): stage 7's depth checks of a label at that pose
    (:func:`~selfpose.annotate.labels.reject_reason`: out of view, barely visible, too few
    visible pixels agreeing with the frame's depth, the sensor seeing through it). ICP fits
    the model to whatever depth lies near the prediction, so in a frame where the object is
    out of view or hidden behind the scene it fits the clutter, and its fitness stays high."""
    h, w = f.depth.shape
    d_model = model.raycaster.depth(f.K, w, h, T_cam_obj, projected_box(model, T_cam_obj, f.K, w, h, 2))
    return reject_reason(depth_check(d_model, f.depth, cfg), cfg)


def refine_with_objects(
    frames: Sequence[Frame],
    cams: Mapping[int, NDArray[np.float64]],
    objects: Sequence[tuple[int, PreparedModel, NDArray[np.float64]]],
    cfg: AnnotateConfig,
    wide: bool = False,
    odometry_frames: Mapping[int, OdoFrame] | None = None,
    motion_weight: float = 1.0,
    motion_information_cache: dict | None = None,
    priors: Mapping[tuple[int, int], Sequence[NDArray[np.float64]]] | None = None,
    segments: Mapping[int, int] | None = None,
) -> tuple[dict[int, NDArray[np.float64]], dict[int, NDArray[np.float64]], list[Observation]]:
    """Optimise cameras and objects jointly. ``objects``: (instance, model, T_world_obj).
    ``odometry_frames``: the frames prepared for odometry (:func:`~selfpose.annotate.slam.prepare_odometry_frames`), reused
    across rounds; prepared here when None. ``motion_weight`` scales the camera-motion edges'
    information (how far the track's relative motion is trusted). ``motion_information_cache``:
    a dict that keeps the motion edges' information matrices from the first call for the
    later rounds (the cameras move millimetres between rounds). ``priors`` {(frame_id, obj_id):
    [T_cam_obj]}: the first round's rescue starts (see :func:`follow_drift`). ``segments`` {frame_id:
    segment}: two consecutive frames of different SLAM track segments are tied by the object, not
    by odometry, so their motion edge keeps only ``SEGMENT_JOIN_WEIGHT`` of its information (the
    graph stays connected). With ``cfg.graph_start_from_observations`` each observed camera
    starts where its observations place it (:func:`observed_cameras`). Returns (cameras {frame_id: T_world_cam},
    objects {instance: T_world_obj}, the observations used)."""
    fr = [f for f in frames if f.frame_id in cams]
    for _, m, _ in objects:  # built before the worker threads share it
        _ = m.raycaster
    if len(fr) < 2 or not objects:
        return dict(cams), {i: T for i, _, T in objects}, []
    if wide and cfg.graph_drift_chunk > 0:
        obs, start = follow_drift(fr, cams, objects, cfg, priors)
    else:
        obs, start = observe_all(fr, cams, objects, cfg, wide), dict(cams)
    if not obs:
        return dict(cams), {i: T for i, _, T in objects}, []
    if cfg.graph_start_from_observations:
        start = observed_cameras(obs, start, {i: T for i, _, T in objects})
    od = odometry_frames if odometry_frames is not None else prepare_odometry_frames(fr, cfg)
    pairs = list(zip(fr[:-1], fr[1:], strict=True))
    rel = [invert_transform(cams[a.frame_id]) @ cams[b.frame_id] for a, b in pairs]
    infos = motion_information_cache.get("infos") if motion_information_cache is not None else None
    if infos is None or len(infos) != len(pairs):
        with open3d_single_threaded():
            infos = ordered_map(lambda k: odometry_information(od[pairs[k][1].frame_id], od[pairs[k][0].frame_id],
                                                               rel[k], cfg, fallback=100.0),
                                range(len(pairs)), cfg.workers)
        if motion_information_cache is not None:
            motion_information_cache["infos"] = infos
    seg = segments or {}
    joins = {k for k, (a, b) in enumerate(pairs) if seg.get(a.frame_id, 0) != seg.get(b.frame_id, 0)}
    weights = [SEGMENT_JOIN_WEIGHT * motion_weight if k in joins else motion_weight for k in range(len(pairs))]
    ids = [f.frame_id for f in fr]
    nodes = graph_node_positions(ids, {o.frame_id for o in obs}, joins)
    pg = reg.PoseGraph()
    index = {}
    for p in nodes:
        index[ids[p]] = len(pg.nodes)
        pg.nodes.append(reg.PoseGraphNode(start[ids[p]]))
    obj_index = {}
    for i, _, T_wo in objects:
        obj_index[i] = len(pg.nodes)
        pg.nodes.append(reg.PoseGraphNode(T_wo))
    for p, q in zip(nodes[:-1], nodes[1:], strict=True):
        T_ab = invert_transform(cams[ids[p]]) @ cams[ids[q]]
        info = chained_information([infos[k] * weights[k] for k in range(p, q)])
        pg.edges.append(reg.PoseGraphEdge(index[ids[q]], index[ids[p]], T_ab, info, uncertain=False))
    for o in obs:
        pg.edges.append(reg.PoseGraphEdge(obj_index[o.instance], index[o.frame_id], o.T_cam_obj, o.information,
                                          uncertain=True))
    opt = reg.GlobalOptimizationOption(max_correspondence_distance=cfg.graph_icp_thresholds_m[-1],
                                       edge_prune_threshold=0.25, preference_loop_closure=1.0, reference_node=0)
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        reg.global_optimization(pg, reg.GlobalOptimizationLevenbergMarquardt(),
                                reg.GlobalOptimizationConvergenceCriteria(), opt)
    solved = {ids[p]: np.asarray(pg.nodes[index[ids[p]]].pose).copy() for p in nodes}
    new_cams = between_nodes(ids, nodes, solved, cams)
    new_objs = {i: np.asarray(pg.nodes[k].pose).copy() for i, k in obj_index.items()}
    return new_cams, new_objs, obs


def graph_node_positions(ids: Sequence[int], observed: set[int], joins: set[int]) -> list[int]:
    """Positions in ``ids`` (frame ids in track order) of the frames that get a pose-graph
    node: the observed ones, the first and the last, and both frames of each join ``k`` in
    ``joins`` (positions k and k + 1 lie in different track segments). The others are placed
    along the track between their nodes (:func:`between_nodes`), which keeps the graph, and
    Open3D's dense solver (cubic in the nodes), as small as the frames the objects constrain."""
    keep = {0, len(ids) - 1} | {p for p, fid in enumerate(ids) if fid in observed}
    for k in joins:
        keep.update((k, k + 1))
    return sorted(keep)


def chained_information(infos: Sequence[NDArray[np.float64]]) -> NDArray[np.float64]:
    """(6, 6) information of a chain of relative motions with (6, 6) ``infos`` each: the
    pseudo-inverse of the sum of their covariances (the steps' errors independent and small);
    one step's information unchanged."""
    if len(infos) == 1:
        return np.asarray(infos[0], dtype=np.float64)
    return np.linalg.pinv(sum(np.linalg.pinv(np.asarray(i, dtype=np.float64)) for i in infos))


def between_nodes(ids: Sequence[int], nodes: Sequence[int], solved: Mapping[int, NDArray[np.float64]],
                  cams: Mapping[int, NDArray[np.float64]]) -> dict[int, NDArray[np.float64]]:
    """{frame_id: T_world_cam} for every frame of ``ids`` (track order): the ``solved`` poses of
    the node frames (positions ``nodes``, sorted, first and last included); each frame between
    two nodes carried from both along the track ``cams`` (its relative motion) and blended by
    its position between them (rotations: weighted chordal mean; translations: linear)."""
    out = {ids[p]: solved[ids[p]] for p in nodes}
    for p, q in zip(nodes[:-1], nodes[1:], strict=True):
        from_p = solved[ids[p]] @ invert_transform(cams[ids[p]])
        from_q = solved[ids[q]] @ invert_transform(cams[ids[q]])
        for k in range(p + 1, q):
            t = (k - p) / (q - p)
            a, b = from_p @ cams[ids[k]], from_q @ cams[ids[k]]
            R = average_rotations(np.stack([a[:3, :3], b[:3, :3]]), np.array([1.0 - t, t]))
            out[ids[k]] = make_transform(R, (1.0 - t) * a[:3, 3] + t * b[:3, 3])
    return out


def frame_observations(f: Frame, T_world_cam: NDArray[np.float64],
                       objects: Sequence[tuple[int, PreparedModel, NDArray[np.float64]]], cfg: AnnotateConfig,
                       wide: bool) -> list[Observation]:
    """The camera-object observations of one frame seen from ``T_world_cam``."""
    out = []
    for i, m, T_wo in objects:
        r = observe(f, m, m.indexed, invert_transform(T_world_cam) @ T_wo, cfg, wide)
        if r is not None:
            out.append(Observation(f.frame_id, i, *r))
    return out


def observe_all(frames: Sequence[Frame], cams: Mapping[int, NDArray[np.float64]],
                objects: Sequence[tuple[int, PreparedModel, NDArray[np.float64]]], cfg: AnnotateConfig,
                wide: bool) -> list[Observation]:
    """Observations of every frame predicted from its camera in ``cams`` (frame order)."""
    with open3d_single_threaded():
        per_frame = ordered_map(lambda f: frame_observations(f, cams[f.frame_id], objects, cfg, wide), frames,
                                cfg.workers)
    return [o for obs in per_frame for o in obs]


def camera_correction(obs: Sequence[Observation], cams: Mapping[int, NDArray[np.float64]],
                      objects: Mapping[int, NDArray[np.float64]]) -> NDArray[np.float64] | None:
    """(4, 4) world-frame correction C with ``C @ T_world_cam`` = the camera that the
    observations imply (``T_world_obj @ inv(T_cam_obj)``): chordal mean of the rotations,
    median of the translations; None without observations."""
    if not obs:
        return None
    Cs = np.asarray([objects[o.instance] @ invert_transform(o.T_cam_obj) @ invert_transform(cams[o.frame_id])
                     for o in obs])
    return make_transform(average_rotations(Cs[:, :3, :3]), np.median(Cs[:, :3, 3], axis=0))


def observed_cameras(obs: Sequence[Observation], cams: Mapping[int, NDArray[np.float64]],
                     objects: Mapping[int, NDArray[np.float64]]) -> dict[int, NDArray[np.float64]]:
    """``cams`` ({frame_id: (4, 4) T_world_cam}) with each observed camera moved to where its
    observations place it, ``T_world_obj @ inv(T_cam_obj)`` (several objects: their
    :func:`camera_correction`); unobserved cameras unchanged."""
    by_frame: dict[int, list[Observation]] = {}
    for o in obs:
        by_frame.setdefault(o.frame_id, []).append(o)
    out = dict(cams)
    for fid, own in by_frame.items():
        out[fid] = camera_correction(own, cams, objects) @ cams[fid]
    return out


def moved_m(o: Observation, T_world_cam: NDArray[np.float64], objects: Mapping[int, NDArray[np.float64]]) -> float:
    """How far (metres) observation ``o`` moved its object's centre from the prediction at ``T_world_cam``."""
    T_pred = invert_transform(T_world_cam) @ objects[o.instance]
    return float(np.linalg.norm(o.T_cam_obj[:3, 3] - T_pred[:3, 3]))


def follow_drift(
    frames: Sequence[Frame],
    cams: Mapping[int, NDArray[np.float64]],
    objects: Sequence[tuple[int, PreparedModel, NDArray[np.float64]]],
    cfg: AnnotateConfig,
    priors: Mapping[tuple[int, int], Sequence[NDArray[np.float64]]] | None = None,
) -> tuple[list[Observation], dict[int, NDArray[np.float64]]]:
    """First-round observations of ``frames``, in order, following the track's drift.

    Frames are observed ``cfg.graph_drift_chunk`` at a time (those on ``cfg.workers``
    threads); each chunk is predicted from its cameras corrected by the correction measured
    on the chunks before (:func:`camera_correction`), so a track that drifts centimetres
    from the object over the sequence stays inside the ICP's capture range; each chunk's
    correction comes from its later half (the frames after a jump of the track).

    An observation whose fitness falls below ``cfg.graph_rescue_fitness_ratio`` x the median
    fitness so far has slid into a wrong minimum (and would drag the correction with it): the
    frame is observed again from each of its ``priors`` of that object ({(frame_id, obj_id):
    [T_cam_obj]}, estimates that do not depend on the track, e.g. the local ICP's; each turned
    to its symmetric equivalent nearest the prediction, so a view that converged to another
    symmetric equivalent observes the same object pose), and the fittest observation that keeps the
    object within half its diameter of the prediction, and beats the first one's fitness by
    ``cfg.graph_rescue_min_gain``, is kept. The first chunk is also observed from the
    correction that the priors imply (the track may start far from the objects' first
    estimate), and that start is kept if its median fitness is higher by that gain.
    Returns the observations and the corrected cameras (the graph's start)."""
    T_wo = {i: T for i, _, T in objects}
    C = np.eye(4)
    obs: list[Observation] = []
    start: dict[int, NDArray[np.float64]] = {}
    fits: list[float] = []

    def observe_frame(f: Frame, C: NDArray[np.float64], ref: float | None) -> list[Observation]:
        T_wc = C @ cams[f.frame_id]
        got = {o.instance: o for o in frame_observations(f, T_wc, objects, cfg, True)}
        for i, m, _ in objects:
            o = got.get(i)
            cands = (priors or {}).get((f.frame_id, m.model.obj_id), ())
            if not cands or ref is None or (o is not None and o.fitness >= cfg.graph_rescue_fitness_ratio * ref):
                continue
            for T_co in canonical_representatives(cands, invert_transform(T_wc) @ T_wo[i], m.symmetries)[0]:
                r = observe(f, m, m.indexed, T_co, cfg, False)
                if r is None or (o is not None and r[1] <= o.fitness + cfg.graph_rescue_min_gain):
                    continue
                new = Observation(f.frame_id, i, *r)
                if moved_m(new, T_wc, T_wo) < 0.5 * m.model.diameter_m:
                    o = new
            if o is not None:
                got[i] = o
        return [got[i] for i, _, _ in objects if i in got]

    def observe_chunk(part: Sequence[Frame], C: NDArray[np.float64], ref: float | None) -> list[list[Observation]]:
        return pool_map(lambda f: observe_frame(f, C, ref), part)

    def median_fitness(got: list[list[Observation]]) -> float:
        return float(np.median([o.fitness for per_frame in got for o in per_frame] or [0.0]))

    with open3d_single_threaded(), worker_pool(cfg.workers) as pool_map:  # one pool for every chunk
        n = cfg.graph_drift_chunk
        for k in range(0, len(frames), n):
            part = frames[k:k + n]
            ref = float(np.median(fits)) if fits else None
            got = observe_chunk(part, C, ref)
            if k == 0 and priors:  # the track may start far from the objects' estimate: try the priors' correction
                first, m_first, _ = objects[0]
                guess = camera_correction(
                    [Observation(f.frame_id, first, T, 0.0, 0.0, np.eye(6)) for f in part
                     if priors.get((f.frame_id, m_first.model.obj_id))
                     for T in canonical_representatives(priors[(f.frame_id, m_first.model.obj_id)],
                                                        invert_transform(cams[f.frame_id]) @ T_wo[first],
                                                        m_first.symmetries)[0]], cams, T_wo)
                if guess is not None:
                    other = observe_chunk(part, guess, ref)
                    if median_fitness(other) > median_fitness(got) + cfg.graph_rescue_min_gain:
                        C, got = guess, other
            for f in part:
                start[f.frame_id] = C @ cams[f.frame_id]
            mine = [o for per_frame in got for o in per_frame]
            latest = [o for per_frame in got[len(got) // 2:] for o in per_frame]
            C_new = camera_correction(latest or mine, cams, T_wo)
            if C_new is not None:
                C = C_new
            fits += [o.fitness for o in mine]
            obs += mine
    return obs, start
