"""``selfpose synth``: write the physics-simulated RGB-D dataset (BOP scenes + frames table)."""

from __future__ import annotations

import time
from pathlib import Path
from typing import TYPE_CHECKING

import typer

from selfpose.cli.app import app
from selfpose.config import load_config
from selfpose.errors import InputError

if TYPE_CHECKING:
    from selfpose.sim.backgrounds import RealSequence


@app.command()
def synth(
    out: Path = typer.Option(..., "--out", help="dataset folder to write (DATASET)"),
    config: Path | None = typer.Option(None, "--config", help="YAML config (default configs/default.yaml)"),
    models: Path | None = typer.Option(
        None, "--models", help="BOP models folder (mm); default: the shipped SCOUT-MINI-like robot"
    ),
    stages: bool = typer.Option(True, "--stages/--no-stages", help="write the captured stages"),
    train: bool = typer.Option(True, "--train/--no-train", help="write the physics training scenes"),
    contact_sheet_path: Path | None = typer.Option(
        None, "--contact-sheet", help="also write the contact sheet PNG here (always DATASET/contact_sheet.png)"
    ),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="show progress bars"),
    backgrounds: Path | None = typer.Option(
        None, "--backgrounds", help="real RGB-D capture with camera poses (a BOP scene, or any capture selfpose "
        "import reads): the stages (sim.composite.stages) are composited into its frames instead of simulated"
    ),
    fmt: str = typer.Option("auto", "--format", help="--backgrounds format: auto|bop|7scenes|tum|realsense-bag|"
                            "azure-mkv|folder (as selfpose import, plus bop)"),
    k: str | None = typer.Option(None, "--K", help="--backgrounds depth camera intrinsics fx,fy,cx,cy (pixels)"),
    intrinsics: Path | None = typer.Option(None, "--intrinsics", help="--backgrounds intrinsics file (as selfpose import)"),
    depth_scale_mm: float | None = typer.Option(
        None, "--depth-scale-mm", help="--backgrounds millimetres per depth unit (TUM default 0.2, folder default 1)"),
    tolerance_ms: float = typer.Option(20.0, "--tolerance-ms", help="--backgrounds TUM: largest colour/depth/pose "
                                       "time difference"),
) -> None:
    """Simulate the dataset: DATASET/models, DATASET/scenes/{sim_NNNN,stageK}, DATASET/tables/frames.

    With --backgrounds, the stages are the capture's frames with the models rendered into
    them on a real surface (sim.composite; models scaled by sim.composite.object_scale).
    Capture frames without a camera pose are left out (listed in each stage's
    composite.json). --format, --K, --intrinsics, --depth-scale-mm and --tolerance-ms read
    the capture as selfpose import does."""
    if backgrounds is not None:
        from selfpose.capture.calib import user_k
        from selfpose.sim.backgrounds import open_sequence

        if depth_scale_mm is not None and not depth_scale_mm > 0:
            raise InputError("--depth-scale-mm", f"must be > 0, got {depth_scale_mm}")
        if not tolerance_ms > 0:
            raise InputError("--tolerance-ms", f"must be > 0, got {tolerance_ms}")
        # opened (and so validated) before anything is generated
        seq = open_sequence(backgrounds, fmt, user_k(k, intrinsics),
                            depth_scale_m=depth_scale_mm / 1000.0 if depth_scale_mm is not None else None,
                            tolerance_s=tolerance_ms / 1000.0)
        return _composite(out, config, models, stages, train, contact_sheet_path, progress, seq)
    given = [o for o, v in (("--format", fmt != "auto"), ("--K", k is not None), ("--intrinsics", intrinsics is not None),
                            ("--depth-scale-mm", depth_scale_mm is not None), ("--tolerance-ms", tolerance_ms != 20.0))
             if v]
    if given:
        raise InputError(given[0], "reads the --backgrounds capture; give --backgrounds too")
    from threadpoolctl import threadpool_limits

    from selfpose.io.files import atomic_write_bytes
    from selfpose.sim import contact_sheet
    from selfpose.sim.scene import generate_dataset, install_models

    cfg = load_config(config)
    install_models(out, models)  # validate the models before anything is generated
    t0 = time.perf_counter()
    with threadpool_limits(1, "blas"):  # BLAS threads only fight the ray caster here
        ref = generate_dataset(cfg, out, out / "models", train=train, stages=stages, show_progress=progress)
    seconds = time.perf_counter() - t0
    import pyarrow.parquet as pq

    frames = pq.read_table(ref.path)
    scene_ids = sorted(set(frames.column("scene_id").to_pylist()))
    if scene_ids:
        dirs = [out / "scenes" / s for s in scene_ids]
        # A few frames: two training scenes and two stages, one frame each.
        picked = [d for d in dirs if d.name.startswith("sim_")][:2] + [d for d in dirs if not d.name.startswith("sim_")][:2]
        contact_sheet(picked, out / "contact_sheet.png", 1 if len(picked) > 2 else 2)
        if contact_sheet_path is not None:
            atomic_write_bytes(contact_sheet_path, (out / "contact_sheet.png").read_bytes())
    typer.echo(
        f"wrote {frames.num_rows} frames in {len(scene_ids)} scenes to {out} "
        f"({seconds:.1f} s, {frames.num_rows / max(seconds, 1e-9):.1f} frames/s); frames table {ref.path}"
    )


def _composite(out: Path, config: Path | None, models: Path | None, stages: bool, train: bool,
               contact_sheet_path: Path | None, progress: bool, backgrounds: RealSequence) -> None:
    """``synth --backgrounds``: training scenes simulated, stages composited into the capture."""
    from threadpoolctl import threadpool_limits

    from selfpose.io.files import atomic_write_bytes
    from selfpose.sim.composite import composite_contact_sheet, generate_composite_dataset

    cfg = load_config(config)
    if backgrounds.skipped:
        s = backgrounds.skipped[0]
        typer.echo(f"backgrounds: {len(backgrounds.frame_ids)} frames with camera poses; {len(backgrounds.skipped)} "
                   f"left out (first: {s['frame']}: {s['reason']})")
    if not stages:
        cfg = cfg.model_copy(update={"sim": cfg.sim.model_copy(
            update={"composite": cfg.sim.composite.model_copy(update={"stages": []})})})
    t0 = time.perf_counter()
    with threadpool_limits(1, "blas"):
        ref = generate_composite_dataset(cfg, out, backgrounds, models, train=train, show_progress=progress)
    seconds = time.perf_counter() - t0
    import pyarrow.parquet as pq

    frames = pq.read_table(ref.path)
    dirs = [out / "scenes" / st.name for st in cfg.sim.composite.stages]
    if dirs:
        composite_contact_sheet(dirs, out / "contact_sheet.png")
        if contact_sheet_path is not None:
            atomic_write_bytes(contact_sheet_path, (out / "contact_sheet.png").read_bytes())
    typer.echo(f"wrote {frames.num_rows} frames ({len(dirs)} composited stages) to {out} in {seconds:.1f} s; "
               f"frames table {ref.path}")
