"""Start-up of Prefect's temporary server and MLflow's store (selfpose.cli.services): a slow
first start is given its time and retried once with a clear line, not a traceback."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from annotate_scene import make_scene

from selfpose.cli.services import retry_once

REPO_ROOT = Path(__file__).resolve().parent.parent


def test_retry_once_retries_with_twice_the_time(capsys) -> None:
    seen: list[int] = []

    def attempt(timeout_s: int) -> str:
        seen.append(timeout_s)
        if len(seen) == 1:
            raise RuntimeError("Timed out while attempting to connect\nmore detail")
        return "up"

    assert retry_once("the service", attempt, 40) == "up"
    assert seen == [40, 80]
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["selfpose: the service did not start within 40 s (Timed out while attempting to connect); "
                   "retrying once with 80 s"]


def test_retry_once_gives_up_after_the_second_failure() -> None:
    calls: list[int] = []

    def attempt(timeout_s: int) -> None:
        calls.append(timeout_s)
        raise RuntimeError(f"down after {timeout_s} s")

    with pytest.raises(RuntimeError, match="down after 30 s"):
        retry_once("the service", attempt, 0)
    assert calls == [0, 30]


@pytest.mark.slow
def test_a_server_that_misses_its_start_up_time_is_retried(tmp_path) -> None:
    """With no time at all for Prefect's temporary server (timeout 0: it cannot answer in
    time), the command says so in one line, starts it again with more time and succeeds, on
    a fresh PREFECT_HOME and MLflow store, as a first run on a new machine is."""
    s = make_scene(tmp_path / "data", n_frames=4, arc_deg=10.0, seed=3, scene_name="startup")
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PREFECT_API", "MLFLOW_"))}
    env |= {"PREFECT_HOME": str(tmp_path / "prefect"), "PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS": "0",
            "MLFLOW_TRACKING_URI": f"sqlite:///{tmp_path / 'mlflow.db'}"}
    r = subprocess.run([sys.executable, "-m", "selfpose.cli.app", "track-camera", str(s.scene_dir),
                        "--out", str(tmp_path / "track")], capture_output=True, text=True, timeout=300,
                       cwd=REPO_ROOT, env=env)
    assert r.returncode == 0, r.stderr[-2000:]
    retries = [ln for ln in r.stderr.splitlines() if ln.startswith("selfpose: Prefect's temporary server")]
    assert len(retries) == 1 and "did not start within 0 s" in retries[0] and "retrying once with 30 s" in retries[0]
    assert "tracked 4/4 frames" in r.stdout
    assert (tmp_path / "track" / "scene_camera.json").is_file()
