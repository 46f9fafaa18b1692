"""The round's split in contiguous blocks (selfpose.split.split_blocks, issue 18) and the
protocol's misses: a validation or test frame the champion did not label is still scored
against ground truth, and a model that finds nothing there counts infinite (AUC)."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from selfpose import metrics
from selfpose.config import RoundConfig
from selfpose.errors import InputError
from selfpose.split import (
    BLOCK_ORDERS,
    BLOCKS,
    block_order,
    block_sizes,
    split_blocks,
    split_blocks_balanced,
)


def _contiguous(block: list[int], ids: list[int]) -> bool:
    i = ids.index(block[0])
    return ids[i : i + len(block)] == block


@pytest.mark.parametrize("n", [3, 4, 5, 7, 12, 100, 389, 415, 429])
@pytest.mark.parametrize("seed", range(6))
def test_blocks_contiguous_exhaustive_and_sized(n: int, seed: int) -> None:
    ids = sorted(np.random.default_rng(n).choice(10 * n, n, replace=False).tolist())  # gaps in the ids
    fr = (2 / 3, 1 / 6, 1 / 6)
    b = split_blocks(list(reversed(ids)), fr, block_order(seed))  # input order does not matter
    assert sorted(b["train"] + b["val"] + b["test"]) == ids  # every frame in exactly one block
    assert all(b[k] and _contiguous(b[k], ids) for k in BLOCKS)
    for k, f in zip(BLOCKS, fr, strict=True):
        assert abs(len(b[k]) - n * f) < 1 + 1e-9  # within one frame of its share
    order = sorted(BLOCKS, key=lambda k: ids.index(b[k][0]))  # the blocks follow the seeded order
    assert tuple(order) == block_order(seed)
    assert split_blocks(ids, fr, block_order(seed)) == b  # deterministic


def test_default_order_and_seeds() -> None:
    assert block_order(0) == ("train", "val", "test") and block_order(6) == block_order(0)
    assert {block_order(s) for s in range(6)} == set(BLOCK_ORDERS) and len(BLOCK_ORDERS) == 6
    b = split_blocks(range(12))
    assert b == {"train": list(range(8)), "val": [8, 9], "test": [10, 11]}


def test_tiny_scenes() -> None:
    assert split_blocks([5, 6, 7]) == {"train": [5], "val": [6], "test": [7]}  # 3 frames: one each
    for ids in ([], [1], [1, 2]):
        with pytest.raises(ValueError, match="at least 3"):
            split_blocks(ids)
    assert block_sizes(4, (0.1, 0.45, 0.45)) == (1, 1, 2)  # no block left empty


@pytest.mark.parametrize("bad", [(0.5, 0.5, 0.0), (0.5, 0.3, 0.3), (0.7, -0.1, 0.4), (0.5, 0.5)])
def test_fractions_validated(bad) -> None:
    with pytest.raises(ValueError):
        split_blocks(range(10), bad)
    with pytest.raises(ValueError):
        RoundConfig(split_fractions=bad)


def test_config_default_keeps_two_thirds_for_fine_tuning() -> None:
    assert RoundConfig().split_fractions == pytest.approx((2 / 3, 1 / 6, 1 / 6))
    assert RoundConfig(split_fractions=(0.667, 0.167, 0.166)).split_fractions[0] == 0.667


def _scene(tmp_path: Path, n: int):
    """A BOP scene of ``n`` toy frames with ground truth, and its models."""
    from selfpose.io.models import save_model
    from selfpose.pose.toydata import render_toy_frames, write_frames_as_bop

    frames, model = render_toy_frames(n, seed=3, width=64, height=48, distance_m=(0.6, 0.8))
    write_frames_as_bop(tmp_path / "scene", frames, depth_scale_m=0.0001)
    save_model(tmp_path / "models", model)
    return tmp_path / "scene", tmp_path / "models", frames


def _labels(tmp_path: Path, scene: Path, keep: set[int]) -> Path:
    """An annotation output that labelled only the frames ``keep`` (the others: empty)."""
    gt = json.loads((scene / "scene_gt.json").read_text())
    out = tmp_path / "labels"
    out.mkdir()
    (out / "scene_gt.json").write_text(json.dumps({k: (v if int(k) in keep else []) for k, v in gt.items()}))
    return out


def test_unlabelled_test_frame_is_scored_and_counts_as_a_miss(tmp_path: Path) -> None:
    from selfpose.io.models import load_models
    from selfpose.io.store import read_table
    from selfpose.pose.data import read_bop_frames
    from selfpose.pose.evaluate import evaluate_pose
    from selfpose.selflearn.pseudo import AnnotatedScene, build_pseudo_dataset

    scene, models_dir, frames = _scene(tmp_path, 12)
    missed = 11  # the champion labelled every frame but the last, which joins the test block
    labels = _labels(tmp_path, scene, set(range(12)) - {missed})
    ds = build_pseudo_dataset([AnnotatedScene("scene", scene, labels)], models_dir, tmp_path / "round", seed=0)
    # the blocks share out the 11 labelled frames (7, 2, 2); frame 11 joins its nearest, in test
    assert (ds.n_train, ds.n_val, ds.n_test, ds.n_frames) == (7, 2, 3, 12)
    assert ds.test_labels == "ground_truth" and ds.n_test_unlabelled == 1 and ds.n_val_unlabelled == 0
    split = read_table(ds.split.path).to_pylist()
    assert [r["split"] for r in split] == ["train"] * 7 + ["val"] * 2 + ["test"] * 3
    assert [r["frame_id"] for r in split if not r["labelled"]] == [missed]
    test = list(read_bop_frames(ds.dataset_dir, ds.test_scenes))
    assert [f.frame_id for f in test] == [9, 10, 11]  # the unlabelled frame is a test frame, with its ground truth

    # a model exact where it finds the object and finding nothing on the unlabelled frame
    def predict(rgb, depth, K, boxes=None, refine=True, masks=None):
        f = next(f for f in test if f.rgb is rgb)
        if f.frame_id == missed:
            return []
        i = f.instances[0]
        return [SimpleNamespace(obj_id=i.obj_id, T_cam_obj=i.T_cam_obj, bbox=i.box, score=1.0, confidence=1.0)]

    est = SimpleNamespace(obj_ids=[frames[0].instances[0].obj_id], predict=predict)
    res = evaluate_pose(est, test, load_models(models_dir), use_gt_boxes=True)
    assert [r["frame_id"] for r in res.records] == [9, 10, 11]
    assert res.records[2]["error_m"] == float("inf")
    s = res.summary()
    assert s["missed"] == 1 and s["n"] == 3
    assert s["auc"] == pytest.approx(metrics.vocap_auc([0.0, 0.0, np.inf])) and s["auc"] < 67  # the miss counts


def test_without_ground_truth_only_labelled_frames_are_scored(tmp_path: Path) -> None:
    from selfpose.selflearn.pseudo import AnnotatedScene, build_pseudo_dataset

    scene, models_dir, _ = _scene(tmp_path, 12)
    labels = _labels(tmp_path, scene, set(range(12)) - {11})
    (scene / "scene_gt.json").rename(scene / "gt_hidden.json")  # a user's scene: no ground truth
    ds = build_pseudo_dataset([AnnotatedScene("scene", scene, labels)], models_dir, tmp_path / "round", seed=0)
    assert ds.test_labels == "pseudo" and (ds.n_train, ds.n_val, ds.n_test) == (7, 2, 2)
    assert ds.n_test_unlabelled == 0

    labels2 = tmp_path / "l2"
    labels2.mkdir()
    (labels2 / "scene_gt.json").write_text(json.dumps({str(k): [] for k in range(12)} | {"0": [{"obj_id": 1}]}))
    with pytest.raises(InputError, match="validation"):  # no labelled validation frame: nothing to decide on
        build_pseudo_dataset([AnnotatedScene("scene", scene, labels2)], models_dir, tmp_path / "round2", seed=0)


def test_scene_too_short_for_three_blocks(tmp_path: Path) -> None:
    from selfpose.selflearn.pseudo import AnnotatedScene, build_pseudo_dataset

    scene, models_dir, _ = _scene(tmp_path, 2)
    labels = _labels(tmp_path, scene, {0, 1})
    with pytest.raises(InputError, match="at least 3"):
        build_pseudo_dataset([AnnotatedScene("scene", scene, labels)], models_dir, tmp_path / "round", seed=0)


def test_balanced_blocks_share_out_the_counted_frames():

    frames = list(range(100))
    counted = set(range(70, 100))  # the object is seen only at the end
    b = split_blocks_balanced(frames, counted)
    assert [len(set(b[k]) & counted) for k in BLOCKS] == [20, 5, 5]
    assert sorted(b["train"] + b["val"] + b["test"]) == frames
    assert b["train"] == list(range(0, 90))  # the frames before the first counted one join it
    assert b["val"] == list(range(90, 95)) and b["test"] == list(range(95, 100))
    plain = split_blocks(frames)
    assert len(set(plain["train"]) & counted) < 20  # all frames shared out: the train block sees little


@given(st.sets(st.integers(0, 300), min_size=3, max_size=120), st.sets(st.integers(0, 300)),
       st.sampled_from(BLOCK_ORDERS))
def test_balanced_blocks_are_contiguous_and_cover_every_frame(frames, counted, order):

    b = split_blocks_balanced(frames, counted, order=order)
    ids = sorted(set(frames))
    assert sorted(b["train"] + b["val"] + b["test"]) == ids
    pos = {f: i for i, f in enumerate(ids)}
    starts = []
    for k in BLOCKS:
        idx = [pos[f] for f in b[k]]
        assert idx == list(range(idx[0], idx[0] + len(idx))) if idx else True
        starts.append((idx[0] if idx else -1, k))
    seen = [k for _, k in sorted(s for s in starts if s[0] >= 0)]
    assert seen == [k for k in order if b[k]]
    n = len(set(ids) & counted)
    if n >= 3:
        share = dict(zip(BLOCKS, (2 / 3, 1 / 6, 1 / 6), strict=True))
        assert tuple(len(set(b[k]) & counted) for k in order) == block_sizes(n, [share[k] for k in order])
