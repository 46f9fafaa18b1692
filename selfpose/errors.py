"""Errors for bad input: each names the file and the problem in one line (docs/architecture.md §5)."""

from __future__ import annotations

from pathlib import Path


class InputError(Exception):
    """Bad user input: a missing, corrupt or inconsistent file, or an invalid value.

    ``str(err)`` is the one line the command line prints before exiting with status 2.
    """

    def __init__(self, source: str | Path, problem: str) -> None:
        self.source = str(source)
        self.problem = problem
        super().__init__(f"{self.source}: {problem}")

    def __reduce__(self):  # picklable with its two arguments: it crosses processes (Dask workers, Prefect results)
        return type(self), (self.source, self.problem)
