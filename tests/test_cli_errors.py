"""The ``selfpose`` command line: every registered verb answers --help; usage errors and
bad input end with one line on stderr and exit status 2 (docs/architecture.md §5).

Verbs are read from the typer app at test time, so verbs added later are covered too.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import typer.main
from typer.core import TyperGroup

from selfpose.cli.app import app

REPO_ROOT = Path(__file__).resolve().parent.parent
CONSOLE_SCRIPT = Path(sys.executable).parent / "selfpose"


def run_cli(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "selfpose.cli.app", *args],
        capture_output=True, text=True, timeout=timeout, cwd=REPO_ROOT,
    )


def registered_verbs() -> list[str]:
    cmd = typer.main.get_command(app)
    assert isinstance(cmd, TyperGroup), "selfpose must be a group of verbs (selfpose VERB ...)"
    return sorted(cmd.commands)


VERBS = registered_verbs()


def test_at_least_one_verb_is_registered() -> None:
    assert VERBS, "no verbs registered on selfpose.cli.app:app"


def test_top_level_help_lists_every_verb() -> None:
    res = run_cli("--help")
    assert res.returncode == 0, res.stderr
    assert "Usage:" in res.stdout
    for verb in VERBS:
        assert verb in res.stdout


@pytest.mark.skipif(not CONSOLE_SCRIPT.exists(), reason="console script not installed next to python")
def test_console_script_help() -> None:
    res = subprocess.run([str(CONSOLE_SCRIPT), "--help"], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert all(verb in res.stdout for verb in VERBS)


@pytest.mark.parametrize("verb", VERBS)
def test_each_verb_has_help(verb: str) -> None:
    res = run_cli(verb, "--help")
    assert res.returncode == 0, res.stderr
    assert f"selfpose {verb}" in res.stdout or f"{verb} [OPTIONS]" in res.stdout
    assert "Traceback" not in res.stderr


def test_unknown_verb_is_a_usage_error() -> None:
    res = run_cli("no-such-verb")
    assert res.returncode == 2
    assert "no-such-verb" in res.stderr
    assert "Traceback" not in res.stderr


def test_input_error_is_one_line_and_exit_2(tmp_path: Path) -> None:
    # A throwaway verb on the real app, run through the real entry point main().
    script = tmp_path / "run.py"
    script.write_text(textwrap.dedent(
        """
        import sys
        from selfpose.cli.app import app, main
        from selfpose.io.bop import read_scene_camera

        @app.command("probe-bad-input")
        def probe(scene: str) -> None:
            read_scene_camera(scene)

        sys.argv = ["selfpose", "probe-bad-input", sys.argv[1]]
        main()
        """
    ))
    scene = tmp_path / "scene"
    scene.mkdir()
    (scene / "scene_camera.json").write_text('{"0": {"cam_K": [1, 2, 3]}}')
    res = subprocess.run([sys.executable, str(script), str(scene)], capture_output=True, text=True,
                         timeout=120, cwd=REPO_ROOT)
    assert res.returncode == 2, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1, res.stderr
    assert lines[0].startswith("selfpose: error: ")
    assert "scene_camera.json" in lines[0] and "cam_K" in lines[0]
