"""The YOLO-style detector finds the object in simulated frames it was not trained on."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from selfpose.config import DetectorConfig, named_config
from selfpose.errors import InputError
from selfpose.metrics import box_iou
from selfpose.pose.checkpoint import detector_from_checkpoint, load_checkpoint
from selfpose.pose.data import build_detection_items
from selfpose.pose.detector import average_precision, detector_targets, input_scale_for
from selfpose.pose.toydata import render_toy_frames, toy_object_model
from selfpose.pose.train import evaluate_detector, sized_detector_config, train_detector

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


def test_input_scale_follows_the_object_size_in_pixels():
    cfg = DetectorConfig()  # input_scale 0.5, strides (8, 16), 2 strides across at least
    assert input_scale_for(cfg, 49.5) == 0.5  # the robot in the tiny 160 x 144 stages: as before
    assert input_scale_for(cfg, 20.0) == pytest.approx(0.8)  # 16 px in the net
    assert input_scale_for(cfg, 8.0) == 1.0 and input_scale_for(cfg, None) == 0.5
    assert input_scale_for(DetectorConfig(min_object_strides=None), 8.0) == 0.5


def test_detector_finds_a_small_object_about_20_px_across(tmp_path):
    # the toy object at 1/5 scale (0.12 m) 0.55-0.75 m away: boxes 17.5 px (median longer side); at the
    # default input_scale 0.5 it is ~9 px in the net, about one stride-8 cell, and measured AP50 0.57
    # (1.0 at input_scale 1.0)
    small = toy_object_model(scale=0.2)
    train, _ = render_toy_frames(48, seed=21, width=128, height=112, model=small, distance_m=(0.55, 0.75))
    test, _ = render_toy_frames(12, seed=99, width=128, height=112, model=small, distance_m=(0.55, 0.75))
    base = DetectorConfig(widths=(8, 16, 24, 32), epochs=20, batch_size=8, lr=5e-3)
    cfg = sized_detector_config(base, train, [1])
    assert 0.9 < cfg.input_scale < 1.0
    tr, te = build_detection_items(train, [1], cfg.input_scale), build_detection_items(test, [1], cfg.input_scale)
    det = detector_from_checkpoint(load_checkpoint(
        train_detector(tr, te, [1], cfg, named_config("tiny").pose.train, tmp_path / "det.pt"), "selfpose-detector-v1"))
    assert det.cfg.input_scale == cfg.input_scale  # inference resizes as training did
    m = evaluate_detector(det, te)
    assert m["ap50"] >= 0.9, m


def test_prepare_images_pads_images_of_two_sizes_into_one_batch():
    from selfpose.pose.detector import prepare_images

    a = np.full((112, 128, 3), 255, np.uint8)
    b = np.full((90, 150, 3), 255, np.uint8)
    t = prepare_images([a, b])
    assert t.shape == (2, 3, 112, 160)  # the larger height and width, rounded up to 16
    assert float(t[0, :, :112, :128].min()) == 1.0 and float(t[0, :, :, 128:].max()) == 0.0
    assert float(t[1, :, :90, :150].min()) == 1.0 and float(t[1, :, 90:].max()) == 0.0


def test_detector_trains_on_frames_of_two_sensors(tmp_path):
    big, _ = render_toy_frames(8, seed=21, width=128, height=112)
    small, _ = render_toy_frames(8, seed=22, width=96, height=80)
    cfg = DetectorConfig(input_scale=1.0, widths=(8, 16, 24, 32), epochs=1, batch_size=16, lr=5e-3)
    items = build_detection_items(big + small, [1], 1.0)
    det = detector_from_checkpoint(load_checkpoint(
        train_detector(items, items, [1], cfg, named_config("tiny").pose.train, tmp_path / "det.pt"),
        "selfpose-detector-v1"))
    assert all(np.isfinite(p.detach().numpy()).all() for p in det.parameters())


def test_fine_tuning_starts_from_the_champion_detector_and_keeps_its_input_scale(tmp_path):
    train, _ = render_toy_frames(16, seed=21, width=128, height=112)
    tcfg = named_config("tiny").pose.train
    champ_cfg = DetectorConfig(input_scale=0.75, widths=(8, 16, 24, 32), epochs=2, batch_size=8, lr=5e-3)
    champ_path = train_detector(build_detection_items(train, [1], 0.75), [], [1], champ_cfg, tcfg, tmp_path / "c.pt")
    champ = load_checkpoint(champ_path, "selfpose-detector-v1")
    # zero epochs: the fine-tuned detector is the champion, not a fresh net, at the champion's scale
    ft_cfg = DetectorConfig(input_scale=0.5, widths=(8, 16, 24, 32), epochs=0, batch_size=8, lr=1e-3)
    items = build_detection_items(train, [1], 0.75)
    ft = load_checkpoint(train_detector(items, [], [1], ft_cfg, tcfg, tmp_path / "f0.pt", init_checkpoint=champ_path),
                         "selfpose-detector-v1")
    assert ft["config"]["input_scale"] == 0.75 and ft["config"]["lr"] == 1e-3
    assert all(torch.equal(ft["state_dict"][k], v) for k, v in champ["state_dict"].items())
    fresh = load_checkpoint(train_detector(items, [], [1], champ_cfg.model_copy(update={"epochs": 0}), tcfg,
                                           tmp_path / "s0.pt"), "selfpose-detector-v1")
    assert not all(torch.equal(fresh["state_dict"][k], v) for k, v in champ["state_dict"].items())
    # a detector of other objects is refused
    with pytest.raises(InputError, match="objects"):
        train_detector(build_detection_items(train, [1], 0.75), [], [2], ft_cfg, tcfg, tmp_path / "x.pt",
                       init_checkpoint=champ_path)
