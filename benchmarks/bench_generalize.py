"""Generalisation matrix (issue 17, deliverable 5): annotation on simulated captures of
objects from 5 cm to 1 m, slow walks to fast head turns with dropped frames, two sensors.

Each cell is one captured stage (object x motion x sensor x seed) simulated into
``$SELFPOSE_BENCH_DIR`` (default ``outputs/bench_generalize``) and annotated through the
real pipeline (:func:`selfpose.annotate.pipeline.run_annotation`, the shipped
``AnnotateConfig`` told the sensor's depth noise as a user states it, ``annotate.depth_noise``,
its camera poses: SLAM), initial poses = ground truth perturbed by
exactly 15 deg / 2 cm (``bench_annotate._init_poses``). Objects: the shipped robot
(0.80 m), a 5 cm block, a symmetric can (continuous symmetry in models_info.json, scored
with the ADD to the ground truth's symmetric equivalent nearest the label, never below
ADD-S), a 1 m cart (``selfpose.sim.objects``) and a user mesh: a bracket PLY written
by Open3D in millimetres with a hand-made models_info.json, as a user would bring it.
Motions: ``walk`` (the shipped slow walk at 15 fps, an 80 deg arc in 100 frames: about
today's 0.8 deg of azimuth per frame) and ``fast`` (a 300 deg arc at a 3 fps cadence, 10 deg head turns
at 0.4 Hz, 10 deg jerks, 10 % of frames dropped). Sensors: ``helmet`` (320x288) and
``kinect`` (640x480, ``selfpose.sim.sensors``).

Per cell: share of visible frames labelled (visible: GT visib_fract >= 0.1), median
ADD(-S) (mm and % of diameter), share of labels under max(1 cm, 3 % of diameter), the
rejection reasons, and the targets met (>= 95 % labelled, median <= max(1 mm, 0.3 % of
diameter), >= 98 % of labels under max(1 cm, 3 %)). Cells with even seeds are the tune
split, odd seeds the report split. ``SELFPOSE_BENCH_SPLIT`` = report | tune | all
(default all), ``SELFPOSE_BENCH_CELLS`` (comma list of cell names) limits the cells,
``SELFPOSE_BENCH_CAMERA_POSES`` = slam | device overrides the config's camera poses.
Results: ``benchmarks/results/generalize.{json,md}`` and ``generalize_errors.png``
(``generalize_device.*`` when camera poses are overridden to device).
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from benchmarks.bench_annotate import _init_poses
from benchmarks.common import RESULTS_DIR, markdown, write_results
from selfpose.annotate.pipeline import AnnotateInputs, run_annotation
from selfpose.annotate.summary import label_tolerance_m
from selfpose.annotate.symmetry import model_symmetries, symmetric_add
from selfpose.config import AppearanceConfig, SelfposeConfig, StageConfig, load_config
from selfpose.geometry import rotation_angle, transform_from_list
from selfpose.io import bop
from selfpose.io.models import MM_PER_M, ObjectModel, load_models
from selfpose.io.schemas import LABELS
from selfpose.io.store import read_table
from selfpose.sim.objects import OBJECTS, bracket_mesh, write_models_folder
from selfpose.sim.sensors import sensor, with_sensor

REPO = Path(__file__).resolve().parent.parent
N_FRAMES = 100
VISIBLE_FRACTION = 0.1
MOTIONS: dict[str, dict] = {
    "walk": {"arc_deg": 80.0},
    "fast": {"arc_deg": 300.0, "capture_fps": 3.0, "head_turn_deg": 10.0, "head_turn_hz": 0.4, "jerk_deg": 10.0,
             "jerk_probability": 0.08, "drop_fraction": 0.1},
}
# (object, motion, sensor, seed): odd seeds are reported, even seeds are for tuning.
CELLS: list[tuple[str, str, str, int]] = [
    ("robot", "walk", "helmet", 1), ("robot", "fast", "helmet", 3),
    ("small", "walk", "helmet", 1), ("small", "walk", "kinect", 3),
    ("can", "walk", "helmet", 1), ("can", "fast", "kinect", 3),
    ("cart", "walk", "kinect", 1), ("cart", "fast", "helmet", 3),
    ("bracket", "walk", "helmet", 1), ("bracket", "fast", "kinect", 3),
    ("robot", "fast", "kinect", 2), ("small", "fast", "helmet", 2),
    ("can", "walk", "kinect", 2), ("bracket", "walk", "kinect", 2),
    ("small", "walk", "helmet", 2), ("cart", "walk", "kinect", 2), ("cart", "fast", "helmet", 4),
]


@dataclass(frozen=True)
class Cell:
    """One matrix cell: object, motion, sensor, seed."""

    obj: str
    motion: str
    sensor: str
    seed: int

    @property
    def name(self) -> str:
        return f"{self.obj}-{self.motion}-{self.sensor}-s{self.seed}"

    @property
    def split(self) -> str:
        return "tune" if self.seed % 2 == 0 else "report"


def write_user_models(models_dir: Path) -> Path:
    """The bracket as a user brings it: obj_000001.ply in millimetres written by Open3D,
    models_info.json by hand (diameter = largest vertex distance, bbox). Returns the folder."""
    import open3d as o3d
    from scipy.spatial.distance import pdist

    models_dir.mkdir(parents=True, exist_ok=True)
    mesh = bracket_mesh()
    mesh.scale(MM_PER_M, center=(0.0, 0.0, 0.0))
    o3d.io.write_triangle_mesh(str(models_dir / "obj_000001.ply"), mesh, write_ascii=False)
    v = np.asarray(mesh.vertices)
    lo, size = v.min(0), v.max(0) - v.min(0)
    info = {"1": {"diameter": float(pdist(v).max()), "min_x": float(lo[0]), "min_y": float(lo[1]),
                  "min_z": float(lo[2]), "size_x": float(size[0]), "size_y": float(size[1]), "size_z": float(size[2])}}
    (models_dir / "models_info.json").write_text(json.dumps(info, indent=2))
    return models_dir


def models_folder(obj: str, root: Path) -> Path:
    """A BOP models folder holding only ``obj`` (robot: the shipped one)."""
    from selfpose.sim.scene import SHIPPED_MODELS_DIR

    if obj == "robot":
        return SHIPPED_MODELS_DIR
    d = root / "models_src" / obj
    if (d / "models_info.json").is_file():
        return d
    if obj == "bracket":
        return write_user_models(d)
    return write_models_folder(d, [OBJECTS[obj]()])


def stage_config(cell: Cell) -> StageConfig:
    """The cell's captured stage: ``N_FRAMES`` frames, the motion's settings, lengths from
    the object's diameter (sizing defaults)."""
    return StageConfig(name=cell.name, n_frames=N_FRAMES, seed=cell.seed,
                       appearance=AppearanceConfig(light_intensity=0.7 + 0.2 * (cell.seed % 3)), **MOTIONS[cell.motion])


def simulate(cell: Cell, work: Path, base: SelfposeConfig) -> tuple[Path, Path, float]:
    """Simulate the cell's stage (cached by its config). Returns (scene dir, models dir, seconds)."""
    from selfpose.sim.scene import generate_stage, install_models

    cfg = with_sensor(base, cell.sensor)
    stage = stage_config(cell)
    ds = work / "cells" / cell.name
    key = json.dumps({"stage": stage.model_dump(mode="json"), "camera": cfg.sim.camera.model_dump(mode="json"),
                      "noise": cfg.sim.noise.model_dump(mode="json")}, sort_keys=True)
    sd = ds / "scenes" / cell.name
    if (sd / "scene_gt_info.json").is_file() and (ds / "key.json").is_file() and (ds / "key.json").read_text() == key:
        return sd, ds / "models", 0.0
    t0 = time.perf_counter()
    models = install_models(ds, models_folder(cell.obj, work))
    generate_stage(cfg, stage, models, ds)
    (ds / "key.json").write_text(key)
    return sd, models, time.perf_counter() - t0


def frame_motion_deg(scene_dir: Path) -> float:
    """Mean rotation (deg) between consecutive stored frames' true camera poses."""
    raw = json.loads((scene_dir / "groundtruth_camera_poses.json").read_text())
    T = [transform_from_list(raw[k]["T_world_cam"]) for k in sorted(raw, key=int)]
    a = [np.rad2deg(rotation_angle(T[i][:3, :3], T[i + 1][:3, :3])) for i in range(len(T) - 1)]
    return float(np.mean(a)) if a else 0.0


def score(labels: list[dict], scene_dir: Path, model: ObjectModel) -> dict:
    """Per-cell figures of the accepted labels against scene_gt.json (one object per scene)."""
    gt = bop.read_scene_gt(scene_dir / "scene_gt.json")
    info = bop.read_scene_gt_info(scene_dir / "scene_gt_info.json")
    visible = {f for f, v in info.items() if v and v[0].visib_fract >= VISIBLE_FRACTION}
    pts = model.sample_points(2000, seed=0)
    syms = model_symmetries(model)
    errs = []
    labelled = set()
    for lab in labels:
        if not lab["accepted"]:
            continue
        fid = int(lab["frame_id"])
        labelled.add(fid)
        # symmetric ADD (ADD to the GT's symmetric equivalent nearest the label; plain ADD without
        # symmetries): ADD-S on these 2000 samples stays ~2 mm for a can label turned about its axis
        errs.append(symmetric_add(transform_from_list(lab["T_cam_obj"]), gt[fid][0].T_cam_obj, pts, syms))
    e = np.asarray(errs)
    d = model.diameter_m
    tol = label_tolerance_m(d)
    med = float(np.median(e)) if e.size else None
    share_lab = len(labelled & visible) / len(visible) if visible else 0.0
    share_tol = float(np.mean(e < tol)) if e.size else 0.0
    return {
        "frames": len(gt), "frames_visible": len(visible), "frames_labelled": len(labelled),
        "share_labelled": share_lab, "median_err_mm": None if med is None else 1000 * med,
        "median_err_pct_diam": None if med is None else 100 * med / d,
        "p90_err_mm": float(1000 * np.percentile(e, 90)) if e.size else None,
        "share_under_tol": share_tol, "tol_mm": 1000 * tol,
        "target_median_mm": 1000 * max(0.001, 0.003 * d),
        "meets_labelled": share_lab >= 0.95,
        "meets_median": med is not None and med <= max(0.001, 0.003 * d),
        "meets_tol": e.size > 0 and share_tol >= 0.98,
        "errors_mm": [round(1000 * x, 4) for x in errs],
    }


def run_cell(cell: Cell, work: Path, base: SelfposeConfig, camera_poses: str | None = None) -> dict:
    """Simulate, annotate and score one cell (``camera_poses``: slam | device, None: the config's)."""
    sd, models_dir, sim_s = simulate(cell, work, base)
    model = next(iter(load_models(models_dir).values()))
    init = _init_poses(sd, work / "init" / f"{cell.name}.json", 100 + cell.seed)
    out = work / "runs" / (cell.name if camera_poses is None else f"{cell.name}-{camera_poses}")
    t0 = time.perf_counter()
    annotate = base.annotate.model_copy(update={"depth_noise": sensor(cell.sensor)[1]})  # as a user states their sensor's
    s = run_annotation(AnnotateInputs(sd, models_dir, out, init_poses=init, camera_poses=camera_poses), annotate)
    ann_s = time.perf_counter() - t0
    labels = read_table(Path(s["tables"]["labels"]["path"]), LABELS).to_pylist()
    rec = {"cell": cell.name, "split": cell.split, "object": cell.obj, "motion": cell.motion, "sensor": cell.sensor,
           "seed": cell.seed, "diameter_mm": 1000 * model.diameter_m, "symmetric": model.symmetric,
           "metric": "ADD over symmetries" if model.symmetric else "ADD", "camera_poses": s.get("camera_poses"),
           "mean_rot_deg_per_frame": frame_motion_deg(sd), "sim_s": sim_s, "annotate_s": ann_s,
           "frames_per_min_2_7": s["frames_per_min_stages_2_7"],
           "reject_reasons": s["label_quality"]["reject_reasons"]} | score(labels, sd, model)
    rec["meets_all"] = bool(rec["meets_labelled"] and rec["meets_median"] and rec["meets_tol"])
    return rec


def code_version() -> str:
    """``git describe --always --dirty`` of the checkout and how many tracked files differ from
    HEAD (the benchmark runs against whatever the working tree holds)."""
    import subprocess

    def git(*args: str) -> str:
        r = subprocess.run(["git", *args], cwd=REPO, capture_output=True, text=True, check=False)
        return r.stdout.strip()

    changed = [ln for ln in git("status", "--porcelain", "--untracked-files=no").splitlines() if ln]
    return f"{git('describe', '--always', '--dirty') or 'unknown'} ({len(changed)} tracked files changed)"


def selected_cells(split: str, names: Iterable[str] | None) -> list[Cell]:
    """The cells of ``split`` (report | tune | all), limited to ``names`` if given."""
    if split not in ("report", "tune", "all"):
        raise ValueError(f"SELFPOSE_BENCH_SPLIT must be report, tune or all, got {split!r}")
    cells = [Cell(*c) for c in CELLS]
    cells = [c for c in cells if split == "all" or c.split == split]
    if names:
        wanted = set(names)
        unknown = wanted - {c.name for c in cells}
        if unknown:
            raise ValueError(f"unknown cells {sorted(unknown)}; known: {[c.name for c in cells]}")
        cells = [c for c in cells if c.name in wanted]
    return cells


def plot(records: list[dict], path: Path) -> Path:
    """Box plot of per-label errors (% of diameter) per cell, report cells first, with the
    0.3 % median target and the 3 % tolerance."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    recs = sorted(records, key=lambda r: (r["split"] != "report", r["cell"]))
    data = [np.asarray(r["errors_mm"]) / r["diameter_mm"] * 100 if r["errors_mm"] else np.array([np.nan])
            for r in recs]
    fig, ax = plt.subplots(figsize=(max(6, 0.7 * len(recs) + 2), 4.5))
    ax.boxplot(data, showfliers=True, flierprops={"markersize": 2})
    ax.set_yscale("log")
    ax.axhline(0.3, color="g", ls="--", lw=1, label="median target 0.3 % (or 1 mm)")
    ax.axhline(3.0, color="r", ls="--", lw=1, label="tolerance 3 % (or 1 cm)")
    ax.set_xticks(range(1, len(recs) + 1), [f"{r['cell']}\n{r['split']}" for r in recs], rotation=60, ha="right",
                  fontsize=7)
    ax.set_ylabel("label error ADD(-S), % of diameter")
    ax.set_title("bench_generalize: per-label error per cell")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


COLUMNS = ["cell", "metric", "diameter_mm", "mean_rot_deg_per_frame", "frames", "frames_visible", "frames_labelled",
           "share_labelled", "median_err_mm", "median_err_pct_diam", "share_under_tol", "tol_mm", "meets_all",
           "reject_reasons", "annotate_s"]


def main() -> None:
    work = Path(os.environ.get("SELFPOSE_BENCH_DIR", REPO / "outputs" / "bench_generalize"))
    split = os.environ.get("SELFPOSE_BENCH_SPLIT", "all")
    names = [n for n in os.environ.get("SELFPOSE_BENCH_CELLS", "").split(",") if n]
    camera_poses = os.environ.get("SELFPOSE_BENCH_CAMERA_POSES") or None
    base = load_config()
    code = code_version()
    records = []
    for cell in selected_cells(split, names):
        rec = run_cell(cell, work, base, camera_poses) | {"code": code}
        print({k: v for k, v in rec.items() if k != "errors_mm"}, flush=True)
        records.append(rec)
    name = "generalize" if camera_poses is None else f"generalize_{camera_poses}"
    png = plot(records, RESULTS_DIR / f"{name}_errors.png") if records else None
    rep = [r for r in records if r["split"] == "report"]
    tun = [r for r in records if r["split"] == "tune"]
    md = ("## Report cells (odd seeds; nothing tuned on them)\n\n" + markdown(rep, COLUMNS)
          + "\n\n## Tune cells (even seeds)\n\n" + markdown(tun, COLUMNS)
          + f"\n\nCells: object x motion x sensor x seed, {N_FRAMES} frames each (fast: 10 % dropped), annotated "
            f"with the shipped AnnotateConfig (camera poses: {camera_poses or base.annotate.camera_poses}), initial poses 15 deg / 2 cm off. "
            "share_labelled: labelled / visible frames (GT visib_fract >= 0.1); errors ADD, for the "
            "symmetric can ADD over its symmetries (>= ADD-S); tol = max(1 cm, 3 % of diameter). Targets per cell: share_labelled >= 0.95, median "
            "<= max(1 mm, 0.3 % of diameter), share_under_tol >= 0.98 (meets_all). "
            + (f"Per-label errors: [{png.name}]({png.name}). " if png else "") + f"Code: {code}.")
    write_results(name, records, md)
    print(md)


if __name__ == "__main__":
    main()
