"""Cache keys cannot go stale: a task's code digest covers the import closure of its module
inside ``selfpose`` (selfpose.tasks.caching), and scenes are keyed by their bytes."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np

from selfpose.io.files import write_png
from selfpose.tasks.caching import import_closure, imported_modules, scene_token

LIBRARY = Path(__file__).resolve().parent.parent / "selfpose"


def test_imported_modules_reads_lazy_relative_and_from_imports() -> None:
    src = textwrap.dedent("""
        import os
        from selfpose.io import store
        from . import sibling
        from .sub.leaf import thing

        def task():
            from selfpose.metrics import vocap_auc
            import selfpose.annotate.icp
    """)
    got = imported_modules(src, "selfpose.tasks.selflearn", is_package=False)
    for name in ("selfpose.io", "selfpose.io.store", "selfpose.tasks.sibling", "selfpose.tasks.sub.leaf",
                 "selfpose.tasks.sub.leaf.thing", "selfpose.metrics", "selfpose.metrics.vocap_auc",
                 "selfpose.annotate", "selfpose.annotate.icp", "os"):
        assert name in got, name


def test_closure_of_the_evaluate_task_holds_the_code_it_runs() -> None:
    closure = import_closure("selfpose.tasks.selflearn")
    for name in ("selfpose.metrics", "selfpose.annotate.icp", "selfpose.pose.evaluate", "selfpose.geometry",
                 "selfpose.camera", "selfpose.render", "selfpose.io.store"):
        assert name in closure, name
    assert "selfpose.online.overlay" not in closure  # nothing of the task imports it
    assert all(p.is_file() and p.is_relative_to(LIBRARY) for p in closure.values())


_KEY_SCRIPT = """
import json, sys
from types import SimpleNamespace
from selfpose.tasks.selflearn import evaluate_task
params = json.loads(sys.argv[1])
key = evaluate_task.cache_key_fn(SimpleNamespace(task=evaluate_task), params)
print(json.dumps({"key": key, "module": evaluate_task.fn.__module__}))
"""


def _evaluate_key(lib_parent: Path, params: dict) -> str:
    r = subprocess.run([sys.executable, "-c", _KEY_SCRIPT, json.dumps(params)], capture_output=True, text=True,
                       cwd=lib_parent, env=os.environ | {"PYTHONPATH": str(lib_parent)}, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["module"] == "selfpose.tasks.selflearn"
    return out["key"]


def test_editing_a_metric_changes_the_evaluate_key(tmp_path) -> None:
    """In a copy of the library: an edit to ``vocap_auc`` (selfpose/metrics.py, which the
    evaluate task never names) gives ``evaluate`` a new cache key, so it runs again; an edit
    outside the task's import closure does not."""
    lib = tmp_path / "lib"
    shutil.copytree(LIBRARY, lib / "selfpose", ignore=shutil.ignore_patterns("__pycache__"))
    ckpt = tmp_path / "pose.pt"
    ckpt.write_bytes(b"weights")
    (tmp_path / "data" / "scenes" / "s1").mkdir(parents=True)
    params = {"pose_checkpoint": str(ckpt), "detector_checkpoint": None, "dataset_dir": str(tmp_path / "data"),
              "scenes": ["s1"], "out_dir": str(tmp_path / "eval"), "max_frames": None, "depth_icp": None}
    before = _evaluate_key(lib, params)
    assert _evaluate_key(lib, params) == before  # stable

    overlay = lib / "selfpose" / "online" / "overlay.py"
    overlay.write_text(overlay.read_text() + "\n# an edit outside the closure\n")
    assert _evaluate_key(lib, params) == before

    metrics = lib / "selfpose" / "metrics.py"
    src = metrics.read_text()
    assert "def vocap_auc" in src
    metrics.write_text(src.replace("def vocap_auc", "def _unused():\n    return 0\n\n\ndef vocap_auc", 1))
    assert _evaluate_key(lib, params) != before


def test_scene_token_keys_images_by_content(tmp_path) -> None:
    """An image rewritten with the same name and the same byte size is a new scene."""
    img = np.zeros((8, 8), np.uint16)
    write_png(tmp_path / "depth" / "000000.png", img)
    t0 = scene_token(tmp_path)
    size = (tmp_path / "depth" / "000000.png").stat().st_size
    raw = bytearray((tmp_path / "depth" / "000000.png").read_bytes())
    raw[-13] ^= 0xFF  # same length, other bytes
    (tmp_path / "depth" / "000000.png").write_bytes(bytes(raw))
    assert (tmp_path / "depth" / "000000.png").stat().st_size == size
    assert scene_token(tmp_path) != t0


def test_content_digest_reads_an_old_scene_once_and_a_rewritten_file_again(tmp_path, monkeypatch) -> None:
    """Files older than RACY_S are hashed once per listing; a rewrite (new mtime) is hashed
    anew; a file written just now is never memoised (its rewrite could keep the mtime)."""
    from selfpose.io import files
    from selfpose.tasks import caching

    write_png(tmp_path / "rgb" / "000000.png", np.zeros((8, 8), np.uint16))
    calls: list[Path] = []
    real = files.tree_digest
    monkeypatch.setattr(caching, "tree_digest", lambda root: calls.append(Path(root)) or real(root))
    assert caching.content_digest(tmp_path) == real(tmp_path) and caching.content_digest(tmp_path)
    assert len(calls) == 2  # written just now: not memoised
    old = time.time() - 60
    os.utime(tmp_path / "rgb" / "000000.png", (old, old))
    d0 = caching.content_digest(tmp_path)
    assert caching.content_digest(tmp_path) == d0 and len(calls) == 3  # old enough: read once
    write_png(tmp_path / "rgb" / "000000.png", np.ones((8, 8), np.uint16))
    assert caching.content_digest(tmp_path) != d0 and len(calls) == 4
