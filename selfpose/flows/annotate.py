"""Prefect flow: annotate one BOP scene (stages 1-7 as cached tasks, DESIGN.md §1).

Artifacts: a progress artifact updated after every stage that ran (a stage reused from the
cache moves it with the next one, or at the end), and at the end a markdown artifact (the
summary) and a table artifact (seconds per stage, Table 2 style). The summary is a cached
task too, so a fully cached run prepares no models for it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from prefect import flow
from prefect.artifacts import (
    create_markdown_artifact,
    create_progress_artifact,
    create_table_artifact,
    update_progress_artifact,
)

from selfpose.annotate.records import StageRecord
from selfpose.config import AnnotateConfig, load_config
from selfpose.io.files import atomic_write_json
from selfpose.tasks.annotate import (
    boxes_task,
    camera_poses_task,
    collect_task,
    fusion_task,
    initial_pose_task,
    labels_task,
    local_icp_task,
    select_task,
    summary_task,
)
from selfpose.tasks.caching import run_task


def _slug(s: str) -> str:
    return "".join(c if c.isalnum() else "-" for c in s.lower())[:60]


def annotate_config(config_path: str | Path | None) -> AnnotateConfig:
    """The annotate section of a config file (default: configs/default.yaml)."""
    return load_config(config_path).annotate


@flow(name="annotate", validate_parameters=False)
def annotate_flow(
    scene_dir: str,
    models_dir: str,
    out_dir: str,
    init_poses: str | None = None,
    boxes: str | None = None,
    selection: str | None = None,
    camera_poses: str | None = None,
    config_path: str | None = None,
    cfg: AnnotateConfig | None = None,
    refresh_cache: bool = False,
    pose_checkpoint: str | None = None,
    detector_checkpoint: str | None = None,
) -> dict[str, Any]:
    """Annotate ``scene_dir``; labels, tables, fused cloud and summary.json go to ``out_dir``.
    Returns the summary (with ``cached_stages``: stages whose cached result was reused)."""
    from selfpose.annotate.pipeline import AnnotateInputs, store_root

    cfg = cfg if cfg is not None else annotate_config(config_path)
    inputs = AnnotateInputs(Path(scene_dir), Path(models_dir), Path(out_dir),
                            Path(init_poses) if init_poses else None, Path(boxes) if boxes else None,
                            Path(selection) if selection else None, camera_poses,
                            pose_checkpoint=Path(pose_checkpoint) if pose_checkpoint else None)
    inputs.check()
    source = camera_poses or cfg.camera_poses
    st, out = str(store_root(out_dir)), str(out_dir)
    scene_dir, models_dir = str(Path(scene_dir).resolve()), str(Path(models_dir).resolve())
    progress_id = create_progress_artifact(progress=0.0, key=f"annotate-progress-{_slug(Path(scene_dir).name)}",
                                           description=f"annotation of {scene_dir}")
    records: list[StageRecord] = []
    cached: list[str] = []
    n_steps = 8

    def run(t, **kw) -> StageRecord:
        result, was_cached = run_task(t, lambda r: [v["path"] for v in r["tables"].values()], refresh_cache, **kw)
        rec = StageRecord.from_json(result)
        if was_cached:  # done at once: the progress moves with the next stage that runs, or at the end
            cached.append(rec.stage)
        records.append(rec)
        if not was_cached or len(records) == n_steps:
            update_progress_artifact(progress_id, progress=100.0 * len(records) / n_steps)
        return rec

    r1 = run(collect_task, scene_dir=scene_dir, store_root=st, cfg=cfg)
    frames = r1.tables["frames"].to_json()
    ip = str(inputs.init_poses) if inputs.init_poses else None
    learned = {"pose_checkpoint": pose_checkpoint, "detector_checkpoint": detector_checkpoint}
    r2 = run(boxes_task, frames=frames, store_root=st, cfg=cfg, models_dir=models_dir,
             boxes_file=str(inputs.boxes) if inputs.boxes else None, init_poses_file=ip, **learned)
    r3 = run(initial_pose_task, frames=frames, detections=r2.tables["detections"].to_json(), store_root=st,
             cfg=cfg, models_dir=models_dir, init_poses_file=ip, **learned)
    preds = r3.tables["predictions"].to_json()
    r4 = run(select_task, predictions=preds, store_root=st, cfg=cfg,
             selection_file=str(inputs.selection) if inputs.selection else None)
    r5 = run(local_icp_task, frames=frames, predictions=preds, selection=r4.tables["selection"].to_json(),
             store_root=st, cfg=cfg, models_dir=models_dir)
    loc = r5.tables["local_icp"].to_json()
    r6a = run(camera_poses_task, frames=frames, store_root=st, cfg=cfg, source=source)
    cams = r6a.tables["camera_poses"].to_json()
    r6b = run(fusion_task, frames=frames, predictions=preds, local_icp=loc, camera_poses=cams, store_root=st,
              out_dir=out, cfg=cfg, models_dir=models_dir)
    r7 = run(labels_task, frames=frames, camera_poses=r6b.tables["camera_poses_refined"].to_json(), global_pose=r6b.tables["global_pose"].to_json(),
             local_icp=loc, store_root=st, out_dir=out, cfg=cfg, models_dir=models_dir,
             selection_file=str(inputs.selection) if inputs.selection else None)
    res, _ = run_task(summary_task, lambda r: [r["summary"]["tables"]["timings"]["path"]], refresh_cache,
                      records=[r.to_json() for r in records], labels=r7.tables["labels"].to_json(),
                      scene_dir=scene_dir, models_dir=models_dir, store_root=st, extra={"camera_poses": source},
                      seed=cfg.seed)
    summary = {**res["summary"], "cached_stages": cached, "scene_dir": scene_dir, "models_dir": models_dir}
    atomic_write_json(Path(out) / "summary.json", summary)
    create_markdown_artifact(res["markdown"], key=f"annotate-summary-{_slug(Path(scene_dir).name)}",
                             description="annotation summary")
    create_table_artifact([{k: s[k] for k in ("row", "seconds", "frames")} for s in summary["stages"]],
                          key=f"annotate-stages-{_slug(Path(scene_dir).name)}", description="seconds per stage")
    return summary
