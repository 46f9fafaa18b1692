"""Cache keys on input content: a re-run with the same inputs skips a finished task.

A key is the sha256 of the task's name, the digest of the library code it runs (the
sources of every ``selfpose`` module its own module imports, found by reading the imports,
so an edit anywhere the task's code can reach invalidates it), and a token per parameter:
configs by their digest, table references by their content version, folders and files by
the digest of their bytes, anything else by ``repr``.
"""

from __future__ import annotations

import ast
import functools
import hashlib
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

from prefect.context import TaskRunContext

from selfpose.config import Strict
from selfpose.io.files import file_digest, tree_digest

LIBRARY_DIR = Path(__file__).resolve().parent.parent
PACKAGE = LIBRARY_DIR.name


def module_path(module: str, root: Path = LIBRARY_DIR) -> Path | None:
    """The source file of ``module`` (dotted, e.g. ``selfpose.pose.train``) inside the package
    at ``root``: ``x/y.py`` or ``x/y/__init__.py``; None when it is not a module of it."""
    parts = module.split(".")
    if parts[0] != root.name:
        return None
    base = root.joinpath(*parts[1:])
    for p in (base.with_suffix(".py"), base / "__init__.py"):
        if p.is_file():
            return p
    return None


def imported_modules(source: str, module: str, is_package: bool) -> set[str]:
    """Dotted names of every module an ``import`` or ``from ... import`` anywhere in ``source``
    (function bodies included: the tasks import their stage code lazily) may load, relative
    imports resolved against ``module``. ``from a import b`` yields ``a`` and ``a.b`` (``b``
    may be a submodule); every parent package of a name is included, as Python imports it."""
    out: set[str] = set()
    pkg = module.split(".") if is_package else module.split(".")[:-1]
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = pkg[: len(pkg) - node.level + 1]
                base = ".".join([*anchor, base] if base else anchor)
            names = [base] + [f"{base}.{a.name}" for a in node.names if a.name != "*"]
        else:
            continue
        for name in names:
            parts = name.split(".")
            out.update(".".join(parts[: i + 1]) for i in range(len(parts)))
    return out


def import_closure(module: str, root: Path = LIBRARY_DIR) -> dict[str, Path]:
    """Every module of the package at ``root`` that ``module`` imports, directly or through
    the modules it imports, ``module`` itself included: {dotted name: source file}."""
    seen: dict[str, Path] = {}
    todo = [module]
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        path = module_path(name, root)
        if path is None:
            continue
        seen[name] = path
        todo.extend(imported_modules(path.read_text(), name, path.name == "__init__.py") - seen.keys())
    return seen


@functools.cache
def code_digest(module: str) -> str:
    """sha256 over the sources of :func:`import_closure` of ``module`` (sorted by name), read
    once per process: the code a process runs is the code it imported at its start."""
    h = hashlib.sha256()
    for name, path in sorted(import_closure(module).items()):
        h.update(f"{name}:{file_digest(path)};".encode())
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
        return "tree:" + content_digest(value)
    if name in files:
        return "file:" + file_digest(value) if Path(value).is_file() else "missing:" + str(value)
    return repr(value)


RACY_S = 2.0
"""Seconds a file must be older than its hash for :func:`content_digest` to memoise it."""
_TREE_DIGESTS: dict[tuple, str] = {}


def content_digest(root: str | Path) -> str:
    """:func:`~selfpose.io.files.tree_digest` of the folder ``root`` (every file's bytes),
    computed once per process for a given listing: the memo is keyed on each file's relative
    path, size, inode and modification time, so a flow whose tasks all hash the same scene
    reads its images once, and a file written again is read again. As in git's index, a
    listing with a file modified less than ``RACY_S`` before the hash is not memoised: a
    rewrite within the file system's timestamp granularity would leave its key unchanged."""
    root = Path(root)
    now_ns = time.time_ns()
    listing = tuple((str(q.relative_to(root)), st.st_size, st.st_ino, st.st_mtime_ns)
                    for q in sorted(root.rglob("*")) if q.is_file() and not q.name.startswith(".")
                    for st in (q.stat(),))
    key = (str(root.resolve()), listing)
    if key in _TREE_DIGESTS:
        return _TREE_DIGESTS[key]
    digest = tree_digest(root)
    if all(now_ns - mtime > RACY_S * 1e9 for *_, mtime in listing):
        _TREE_DIGESTS[key] = digest
    return digest


def scene_token(scene_dir: str | Path) -> str:
    """The content token of a BOP scene folder: :func:`content_digest` of every file in it,
    images included (an image rewritten with the same name and size is a new scene)."""
    return content_digest(scene_dir)


def content_cache_key(
    dirs: Iterable[str] = (), files: Iterable[str] = ()
) -> Callable[[TaskRunContext, dict[str, Any]], str]:
    """A Prefect ``cache_key_fn`` over the task's code (:func:`code_digest` of the module that
    defines it) and the parameters' content; ``dirs``/``files`` name the parameters that are
    folders/files to hash."""
    d, f = set(dirs), set(files)

    def key(context: TaskRunContext, parameters: dict[str, Any]) -> str:
        h = hashlib.sha256()
        h.update(context.task.name.encode())
        h.update(code_digest(context.task.fn.__module__).encode())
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
