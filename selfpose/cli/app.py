"""``selfpose`` entry point: one typer app, one verb per module in this package.

Bad input (:class:`selfpose.errors.InputError`) is printed as one line on stderr and
the process exits with status 2 (docs/architecture.md §5).
"""

from __future__ import annotations

import gc
import importlib
import os
import sys

import typer

from selfpose.cli.services import STARTUP_TIMEOUT_S
from selfpose.errors import InputError

# Prefect's temporary server would start its telemetry service, which sends anonymous usage
# data (this machine has no internet) and, racing the flow's first writes to the SQLite
# database, printed a "database is locked" traceback on some runs. Set it to true to keep it.
os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
# Prefect's temporary server waits 20 s by default; a busy 2-core machine has needed more.
os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", str(STARTUP_TIMEOUT_S))

app = typer.Typer(
    name="selfpose",
    help="Self-learning 6DoF object pose estimation for RGB-D data.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


@app.callback()
def _root() -> None:
    """Keep ``selfpose VERB`` a group even while one verb is registered (typer would
    otherwise collapse a single command into the bare program)."""


def preload(*modules: str) -> None:
    """Import a verb's heavy modules (Prefect, MLflow, the flows) with the cyclic garbage
    collector paused, then freeze all that is loaded out of its reach (``gc.freeze``).

    Importing them makes a few hundred thousand objects that live as long as the process;
    left to the collector, each full collection during the imports and the run walks all of
    them again (about 0.6 s of a cached ``selfpose round``). Collection goes on as usual for
    what the command itself allocates."""
    enabled = gc.isenabled()
    gc.disable()
    try:
        for m in modules:
            importlib.import_module(m)
    finally:
        gc.freeze()
        if enabled:
            gc.enable()


# Each verb module registers its commands on ``app`` when imported.
from selfpose.cli import (  # noqa: E402
    annotate,
    capture_import,
    overlay,
    review,
    selflearn,
    synth,
    train,
)

__all__ = ["annotate", "capture_import", "overlay", "review", "selflearn", "synth", "train", "app", "main", "preload"]


def main() -> None:
    """Console entry point: run the app, turning bad input into one line and exit 2."""
    try:
        _run()
    finally:
        # The process ends here: spare the interpreter a last collection over every module
        # loaded (up to 0.9 s after a round). atexit handlers (Prefect's log and event
        # workers, MLflow's) still run; the project closes what it writes itself.
        gc.freeze()


def _run() -> None:
    try:
        app(standalone_mode=False)
    except InputError as err:
        print(f"selfpose: error: {err}", file=sys.stderr)
        sys.exit(2)
    except typer.Exit as e:
        sys.exit(e.exit_code)
    except typer.Abort:
        print("selfpose: aborted", file=sys.stderr)
        sys.exit(130)
    except Exception as err:  # usage errors
        import click

        # typer >= 0.29 raises its vendored click's exceptions (typer._click), not click's.
        usage_errors = (click.ClickException, getattr(typer, "TyperException", click.ClickException))
        if isinstance(err, usage_errors) and hasattr(err, "show"):
            err.show()
            sys.exit(2)
        raise


if __name__ == "__main__":
    # Under ``python -m`` this file runs as __main__, but the verb modules register on the
    # imported ``selfpose.cli.app``: run that one.
    from selfpose.cli.app import main as _main

    _main()
