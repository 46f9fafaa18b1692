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
) -> None:
    """Simulate the dataset: DATASET/models, DATASET/scenes/{sim_NNNN,stageK}, DATASET/tables/frames."""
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
