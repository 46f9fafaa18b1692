"""Prefect flow: annotate many scenes in one flow run, one mapped task per scene.

Local by default (a thread pool); on a Dask cluster via prefect-dask's DaskTaskRunner when
given a scheduler address. A failing scene fails alone: its task fails with the reason,
the others finish, and the flow returns one status record per scene.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from prefect import flow, task, unmapped
from prefect.artifacts import create_table_artifact
from prefect.task_runners import ThreadPoolTaskRunner

from selfpose.annotate.pipeline import AnnotateInputs, run_annotation
from selfpose.config import AnnotateConfig, load_config
from selfpose.errors import InputError


def scene_init_poses(init_poses: str | None, scene_dir: str, n_scenes: int) -> Path | None:
    """The initial-poses file of a scene: ``init_poses`` itself if it is a file and there is
    one scene, else ``init_poses/<scene_id>.json``."""
    if init_poses is None:
        return None
    p = Path(init_poses)
    if p.is_dir():
        f = p / f"{Path(scene_dir).name}.json"
        if not f.is_file():
            raise InputError(f, f"no initial poses for scene {Path(scene_dir).name}")
        return f
    if n_scenes > 1:
        raise InputError(p, "with several scenes --init-poses must be a folder of <scene_id>.json files")
    return p


@task(name="annotate-scene", retries=0)
def annotate_scene_task(scene_dir: str, models_dir: str, out_dir: str, init_poses: str | None,
                        camera_poses: str | None, cfg: AnnotateConfig, n_scenes: int) -> dict[str, Any]:
    """Annotate one scene into ``out_dir/<scene_id>``; returns a small status record."""
    out = Path(out_dir) / Path(scene_dir).name
    inputs = AnnotateInputs(Path(scene_dir), Path(models_dir), out,
                            scene_init_poses(init_poses, scene_dir, n_scenes), camera_poses=camera_poses)
    s = run_annotation(inputs, cfg)
    acc = s.get("accuracy") or {}
    return {"scene": Path(scene_dir).name, "ok": True, "reason": "", "out_dir": str(out),
            "frames_labelled": s["frames_labelled"], "frames_per_min_stages_2_7": s["frames_per_min_stages_2_7"],
            "median_add_m": acc.get("median_add_m"), "label_auc": acc.get("label_auc")}


@flow(name="batch-annotate", validate_parameters=False, task_runner=ThreadPoolTaskRunner(max_workers=2))
def _batch(scene_dirs: list[str], models_dir: str, out_dir: str, init_poses: str | None,
           camera_poses: str | None, cfg: AnnotateConfig) -> list[dict[str, Any]]:
    futures = annotate_scene_task.map(scene_dirs, unmapped(models_dir), unmapped(out_dir), unmapped(init_poses),
                                      unmapped(camera_poses), unmapped(cfg), unmapped(len(scene_dirs)))
    out = []
    for sd, fut in zip(scene_dirs, futures, strict=True):
        fut.wait()
        res = fut.result(raise_on_failure=False)
        if isinstance(res, BaseException):
            out.append({"scene": Path(sd).name, "ok": False, "reason": f"{type(res).__name__}: {res}",
                        "out_dir": str(Path(out_dir) / Path(sd).name)})
        else:
            out.append(res)
    create_table_artifact([{k: r.get(k) for k in ("scene", "ok", "reason", "frames_labelled", "median_add_m")}
                           for r in out], key="batch-annotate", description="per-scene annotation status")
    return out


def batch_annotate_flow(scene_dirs: list[str], models_dir: str, out_dir: str, init_poses: str | None = None,
                        camera_poses: str | None = None, config_path: str | None = None,
                        cfg: AnnotateConfig | None = None, dask_address: str | None = None) -> list[dict[str, Any]]:
    """Run the batch flow, on a Dask cluster at ``dask_address`` when given."""
    cfg = cfg if cfg is not None else load_config(config_path).annotate
    if not Path(models_dir).is_dir():
        raise InputError(models_dir, "models directory not found")
    fl = _batch
    if dask_address:
        from prefect_dask import DaskTaskRunner

        fl = _batch.with_options(task_runner=DaskTaskRunner(address=dask_address))
    return fl([str(s) for s in scene_dirs], str(models_dir), str(out_dir), init_poses, camera_poses, cfg)
