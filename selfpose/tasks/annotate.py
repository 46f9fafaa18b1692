"""Prefect tasks of the annotation module: one per stage, each a thin wrapper over the
library's ``run_*`` function (selfpose.annotate). Tasks take paths, table references
(``{"name", "version", "path"}`` dicts) and the config section, and return a
:class:`~selfpose.annotate.records.StageRecord` as a JSON dict, never arrays.

Caching: the key of a stage is the sha256 of its name, the annotate code, the config
section's digest and its inputs' content: the scene tree digest (collect), the versions of
the input tables (content hashes), the digests of given files and of the models dir. Results
are persisted, so a re-run with the same inputs skips finished stages and a changed input
reruns only the stages downstream of it. The run directory is part of the key, too.
"""

from __future__ import annotations

from prefect import task

from selfpose.annotate.records import StageRecord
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


@task(name="annotate-1-collect", **STAGE)
def collect_task(scene_dir: str, store_root: str, cfg: AnnotateConfig) -> dict:
    """Stage 1: frames table of the scene."""
    from selfpose.annotate import collect

    return collect.run_collect(scene_dir, store_root, cfg).to_json()


@task(name="annotate-2-boxes", **STAGE)
def boxes_task(frames: dict, store_root: str, cfg: AnnotateConfig, models_dir: str,
               boxes_file: str | None = None, init_poses_file: str | None = None,
               pose_checkpoint: str | None = None, detector_checkpoint: str | None = None) -> dict:
    """Stage 2: detections from a boxes file, the trained detector or the initial poses."""
    from selfpose.annotate import boxes

    learned = None if init_poses_file or boxes_file else _learned(pose_checkpoint, detector_checkpoint)
    return boxes.run_boxes(frames["path"], store_root, cfg, _models(models_dir, cfg), boxes_file=boxes_file,
                           init_poses=_init(init_poses_file), detector=learned).to_json()


@task(name="annotate-3-initial-pose", **STAGE)
def initial_pose_task(frames: dict, detections: dict, store_root: str, cfg: AnnotateConfig, models_dir: str,
                      init_poses_file: str | None = None, pose_checkpoint: str | None = None,
                      detector_checkpoint: str | None = None) -> dict:
    """Stage 3: initial poses and masks (given, or from the trained 6DPoseCNN)."""
    from selfpose.annotate import initial_pose

    learned = None if init_poses_file else _learned(pose_checkpoint, detector_checkpoint)
    return initial_pose.run_initial_pose(frames["path"], detections["path"], store_root, cfg,
                                         _models(models_dir, cfg), init_poses=_init(init_poses_file),
                                         predictor=learned).to_json()


@task(name="annotate-4-select", **STAGE)
def select_task(predictions: dict, store_root: str, cfg: AnnotateConfig, selection_file: str | None = None) -> dict:
    """Stage 4: automatic selection with the manual override."""
    from selfpose.annotate import select

    return select.run_select(predictions["path"], store_root, cfg, selection_file).to_json()


@task(name="annotate-5-local-icp", **STAGE)
def local_icp_task(frames: dict, predictions: dict, selection: dict, store_root: str, cfg: AnnotateConfig,
                   models_dir: str) -> dict:
    """Stage 5: local ICP (Eq. 1)."""
    from selfpose.annotate import icp

    return icp.run_local_icp(frames["path"], predictions["path"], selection["path"], store_root, cfg,
                             _models(models_dir, cfg)).to_json()


@task(name="annotate-6a-camera-poses", **STAGE)
def camera_poses_task(frames: dict, store_root: str, cfg: AnnotateConfig, source: str) -> dict:
    """Stage 6a: camera poses (device or SLAM), refined against the scene map."""
    from selfpose.annotate import slam

    return slam.run_camera_poses(frames["path"], store_root, cfg, source).to_json()


@task(name="annotate-6b-fusion", **STAGE)
def fusion_task(frames: dict, predictions: dict, local_icp: dict, camera_poses: dict, store_root: str,
                out_dir: str, cfg: AnnotateConfig, models_dir: str) -> dict:
    """Stage 6b: fused cloud and global pose (Eq. 2)."""
    from selfpose.annotate import fusion

    return fusion.run_fusion(frames["path"], predictions["path"], local_icp["path"], camera_poses["path"],
                             store_root, out_dir, cfg, _models(models_dir, cfg)).to_json()


@task(name="annotate-7-labels", **STAGE)
def labels_task(frames: dict, camera_poses: dict, global_pose: dict, local_icp: dict, store_root: str,
                out_dir: str, cfg: AnnotateConfig, models_dir: str, selection_file: str | None = None) -> dict:
    """Stage 7: per-view labels (Eq. 3) and the BOP label files; the manual selection file's
    ``false`` entries withhold their labels."""
    from selfpose.annotate import labels, select

    manual = select.read_selection_file(selection_file) if selection_file else None
    return labels.run_labels(frames["path"], camera_poses["path"], global_pose["path"], local_icp["path"],
                             store_root, out_dir, cfg, _models(models_dir, cfg), manual).to_json()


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
