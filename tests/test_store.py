"""Versioned Parquet store: content-hash versions, never overwriting, explicit schemas,
bad files as InputError."""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from selfpose.errors import InputError
from selfpose.geometry import look_at, transform_from_list, transform_to_list
from selfpose.io import schemas
from selfpose.io.store import latest_version, read_table, table_digest, to_table, write_table


def frame_rows(n: int = 3, accepted: bool = True) -> list[dict]:
    return [
        {
            "scene_id": "stage1",
            "frame_id": i,
            "rgb_path": f"scenes/stage1/rgb/{i:06d}.png",
            "depth_path": f"scenes/stage1/depth/{i:06d}.png",
            "width": 320,
            "height": 288,
            "cam_K": [252.0, 0.0, 159.5, 0.0, 252.0, 143.5, 0.0, 0.0, 1.0],
            "depth_scale_m": 0.0001,
            "T_world_cam": transform_to_list(look_at([1.0 + i, -1.0, 1.5], [0, 0, 0])) if i % 2 == 0 else None,
            "valid_depth_fraction": 0.9 - 0.01 * i,
            "accepted": accepted,
            "reject_reason": None,
        }
        for i in range(n)
    ]


def hidden_files(d: Path) -> list[str]:
    return sorted(p.name for p in d.rglob("*") if p.name.startswith("."))


def test_round_trip_keeps_schema_and_values(tmp_path: Path) -> None:
    table = to_table(frame_rows(), schemas.FRAMES)
    ref = write_table(tmp_path, "frames", table)
    assert ref.path == tmp_path / "frames" / f"{ref.version}.parquet"
    assert len(ref.version) == 16 and ref.version == table_digest(table)[:16]
    back = read_table(ref.path, schemas.FRAMES)
    assert back.schema.equals(schemas.FRAMES, check_metadata=False)
    assert back.equals(table)
    rows = back.to_pylist()
    assert rows[1]["T_world_cam"] is None
    np.testing.assert_array_equal(
        transform_from_list(rows[2]["T_world_cam"]), look_at([3.0, -1.0, 1.5], [0, 0, 0])
    )
    assert ref.to_json() == {"name": "frames", "version": ref.version, "path": str(ref.path)}
    assert hidden_files(tmp_path) == []


def test_same_content_same_version_and_file_untouched(tmp_path: Path) -> None:
    ref1 = write_table(tmp_path, "frames", to_table(frame_rows(), schemas.FRAMES))
    past = time.time() - 1000
    os.utime(ref1.path, (past, past))
    mtime, inode = ref1.path.stat().st_mtime_ns, ref1.path.stat().st_ino
    # Built again, from column lists and in two chunks: same content, same version.
    cols = to_table(frame_rows(), schemas.FRAMES).to_pydict()
    chunked = pa.concat_tables(
        [to_table({k: v[:1] for k, v in cols.items()}, schemas.FRAMES),
         to_table({k: v[1:] for k, v in cols.items()}, schemas.FRAMES)]
    )
    ref2 = write_table(tmp_path, "frames", chunked)
    assert ref2 == ref1
    assert ref1.path.stat().st_mtime_ns == mtime and ref1.path.stat().st_ino == inode
    assert len(list((tmp_path / "frames").iterdir())) == 1


def test_different_content_new_version_old_kept(tmp_path: Path) -> None:
    t1 = to_table(frame_rows(), schemas.FRAMES)
    t2 = to_table(frame_rows(accepted=False), schemas.FRAMES)
    ref1 = write_table(tmp_path, "frames", t1)
    before = ref1.path.read_bytes()
    past = time.time() - 1000
    os.utime(ref1.path, (past, past))
    ref2 = write_table(tmp_path, "frames", t2)
    assert ref2.version != ref1.version and ref2.path != ref1.path
    assert ref1.path.read_bytes() == before
    assert read_table(ref1.path).equals(t1) and read_table(ref2.path).equals(t2)
    assert sorted(p.stem for p in (tmp_path / "frames").glob("*.parquet")) == sorted([ref1.version, ref2.version])
    assert latest_version(tmp_path, "frames") == ref2
    assert latest_version(tmp_path, "nothing") is None


def test_version_depends_on_schema_not_only_values(tmp_path: Path) -> None:
    a = pa.table({"x": pa.array([1, 2, 3], pa.int64())})
    b = pa.table({"x": pa.array([1, 2, 3], pa.int32())})
    c = pa.table({"y": pa.array([1, 2, 3], pa.int64())})
    assert len({table_digest(a), table_digest(b), table_digest(c)}) == 3
    assert table_digest(a) == table_digest(pa.table({"x": pa.array([1, 2, 3], pa.int64())}))


def test_to_table_enforces_the_schema() -> None:
    with pytest.raises((pa.ArrowInvalid, pa.ArrowTypeError, TypeError)):
        to_table([{"stage": "a", "seconds": "slow", "frames": 1}], schemas.TIMINGS)
    bad = frame_rows(1)
    bad[0]["T_world_cam"] = [1.0] * 15  # a transform is 16 floats
    with pytest.raises((pa.ArrowInvalid, pa.ArrowTypeError, ValueError)):
        to_table(bad, schemas.FRAMES)


def test_read_table_schema_mismatch(tmp_path: Path) -> None:
    ref = write_table(tmp_path, "timings", to_table([{"stage": "synth", "seconds": 1.5, "frames": 10}], schemas.TIMINGS))
    assert read_table(ref.path, schemas.TIMINGS).num_rows == 1
    with pytest.raises(InputError) as err:
        read_table(ref.path, schemas.FRAMES)
    assert str(err.value).startswith(str(ref.path))
    assert "schema differs" in str(err.value) and "'scene_id'" in str(err.value)
    # Same names, other types: also a mismatch.
    other = pa.schema([("stage", pa.string()), ("seconds", pa.float32()), ("frames", pa.int64())])
    with pytest.raises(InputError, match="schema differs"):
        read_table(ref.path, other)


def test_corrupt_and_missing_tables(tmp_path: Path) -> None:
    ref = write_table(tmp_path, "timings", to_table([{"stage": "a", "seconds": 1.0, "frames": 1}], schemas.TIMINGS))
    truncated = tmp_path / "truncated.parquet"
    truncated.write_bytes(ref.path.read_bytes()[: ref.path.stat().st_size // 2])
    with pytest.raises(InputError, match="not a readable Parquet table") as err:
        read_table(truncated)
    assert str(err.value).startswith(str(truncated)) and "\n" not in str(err.value)
    junk = tmp_path / "junk.parquet"
    junk.write_bytes(b"PAR1 this is not parquet PAR1")
    with pytest.raises(InputError, match="not a readable Parquet table"):
        read_table(junk)
    with pytest.raises(InputError, match="table file not found"):
        read_table(tmp_path / "nope.parquet")


def test_written_file_is_plain_zstd_parquet(tmp_path: Path) -> None:
    ref = write_table(tmp_path, "cloud", to_table(
        {c: [0.5, 1.5] if c in "xyz" or c.startswith("n") else [1, 2] for c in schemas.FUSED_CLOUD.names},
        schemas.FUSED_CLOUD,
    ))
    meta = pq.ParquetFile(ref.path).metadata
    assert meta.num_rows == 2
    assert meta.row_group(0).column(0).compression == "ZSTD"
