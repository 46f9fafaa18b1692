"""``selfpose train`` and ``selfpose evaluate``: the detector and the pose models."""

from __future__ import annotations

from pathlib import Path

import typer

from selfpose.cli.app import app
from selfpose.config import load_config
from selfpose.errors import InputError


def _scenes(dataset: Path, scenes: list[str] | None, default_prefix: str | None) -> list[str]:
    from selfpose.pose.data import list_scenes

    have = list_scenes(dataset)
    if scenes:
        wanted = [s for arg in scenes for s in arg.split(",") if s]
        missing = [s for s in wanted if s not in have]
        if missing:
            raise InputError(dataset / "scenes", f"no scene(s) {missing}; have {have}")
        return wanted
    picked = [s for s in have if default_prefix is None or s.startswith(default_prefix)]
    if not picked:
        raise InputError(dataset / "scenes", f"no scenes starting with {default_prefix!r}; have {have}")
    return picked


@app.command()
def train(
    dataset: Path = typer.Option(..., "--dataset", help="BOP dataset folder (DATASET with models/ and scenes/)"),
    out: Path = typer.Option(..., "--out", help="folder for pose.pt, detector.pt, history.json, loss_curve.png"),
    config: Path | None = typer.Option(None, "--config", help="YAML config (default configs/default.yaml)"),
    scenes: list[str] | None = typer.Option(None, "--scenes", help="training scenes (default: all sim_*)"),
    val_scenes: list[str] | None = typer.Option(None, "--val-scenes", help="validation scenes (default: a split)"),
    baseline: bool = typer.Option(False, "--baseline", help="train the DenseFusion-style baseline instead"),
    detector: bool = typer.Option(True, "--detector/--no-detector", help="also train the detector"),
    init: Path | None = typer.Option(None, "--init", help="start from this pose checkpoint (fine-tuning)"),
    resume: bool = typer.Option(True, "--resume/--no-resume", help="resume from OUT's last checkpoints"),
) -> None:
    """Train the detector and 6DPoseCNN (prediction, then refinement) on BOP scenes with GT."""
    from selfpose.pose.train import EpochReport, train_from_dataset

    cfg = load_config(config)
    sc = _scenes(dataset, scenes, "sim_")
    vs = _scenes(dataset, val_scenes, None) if val_scenes else None

    def show(r: EpochReport) -> None:
        m = " ".join(f"{k}={v:.4g}" for k, v in r.metrics.items())
        typer.echo(f"{r.model} {r.stage} epoch {r.epoch}: loss {r.train_loss:.4g} {m} "
                   f"({r.seconds:.1f} s, {r.samples_per_s:.1f} samples/s)")

    res = train_from_dataset(dataset, sc, out, cfg, baseline=baseline, detector=detector, callback=show,
                             init_checkpoint=init, val_scenes=vs, resume=resume)
    typer.echo(f"trained on {res.n_train_frames} frames ({res.n_val_frames} val) of {sc} in {res.seconds:.1f} s: "
               f"{res.pose_checkpoint}" + (f", {res.detector_checkpoint}" if res.detector_checkpoint else ""))


@app.command()
def evaluate(
    checkpoint: Path = typer.Option(..., "--checkpoint", help="pose.pt (detector.pt beside it is used) or its folder"),
    dataset: Path = typer.Option(..., "--dataset", help="BOP dataset folder with GT"),
    scenes: list[str] | None = typer.Option(None, "--scenes", help="test scenes (default: all non-sim scenes)"),
    out: Path = typer.Option(..., "--out", help="folder for metrics.json, accuracy_curve.png, loss_curve.png"),
    detector: Path | None = typer.Option(None, "--detector", help="detector checkpoint (default: beside CKPT)"),
    gt_boxes: bool = typer.Option(False, "--gt-boxes", help="crop with GT visible boxes instead of the detector"),
    max_frames: int | None = typer.Option(None, "--max-frames", help="frames per scene (evenly spread)"),
) -> None:
    """ADD(-S), < 2 cm, AUC (and box AP50/IoU) of a trained model on BOP scenes with GT."""
    from selfpose.pose.evaluate import evaluate_checkpoint

    sc = _scenes(dataset, scenes, None)
    if not scenes:
        sc = [s for s in sc if not s.startswith("sim_")] or sc
    s = evaluate_checkpoint(checkpoint, detector, dataset, sc, out, max_frames, use_gt_boxes=gt_boxes)
    typer.echo(f"{s['kind']} on {sc}: n={s['n']} ADD<2cm {100 * s['acc_2cm']:.1f}% AUC {s['auc']:.2f} "
               f"mean {100 * s['mean_m']:.2f} cm missed {s['missed']} -> {s['metrics_path']}")
