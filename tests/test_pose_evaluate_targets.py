"""Which GT instances ``evaluate_pose`` scores: BOP's evaluation targets (visible, and at
least ``MIN_TARGET_VISIB_FRACT`` of the projected model visible where scene_gt_info says)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from selfpose.metrics import MIN_TARGET_VISIB_FRACT
from selfpose.pose.data import read_bop_frames
from selfpose.pose.evaluate import evaluate_pose
from selfpose.pose.inference import PoseEstimate
from selfpose.pose.toydata import render_toy_frames, write_toy_dataset


class GroundTruthEstimator:
    """Answers every frame with the GT pose of its first instance (the scorer under test, not a
    model, is what these tests exercise); ``finds`` off: answers nothing."""

    def __init__(self, finds: bool = True) -> None:
        self.obj_ids = [1]
        self.finds = finds
        self.frames: dict[int, object] = {}

    def predict(self, rgb, depth_m, K, boxes=None, refine=True, masks=None):
        if not self.finds:
            return []
        f = self.frames[id(rgb)]
        inst = f.instances[0]
        return [PoseEstimate(inst.obj_id, inst.T_cam_obj.copy(), 1.0, inst.mask_visib, list(inst.box))]


def test_read_bop_frames_carries_the_visible_fraction(tmp_path):
    model = write_toy_dataset(tmp_path / "ds", {"stage1": 3}, width=96, height=80)
    info_path = tmp_path / "ds" / "scenes" / "stage1" / "scene_gt_info.json"
    info = json.loads(info_path.read_text())
    first = sorted(info, key=int)[0]
    info[first][0]["visib_fract"] = 0.04
    info_path.write_text(json.dumps(info))
    frames = list(read_bop_frames(tmp_path / "ds", ["stage1"]))
    vf = {f.frame_id: f.instances[0].visib_fract for f in frames}
    assert vf[int(first)] == pytest.approx(0.04)
    assert all(v is not None and v > MIN_TARGET_VISIB_FRACT for k, v in vf.items() if k != int(first))
    # a frame whose target is all but out of view is not scored; the others are, a model that
    # finds nothing there scoring misses
    est = GroundTruthEstimator(finds=False)
    res = evaluate_pose(est, frames, {1: model}, use_gt_boxes=True)
    assert len(res.records) == len(frames) - 1
    assert {r["frame_id"] for r in res.records} == {f.frame_id for f in frames} - {int(first)}
    assert res.summary()["missed"] == len(frames) - 1 and res.summary()["auc"] == 0.0
    # with no visibility floor every visible instance is a target
    assert len(evaluate_pose(est, frames, {1: model}, use_gt_boxes=True, min_visib_fract=0.0).records) == len(frames)


def test_instances_without_gt_info_are_targets_when_visible():
    frames, model = render_toy_frames(4, seed=5)
    est = GroundTruthEstimator()
    est.frames = {id(f.rgb): f for f in frames}
    assert all(f.instances[0].visib_fract is None for f in frames)
    res = evaluate_pose(est, frames, {1: model}, use_gt_boxes=True)
    assert len(res.records) == 4
    np.testing.assert_allclose([r["error_m"] for r in res.records], 0.0, atol=1e-9)


def test_bad_visibility_floor_is_rejected():
    frames, model = render_toy_frames(1, seed=5)
    with pytest.raises(ValueError, match="min_visib_fract"):
        evaluate_pose(GroundTruthEstimator(), frames, {1: model}, min_visib_fract=1.5)
