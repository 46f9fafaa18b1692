"""label_accuracy scores the labels against the GT instances that are evaluation targets
(visib_fract >= MIN_TARGET_VISIB_FRACT where scene_gt_info gives it), and counts every
written label that is wrong, whatever the visibility."""

from __future__ import annotations

import json

import pytest

from selfpose.annotate.modelset import prepare_models
from selfpose.annotate.summary import label_accuracy
from selfpose.geometry import transform_to_list
from selfpose.io import bop
from selfpose.pose.toydata import write_toy_dataset


def _toy_scene(tmp_path):
    """A 4-frame toy scene, its models, and exact labels on its first three frames."""
    write_toy_dataset(tmp_path / "ds", {"stage1": 4}, width=96, height=80)
    scene = tmp_path / "ds" / "scenes" / "stage1"
    models = prepare_models(tmp_path / "ds" / "models", 500)
    gt = bop.read_scene_gt(scene / "scene_gt.json")
    fids = sorted(gt)
    labels = [{"frame_id": f, "obj_id": 1, "accepted": True, "T_cam_obj": transform_to_list(gt[f][0].T_cam_obj),
               "bbox_visib": [0, 0, 1, 1], "bbox_obj": [0, 0, 1, 1]} for f in fids[:3]]
    return scene, models, gt, fids, labels


def _hide(scene, fid: int, visib_fract: float) -> None:
    """Set frame ``fid``'s object visib_fract in scene_gt_info.json."""
    info_path = scene / "scene_gt_info.json"
    info = json.loads(info_path.read_text())
    info[str(fid)][0]["visib_fract"] = visib_fract
    info_path.write_text(json.dumps(info))


def test_a_gt_instance_out_of_view_is_not_a_missed_label(tmp_path):
    scene, models, _, fids, labels = _toy_scene(tmp_path)  # no label on the last frame
    a = label_accuracy(labels, scene, models)
    assert (a["n_gt_instances"], a["n_labelled"]) == (4, 3)
    assert a["label_auc"] == pytest.approx(75.0, abs=0.01)  # the unlabelled target is a miss
    # the last frame's object all but out of view: not a target, so not a miss
    _hide(scene, fids[3], 0.05)
    a = label_accuracy(labels, scene, models)
    assert (a["n_gt_instances"], a["n_labelled"]) == (3, 3)
    assert a["label_auc"] == pytest.approx(100.0, abs=0.01) and a["median_add_m"] == pytest.approx(0.0, abs=1e-9)


def test_a_wrong_label_where_the_object_is_all_but_hidden_is_counted(tmp_path):
    scene, models, gt, fids, labels = _toy_scene(tmp_path)
    off = gt[fids[3]][0].T_cam_obj.copy()
    off[:3, 3] += [0.15, 0.0, 0.0]  # 15 cm off, on a frame that is no evaluation target
    labels.append({**labels[0], "frame_id": fids[3], "T_cam_obj": transform_to_list(off)})
    _hide(scene, fids[3], 0.05)
    a = label_accuracy(labels, scene, models)
    # the target figures leave the hidden instance out ...
    assert (a["n_gt_instances"], a["n_labelled"], a["share_add_below_1cm"]) == (3, 3, 1.0)
    # ... but the label written there is counted, and wrong
    assert (a["n_labels"], a["n_wrong_labels"]) == (4, 1)
    assert a["share_labels_within_tolerance"] == pytest.approx(0.75)
    # a second label of the same object on one frame has no GT instance left: wrong too
    a = label_accuracy(labels + [{**labels[1]}], scene, models)
    assert (a["n_labels"], a["n_wrong_labels"]) == (5, 2)
