"""What keeps a re-run of a finished round cheap: light imports, champion checkpoints
copied without torch, cached steps that link to their artifacts instead of uploading
them again, one MLflow batch for a training history, and the CLI's garbage-collector
handling."""

from __future__ import annotations

import gc
import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def _loaded_after(code: str, modules: tuple[str, ...]) -> list[str]:
    """The ``modules`` a fresh interpreter has loaded after running ``code``."""
    probe = f"import sys\n{code}\nprint(','.join(m for m in {modules!r} if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", probe], cwd=REPO, capture_output=True, text=True, check=True,
                         env={**os.environ, "PYTHONPATH": str(REPO)})
    return [m for m in out.stdout.strip().split(",") if m]


def test_cli_loads_no_heavy_library_before_a_verb_runs() -> None:
    assert _loaded_after("import selfpose.cli.app", ("torch", "open3d", "cv2", "mlflow", "prefect", "mujoco")) == []


def test_round_flow_module_does_not_load_torch() -> None:
    """torch loads only in tasks that compute (train, evaluate, a new registration)."""
    assert _loaded_after("import selfpose.flows.self_learning_round", ("torch", "matplotlib", "mujoco")) == []


def test_inference_evaluation_and_depth_refinement_never_import_training() -> None:
    """Checkpoints load through selfpose.pose.checkpoint: none of these loads selfpose.pose.train."""
    for m in ("selfpose.pose.inference", "selfpose.pose.evaluate", "selfpose.pose.depth_refine",
              "selfpose.selflearn.champion"):
        assert _loaded_after(f"import {m}", ("selfpose.pose.train",)) == [], m
    assert _loaded_after("import selfpose.pose.inference", ("selfpose.pose.checkpoint",)) == ["selfpose.pose.checkpoint"]


def test_scene_token_follows_the_json_files_and_the_image_sizes(tmp_path: Path) -> None:
    from selfpose.tasks.caching import scene_token

    (tmp_path / "rgb").mkdir()
    (tmp_path / "rgb" / "000000.png").write_bytes(b"x" * 10)
    (tmp_path / "scene_gt.json").write_text('{"0": []}')
    t0 = scene_token(tmp_path)
    assert scene_token(tmp_path) == t0
    (tmp_path / "scene_gt.json").write_text('{"0": [], "1": []}')
    t1 = scene_token(tmp_path)
    (tmp_path / "rgb" / "000000.png").write_bytes(b"x" * 11)
    assert len({t0, t1, scene_token(tmp_path)}) == 3


def test_champion_checkpoint_is_copied_as_logged_and_left_alone_when_unchanged(mlflow_uri: str,
                                                                               tmp_path: Path) -> None:
    import torch

    from selfpose import registry
    from selfpose.selflearn import mlflow_log

    run = mlflow_log.start_run("test-rerun", "ckpt")
    ckpt = {"state_dict": {"w": torch.arange(6.0)}, "config": {"a": 1}}
    uri = registry.log_checkpoint(run, ckpt, "pose_checkpoint")
    dst = registry.download_checkpoint(uri, tmp_path / "pose.pt")
    assert torch.load(dst, weights_only=False)["state_dict"]["w"].tolist() == list(range(6))
    before = dst.stat().st_mtime_ns
    registry.download_checkpoint(uri, dst)
    assert dst.stat().st_mtime_ns == before  # same bytes: not rewritten, its digest keys stay


def test_cached_step_links_to_the_run_that_logged_its_artifacts(mlflow_uri: str, tmp_path: Path) -> None:
    from selfpose.registry import client
    from selfpose.selflearn import mlflow_log

    f = tmp_path / "metrics.json"
    f.write_text('{"auc": 50.0}')
    first = mlflow_log.start_run("test-rerun", "evaluate")
    assert mlflow_log.log_step_artifacts(first, [str(f)], cached=False) == first
    c = client()
    assert [a.path for a in c.list_artifacts(first)] == ["metrics.json"]

    again = mlflow_log.start_run("test-rerun", "evaluate")  # the same step, its result from the cache
    assert mlflow_log.log_step_artifacts(again, [str(f)], cached=True) == first
    tags = c.get_run(again).data.tags
    assert tags[mlflow_log.CACHED_TAG] == "true" and tags[mlflow_log.ARTIFACTS_RUN_TAG] == first
    assert tags[mlflow_log.ARTIFACTS_URI_TAG] == c.get_run(first).info.artifact_uri
    assert first in tags[mlflow_log.NOTE_TAG]
    assert c.list_artifacts(again) == []

    f.write_text('{"auc": 51.0}')  # written anew (the step ran again): uploaded, not linked
    os.utime(f, ns=(f.stat().st_atime_ns, f.stat().st_mtime_ns + 1_000_000))
    third = mlflow_log.start_run("test-rerun", "evaluate")
    assert mlflow_log.log_step_artifacts(third, [str(f)], cached=True) == third
    assert [a.path for a in c.list_artifacts(third)] == ["metrics.json"]


def test_history_goes_in_one_batch_with_its_steps(mlflow_uri: str) -> None:
    from selfpose.registry import client
    from selfpose.selflearn import mlflow_log

    run = mlflow_log.start_run("test-rerun", "fine-tune")
    history = {"posecnn": [{"epoch": e, "stage": "predict", "train_loss": 1.0 / (e + 1)} for e in range(3)]
               + [{"epoch": 0, "stage": "refine", "train_loss": 0.1}]}
    mlflow_log.log_run(run, metrics={"seconds": 2.0}, history=history)
    hist = client().get_metric_history(run, "posecnn.train_loss")
    assert sorted((m.step, round(m.value, 4)) for m in hist) == [(0, 1.0), (1, 0.5), (2, 0.3333), (1000, 0.1)]
    assert client().get_run(run).data.metrics["seconds"] == 2.0


def test_preload_pauses_the_collector_only_while_importing() -> None:
    from selfpose.cli.app import preload

    assert gc.isenabled()
    preload("json")
    assert gc.isenabled() and gc.get_freeze_count() > 0
    gc.unfreeze()
