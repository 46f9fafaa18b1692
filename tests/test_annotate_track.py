"""track-camera on the real 7-Scenes kitchen sequence (depth-only odometry terms: RGB and
depth are not registered there)."""

from __future__ import annotations

import json

import numpy as np

from selfpose.config import AnnotateConfig
from selfpose.io import bop
from selfpose.io.schemas import CAMERA_POSES
from selfpose.io.store import read_table


def test_track_camera_on_the_kitchen(prefect_server, kitchen_scene, tmp_path):
    from selfpose.flows.track_camera import track_camera_flow

    out = tmp_path / "track"
    r = track_camera_flow(str(kitchen_scene), str(out), cfg=AnnotateConfig(odometry_method="point_to_plane"))
    assert r["n_tracked"] == r["n_frames"] == 50
    acc = r["accuracy"]
    assert acc["n_frames"] == 50
    assert acc["ate_rmse_m"] < 0.03  # the reference is KinectFusion's; plain odometry gets ~7 mm
    assert acc["rpe_trans_m"] < 0.01
    cams = bop.read_scene_camera(out)
    assert len(cams) == 50 and all(c.T_world_cam is not None for c in cams.values())
    first = min(cams)
    assert np.allclose(cams[first].T_world_cam, np.eye(4), atol=1e-9)  # the world is the first camera
    rows = read_table(r["camera_poses"]["path"], CAMERA_POSES).to_pylist()
    assert all(row["tracked"] and row["source"] == "slam" for row in rows)
    assert json.loads((out / "tracking.json").read_text())["accuracy"]["ate_rmse_m"] == acc["ate_rmse_m"]
    con = r["consistency"]  # frames 30 apart, every 10th: (0, 30), (10, 40) of the 50
    assert con["pairs"] == 2 and con["median_shift_mm"] < 15.0
    assert json.loads((out / "tracking.json").read_text())["consistency"] == con
