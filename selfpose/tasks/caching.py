"""Cache keys on input content: a re-run with the same inputs skips a finished task.

A key is the sha256 of the task's name, the digest of the library code it runs, and a
token per parameter: configs by their digest, table references by their content
version, folders and files by the digest of their bytes, anything else by ``repr``.
"""

from __future__ import annotations

import functools
import hashlib
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

from prefect.context import TaskRunContext

from selfpose.config import Strict
from selfpose.io.files import file_digest, tree_digest

LIBRARY_DIR = Path(__file__).resolve().parent.parent


@functools.cache
def code_digest(*packages: str) -> str:
    """sha256 over the ``*.py`` sources of the named ``selfpose`` sub-packages (or modules),
    read once per process: the code a process runs is the code it imported at its start."""
    h = hashlib.sha256()
    for name in packages:
        p = LIBRARY_DIR / name
        h.update((tree_digest(p, "**/*.py") if p.is_dir() else file_digest(p.with_suffix(".py"))).encode())
    return h.hexdigest()


def param_token(name: str, value: Any, dirs: set[str], files: set[str]) -> str:
    """The cache token of one parameter (see module doc)."""
    if value is None:
        return "none"
    if isinstance(value, Strict):
        return f"{type(value).__name__}:{value.digest()}"
    if isinstance(value, dict) and "version" in value and "path" in value:
        return f"table:{value.get('name')}:{value['version']}"
    if name in dirs:
        return "tree:" + tree_digest(value)
    if name in files:
        return "file:" + file_digest(value) if Path(value).is_file() else "missing:" + str(value)
    return repr(value)


def scene_token(scene_dir: str | Path) -> str:
    """A fast content token of a BOP scene folder: the bytes of its JSON files (poses,
    cameras, labels) and the names and sizes of the others (images, masks), which are
    written once and never edited in place."""
    root = Path(scene_dir)
    h = hashlib.sha256(tree_digest(root, "**/*.json").encode())
    for p in sorted(root.rglob("*")):
        if p.is_file() and p.suffix != ".json":
            h.update(f"{p.relative_to(root)}:{p.stat().st_size};".encode())
    return h.hexdigest()


def content_cache_key(
    packages: Iterable[str], dirs: Iterable[str] = (), files: Iterable[str] = ()
) -> Callable[[TaskRunContext, dict[str, Any]], str]:
    """A Prefect ``cache_key_fn`` over the code of ``packages`` and the parameters'
    content; ``dirs``/``files`` name the parameters that are folders/files to hash."""
    pkgs, d, f = tuple(packages), set(dirs), set(files)

    def key(context: TaskRunContext, parameters: dict[str, Any]) -> str:
        h = hashlib.sha256()
        h.update(context.task.name.encode())
        h.update(code_digest(*pkgs).encode())
        for k in sorted(parameters):
            h.update(f"{k}={param_token(k, parameters[k], d, f)};".encode())
        return h.hexdigest()

    return key


def run_task(task: Any, outputs: Callable[[Any], Iterable[str | None]], refresh: bool = False,
             **kwargs: Any) -> tuple[Any, bool]:
    """Run ``task(**kwargs)``; returns (result, whether it came from the cache).

    A cached result that names files (``outputs(result)``) which no longer exist, because
    someone deleted the outputs, is not trusted: the task runs again with a refreshed cache."""
    state = (task.with_options(refresh_cache=True) if refresh else task)(**kwargs, return_state=True)
    result = state.result()
    cached = state.name == "Cached"
    if cached and not all(Path(p).exists() for p in outputs(result) if p):
        result, cached = task.with_options(refresh_cache=True)(**kwargs), False
    return result, cached
