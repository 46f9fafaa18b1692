"""The YOLO-style detector finds the object in simulated frames it was not trained on."""

from __future__ import annotations

import numpy as np
import torch

from selfpose.config import DetectorConfig, named_config
from selfpose.metrics import box_iou
from selfpose.pose.checkpoint import detector_from_checkpoint, load_checkpoint
from selfpose.pose.data import build_detection_items
from selfpose.pose.detector import average_precision, detector_targets
from selfpose.pose.toydata import render_toy_frames
from selfpose.pose.train import evaluate_detector, train_detector

torch.set_num_threads(1)


def test_targets_mark_cells_inside_the_box():
    pos, tbox, tcls = detector_targets([torch.tensor([[16.0, 16.0, 32.0, 16.0]])], [torch.tensor([0])],
                                       (64, 64), 8, 1.5)
    assert pos.shape == (1, 64) and 1 <= int(pos.sum()) <= 8
    assert torch.allclose(tbox[0, pos[0]][0], torch.tensor([16.0, 16.0, 48.0, 32.0]))


def test_average_precision_perfect_and_empty():
    from selfpose.pose.detector import Detection

    gts = [(np.array([[10, 10, 20, 20]], float), np.array([0]))]
    perfect = [[Detection(0, 1, 0.9, [10, 10, 20, 20])]]
    assert average_precision(perfect, gts, 1) == (1.0, 1.0)
    assert average_precision([[]], gts, 1) == (0.0, 0.0)


def test_detector_finds_the_object_in_held_out_frames(tmp_path):
    train, _ = render_toy_frames(48, seed=21, width=128, height=112)
    test, _ = render_toy_frames(12, seed=99, width=128, height=112)
    cfg = DetectorConfig(input_scale=1.0, widths=(8, 16, 24, 32), epochs=20, batch_size=8, lr=5e-3)
    tcfg = named_config("tiny").pose.train
    tr, te = build_detection_items(train, [1], 1.0), build_detection_items(test, [1], 1.0)
    path = train_detector(tr, te, [1], cfg, tcfg, tmp_path / "det.pt")
    det = detector_from_checkpoint(load_checkpoint(path, "selfpose-detector-v1"))
    m = evaluate_detector(det, te)
    assert m["ap50"] >= 0.8 and m["mean_iou"] >= 0.6, m
    from selfpose.pose.detector import decode_detections, prepare_images

    dets = decode_detections(det(prepare_images([test[0].rgb])), cfg, [1], 1.0)[0]
    assert dets and dets[0].obj_id == 1 and box_iou(dets[0].bbox, test[0].instances[0].box) > 0.5
