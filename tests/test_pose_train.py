"""Training: the loss falls on a tiny overfit set, checkpoints reload to the same
predictions, an interrupted run resumes to the same weights, the CLI trains and evaluates."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from selfpose.config import named_config
from selfpose.errors import InputError
from selfpose.pose.checkpoint import load_checkpoint, pose_system_from_checkpoint
from selfpose.pose.data import build_crop_items
from selfpose.pose.inference import PoseEstimator
from selfpose.pose.toydata import render_toy_frames, write_toy_dataset
from selfpose.pose.train import train_pose

torch.set_num_threads(1)
TINY = named_config("tiny").pose


@pytest.fixture(scope="module")
def toy():
    frames, model = render_toy_frames(8, seed=11, width=128, height=112)
    return frames, model


@pytest.mark.parametrize("baseline", [False, True])
def test_loss_falls_on_tiny_overfit_set(toy, tmp_path, baseline):
    frames, model = toy
    tc = TINY.train.model_copy(update={"epochs_predict": 12, "epochs_refine": 4, "box_jitter": 0.0,
                                       "color_jitter": 0.0, "depth_noise_m": 0.0, "lr": 3e-3})
    items = build_crop_items(frames[:4], TINY.model, tc, seed=0, train=True)
    ck = load_checkpoint(train_pose(items, items, {1: model}, TINY.model, tc, tmp_path / "p.pt", baseline=baseline),
                         "selfpose-pose-v1")
    pred = [r for r in ck["history"] if r["stage"] == "predict"]
    ref = [r for r in ck["history"] if r["stage"] == "refine"]
    assert pred[-1]["train_loss"] < 0.7 * pred[0]["train_loss"]
    assert pred[-1]["metrics"]["add_init"] < pred[0]["metrics"]["add_init"]
    assert ref[-1]["metrics"]["add_refined"] < ref[-1]["metrics"]["add_init"]  # the refiner helps
    assert ck["kind"] == ("densefusion" if baseline else "posecnn")


def test_save_reload_predicts_the_same_and_resume_matches(toy, tmp_path):
    frames, model = toy
    tc = TINY.train.model_copy(update={"epochs_predict": 2, "epochs_refine": 1})
    items = build_crop_items(frames[:4], TINY.model, tc, seed=0, train=True)
    reports = []
    path = train_pose(items, items[:2], {1: model}, TINY.model, tc, tmp_path / "a" / "pose.pt",
                      callback=reports.append, data_hashes={"s": "x"})
    assert [(r.stage, r.epoch) for r in reports] == [("predict", 0), ("predict", 1), ("refine", 0)]
    assert all(r.samples_per_s > 0 and "add_init" in r.metrics for r in reports)
    ck = load_checkpoint(path, "selfpose-pose-v1")
    assert ck["data_hashes"] == {"s": "x"} and ck["model_config"]["crop_size"] == TINY.model.crop_size
    est1 = PoseEstimator(pose_system_from_checkpoint(ck), None, ck)
    est2 = PoseEstimator.load(path)
    f = frames[5]
    box = [(1, f.instances[0].box)]
    p1, p2 = est1.predict(f.rgb, f.depth_m, f.K, boxes=box), est2.predict(f.rgb, f.depth_m, f.K, boxes=box)
    assert len(p1) == 1 and np.allclose(p1[0].T_cam_obj, p2[0].T_cam_obj) and np.array_equal(p1[0].mask, p2[0].mask)
    assert p1[0].mask.shape == f.depth_m.shape and p1[0].mask.dtype == bool
    R = p1[0].T_cam_obj[:3, :3]
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-5)
    r = est2.refine(f.rgb, f.depth_m, f.K, 1, p1[0].T_cam_obj)
    assert r is not None and r.T_cam_obj.shape == (4, 4)
    # re-crop: the refiner runs again from the estimate, on a crop around the model projected there
    est2.use_refiner = True
    est2.mcfg = est2.mcfg.model_copy(update={"recrop_iterations": 0})
    first = est2.predict(f.rgb, f.depth_m, f.K, boxes=box)[0]
    est2.mcfg = est2.mcfg.model_copy(update={"recrop_iterations": 1})
    again = est2.predict(f.rgb, f.depth_m, f.K, boxes=box)[0]
    tight = est2.box_from_pose(1, first.T_cam_obj, f.K, f.depth_m.shape)
    expected = est2.refine(f.rgb, f.depth_m, f.K, 1, first.T_cam_obj, box=tight)
    assert np.allclose(again.T_cam_obj, expected.T_cam_obj) and not np.allclose(again.T_cam_obj, first.T_cam_obj)
    assert again.bbox == first.bbox == list(map(float, box[0][1])) and again.score == 1.0
    assert np.array_equal(again.mask, expected.mask)
    # the re-crop's own point count: the refine it runs samples that many depth points
    n2 = 2 * est2.mcfg.max_points
    n_dense = len(est2._crop(f.rgb, f.depth_m, f.K, 1, tight, points=n2).points)
    assert n_dense > len(est2._crop(f.rgb, f.depth_m, f.K, 1, tight).points)
    est2.mcfg = est2.mcfg.model_copy(update={"recrop_points": n2})
    dense = est2.predict(f.rgb, f.depth_m, f.K, boxes=box)[0]
    expected = est2.refine(f.rgb, f.depth_m, f.K, 1, first.T_cam_obj, box=tight, points=n2)
    assert np.allclose(dense.T_cam_obj, expected.T_cam_obj) and not np.allclose(dense.T_cam_obj, again.T_cam_obj)
    with pytest.raises(InputError, match="one mask per given box"):
        est2.predict(f.rgb, f.depth_m, f.K, masks=[f.instances[0].mask_visib])
    with pytest.raises(InputError, match="rgb"):
        est2.predict(f.rgb[..., 0], f.depth_m, f.K, boxes=box)
    # interrupted after the first epoch, then resumed: same final weights as the straight run
    tc1 = tc.model_copy(update={"epochs_predict": 1, "epochs_refine": 0})
    b = tmp_path / "b" / "pose.pt"
    train_pose(items, items[:2], {1: model}, TINY.model, tc1, b, data_hashes={"s": "x"})
    last = load_checkpoint(b.with_suffix(".last.pt"), "selfpose-pose-v1")
    last["train_config"] = tc.model_dump(mode="json")  # as if the 3-epoch run had stopped after epoch 0
    torch.save(last, b.with_suffix(".last.pt"))
    resumed = []
    train_pose(items, items[:2], {1: model}, TINY.model, tc, b, callback=resumed.append, data_hashes={"s": "x"})
    assert [(x.stage, x.epoch) for x in resumed] == [("predict", 1), ("refine", 0)]
    ca, cb = load_checkpoint(path, "selfpose-pose-v1"), load_checkpoint(b, "selfpose-pose-v1")
    for k in ca["net"]:
        assert torch.allclose(ca["net"][k], cb["net"][k], atol=1e-6), k


def test_frames_predicted_together_get_the_poses_each_gets_alone(toy, tmp_path, monkeypatch):
    """predict_frames over six frames (one with two boxes, one with none), in batches of three
    crops: each frame's poses, confidences and masks are those predict gives it alone, with
    the refiner and a re-crop."""
    from selfpose.pose import inference

    frames, model = toy
    tc = TINY.train.model_copy(update={"epochs_predict": 2, "epochs_refine": 1})
    items = build_crop_items(frames[:4], TINY.model, tc, seed=0, train=True)
    est = PoseEstimator.load(train_pose(items, items[:2], {1: model}, TINY.model, tc, tmp_path / "pose.pt"))
    est.use_refiner = True
    est.mcfg = est.mcfg.model_copy(update={"recrop_iterations": 1})
    boxes = [[(1, f.instances[0].box)] for f in frames[2:8]]
    boxes[1] = boxes[1] + [(1, [b + 3.0 for b in boxes[1][0][1]])]
    boxes[3] = []
    monkeypatch.setattr(inference, "MAX_BATCH_CROPS", 3)
    together = est.predict_frames([(f.rgb, f.depth_m, f.K, b, None) for f, b in zip(frames[2:8], boxes, strict=True)])
    assert [len(p) for p in together] == [1, 2, 1, 0, 1, 1]
    for f, b, got in zip(frames[2:8], boxes, together, strict=True):
        alone = est.predict(f.rgb, f.depth_m, f.K, boxes=b)
        for p, q in zip(got, alone, strict=True):
            assert np.allclose(p.T_cam_obj, q.T_cam_obj, atol=1e-5) and abs(p.confidence - q.confidence) < 1e-5
            assert np.array_equal(p.mask, q.mask) and p.bbox == q.bbox

def test_cli_train_and_evaluate(tmp_path):
    from typer.testing import CliRunner

    from selfpose.cli.app import app

    ds = tmp_path / "ds"
    write_toy_dataset(ds, {"sim_0000": 8, "stage1": 3}, width=96, height=80)
    r = CliRunner().invoke(app, ["train", "--dataset", str(ds), "--out", str(tmp_path / "m"),
                                 "--config", "configs/tiny.yaml"])
    assert r.exit_code == 0, r.output
    assert (tmp_path / "m" / "pose.pt").is_file() and (tmp_path / "m" / "detector.pt").is_file()
    assert (tmp_path / "m" / "loss_curve.png").stat().st_size > 1000
    r = CliRunner().invoke(app, ["evaluate", "--checkpoint", str(tmp_path / "m" / "pose.pt"), "--dataset", str(ds),
                                 "--out", str(tmp_path / "ev"), "--gt-boxes"])
    assert r.exit_code == 0, r.output
    m = json.loads((tmp_path / "ev" / "metrics.json").read_text())
    s = m["summary"]["posecnn"]
    assert s["n"] == 3 and m["boxes"] == "gt"
    # the reported figures are those of the per-instance errors recorded, each the ADD of the
    # trained model's pose against the scene's ground truth, recomputed here from the files
    from selfpose.io import bop
    from selfpose.io.models import load_model
    from selfpose.metrics import accuracy_below, pose_error, vocap_auc
    from selfpose.pose.data import read_bop_frames

    est = PoseEstimator.load(tmp_path / "m" / "pose.pt")
    pts = load_model(ds / "models", 1).sample_points(1000, seed=123)
    gt = bop.read_scene_gt(ds / "scenes" / "stage1" / "scene_gt.json")
    recs = sorted(m["records"]["posecnn"], key=lambda r: r["frame_id"])
    frames = {f.frame_id: f for f in read_bop_frames(ds, ["stage1"])}
    for r in recs:
        f = frames[r["frame_id"]]
        p = est.predict(f.rgb, f.depth_m, f.K, boxes=[(1, f.instances[0].box)])[0]
        assert r["error_m"] == pytest.approx(pose_error(p.T_cam_obj, gt[r["frame_id"]][0].T_cam_obj, pts, False),
                                             rel=1e-6)
    errors = [r["error_m"] for r in recs]
    assert np.isfinite(errors).all()  # ground-truth boxes: nothing missed
    assert s["auc"] == pytest.approx(vocap_auc(errors)) and s["acc_2cm"] == pytest.approx(accuracy_below(errors))
    assert (tmp_path / "ev" / "accuracy_curve.png").stat().st_size > 1000
    r = CliRunner().invoke(app, ["evaluate", "--checkpoint", str(tmp_path / "nope.pt"), "--dataset", str(ds),
                                 "--out", str(tmp_path / "ev2")])
    assert r.exit_code != 0


def test_the_refiner_is_used_only_where_validation_says_it_helps():
    from selfpose.pose.train import refiner_helps

    rec = lambda init, ref: {"metrics": {"add_init": init, "add_refined": ref}}  # noqa: E731
    assert refiner_helps([rec(0.05, 0.04)])
    assert not refiner_helps([rec(0.04, 0.05)])
    assert refiner_helps([rec(0.05, 0.06), rec(0.05, 0.045)])  # the last validation decides
    assert refiner_helps([]) and refiner_helps([{"metrics": {}}])  # no validation: keep the refiner


def test_weight_average_follows_the_ramped_recurrence():
    from selfpose.pose.train import WeightAverage

    lin = torch.nn.Linear(2, 1)
    with torch.no_grad():
        lin.weight.zero_()
    avg = WeightAverage(lin, decay=0.9)
    with torch.no_grad():
        lin.weight.fill_(1.0)
    avg.update(lin)  # decay min(0.9, 1/10) = 0.1: 0.1 * 0 + 0.9 * 1
    assert torch.allclose(avg.shadow["weight"], torch.full((1, 2), 0.9))
    avg.update(lin)  # decay 2/11
    assert torch.allclose(avg.shadow["weight"], torch.full((1, 2), 0.9 * 2 / 11 + 9 / 11))
    for _ in range(200):
        avg.update(lin)
    assert avg.steps == 202
    assert torch.allclose(avg.shadow["weight"], torch.ones(1, 2), atol=1e-6)
    with torch.no_grad():
        lin.weight.fill_(5.0)
    avg.copy_to(lin)
    assert torch.allclose(lin.weight, avg.shadow["weight"])
    other = WeightAverage(lin, decay=0.5)
    other.load_state_dict(avg.state_dict())
    assert other.decay == 0.9 and other.steps == 202


class _Stop(Exception):
    pass


def test_weight_averaged_training_ends_on_the_average_and_resumes_exactly(toy, tmp_path):
    frames, model = toy
    tc = TINY.train.model_copy(update={"epochs_predict": 3, "epochs_refine": 2, "ema_decay": 0.9})
    items = build_crop_items(frames[:4], TINY.model, tc, seed=0, train=True)
    straight = load_checkpoint(train_pose(items, items[:2], {1: model}, TINY.model, tc, tmp_path / "a" / "p.pt"),
                               "selfpose-pose-v1")
    plain = load_checkpoint(train_pose(items, items[:2], {1: model}, TINY.model,
                                       tc.model_copy(update={"ema_decay": None}), tmp_path / "c" / "p.pt"),
                            "selfpose-pose-v1")
    assert any(not torch.allclose(straight["net"][k], plain["net"][k]) for k in straight["net"])
    # killed after predict epoch 0 (mid-stage, average in flight), then after refine epoch 0; resumed
    for stop in [("predict", 0), ("refine", 0)]:
        b = tmp_path / f"b_{stop[0]}" / "p.pt"

        def kill(rep, stop=stop):
            if (rep.stage, rep.epoch) == stop:
                raise _Stop

        with pytest.raises(_Stop):
            train_pose(items, items[:2], {1: model}, TINY.model, tc, b, callback=kill)
        assert load_checkpoint(b.with_suffix(".last.pt"), "selfpose-pose-v1")["weight_average"]["steps"] > 0
        resumed = load_checkpoint(train_pose(items, items[:2], {1: model}, TINY.model, tc, b), "selfpose-pose-v1")
        for part in ("net", "refiner"):
            for k in straight[part]:
                assert torch.allclose(straight[part][k], resumed[part][k], atol=1e-6), (stop, part, k)
