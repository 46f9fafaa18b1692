"""The DenseFusion-style baseline at parity (issue 18): its own learned segmentation used in
training and at test alike, DenseFusion's iterative refiner, the re-crop, depth ICP on its
own mask, and older checkpoints still loading."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from selfpose.config import named_config
from selfpose.io.models import load_models
from selfpose.metrics import add
from selfpose.pose.checkpoint import POSE_FORMAT, PoseSystem, load_checkpoint, save_checkpoint
from selfpose.pose.data import PoseCropDataset, build_crop_items, collate_pose, read_bop_frames
from selfpose.pose.densefusion import (
    PointSegmentationNet,
    gather_crop_points,
    sample_segmented,
    segmented_target,
)
from selfpose.pose.depth_refine import DepthRefiner
from selfpose.pose.inference import PoseEstimate, PoseEstimator
from selfpose.pose.toydata import write_toy_dataset
from selfpose.pose.train import _predict_step, _refine_step, train_pose

torch.set_num_threads(1)
TINY = named_config("tiny")
MC = TINY.pose.model


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    root = tmp_path_factory.mktemp("baseline") / "ds"
    write_toy_dataset(root, {"stage1": 14}, seed=3)
    return root, list(read_bop_frames(root, ["stage1"])), load_models(root / "models")


@pytest.fixture(scope="module")
def trained(toy, tmp_path_factory):
    """A baseline trained on 10 toy frames: segmentation 6, prediction 10, refinement 3 epochs."""
    root, frames, models = toy
    tc = TINY.pose.train.model_copy(update={"epochs_segment": 6, "epochs_predict": 10, "epochs_refine": 3,
                                            "lr": 3e-3})
    items = build_crop_items(frames[:10], MC, tc, seed=0, train=True)
    path = train_pose(items, items[:3], models, MC, tc, tmp_path_factory.mktemp("ck") / "pose.pt", baseline=True)
    return path, tc, items


def _batch(items, models, tc, n=4):
    ds = PoseCropDataset(items[:n], models, [1], MC, tc, train=False)
    return collate_pose([ds[i] for i in range(n)])


def test_segmentation_net_shapes_gradients_and_padding():
    net = PointSegmentationNet(MC, 2)
    B, N, S = 2, 50, MC.crop_size
    rgb, pts = torch.rand(B, 3, S, S), torch.randn(B, N, 3) * 0.1 + torch.tensor([0, 0, 1.0])
    pix = torch.randint(0, S, (B, N, 2))
    mask = torch.ones(B, N, dtype=torch.bool)
    mask[1, 30:] = False
    logits = net(rgb, pts, pix, mask, torch.tensor([0, 1]))
    assert logits.shape == (B, N) and torch.isfinite(logits).all()
    logits[mask].sum().backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in net.parameters() if p.requires_grad)
    # padding never changes a valid point's logit
    with torch.no_grad():
        short = net(rgb[1:], pts[1:, :30], pix[1:, :30], mask[1:, :30], torch.tensor([1]))
        assert torch.allclose(short[0], logits[1, :30].detach(), atol=1e-5)
    with pytest.raises(ValueError, match="points"):
        net(rgb, pts[..., :2], pix, mask, torch.tensor([0, 1]))


def test_segmented_sampling_draws_only_target_points():
    mask = torch.ones(3, 10, dtype=torch.bool)
    mask[2, 6:] = False
    logits = torch.full((3, 10), -5.0)
    logits[0, :7] = 5.0  # 7 target points
    logits[1, 2:4] = 5.0  # 2 target points
    target = segmented_target(logits, mask, 0.5)
    assert target[0].sum() == 7 and target[1].sum() == 2
    assert torch.equal(target[2], mask[2])  # none segmented: all valid points
    g = torch.Generator().manual_seed(0)
    idx = sample_segmented(target, 5, g)
    assert idx.shape == (3, 5)
    for b in range(3):
        assert bool(target[b, idx[b]].all())
    assert len(set(idx[0].tolist())) == 5  # enough: no replacement
    assert set(idx[1].tolist()) == {2, 3}  # too few: each once, the rest drawn again
    batch = {"points": torch.randn(3, 10, 3), "pix": torch.zeros(3, 10, 2, dtype=torch.long), "mask": mask,
             "labels": torch.ones(3, 10), "rgb": torch.zeros(3, 3, 8, 8)}
    nb = gather_crop_points(batch, idx)
    assert nb["points"].shape == (3, 5, 3) and bool(nb["mask"].all()) and nb["rgb"] is batch["rgb"]
    assert torch.equal(nb["points"][1, 0], batch["points"][1, idx[1, 0]])
    with pytest.raises(ValueError):
        sample_segmented(target[0], 5)
    with pytest.raises(ValueError):
        segmented_target(logits[:, :3], mask, 0.5)


def test_training_writes_a_segmenter_that_learns(trained):
    path, _, _ = trained
    ck = load_checkpoint(path, POSE_FORMAT)
    assert "segmenter" in ck and ck["model_config"]["baseline_segmentation"] == "learned"
    seg = [r for r in ck["history"] if r["stage"] == "segment"]
    assert len(seg) == 6 and seg[-1]["train_loss"] < seg[0]["train_loss"]
    assert seg[-1]["metrics"]["seg_acc"] > 0.7
    assert [r["stage"] for r in ck["history"]].count("refine") == 3


def test_the_same_segmentation_feeds_the_net_in_training_and_at_test(toy, trained, monkeypatch):
    """The pose net sees only points its segmenter picks: in the prediction and refinement
    steps and in predict / re-crop alike. The segmenter is replaced by a rule that disagrees
    with the ground truth (target: points left of the crop's median x), so a step that drew
    its points from the GT mask, a depth gate or all crop points would give the net others."""
    root, frames, models = toy
    path, tc, items = trained
    est = PoseEstimator.load(path)
    system = est.system

    def rule(rgb, points, pix, mask, obj_index):
        x = points[..., 0].masked_fill(~mask, float("nan"))
        med = x.nanmedian(dim=1, keepdim=True).values
        return torch.where(points[..., 0] < med, 10.0, -10.0)

    monkeypatch.setattr(system.segmenter, "forward", rule)
    seen: list[tuple[torch.Tensor, torch.Tensor]] = []
    real = system.net.forward

    def spy(rgb, points, pix, mask, obj_index):
        seen.append((points.detach().clone(), mask.clone()))
        return real(rgb, points, pix, mask, obj_index)

    monkeypatch.setattr(system.net, "forward", spy)
    batch = _batch(items, models, tc)
    allowed = {tuple(p) for p, m, t in zip(batch["points"].reshape(-1, 3).tolist(), batch["mask"].reshape(-1).tolist(),
                                            (rule(None, batch["points"], None, batch["mask"], None) > 0).reshape(-1).tolist(),
                                            strict=True) if m and t}
    assert any(not bool(lab) for lab, m, t in zip(batch["labels"].reshape(-1), batch["mask"].reshape(-1),
                                                  (rule(None, batch["points"], None, batch["mask"], None) > 0)
                                                  .reshape(-1), strict=True) if m and t)  # the rule keeps background
    system.train()
    _predict_step(system, batch, MC)
    _refine_step(system, batch)
    system.eval()
    assert len(seen) == 2
    for pts, m in seen:
        assert pts.shape[1] == MC.baseline_points and bool(m.all())
        assert {tuple(p) for p in pts.reshape(-1, 3).tolist()} <= allowed
    # at test: the first pass and the re-crop, each on its own crop
    seen.clear()
    f = frames[11]
    est.use_refiner = True
    p = est.predict(f.rgb, f.depth_m, f.K, boxes=[(1, f.instances[0].box)])
    assert len(p) == 1 and len(seen) == 1 + est.mcfg.recrop_iterations
    first = est._crop(f.rgb, f.depth_m, f.K, 1, f.instances[0].box)
    b1 = est._batch([first], [1])
    ok1 = {tuple(q) for q in b1["points"][0][rule(None, b1["points"], None, b1["mask"], None)[0] > 0].tolist()}
    assert {tuple(q) for q in seen[0][0][0].tolist()} <= ok1
    # the mask handed on (to depth ICP) is the segmenter's: the rule's half of the crop points
    est.mcfg = est.mcfg.model_copy(update={"recrop_iterations": 0})
    p = est.predict(f.rgb, f.depth_m, f.K, boxes=[(1, f.instances[0].box)])
    crop_mask = p[0].mask[first.image_pix[:, 0], first.image_pix[:, 1]]
    assert np.array_equal(crop_mask, (rule(None, b1["points"], None, b1["mask"], None)[0] > 0).numpy())


def test_refiner_iterations_change_the_pose_and_train(trained):
    path, tc, items = trained
    est = PoseEstimator.load(path)
    ck = load_checkpoint(path, POSE_FORMAT)
    system = est.system
    assert type(system.refiner).__name__ == "PoseRefiner"  # DenseFusion's residual-pose regression
    batch = _batch(items, load_models_from(ck), tc)
    g = lambda: torch.Generator().manual_seed(0)  # noqa: E731
    T = [system.run(batch, iterations=n, generator=g())["T"] for n in (0, 1, 2)]
    assert not torch.allclose(T[0], T[1], atol=1e-6) and not torch.allclose(T[1], T[2], atol=1e-6)
    for t in T:
        R = t[:, :3, :3]
        assert torch.allclose(R @ R.transpose(1, 2), torch.eye(3).expand_as(R), atol=1e-4)
    # the refiner's loss reaches its weights only (the net and the segmenter are frozen in that stage)
    for p in system.net.parameters():
        p.requires_grad_(False)
    system.train()
    _refine_step(system, batch, 5.0, 0.01).backward()
    assert all(p.grad is not None for p in system.refiner.parameters())
    assert all(p.grad is None for p in system.segmenter.parameters())
    hist = [r for r in ck["history"] if r["stage"] == "refine"]
    assert hist[-1]["metrics"]["add_refined"] != hist[-1]["metrics"]["add_init"]


def load_models_from(ck):
    """Models are not in a checkpoint; the toy model's points stand in for the batch's loss points."""
    from selfpose.pose.toydata import toy_object_model

    return {1: toy_object_model()}


def test_depth_icp_runs_on_the_baselines_own_mask(toy, trained):
    """The old baseline handed ICP a mask of the whole crop square (all its points were
    'target', and the mask image spreads each point's label to its pixel neighbourhood), so
    ICP's fitness gate failed on the background and every pose stayed the network's. Its mask
    is now its segmentation (or the region its points were drawn from), and ICP moves a pose
    near the truth onto the depth."""
    root, frames, models = toy
    path, _, _ = trained
    est = PoseEstimator.load(path)
    refiner = DepthRefiner.from_models_dir(root / "models", TINY.annotate)
    pts = refiner.models[1].eval_points
    rng = np.random.default_rng(1)
    from selfpose.geometry import perturb_pose

    moved, before, after = 0, [], []
    for f in frames[10:]:
        inst = f.instances[0]
        for masks in (None, [inst.mask_visib]):
            p = est.predict(f.rgb, f.depth_m, f.K, boxes=[(1, inst.box)], masks=masks)[0]
            box_px = int(np.prod(np.ceil(np.asarray(inst.box[2:]) * (1 + 2 * MC.box_margin))))
            assert p.mask.sum() < 0.8 * box_px  # not the crop square
            if masks is not None:
                assert not (p.mask & ~inst.mask_visib).any()  # bounded by the mask its points came from
            T0 = perturb_pose(inst.T_cam_obj, rng, 6.0, 0.015)
            q, why = refiner.refine(PoseEstimate(1, T0, p.confidence, p.mask, p.bbox), f.depth_m, f.K)
            if why == "":
                moved += 1
                assert not np.allclose(q.T_cam_obj, T0)
                before.append(add(T0, inst.T_cam_obj, pts))
                after.append(add(q.T_cam_obj, inst.T_cam_obj, pts))
    print(moved, np.round(before, 4), np.round(after, 4))
    assert moved >= 6  # of 8 (4 frames, the learned and the oracle mask)
    assert np.mean(after) < np.mean(before)


def test_old_baseline_checkpoints_load_with_the_depth_gate(toy, trained, tmp_path):
    """A checkpoint written before the learned segmentation (no such config key, no segmenter
    weights) loads as the old scheme, a depth gate at test; its mask is bounded by the gate."""
    root, frames, models = toy
    path, _, _ = trained
    ck = load_checkpoint(path, POSE_FORMAT)
    sys_old = PoseSystem("densefusion", MC.model_copy(update={"baseline_segmentation": "depth_gate"}), [1])
    old = {k: v for k, v in ck.items() if k != "segmenter"}
    old["model_config"] = {k: v for k, v in ck["model_config"].items()
                           if k not in ("baseline_segmentation", "baseline_seg_dims")}
    old["net"], old["refiner"] = sys_old.net.state_dict(), sys_old.refiner.state_dict()
    save_checkpoint(tmp_path / "old.pt", old)
    est = PoseEstimator.load(tmp_path / "old.pt")
    assert est.system.segmenter is None and est.mcfg.baseline_segmentation == "depth_gate"
    f = frames[12]
    box = f.instances[0].box
    p = est.predict(f.rgb, f.depth_m, f.K, boxes=[(1, box)], refine=False)  # no re-crop: the gate of this box
    assert len(p) == 1 and not (p[0].mask & ~est._depth_gate(f.depth_m, box, 1)).any()
    # a learned-segmentation checkpoint without its segmenter weights is refused
    bad = {k: v for k, v in ck.items() if k != "segmenter"}
    save_checkpoint(tmp_path / "bad.pt", bad)
    from selfpose.errors import InputError

    with pytest.raises(InputError, match="segmenter"):
        PoseEstimator.load(tmp_path / "bad.pt")
