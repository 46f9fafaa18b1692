"""Fault tests (issue 19): a full disk on an artifact write.

The disk is a real small filesystem: a tmpfs mounted for the test (``mount -t tmpfs -o
size=...``; needs root, skipped where mounting is not permitted). The same guarantee is
checked where any user runs the tests with a real per-process file size limit
(``RLIMIT_FSIZE``, which makes a write that goes past it fail with EFBIG). Either way: the
write fails with one clear line naming the file (:class:`selfpose.io.files.WriteError`, for
the command line exit status 2), nothing partial is left, earlier versions stay readable.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
from faults_common import assert_nothing_partial, child_env, cli

from selfpose.io.files import WriteError, atomic_write_json, read_json
from selfpose.io.store import latest_version, read_table, write_table

REPO = Path(__file__).resolve().parent.parent


def _mount_tmpfs(d: Path, size: str) -> None:
    d.mkdir(parents=True, exist_ok=True)
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(d)], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({r.stderr.strip()}); test_write_past_a_file_size_limit covers it")


@pytest.fixture
def small_disk(tmp_path: Path):
    d = tmp_path / "disk"
    _mount_tmpfs(d, "1m")
    yield d
    subprocess.run(["umount", str(d)], check=False)


def _points(n: int, seed: int = 0) -> pa.Table:
    return pa.table({"x": np.random.default_rng(seed).random(n), "y": np.random.default_rng(seed + 1).random(n)})


def test_table_that_does_not_fit_keeps_earlier_versions(small_disk: Path) -> None:
    small = _points(1000)
    ref = write_table(small_disk, "points", small)
    atomic_write_json(small_disk / "summary.json", {"points": ref.to_json()})
    big = _points(300_000, seed=1)  # ~4.8 MB of random doubles: does not fit in 1 MB
    with pytest.raises(WriteError) as err:
        write_table(small_disk, "points", big)
    msg = str(err.value)
    assert "\n" not in msg and msg.startswith(str(small_disk / "points") + "/") and "No space left" in msg, msg
    with pytest.raises(WriteError, match="summary.json: could not write"):  # an overwrite that does not fit
        atomic_write_json(small_disk / "summary.json", {"points": ref.to_json(), "pad": "x" * 2_000_000})
    assert read_table(ref.path).equals(small)
    assert latest_version(small_disk, "points") == ref
    assert sorted(p.name for p in (small_disk / "points").iterdir()) == [ref.path.name]
    assert read_json(small_disk / "summary.json") == {"points": ref.to_json()}
    assert_nothing_partial(small_disk)


def test_write_past_a_file_size_limit(tmp_path: Path) -> None:
    """Where no filesystem can be mounted: RLIMIT_FSIZE in a child process (EFBIG)."""
    code = textwrap.dedent("""
        import resource, sys
        import numpy as np, pyarrow as pa
        from selfpose.io.files import WriteError
        from selfpose.io.store import write_table
        root = sys.argv[1]
        print(write_table(root, "points", pa.table({"x": np.arange(1000.0)})).path)
        resource.setrlimit(resource.RLIMIT_FSIZE, (200_000, 200_000))
        try:
            write_table(root, "points", pa.table({"x": np.random.default_rng(0).random(300_000)}))
        except WriteError as err:
            print(err)
            sys.exit(3)
    """)
    r = subprocess.run([sys.executable, "-c", code, str(tmp_path)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 3, r.stdout + r.stderr
    first, msg = r.stdout.strip().splitlines()
    assert msg.startswith(str(tmp_path / "points") + "/") and "File too large" in msg, msg
    assert read_table(first).column("x").to_pylist() == list(np.arange(1000.0))
    assert [p.name for p in (tmp_path / "points").iterdir()] == [Path(first).name]
    assert_nothing_partial(tmp_path)


@pytest.mark.slow
def test_annotate_on_a_full_disk_exits_2_and_keeps_earlier_output(prefect_server, tmp_path: Path) -> None:
    """``selfpose annotate`` of a second scene onto a disk that the first one nearly filled:
    exit 2 with one line naming the file; the first scene's output intact and readable."""
    from annotate_scene import make_scene

    s = make_scene(tmp_path / "data", n_frames=6, arc_deg=15.0, seed=3, scene_name="a")
    disk = tmp_path / "disk"
    _mount_tmpfs(disk, "64m")
    try:
        def annotate(name: str) -> subprocess.CompletedProcess:
            return subprocess.run(cli("annotate", str(s.scene_dir), "--models", str(s.models_dir), "--out",
                                      str(disk / name), "--init-poses", str(s.init_poses), "--camera-poses", "device"),
                                  env=child_env(), cwd=REPO, capture_output=True, text=True, timeout=300)

        r = annotate("a")
        assert r.returncode == 0, r.stderr
        used = sum(p.stat().st_size for p in disk.rglob("*") if p.is_file())
        subprocess.run(["mount", "-o", f"remount,size={used + used // 2}", str(disk)], check=True)
        before = {str(p): p.read_bytes() for p in (disk / "a").rglob("*") if p.is_file()}
        r = annotate("b")
        assert r.returncode == 2, r.stderr[-4000:]
        last = r.stderr.strip().splitlines()[-1]
        assert last.startswith(f"selfpose: error: {disk / 'b'}/") and "No space left on device" in last, r.stderr
        assert "Traceback" not in r.stderr.split("selfpose: error:")[-1]
        after = {str(p): p.read_bytes() for p in (disk / "a").rglob("*") if p.is_file()}
        assert after == before
        n = assert_nothing_partial(disk)
        assert n["parquet"] >= 8
        assert json.loads((disk / "a" / "summary.json").read_text())["frames_labelled"] == 6
    finally:
        subprocess.run(["umount", str(disk)], check=False)
