"""Prefect flow: round 0 (``selfpose bootstrap``).

Simulate the initial training set for the objects in a BOP models folder, train the
detector and 6DPoseCNN on it, evaluate on held-out simulated scenes, register both in
the MLflow registry and point the ``champion`` alias at them. One MLflow parent run
with nested runs per step, linked both ways with the Prefect flow run.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from prefect import flow

from selfpose.config import load_config
from selfpose.flows.links import link_runs
from selfpose.io.files import atomic_write_json
from selfpose.io.models import load_models_info
from selfpose.registry import model_name
from selfpose.selflearn.mlflow_log import git_commit, log_run, start_run
from selfpose.tasks.selflearn import (
    call,
    call_cached,
    evaluate_task,
    promote_task,
    register_task,
    synth_task,
    train_task,
)


def sim_scene_ids(dataset_dir: Path) -> list[str]:
    """The simulated training scenes of a dataset (``sim_NNNN``), sorted."""
    return sorted(p.name for p in (dataset_dir / "scenes").glob("sim_*") if (p / "scene_camera.json").is_file())


@flow(name="bootstrap", validate_parameters=False)
def bootstrap_flow(models_dir: str | None = None, config_path: str | None = None,
                   workdir: str | None = None) -> dict[str, Any]:
    """Round 0 for the objects in ``models_dir`` (default: the shipped robot).

    Returns the summary (also ``WORKDIR/bootstrap/summary.json``): registered versions,
    the held-out simulation AUC and the MLflow run ids."""
    cfg = load_config(config_path)
    work = Path(workdir or cfg.workdir).resolve()
    dataset = work / "dataset"
    out = work / "bootstrap"
    call(synth_task, cfg=cfg, dataset_dir=str(dataset), models_dir=models_dir, train=True, stages=False)
    obj_ids = sorted(load_models_info(dataset / "models"))
    parent = start_run(cfg.round.experiment, "bootstrap", tags={"selfpose.kind": "bootstrap"})
    link_runs(parent, "bootstrap")
    scenes = sim_scene_ids(dataset)
    held_out = scenes[-1:] if len(scenes) > 1 else scenes
    train_scenes = scenes[:-1] if len(scenes) > 1 else scenes
    log_run(parent, params={"config": cfg.model_dump(mode="json"), "seed": cfg.seed, "git_commit": git_commit(),
                            "obj_ids": obj_ids, "train_scenes": train_scenes, "held_out_scenes": held_out},
            end=False)

    run = start_run(cfg.round.experiment, "train", parent)
    tr, cached = call_cached(train_task, cfg=cfg, dataset_dir=str(dataset), scenes=train_scenes,
                             out_dir=str(out / "train"))
    log_run(run, params={"pose": cfg.pose.model_dump(mode="json")},
            metrics={"n_train_frames": tr["n_train_frames"], "n_val_frames": tr["n_val_frames"],
                     "seconds": tr["seconds"]},
            history=tr["history"], step_artifacts=[tr["loss_curve"]], cached=cached)

    run = start_run(cfg.round.experiment, "evaluate-sim", parent)
    ev, cached = call_cached(evaluate_task, pose_checkpoint=tr["pose_checkpoint"],
                             detector_checkpoint=tr["detector_checkpoint"], dataset_dir=str(dataset), scenes=held_out,
                             out_dir=str(out / "eval"))
    log_run(run, metrics=ev, step_artifacts=[ev["metrics_path"], ev["curve_path"]], cached=cached)

    run = start_run(cfg.round.experiment, "register", parent)
    versions = [register_task("pose", obj_ids, run, tr["pose_checkpoint"], tr["pose_digest"],
                              {"sim_auc": f"{ev['auc']:.3f}", "round": "0"})]
    if tr["detector_checkpoint"]:
        versions.append(register_task("detector", obj_ids, run, tr["detector_checkpoint"], tr["detector_digest"],
                                      {"round": "0"}))
    decision = promote_task(versions, None, ev["auc"], 0.0, run)
    log_run(run)
    summary = {"obj_ids": obj_ids, "dataset": str(dataset), "versions": versions, "sim_eval": ev,
               "decision": decision, "mlflow_parent_run_id": parent, "pose_model": model_name("pose", obj_ids)}
    atomic_write_json(out / "summary.json", summary)
    log_run(parent, metrics={"sim_auc": ev["auc"], "sim_acc_2cm": ev["acc_2cm"]},
            artifacts=[str(out / "summary.json")])
    return summary

