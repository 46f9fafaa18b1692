"""Several objects per scene, one partly out of view (issue 17, deliverable 4).

Three instances in 16 views: an asymmetric object (obj 1) and two copies of a symmetric can
(obj 2). The second can starts outside the image, enters it across the left border (its
box clipped there, most of it outside) and is fully in view at the end. Each instance must
come out as its own global pose, and each view's labels must hold every instance that is
visible enough, with boxes inside the image and BOP's visib_fract.
"""

from __future__ import annotations

import numpy as np
import pytest
from annotate_scene import composite_model
from sym_objects import Placed, can_model, make_multi_scene

from selfpose.annotate.modelset import prepare_models
from selfpose.annotate.pipeline import AnnotateInputs, run_annotation
from selfpose.annotate.summary import match_labels
from selfpose.annotate.symmetry import model_symmetries, symmetric_pose_distance
from selfpose.config import AnnotateConfig
from selfpose.geometry import (
    axis_angle_to_matrix,
    look_at,
    make_transform,
    transform_from_list,
    transform_to_list,
)
from selfpose.io import bop
from selfpose.io.schemas import GLOBAL_POSE, LABELS
from selfpose.io.store import read_table

CFG = AnnotateConfig(icp_model_points=8000)
W, H, N = 160, 144, 16


@pytest.fixture(scope="module")
def annotated(tmp_path_factory):
    root = tmp_path_factory.mktemp("multi")
    objs = [Placed(composite_model(1, 0.7), make_transform(axis_angle_to_matrix([0, 0, 0.4]), [0.0, 0.0, 0.0])),
            Placed(can_model(2, 0.12, 0.26), make_transform(np.eye(3), [0.45, 0.4, 0.0])),
            Placed(can_model(2, 0.12, 0.26), make_transform(axis_angle_to_matrix([0, 0, 1.0]), [0.25, -0.95, 0.0]))]
    cams = [look_at([1.3 * np.cos(a), 1.3 * np.sin(a), 0.9], [0, 0, 0.1]) for a in np.deg2rad(np.linspace(-20, 70, N))]
    sc = make_multi_scene(root, objs, cams, width=W, height=H)
    s = run_annotation(AnnotateInputs(sc.scene_dir, sc.models_dir, root / "out", init_poses=sc.init_poses,
                                      camera_poses="device"), CFG)
    poses = read_table(s["tables"]["global_pose"]["path"], GLOBAL_POSE).to_pylist()
    labels = read_table(s["tables"]["labels"]["path"], LABELS).to_pylist()
    return sc, s, poses, labels, root / "out"


def instance_of(sc, poses) -> dict[int, int]:
    """{global_pose instance: index of the scene object it is} (symmetric pose within 1 deg, 5 mm)."""
    out = {}
    for g in poses:
        T = transform_from_list(g["T_world_obj"])
        for k, o in enumerate(sc.objects):
            if o.model.obj_id == g["obj_id"]:
                deg, m = symmetric_pose_distance(T, o.T_world_obj, model_symmetries(o.model))
                if deg < 1.0 and m < 0.005:
                    out[g["instance"]] = k
    return out


def test_each_object_and_each_copy_is_its_own_accepted_instance(annotated):
    sc, _, poses, _, _ = annotated
    assert all(g["accepted"] for g in poses), [g["reject_reason"] for g in poses]
    assert sorted(g["obj_id"] for g in poses) == [1, 2, 2]
    assert sorted(instance_of(sc, poses).values()) == [0, 1, 2]


def test_every_visible_instance_is_labelled_in_each_view_with_a_box_inside_the_image(annotated):
    sc, s, poses, labels, out = annotated
    which = instance_of(sc, poses)
    by = {(lab["frame_id"], which.get(lab["instance"], -1)): lab for lab in labels}
    for fid in range(N):
        for k in (0, 1):  # always fully in view
            assert by[(fid, k)]["accepted"], (fid, k, by[(fid, k)]["reject_reason"])
        gt = sc.info[fid][2]
        lab = by[(fid, 2)]
        if gt.px_count_visib == 0:  # the second can is out of view: never labelled
            assert not lab["accepted"] and "out of view" in lab["reject_reason"]
        if lab["accepted"]:
            x, y, w, h = lab["bbox_obj"]
            assert x >= 0 and y >= 0 and x + w <= W and y + h <= H
            assert abs(lab["visib_fract"] - gt.visib_fract) < 0.05, (fid, lab["visib_fract"], gt.visib_fract)
    # the second can is labelled while mostly outside the image: box at the left border
    cut = [fid for fid in range(N) if by[(fid, 2)]["accepted"] and sc.info[fid][2].visib_fract < 0.8]
    assert len(cut) >= 2 and all(by[(fid, 2)]["bbox_obj"][0] == 0 for fid in cut)
    assert min(by[(fid, 2)]["visib_fract"] for fid in cut) < 0.5
    # the BOP output holds the same labels, each view's instances in order
    scene_gt = bop.read_scene_gt(out / "scene_gt.json")
    info = bop.read_scene_gt_info(out / "scene_gt_info.json")
    for fid in range(N):
        acc = [lab for lab in labels if lab["frame_id"] == fid and lab["accepted"]]
        assert [i.obj_id for i in scene_gt[fid]] == [lab["obj_id"] for lab in acc]
        assert [i.visib_fract for i in info[fid]] == pytest.approx([lab["visib_fract"] for lab in acc])
    acc_ = s["accuracy"]
    assert acc_["median_add_m"] < 0.001 and acc_["share_add_below_1cm"] == 1.0


def test_a_label_is_matched_to_one_ground_truth_copy_only(annotated):
    """Two copies of the can in a frame and one label on the second: the first copy is a miss,
    not scored with the other copy's label (1.4 m off)."""
    sc, _, _, _, _ = annotated
    models = prepare_models(sc.models_dir, 2000)
    gts = [bop.GtInstance(2, np.linalg.inv(sc.cams[12]) @ o.T_world_obj) for o in sc.objects[1:]]
    lab = {"obj_id": 2, "T_cam_obj": transform_to_list(gts[1].T_cam_obj)}
    match = match_labels(gts, [lab], models)
    assert list(match) == [1] and match[1][1] < 1e-9
    assert sorted(match_labels(gts, [lab, lab | {"T_cam_obj": transform_to_list(gts[0].T_cam_obj)}], models)) == [0, 1]
