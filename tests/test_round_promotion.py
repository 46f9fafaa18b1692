"""A round that can go either way: promoted on correct labels, refused on wrong ones.

The tiny bootstrap champion of tests/test_selflearn_flows.py scores AUC 0 on its stages, so
its rounds end 0.00 -> 0.00 and are refused whatever the labels. Here the champion is good
but not good enough: a 6DPoseCNN trained on random views of a toy object (tests/toy_stage.py,
symmetric in shape but not in colour under a half turn) and then on an earlier capture of it
in its own colours under full light, registered with the project's registry functions as
``champion`` of its own model name. The new capture is the same back-and-forth camera walk
(six times over a 60 deg arc in 36 frames, so each contiguous 6-frame block of the round's
split sees the whole arc) with the object recoloured under dim light.

The same round (real Prefect engine, real MLflow store, real annotation and training) runs
twice from that champion:

- initial poses = the ground truth: correct labels; the fine-tuned model beats the champion
  on the block the promotion decides on by more than ``round.min_gain``: promoted, the alias
  moves to the new version;
- initial poses turned 180 deg about the object's vertical axis: they fit the depth exactly,
  so ICP and the gates accept them, and the round fine-tunes on labels about 0.4 m (ADD)
  wrong: the new version is registered, tagged refused, and the alias stays.

Numbers (2-core CPU, one torch thread, round split 24 train / 6 validation / 6 test frames,
promotion decided on validation AUC; val = validation block, test = test block, champion ->
fine-tuned), measured inside the real round (this file's path) with SEED set to each seed
(it offsets the training seeds and the split's block order):
- seed 0 (the test): correct labels val 82.09 -> 91.47 (+9.39, promoted; test 85.89 -> 94.13);
  wrong labels val 82.09 -> 0.00 (refused; test 85.89 -> 0.00).
- seed 1: correct val 83.18 -> 94.45 (+11.27; test 77.23 -> 95.75); wrong 83.18 -> 0.00.
- seed 2: correct val 69.52 -> 85.08 (+15.56; test 62.81 -> 82.11); wrong 69.52 -> 0.00.
- seed 3: correct val 37.61 -> 73.05 (+35.43; test 33.00 -> 69.46); wrong 37.61 -> 0.00.
So every seed run (0-3) promotes on correct labels (smallest gain +9.39 against MIN_GAIN 5)
and refuses on wrong ones. With the earlier 18-frame capture (3 passes, 12 / 3 / 3 split, a
3-frame validation block) seeds 1 and 2 gained only +1.04 and +3.67 on validation in the
round and were refused on correct labels.
The test is deterministic at its fixed seed; a change to training numerics can move it.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from gt_poses import init_poses
from toy_stage import auc, finetune, recoloured, stage_walk, train_champion, turnable_toy_model

from selfpose import registry

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parent.parent
SEED = 0
OBJ = 7  # its own registered model names (selfpose-pose-obj000007): no other test's champion moves
MIN_GAIN = 5.0
EXPERIMENT = "test-round-promotion"
N_FRAMES = 36
LAPS = 6  # the walk goes over the arc six times, 6 frames a pass: each 6-frame block sees the whole arc


def make_champion(out: Path, seed: int) -> tuple[Path, object]:
    """The champion: 20 epochs on random toy views, then 15 on an earlier capture of the walk
    in the object's own colours under full light."""
    base, model = train_champion(out / "base", seed, turnable_toy_model(OBJ))
    earlier = stage_walk(model, N_FRAMES, light=1.0, seed=9, laps=LAPS)
    return finetune(base, earlier, model, out, seed, epochs=15), model


def new_capture(model) -> list:
    """The round's new capture: the same walk, the object recoloured, dim light."""
    return stage_walk(recoloured(model), N_FRAMES, light=0.45, seed=5, laps=LAPS)


@pytest.fixture(scope="module")
def toy_round(prefect_server, mlflow_uri, tmp_path_factory: pytest.TempPathFactory) -> dict:
    """The captured stage as a BOP scene, the models folder, the round's config and the
    champion registered as ``champion`` of ``selfpose-pose-obj000007``."""
    from selfpose.io.files import file_digest
    from selfpose.io.models import save_model
    from selfpose.pose.toydata import write_frames_as_bop
    from selfpose.selflearn import mlflow_log

    torch.set_num_threads(1)
    work = tmp_path_factory.mktemp("round-promotion")
    champ, model = make_champion(work / "champion", SEED)
    save_model(work / "models", model)
    write_frames_as_bop(work / "stage", new_capture(model), depth_scale_m=0.0001)

    cfg = yaml.safe_load((REPO / "configs" / "tiny.yaml").read_text())
    cfg["workdir"] = str(work / "work")
    cfg["seed"] = SEED
    cfg["pose"]["train"].update(val_fraction=0.0)
    # no replay: this champion was trained on toy views, not on a simulated set in the workdir
    cfg["round"] = {"experiment": EXPERIMENT, "finetune_epochs_predict": 30, "finetune_epochs_refine": 0,
                    "finetune_lr": 3e-3, "finetune_ema_decay": 0.98, "min_gain": MIN_GAIN, "eval_depth_icp": False,
                    "finetune_replay_share": 0.0}
    cfg["annotate"]["camera_poses"] = "device"
    cfg_path = work / "round.yaml"
    cfg_path.write_text(yaml.safe_dump(cfg))

    name = registry.model_name("pose", [OBJ])
    run = mlflow_log.start_run(EXPERIMENT, "toy champion")
    uri = registry.log_checkpoint(run, torch.load(champ, map_location="cpu", weights_only=False), "pose_checkpoint")
    ref = registry.register_version(name, uri, run, {"checkpoint_digest": file_digest(champ)})
    mlflow_log.end_run(run)
    return {"work": work, "scene": work / "stage", "models": work / "models", "config": cfg_path,
            "name": name, "champion_version": ref.version}


def _round(toy: dict, init: Path, out: Path) -> dict:
    """One round over the toy stage with ``init`` as initial poses, from the registered
    champion (its alias set back first, so each test starts from the same champion)."""
    from selfpose.flows.self_learning_round import self_learning_round

    registry.set_alias(toy["name"], toy["champion_version"])
    return self_learning_round([str(toy["scene"])], str(toy["models"]), "champion", str(toy["config"]), str(out),
                               camera_poses="device", init_poses=[str(init)])


def _check_decision(toy: dict, s: dict, promote: bool) -> None:
    """The decision, the new version's tags, the alias and the parent run's tags agree with
    ``promote``; the reason names the validation AUCs it decided on; the champion scored well
    above zero."""
    assert s["split"]["test_labels"] == "ground_truth"
    b, a = s["val_auc_before"], s["val_auc_after"]
    assert b > 15.0, (b, a)  # a champion that already places the object on part of the frames
    assert (a > b + MIN_GAIN) is promote, (b, a)
    assert s["decision"]["promote"] is promote and f"{b:.2f} -> {a:.2f}" in s["decision"]["reason"], s["decision"]
    assert len(s["registered"]) == 1  # the pose model only: no detector is registered for the toy object
    new = s["registered"][0]
    assert new["name"] == toy["name"] and not new["reused"] and int(new["version"]) != toy["champion_version"]
    word = "promoted" if promote else "refused"
    tags = registry.client().get_model_version(toy["name"], str(new["version"])).tags
    assert tags["promotion"] == word and tags["promotion_reason"] == s["decision"]["reason"]
    run = registry.client().get_run(s["mlflow_parent_run_id"])
    assert run.data.tags["promotion"] == word and run.data.tags["promotion_reason"] == s["decision"]["reason"]
    # promoted: the alias moved to the new version; refused: it stayed on the champion
    assert registry.get_alias(toy["name"]).version == (int(new["version"]) if promote else toy["champion_version"])


def test_round_on_correct_labels_promotes(toy_round: dict, tmp_path: Path) -> None:
    toy, out = toy_round, tmp_path / "correct"
    s = _round(toy, toy["scene"] / "scene_gt.json", out)
    ann = json.loads((out / "annotations" / "stage" / "summary.json").read_text())
    assert s["n_labelled"] == ann["frames_labelled"] >= N_FRAMES - 2
    assert ann["accuracy"]["median_add_m"] < 0.01  # the labels are right
    _check_decision(toy, s, promote=True)


def test_round_on_wrong_labels_is_refused(toy_round: dict, tmp_path: Path) -> None:
    from selfpose.geometry import axis_angle_to_matrix, make_transform

    toy, out = toy_round, tmp_path / "wrong"
    flip = make_transform(axis_angle_to_matrix([0.0, 0.0, np.pi]), [0.0, 0.0, 0.0])
    s = _round(toy, init_poses(toy["scene"], tmp_path / "init.json", lambda T: T @ flip), out)
    ann = json.loads((out / "annotations" / "stage" / "summary.json").read_text())
    assert s["n_labelled"] == ann["frames_labelled"] >= N_FRAMES - 2  # the wrong labels passed the gates ...
    assert ann["accuracy"]["median_add_m"] > 0.2 and ann["accuracy"]["share_add_below_2cm"] == 0.0  # ... wrong
    _check_decision(toy, s, promote=False)


def sweep(seed: int, tmp: Path) -> dict[str, tuple[float, float]]:
    """{block: (champion AUC, fine-tuned AUC)} for the validation and test blocks of the new
    capture, split as the round splits it at this seed, fine-tuned on correct labels of the
    train block outside the round: the gap the round tests rely on."""
    from selfpose.split import block_order, split_blocks

    torch.set_num_threads(1)
    champ, model = make_champion(tmp / "champion", seed)
    stage = new_capture(model)
    blocks = split_blocks([f.frame_id for f in stage], order=block_order(seed))
    part = {b: [f for f in stage if f.frame_id in ids] for b, ids in blocks.items()}
    ft = finetune(champ, part["train"], model, tmp / "ft", seed)
    return {b: (auc(champ, part[b], model), auc(ft, part[b], model)) for b in ("val", "test")}


if __name__ == "__main__":  # the gap across seeds: python tests/test_round_promotion.py 0 1 2 3 4
    import sys
    import tempfile

    for sd in map(int, sys.argv[1:] or ["0"]):
        with tempfile.TemporaryDirectory() as d:
            r = sweep(sd, Path(d))
            print(f"seed {sd}: " + ", ".join(f"{b} {c:.1f} -> {f:.1f} ({f - c:+.1f})" for b, (c, f) in r.items()),
                  flush=True)
