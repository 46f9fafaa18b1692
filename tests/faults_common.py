"""Helpers of the fault tests (tests/test_faults_*.py; not a test module).

The rounds under test run as real ``selfpose`` processes (``python -m selfpose.cli.app``)
against the session's Prefect test server (its API URL) and MLflow store (the session's
``MLFLOW_TRACKING_URI``), so a ``kill -9`` hits a real process and a resume is a new one.
The round tests share one bootstrap of their own object (obj 901, the shipped robot's mesh
under another id), so their registered models never mix with other tests' (obj 1).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parent.parent
FAULT_OBJ_ID = 901
EXPERIMENT = "test-faults"


def child_env(**extra: str) -> dict[str, str]:
    """The environment of a ``selfpose`` child process: this session's Prefect API (the
    test harness's server) and MLflow store, plus ``extra``."""
    from prefect.settings import PREFECT_API_URL

    env = {**os.environ, "PREFECT_API_URL": str(PREFECT_API_URL.value()), "PYTHONUNBUFFERED": "1"}
    env.pop("SELFPOSE_FAULT_AT", None)
    env.update(extra)
    return env


def cli(*args: str) -> list[str]:
    """The command line of ``selfpose ARGS`` in this interpreter."""
    return [sys.executable, "-m", "selfpose.cli.app", *args]


def write_config(path: Path, workdir: Path, **round_overrides) -> Path:
    """configs/tiny.yaml, trained shorter (the rounds here take their initial poses from the
    ground truth, so the champion's quality does not matter), with its workdir at ``workdir``,
    the experiment ``test-faults`` and the given ``round`` settings."""
    cfg = yaml.safe_load((REPO / "configs" / "tiny.yaml").read_text())
    cfg["workdir"] = str(workdir)
    cfg["sim"]["train"].update(n_scenes=2, frames_per_scene=6)
    cfg["pose"]["detector"]["epochs"] = 3
    cfg["pose"]["train"].update(epochs_predict=3, epochs_refine=1)
    cfg["round"].update(finetune_epochs_predict=4, finetune_epochs_refine=2)
    cfg["annotate"]["camera_poses"] = "device"  # the stages' device poses: no SLAM to lose track on 12 frames
    cfg.setdefault("round", {}).update({"experiment": EXPERIMENT, **round_overrides})
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(cfg))
    return path


def fault_models(dst: Path, obj_id: int = FAULT_OBJ_ID) -> Path:
    """A BOP models folder holding the shipped robot as object ``obj_id``."""
    if not (dst / "models_info.json").is_file():
        dst.mkdir(parents=True, exist_ok=True)
        info = json.loads((REPO / "data" / "models" / "models_info.json").read_text())["1"]
        shutil.copy(REPO / "data" / "models" / "obj_000001.ply", dst / f"obj_{obj_id:06d}.ply")
        (dst / "models_info.json").write_text(json.dumps({str(obj_id): info}))
    return dst


def bootstrapped_world(session_dir: Path) -> dict:
    """Bootstrap obj 901 on the tiny config (in this process, through the session's Prefect
    server) and synthesize its captured stages; a second call is answered from Prefect's
    cache. Returns the config, models and stage scene paths and the model name."""
    from selfpose import registry
    from selfpose.config import load_config
    from selfpose.flows.bootstrap import bootstrap_flow
    from selfpose.tasks.selflearn import call, synth_task

    root = session_dir / "faults"
    cfg_path = write_config(root / "tiny.yaml", root / "work")
    models = fault_models(root / "models")
    boot = bootstrap_flow(str(models), str(cfg_path))
    dataset = Path(boot["dataset"])
    call(synth_task, cfg=load_config(cfg_path), dataset_dir=str(dataset), models_dir=str(models), train=False,
         stages=True)
    return {"root": root, "config": cfg_path, "models": dataset / "models", "dataset": dataset,
            "stage1": dataset / "scenes" / "stage1", "stage2": dataset / "scenes" / "stage2",
            "pose_name": registry.model_name("pose", [FAULT_OBJ_ID]),
            "detector_name": registry.model_name("detector", [FAULT_OBJ_ID]), "bootstrap": boot}


def run_until(cmd: list[str], env: dict[str, str], marker: Callable[[], bool], timeout: float = 240.0,
              log: Path | None = None) -> bool:
    """Start ``cmd``; ``kill -9`` its process group as soon as ``marker()`` holds (polled
    every 10 ms). Returns True if it was killed, False if it ended first."""
    out = open(log, "wb") if log else subprocess.DEVNULL  # noqa: SIM115 - closed below
    try:
        p = subprocess.Popen(cmd, env=env, cwd=REPO, stdout=out, stderr=subprocess.STDOUT, start_new_session=True)
        t0 = time.monotonic()
        while p.poll() is None:
            if marker():
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
                return True
            if time.monotonic() - t0 > timeout:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
                raise AssertionError(f"{cmd} neither reached its kill point nor ended in {timeout} s")
            time.sleep(0.01)
        return False
    finally:
        if log:
            out.close()


def run_self_killed(cmd: list[str], env: dict[str, str], timeout: float = 300.0, log: Path | None = None) -> None:
    """Run ``cmd`` (with ``SELFPOSE_FAULT_AT`` in ``env``); fail unless it ended by SIGKILL."""
    with open(log, "wb") if log else open(os.devnull, "wb") as out:
        r = subprocess.run(cmd, env=env, cwd=REPO, stdout=out, stderr=subprocess.STDOUT, timeout=timeout)
    assert r.returncode == -signal.SIGKILL, f"{cmd[3:]} exited {r.returncode}, not killed at its fault point"


def run_to_end(cmd: list[str], env: dict[str, str], timeout: float = 300.0) -> subprocess.CompletedProcess:
    """Run ``cmd`` to its end; fail with its output if it does not exit 0."""
    r = subprocess.run(cmd, env=env, cwd=REPO, capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, f"{cmd[3:]} exited {r.returncode}:\n{r.stdout[-3000:]}\n{r.stderr[-6000:]}"
    return r


def assert_nothing_partial(root: Path) -> dict[str, int]:
    """No temporary file (``*.tmp``) under ``root``; every Parquet table readable and named
    by the hash of its content; every checkpoint (``*.pt``) and JSON file loadable.
    Returns how many of each were checked."""
    import pyarrow as pa
    import pyarrow.parquet as pq
    import torch

    from selfpose.io.store import table_digest

    tmp = [str(p) for p in root.rglob("*") if p.is_file() and (p.suffix == ".tmp" or ".tmp" in p.name)]
    assert not tmp, f"partial files left: {tmp}"
    n = {"parquet": 0, "pt": 0, "json": 0}
    for p in root.rglob("*.parquet"):
        t = pq.read_table(p)  # rebuilt from its values as the store's writers build tables (null slots zeroed)
        t = pa.Table.from_pylist(t.to_pylist(), schema=arrow_list_items(t.schema))
        assert table_digest(t)[:16] == p.stem, f"{p}: content does not match its hash"
        n["parquet"] += 1
    for p in root.rglob("*.pt"):
        ck = torch.load(p, map_location="cpu", weights_only=False)
        assert isinstance(ck, dict) and ck, f"{p}: not a checkpoint dict"
        n["pt"] += 1
    for p in root.rglob("*.json"):
        json.loads(p.read_text())
        n["json"] += 1
    return n


def arrow_list_items(schema):
    """``schema`` with list children named ``item`` (Arrow's name, which the store's schemas and
    so the version hashes have) where a Parquet file read back names them ``element``."""
    import pyarrow as pa

    def norm(t):
        if pa.types.is_fixed_size_list(t):
            return pa.list_(norm(t.value_type), t.list_size)
        if pa.types.is_list(t):
            return pa.list_(norm(t.value_type))
        return t

    return pa.schema([f.with_type(norm(f.type)) for f in schema], metadata=schema.metadata)


def model_versions(name: str) -> dict[int, object]:
    """All versions of registered model ``name`` by number ({} if it does not exist)."""
    from selfpose import registry

    return {int(v.version): v for v in registry.client().search_model_versions(f"name = '{name}'")}


def assert_version_complete(v, checkpoint: Path | None = None) -> None:
    """A registered version's checkpoint artifact downloads and loads completely (a cut file
    does not), and holds the same weights as the local ``checkpoint`` it was made from."""
    import tempfile

    import torch

    from selfpose import registry

    with tempfile.TemporaryDirectory() as tmp:
        f = registry.download_source(v.source, tmp) / registry.STATE_DICT_FILE
        assert f.is_file(), f"version {v.version}: no {registry.STATE_DICT_FILE} at {v.source}"
        ck = torch.load(f, map_location="cpu", weights_only=False)
    assert isinstance(ck, dict) and ck.get("net"), f"version {v.version}: not a complete checkpoint"
    if checkpoint is not None:
        local = torch.load(checkpoint, map_location="cpu", weights_only=False)
        assert local.keys() == ck.keys()
        for part in ("net", "refiner"):
            if local.get(part) is not None:
                assert local[part].keys() == ck[part].keys()
                assert all(torch.equal(t, ck[part][k]) for k, t in local[part].items()), f"v{v.version}: other {part}"


def child_runs(parent_run_id: str) -> dict[str, object]:
    """The nested MLflow runs of a parent run, by run name."""
    from selfpose import registry

    c = registry.client()
    exp = c.get_run(parent_run_id).info.experiment_id
    runs = c.search_runs([exp], f"tags.`mlflow.parentRunId` = '{parent_run_id}'")
    return {r.data.tags["mlflow.runName"]: r for r in runs}


def round_parent_runs(round_name: str) -> list[object]:
    """The MLflow parent runs of the round folder ``round_name``, oldest first."""
    from selfpose import registry
    from selfpose.selflearn.mlflow_log import experiment_id

    c = registry.client()
    runs = c.search_runs([experiment_id(EXPERIMENT)], f"tags.`mlflow.runName` = 'round {round_name}'",
                         order_by=["attributes.start_time ASC"])
    return list(runs)


def prefect_task_states(flow_run_id: str, timeout: float = 30.0) -> dict[str, list[str]]:
    """Task name -> state names of the task runs of flow run ``flow_run_id`` and of its
    subflow runs, read back from the Prefect server (polled until every task run has a
    final state: task states reach the server as events)."""
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import (
        FlowRunFilter,
        FlowRunFilterId,
        FlowRunFilterParentFlowRunId,
    )

    t0 = time.monotonic()
    with get_client(sync_client=True) as c:
        while True:
            subs = c.read_flow_runs(flow_run_filter=FlowRunFilter(
                parent_flow_run_id=FlowRunFilterParentFlowRunId(any_=[flow_run_id])))
            ids = [flow_run_id, *[str(f.id) for f in subs]]
            trs = c.read_task_runs(flow_run_filter=FlowRunFilter(id=FlowRunFilterId(any_=ids)))
            states: dict[str, list[str]] = {}
            for tr in trs:
                states.setdefault(tr.name.rsplit("-", 1)[0], []).append(tr.state.name if tr.state else "?")
            final = all(tr.state is not None and tr.state.is_final() for tr in trs)
            if final or time.monotonic() - t0 > timeout:
                return states
            time.sleep(0.5)
