"""Prefect tasks of the annotation module: one per stage of the declared stage graph
(:data:`selfpose.annotate.stages.STAGES`), built from its declaration (:func:`stage_task`).
Tasks take paths, table references (``{"name", "version", "path"}`` dicts) and the config
section, and return a :class:`~selfpose.annotate.records.StageRecord` as a JSON dict,
never arrays.

Caching: the key of a stage is the sha256 of its name, the annotate code, the config
section's digest and its inputs' content: the scene tree digest (collect), the versions of
the input tables (content hashes), the digests of given files and of the models dir. Results
are persisted, so a re-run with the same inputs skips finished stages and a changed input
reruns only the stages downstream of it. The run directory is part of the key, too.
"""

from __future__ import annotations

import inspect
from pathlib import Path
from typing import Any

from prefect import Task, task

from selfpose.annotate.records import StageRecord
from selfpose.annotate.stages import SETTINGS, STAGES, Stage, StageContext, run_stage
from selfpose.config import AnnotateConfig
from selfpose.tasks.caching import content_cache_key

# The stage modules (Open3D, SciPy, the renderer) are imported inside the tasks: a stage
# whose result comes from the cache never loads them.

CONTENT_DIRS = {"scene_dir", "models_dir"}
CONTENT_FILES = {"boxes_file", "init_poses_file", "selection_file", "pose_checkpoint", "detector_checkpoint"}
stage_cache_key = content_cache_key(dirs=CONTENT_DIRS, files=CONTENT_FILES)


def _models(models_dir: str, cfg: AnnotateConfig):
    from selfpose.annotate.modelset import prepare_models

    return prepare_models(models_dir, cfg.icp_model_points, cfg.seed)


def _init(init_poses_file: str | None):
    from selfpose.io.bop import read_scene_gt

    return read_scene_gt(init_poses_file) if init_poses_file else None


def _learned(pose_checkpoint: str | None, detector_checkpoint: str | None):
    """The trained detector + 6DPoseCNN as stages 2-3 (None without a checkpoint)."""
    if pose_checkpoint is None:
        return None
    from selfpose.selflearn.champion import LearnedAnnotator

    return LearnedAnnotator(pose_checkpoint, detector_checkpoint)


STAGE = dict(cache_key_fn=stage_cache_key, persist_result=True, retries=0)


def task_context(params: dict[str, Any]) -> StageContext:
    """The :class:`StageContext` of a stage task from its parameters: models prepared from
    ``models_dir``, initial poses read from ``init_poses_file``, the trained detector (when
    neither initial poses nor a boxes file is given) and predictor (when no initial poses are
    given) from the checkpoints, the manual override from ``selection_file``; each only when
    the stage asks for it."""
    cfg: AnnotateConfig = params["cfg"]
    p = {k: params.get(k) for k in SETTINGS}

    def path(k: str) -> Path | None:
        return Path(p[k]) if p[k] else None

    def manual():
        from selfpose.annotate.select import read_selection_file

        return read_selection_file(p["selection_file"]) if p["selection_file"] else None

    resources = {
        "models": lambda: _models(p["models_dir"], cfg),
        "init_poses": lambda: _init(p["init_poses_file"]),
        "detector": lambda: None if p["init_poses_file"] or p["boxes_file"]
        else _learned(p["pose_checkpoint"], p["detector_checkpoint"]),
        "predictor": lambda: None if p["init_poses_file"] else _learned(p["pose_checkpoint"], p["detector_checkpoint"]),
        "manual": manual,
    }
    return StageContext(cfg, Path(params["store_root"]), path("out_dir"), path("scene_dir"), path("boxes_file"),
                        path("selection_file"), p["source"], resources)


def stage_task(stage: Stage) -> Task:
    """The Prefect task of ``stage``, named ``stage.task_name``. Its parameters: the input
    tables by name (``{"name", "version", "path"}`` dicts), ``store_root``, ``cfg`` and the
    stage's settings (default None) and its optional input tables (default None); it returns
    the stage's record as a JSON dict."""

    def fn(**params: Any) -> dict:
        tables = {name: params[name]["path"] for name in stage.inputs}
        tables |= {name: params[name]["path"] for name in stage.optional if params.get(name)}
        return run_stage(stage, task_context(params), tables).to_json()

    P = inspect.Parameter
    fn.__signature__ = inspect.Signature(  # type: ignore[attr-defined]
        [P(n, P.KEYWORD_ONLY, annotation=dict) for n in stage.inputs]
        + [P("store_root", P.KEYWORD_ONLY, annotation=str), P("cfg", P.KEYWORD_ONLY, annotation=AnnotateConfig)]
        + [P(n, P.KEYWORD_ONLY, default=None, annotation=str | None) for n in stage.settings]
        + [P(n, P.KEYWORD_ONLY, default=None, annotation=dict | None) for n in stage.optional],
        return_annotation=dict)
    fn.__name__ = fn.__qualname__ = f"{stage.name}_task"
    fn.__doc__ = stage.doc
    return task(name=stage.task_name, **STAGE)(fn)


STAGE_TASKS: dict[str, Task] = {s.name: stage_task(s) for s in STAGES}
"""One cached task per stage of :data:`~selfpose.annotate.stages.STAGES`, by stage name."""


@task(name="annotate-summary", cache_key_fn=content_cache_key(dirs={"scene_dir", "models_dir"}), persist_result=True, retries=0)
def summary_task(records: list[dict], labels: dict, scene_dir: str, models_dir: str, store_root: str,
                 extra: dict, seed: int) -> dict:
    """The timings table and the summary of a run from its stage records (accuracy against
    the scene's scene_gt.json when it has one), with its Markdown. Cached like the stages:
    a re-run whose stages all come from the cache prepares no models for it."""
    from selfpose.annotate.modelset import prepare_models
    from selfpose.annotate.summary import build_summary, summary_markdown, write_timings

    recs = [StageRecord.from_json(r) for r in records]
    timings = write_timings(store_root, recs)
    tables = {k: v.to_json() for r in recs for k, v in r.tables.items()} | {"timings": timings.to_json()}
    summary = build_summary(recs, labels["path"], scene_dir, prepare_models(models_dir, 2000, seed),
                            {"tables": tables, **extra})
    return {"summary": summary, "markdown": summary_markdown(summary)}


@task(name="track-consistency", cache_key_fn=content_cache_key(), persist_result=True, retries=0)
def track_consistency_task(frames: dict, camera_poses: dict, cfg: AnnotateConfig) -> dict:
    """The tracked cameras (the first track segment, as ``track-camera`` writes them) checked
    against the frames' own depth: :func:`~selfpose.annotate.track_consistency.shift_summary`
    of ICP between frames 30 apart, every 10th (:mod:`selfpose.annotate.track_consistency`).
    ``frames`` and ``camera_poses``: table references."""
    from selfpose.annotate.camera_track import camera_track_from_table, first_segment_only
    from selfpose.annotate.collect import frame_rows, load_frame
    from selfpose.annotate.track_consistency import frame_pairs, pair_shifts, shift_summary

    poses = first_segment_only(camera_track_from_table(camera_poses["path"])).T_world_cam
    rows = {int(r["frame_id"]): r for r in frame_rows(frames["path"])}
    pairs = [(a, b) for a, b in frame_pairs(list(rows)) if a in poses and b in poses]
    loaded = {f: load_frame(rows[f], cfg, with_rgb=False) for f in {f for p in pairs for f in p}}
    return shift_summary(pair_shifts(pairs, loaded, poses))
