"""Object anchors for camera tracking (selfpose/annotate/anchors.py) and the odometry step
they check (selfpose/annotate/slam.py ``anchored_odometry``).

Synthetic: a camera 0.5 m above a flat floor looking straight down, a 5 cm block on it; the
second frame is the camera moved 3 cm sideways. The floor alone leaves the motion along it
free; the block pins it.
"""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from selfpose.annotate import slam
from selfpose.annotate.anchors import ObjectAnchor, anchor_error, anchored_start, frame_anchors
from selfpose.annotate.collect import Frame
from selfpose.config import AnnotateConfig
from selfpose.geometry import axis_angle_to_matrix, make_transform

H, W = 288, 320
K = np.array([[250.0, 0.0, 160.0], [0.0, 250.0, 144.0], [0.0, 0.0, 1.0]])
FLOOR_M, BLOCK_TOP_M, HALF_M = 0.5, 0.45, 0.025  # camera-to-floor, camera-to-block-top, block half side
CFG = AnnotateConfig(odometry_method="point_to_plane", relocalise=False)


def floor_with_block(cam_x: float) -> tuple[np.ndarray, list[float]]:
    """(H, W) float32 depth of the floor and block seen from the camera at x = ``cam_x`` (m,
    the first camera's frame, no rotation), and the block's box [x, y, w, h] in pixels."""
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    rx, ry = (u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1]
    on_top = (np.abs(cam_x + rx * BLOCK_TOP_M) < HALF_M) & (np.abs(ry * BLOCK_TOP_M) < HALF_M)
    depth = np.where(on_top, BLOCK_TOP_M, FLOOR_M).astype(np.float32)
    vs, us = np.nonzero(on_top)
    return depth, [float(us.min()), float(vs.min()), float(us.max() - us.min() + 1), float(vs.max() - vs.min() + 1)]


def two_frames(with_boxes: bool = True) -> dict[int, slam.OdoFrame]:
    grey = np.full((H, W, 3), 128, dtype=np.uint8)
    (d0, b0), (d1, b1) = floor_with_block(0.0), floor_with_block(0.03)
    frames = [Frame(0, grey, d0, K, None), Frame(1, grey, d1, K, None)]
    boxes = {0: [(1, b0)], 1: [(1, b1)]} if with_boxes else None
    return slam.prepare_odometry_frames(frames, CFG, boxes=boxes)


TRUE_STEP = make_transform(np.eye(3), [0.03, 0.0, 0.0])  # frame 1's points into frame 0's


def test_frame_anchors_keep_single_boxes_away_from_the_border() -> None:
    depth, box = floor_with_block(0.0)
    a = frame_anchors(depth, K, [(1, box), (2, [0.0, 10.0, 20.0, 20.0]), (3, box), (3, [200.0, 100.0, 10.0, 10.0])])
    assert set(a) == {1}  # obj 2 touches the border, obj 3 has two boxes
    np.testing.assert_allclose(a[1].centre_px, [box[0] + box[2] / 2, box[1] + box[3] / 2])
    np.testing.assert_allclose(a[1].point, [0.0, 0.0, BLOCK_TOP_M], atol=2e-3)
    assert a[1].size_px == max(box[2], box[3])


def test_anchor_error_is_zero_for_the_true_step_and_grows_with_a_slide() -> None:
    odf = two_frames()
    src, dst = odf[1].anchors, odf[0].anchors
    assert anchor_error(TRUE_STEP, src, dst) < 0.1
    slid = make_transform(np.eye(3), [0.03, 0.10, 0.0])  # 10 cm along the floor: 2 block sides
    assert anchor_error(slid, src, dst) > 1.5
    assert anchor_error(TRUE_STEP, src, {}) is None


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(-1.0, 1.0), min_size=3, max_size=3), st.floats(0.0, 1.0))
def test_anchored_start_carries_the_source_point_onto_the_destination(axis: list[float], angle: float) -> None:
    R = axis_angle_to_matrix(np.asarray(axis) * angle) if np.linalg.norm(axis) > 1e-3 else np.eye(3)
    src = {1: ObjectAnchor(np.array([10.0, 10.0]), 5.0, np.array([0.1, -0.2, 0.6]), K)}
    dst = {1: ObjectAnchor(np.array([12.0, 9.0]), 5.0, np.array([-0.3, 0.05, 0.9]), K)}
    T = anchored_start(R, src, dst)
    np.testing.assert_allclose(T[:3, :3], R)
    np.testing.assert_allclose(T[:3, :3] @ src[1].point + T[:3, 3], dst[1].point, atol=1e-12)
    assert anchored_start(R, src, {}) is None


def test_a_step_slid_along_the_floor_is_redone_from_the_detections() -> None:
    odf = two_frames()
    slid = make_transform(np.eye(3), [0.03, 0.10, 0.0])
    T, _ = slam.anchored_odometry(odf[1], odf[0], slid, 1.0, np.eye(4), CFG)
    assert np.linalg.norm(T[:3, 3] - TRUE_STEP[:3, 3]) < 0.005


def test_a_step_that_agrees_with_the_detections_or_has_none_is_kept() -> None:
    odf = two_frames()
    T, fit = slam.anchored_odometry(odf[1], odf[0], TRUE_STEP, 0.9, np.eye(4), CFG)
    assert T is TRUE_STEP and fit == 0.9
    bare = two_frames(with_boxes=False)
    slid = make_transform(np.eye(3), [0.03, 0.10, 0.0])
    assert slam.anchored_odometry(bare[1], bare[0], slid, 1.0, np.eye(4), CFG)[0] is slid
    off = CFG.model_copy(update={"odometry_anchor_check": 0.0})
    assert slam.anchored_odometry(odf[1], odf[0], slid, 1.0, np.eye(4), off)[0] is slid
