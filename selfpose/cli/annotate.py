"""``selfpose annotate``, ``selfpose track-camera`` and ``selfpose batch-annotate``
(docs/architecture.md §5): the annotation module as Prefect flow runs."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import typer

from selfpose.cli.app import app
from selfpose.errors import InputError


def _precheck(scene_dir: Path) -> None:
    """Fail fast (one line, exit 2) on a missing scene or an unreadable scene_camera.json."""
    from selfpose.io.bop import read_scene_camera

    if not scene_dir.is_dir():
        raise InputError(scene_dir, "scene directory not found")
    read_scene_camera(scene_dir)


def _config(config: Path | None):
    from selfpose.config import load_config

    return load_config(config).annotate


@app.command()
def annotate(
    scene_dir: Path = typer.Argument(..., help="BOP scene folder (rgb/, depth/, scene_camera.json)"),
    models: Path = typer.Option(..., "--models", help="BOP models folder (obj_NNNNNN.ply, models_info.json)"),
    out: Path = typer.Option(..., "--out", help="output folder for labels, tables, fused cloud, summary.json"),
    init_poses: Path | None = typer.Option(None, "--init-poses", help="initial poses, scene_gt.json format"),
    boxes: Path | None = typer.Option(None, "--boxes", help="manual boxes {frame_id: [{obj_id, bbox}]}"),
    selection: Path | None = typer.Option(None, "--selection", help="manual selection override file"),
    camera_poses: str | None = typer.Option(None, "--camera-poses", help="device | slam (default: config, slam)"),
    config: Path | None = typer.Option(None, "--config", help="YAML config (default configs/default.yaml)"),
    refresh: bool = typer.Option(False, "--refresh", help="ignore cached stage results"),
    checkpoint: Path | None = typer.Option(None, "--checkpoint",
                                           help="trained pose.pt (detector.pt beside it) instead of the registry's"),
    alias: str = typer.Option("champion", "--alias", help="registry alias of the models used without --init-poses"),
) -> None:
    """Stages 1-7 on one scene: BOP labels, Parquet tables, fused cloud and summary.json in OUT.

    Without --init-poses, stages 2-3 use the trained detector and 6DPoseCNN: --checkpoint,
    or the ALIAS (champion) versions registered in MLflow for these objects."""
    from selfpose.annotate.pipeline import AnnotateInputs

    cfg = _config(config)
    _precheck(scene_dir)
    detector_checkpoint = None
    if init_poses is None and checkpoint is None:
        from selfpose.cli.services import ensure_mlflow
        from selfpose.io.models import load_models_info
        from selfpose.selflearn.champion import fetch_models

        ensure_mlflow()

        got = fetch_models(sorted(load_models_info(models)), alias, out / "models_used")
        checkpoint, detector_checkpoint = Path(got["pose_checkpoint"]), got["detector_checkpoint"]
    elif checkpoint is not None and (checkpoint.parent / "detector.pt").is_file():
        detector_checkpoint = str(checkpoint.parent / "detector.pt")
    AnnotateInputs(scene_dir, models, out, init_poses, boxes, selection, camera_poses,
                   pose_checkpoint=checkpoint if init_poses is None else None).check()
    from selfpose.annotate.summary import summary_markdown
    from selfpose.cli.services import ensure_prefect
    from selfpose.flows.annotate import annotate_flow

    ensure_prefect()
    s = annotate_flow(str(scene_dir), str(models), str(out), str(init_poses) if init_poses else None,
                      str(boxes) if boxes else None, str(selection) if selection else None, camera_poses,
                      cfg=cfg, refresh_cache=refresh,
                      pose_checkpoint=str(checkpoint) if checkpoint and init_poses is None else None,
                      detector_checkpoint=detector_checkpoint)
    typer.echo(summary_markdown(s))
    typer.echo(f"wrote {out / 'summary.json'}")


@app.command("track-camera")
def track_camera(
    scene_dir: Path = typer.Argument(..., help="BOP scene folder"),
    out: Path = typer.Option(..., "--out", help="output folder (camera_poses table, scene_camera.json)"),
    camera_poses: str = typer.Option("slam", "--camera-poses", help="slam | device (device: refine the device poses)"),
    config: Path | None = typer.Option(None, "--config", help="YAML config"),
) -> None:
    """SLAM alone: the camera trajectory as Parquet and scene_camera.json (cam_R_w2c/cam_t_w2c)."""
    cfg = _config(config)
    if camera_poses not in ("slam", "device"):
        raise InputError("--camera-poses", f"must be slam or device, got {camera_poses!r}")
    _precheck(scene_dir)
    from selfpose.cli.services import ensure_prefect
    from selfpose.flows.track_camera import track_camera_flow

    ensure_prefect()
    r = track_camera_flow(str(scene_dir), str(out), cfg=cfg, source=camera_poses)
    msg = f"tracked {r['n_tracked']}/{r['n_frames']} frames in {r['seconds']} s"
    if r["accuracy"]:
        a = r["accuracy"]
        msg += f"; ATE RMSE {a['ate_rmse_m'] * 1000:.1f} mm, RPE {a['rpe_trans_m'] * 1000:.1f} mm/{a['rpe_rot_deg']:.2f} deg"
    if r["consistency"]["pairs"]:
        msg += f"; pairwise ICP moves it {r['consistency']['median_shift_mm']:.1f} mm (median)"
    typer.echo(msg + f"; wrote {out / 'scene_camera.json'}")


@app.command("batch-annotate")
def batch_annotate(
    scene_dirs: list[Path] = typer.Argument(..., help="BOP scene folders"),
    models: Path = typer.Option(..., "--models", help="BOP models folder"),
    out: Path = typer.Option(..., "--out", help="output folder: one OUT/<scene_id> per scene"),
    init_poses: Path | None = typer.Option(None, "--init-poses",
                                           help="folder of <scene_id>.json initial poses (a file for one scene)"),
    camera_poses: str | None = typer.Option(None, "--camera-poses", help="device | slam"),
    dask_address: str | None = typer.Option(None, "--dask-address", help="Dask scheduler address (tcp://host:port)"),
    config: Path | None = typer.Option(None, "--config", help="YAML config"),
) -> None:
    """Annotate many scenes in one flow run; a failing scene fails alone (exit 1 if any failed)."""
    cfg = _config(config)
    if not models.is_dir():
        raise InputError(models, "models directory not found")
    from selfpose.cli.services import ensure_prefect
    from selfpose.flows.batch_annotate import batch_annotate_flow

    ensure_prefect()
    res = batch_annotate_flow([str(s) for s in scene_dirs], str(models), str(out),
                              str(init_poses) if init_poses else None, camera_poses, cfg=cfg,
                              dask_address=dask_address)
    for r in res:
        typer.echo(json.dumps(r))
    failed = [r for r in res if not r["ok"]]
    if failed:
        print(f"selfpose: {len(failed)} of {len(res)} scenes failed", file=sys.stderr)
        raise typer.Exit(1)
