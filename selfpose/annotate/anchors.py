"""Object anchors for camera tracking (stage 6a): where stage 2 found the object in a frame.

A scene that is mostly a floor or a table gives odometry a plane, which slides freely along
itself, and little texture to stop it: a step can land 10-30 cm off at full overlap. The
object is then the one structure that pins the motion, and stage 2 has already found it in
each frame. An anchor is one object's detected box in one frame: the box centre (pixels)
and the median depth point inside it (camera frame). A step ``T_dst_src`` that agrees with
the detections carries the source anchor's point onto the destination box
(:func:`anchor_error`); a step that does not is tried again from a start that carries it
there (:func:`anchored_start`).

Only unambiguous boxes make anchors: one box of the object in the frame (two instances of
one object could swap between frames), not touching the image border (a clipped box's
centre is not the object's).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from selfpose.camera import backproject_depth

BORDER_PX = 2  # a box this close to the image border is clipped: no anchor


@dataclass(frozen=True)
class ObjectAnchor:
    """One object's detection in one frame: ``centre_px`` (2,) box centre (u, v) pixels,
    ``size_px`` the box's larger side, ``point`` (3,) median of the depth points in the box
    (metres, camera frame), ``K`` (3, 3) the frame's intrinsics."""

    centre_px: NDArray[np.float64]
    size_px: float
    point: NDArray[np.float64]
    K: NDArray[np.float64]


def frame_anchors(depth_m: NDArray[np.float32], K: NDArray[np.float64], boxes: Iterable[tuple[int, list[float]]]
                  ) -> dict[int, ObjectAnchor]:
    """{obj_id: anchor} of one frame from its detections ``boxes`` [(obj_id, [x, y, w, h])]
    (pixels): one per object that has exactly one box, away from the image border and with
    depth inside. ``depth_m`` (H, W) metres (0 = missing)."""
    h, w = depth_m.shape
    by_obj: dict[int, list[list[float]]] = {}
    for obj_id, box in boxes:
        by_obj.setdefault(int(obj_id), []).append([float(v) for v in box])
    out = {}
    for obj_id, bs in by_obj.items():
        if len(bs) != 1:
            continue
        x, y, bw, bh = bs[0]
        if x < BORDER_PX or y < BORDER_PX or x + bw > w - BORDER_PX or y + bh > h - BORDER_PX or min(bw, bh) < 1:
            continue
        mask = np.zeros((h, w), dtype=bool)
        mask[int(y):int(np.ceil(y + bh)), int(x):int(np.ceil(x + bw))] = True
        pts, _ = backproject_depth(depth_m, K, mask)
        if len(pts) == 0:
            continue
        out[obj_id] = ObjectAnchor(np.array([x + 0.5 * bw, y + 0.5 * bh]), float(max(bw, bh)),
                                   np.median(pts, axis=0), np.asarray(K, dtype=np.float64))
    return out


def anchor_error(T_dst_src: NDArray[np.float64], src: Mapping[int, ObjectAnchor], dst: Mapping[int, ObjectAnchor]
                 ) -> float | None:
    """How far the step ``T_dst_src`` (4, 4) carries the source frame's anchor points from the
    destination frame's box centres, in box sizes (the pixel distance over the destination
    box's larger side); the largest over the objects anchored in both frames, None if there
    is none (or a point lands behind the camera: infinity)."""
    common = sorted(set(src) & set(dst))
    if not common:
        return None
    worst = 0.0
    for obj_id in common:
        q = T_dst_src[:3, :3] @ src[obj_id].point + T_dst_src[:3, 3]
        if q[2] <= 1e-6:
            return float("inf")
        uvw = dst[obj_id].K @ q
        err = float(np.linalg.norm(uvw[:2] / uvw[2] - dst[obj_id].centre_px)) / dst[obj_id].size_px
        worst = max(worst, err)
    return worst


def anchored_start(R_dst_src: NDArray[np.float64], src: Mapping[int, ObjectAnchor],
                   dst: Mapping[int, ObjectAnchor]) -> NDArray[np.float64] | None:
    """(4, 4) T_dst_src with rotation ``R_dst_src`` (3, 3) and the translation that carries
    the source anchors' points onto the destination's (mean over the objects anchored in
    both frames); None if there is none."""
    common = sorted(set(src) & set(dst))
    if not common:
        return None
    t = np.mean([dst[o].point - R_dst_src @ src[o].point for o in common], axis=0)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R_dst_src, t
    return T
