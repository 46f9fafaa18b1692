"""Fault tests (issue 19): ``batch-annotate`` of 20 scenes, 2 of them corrupt, on a real Dask
``LocalCluster`` (2 worker processes, 1 thread each) that loses a worker mid-run: a worker
process is killed with SIGKILL while it annotates a scene, after the first scenes finished.

18 scenes end labelled (the lost worker's scenes too: the scheduler runs them again on a
live worker), the 2 corrupt ones are rejected with their reasons, in the flow's records and
in the batch's table artifact on the Prefect server.
"""

from __future__ import annotations

import os
import shutil
import signal
import threading
import time
from pathlib import Path

import pytest
from annotate_scene import make_scene

from selfpose.config import AnnotateConfig

pytestmark = pytest.mark.slow

N_SCENES = 20
CORRUPT = {"s05": "malformed JSON", "s13": "cam_K"}


@pytest.fixture(scope="module")
def batch(tmp_path_factory):
    root = tmp_path_factory.mktemp("batch-faults")
    s = make_scene(root, n_frames=5, arc_deg=15.0, seed=11, scene_name="s00")
    init = root / "init"
    init.mkdir()
    scenes = [s.scene_dir]
    for i in range(1, N_SCENES):
        d = root / "scenes" / f"s{i:02d}"
        shutil.copytree(s.scene_dir, d)
        scenes.append(d)
    for sc in scenes:
        shutil.copy(s.init_poses, init / f"{sc.name}.json")
    (root / "scenes" / "s05" / "scene_camera.json").write_text('{"0": {"cam_K": [1, 2')  # truncated JSON
    (root / "scenes" / "s13" / "scene_camera.json").write_text('{"0": {"cam_K": [1, 2, 3]}}')  # K is not 3x3
    return scenes, s.models_dir, init


def _kill_a_busy_worker(cluster, out: Path, scenes: list[str], done: dict) -> None:
    """Once 3 scenes are labelled, SIGKILL a worker process that is executing a scene;
    note the good scenes not finished then (the killed worker's among them) and the pid."""
    from distributed import Client

    with Client(cluster) as client:
        t0 = time.monotonic()
        while time.monotonic() - t0 < 300:
            finished = [p for p in out.glob("*/summary.json")]
            busy = [w for w, keys in client.processing().items() if keys]
            if len(finished) >= 3 and busy:
                pid = client.run(os.getpid, workers=[busy[0]])[busy[0]]
                os.kill(pid, signal.SIGKILL)
                done["unfinished"] = {s for s in scenes if s not in CORRUPT and not (out / s / "summary.json").exists()}
                done["killed_pid"] = pid
                return
            time.sleep(0.05)


def test_batch_of_20_with_2_corrupt_survives_a_lost_worker(prefect_server, batch, tmp_path, monkeypatch):
    from distributed import Client, LocalCluster
    from prefect.settings import PREFECT_API_URL

    from selfpose.flows.batch_annotate import batch_annotate_flow

    scenes, models, init = batch
    out = tmp_path / "out"
    monkeypatch.setenv("PREFECT_API_URL", str(PREFECT_API_URL.value()))  # the worker processes' Prefect API
    killed: dict = {}
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        killer = threading.Thread(target=_kill_a_busy_worker, args=(cluster, out, [s.name for s in scenes], killed),
                                  daemon=True)
        killer.start()
        res = batch_annotate_flow([str(s) for s in scenes], str(models), str(out), init_poses=str(init),
                                  camera_poses="device", cfg=AnnotateConfig(icp_model_points=2000),
                                  dask_address=cluster.scheduler_address)
        killer.join(timeout=10)
        with Client(cluster) as client:
            pids_after = set(client.run(os.getpid).values())
    assert killed.get("killed_pid"), "no worker was killed while busy"
    assert killed["killed_pid"] not in pids_after and len(pids_after) == 2  # lost, and its nanny started a new one
    assert killed["unfinished"], "every scene had finished when the worker was killed"

    by = {r["scene"]: r for r in res}
    assert len(by) == N_SCENES
    labelled = {s for s, r in by.items() if r["ok"]}
    assert labelled == {s.name for s in scenes} - set(CORRUPT), {s: r["reason"] for s, r in by.items() if not r["ok"]}
    for s, f in CORRUPT.items():
        assert f in by[s]["reason"], by[s]
    for s in labelled:
        assert by[s]["frames_labelled"] == 5, by[s]
        assert (out / s / "scene_gt.json").is_file() and (out / s / "summary.json").is_file()
    assert killed["unfinished"] <= labelled  # the lost worker's scene ran again and was labelled

    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import ArtifactFilter, ArtifactFilterKey

    with get_client(sync_client=True) as c:
        arts = c.read_artifacts(artifact_filter=ArtifactFilter(key=ArtifactFilterKey(any_=["batch-annotate"])))
    rows = {r["scene"]: r for r in _table_rows(max(arts, key=lambda a: a.created))}
    assert {s for s, r in rows.items() if not r["ok"]} == set(CORRUPT)
    assert all(CORRUPT[s] in rows[s]["reason"] for s in CORRUPT)


def _table_rows(artifact) -> list[dict]:
    import json

    data = artifact.data if not isinstance(artifact.data, str) else json.loads(artifact.data)
    return data
