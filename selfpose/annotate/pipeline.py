"""The seven stages in order, without Prefect (the Prefect flow in ``selfpose/flows/annotate.py``
calls the same ``run_*`` functions one task each)."""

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
    from selfpose.annotate.boxes import run_boxes
    from selfpose.annotate.collect import run_collect
    from selfpose.annotate.fusion import run_fusion
    from selfpose.annotate.icp import run_local_icp
    from selfpose.annotate.initial_pose import run_initial_pose
    from selfpose.annotate.labels import run_labels
    from selfpose.annotate.modelset import prepare_models
    from selfpose.annotate.select import read_selection_file, run_select
    from selfpose.annotate.slam import run_camera_poses
    from selfpose.annotate.summary import build_summary, write_timings
    from selfpose.io.bop import read_scene_gt

    inputs.check()
    t_start = time.perf_counter()
    out, st = Path(inputs.out_dir), store_root(inputs.out_dir)
    models = prepare_models(inputs.models_dir, cfg.icp_model_points, cfg.seed)
    init = read_scene_gt(inputs.init_poses) if inputs.init_poses is not None else None
    recs: list[StageRecord] = []

    def step(name: str, frac: float, rec: StageRecord) -> StageRecord:
        recs.append(rec)
        if progress is not None:
            progress(name, frac)
        return rec

    r1 = step("collect", 1 / 8, run_collect(inputs.scene_dir, st, cfg))
    frames = r1.ref("frames").path
    r2 = step("detect_boxes", 2 / 8, run_boxes(frames, st, cfg, models, boxes_file=inputs.boxes,
                                                init_poses=init, detector=inputs.detector))
    r3 = step("initial_pose", 3 / 8, run_initial_pose(frames, r2.ref("detections").path, st, cfg, models,
                                                       init_poses=init, predictor=inputs.predictor))
    preds = r3.ref("predictions").path
    r4 = step("select", 4 / 8, run_select(preds, st, cfg, inputs.selection))
    r5 = step("local_icp", 5 / 8, run_local_icp(frames, preds, r4.ref("selection").path, st, cfg, models))
    r6a = step("camera_poses", 6 / 8, run_camera_poses(frames, st, cfg, inputs.camera_poses))
    r6b = step("fusion", 7 / 8, run_fusion(frames, preds, r5.ref("local_icp").path,
                                            r6a.ref("camera_poses").path, st, out, cfg, models))
    r7 = step("labels", 1.0, run_labels(frames, r6b.ref("camera_poses_refined").path, r6b.ref("global_pose").path,
                                         r5.ref("local_icp").path, st, out, cfg, models,
                                         read_selection_file(inputs.selection) if inputs.selection else None))
    timings = write_timings(st, recs)
    summary = build_summary(recs, r7.ref("labels").path, inputs.scene_dir, models,
                            {"tables": {k: v.to_json() for r in recs for k, v in r.tables.items()}
                             | {"timings": timings.to_json()},
                             "wall_seconds": round(time.perf_counter() - t_start, 3),
                             "camera_poses": r6a.extra.get("source"),
                             "scene_dir": str(Path(inputs.scene_dir).resolve()),
                             "models_dir": str(Path(inputs.models_dir).resolve())})
    atomic_write_json(out / "summary.json", summary)
    return summary
