"""End to end: bootstrap and one self-learning round on the tiny config, through the real
Prefect engine (session test server) and a real MLflow SQLite store."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml
from gt_poses import init_poses

from selfpose import registry
from selfpose.errors import InputError

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def tiny_yaml(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """configs/tiny.yaml with its workdir in a temp folder and its own MLflow experiment."""
    work = tmp_path_factory.mktemp("selflearn")
    cfg = yaml.safe_load((REPO / "configs" / "tiny.yaml").read_text())
    cfg["workdir"] = str(work / "work")
    cfg.setdefault("round", {})["experiment"] = "test-selflearn"
    p = work / "tiny.yaml"
    p.write_text(yaml.safe_dump(cfg))
    return p


@pytest.fixture(scope="module")
def bootstrapped(prefect_server, mlflow_uri, tiny_yaml: Path) -> dict:
    from selfpose.flows.bootstrap import bootstrap_flow

    return bootstrap_flow(None, str(tiny_yaml))


def test_bootstrap_registers_champions(bootstrapped: dict) -> None:
    names = {v["name"] for v in bootstrapped["versions"]}
    assert names == {"selfpose-pose-obj000001", "selfpose-detector-obj000001"}
    for v in bootstrapped["versions"]:
        champ = registry.get_alias(v["name"])
        assert champ is not None and champ.version == v["version"]
    run = registry.client().get_run(bootstrapped["mlflow_parent_run_id"])
    assert run.data.tags.get("prefect.flow_run_id")
    assert "sim_auc" in run.data.metrics
    children = registry.client().search_runs(
        [run.info.experiment_id], f"tags.`mlflow.parentRunId` = '{run.info.run_id}'")
    assert {c.data.tags["mlflow.runName"] for c in children} >= {"train", "evaluate-sim", "register"}


def test_bootstrap_rerun_reuses_cache_and_versions(bootstrapped: dict, tiny_yaml: Path) -> None:
    from selfpose.flows.bootstrap import bootstrap_flow

    again = bootstrap_flow(None, str(tiny_yaml))
    assert [v["version"] for v in again["versions"]] == [v["version"] for v in bootstrapped["versions"]]
    assert all(v["reused"] for v in again["versions"])


def test_round_rejects_bad_parameters_before_any_work(prefect_server, tmp_path: Path) -> None:
    from selfpose.flows.self_learning_round import self_learning_round

    out = tmp_path / "round"
    with pytest.raises(InputError, match="scenes"):
        self_learning_round([str(tmp_path / "no-such-scene")], str(REPO / "data" / "models"), out_dir=str(out))
    with pytest.raises(InputError, match="scenes"):
        self_learning_round([], str(REPO / "data" / "models"), out_dir=str(out))
    with pytest.raises(InputError, match="camera_poses"):
        self_learning_round([str(REPO / "data")], str(REPO / "data" / "models"), out_dir=str(out),
                            camera_poses="gps")
    assert not out.exists()


def _stage(bootstrapped: dict, tiny_yaml: Path, name: str) -> Path:
    from selfpose.config import load_config
    from selfpose.tasks.selflearn import synth_task

    dataset = Path(bootstrapped["dataset"])
    synth_task(load_config(tiny_yaml), str(dataset), None, train=False, stages=True)
    return dataset / "scenes" / name


def _perturbed_init_poses(scene: Path, out: Path) -> Path:
    """The scene's ground truth moved by 15 deg / 2 cm: initial poses of a labelling round."""
    from selfpose.geometry import perturb_pose

    rng = np.random.default_rng(0)
    return init_poses(scene, out, lambda T: perturb_pose(T, rng, 15.0, 0.02))


def _eval_auc(metrics_path: str) -> tuple[int, float]:
    """(n, AUC) recomputed from the per-instance errors an evaluation recorded."""
    from selfpose.metrics import vocap_auc

    recs = json.loads(Path(metrics_path).read_text())["records"]["posecnn"]
    return len(recs), vocap_auc([r["error_m"] for r in recs])


def test_round_end_to_end(bootstrapped: dict, tiny_yaml: Path, tmp_path: Path) -> None:
    """Annotate (initial poses given), split, evaluate, fine-tune, evaluate, register, decide;
    then the same round again: all from the cache, the same label table."""
    from selfpose.flows.self_learning_round import self_learning_round

    cfg_path = str(tiny_yaml)
    scene = _stage(bootstrapped, tiny_yaml, "stage1")
    models = str(Path(bootstrapped["dataset"]) / "models")
    init = str(_perturbed_init_poses(scene, tmp_path / "init.json"))
    out = tmp_path / "r1"
    pose_name = registry.model_name("pose", [1])
    det_name = registry.model_name("detector", [1])
    start = {n: registry.get_alias(n).version for n in (pose_name, det_name)}
    s = self_learning_round([str(scene)], models, "champion", cfg_path, str(out), camera_poses="device",
                            init_poses=[init])
    ann = json.loads((out / "annotations" / "stage1" / "summary.json").read_text())
    # ICP pulled the 15 deg / 2 cm initial poses onto the object: every frame labelled, within 1 cm
    assert s["n_labelled"] == ann["frames_labelled"] == 12
    assert ann["accuracy"]["median_add_m"] < 0.01
    # 12 frames in contiguous blocks, train / validation / test (seed 0): 8 / 2 / 2
    assert (s["split"]["n_train"], s["split"]["n_val"], s["split"]["n_test"]) == (8, 2, 2)
    assert s["split"]["block_order"] == ["train", "val", "test"] and s["split"]["n_frames"] == 12
    assert s["split"]["test_labels"] == "ground_truth"
    # the AUCs are those of the errors each evaluation recorded on the 2 validation and 2 test frames
    for block in ("val", "test"):
        for when in ("before", "after"):
            ev = out / f"eval_{when}" / block / "metrics.json"
            n, auc = _eval_auc(str(ev))
            assert n == 2 and auc == pytest.approx(s[f"{block}_auc_{when}"], abs=1e-9)
            assert json.loads(ev.read_text())["checkpoint"] == (
                s["champion"]["pose_checkpoint"] if when == "before" else str(out / "finetune" / "pose.pt"))
    assert (s["auc_before"], s["auc_after"]) == (s["test_auc_before"], s["test_auc_after"])  # former names
    # the round's detector is trained from new weights (round.finetune_detector_from: scratch)
    from selfpose.pose.checkpoint import load_checkpoint

    ft_det = load_checkpoint(out / "finetune" / "detector.pt", "selfpose-detector-v1")
    assert ft_det["init_digest"] is None and s["registered"][1]["name"] == det_name
    assert s["icp_auc_before"] is not None and s["icp_auc_after"] is not None  # depth-ICP scores beside
    saved = json.loads((out / "summary.json").read_text())
    assert saved["decision"] == s["decision"]
    # the decision is the promotion rule applied to the validation AUCs, and the alias follows it
    rule = registry.decide_promotion(s["val_auc_before"], s["val_auc_after"], _min_gain(tiny_yaml))
    assert s["decision"]["promote"] == rule.promote and s["decided_on"] == "validation"
    assert s["decision"]["reason"].startswith("validation AUC")
    champ = registry.get_alias(pose_name)
    new_version = s["registered"][0]["version"]
    assert new_version != start[pose_name]
    assert champ.version == (new_version if rule.promote else start[pose_name])
    c = registry.client()
    tags = c.get_model_version(pose_name, str(new_version)).tags
    assert tags["promotion"] == ("promoted" if rule.promote else "refused")
    assert tags["promotion_reason"] == s["decision"]["reason"]
    parent = c.get_run(s["mlflow_parent_run_id"])
    assert parent.data.tags["prefect.flow_run_id"] == s["prefect_flow_run_id"]
    assert parent.data.tags["prefect.flow_run_url"].startswith("http")  # the UI link, not "None/..."
    assert parent.data.tags["prefect.flow_run_url"].endswith(s["prefect_flow_run_id"])
    children = c.search_runs([parent.info.experiment_id], f"tags.`mlflow.parentRunId` = '{parent.info.run_id}'")
    assert {ch.data.tags["mlflow.runName"] for ch in children} >= {
        "annotate stage1", "split", "evaluate-before", "fine-tune", "evaluate-after", "register"}
    annotate_run = next(ch for ch in children if ch.data.tags["mlflow.runName"] == "annotate stage1")
    inputs = c.get_run(annotate_run.info.run_id).inputs.dataset_inputs
    assert inputs and inputs[0].dataset.digest == s["label_versions"][0][:36]
    finetune = next(ch for ch in children if ch.data.tags["mlflow.runName"] == "fine-tune")
    assert len(c.get_metric_history(finetune.info.run_id, "posecnn.train_loss")) >= 2
    # the fine-tune replays the champion's simulated scenes beside the pseudo-labels (round.finetune_replay_share)
    ft_run = c.get_run(finetune.info.run_id).data
    replayed = [sid for sid in yaml.safe_load(ft_run.params["replay_scenes"]) if sid.startswith("sim_")]
    assert float(ft_run.params["replay_share"]) == 0.5 and replayed
    assert ft_run.metrics["n_train_frames"] > s["split"]["n_train"] >= ft_run.metrics["n_detector_frames"] > 0

    # A finished round re-run with nothing changed (the same starting champions): every heavy
    # step comes from the cache, the same label table is written, nothing new is registered.
    for n, v in start.items():
        registry.set_alias(n, v)
    again = self_learning_round([str(scene)], models, "champion", cfg_path, str(out), camera_poses="device",
                                init_poses=[init])
    assert again["label_versions"] == s["label_versions"]
    assert again["auc_after"] == s["auc_after"]
    assert again["registered"][0]["version"] == new_version and again["registered"][0]["reused"]
    ann = json.loads((out / "annotations" / "stage1" / "summary.json").read_text())
    assert len(ann["cached_stages"]) == 8


def _min_gain(tiny_yaml: Path) -> float:
    from selfpose.config import load_config

    return load_config(tiny_yaml).round.min_gain


def _registered_versions(name: str) -> set[int]:
    return {int(v.version) for v in registry.client().search_model_versions(f"name = '{name}'")}


def test_round_with_too_few_labels_keeps_the_champion(bootstrapped: dict, tiny_yaml: Path, tmp_path: Path) -> None:
    """Initial poses 0.5 m beside the object: every label disagrees with the observed depth,
    so the annotation labels nothing and the round ends on the no-labels path: refused, its
    reasons recorded, nothing fine-tuned or registered, the champion alias where it was."""
    from selfpose.flows.self_learning_round import self_learning_round
    from selfpose.geometry import make_transform

    scene = _stage(bootstrapped, tiny_yaml, "stage2")
    init = init_poses(scene, tmp_path / "init.json", lambda T: make_transform(T[:3, :3], T[:3, 3] + [0.5, 0, 0]))
    pose_name, det_name = registry.model_name("pose", [1]), registry.model_name("detector", [1])
    before = {n: registry.get_alias(n).version for n in (pose_name, det_name)}
    versions = {n: _registered_versions(n) for n in before}
    out = tmp_path / "r2"
    s = self_learning_round([str(scene)], str(Path(bootstrapped["dataset"]) / "models"), "champion",
                            str(tiny_yaml), str(out), camera_poses="device", init_poses=[str(init)])
    ann = json.loads((out / "annotations" / "stage2" / "summary.json").read_text())
    rejects = ann["label_quality"]["reject_reasons"]
    # every label row of the 12 frames rejected, none accepted (the wrong poses may fuse into one
    # instance or split into several: a row per instance and frame)
    q = ann["label_quality"]
    assert ann["frames_labelled"] == 0 and q["n_labels"] == 0
    assert sum(rejects.values()) == q["n_rejected"] >= 12
    assert s["n_labelled"] == 0 and s["split"] is None and s["registered"] == []
    assert s["auc_before"] is None and s["auc_after"] is None
    top = ", ".join(f"{r} ({n})" for r, n in sorted(rejects.items(), key=lambda kv: -kv[1])[:3])
    reason = (f"the annotation labelled only 0 frame(s) with the 'champion' models, too few to fine-tune; "
              f"rejections: {top}")
    assert s["decision"] == {"promote": False, "reason": reason}
    assert json.loads((out / "summary.json").read_text())["decision"] == s["decision"]
    assert not (out / "finetune").exists() and not (out / "eval_before").exists()
    assert {n: registry.get_alias(n).version for n in before} == before
    assert {n: _registered_versions(n) for n in before} == versions
    run = registry.client().get_run(s["mlflow_parent_run_id"])
    assert run.data.tags["promotion"] == "refused" and run.data.tags["promotion_reason"] == reason
    assert run.data.metrics["n_labelled"] == 0


def test_round_on_wrong_labels_is_refused(bootstrapped: dict, tiny_yaml: Path, tmp_path: Path) -> None:
    """Initial poses turned 180 deg about the object's vertical axis: the robot is nearly
    symmetric under that turn, so ICP and the gates accept them, and the round fine-tunes on
    labels about 0.45 m (ADD) wrong. Tested against ground truth the new version is no
    better than the champion: it is registered, tagged refused, and the alias stays."""
    from selfpose.flows.self_learning_round import self_learning_round
    from selfpose.geometry import axis_angle_to_matrix, make_transform

    scene = _stage(bootstrapped, tiny_yaml, "stage2")
    flip = make_transform(axis_angle_to_matrix([0.0, 0.0, np.pi]), [0.0, 0.0, 0.0])
    init = init_poses(scene, tmp_path / "init.json", lambda T: T @ flip)
    pose_name, det_name = registry.model_name("pose", [1]), registry.model_name("detector", [1])
    before = {n: registry.get_alias(n).version for n in (pose_name, det_name)}
    out = tmp_path / "r3"
    s = self_learning_round([str(scene)], str(Path(bootstrapped["dataset"]) / "models"), "champion",
                            str(tiny_yaml), str(out), camera_poses="device", init_poses=[str(init)])
    ann = json.loads((out / "annotations" / "stage2" / "summary.json").read_text())
    assert s["n_labelled"] == ann["frames_labelled"] >= 9  # the wrong labels passed the gates ...
    assert ann["accuracy"]["median_add_m"] > 0.3 and ann["accuracy"]["share_add_below_2cm"] == 0.0  # ... wrong
    assert s["split"]["test_labels"] == "ground_truth"
    for block in ("val", "test"):
        for when in ("before", "after"):
            n, auc = _eval_auc(str(out / f"eval_{when}" / block / "metrics.json"))
            assert n == s["split"][f"n_{block}"] and auc == pytest.approx(s[f"{block}_auc_{when}"], abs=1e-9)
    assert s["val_auc_after"] <= s["val_auc_before"]
    b, a = s["val_auc_before"], s["val_auc_after"]
    tb, ta = s["test_auc_before"], s["test_auc_after"]
    reason = (f"validation AUC did not improve enough: {b:.2f} -> {a:.2f} ({a - b:+.2f} <= "
              f"{_min_gain(tiny_yaml):.2f}); test AUC (reported, not decided on) {tb:.2f} -> {ta:.2f}")
    assert s["decision"] == {"promote": False, "reason": reason}
    new = s["registered"][0]
    assert new["name"] == pose_name and not new["reused"] and int(new["version"]) != before[pose_name]
    tags = registry.client().get_model_version(pose_name, str(new["version"])).tags
    assert tags["promotion"] == "refused" and tags["promotion_reason"] == reason
    for extra in s["registered"][1:]:  # a fine-tuned detector, if the config fine-tunes it, is refused too
        assert registry.client().get_model_version(extra["name"], str(extra["version"])).tags["promotion"] == "refused"
    assert {n: registry.get_alias(n).version for n in before} == before
    run = registry.client().get_run(s["mlflow_parent_run_id"])
    assert run.data.tags["promotion"] == "refused" and run.data.tags["promotion_reason"] == reason


def test_deleted_outputs_are_recomputed_not_trusted_from_the_cache(bootstrapped: dict, tiny_yaml: Path) -> None:
    """A cached evaluation whose metrics file was deleted runs again instead of pointing at nothing."""
    from selfpose.tasks.selflearn import call, evaluate_task

    ev = bootstrapped["sim_eval"]
    kw = dict(pose_checkpoint=str(Path(ev["metrics_path"]).parent.parent / "train" / "pose.pt"),
              detector_checkpoint=str(Path(ev["metrics_path"]).parent.parent / "train" / "detector.pt"),
              dataset_dir=bootstrapped["dataset"], scenes=["sim_0002"], out_dir=str(Path(ev["metrics_path"]).parent))
    Path(ev["metrics_path"]).unlink()
    again = call(evaluate_task, **kw)
    assert Path(again["metrics_path"]).is_file() and again["auc"] == ev["auc"]


def test_finetune_config_takes_the_rounds_epochs_lr_and_weight_average() -> None:
    from selfpose.config import named_config
    from selfpose.flows.self_learning_round import finetune_config

    cfg = named_config("default")
    ft = finetune_config(cfg).pose.train
    rc = cfg.round
    assert (ft.epochs_predict, ft.epochs_refine, ft.lr) == (rc.finetune_epochs_predict, rc.finetune_epochs_refine,
                                                            rc.finetune_lr)
    assert ft.ema_decay == rc.finetune_ema_decay == 0.98 and cfg.pose.train.ema_decay is None
    assert ft.confidence_warmup_epochs == rc.finetune_confidence_warmup_epochs
    assert ft.crops_per_instance == rc.finetune_crops_per_instance == 4 and cfg.pose.train.crops_per_instance == 1
    det = finetune_config(cfg).pose.detector
    assert rc.finetune_detector_from == "scratch"
    assert (det.epochs, det.lr) == (rc.finetune_detector_epochs, cfg.pose.detector.lr)
    champ = finetune_config(cfg.model_copy(update={"round": rc.model_copy(update={"finetune_detector_from": "champion"})}))
    assert champ.pose.detector.lr == rc.finetune_detector_lr != cfg.pose.detector.lr
    assert det.widths == cfg.pose.detector.widths
