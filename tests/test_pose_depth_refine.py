"""Depth ICP refinement of network poses (selfpose.pose.depth_refine)."""

from __future__ import annotations

import numpy as np
import pytest
from annotate_scene import make_scene

from selfpose.annotate.modelset import prepare_models
from selfpose.config import AnnotateConfig
from selfpose.geometry import perturb_pose
from selfpose.io import bop
from selfpose.metrics import add
from selfpose.pose.depth_refine import DepthRefiner
from selfpose.pose.inference import PoseEstimate

CFG = AnnotateConfig(icp_model_points=8000)


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return make_scene(tmp_path_factory.mktemp("refine"), n_frames=4, arc_deg=40.0, seed=5)


def _frame(scene, fid):
    cam = bop.read_scene_camera(scene.scene_dir)[fid]
    depth = bop.read_depth(scene.scene_dir, fid, cam.depth_scale_m)
    gt = bop.read_scene_gt(scene.scene_dir / "scene_gt.json")[fid][0]
    mask = bop.read_mask(scene.scene_dir, fid, 0, visib=True)
    return cam.K, depth, gt, mask


def test_icp_brings_a_pose_10_degrees_off_within_1_cm(scene):
    refiner = DepthRefiner(prepare_models(scene.models_dir, CFG.icp_model_points), CFG)
    pts = refiner.models[1].eval_points
    rng = np.random.default_rng(0)
    for fid in sorted(bop.read_scene_camera(scene.scene_dir))[:3]:
        K, depth, gt, mask = _frame(scene, fid)
        T0 = perturb_pose(gt.T_cam_obj, rng, 10.0, 0.02)
        out, why = refiner.refine(PoseEstimate(1, T0, 0.9, mask, [0, 0, 1, 1]), depth, K)
        assert why == ""
        assert add(T0, gt.T_cam_obj, pts) > 0.02
        assert add(out.T_cam_obj, gt.T_cam_obj, pts) < 0.01  # one 160x144 view at 1.5 m


def test_an_empty_mask_keeps_the_network_pose_with_the_reason(scene):
    refiner = DepthRefiner(prepare_models(scene.models_dir, CFG.icp_model_points), CFG)
    K, depth, gt, mask = _frame(scene, sorted(bop.read_scene_camera(scene.scene_dir))[0])
    pred = PoseEstimate(1, gt.T_cam_obj, 0.9, np.zeros_like(mask), [0, 0, 1, 1])
    out, why = refiner.refine(pred, depth, K)
    assert "too few" in why
    assert np.array_equal(out.T_cam_obj, gt.T_cam_obj)
    other, why2 = refiner.refine(PoseEstimate(7, gt.T_cam_obj, 0.9, mask, [0, 0, 1, 1]), depth, K)
    assert "no model" in why2 and other is not None
