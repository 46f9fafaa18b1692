"""Pose data: crops from BOP scenes, pad-and-mask batches, toy scenes in BOP layout."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from selfpose.config import named_config
from selfpose.errors import InputError
from selfpose.geometry import invert_transform, transform_points
from selfpose.pose.data import (
    PoseCropDataset,
    build_crop_items,
    build_detection_items,
    collate_pose,
    dataset_digest,
    list_scenes,
    make_crop,
    read_bop_frames,
)
from selfpose.pose.toydata import render_toy_frames, write_toy_dataset

torch.set_num_threads(1)
CFG = named_config("tiny").pose


@pytest.fixture(scope="module")
def toy():
    return render_toy_frames(6, seed=3)


def test_crop_points_lie_on_the_object_where_labelled(toy):
    frames, model = toy
    f = frames[0]
    inst = f.instances[0]
    c = make_crop(f.rgb, f.depth_m, f.K, inst.box, 32, 0.1, 200, np.random.default_rng(0), label_mask=inst.mask_visib)
    assert c.rgb.shape == (32, 32, 3) and len(c.points) == 200
    assert c.pix.min() >= 0 and c.pix.max() < 32
    p_obj = transform_points(invert_transform(inst.T_cam_obj), c.points[c.labels])
    lo, hi = model.vertices.min(0) - 0.01, model.vertices.max(0) + 0.01
    assert np.all((p_obj >= lo) & (p_obj <= hi))
    # image pixels of the points are where their depth came from
    v, u = c.image_pix[:, 0], c.image_pix[:, 1]
    np.testing.assert_allclose(c.points[:, 2], f.depth_m[v, u], atol=1e-6)


def test_pad_and_mask_batches(toy):
    frames, model = toy
    items = build_crop_items(frames, CFG.model, CFG.train, seed=0, train=True)
    assert items
    ds = PoseCropDataset(items, {1: model}, [1], CFG.model, CFG.train, train=True)
    batch = [ds[0], ds[1]]
    batch[1] = {**batch[1], "points": batch[1]["points"][:40], "pix": batch[1]["pix"][:40],
                "labels": batch[1]["labels"][:40]}
    b = collate_pose(batch)
    n = max(len(batch[0]["points"]), 40)
    assert b["points"].shape == (2, n, 3) and b["mask"].shape == (2, n)
    assert int(b["mask"][1].sum()) == 40 and bool(b["mask"][0].all())
    assert float(b["points"][1, 40:].abs().sum()) == 0.0
    base = PoseCropDataset(items, {1: model}, [1], CFG.model, CFG.train, train=False, baseline=True)
    s = base[0]
    assert len(s["points"]) == CFG.model.baseline_points and bool(s["labels"].all())
    # same epoch -> same sample; other epoch -> resampled
    ds.set_epoch(3)
    a, a2 = ds[0], ds[0]
    ds.set_epoch(4)
    assert torch.equal(a["points"], a2["points"]) and not torch.equal(a["points"], ds[0]["points"])


def test_bop_round_trip_and_errors(tmp_path):
    write_toy_dataset(tmp_path / "ds", {"sim_0000": 3, "stage1": 2}, width=96, height=80)
    assert list_scenes(tmp_path / "ds") == ["sim_0000", "stage1"]
    frames = list(read_bop_frames(tmp_path / "ds", ["sim_0000"]))
    assert len(frames) == 3 and frames[0].rgb.shape == (80, 96, 3)
    inst = frames[0].instances[0]
    assert inst.mask_visib.any() and inst.box[2] > 0
    h1 = dataset_digest(tmp_path / "ds", ["sim_0000"])
    assert h1 == dataset_digest(tmp_path / "ds", ["sim_0000"]) and len(h1["sim_0000"]) == 16
    items = build_detection_items(frames, [1], 0.5)
    assert items[0].image.shape == (40, 48, 3) and items[0].boxes.shape == (1, 4)
    (tmp_path / "ds" / "scenes" / "stage1" / "scene_gt.json").unlink()
    with pytest.raises(InputError, match="scene_gt.json"):
        list(read_bop_frames(tmp_path / "ds", ["stage1"]))
    with pytest.raises(InputError, match="no BOP scenes"):
        list_scenes(tmp_path / "nothing")


@given(st.floats(-np.pi, np.pi))
def test_hue_rotation_keeps_grey_and_brightness(angle: float) -> None:
    from selfpose.pose.data import hue_rotation

    M = hue_rotation(angle)
    np.testing.assert_allclose(M @ M.T, np.eye(3), atol=1e-12)  # a rotation
    np.testing.assert_allclose(M @ np.ones(3), np.ones(3), atol=1e-12)  # greys stay grey
    np.testing.assert_allclose(M.sum(axis=0), np.ones(3), atol=1e-12)  # the channel mean is kept


def test_hue_rotation_by_a_third_turn_cycles_the_channels() -> None:
    from selfpose.pose.data import hue_rotation

    np.testing.assert_allclose(hue_rotation(2 * np.pi / 3) @ np.array([1.0, 0, 0]), [0, 1, 0], atol=1e-12)


def test_color_augment_stays_in_range_and_is_seeded() -> None:
    from selfpose.config import TrainConfig
    from selfpose.pose.data import color_augment

    img = np.random.default_rng(0).random((8, 8, 3)).astype(np.float32)
    a = color_augment(img, np.random.default_rng(5), TrainConfig())
    b = color_augment(img, np.random.default_rng(5), TrainConfig())
    assert a.dtype == np.float32 and a.min() >= 0 and a.max() <= 1
    np.testing.assert_array_equal(a, b)
    off = TrainConfig(hue_jitter_deg=0, saturation_jitter=0, temperature_jitter=0)
    np.testing.assert_array_equal(color_augment(img, np.random.default_rng(5), off), img)
