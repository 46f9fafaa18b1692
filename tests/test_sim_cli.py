"""``selfpose synth`` end to end on the tiny config, and its bad-input exits."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import open3d as o3d

from selfpose.io.bop import read_depth, read_scene_camera, read_scene_gt
from selfpose.io.files import atomic_write_json
from selfpose.io.models import models_info_entry
from selfpose.sim.robot import make_robot_model

REPO = Path(__file__).resolve().parent.parent
TINY = REPO / "configs" / "tiny.yaml"


def _synth(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "selfpose.cli.app", "synth", "--no-progress", *args],
        capture_output=True, text=True, cwd=REPO, timeout=120,
    )


def test_synth_writes_readable_bop_scene(tmp_path: Path) -> None:
    out = tmp_path / "ds"
    sheet = tmp_path / "sheet.png"
    r = _synth("--config", str(TINY), "--out", str(out), "--no-train", "--contact-sheet", str(sheet))
    assert r.returncode == 0, r.stderr
    assert sorted(p.name for p in (out / "scenes").iterdir()) == ["stage1", "stage2"]
    sd = out / "scenes" / "stage2"
    cams, gt = read_scene_camera(sd), read_scene_gt(sd / "scene_gt.json")
    assert len(cams) == len(gt) == 12
    d = read_depth(sd, 5, cams[5].depth_scale_m)
    assert d.shape == (144, 160) and 0.3 < d[d > 0].mean() < 4.5
    assert sheet.is_file() and (out / "contact_sheet.png").is_file()
    assert len(list((out / "tables" / "frames").glob("*.parquet"))) == 1


def _one_line_exit_2(r: subprocess.CompletedProcess, *words: str) -> None:
    assert r.returncode == 2, (r.returncode, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    for w in words:
        assert w in lines[0], lines[0]


def test_missing_model_file(tmp_path: Path) -> None:
    models = tmp_path / "models"
    atomic_write_json(models / "models_info.json", {"1": models_info_entry(make_robot_model())})
    r = _synth("--config", str(TINY), "--out", str(tmp_path / "ds"), "--models", str(models))
    _one_line_exit_2(r, "obj_000001.ply", "not found")
    assert not (tmp_path / "ds" / "scenes").exists()


def test_ply_in_metres(tmp_path: Path) -> None:
    m = make_robot_model()
    models = tmp_path / "models"
    models.mkdir()
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(m.vertices), o3d.utility.Vector3iVector(m.faces))
    o3d.io.write_triangle_mesh(str(models / "obj_000001.ply"), mesh)
    atomic_write_json(models / "models_info.json", {"1": models_info_entry(m)})
    r = _synth("--config", str(TINY), "--out", str(tmp_path / "ds"), "--models", str(models))
    _one_line_exit_2(r, "obj_000001.ply", "metres")


def test_malformed_config(tmp_path: Path) -> None:
    cfg = tmp_path / "bad.yaml"
    cfg.write_text("sim:\n  physics_stepz: 3\n")
    r = _synth("--config", str(cfg), "--out", str(tmp_path / "ds"))
    _one_line_exit_2(r, "bad.yaml", "physics_stepz")
