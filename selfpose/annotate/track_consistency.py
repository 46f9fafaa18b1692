"""A camera track checked against the depth it was tracked on, without a reference trajectory.

For frame pairs ``gap`` frames apart, frame ``b``'s depth is registered onto frame ``a``'s by
point-to-plane ICP, started from the track's relative pose ``T_a_b = inv(T_world_a) @ T_world_b``.
The correction ICP applies to that pose (translation in metres, rotation in degrees) says how
far the track is from where the two frames' own geometry puts them. A reference trajectory
can take the same check: it is a track too (docs/experiments.md has what it found).

Geometry that lets a frame slide (one plane, a corridor) leaves ICP free along it, so a small
correction is necessary for a consistent track, not sufficient.
"""

from __future__ import annotations

from collections.abc import Mapping, MutableMapping, Sequence
from dataclasses import dataclass

import numpy as np
import open3d as o3d
from numpy.typing import NDArray

from selfpose.annotate.collect import Frame
from selfpose.annotate.slam import frame_points
from selfpose.geometry import invert_transform, rotation_angle
from selfpose.metrics import rigid_poses

reg = o3d.pipelines.registration


@dataclass(frozen=True)
class PairShift:
    """ICP's correction of a track's relative pose of frames ``a`` < ``b``: ``shift_m``
    (metres) and ``shift_deg`` (degrees) of ``inv(T_a_b_track) @ T_a_b_icp``, and ICP's
    fitness (share of ``b``'s points with a match within the last threshold)."""

    a: int
    b: int
    shift_m: float
    shift_deg: float
    fitness: float


def depth_cloud(f: Frame, stride: int = 2, voxel_m: float = 0.01) -> o3d.geometry.PointCloud:
    """Frame ``f``'s depth as a camera-frame point cloud (metres), every ``stride``-th pixel,
    voxel-downsampled by ``voxel_m``, with normals from a 5-voxel neighbourhood."""
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(frame_points(f, stride))).voxel_down_sample(voxel_m)
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel_m, max_nn=30))
    return pcd


def pair_shift(src: o3d.geometry.PointCloud, dst: o3d.geometry.PointCloud, T_dst_src: NDArray[np.float64],
               thresholds_m: Sequence[float] = (0.05, 0.02), iterations: int = 30) -> tuple[float, float, float]:
    """ICP (point-to-plane, one scale per threshold) of ``src`` onto ``dst`` from ``T_dst_src``
    (4, 4); returns (translation metres, rotation degrees, fitness) of its correction."""
    if not thresholds_m:
        raise ValueError("thresholds_m must not be empty")
    T = np.asarray(T_dst_src, dtype=np.float64).copy()
    res = None
    for thr in thresholds_m:
        res = reg.registration_icp(src, dst, thr, T, reg.TransformationEstimationPointToPlane(),
                                   reg.ICPConvergenceCriteria(max_iteration=iterations))
        T = np.asarray(res.transformation)
    D = invert_transform(T_dst_src) @ T
    return float(np.linalg.norm(D[:3, 3])), float(np.rad2deg(rotation_angle(np.eye(3), D[:3, :3]))), float(res.fitness)


def frame_pairs(frame_ids: Sequence[int], gap: int = 30, every: int = 10) -> list[tuple[int, int]]:
    """Pairs (a, b) of a capture's frame ids in their order: ``a`` every ``every``-th id and
    ``b`` the id ``gap`` positions after it. ValueError unless both are at least 1."""
    if gap < 1 or every < 1:
        raise ValueError(f"gap and every must be >= 1, got {gap} and {every}")
    ids = list(frame_ids)
    return [(ids[k], ids[k + gap]) for k in range(0, len(ids) - gap, every)]


def pair_shifts(
    pairs: Sequence[tuple[int, int]],
    frames: Mapping[int, Frame],
    T_world_cam: Mapping[int, NDArray[np.float64]],
    clouds: MutableMapping[int, o3d.geometry.PointCloud] | None = None,
    voxel_m: float = 0.01,
    thresholds_m: Sequence[float] = (0.05, 0.02),
) -> list[PairShift]:
    """:class:`PairShift` of each pair (a, b) whose frames are both in ``T_world_cam``
    ({frame_id: (4, 4) T_world_cam}; rotations taken as their nearest rotation) and both have
    depth; ``frames`` {frame_id: frame} holds at least those. ``clouds``: a cache
    {frame_id: :func:`depth_cloud`} (voxel ``voxel_m``) shared between tracks of the same
    frames; ``thresholds_m``: ICP's correspondence distance per scale (:func:`pair_shift`)."""
    cache: MutableMapping[int, o3d.geometry.PointCloud] = clouds if clouds is not None else {}
    out = []
    for a, b in pairs:
        if a not in T_world_cam or b not in T_world_cam:
            continue
        for fid in (a, b):
            if fid not in cache:
                cache[fid] = depth_cloud(frames[fid], voxel_m=voxel_m)
        if len(cache[a].points) < 10 or len(cache[b].points) < 10:
            continue
        Ta, Tb = rigid_poses([T_world_cam[a], T_world_cam[b]])
        out.append(PairShift(a, b, *pair_shift(cache[b], cache[a], invert_transform(Ta) @ Tb, thresholds_m)))
    return out


def track_pair_shifts(
    frames: Sequence[Frame],
    T_world_cam: Mapping[int, NDArray[np.float64]],
    gap: int = 30,
    every: int = 10,
    clouds: MutableMapping[int, o3d.geometry.PointCloud] | None = None,
    voxel_m: float = 0.01,
    thresholds_m: Sequence[float] = (0.05, 0.02),
) -> list[PairShift]:
    """:func:`pair_shifts` over :func:`frame_pairs` of ``frames`` (in their order)."""
    pairs = frame_pairs([f.frame_id for f in frames], gap, every)
    return pair_shifts(pairs, {f.frame_id: f for f in frames}, T_world_cam, clouds, voxel_m, thresholds_m)


def shift_summary(shifts: Sequence[PairShift]) -> dict[str, float | int | None]:
    """{"pairs", "median_shift_mm", "p90_shift_mm", "median_shift_deg"} of ``shifts`` (None
    without pairs)."""
    if not shifts:
        return {"pairs": 0, "median_shift_mm": None, "p90_shift_mm": None, "median_shift_deg": None}
    mm = np.array([1000.0 * p.shift_m for p in shifts])
    return {"pairs": len(shifts), "median_shift_mm": round(float(np.median(mm)), 2),
            "p90_shift_mm": round(float(np.percentile(mm, 90)), 2),
            "median_shift_deg": round(float(np.median([p.shift_deg for p in shifts])), 3)}
