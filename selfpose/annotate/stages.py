"""The annotation module's stage graph, declared once (docs/architecture.md §1).

:data:`STAGES` is the seven stages (the paper's Table 2 rows; stage 6 as 6a camera poses
and 6b fusion) in the order they run, each a :class:`Stage`: its record name, its Prefect
task's name, the function that runs it, the tables it reads and writes, and the run
settings it reads. The plain runner (:func:`selfpose.annotate.pipeline.run_annotation`)
and the Prefect flow (:mod:`selfpose.flows.annotate`, one cached task per stage built in
:mod:`selfpose.tasks.annotate`) both execute this tuple.

A stage function takes a :class:`StageContext` (the config, where tables and outputs go,
the run's settings and lazily built resources: prepared models, initial poses, learned
detector and predictor) and its input tables' Parquet paths by table name, and returns
the stage's :class:`~selfpose.annotate.records.StageRecord`. The stage modules (Open3D,
SciPy, the renderer) are imported inside the functions: a stage that does not run never
loads them.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from selfpose.annotate.records import StageRecord
from selfpose.config import AnnotateConfig

if TYPE_CHECKING:
    from selfpose.annotate.modelset import PreparedModel
    from selfpose.annotate.protocols import BoxDetector, PosePredictor
    from selfpose.io.bop import GtInstance

SETTINGS = ("scene_dir", "out_dir", "models_dir", "boxes_file", "init_poses_file", "selection_file",
            "pose_checkpoint", "detector_checkpoint", "source")
"""The run settings a stage may read (:attr:`Stage.settings`): folders and files by path,
``source`` where stage 6a gets camera poses (device | slam)."""


@dataclass
class StageContext:
    """What a stage function reads besides its input tables.

    ``store_root``: where the Parquet tables go; ``out_dir``: where the BOP labels and the
    fused cloud go; ``scene_dir``: the BOP scene; ``boxes_file``/``selection_file``: stage 2's
    boxes and stage 4's (and 7's) manual override, or None; ``source``: device | slam (None:
    the config's). ``resources``: zero-argument factories of ``models`` ({obj_id:
    PreparedModel}), ``init_poses`` ({frame_id: [GtInstance]} or None), ``detector``,
    ``predictor`` and ``manual`` (the parsed override file or None), each called at most
    once, when a stage first asks for it."""

    cfg: AnnotateConfig
    store_root: Path
    out_dir: Path | None = None
    scene_dir: Path | None = None
    boxes_file: Path | None = None
    selection_file: Path | None = None
    source: str | None = None
    resources: Mapping[str, Callable[[], Any]] = field(default_factory=dict)
    _made: dict[str, Any] = field(default_factory=dict, repr=False)

    def resource(self, name: str) -> Any:
        """The resource ``name`` (None when the run has no factory for it), made once."""
        if name not in self._made:
            make = self.resources.get(name)
            self._made[name] = make() if make is not None else None
        return self._made[name]

    @property
    def models(self) -> Mapping[int, PreparedModel]:
        return self.resource("models")

    @property
    def init_poses(self) -> Mapping[int, list[GtInstance]] | None:
        return self.resource("init_poses")

    @property
    def detector(self) -> BoxDetector | None:
        return self.resource("detector")

    @property
    def predictor(self) -> PosePredictor | None:
        return self.resource("predictor")

    @property
    def manual(self) -> Mapping[int, bool | dict[int, bool]] | None:
        return self.resource("manual")


StageFn = Callable[[StageContext, Mapping[str, Path]], StageRecord]


@dataclass(frozen=True)
class Stage:
    """One stage of the graph. ``name``: its record's ``stage`` (and the summary's);
    ``task_name``: its Prefect task (``annotate-N-...``); ``fn``: runs it; ``inputs``/
    ``outputs``: the tables it reads/writes, by name (an input is an output of an earlier
    stage); ``settings``: the run settings (:data:`SETTINGS`) it reads, which with its
    input tables, the config and the code make its cache key; ``optional``: input tables it
    uses when a run has them (camera tracking alone runs no detection)."""

    name: str
    task_name: str
    fn: StageFn
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]
    settings: tuple[str, ...] = ()
    doc: str = ""
    optional: tuple[str, ...] = ()


def collect(ctx: StageContext, t: Mapping[str, Path]) -> StageRecord:
    from selfpose.annotate.collect import run_collect

    return run_collect(ctx.scene_dir, ctx.store_root, ctx.cfg)


def detect_boxes(ctx: StageContext, t: Mapping[str, Path]) -> StageRecord:
    from selfpose.annotate.boxes import run_boxes

    return run_boxes(t["frames"], ctx.store_root, ctx.cfg, ctx.models, boxes_file=ctx.boxes_file,
                     init_poses=ctx.init_poses, detector=ctx.detector)


def initial_pose(ctx: StageContext, t: Mapping[str, Path]) -> StageRecord:
    from selfpose.annotate.initial_pose import run_initial_pose

    return run_initial_pose(t["frames"], t["detections"], ctx.store_root, ctx.cfg, ctx.models,
                            init_poses=ctx.init_poses, predictor=ctx.predictor)


def select(ctx: StageContext, t: Mapping[str, Path]) -> StageRecord:
    from selfpose.annotate.select import run_select

    return run_select(t["frames"], t["predictions"], ctx.store_root, ctx.cfg, ctx.models, ctx.selection_file)


def local_icp(ctx: StageContext, t: Mapping[str, Path]) -> StageRecord:
    from selfpose.annotate.icp import run_local_icp

    return run_local_icp(t["frames"], t["predictions"], t["selection"], ctx.store_root, ctx.cfg, ctx.models)


def camera_poses(ctx: StageContext, t: Mapping[str, Path]) -> StageRecord:
    from selfpose.annotate.slam import run_camera_poses

    return run_camera_poses(t["frames"], ctx.store_root, ctx.cfg, ctx.source, detections_path=t.get("detections"))


def fusion(ctx: StageContext, t: Mapping[str, Path]) -> StageRecord:
    from selfpose.annotate.fusion import run_fusion

    return run_fusion(t["frames"], t["predictions"], t["local_icp"], t["camera_poses"], ctx.store_root,
                      ctx.out_dir, ctx.cfg, ctx.models)


def labels(ctx: StageContext, t: Mapping[str, Path]) -> StageRecord:
    from selfpose.annotate.labels import run_labels

    return run_labels(t["frames"], t["camera_poses_refined"], t["global_pose"], t["local_icp"], ctx.store_root,
                      ctx.out_dir, ctx.cfg, ctx.models, ctx.manual)


LEARNED = ("models_dir", "pose_checkpoint", "detector_checkpoint")

STAGES: tuple[Stage, ...] = (
    Stage("collect", "annotate-1-collect", collect, (), ("frames",), ("scene_dir",),
          "Stage 1: frames table of the scene."),
    Stage("detect_boxes", "annotate-2-boxes", detect_boxes, ("frames",), ("detections",),
          ("boxes_file", "init_poses_file", *LEARNED),
          "Stage 2: detections from a boxes file, the trained detector or the initial poses."),
    Stage("initial_pose", "annotate-3-initial-pose", initial_pose, ("frames", "detections"), ("predictions",),
          ("init_poses_file", *LEARNED),
          "Stage 3: initial poses and masks (given, or from the trained 6DPoseCNN)."),
    Stage("select", "annotate-4-select", select, ("frames", "predictions"), ("selection",),
          ("selection_file", "models_dir"),
          "Stage 4: automatic selection with the manual override."),
    Stage("local_icp", "annotate-5-local-icp", local_icp, ("frames", "predictions", "selection"), ("local_icp",),
          ("models_dir",), "Stage 5: local ICP (Eq. 1)."),
    Stage("camera_poses", "annotate-6a-camera-poses", camera_poses, ("frames",), ("camera_poses",), ("source",),
          "Stage 6a: camera poses (device or SLAM, its steps checked against the detections where the run has them), "
          "refined against the scene map.", optional=("detections",)),
    Stage("fusion", "annotate-6b-fusion", fusion, ("frames", "predictions", "local_icp", "camera_poses"),
          ("fused_cloud", "global_pose", "camera_poses_refined"), ("out_dir", "models_dir"),
          "Stage 6b: fused cloud and global pose (Eq. 2)."),
    Stage("labels", "annotate-7-labels", labels, ("frames", "camera_poses_refined", "global_pose", "local_icp"),
          ("labels",), ("out_dir", "models_dir", "selection_file"),
          "Stage 7: per-view labels (Eq. 3) and the BOP label files; the manual selection file's "
          "``false`` entries withhold their labels."),
)


def check_graph(stages: tuple[Stage, ...] = STAGES) -> None:
    """ValueError unless every stage's inputs are outputs of earlier stages, no table is
    written twice, names are unique and settings are known."""
    written: set[str] = set()
    for s in stages:
        if missing := [t for t in (*s.inputs, *s.optional) if t not in written]:
            raise ValueError(f"stage {s.name} reads {missing} before any stage writes them")
        if twice := written & set(s.outputs):
            raise ValueError(f"stage {s.name} writes {sorted(twice)} again")
        if unknown := set(s.settings) - set(SETTINGS):
            raise ValueError(f"stage {s.name} reads unknown settings {sorted(unknown)}")
        written |= set(s.outputs)
    if len({s.name for s in stages}) != len(stages) or len({s.task_name for s in stages}) != len(stages):
        raise ValueError("stage names and task names must be unique")


def run_stage(stage: Stage, ctx: StageContext, tables: Mapping[str, str | Path]) -> StageRecord:
    """Run ``stage`` on the input tables it names (``tables``: table name -> Parquet path,
    more may be given); ValueError when it does not write exactly its declared outputs."""
    given = [*stage.inputs, *(name for name in stage.optional if tables.get(name))]
    rec = stage.fn(ctx, {name: Path(tables[name]) for name in given})
    if set(rec.tables) != set(stage.outputs):
        raise ValueError(f"stage {stage.name} wrote {sorted(rec.tables)}, declared {sorted(stage.outputs)}")
    return rec


STAGE_BY_NAME: dict[str, Stage] = {s.name: s for s in STAGES}
