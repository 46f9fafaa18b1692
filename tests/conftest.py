"""Shared test fixtures: one Prefect test server and one MLflow SQLite store per session.

PREFECT_HOME and the MLflow store point into a session temp dir, set before Prefect
or MLflow are imported, so tests never touch the user's state.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest

_SESSION_DIR = Path(tempfile.mkdtemp(prefix="selfpose-tests-"))
os.environ["PREFECT_HOME"] = str(_SESSION_DIR / "prefect")
os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
os.environ.setdefault("DO_NOT_TRACK", "1")
os.environ["PREFECT_LOGGING_LEVEL"] = "WARNING"
os.environ["MLFLOW_TRACKING_URI"] = f"sqlite:///{_SESSION_DIR / 'mlflow.db'}"
os.environ.setdefault("GIT_PYTHON_REFRESH", "quiet")

REPO_ROOT = Path(__file__).resolve().parent.parent
SHARED_DATA = REPO_ROOT.parent / "shared" / "data"


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    """Remove the session temp dir (after the session fixtures' teardown) unless
    SELFPOSE_KEEP_TEST_DIR is set, so repeated test runs leave nothing in /tmp."""
    if not os.environ.get("SELFPOSE_KEEP_TEST_DIR"):
        shutil.rmtree(_SESSION_DIR, ignore_errors=True)


@pytest.fixture(scope="session")
def session_dir() -> Path:
    """A temp dir that lives for the whole test session."""
    return _SESSION_DIR


@pytest.fixture(scope="session")
def prefect_server() -> Iterator[None]:
    """One temporary Prefect server for the session (real engine, real API)."""
    from prefect.testing.utilities import prefect_test_harness

    with prefect_test_harness(server_startup_timeout=120):
        yield


@pytest.fixture(scope="session")
def mlflow_uri() -> str:
    """The session's MLflow tracking URI (a real SQLite store, migrated once)."""
    return os.environ["MLFLOW_TRACKING_URI"]


@pytest.fixture(scope="session")
def tiny_config():
    """configs/tiny.yaml, validated."""
    from selfpose.config import named_config

    return named_config("tiny")


@pytest.fixture(scope="session")
def kitchen_scene() -> Path:
    """The real 7-Scenes kitchen sequence (50 frames, BOP layout) in ../shared/data."""
    p = SHARED_DATA / "7scenes_kitchen_seq"
    if not p.is_dir():
        pytest.skip("../shared/data/7scenes_kitchen_seq is not present")
    return p
