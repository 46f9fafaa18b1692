"""Versioned Parquet artifact store (docs/architecture.md §4).

A table version is the sha256 of its content (schema + rows, Arrow IPC bytes), so
equal content gives the same version and a version is never overwritten. Tables
live at ``root/NAME/VERSION.parquet`` (zstd); ``root`` is a run-specific directory.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from selfpose.errors import InputError
from selfpose.io.files import atomic_write_bytes


@dataclass(frozen=True)
class TableRef:
    """A stored table version: its name, content hash and file path."""

    name: str
    version: str
    path: Path

    def to_json(self) -> dict[str, str]:
        return {"name": self.name, "version": self.version, "path": str(self.path)}


def table_digest(table: pa.Table) -> str:
    """sha256 hex of a table's schema and rows (Arrow IPC stream, deterministic)."""
    sink = pa.BufferOutputStream()
    with pa.ipc.new_stream(sink, table.schema) as writer:
        writer.write_table(table.combine_chunks())
    return hashlib.sha256(sink.getvalue().to_pybytes()).hexdigest()


def to_table(rows: list[dict[str, Any]] | dict[str, list[Any]], schema: pa.Schema) -> pa.Table:
    """Build a table with an explicit schema from row dicts or column lists."""
    if isinstance(rows, dict):
        return pa.Table.from_pydict(rows, schema=schema)
    return pa.Table.from_pylist(rows, schema=schema)


def write_table(root: str | Path, name: str, table: pa.Table) -> TableRef:
    """Store ``table`` as a new immutable version under ``root/name/``.

    If that exact content is already stored, the existing file is kept untouched.
    The write is atomic (temp file + rename).
    """
    version = table_digest(table)[:16]
    path = Path(root) / name / f"{version}.parquet"
    if not path.exists():
        sink = pa.BufferOutputStream()
        pq.write_table(table, sink, compression="zstd")
        atomic_write_bytes(path, sink.getvalue().to_pybytes())
    return TableRef(name=name, version=version, path=path)


def read_table(path: str | Path, schema: pa.Schema | None = None) -> pa.Table:
    """Read a stored table; with ``schema``, check that its columns match it."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "table file not found")
    try:
        table = pq.read_table(path)
    except (pa.ArrowInvalid, OSError) as err:
        raise InputError(path, f"not a readable Parquet table ({err})") from None
    if schema is not None and not table.schema.equals(schema, check_metadata=False):
        missing = set(schema.names) - set(table.schema.names)
        raise InputError(path, f"table schema differs from the expected one (missing: {sorted(missing)})")
    return table


def latest_version(root: str | Path, name: str) -> TableRef | None:
    """The most recently written version of a table under ``root``, or None."""
    d = Path(root) / name
    files = sorted(d.glob("*.parquet"), key=lambda p: p.stat().st_mtime) if d.is_dir() else []
    if not files:
        return None
    return TableRef(name=name, version=files[-1].stem, path=files[-1])
