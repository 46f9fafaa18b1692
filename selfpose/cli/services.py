"""Start-up of the services a verb needs, before its flow runs: Prefect's API and MLflow's store.

On a busy machine both are slow to come up the first time: Prefect's temporary server
(started when ``PREFECT_API_URL`` is unset) has taken over 20 s, Prefect's default wait, and
MLflow migrates a new SQLite store on first use. Each is started here once for the command,
given ``STARTUP_TIMEOUT_S`` (or what ``PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS``
says, when set), and retried once with twice the time after one line on stderr. The flows
then reuse the running server; a verb that never runs a flow starts nothing.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable
from typing import TypeVar

STARTUP_TIMEOUT_S = 120
"""Seconds to wait for Prefect's temporary server when the environment does not say."""

T = TypeVar("T")


def startup_timeout_s() -> int:
    """``PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS`` when set, else :data:`STARTUP_TIMEOUT_S`."""
    raw = os.environ.get("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS")
    return int(raw) if raw else STARTUP_TIMEOUT_S


def retry_once(what: str, attempt: Callable[[int], T], timeout_s: int) -> T:
    """``attempt(timeout_s)``; if it raises, one line on stderr, then ``attempt`` once more
    with ``max(2 * timeout_s, 30)`` seconds. The second failure propagates."""
    try:
        return attempt(timeout_s)
    except Exception as err:  # noqa: BLE001 - any start-up failure gets its one retry
        longer = max(2 * timeout_s, 30)
        first = str(err).splitlines()[0][:200] if str(err) else type(err).__name__
        print(f"selfpose: {what} did not start within {timeout_s} s ({first}); retrying once with {longer} s",
              file=sys.stderr)
        return attempt(longer)


def _start_prefect_server(timeout_s: int) -> None:
    from prefect.server.api.server import SubprocessASGIServer

    server = SubprocessASGIServer()
    try:
        server.start(timeout=timeout_s)
    except Exception:
        server.stop()  # the next attempt starts a fresh process, and none is left behind
        raise


def ensure_prefect() -> None:
    """Start Prefect's temporary server for this command unless ``PREFECT_API_URL`` names
    one; the flows of the command then use it. Retried once (see module doc)."""
    from prefect.settings import PREFECT_API_URL, PREFECT_SERVER_ALLOW_EPHEMERAL_MODE

    if PREFECT_API_URL.value() or not PREFECT_SERVER_ALLOW_EPHEMERAL_MODE.value():
        return
    retry_once("Prefect's temporary server", _start_prefect_server, startup_timeout_s())


def _open_mlflow(timeout_s: int) -> None:
    from selfpose.registry import client

    deadline = time.monotonic() + timeout_s
    while True:
        try:
            client().search_experiments(max_results=1)  # opens (and on first use migrates) the store
            return
        except Exception:
            if time.monotonic() > deadline:
                raise
            time.sleep(1.0)


def ensure_mlflow() -> None:
    """Open MLflow's store (``MLFLOW_TRACKING_URI``) once, migrating a new SQLite store,
    retrying while it is locked by another process for up to the start-up timeout, then
    once more (see module doc)."""
    retry_once("MLflow's store", _open_mlflow, startup_timeout_s())
