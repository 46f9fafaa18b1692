"""Stage 6b's first step: the camera track re-anchored to the object wherever the object
comes back into view.

A capture that looks away from its object and back again gives runs of views of it,
separated by frames without one. Over such a gap a SLAM track drifts (centimetres over a
few hundred real frames), so each run's views put the object somewhere else in the world
and the consensus keeps one run only. The object does not move: each run's consensus pose
``T_world_obj`` (:func:`~selfpose.annotate.fusion.robust_pose` over its views) is brought
onto the best-seen run's by one rigid correction ``C = T_anchor @ inv(T_run)`` of that
run's cameras (``T_world_cam <- C @ T_world_cam``); the frames between two runs get a blend
of the two runs' corrections, as the drift grew while the object was out of view. This is
loop closure with the object as the landmark; the joint
refinement (:mod:`selfpose.annotate.objectgraph`) then follows the drift inside each run.
Runs that already agree (within the consensus gates) are left as they are.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
from numpy.typing import NDArray

from selfpose.annotate.symmetry import NO_SYMMETRY, Symmetries, canonical_representative
from selfpose.geometry import (
    axis_angle_to_matrix,
    invert_transform,
    make_transform,
    matrix_to_axis_angle,
    rotation_angle,
    transform_from_list,
)


def view_runs(frame_ids: Sequence[int], max_gap: int, max_span: int | None = None) -> list[list[int]]:
    """The sorted distinct ``frame_ids`` cut into runs wherever two consecutive ids are more
    than ``max_gap`` apart, and, with ``max_span``, wherever a run would span more than
    ``max_span`` frame ids (a long run drifts inside itself too). Raises ValueError for
    ``max_gap`` or ``max_span`` < 1."""
    if max_gap < 1 or (max_span is not None and max_span < 1):
        raise ValueError(f"max_gap and max_span must be >= 1, got {max_gap}, {max_span}")
    runs: list[list[int]] = []
    for f in sorted({int(f) for f in frame_ids}):
        if runs and f - runs[-1][-1] <= max_gap and (max_span is None or f - runs[-1][0] < max_span):
            runs[-1].append(f)
        else:
            runs.append([f])
    return runs


def anchor_corrections(
    views: Sequence[tuple[int, NDArray[np.float64]]], cams: Mapping[int, NDArray[np.float64]],
    max_gap: int, min_views: int, rot_deg: float, trans_m: float, max_shift_m: float,
    syms: Symmetries = NO_SYMMETRY, consensus=None, max_span: int | None = None,
) -> list[tuple[int, int, NDArray[np.float64]]]:
    """Rigid camera corrections that put each run of views of one object onto the best-seen run.

    Args:
        views: (frame_id, ``T_cam_obj`` (4, 4), metres) of one object, at most one per frame.
        cams: ``T_world_cam`` (4, 4), metres, by frame_id (the views' frames are in it).
        max_gap: runs are cut where consecutive view frames are more than this apart.
        max_span: and where a run would span more frame ids than this (None: never).
        min_views: a run needs this many consensus views to be anchored (or to anchor).
        rot_deg, trans_m: runs whose consensus poses are this close already are left alone.
        max_shift_m: runs whose consensus position is farther than this from the anchor's
            are another thing (a false detection that stays put), not drift: left alone. The
            anchor is the run whose runs within this distance hold the most consensus views.
        syms: the object's symmetries (a run's pose is taken as its equivalent nearest the
            anchor's).
        consensus: ``f(list of (4, 4) T_world_obj) -> (T (4, 4), inlier mask)``, the robust
            consensus of a run (:func:`~selfpose.annotate.fusion.robust_pose` with the gates).

    Returns:
        [(first frame, last frame, C)] for each run with enough consensus views, in frame
        order: ``C`` (4, 4) such that ``C @ T_world_cam`` re-anchors its cameras (the identity
        for the anchor and for runs that agree with it). Empty when nothing is to correct.
    """
    by_frame = {int(f): np.asarray(T, dtype=np.float64) for f, T in views}
    runs = view_runs(list(by_frame), max_gap, max_span)
    if len(runs) < 2:
        return []
    poses: dict[int, tuple[NDArray[np.float64], int]] = {}
    for i, run in enumerate(runs):
        T_run, inl = consensus([cams[f] @ by_frame[f] for f in run])
        if int(np.sum(inl)) >= min_views:
            poses[i] = (T_run, int(np.sum(inl)))
    if len(poses) < 2:
        return []
    def near(i: int, j: int) -> bool:
        return bool(np.linalg.norm(poses[i][0][:3, 3] - poses[j][0][:3, 3]) <= max_shift_m)

    anchor = max(sorted(poses), key=lambda i: (sum(poses[j][1] for j in poses if near(i, j)), poses[i][1]))
    T_anchor = poses[anchor][0]
    out, moved = [], False
    for i in sorted(poses):
        C = np.eye(4)
        if i != anchor and near(i, anchor):
            T_run = canonical_representative(poses[i][0], T_anchor, syms)
            if (rotation_angle(T_run[:3, :3], T_anchor[:3, :3]) >= np.radians(rot_deg)
                    or np.linalg.norm(T_run[:3, 3] - T_anchor[:3, 3]) >= trans_m):
                C, moved = T_anchor @ invert_transform(T_run), True
        out.append((runs[i][0], runs[i][-1], C))
    return out if moved else []


def blend_transforms(A: NDArray[np.float64], B: NDArray[np.float64], alpha: float) -> NDArray[np.float64]:
    """(4, 4) rigid transform ``alpha`` of the way from ``A`` to ``B`` (both (4, 4)): the
    rotation along the geodesic, the translation on the straight line; ``A`` at 0, ``B`` at 1."""
    dR = B[:3, :3] @ A[:3, :3].T
    R = axis_angle_to_matrix(alpha * matrix_to_axis_angle(dR)) @ A[:3, :3]
    return make_transform(R, (1 - alpha) * A[:3, 3] + alpha * B[:3, 3])


def apply_corrections(
    cams: Mapping[int, NDArray[np.float64]], corrections: Sequence[tuple[int, int, NDArray[np.float64]]]
) -> dict[int, NDArray[np.float64]]:
    """``cams`` (``T_world_cam`` by frame_id) re-anchored: a frame within a run's frames
    ``[first, last]`` moves to ``C @ T_world_cam``; a frame between two runs gets the blend
    (:func:`blend_transforms`) of their corrections by where it lies between them (the drift
    grew while the object was out of view); before the first run / after the last, that
    run's correction. No corrections: ``cams`` unchanged."""
    out = {int(f): np.asarray(T, dtype=np.float64) for f, T in cams.items()}
    if not corrections:
        return out
    for f in out:
        k = next((i for i, (first, _, _) in enumerate(corrections) if f < first), len(corrections))
        if k == 0:
            C = corrections[0][2]
        elif k == len(corrections) or f <= corrections[k - 1][1]:
            C = corrections[k - 1][2]
        else:
            (_, last, Ca), (first, _, Cb) = corrections[k - 1], corrections[k]
            C = blend_transforms(Ca, Cb, (f - last) / (first - last))
        out[f] = C @ out[f]
    return out


def best_views(local_icp: Sequence[dict], obj_id: int) -> list[tuple[int, NDArray[np.float64]]]:
    """(frame_id, ``T_cam_obj``) of the fittest converged local ICP row of ``obj_id`` per frame,
    in frame order (rows as in the local_icp table)."""
    best: dict[int, dict] = {}
    for r in local_icp:
        f = int(r["frame_id"])
        if int(r["obj_id"]) == obj_id and r["converged"] and r["fitness"] > best.get(f, {}).get("fitness", -1.0):
            best[f] = r
    return [(f, transform_from_list(best[f]["T_cam_obj"])) for f in sorted(best)]
