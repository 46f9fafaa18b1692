"""Stage 7's refutation by nearby frames: a label is rejected when a frame near it sees at
least as much of the same instance and that frame's depth contradicts most of it."""

from __future__ import annotations

import numpy as np
from annotate_scene import composite_model

from selfpose.annotate import labels
from selfpose.annotate.modelset import prepare_models
from selfpose.annotate.scale import resolve_lengths
from selfpose.config import ROBOT_DIAMETER_M, ROBOT_FOCAL_PX, ROBOT_RANGE_M, AnnotateConfig
from selfpose.geometry import axis_angle_to_matrix, make_transform, transform_points
from selfpose.io.models import save_model
from selfpose.render import mask_bbox

CFG = resolve_lengths(AnnotateConfig(), ROBOT_DIAMETER_M, ROBOT_RANGE_M, ROBOT_FOCAL_PX)
K = np.array([[200.0, 0, 80], [0, 200.0, 72], [0, 0, 1]])
W, H = 160, 144


def _row(fid: int, px: int, accepted: bool, instance: int = 0) -> dict:
    return {"frame_id": fid, "instance": instance, "accepted": accepted, "px_count_visib": px}


def test_a_label_near_a_frame_whose_depth_refutes_it_is_rejected():
    rows = [_row(f, 500 + 10 * f, True) for f in range(10)] + [_row(10, 1000, False)]
    position = {f: f for f in range(11)}
    out = labels.refuted_by_neighbours(rows, {(10, 0)}, position, window=4)
    assert sorted(out) == [(f, 0) for f in range(6, 10)]  # within 4 frames of frame 10
    assert "frame 10, 1 frames away" in out[(9, 0)]


def test_a_refuting_frame_that_sees_less_of_the_object_or_another_instance_refutes_nothing():
    rows = [_row(0, 900, True), _row(1, 800, False), _row(2, 900, True, instance=1)]
    assert labels.refuted_by_neighbours(rows, {(1, 0)}, {0: 0, 1: 1, 2: 2}, window=30) == {}


def test_the_window_counts_capture_positions_and_zero_turns_it_off():
    rows = [_row(100, 500, True), _row(300, 900, False)]
    refuting = {(300, 0)}
    assert labels.refuted_by_neighbours(rows, refuting, {100: 0, 300: 1}, window=1)  # adjacent in the capture
    assert labels.refuted_by_neighbours(rows, refuting, {100: 0, 300: 1}, window=0) == {}
    assert labels.refuted_by_neighbours(rows, refuting, {100: 0, 300: 5}, window=4) == {}


def test_depth_that_sees_behind_most_of_the_object_refutes_and_a_near_miss_does_not(tmp_path):
    save_model(tmp_path, composite_model())
    model = next(iter(prepare_models(tmp_path, 4000).values()))
    T_true = make_transform(axis_angle_to_matrix(np.radians(-110) * np.array([1.0, 0.3, 0.0]) / np.hypot(1.0, 0.3)),
                            [0.0, 0.02, 1.2])
    truth = labels.BoxRenderer(transform_points(T_true, model.model.vertices), model.model.faces)
    obs = truth.depth(K, W, H, np.eye(4), [0, 0, W, H])
    obs = np.where(obs > 0, obs, 1.5).astype(np.float32)  # a wall 0.3 m behind the object

    def check(dx: float) -> dict:
        T = T_true.copy()
        T[0, 3] += dx
        r = labels.BoxRenderer(transform_points(T, model.model.vertices), model.model.faces)
        return labels.depth_check(r.depth(K, W, H, np.eye(4), labels.projected_box(model, T, K, W, H, 2)), obs, CFG)

    assert not labels.refutes(check(0.0), CFG)
    far = check(0.4)  # beside the object: the sensor sees the wall behind it
    assert far["depth_inlier_fraction"] < 0.5 and labels.refutes(far, CFG)
    near = check(0.01)  # 1 cm off: may fail the 0.9 inlier gate, but most of it still agrees
    assert near["depth_inlier_fraction"] >= 0.5 and not labels.refutes(near, CFG)


def test_masks_kept_cropped_come_back_as_they_were():
    rng = np.random.default_rng(0)
    for _ in range(20):
        mask = np.zeros((30, 40), dtype=bool)
        r0, c0 = rng.integers(0, 20), rng.integers(0, 30)
        mask[r0:r0 + rng.integers(1, 10), c0:c0 + rng.integers(1, 10)] = rng.random((1, 1)) < 2
        mask &= rng.random(mask.shape) < 0.8
        visib = mask & (rng.random(mask.shape) < 0.5)
        back = labels.uncropped_masks(labels.cropped_masks(mask, visib, mask_bbox(mask)), mask.shape)
        assert np.array_equal(back[0], mask) and np.array_equal(back[1], visib)
    empty = np.zeros((5, 6), dtype=bool)
    assert not labels.uncropped_masks(labels.cropped_masks(empty, empty, mask_bbox(empty)), empty.shape)[0].any()
