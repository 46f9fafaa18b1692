"""Replay in fine-tuning: simulated frames mixed into the training frames (pose.train.replay_frames,
train_from_dataset's replay_scenes / replay_share, the round's replay-scenes task)."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from selfpose.config import named_config
from selfpose.errors import InputError
from selfpose.pose.toydata import write_toy_dataset
from selfpose.pose.train import replay_frames, train_from_dataset

torch.set_num_threads(1)


@given(st.integers(0, 60), st.floats(0.0, 0.9), st.integers(0, 50))
def test_replay_frames_make_the_share_asked(n_train: int, share: float, n_pool: int) -> None:
    pool = list(range(n_pool))
    out = replay_frames(pool, n_train, share, seed=3)
    want = round(n_train * share / (1 - share)) if n_pool else 0
    assert len(out) == want
    if want:
        assert abs(len(out) / (len(out) + n_train) - share) <= 0.5 / (len(out) + n_train) + 1e-9
    # without repeats while the pool lasts, then cycled
    assert len(set(out[:n_pool])) == min(len(out), n_pool)
    assert out == replay_frames(pool, n_train, share, seed=3)


def test_replay_frames_reject_a_bad_share() -> None:
    for bad in (-0.1, 1.0, 1.5):
        with pytest.raises(ValueError, match="share"):
            replay_frames([1, 2], 4, bad, seed=0)


def test_fine_tuning_trains_on_the_replayed_frames_and_validates_without_them(tmp_path) -> None:
    ds = tmp_path / "ds"
    write_toy_dataset(ds, {"sim_0000": 6, "stage1": 6}, width=96, height=80)
    cfg = named_config("tiny")
    tc = cfg.pose.train.model_copy(update={"epochs_predict": 1, "epochs_refine": 0, "val_fraction": 1 / 3})
    cfg = cfg.model_copy(update={"pose": cfg.pose.model_copy(update={"train": tc})})
    plain = train_from_dataset(ds, ["stage1"], tmp_path / "plain", cfg, detector=False)
    mixed = train_from_dataset(ds, ["stage1"], tmp_path / "mixed", cfg, detector=False,
                               replay_scenes=["sim_0000"], replay_share=0.5)
    assert (plain.n_train_frames, plain.n_val_frames) == (4, 2)
    assert (mixed.n_train_frames, mixed.n_val_frames) == (8, 2)  # 4 pseudo-labelled + 4 replayed
    with_det = train_from_dataset(ds, ["stage1"], tmp_path / "det", cfg, detector=True,
                                  replay_scenes=["sim_0000"], replay_share=0.5)
    assert (with_det.n_train_frames, with_det.n_detector_frames) == (8, 4)  # the detector: the scene's own frames
    assert plain.n_detector_frames == 0
    with pytest.raises(ValueError, match="replay_share"):
        train_from_dataset(ds, ["stage1"], tmp_path / "bad", cfg, detector=False, replay_scenes=["sim_0000"],
                           replay_share=1.0)


def test_replay_task_links_the_simulated_scenes(tmp_path) -> None:
    from selfpose.tasks.selflearn import replay_task

    write_toy_dataset(tmp_path / "sim", {"sim_0000": 2, "sim_0001": 2, "stage1": 2}, width=96, height=80)
    write_toy_dataset(tmp_path / "round", {"train_stage1": 2}, width=96, height=80)
    ids = replay_task.fn(str(tmp_path / "sim"), str(tmp_path / "round"))
    assert ids == ["sim_0000", "sim_0001"]
    for sid in ids:
        link = tmp_path / "round" / "scenes" / sid
        assert link.is_symlink() and link.resolve() == (tmp_path / "sim" / "scenes" / sid).resolve()
    assert replay_task.fn(str(tmp_path / "sim"), str(tmp_path / "round")) == ids  # again: links replaced
    with pytest.raises(InputError, match="no simulated training scenes"):
        replay_task.fn(str(tmp_path / "none"), str(tmp_path / "round"))


def test_a_finished_fine_tune_is_not_resumed_for_another_replay_share(tmp_path) -> None:
    """Resuming from ``out_dir`` reuses a finished model only if it trained on the same frames: the
    detector (the scene's own frames) whatever the replay, the pose model only for the same share."""
    import torch

    def weights(path):
        ck = torch.load(path, map_location="cpu", weights_only=False)
        sds = [ck[k] for k in ("state_dict", "net", "refiner") if isinstance(ck.get(k), dict)]
        return torch.cat([v.flatten().float() for sd in sds for v in sd.values()])

    ds = tmp_path / "ds"
    write_toy_dataset(ds, {"sim_0000": 6, "stage1": 6}, width=96, height=80)
    cfg = named_config("tiny")
    tc = cfg.pose.train.model_copy(update={"epochs_predict": 1, "epochs_refine": 0, "val_fraction": 1 / 3})
    dc = cfg.pose.detector.model_copy(update={"epochs": 1})
    cfg = cfg.model_copy(update={"pose": cfg.pose.model_copy(update={"train": tc, "detector": dc})})
    out = tmp_path / "ft"
    first = train_from_dataset(ds, ["stage1"], out, cfg, replay_scenes=["sim_0000"], replay_share=0.5)
    det0, pose0 = weights(first.detector_checkpoint), weights(first.pose_checkpoint)
    again = train_from_dataset(ds, ["stage1"], out, cfg, replay_scenes=["sim_0000"], replay_share=0.5)
    assert torch.equal(weights(again.pose_checkpoint), pose0)  # the same frames: resumed as finished
    other = train_from_dataset(ds, ["stage1"], out, cfg, replay_scenes=["sim_0000"], replay_share=0.25)
    assert torch.equal(weights(other.detector_checkpoint), det0)  # its frames did not change
    assert not torch.equal(weights(other.pose_checkpoint), pose0)  # trained again on the other share
    assert other.n_train_frames < first.n_train_frames
