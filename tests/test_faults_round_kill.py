"""Fault tests (issue 19): a self-learning round killed with SIGKILL in annotation, in
fine-tuning and in registration, then resumed by running the same command again.

Each round is a real ``selfpose round`` process on the session's Prefect server and MLflow
store. Annotation and fine-tuning are killed from outside (``kill -9`` of the process group)
as soon as a file of the step appears; registration is killed at an exact point by the
process itself (``SELFPOSE_FAULT_AT``, selfpose.tasks.selflearn.fault_point). After the kill
and after the resume: no temporary or half-written file, every table matching its content
hash, the registry unchanged until a version is complete; after the resume: the steps that
had finished come from Prefect's cache, and exactly one new version exists.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from faults_common import (
    assert_nothing_partial,
    assert_version_complete,
    child_env,
    child_runs,
    cli,
    model_versions,
    prefect_task_states,
    round_parent_runs,
    run_self_killed,
    run_to_end,
    run_until,
    write_config,
)

from selfpose import registry

pytestmark = pytest.mark.slow

ANNOTATION_TASKS = ["annotate-1-collect", "annotate-2-boxes", "annotate-3-initial-pose", "annotate-4-select",
                    "annotate-5-local-icp", "annotate-6a-camera-poses", "annotate-6b-fusion", "annotate-7-labels"]


@pytest.fixture(scope="module")
def world(prefect_server, mlflow_uri, session_dir):
    from faults_common import bootstrapped_world

    return bootstrapped_world(session_dir)


def _round(world: dict, out: Path, config: Path, scene: str = "stage1") -> list[str]:
    return cli("round", str(world[scene]), "--models", str(world["models"]), "--config", str(config),
               "--out", str(out), "--init-poses", str(world[scene] / "scene_gt.json"))


def _registry_state(world: dict) -> tuple[dict, int | None]:
    champ = registry.get_alias(world["pose_name"])
    return ({n: (v.source, dict(v.tags)) for n, v in model_versions(world["pose_name"]).items()},
            None if champ is None else champ.version)


def _assert_resumed_round(world: dict, out: Path, before_versions: dict) -> dict:
    """After the resume: the round finished, nothing partial, exactly one new complete
    version (no duplicate), tagged with the decision, and the alias where the decision says."""
    s = json.loads((out / "summary.json").read_text())
    assert_nothing_partial(out)
    versions = model_versions(world["pose_name"])
    new = sorted(set(versions) - set(before_versions))
    assert new == [s["registered"][0]["version"]], f"expected exactly one new version, got {new}"
    v = versions[new[0]]
    assert_version_complete(v, out / "finetune" / "pose.pt")
    assert v.tags["promotion"] == ("promoted" if s["decision"]["promote"] else "refused")
    assert v.tags["round"] == out.name
    champ = registry.get_alias(world["pose_name"]).version
    assert champ == (new[0] if s["decision"]["promote"] else s["champion"]["pose_version"])
    return s


def test_kill_in_annotation_then_resume(world, tmp_path):
    """Killed in stage 6 (fusion; stage 6a's table is there): the resume reuses stages 1-5."""
    out = tmp_path / "round-annotation"
    cmd = _round(world, out, world["config"])
    before_versions, before_champ = _registry_state(world)
    cams = out / "annotations" / "stage1" / "tables" / "camera_poses"
    assert run_until(cmd, child_env(), lambda: cams.is_dir() and any(cams.glob("*.parquet")),
                     log=tmp_path / "killed.log"), "the round ended before reaching stage 6"
    assert_nothing_partial(out)
    assert not (out / "annotations" / "stage1" / "summary.json").exists()
    assert _registry_state(world) == (before_versions, before_champ)

    run_to_end(cmd, child_env())
    s = _assert_resumed_round(world, out, before_versions)
    ann = json.loads((out / "annotations" / "stage1" / "summary.json").read_text())
    finished = {"collect", "detect_boxes", "initial_pose", "select", "local_icp"}
    assert finished <= set(ann["cached_stages"]), f"finished stages redone: {finished - set(ann['cached_stages'])}"
    assert "labels" not in ann["cached_stages"]  # stage 7 had not run: it runs now
    states = prefect_task_states(s["prefect_flow_run_id"])
    assert all(states[t] == ["Cached"] for t in ANNOTATION_TASKS[:5]), states
    assert states["annotate-7-labels"] == ["Completed"], states
    # the pose model and the fine-tuned detector (round.finetune_detector) each registered once
    assert states["train"] == ["Completed"] and set(states["register-model"]) == {"Completed"}, states
    parents = round_parent_runs(out.name)
    assert len(parents) == 2  # the killed attempt and the resume are both recorded
    assert child_runs(s["mlflow_parent_run_id"])["annotate stage1"].data.tags["selfpose.cached"] == "false"


def _epoch_history(checkpoint: Path) -> list[str]:
    """The per-epoch reports of a training checkpoint (``history``), each as its JSON text."""
    import torch

    ck = torch.load(checkpoint, map_location="cpu", weights_only=False)
    return [json.dumps(r, sort_keys=True) for r in ck["history"]]


def test_kill_in_finetune_then_resume(world, tmp_path):
    """Killed once fine-tuning has written a pose checkpoint: the resume reuses annotation,
    split and the first evaluation, and fine-tuning continues from its checkpoint."""
    out = tmp_path / "round-finetune"
    cfg = write_config(tmp_path / "tiny.yaml", world["root"] / "work", split_seed=1)
    cmd = _round(world, out, cfg)
    before_versions, before_champ = _registry_state(world)
    ft = out / "finetune"
    assert run_until(cmd, child_env(), lambda: (ft / "pose.last.pt").is_file(),
                     log=tmp_path / "killed.log"), "the round ended before fine-tuning wrote a checkpoint"
    assert_nothing_partial(out)
    assert not (out / "summary.json").exists()
    assert _registry_state(world) == (before_versions, before_champ)
    killed_history = _epoch_history(ft / "pose.last.pt")  # the epochs finished before the kill

    run_to_end(cmd, child_env())
    s = _assert_resumed_round(world, out, before_versions)
    # fine-tuning continued from its checkpoint: the epochs of the killed run are kept as they
    # were recorded (their wall-clock seconds included, which a rerun from scratch would not
    # reproduce): only the remaining epochs ran
    final_history = _epoch_history(out / "finetune" / "pose.pt")
    assert 0 < len(killed_history) < len(final_history), (len(killed_history), len(final_history))
    assert final_history[: len(killed_history)] == killed_history, "fine-tuning restarted instead of resuming"
    states = prefect_task_states(s["prefect_flow_run_id"])
    assert all(states[t] == ["Cached"] for t in ANNOTATION_TASKS), states
    assert states["split-pseudo-labels"] == ["Cached"], states
    # the champion's validation and test scores cached, the fine-tuned model's two computed
    assert states["evaluate"].count("Cached") == 2 and states["evaluate"].count("Completed") == 2, states
    assert states["train"] == ["Completed"], states
    runs = child_runs(s["mlflow_parent_run_id"])
    for name in ("annotate stage1", "split", "evaluate-before"):
        assert runs[name].data.tags["selfpose.cached"] == "true", name
    assert runs["fine-tune"].data.tags["selfpose.cached"] == "false"


def test_kill_in_registration_then_resume(world, tmp_path):
    """Killed after the checkpoint's upload but before its version is created, then after the
    version is created but before the alias moves: the registry shows no version until it is
    complete, the champion alias does not move, and the final resume registers no duplicate."""
    out = tmp_path / "round-register"
    cfg = write_config(tmp_path / "tiny.yaml", world["root"] / "work", split_seed=2)
    cmd = _round(world, out, cfg)
    before_versions, before_champ = _registry_state(world)

    run_self_killed(cmd, child_env(SELFPOSE_FAULT_AT="register:uploaded"), log=tmp_path / "killed1.log")
    assert not (out / "summary.json").exists()
    assert_nothing_partial(out)
    assert _registry_state(world) == (before_versions, before_champ), "a version appeared before it was complete"

    run_self_killed(cmd, child_env(SELFPOSE_FAULT_AT="register:registered"), log=tmp_path / "killed2.log")
    assert not (out / "summary.json").exists()
    versions = model_versions(world["pose_name"])
    new = sorted(set(versions) - set(before_versions))
    assert len(new) == 1, new
    assert_version_complete(versions[new[0]], out / "finetune" / "pose.pt")
    assert "promotion" not in versions[new[0]].tags
    assert registry.get_alias(world["pose_name"]).version == before_champ

    run_to_end(cmd, child_env())
    s = _assert_resumed_round(world, out, before_versions)
    assert s["registered"][0]["reused"] and s["registered"][0]["version"] == new[0]
    states = prefect_task_states(s["prefect_flow_run_id"])
    assert states["train"] == ["Cached"] and states["evaluate"] == ["Cached"] * 4, states  # val + test, twice
    assert len(round_parent_runs(out.name)) == 3
