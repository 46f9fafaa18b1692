"""Stage 7's view veto: a view's own confident local ICP pose vetoes a label only when it
explains the view's observed depth better than the label does."""

from __future__ import annotations

import numpy as np
import pytest
from annotate_scene import composite_model

from selfpose.annotate import labels
from selfpose.annotate.modelset import prepare_models
from selfpose.annotate.scale import resolve_lengths
from selfpose.config import ROBOT_DIAMETER_M, ROBOT_FOCAL_PX, ROBOT_RANGE_M, AnnotateConfig
from selfpose.geometry import axis_angle_to_matrix, make_transform, transform_points
from selfpose.io.models import save_model

CFG = resolve_lengths(AnnotateConfig(), ROBOT_DIAMETER_M, ROBOT_RANGE_M, ROBOT_FOCAL_PX)
K = np.array([[200.0, 0, 80], [0, 200.0, 72], [0, 0, 1]])
W, H = 160, 144
ROW = {"width": W, "height": H}


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """The model 1.2 m in front of the camera (camera frame = world frame) on a wall 0.3 m
    behind it; the observed depth with 1 mm noise."""
    d = tmp_path_factory.mktemp("veto")
    save_model(d, composite_model())
    model = next(iter(prepare_models(d, 4000).values()))
    T_true = make_transform(axis_angle_to_matrix(np.radians(-110) * np.array([1.0, 0.3, 0.0]) / np.hypot(1.0, 0.3)), [0.0, 0.02, 1.2])
    r = labels.BoxRenderer(transform_points(T_true, model.model.vertices), model.model.faces)
    obj = r.depth(K, W, H, np.eye(4), [0, 0, W, H])
    obs = np.where(obj > 0, obj, 1.5).astype(np.float32)
    obs += np.random.default_rng(0).normal(0, 0.001, obs.shape).astype(np.float32)
    return model, T_true, obs


def _checks(world, T_label, T_local):
    model, _, obs = world
    r = labels.BoxRenderer(transform_points(T_label, model.model.vertices), model.model.faces)
    box = labels.projected_box(model, T_label, K, W, H, 2)
    chk = labels.depth_check(r.depth(K, W, H, np.eye(4), box), obs, CFG)
    return chk, labels.view_depth_check(r, model, T_label, T_local, K, ROW, obs, CFG)


def _shift(T, dx):
    out = T.copy()
    out[0, 3] += dx
    return out


def test_a_fit_but_wrong_local_pose_does_not_veto_an_accurate_label(world):
    _, T_true, _ = world
    chk, view = _checks(world, T_true, _shift(T_true, 0.03))
    assert not labels.explains_depth_better(view, chk)
    assert labels.reject_reason(chk, CFG, 0.9, 0.03, view) == ""


def test_an_accurate_local_pose_vetoes_a_drifted_label(world):
    _, T_true, _ = world
    chk, view = _checks(world, _shift(T_true, 0.015), T_true)
    assert chk["depth_inlier_fraction"] >= CFG.min_depth_inlier_fraction  # the depth check alone passes it
    assert labels.explains_depth_better(view, chk)
    assert "local ICP pose" in labels.reject_reason(chk, CFG, 0.9, 0.015, view)


def test_view_depth_check_at_the_label_pose_is_the_labels_own(world):
    _, T_true, _ = world
    chk, view = _checks(world, T_true, T_true)
    assert view["depth_median_abs_residual_m"] == pytest.approx(chk["depth_median_abs_residual_m"], abs=1e-5)
    assert view["px_count_all"] == pytest.approx(chk["px_count_all"], rel=0.01)
