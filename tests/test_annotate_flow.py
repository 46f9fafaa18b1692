"""The annotate flow through a real Prefect server on a small synthetic scene: label
accuracy against ground truth, BOP outputs, caching, robustness, CLI errors."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from annotate_scene import make_scene

from selfpose.config import AnnotateConfig
from selfpose.io import bop
from selfpose.io.files import atomic_write_json
from selfpose.io.schemas import LABELS
from selfpose.io.store import read_table

CFG = AnnotateConfig(icp_model_points=8000)
REPO = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return make_scene(tmp_path_factory.mktemp("flow"), n_frames=20, arc_deg=40.0, seed=5,
                      device_drift_m=0.0005, device_drift_deg=0.02)


def _run(scene, out, **kw):
    from selfpose.flows.annotate import annotate_flow

    args = dict(init_poses=str(scene.init_poses), camera_poses="device", cfg=CFG) | kw
    return annotate_flow(str(scene.scene_dir), str(scene.models_dir), str(out), **args)


def test_flow_labels_match_ground_truth_and_rerun_hits_the_cache(prefect_server, scene, tmp_path):
    out = tmp_path / "out"
    s = _run(scene, out)
    acc = s["accuracy"]
    assert acc["n_labelled"] == 20
    assert acc["median_add_m"] < 0.004
    assert acc["share_add_below_1cm"] >= 0.95
    assert acc["mean_box_iou"] > 0.95
    assert s["cached_stages"] == []
    # BOP outputs
    gt = bop.read_scene_gt(out / "scene_gt.json")
    assert sorted(gt) == list(range(20)) and all(len(v) == 1 for v in gt.values())
    info = bop.read_scene_gt_info(out / "scene_gt_info.json")
    assert 0 < info[0][0].visib_fract <= 1
    assert bop.read_mask(out, 0, 0, visib=True).sum() == info[0][0].px_count_visib
    cams = bop.read_scene_camera(out)
    assert all(c.T_world_cam is not None for c in cams.values())
    assert (out / "fused_cloud.ply").stat().st_size > 1000
    assert json.loads((out / "summary.json").read_text())["frames_labelled"] == 20
    assert [st["stage"] for st in s["stages"]][-1] == "labels"
    # stage 6a got stage 2's boxes (its odometry checks; selfpose/annotate/anchors.py)
    assert next(st for st in s["stages"] if st["stage"] == "camera_poses")["extra"]["n_frames_with_boxes"] == 20
    # same inputs: every stage is reused
    s2 = _run(scene, out)
    assert set(s2["cached_stages"]) == {st["stage"] for st in s["stages"]}
    assert s2["accuracy"]["median_add_m"] == acc["median_add_m"]
    # a manual selection changes stage 4: stages 1-3 stay cached, 4-7 rerun
    sel = tmp_path / "sel.json"
    atomic_write_json(sel, {"3": False})
    s3 = _run(scene, out, selection=str(sel))
    assert set(s3["cached_stages"]) == {"collect", "detect_boxes", "initial_pose", "camera_poses"}
    assert s3["accuracy"]["n_labelled"] == 19  # a manual false withholds frame 3's label too (stage 7)
    assert bop.read_scene_gt(out / "scene_gt.json")[3] == []


def test_bad_frames_are_rejected_with_reasons_never_labelled_wrong(prefect_server, scene, tmp_path):
    sd = tmp_path / "scene"
    shutil.copytree(scene.scene_dir, sd)
    (sd / "depth" / "000004.png").write_bytes(b"\x89PNG garbage")
    (sd / "depth" / "000006.png").unlink()
    # frame 9: the initial pose puts the object far out of view; frame 12: its depth is a wall behind the object
    init = bop.read_scene_gt(scene.init_poses)
    T = init[9][0].T_cam_obj.copy()
    T[:3, 3] += [5.0, 0, 0]
    init[9][0].T_cam_obj = T
    ip = tmp_path / "init.json"
    bop.write_scene_gt(ip, init)
    bop.write_depth(sd, 12, np.full((144, 160), 4.0), 0.0001)
    from selfpose.flows.annotate import annotate_flow

    out = tmp_path / "out"
    s = annotate_flow(str(sd), str(scene.models_dir), str(out), init_poses=str(ip), camera_poses="device", cfg=CFG)
    labels = {r["frame_id"]: r for r in read_table(s["tables"]["labels"]["path"], LABELS).to_pylist()}
    gt_out = bop.read_scene_gt(out / "scene_gt.json")
    assert 4 not in labels and 6 not in labels and 4 not in gt_out  # rejected in stage 1
    assert s["stage_extra"]["collect"]["n_rejected"] == 2
    assert not labels[12]["accepted"] and "depth" in labels[12]["reject_reason"]
    assert gt_out[12] == []
    # frame 9 had no usable initial pose but still gets its label from the global pose (Eq. 3)
    truth = bop.read_scene_gt(scene.scene_dir / "scene_gt.json")
    for fid, insts in gt_out.items():
        for inst in insts:
            assert np.linalg.norm(inst.T_cam_obj[:3, 3] - truth[fid][0].T_cam_obj[:3, 3]) < 0.01


def _cli(*args, env=None):
    return subprocess.run([sys.executable, "-m", "selfpose.cli.app", *args], capture_output=True, text=True,
                          cwd=REPO, timeout=120, env=env)


def test_cli_corrupt_scene_file_is_one_line_and_exit_2(scene, tmp_path):
    sd = tmp_path / "scene"
    shutil.copytree(scene.scene_dir, sd)
    (sd / "scene_camera.json").write_text("[1, 2")
    r = _cli("annotate", str(sd), "--models", str(scene.models_dir), "--out", str(tmp_path / "o"),
             "--init-poses", str(scene.init_poses))
    assert r.returncode == 2
    err = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(err) == 1 and "scene_camera.json" in err[0]
    assert not (tmp_path / "o").exists()


def test_cli_without_init_poses_or_model_is_exit_2(scene, tmp_path):
    """No --init-poses and no champion in the (empty) registry: one line naming it, exit 2."""
    env = {**os.environ, "MLFLOW_TRACKING_URI": f"sqlite:///{tmp_path / 'empty.db'}"}
    r = _cli("annotate", str(scene.scene_dir), "--models", str(scene.models_dir), "--out", str(tmp_path / "o"),
             env=env)
    last = r.stderr.strip().splitlines()[-1]
    assert r.returncode == 2 and "error" in last and "champion" in last and "bootstrap" in last
