"""Prefect flow: annotate one BOP scene (the stage graph of :mod:`selfpose.annotate.stages`,
stages 1-7, as cached tasks; docs/architecture.md §1).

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
from selfpose.annotate.stages import STAGES
from selfpose.config import AnnotateConfig, load_config
from selfpose.io.files import atomic_write_json
from selfpose.tasks.annotate import STAGE_TASKS, summary_task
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
    settings = {"scene_dir": scene_dir, "out_dir": out, "models_dir": models_dir,
                "boxes_file": str(inputs.boxes) if inputs.boxes else None,
                "init_poses_file": str(inputs.init_poses) if inputs.init_poses else None,
                "selection_file": str(inputs.selection) if inputs.selection else None,
                "pose_checkpoint": pose_checkpoint, "detector_checkpoint": detector_checkpoint, "source": source}
    tables: dict[str, dict] = {}
    for stage in STAGES:
        result, was_cached = run_task(STAGE_TASKS[stage.name], lambda r: [v["path"] for v in r["tables"].values()],
                                      refresh_cache, **{n: tables[n] for n in stage.inputs},
                                      **{n: tables[n] for n in stage.optional if n in tables}, store_root=st, cfg=cfg,
                                      **{k: settings[k] for k in stage.settings})
        rec = StageRecord.from_json(result)
        if was_cached:  # done at once: the progress moves with the next stage that runs, or at the end
            cached.append(rec.stage)
        records.append(rec)
        tables |= {name: ref.to_json() for name, ref in rec.tables.items()}
        if not was_cached or len(records) == len(STAGES):
            update_progress_artifact(progress_id, progress=100.0 * len(records) / len(STAGES))
    res, _ = run_task(summary_task, lambda r: [r["summary"]["tables"]["timings"]["path"]], refresh_cache,
                      records=[r.to_json() for r in records], labels=tables["labels"],
                      scene_dir=scene_dir, models_dir=models_dir, store_root=st, extra={"camera_poses": source},
                      seed=cfg.seed)
    summary = {**res["summary"], "cached_stages": cached, "scene_dir": scene_dir, "models_dir": models_dir}
    atomic_write_json(Path(out) / "summary.json", summary)
    create_markdown_artifact(res["markdown"], key=f"annotate-summary-{_slug(Path(scene_dir).name)}",
                             description="annotation summary")
    create_table_artifact([{k: s[k] for k in ("row", "seconds", "frames")} for s in summary["stages"]],
                          key=f"annotate-stages-{_slug(Path(scene_dir).name)}", description="seconds per stage")
    return summary
