"""``selfpose synth``: write the physics-simulated RGB-D dataset (BOP scenes + frames table)."""

from __future__ import annotations

import time
from pathlib import Path

import typer

from selfpose.cli.app import app
from selfpose.config import load_config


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
        None, "--backgrounds", help="real RGB-D capture (BOP scene with camera poses, or a raw 7-Scenes folder): "
        "the stages (sim.composite.stages) are composited into its frames instead of simulated"
    ),
) -> None:
    """Simulate the dataset: DATASET/models, DATASET/scenes/{sim_NNNN,stageK}, DATASET/tables/frames.

    With --backgrounds, the stages are the capture's frames with the models rendered into
    them on a real surface (sim.composite; models scaled by sim.composite.object_scale)."""
    if backgrounds is not None:
        return _composite(out, config, models, stages, train, contact_sheet_path, progress, backgrounds)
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
               contact_sheet_path: Path | None, progress: bool, backgrounds: Path) -> None:
    """``synth --backgrounds``: training scenes simulated, stages composited into the capture."""
    from threadpoolctl import threadpool_limits

    from selfpose.io.files import atomic_write_bytes
    from selfpose.sim.backgrounds import open_sequence
    from selfpose.sim.composite import composite_contact_sheet, generate_composite_dataset

    cfg = load_config(config)
    open_sequence(backgrounds)  # validate the capture before anything is generated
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
