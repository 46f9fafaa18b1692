"""Fault tests (issue 19): two self-learning rounds started at once on one MLflow store.

Two real ``selfpose round`` processes (stage1 and stage2 of the fault tests' object) run
side by side against the session's Prefect server and MLflow SQLite store. Both must be
recorded (each parent run with its nested step runs), no registered version may be lost
(version numbers contiguous, each with its complete artifacts and its promotion decision),
and the single ``champion`` alias must point at one valid version that a decision allows.
"""

from __future__ import annotations

import json
import subprocess

import pytest
from faults_common import (
    REPO,
    assert_nothing_partial,
    assert_version_complete,
    child_env,
    child_runs,
    cli,
    model_versions,
    round_parent_runs,
    write_config,
)

from selfpose import registry

pytestmark = pytest.mark.slow

STEPS = {"annotate {}", "split", "evaluate-before", "fine-tune", "evaluate-after", "register"}


@pytest.fixture(scope="module")
def world(prefect_server, mlflow_uri, session_dir):
    from faults_common import bootstrapped_world

    return bootstrapped_world(session_dir)


def test_two_rounds_at_once_on_one_store(world, tmp_path):
    cfg = write_config(tmp_path / "tiny.yaml", world["root"] / "work", split_seed=7)
    name = world["pose_name"]
    before = model_versions(name)
    champ0 = registry.get_alias(name).version
    outs = {st: tmp_path / f"concurrent-{st}" for st in ("stage1", "stage2")}
    procs = {st: subprocess.Popen(cli("round", str(world[st]), "--models", str(world["models"]), "--config", str(cfg),
                                      "--out", str(out), "--init-poses", str(world[st] / "scene_gt.json")),
                                  env=child_env(), cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for st, out in outs.items()}
    for st, p in procs.items():
        so, se = p.communicate(timeout=400)
        assert p.returncode == 0, f"round on {st} exited {p.returncode}:\n{so[-2000:]}\n{se[-6000:]}"

    summaries = {st: json.loads((out / "summary.json").read_text()) for st, out in outs.items()}
    for st, out in outs.items():  # both recorded: one finished parent run each, with its finished steps
        parents = round_parent_runs(out.name)
        assert [r.info.run_id for r in parents] == [summaries[st]["mlflow_parent_run_id"]]
        assert parents[0].info.status == "FINISHED"
        runs = child_runs(parents[0].info.run_id)
        assert set(runs) == {s.format(st) for s in STEPS}, sorted(runs)
        assert all(r.info.status == "FINISHED" for r in runs.values())
        assert_nothing_partial(out)

    versions = model_versions(name)
    assert sorted(versions) == list(range(1, max(versions) + 1)), f"version numbers not contiguous: {sorted(versions)}"
    new = {v.tags["round"]: v for n, v in versions.items() if n not in before}
    assert sorted(new) == sorted(out.name for out in outs.values()), sorted(new)  # one per round, none lost
    for st, out in outs.items():
        v, s = new[out.name], summaries[st]
        assert [r["version"] for r in s["registered"] if r["name"] == name] == [int(v.version)]
        assert_version_complete(v, out / "finetune" / "pose.pt")
        assert v.tags["promotion"] == ("promoted" if s["decision"]["promote"] else "refused")
        assert v.tags["promotion_reason"] == s["decision"]["reason"]

    aliases = registry.client().get_registered_model(name).aliases
    assert set(aliases) == {"champion"}
    champ = int(aliases["champion"])
    promoted = {int(new[out.name].version) for st, out in outs.items() if summaries[st]["decision"]["promote"]}
    assert champ in versions
    assert champ in promoted if promoted else champ == champ0, (champ, promoted, champ0)
