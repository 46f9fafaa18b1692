"""Prefect flow: one self-learning round (``selfpose round``), one flow run.

annotate the new scenes with the champion models (stages 1-7) -> split every frame of
each scene into contiguous train / validation / test blocks (``round.split_fractions`` of the
frames the champion labelled, ``round.split_balance``; block order from ``round.split_seed``; saved)
-> score the champion on the validation and
the test blocks -> fine-tune on the train block's pseudo-labels -> score again -> register
the new versions -> move ``champion`` only if the **validation** AUC improved by more than
``round.min_gain``, recording the decision and why. The test block is scored once per
model (before, after) and only reported (docs/architecture.md §7). With ground truth,
validation and test frames the champion failed to label are scored too: a model that finds
nothing there counts a miss (selflearn.pseudo).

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
    call,
    call_cached,
    champion_task,
    evaluate_task,
    promote_task,
    promotion_on_validation,
    register_task,
    replay_task,
    split_task,
    synth_task,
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
    """The config of the fine-tuning step: the round's epochs, crops per label, learning rates and
    weight average (pose model and detector)."""
    rc = cfg.round
    train = cfg.pose.train.model_copy(update={"epochs_predict": rc.finetune_epochs_predict,
                                              "epochs_refine": rc.finetune_epochs_refine,
                                              "lr": rc.finetune_lr,
                                              "ema_decay": rc.finetune_ema_decay,
                                              "confidence_warmup_epochs": rc.finetune_confidence_warmup_epochs,
                                              "crops_per_instance": rc.finetune_crops_per_instance})
    detector = cfg.pose.detector.model_copy(update={
        "epochs": rc.finetune_detector_epochs,
        "lr": rc.finetune_detector_lr if rc.finetune_detector_from == "champion" else cfg.pose.detector.lr})
    return cfg.model_copy(update={"pose": cfg.pose.model_copy(update={"train": train, "detector": detector})})


@flow(name="self-learning-round", validate_parameters=False)
def self_learning_round(scenes: list[str], models_dir: str, alias: str = "champion", config_path: str | None = None,
                        out_dir: str | None = None, camera_poses: str | None = None,
                        init_poses: list[str | None] | None = None) -> dict[str, Any]:
    """One round over ``scenes`` starting from the ``alias`` models. Returns the summary
    (also ``ROUND_DIR/summary.json``): validation and test AUC before/after
    (:func:`round_figures`), the split, the decision (made on validation) and its reason."""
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
                                models_dir=str(p.models_dir), round_dir=str(round_dir), seed=rc.split_seed,
                                fractions=tuple(rc.split_fractions), balance=rc.split_balance)
    log_run(run, params={"split_fractions": list(rc.split_fractions), "split_seed": rc.split_seed,
                         "split_balance": rc.split_balance,
                         "block_order": split["block_order"], "test_labels": split["test_labels"]},
            metrics={k: split[k] for k in ("n_frames", "n_train", "n_val", "n_test", "n_val_unlabelled",
                                           "n_test_unlabelled")},
            step_artifacts=[split["split"]["path"]], cached=cached,
            datasets=[{"name": "split", "table": split["split"], "context": "split"}])

    ds = split["dataset_dir"]
    icp = cfg.annotate.model_dump(mode="json") if rc.eval_depth_icp else None

    def evaluate(when: str, pose_checkpoint: str, detector_checkpoint: str | None) -> dict[str, dict]:
        """Score one model on the validation and the test blocks, in one MLflow step run."""
        run = start_run(exp, f"evaluate-{when}", parent)
        res, all_cached = {}, True
        for block in ("val", "test"):
            res[block], cached = call_cached(
                evaluate_task, pose_checkpoint=pose_checkpoint, detector_checkpoint=detector_checkpoint,
                dataset_dir=ds, scenes=split[f"{block}_scenes"], out_dir=str(round_dir / f"eval_{when}" / block),
                max_frames=rc.eval_max_frames, depth_icp=icp)
            all_cached = all_cached and cached
        log_run(run, metrics=res, cached=all_cached,
                step_artifacts=[res[b][k] for b in ("val", "test") for k in ("metrics_path", "curve_path")])
        return res

    before = evaluate("before", champ["pose_checkpoint"], champ.get("detector_checkpoint"))

    run = start_run(exp, "fine-tune", parent)
    ft_cfg = finetune_config(cfg)
    replay: list[str] = []
    if rc.finetune_replay_share > 0:  # the champion's simulated training set, as bootstrap made it
        sim_ds = Path(cfg.workdir).resolve() / "dataset"
        call(synth_task, cfg=cfg, dataset_dir=str(sim_ds), models_dir=str(p.models_dir), train=True, stages=False)
        replay = replay_task(sim_dataset_dir=str(sim_ds), dataset_dir=ds)  # links only: not cached
    ft, cached = call_cached(train_task, cfg=ft_cfg, dataset_dir=ds, scenes=split["train_scenes"],
                             out_dir=str(round_dir / "finetune"), init_checkpoint=champ["pose_checkpoint"],
                             init_detector=champ.get("detector_checkpoint"),
                             detector_from_init=rc.finetune_detector_from == "champion",
                             detector=rc.finetune_detector and champ.get("detector_checkpoint") is not None,
                             replay_scenes=replay or None, replay_share=rc.finetune_replay_share)
    log_run(run, params={"train": ft_cfg.pose.train.model_dump(mode="json"), "replay_share": rc.finetune_replay_share,
                         "replay_scenes": replay},
            metrics={"n_train_frames": ft["n_train_frames"], "n_detector_frames": ft["n_detector_frames"],
                     "seconds": ft["seconds"]},
            history=ft["history"], step_artifacts=[ft["loss_curve"]], cached=cached)

    after = evaluate("after", ft["pose_checkpoint"], ft["detector_checkpoint"])
    figures = round_figures(before, after)

    run = start_run(exp, "register", parent)
    tags = {"round": round_dir.name, "val_auc": f"{after['val']['auc']:.3f}", "test_auc": f"{after['test']['auc']:.3f}"}
    new = [register_task("pose", obj_ids, run, ft["pose_checkpoint"], ft["pose_digest"], tags)]
    if ft["detector_checkpoint"] and ft["detector_checkpoint"] != champ.get("detector_checkpoint"):
        new.append(register_task("detector", obj_ids, run, ft["detector_checkpoint"], ft["detector_digest"], tags))
    rule = promotion_on_validation(figures["val_auc_before"], figures["val_auc_after"], rc.min_gain,
                                   figures["test_auc_before"], figures["test_auc_after"])
    decision = promote_task(new, figures["val_auc_before"], figures["val_auc_after"], rc.min_gain, run,
                            decision=rule)
    log_run(run)

    summary = {"round_dir": str(round_dir), "scenes": [a["scene_id"] for a in annotated],
               "label_versions": versions, "n_labelled": n_labelled, "split": split, "champion": champ,
               **figures, "decided_on": "validation", "reported_on": "test",
               "registered": new, "decision": decision, "mlflow_parent_run_id": parent, **links}
    atomic_write_json(round_dir / "summary.json", summary)
    log_run(parent, metrics={k: v for k, v in figures.items() if v is not None},
            tags={"promotion": "promoted" if decision["promote"] else "refused",
                  "promotion_reason": decision["reason"], "promotion_decided_on": "validation"},
            artifacts=[str(round_dir / "summary.json")])
    create_markdown_artifact(key="round-summary", markdown=round_markdown(summary),
                             description=f"self-learning round {round_dir.name}")
    return summary


def round_figures(before: dict[str, dict], after: dict[str, dict]) -> dict[str, float | None]:
    """The round's figures from the evaluations ``{"val": summary, "test": summary}`` of the
    champion (``before``) and the fine-tuned model (``after``): ``val_*`` (the promotion
    decides on ``val_auc_*``) and ``test_*`` (reported) AUC (0-100), ADD < 2 cm (0-1),
    missed instances and, with depth ICP, ``*_icp_auc_*``. ``auc_*``, ``acc_2cm_*`` and
    ``icp_auc_*`` repeat the test figures under their former names."""
    out: dict[str, float | None] = {}
    for block in ("val", "test"):
        for when, res in (("before", before[block]), ("after", after[block])):
            out[f"{block}_auc_{when}"] = res["auc"]
            out[f"{block}_acc_2cm_{when}"] = res["acc_2cm"]
            out[f"{block}_missed_{when}"] = res.get("missed")
            out[f"{block}_n_{when}"] = res.get("n")
            out[f"{block}_icp_auc_{when}"] = res.get("icp_auc")
    for when in ("before", "after"):
        out[f"auc_{when}"] = out[f"test_auc_{when}"]
        out[f"acc_2cm_{when}"] = out[f"test_acc_2cm_{when}"]
        out[f"icp_auc_{when}"] = out[f"test_icp_auc_{when}"]
    return out


def _no_labels(round_dir: Path, annotated: list[dict], versions: list[str], champ: dict, parent: str,
               links: dict, n_labelled: int, rejects: dict) -> dict[str, Any]:
    """End a round whose annotation labelled fewer than 3 frames: no split, no fine-tuning;
    the decision (refused) and the annotation's reject reasons go to the summary and MLflow."""
    top = ", ".join(f"{r} ({n})" for r, n in sorted(rejects.items(), key=lambda kv: -kv[1])[:3]) or "none"
    decision = {"promote": False, "reason": f"the annotation labelled only {n_labelled} frame(s) with the "
                                           f"'{champ['alias']}' models, too few to fine-tune; rejections: {top}"}
    summary = {"round_dir": str(round_dir), "scenes": [a["scene_id"] for a in annotated], "label_versions": versions,
               "n_labelled": n_labelled, "split": None, "champion": champ,
               **{f"{pre}{k}_{when}": None for pre in ("", "val_", "test_") for k in ("auc", "acc_2cm")
                  for when in ("before", "after")},
               "registered": [], "decision": decision,
               "mlflow_parent_run_id": parent, **links}
    atomic_write_json(round_dir / "summary.json", summary)
    log_run(parent, metrics={"n_labelled": n_labelled},
            tags={"promotion": "refused", "promotion_reason": decision["reason"]},
            artifacts=[str(round_dir / "summary.json")])
    create_markdown_artifact(key="round-summary", markdown=f"# Round {round_dir.name}\n\n{decision['reason']}\n",
                             description=f"self-learning round {round_dir.name}")
    return summary


def round_markdown(s: dict) -> str:
    """The round's summary as Markdown (Prefect artifact and README-style report): the
    validation block (decides the promotion) and the test block (reported) per model."""
    d, sp = s["decision"], s["split"]

    def row(label: str, when: str) -> str:
        return (f"| {label} | {s[f'val_auc_{when}']:.2f} | {s[f'test_auc_{when}']:.2f} | "
                f"{100 * s[f'test_acc_2cm_{when}']:.1f} % |\n")

    return (
        f"# Self-learning round {Path(s['round_dir']).name}\n\n"
        "| | validation AUC (decides) | test AUC (reported) | test ADD < 2 cm |\n|---|---|---|---|\n"
        + row("champion, no fine-tuning", "before") + row("fine-tuned", "after") + "\n"
        + (f"With depth ICP refinement: test AUC {s['icp_auc_before']:.2f} -> {s['icp_auc_after']:.2f}.\n\n"
           if s.get("icp_auc_before") is not None and s.get("icp_auc_after") is not None else "")
        + f"Split in contiguous blocks ({' / '.join(sp['block_order'])} along each sequence): "
        f"{sp['n_train']} labelled train / {sp['n_val']} validation / {sp['n_test']} test frames of "
        f"{sp['n_frames']} (validation and test labels: {sp['test_labels']}; not labelled by the champion, "
        f"scored all the same: {sp['n_val_unlabelled']} validation, {sp['n_test_unlabelled']} test).\n\n"
        f"Decision (on validation): **{'promoted' if d['promote'] else 'refused'}**: {d['reason']}\n"
    )
