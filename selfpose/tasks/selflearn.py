"""Prefect tasks of bootstrap and the self-learning round: simulate, train, evaluate,
build the pseudo-labelled dataset, and the MLflow registry side (champion, register, promote).

Heavy tasks are cached on input content (tasks.caching) with persisted results, so a
re-run of a finished round, or a resumed one, redoes nothing that finished. The registry
tasks (resolve the champion, register, promote) are never cached. Logging into MLflow runs
is no task: the flows call :mod:`selfpose.selflearn.mlflow_log` directly, by explicit run id
(each task run costs the Prefect server about 25 ms of CPU, and a round logs 18 times).
"""

from __future__ import annotations

import hashlib
import os
import signal
from pathlib import Path
from typing import Any

from prefect import get_run_logger, task
from prefect.context import TaskRunContext

from selfpose import registry
from selfpose.config import SelfposeConfig
from selfpose.io.files import file_digest
from selfpose.selflearn import mlflow_log
from selfpose.selflearn.pseudo import AnnotatedScene, build_pseudo_dataset, link_path
from selfpose.tasks.caching import content_cache_key, scene_token

HEAVY = dict(persist_result=True, retries=0)


def fault_point(step: str) -> None:
    """Test hook of the fault tests (tests/test_faults_round_kill.py): when the environment
    variable ``SELFPOSE_FAULT_AT`` names ``step``, the process kills itself here with SIGKILL,
    as a crash or a ``kill -9`` at exactly that point would. Unset (outside those tests) it
    does nothing. Steps: ``register:uploaded`` (a checkpoint's artifacts are logged, its
    version not created yet) and ``register:registered`` (the version exists, the champion
    alias has not moved yet)."""
    if os.environ.get("SELFPOSE_FAULT_AT") == step:
        os.kill(os.getpid(), signal.SIGKILL)


def _scenes_key(base):
    """Wrap a cache key fn to also hash the content of ``dataset_dir/scenes/<s>`` for ``scenes``
    (and ``replay_scenes`` where the task has them)."""

    def key(context: TaskRunContext, parameters: dict[str, Any]) -> str:
        h = hashlib.sha256(base(context, parameters).encode())
        for s in sorted(parameters["scenes"]) + sorted(parameters.get("replay_scenes") or []):
            h.update(f"{s}={scene_token(Path(parameters['dataset_dir']) / 'scenes' / s)};".encode())
        return h.hexdigest()

    return key


@task(name="synthesize", cache_key_fn=content_cache_key(dirs={"models_dir"}),
      **HEAVY)
def synth_task(cfg: SelfposeConfig, dataset_dir: str, models_dir: str | None, train: bool, stages: bool) -> dict:
    """Simulate the dataset (training scenes and/or captured stages); returns the frames table ref."""
    from threadpoolctl import threadpool_limits

    from selfpose.sim.scene import generate_dataset

    with threadpool_limits(1, "blas"):
        ref = generate_dataset(cfg, dataset_dir, models_dir, train=train, stages=stages, show_progress=False)
    return ref.to_json()


@task(name="train", cache_key_fn=_scenes_key(content_cache_key(files={"init_checkpoint", "init_detector"})), **HEAVY)
def train_task(cfg: SelfposeConfig, dataset_dir: str, scenes: list[str], out_dir: str,
               init_checkpoint: str | None = None, init_detector: str | None = None, baseline: bool = False,
               detector: bool = True, val_scenes: list[str] | None = None,
               replay_scenes: list[str] | None = None, replay_share: float = 0.0,
               detector_from_init: bool = False) -> dict:
    """Train (or fine-tune from ``init_checkpoint``) the pose model and, with ``detector``, the
    detector: from new weights, or from ``init_detector``'s with ``detector_from_init``; without
    ``detector``, ``init_detector`` is the detector returned. ``replay_scenes`` /
    ``replay_share``: simulated frames mixed into the training frames
    (selfpose.pose.train.train_from_dataset).

    Resumable: an interrupted run continues from the checkpoints already in ``out_dir``.
    Returns the checkpoint paths, their digests, the per-epoch history and sizes."""
    from selfpose.pose.train import EpochReport, train_from_dataset

    logger = get_run_logger()
    epochs = {"detect": cfg.pose.detector.epochs, "predict": cfg.pose.train.epochs_predict,
              "refine": cfg.pose.train.epochs_refine}

    def report(r: EpochReport) -> None:
        m = " ".join(f"{k} {v:.4g}" for k, v in r.metrics.items())
        logger.info(f"{r.model} {r.stage} epoch {r.epoch + 1}/{epochs.get(r.stage, '?')}: loss {r.train_loss:.4g} "
                    f"{m} ({r.samples_per_s:.0f} samples/s)")

    res = train_from_dataset(dataset_dir, scenes, out_dir, cfg, baseline=baseline, detector=detector,
                             init_checkpoint=init_checkpoint, val_scenes=val_scenes, resume=True, callback=report,
                             replay_scenes=replay_scenes, replay_share=replay_share,
                             init_detector=init_detector if detector and detector_from_init else None)
    det = res.detector_checkpoint if res.detector_checkpoint is not None else init_detector
    return {
        "pose_checkpoint": str(res.pose_checkpoint),
        "pose_digest": file_digest(res.pose_checkpoint),
        "detector_checkpoint": None if det is None else str(det),
        "detector_digest": None if det is None else file_digest(det),
        "history": res.history,
        "n_train_frames": res.n_train_frames,
        "n_detector_frames": res.n_detector_frames,
        "n_val_frames": res.n_val_frames,
        "seconds": res.seconds,
        "loss_curve": str(Path(out_dir) / "loss_curve.png"),
    }


@task(name="evaluate", cache_key_fn=_scenes_key(content_cache_key(files={"pose_checkpoint", "detector_checkpoint"})),
      **HEAVY)
def evaluate_task(pose_checkpoint: str, detector_checkpoint: str | None, dataset_dir: str, scenes: list[str],
                  out_dir: str, max_frames: int | None = None, depth_icp: dict | None = None) -> dict:
    """Score a model on BOP scenes with labels: ADD(-S), < 2 cm, AUC (and, given the ICP
    settings ``depth_icp`` (an annotate config dict), the same after depth ICP refinement);
    metrics.json and the accuracy-threshold plot in ``out_dir``. Returns the summary and
    the file paths."""
    from selfpose.config import AnnotateConfig
    from selfpose.pose.evaluate import evaluate_checkpoint

    icp = AnnotateConfig.model_validate(depth_icp) if depth_icp is not None else None
    return evaluate_checkpoint(pose_checkpoint, detector_checkpoint, dataset_dir, scenes, out_dir, max_frames,
                               depth_icp=icp)


@task(name="split-pseudo-labels", cache_key_fn=content_cache_key(), **HEAVY)
def split_task(annotated: list[dict], label_versions: list[str], models_dir: str, round_dir: str, seed: int,
               fractions: tuple[float, float, float] = (2 / 3, 1 / 6, 1 / 6), balance: str = "labelled") -> dict:
    """Split every frame of each annotated scene into contiguous train / validation / test
    blocks (``fractions`` of the labelled frames or of all, ``balance``: ``round.split_balance``;
    block order from ``seed``) and lay out the round's BOP dataset
    (selflearn.pseudo.build_pseudo_dataset).

    ``label_versions`` (the labels tables' content hashes) key the cache."""
    from selfpose.split import block_order

    scenes = [AnnotatedScene(a["scene_id"], Path(a["scene_dir"]), Path(a["labels_dir"])) for a in annotated]
    ds = build_pseudo_dataset(scenes, Path(models_dir), Path(round_dir), seed, tuple(fractions), balance)
    return {"dataset_dir": str(ds.dataset_dir), "train_scenes": ds.train_scenes, "val_scenes": ds.val_scenes,
            "test_scenes": ds.test_scenes, "split": ds.split.to_json(), "test_labels": ds.test_labels,
            "n_train": ds.n_train, "n_val": ds.n_val, "n_test": ds.n_test,
            "n_val_unlabelled": ds.n_val_unlabelled, "n_test_unlabelled": ds.n_test_unlabelled,
            "n_frames": ds.n_frames, "fractions": list(fractions), "balance": balance,
            "block_order": list(block_order(seed))}


@task(name="replay-scenes")
def replay_task(sim_dataset_dir: str, dataset_dir: str) -> list[str]:
    """Link the simulated training scenes of ``sim_dataset_dir`` (``scenes/sim_*``) into the
    round's dataset ``dataset_dir/scenes`` (symbolic links, selflearn.pseudo.link_path);
    returns their scene ids, sorted. Raises InputError when there are none."""
    from selfpose.errors import InputError

    src = Path(sim_dataset_dir) / "scenes"
    ids = sorted(d.name for d in src.glob("sim_*") if (d / "scene_gt.json").is_file())
    if not ids:
        raise InputError(src, "no simulated training scenes (sim_*) to replay")
    for sid in ids:
        link_path((src / sid).resolve(), Path(dataset_dir) / "scenes" / sid)
    return ids


# ------------------------------------------- MLflow registry (never cached)


@task(name="register-model")
def register_task(kind: str, obj_ids: list[int], run_id: str, checkpoint: str, digest: str,
                  tags: dict[str, str] | None = None) -> dict:
    """Log ``checkpoint`` (a torch file) as a state_dict artifact of ``run_id`` and register it
    as a new version of ``selfpose-KIND-objNNNNNN``. A version with the same checkpoint
    digest is reused (a re-run registers nothing new)."""
    name = registry.model_name(kind, obj_ids)
    existing = registry.find_version_by_tag(name, "checkpoint_digest", digest)
    if existing is not None:
        return {"name": name, "version": existing.version, "source": existing.source, "reused": True}
    import torch  # only to register a new version: a re-run reuses the version and never loads torch

    ck = torch.load(checkpoint, map_location="cpu", weights_only=False)
    uri = registry.log_checkpoint(run_id, ck, f"{kind}_checkpoint")
    fault_point("register:uploaded")
    ref = registry.register_version(name, uri, run_id, {"checkpoint_digest": digest, **(tags or {})})
    fault_point("register:registered")
    return {"name": name, "version": ref.version, "source": ref.source, "reused": False}


def promotion_on_validation(val_before: float | None, val_after: float, min_gain: float,
                            test_before: float | None = None, test_after: float | None = None) -> dict:
    """The round's promotion decision: the registry's rule (registry.decide_promotion) on the
    **validation** AUCs (0-100) of the champion (``val_before``) and the fine-tuned model
    (``val_after``); the test AUCs, when given, are named in the reason as reported only.
    Returns ``{"promote": bool, "reason": str}``."""
    d = registry.decide_promotion(val_before, val_after, min_gain)
    if val_after != val_after:
        reason = "candidate validation AUC is NaN"
    elif val_before is None:
        reason = f"no champion yet; candidate validation AUC {val_after:.2f}"
    else:
        gain = val_after - val_before
        reason = (f"validation AUC improved {val_before:.2f} -> {val_after:.2f} (+{gain:.2f} > {min_gain:.2f})"
                  if d.promote else f"validation AUC did not improve enough: {val_before:.2f} -> {val_after:.2f} "
                                    f"({gain:+.2f} <= {min_gain:.2f})")
    if test_before is not None and test_after is not None:
        reason += f"; test AUC (reported, not decided on) {test_before:.2f} -> {test_after:.2f}"
    return {"promote": d.promote, "reason": reason}


@task(name="promote-if-better")
def promote_task(versions: list[dict], champion_auc: float | None, candidate_auc: float | None,
                 min_gain: float, run_id: str, decision: dict | None = None) -> dict:
    """Move the ``champion`` alias of every model in ``versions`` to them only if the AUC
    improved (registry.decide_promotion on ``champion_auc`` -> ``candidate_auc``), or as
    ``decision`` (``{"promote", "reason"}``, e.g. :func:`promotion_on_validation`) says when
    given; the decision and its reason go onto the versions and the run. Returns it."""
    if decision is None:
        d = registry.decide_promotion(champion_auc, candidate_auc, min_gain)
        decision = {"promote": d.promote, "reason": d.reason}
    promote, reason = bool(decision["promote"]), str(decision["reason"])
    for v in versions:
        ref = registry.ModelVersionRef(v["name"], int(v["version"]), v["source"], run_id)
        registry.tag_version(ref, {"promotion": "promoted" if promote else "refused", "promotion_reason": reason})
        if promote:
            registry.set_alias(v["name"], int(v["version"]))
    mlflow_log.set_tags(run_id, {"promotion": "promoted" if promote else "refused", "promotion_reason": reason})
    return {"promote": promote, "reason": reason}


@task(name="resolve-champion")
def champion_task(obj_ids: list[int], alias: str, download_dir: str) -> dict:
    """Download the ``alias`` versions of the pose model and detector for ``obj_ids``;
    returns local checkpoint paths and the versions."""
    from selfpose.selflearn.champion import fetch_models

    return fetch_models(obj_ids, alias, Path(download_dir))


OUTPUTS = {
    "synthesize": lambda r: [r["path"]],
    "train": lambda r: [r["pose_checkpoint"], r["detector_checkpoint"]],
    "evaluate": lambda r: [r["metrics_path"]],
    "split-pseudo-labels": lambda r: [r["dataset_dir"], r["split"]["path"]],
}


def call(task, **kwargs: Any) -> Any:
    """Run one of this module's cached tasks; a cached result whose files were deleted is
    recomputed (tasks.caching.run_task)."""
    return call_cached(task, **kwargs)[0]


def call_cached(task, **kwargs: Any) -> tuple[Any, bool]:
    """:func:`call`, and whether the result came from the cache."""
    from selfpose.tasks.caching import run_task

    return run_task(task, OUTPUTS[task.name], **kwargs)
