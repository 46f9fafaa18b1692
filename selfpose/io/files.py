"""Atomic file writes and content hashes.

Every write goes to a temporary file in the destination folder and is then
renamed over the target, so a reader never sees half a file and a crash never
destroys what was there before.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from selfpose.errors import InputError


class WriteError(InputError, OSError):
    """A file could not be written (a full disk, a file size limit, no permission): names the
    file and the reason in one line. Nothing was written to the file and what it held before
    is kept. An :class:`InputError` (the command line prints it and exits 2) and an OSError."""

    def __init__(self, path: str | Path, err: OSError) -> None:
        super().__init__(path, f"could not write the file: {err.strerror or err} (errno {err.errno}); "
                               "nothing was written to it and what was there before is kept")
        self.errno, self.strerror, self.filename = err.errno, err.strerror, str(path)

    def __str__(self) -> str:
        return f"{self.source}: {self.problem}"

    def __reduce__(self):  # picklable (Prefect results, Dask workers) despite the two-argument __init__
        return _write_error, (self.filename, self.errno, self.strerror)


def _write_error(path: str, errno: int | None, strerror: str | None) -> WriteError:
    return WriteError(path, OSError(errno, strerror))


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (temp file + ``os.replace``); returns the path.

    A failed write (e.g. the disk is full) removes the temporary file and raises
    :class:`WriteError` naming ``path``; a file already at ``path`` is left as it was."""
    path = Path(path)
    tmp = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException as err:
        if tmp is not None:
            Path(tmp).unlink(missing_ok=True)
        if isinstance(err, OSError) and not isinstance(err, WriteError):
            raise WriteError(path, err) from err
        raise
    return path


def atomic_write_text(path: str | Path, text: str) -> Path:
    """Write UTF-8 text atomically."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: str | Path, obj: Any, indent: int | None = 2) -> Path:
    """Write JSON atomically (keys kept in insertion order)."""
    return atomic_write_text(path, json.dumps(obj, indent=indent) + "\n")


def read_json(path: str | Path) -> Any:
    """Read a JSON file; a missing or malformed file is an :class:`InputError`."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "file not found")
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise InputError(path, f"malformed JSON ({err})") from None


def write_png(path: str | Path, image: NDArray[Any]) -> Path:
    """Write a PNG atomically. RGB (H, W, 3) uint8 is given in RGB order; (H, W) uint8 or
    uint16 single channel as is."""
    img = np.asarray(image)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:
        raise OSError(f"could not encode PNG for {path}")
    return atomic_write_bytes(path, buf.tobytes())


def read_png(path: str | Path, color: bool) -> NDArray[Any]:
    """Read a PNG: ``color=True`` gives (H, W, 3) uint8 RGB, else the raw single channel
    (uint8 or uint16). Missing or unreadable files are :class:`InputError`."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "image file not found")
    flag = cv2.IMREAD_COLOR if color else cv2.IMREAD_UNCHANGED
    img = cv2.imread(str(path), flag)
    if img is None:
        raise InputError(path, "not a readable image (corrupt or truncated PNG)")
    if color:
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    if img.ndim == 3:
        raise InputError(path, f"expected a single-channel image, got {img.shape[2]} channels")
    return img


def file_digest(path: str | Path, chunk: int = 1 << 20) -> str:
    """sha256 hex digest of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def tree_digest(root: str | Path, pattern: str = "**/*") -> str:
    """sha256 over the relative paths, sizes and mtimes-independent contents of files under
    ``root`` matching ``pattern`` (sorted). Stable across copies of the same tree."""
    root = Path(root)
    h = hashlib.sha256()
    for p in sorted(q for q in root.glob(pattern) if q.is_file() and not q.name.startswith(".")):
        h.update(str(p.relative_to(root)).encode())
        h.update(file_digest(p).encode())
    return h.hexdigest()
