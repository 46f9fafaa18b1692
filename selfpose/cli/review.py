"""``selfpose review OUT_DIR``: a local web page over an annotation output where a person
accepts or rejects labels; the decisions are the ``--selection`` file of the next
``selfpose annotate`` run (DESIGN.md §5). The server (FastAPI, uvicorn) loads with the command."""

from __future__ import annotations

import socket
from pathlib import Path

import typer

from selfpose.cli.app import app
from selfpose.errors import InputError


def _check_port(host: str, port: int) -> None:
    """InputError when ``host:port`` cannot be bound (in use, or not a valid port)."""
    if not 0 < port < 65536:
        raise InputError("--port", f"must be 1-65535, got {port}")
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind((host, port))
        except OSError as err:
            raise InputError("--port", f"cannot listen on {host}:{port} ({err.strerror})") from None


@app.command()
def review(
    out_dir: Path = typer.Argument(..., help="annotation output folder (selfpose annotate --out)"),
    port: int = typer.Option(8765, "--port", help="port of the local web page"),
    host: str = typer.Option("127.0.0.1", "--host", help="address to listen on"),
    selection: Path | None = typer.Option(None, "--selection",
                                          help="selection file to write (default OUT_DIR/selection.json)"),
    models: Path | None = typer.Option(None, "--models", help="BOP models folder (default: the one summary.json names)"),
) -> None:
    """Serve a page to accept or reject labels frame by frame (keys j/k, a/r); decisions are
    written to the selection file at once, and review time to review_summary.json beside it.
    Apply them with `selfpose annotate ... --out OUT_DIR --selection OUT_DIR/selection.json`."""
    from selfpose.review.output import check_output_dir, open_output

    check_output_dir(out_dir)
    output = open_output(out_dir, models)
    if output.models_dir is None:
        raise InputError(out_dir / "summary.json", "names no models folder: pass --models DIR")
    sel = selection if selection is not None else out_dir / "selection.json"
    from selfpose.review.selection import load_selection

    load_selection(sel)  # a malformed existing file: one line, exit 2, before serving
    _check_port(host, port)
    from selfpose.review.server import serve

    typer.echo(f"reviewing {len(output.frame_ids)} frames of {output.scene_id} at http://{host}:{port}/ "
               f"(decisions -> {sel}; Ctrl-C to stop)")
    serve(output, sel, host, port)
