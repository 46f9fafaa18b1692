"""Prefect flow: one self-learning round (``selfpose round``), one flow run.

annotate the new scenes with the champion models (stages 1-7) -> split the
pseudo-labelled frames 2/3 : 1/3 (seeded, saved) -> evaluate the champion on the test
third -> fine-tune on the two thirds -> evaluate again -> register the new versions ->
move ``champion`` only if the test AUC improved, recording the decision and why.

Every heavy step is a task cached on its inputs' content: re-running a finished round
reuses everything, and a round that failed in a step resumes there (run it again with
the same parameters) without redoing the finished stages. MLflow: one parent run,
nested runs per step, run ids passed explicitly, logged from the flow itself (no task per
log call). A step whose result came from the cache logs its params and metrics again and
is tagged ``selfpose.cached``; its artifacts are not uploaded again but linked to the run
that logged them (``selfpose.artifacts_run_id``, selflearn.mlflow_log.log_step_artifacts).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any, Literal

from prefect import flow
from prefect.artifacts import create_markdown_artifact
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from selfpose.config import SelfposeConfig, format_validation_error, load_config
from selfpose.errors import InputError
from selfpose.flows.annotate import annotate_flow
from selfpose.flows.links import link_runs
from selfpose.io.files import atomic_write_json
from selfpose.io.models import load_models_info
from selfpose.selflearn.mlflow_log import git_commit, log_run, start_run
from selfpose.tasks.selflearn import (
    call_cached,
    champion_task,
    evaluate_task,
    promote_task,
    register_task,
    split_task,
    train_task,
)


class RoundParams(BaseModel):
    """Parameters of a round, validated before any work starts."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    scenes: list[Path] = Field(min_length=1, description="BOP scene folders of newly captured data")
    models_dir: Path
    alias: str = Field("champion", min_length=1, description="registry alias of the models to start from")
    config_path: Path | None = None
    out_dir: Path | None = None
    camera_poses: Literal["device", "slam"] | None = None
    init_poses: list[Path | None] | None = Field(
        None, description="per scene, a scene_gt.json-format file of initial poses that replaces the champion in "
                          "stages 2-3 (semi-manual labelling), or null")

    @field_validator("scenes")
    @classmethod
    def _scenes_exist(cls, v: list[Path]) -> list[Path]:
        for s in v:
            if not (s / "scene_camera.json").is_file():
                raise ValueError(f"{s} is not a BOP scene (no scene_camera.json)")
        if len({s.resolve().name for s in v}) != len(v):
            raise ValueError("scene folder names must be distinct (they are the scene ids)")
        return v

    @field_validator("models_dir")
    @classmethod
    def _models_exist(cls, v: Path) -> Path:
        if not (v / "models_info.json").is_file():
            raise ValueError(f"{v} is not a BOP models folder (no models_info.json)")
        return v

    @model_validator(mode="after")
    def _init_poses_per_scene(self) -> RoundParams:
        if self.init_poses is not None:
            if len(self.init_poses) != len(self.scenes):
                raise ValueError(f"init_poses needs one entry per scene ({len(self.scenes)}), got {len(self.init_poses)}")
            for p in self.init_poses:
                if p is not None and not p.is_file():
                    raise ValueError(f"init_poses file {p} not found")
        return self

    def digest(self) -> str:
        """Hash of the parameters (scene paths resolved): names the round's folder."""
        payload = json.dumps(self.model_dump(mode="json"), sort_keys=True)
        return hashlib.sha256(payload.encode()).hexdigest()[:12]


def validate_round(params: dict[str, Any]) -> tuple[RoundParams, SelfposeConfig]:
    """Validate round parameters and the config; InputError with the key path if bad."""
    try:
        p = RoundParams.model_validate(params)
    except ValidationError as err:
        raise InputError("round parameters", format_validation_error(err, "round").removeprefix("round: ")) from None
    return p, load_config(p.config_path)


def finetune_config(cfg: SelfposeConfig) -> SelfposeConfig:
    """The config of the fine-tuning step: the round's epochs, learning rate and weight average."""
    train = cfg.pose.train.model_copy(update={"epochs_predict": cfg.round.finetune_epochs_predict,
                                              "epochs_refine": cfg.round.finetune_epochs_refine,
                                              "lr": cfg.round.finetune_lr,
                                              "ema_decay": cfg.round.finetune_ema_decay,
                                              "confidence_warmup_epochs": cfg.round.finetune_confidence_warmup_epochs})
    return cfg.model_copy(update={"pose": cfg.pose.model_copy(update={"train": train})})


@flow(name="self-learning-round", validate_parameters=False)
def self_learning_round(scenes: list[str], models_dir: str, alias: str = "champion", config_path: str | None = None,
                        out_dir: str | None = None, camera_poses: str | None = None,
                        init_poses: list[str | None] | None = None) -> dict[str, Any]:
    """One round over ``scenes`` starting from the ``alias`` models. Returns the summary
    (also ``ROUND_DIR/summary.json``): AUC before/after, the decision and its reason."""
    p, cfg = validate_round({"scenes": scenes, "models_dir": models_dir, "alias": alias,
                             "config_path": config_path, "out_dir": out_dir, "camera_poses": camera_poses,
                             "init_poses": init_poses})
    rc = cfg.round
    round_dir = (p.out_dir or cfg.workdir / "rounds" / f"round-{p.digest()}").resolve()
    obj_ids = sorted(load_models_info(p.models_dir))
    exp = rc.experiment

    parent = start_run(exp, f"round {round_dir.name}", tags={"selfpose.kind": "round"})
    links = link_runs(parent, "round")
    log_run(parent, params={"config": cfg.model_dump(mode="json"), "seed": cfg.seed, "git_commit": git_commit(),
                            "scenes": [str(s) for s in p.scenes], "alias": p.alias, "obj_ids": obj_ids},
            end=False)
    champ = champion_task(obj_ids, p.alias, str(round_dir / "champion"))
    log_run(parent, tags={"champion.pose_version": champ["pose_version"],
                          "champion.detector_version": champ.get("detector_version")}, end=False)

    annotated, versions, n_labelled, rejects = [], [], 0, {}
    for k, scene in enumerate(p.scenes):
        sid = scene.resolve().name
        run = start_run(exp, f"annotate {sid}", parent)
        out = round_dir / "annotations" / sid
        ip = p.init_poses[k] if p.init_poses else None
        summary = annotate_flow(str(scene), str(p.models_dir), str(out), camera_poses=p.camera_poses,
                                cfg=cfg.annotate, init_poses=str(ip) if ip else None,
                                pose_checkpoint=None if ip else champ["pose_checkpoint"],
                                detector_checkpoint=None if ip else champ.get("detector_checkpoint"))
        n_labelled += int(summary["frames_labelled"])
        for reason, n in summary["label_quality"].get("reject_reasons", {}).items():
            rejects[reason] = rejects.get(reason, 0) + n
        labels = summary["tables"]["labels"]
        cached = set(summary["cached_stages"]) >= {st["stage"] for st in summary["stages"]}
        log_run(run, metrics=summary, artifacts=[str(out / "summary.json")],
                step_artifacts=[str(out / "fused_cloud.ply"), labels["path"]], cached=cached,
                datasets=[{"name": f"labels-{sid}", "table": labels, "context": "training"}])
        annotated.append({"scene_id": sid, "scene_dir": str(scene.resolve()), "labels_dir": str(out)})
        versions.append(labels["version"])

    if n_labelled < 3:  # nothing to fine-tune on or test with: the champion stays, and why is recorded
        return _no_labels(round_dir, annotated, versions, champ, parent, links, n_labelled, rejects)

    run = start_run(exp, "split", parent)
    split, cached = call_cached(split_task, annotated=annotated, label_versions=versions,
                                models_dir=str(p.models_dir), round_dir=str(round_dir), seed=rc.split_seed)
    log_run(run, params={"train_fraction": rc.train_fraction, "split_seed": rc.split_seed,
                         "test_labels": split["test_labels"]},
            metrics={"n_train": split["n_train"], "n_test": split["n_test"]},
            step_artifacts=[split["split"]["path"]], cached=cached,
            datasets=[{"name": "split", "table": split["split"], "context": "split"}])

    ds, test = split["dataset_dir"], split["test_scenes"]
    icp = cfg.annotate.model_dump(mode="json") if rc.eval_depth_icp else None
    run = start_run(exp, "evaluate-before", parent)
    before, cached = call_cached(evaluate_task, pose_checkpoint=champ["pose_checkpoint"],
                                 detector_checkpoint=champ.get("detector_checkpoint"), dataset_dir=ds, scenes=test,
                                 out_dir=str(round_dir / "eval_before"), max_frames=rc.eval_max_frames, depth_icp=icp)
    log_run(run, metrics=before, step_artifacts=[before["metrics_path"], before["curve_path"]], cached=cached)

    run = start_run(exp, "fine-tune", parent)
    ft_cfg = finetune_config(cfg)
    ft, cached = call_cached(train_task, cfg=ft_cfg, dataset_dir=ds, scenes=split["train_scenes"],
                             out_dir=str(round_dir / "finetune"), init_checkpoint=champ["pose_checkpoint"],
                             init_detector=champ.get("detector_checkpoint"),
                             detector=rc.finetune_detector and champ.get("detector_checkpoint") is not None)
    log_run(run, params={"train": ft_cfg.pose.train.model_dump(mode="json")},
            metrics={"n_train_frames": ft["n_train_frames"], "seconds": ft["seconds"]},
            history=ft["history"], step_artifacts=[ft["loss_curve"]], cached=cached)

    run = start_run(exp, "evaluate-after", parent)
    after, cached = call_cached(evaluate_task, pose_checkpoint=ft["pose_checkpoint"],
                                detector_checkpoint=ft["detector_checkpoint"], dataset_dir=ds, scenes=test,
                                out_dir=str(round_dir / "eval_after"), max_frames=rc.eval_max_frames, depth_icp=icp)
    log_run(run, metrics=after, step_artifacts=[after["metrics_path"], after["curve_path"]], cached=cached)

    run = start_run(exp, "register", parent)
    tags = {"round": round_dir.name, "test_auc": f"{after['auc']:.3f}"}
    new = [register_task("pose", obj_ids, run, ft["pose_checkpoint"], ft["pose_digest"], tags)]
    if ft["detector_checkpoint"] and ft["detector_checkpoint"] != champ.get("detector_checkpoint"):
        new.append(register_task("detector", obj_ids, run, ft["detector_checkpoint"], ft["detector_digest"], tags))
    decision = promote_task(new, before["auc"], after["auc"], rc.min_gain, run)
    log_run(run)

    summary = {"round_dir": str(round_dir), "scenes": [a["scene_id"] for a in annotated],
               "label_versions": versions, "n_labelled": n_labelled, "split": split, "champion": champ,
               "auc_before": before["auc"], "auc_after": after["auc"],
               "acc_2cm_before": before["acc_2cm"], "acc_2cm_after": after["acc_2cm"],
               "icp_auc_before": before.get("icp_auc"), "icp_auc_after": after.get("icp_auc"),
               "registered": new, "decision": decision, "mlflow_parent_run_id": parent, **links}
    atomic_write_json(round_dir / "summary.json", summary)
    log_run(parent, metrics={"auc_before": before["auc"], "auc_after": after["auc"],
                             "acc_2cm_before": before["acc_2cm"], "acc_2cm_after": after["acc_2cm"],
                             **({"icp_auc_before": before["icp_auc"], "icp_auc_after": after["icp_auc"]}
                                if "icp_auc" in before and "icp_auc" in after else {})},
            tags={"promotion": "promoted" if decision["promote"] else "refused",
                  "promotion_reason": decision["reason"]},
            artifacts=[str(round_dir / "summary.json")])
    create_markdown_artifact(key="round-summary", markdown=round_markdown(summary),
                             description=f"self-learning round {round_dir.name}")
    return summary


def _no_labels(round_dir: Path, annotated: list[dict], versions: list[str], champ: dict, parent: str,
               links: dict, n_labelled: int, rejects: dict) -> dict[str, Any]:
    """End a round whose annotation labelled fewer than 3 frames: no split, no fine-tuning;
    the decision (refused) and the annotation's reject reasons go to the summary and MLflow."""
    top = ", ".join(f"{r} ({n})" for r, n in sorted(rejects.items(), key=lambda kv: -kv[1])[:3]) or "none"
    decision = {"promote": False, "reason": f"the annotation labelled only {n_labelled} frame(s) with the "
                                           f"'{champ['alias']}' models, too few to fine-tune; rejections: {top}"}
    summary = {"round_dir": str(round_dir), "scenes": [a["scene_id"] for a in annotated], "label_versions": versions,
               "n_labelled": n_labelled, "split": None, "champion": champ, "auc_before": None, "auc_after": None,
               "acc_2cm_before": None, "acc_2cm_after": None, "registered": [], "decision": decision,
               "mlflow_parent_run_id": parent, **links}
    atomic_write_json(round_dir / "summary.json", summary)
    log_run(parent, metrics={"n_labelled": n_labelled},
            tags={"promotion": "refused", "promotion_reason": decision["reason"]},
            artifacts=[str(round_dir / "summary.json")])
    create_markdown_artifact(key="round-summary", markdown=f"# Round {round_dir.name}\n\n{decision['reason']}\n",
                             description=f"self-learning round {round_dir.name}")
    return summary


def round_markdown(s: dict) -> str:
    """The round's summary as Markdown (Prefect artifact and README-style report)."""
    d = s["decision"]
    return (
        f"# Self-learning round {Path(s['round_dir']).name}\n\n"
        f"| | AUC | ADD < 2 cm |\n|---|---|---|\n"
        f"| champion, no fine-tuning | {s['auc_before']:.2f} | {100 * s['acc_2cm_before']:.1f} % |\n"
        f"| fine-tuned | {s['auc_after']:.2f} | {100 * s['acc_2cm_after']:.1f} % |\n\n"
        + (f"With depth ICP refinement: AUC {s['icp_auc_before']:.2f} -> {s['icp_auc_after']:.2f}.\n\n"
           if s.get("icp_auc_before") is not None and s.get("icp_auc_after") is not None else "")
        + f"Split: {s['split']['n_train']} train / {s['split']['n_test']} test frames "
        f"(test labels: {s['split']['test_labels']}).\n\n"
        f"Decision: **{'promoted' if d['promote'] else 'refused'}**: {d['reason']}\n"
    )
