"""End to end: bootstrap and one self-learning round on the tiny config, through the real
Prefect engine (session test server) and a real MLflow SQLite store."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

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
    from selfpose.io import bop

    rng = np.random.default_rng(0)
    gt = bop.read_scene_gt(scene / "scene_gt.json")
    moved = {f: [bop.GtInstance(i.obj_id, perturb_pose(i.T_cam_obj, rng, 15.0, 0.02)) for i in insts]
             for f, insts in gt.items()}
    return bop.write_scene_gt(out, moved)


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
    s = self_learning_round([str(scene)], models, "champion", cfg_path, str(out), init_poses=[init])
    assert s["n_labelled"] >= 3
    assert s["split"]["n_train"] >= 2 and s["split"]["n_test"] >= 1
    assert s["split"]["test_labels"] == "ground_truth"
    assert 0.0 <= s["auc_before"] <= 100.0 and 0.0 <= s["auc_after"] <= 100.0
    assert 0.0 <= s["icp_auc_before"] <= 100.0 and 0.0 <= s["icp_auc_after"] <= 100.0  # depth-ICP scores beside
    saved = json.loads((out / "summary.json").read_text())
    assert saved["decision"] == s["decision"]
    champ = registry.get_alias(pose_name)
    new_version = s["registered"][0]["version"]
    if s["auc_after"] > s["auc_before"]:
        assert s["decision"]["promote"] and champ.version == new_version
    else:
        assert not s["decision"]["promote"] and champ.version == start[pose_name] != new_version
    c = registry.client()
    tags = c.get_model_version(pose_name, str(new_version)).tags
    assert tags["promotion"] in ("promoted", "refused") and tags["promotion_reason"] == s["decision"]["reason"]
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

    # A finished round re-run with nothing changed (the same starting champions): every heavy
    # step comes from the cache, the same label table is written, nothing new is registered.
    for n, v in start.items():
        registry.set_alias(n, v)
    again = self_learning_round([str(scene)], models, "champion", cfg_path, str(out), init_poses=[init])
    assert again["label_versions"] == s["label_versions"]
    assert again["auc_after"] == s["auc_after"]
    assert again["registered"][0]["version"] == new_version and again["registered"][0]["reused"]
    ann = json.loads((out / "annotations" / "stage1" / "summary.json").read_text())
    assert len(ann["cached_stages"]) == 8


def test_round_with_too_few_labels_keeps_the_champion(bootstrapped: dict, tiny_yaml: Path, tmp_path: Path) -> None:
    """The tiny champion cannot label the scene: the round ends with a refusal and its reasons."""
    from selfpose.flows.self_learning_round import self_learning_round

    scene = _stage(bootstrapped, tiny_yaml, "stage2")
    pose_name = registry.model_name("pose", [1])
    before = registry.get_alias(pose_name).version
    s = self_learning_round([str(scene)], str(Path(bootstrapped["dataset"]) / "models"), "champion",
                            str(tiny_yaml), str(tmp_path / "r2"))
    if s["n_labelled"] >= 3:
        pytest.skip("the tiny champion labelled this scene; the refusal path is not reached")
    assert s["auc_after"] is None and not s["decision"]["promote"]
    assert "too few to fine-tune" in s["decision"]["reason"]
    assert registry.get_alias(pose_name).version == before
    run = registry.client().get_run(s["mlflow_parent_run_id"])
    assert run.data.tags["promotion"] == "refused"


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
    from selfpose.flows.self_learning_round import finetune_config
    from selfpose.config import named_config

    cfg = named_config("default")
    ft = finetune_config(cfg).pose.train
    rc = cfg.round
    assert (ft.epochs_predict, ft.epochs_refine, ft.lr) == (rc.finetune_epochs_predict, rc.finetune_epochs_refine,
                                                            rc.finetune_lr)
    assert ft.ema_decay == rc.finetune_ema_decay == 0.98 and cfg.pose.train.ema_decay is None
    assert ft.confidence_warmup_epochs == rc.finetune_confidence_warmup_epochs
