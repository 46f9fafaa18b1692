"""A symmetric object through the whole annotation path (issue 17, deliverable 3).

A can (tests/sym_objects.py: continuous symmetry about its axis plus the upside-down flip)
is seen in 14 views; the initial poses of every odd view are turned by a symmetry (120 deg
about the axis, or the flip). Local ICP converges to the turned pose in those views. With
the symmetries in models_info.json every view agrees with the consensus, and every label is
the same world pose; with the same scene and no symmetries listed, the turned views are
outliers or an instance of their own.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from sym_objects import Placed, can_model, make_multi_scene

from selfpose.annotate.pipeline import AnnotateInputs, run_annotation
from selfpose.annotate.symmetry import axis_rotation
from selfpose.config import AnnotateConfig
from selfpose.geometry import (
    axis_angle_to_matrix,
    look_at,
    make_transform,
    rotation_angle,
    transform_from_list,
)
from selfpose.io.schemas import GLOBAL_POSE, LABELS
from selfpose.io.store import read_table
from selfpose.metrics import pose_error

CFG = AnnotateConfig(icp_model_points=8000)
N_FRAMES = 14


@pytest.fixture(scope="module")
def can_scene(tmp_path_factory):
    can = can_model(1)
    T_wo = make_transform(axis_angle_to_matrix([0, 0, 0.3]), [0.05, -0.02, 0.0])
    cams = [look_at([1.2 * np.cos(a), 1.2 * np.sin(a), 0.8], [0, 0, 0.15])
            for a in np.deg2rad(np.linspace(0, 120, N_FRAMES))]
    flip = can.symmetries_discrete[0]
    twist = axis_rotation(np.array([0.0, 0.0, 1.0]), np.array(can.symmetries_continuous[0]["offset"]),
                          np.deg2rad(120))
    return make_multi_scene(tmp_path_factory.mktemp("can"), [Placed(can, T_wo)], cams,
                            turn=lambda i, k: (twist if i % 4 == 1 else flip) if i % 2 else None)


def annotate(scene, out, models_dir=None) -> tuple[dict, list[dict], list[dict]]:
    s = run_annotation(AnnotateInputs(scene.scene_dir, models_dir or scene.models_dir, out,
                                      init_poses=scene.init_poses, camera_poses="device"), CFG)
    return (s, read_table(s["tables"]["global_pose"]["path"], GLOBAL_POSE).to_pylist(),
            read_table(s["tables"]["labels"]["path"], LABELS).to_pylist())


def test_views_turned_by_a_symmetry_are_inliers_and_every_label_is_one_world_pose(can_scene, tmp_path):
    s, poses, labels = annotate(can_scene, tmp_path / "out")
    assert [(g["accepted"], g["n_views"], g["n_outlier_views"]) for g in poses] == [(True, N_FRAMES, 0)]
    acc = [lab for lab in labels if lab["accepted"]]
    assert len(acc) == N_FRAMES, {lab["frame_id"]: lab["reject_reason"] for lab in labels if not lab["accepted"]}
    # each view's own local ICP pose agrees with its label up to a symmetry (stage 7's check)
    assert max(lab["multiview_agreement_m"] for lab in acc) < 0.005
    # every label is the same world pose (plain rotation, no symmetry taken out): < 1 deg, < 2 mm
    T_w = [can_scene.cams[lab["frame_id"]] @ transform_from_list(lab["T_cam_obj"]) for lab in acc]
    assert max(np.rad2deg(rotation_angle(T_w[0][:3, :3], T[:3, :3])) for T in T_w) < 1.0
    assert max(np.linalg.norm(T_w[0][:3, 3] - T[:3, 3]) for T in T_w) < 0.002
    # the global pose is the representative nearest the views' consensus, not another one
    g = poses[0]
    T_final, T_first = transform_from_list(g["T_world_obj"]), transform_from_list(g["T_world_obj_first"])
    assert np.rad2deg(rotation_angle(T_final[:3, :3], T_first[:3, :3])) < 1.0
    assert s["accuracy"]["n_labelled"] == N_FRAMES and s["accuracy"]["median_add_m"] < 0.001


def test_without_the_symmetries_the_turned_views_are_rejected(can_scene, tmp_path):
    """The control: the same scene with models_info.json listing no symmetries."""
    plain = tmp_path / "models"
    plain.mkdir()
    for f in can_scene.models_dir.iterdir():
        (plain / f.name).write_bytes(f.read_bytes())
    info = json.loads((plain / "models_info.json").read_text())
    for v in info.values():
        v.pop("symmetries_discrete", None)
        v.pop("symmetries_continuous", None)
    (plain / "models_info.json").write_text(json.dumps(info))
    _, poses, labels = annotate(can_scene, tmp_path / "out", plain)
    # the views turned 120 deg are outliers of the consensus; the flipped ones (their origin
    # 0.34 m away) make an instance of their own, so the can is labelled twice per frame, or
    # the turned views' labels are vetoed: not one label per frame in any case
    assert sum(g["n_outlier_views"] for g in poses) >= N_FRAMES // 4
    assert len(poses) == 2
    assert sum(lab["accepted"] for lab in labels) != N_FRAMES


def test_bench_scores_a_label_turned_about_the_axis_as_exact(can_scene):
    """benchmarks/bench_generalize.score: labels that are the ground truth turned 70 deg about
    the can's axis score 0, where ADD-S on the same 2000 samples (half their spacing on this
    0.34 m can) gives millimetres; labels 3 mm off score 3 mm."""
    from benchmarks.bench_generalize import score

    model = can_scene.objects[0].model
    off = can_scene.objects[0].T_world_obj @ axis_rotation(np.array([0.0, 0.0, 1.0]),
                                                           np.array(model.symmetries_continuous[0]["offset"]),
                                                           np.deg2rad(70))
    shift = make_transform(np.eye(3), [0.003, 0.0, 0.0])
    for T_wo, want in ((off, 0.0), (shift @ can_scene.objects[0].T_world_obj, 3.0)):
        labels = [{"accepted": True, "frame_id": i, "T_cam_obj": list((np.linalg.inv(T) @ T_wo).reshape(16))}
                  for i, T in enumerate(can_scene.cams)]
        rec = score(labels, can_scene.scene_dir, model)
        assert rec["median_err_mm"] == pytest.approx(want, abs=1e-3)
    pts = model.sample_points(2000, seed=0)
    assert pose_error(off, can_scene.objects[0].T_world_obj, pts, symmetric=True) > 0.003
