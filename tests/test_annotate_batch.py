"""batch-annotate on a distributed LocalCluster: scenes mapped over tasks, a failing scene
fails alone with its reason."""

from __future__ import annotations

import shutil

import pytest
from annotate_scene import make_scene

from selfpose.config import AnnotateConfig

LABELLED_AT_LEAST = 8  # of the scene's 8 frames


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    root = tmp_path_factory.mktemp("batch")
    s = make_scene(root, n_frames=8, arc_deg=15.0, seed=7, scene_name="good")
    bad = root / "scenes" / "broken"
    shutil.copytree(s.scene_dir, bad)
    (bad / "scene_camera.json").write_text("{")
    init = root / "init"
    init.mkdir()
    shutil.copy(s.init_poses, init / "good.json")
    shutil.copy(s.init_poses, init / "broken.json")
    return s, bad, init


def test_batch_on_a_dask_cluster_one_failure_stays_alone(prefect_server, scenes, tmp_path):
    from distributed import LocalCluster

    from selfpose.flows.batch_annotate import batch_annotate_flow

    good, bad, init = scenes
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=False, dashboard_address=None) as cluster:
        res = batch_annotate_flow([str(good.scene_dir), str(bad)], str(good.models_dir), str(tmp_path / "out"),
                                  init_poses=str(init), camera_poses="device",
                                  cfg=AnnotateConfig(icp_model_points=4000), dask_address=cluster.scheduler_address)
    by = {r["scene"]: r for r in res}
    # all 8 frames: frame 6's local ICP pose is fit (0.86) but 32 mm off; it explains the depth
    # worse than the 0.04 mm label and vetoes nothing (stage 7's view veto)
    assert by["good"]["ok"] and by["good"]["frames_labelled"] >= LABELLED_AT_LEAST
    assert by["good"]["median_add_m"] < 0.005
    assert not by["broken"]["ok"] and "scene_camera.json" in by["broken"]["reason"]
    assert (tmp_path / "out" / "good" / "scene_gt.json").is_file()


def test_batch_local_thread_pool(prefect_server, scenes, tmp_path):
    from selfpose.flows.batch_annotate import batch_annotate_flow

    good, _, init = scenes
    res = batch_annotate_flow([str(good.scene_dir)], str(good.models_dir), str(tmp_path / "out"),
                              init_poses=str(init / "good.json"), camera_poses="device",
                              cfg=AnnotateConfig(icp_model_points=4000))
    assert res[0]["ok"] and res[0]["frames_labelled"] >= LABELLED_AT_LEAST
