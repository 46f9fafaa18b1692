"""The seven stages in order, without Prefect: the plain runner of the stage graph
(:data:`selfpose.annotate.stages.STAGES`, which the Prefect flow in ``selfpose/flows/annotate.py``
runs as one cached task per stage)."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from selfpose.annotate.protocols import BoxDetector, PosePredictor
from selfpose.annotate.records import StageRecord
from selfpose.config import AnnotateConfig
from selfpose.errors import InputError
from selfpose.io.files import atomic_write_json


@dataclass
class AnnotateInputs:
    """Everything one annotation run reads. ``init_poses``/``boxes``/``selection`` are files;
    ``detector``/``predictor`` are objects following :mod:`selfpose.annotate.protocols`."""

    scene_dir: Path
    models_dir: Path
    out_dir: Path
    init_poses: Path | None = None
    boxes: Path | None = None
    selection: Path | None = None
    camera_poses: str | None = None  # device | slam (None: the config's)
    detector: BoxDetector | None = None
    predictor: PosePredictor | None = None
    pose_checkpoint: Path | None = None  # trained 6DPoseCNN (detector.pt beside it) for stages 2-3

    def check(self) -> None:
        """InputError for inputs that cannot work (before anything is written)."""
        if not Path(self.scene_dir).is_dir():
            raise InputError(self.scene_dir, "scene directory not found")
        if not Path(self.models_dir).is_dir():
            raise InputError(self.models_dir, "models directory not found")
        for p in (self.init_poses, self.boxes, self.selection):
            if p is not None and not Path(p).is_file():
                raise InputError(p, "file not found")
        if self.camera_poses not in (None, "device", "slam"):
            raise InputError("--camera-poses", f"must be device or slam, got {self.camera_poses!r}")
        if self.pose_checkpoint is not None and not Path(self.pose_checkpoint).is_file():
            raise InputError(self.pose_checkpoint, "pose checkpoint not found")
        learned = self.pose_checkpoint is not None
        if self.init_poses is None and self.predictor is None and not learned:
            raise InputError(
                "--init-poses",
                "without initial poses stages 2-3 need a trained pose model (the champion 6DPoseCNN): "
                "pass --init-poses FILE (scene_gt.json format) or run `selfpose bootstrap` first")
        if self.init_poses is None and self.boxes is None and self.detector is None and not learned:
            raise InputError("--boxes", "without initial poses stage 2 needs a detector or a boxes file")


def store_root(out_dir: str | Path) -> Path:
    """Where a run's Parquet tables live: ``OUT_DIR/tables``."""
    return Path(out_dir) / "tables"


def run_annotation(
    inputs: AnnotateInputs, cfg: AnnotateConfig, progress: Callable[[str, float], None] | None = None
) -> dict:
    """Stages 1-7 on one scene; writes labels, tables, fused cloud and summary.json into
    ``inputs.out_dir`` and returns the summary dict."""
    # the stages' modules (Open3D, SciPy, the renderer) load here, not with AnnotateInputs
    from selfpose.annotate.modelset import prepare_models
    from selfpose.annotate.select import read_selection_file
    from selfpose.annotate.stages import STAGES, StageContext, run_stage
    from selfpose.annotate.summary import build_summary, write_timings
    from selfpose.io.bop import read_scene_gt

    inputs.check()
    t_start = time.perf_counter()
    out, st = Path(inputs.out_dir), store_root(inputs.out_dir)
    models = prepare_models(inputs.models_dir, cfg.icp_model_points, cfg.seed)
    init = read_scene_gt(inputs.init_poses) if inputs.init_poses is not None else None
    ctx = StageContext(cfg, st, out, inputs.scene_dir, inputs.boxes, inputs.selection, inputs.camera_poses,
                       {"models": lambda: models, "init_poses": lambda: init, "detector": lambda: inputs.detector,
                        "predictor": lambda: inputs.predictor,
                        "manual": lambda: read_selection_file(inputs.selection) if inputs.selection else None})
    recs: list[StageRecord] = []
    tables: dict[str, Path] = {}
    for i, stage in enumerate(STAGES):
        rec = run_stage(stage, ctx, tables)
        recs.append(rec)
        tables |= {name: ref.path for name, ref in rec.tables.items()}
        if progress is not None:
            progress(stage.name, (i + 1) / len(STAGES))
    by_stage = {r.stage: r for r in recs}
    timings = write_timings(st, recs)
    summary = build_summary(recs, tables["labels"], inputs.scene_dir, models,
                            {"tables": {k: v.to_json() for r in recs for k, v in r.tables.items()}
                             | {"timings": timings.to_json()},
                             "wall_seconds": round(time.perf_counter() - t_start, 3),
                             "camera_poses": by_stage["camera_poses"].extra.get("source"),
                             "scene_dir": str(Path(inputs.scene_dir).resolve()),
                             "models_dir": str(Path(inputs.models_dir).resolve())})
    atomic_write_json(out / "summary.json", summary)
    return summary
