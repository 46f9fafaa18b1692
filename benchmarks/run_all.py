"""Run every ``benchmarks/bench_*.py`` module's ``main()``, or only the named ones:
``python -m benchmarks.run_all [NAME ...]`` (NAME = ``synth`` for ``bench_synth``)."""

from __future__ import annotations

import importlib
import sys
import time
from pathlib import Path


def available() -> list[str]:
    """Benchmark names (``bench_NAME.py`` files next to this one), sorted."""
    return sorted(p.stem.removeprefix("bench_") for p in Path(__file__).parent.glob("bench_*.py"))


def main(argv: list[str] | None = None) -> int:
    names = list(argv if argv is not None else sys.argv[1:]) or available()
    unknown = [n for n in names if n not in available()]
    if unknown:
        print(f"benchmarks: unknown benchmark(s) {unknown}; available: {available()}", file=sys.stderr)
        return 2
    for name in names:
        t0 = time.perf_counter()
        print(f"== bench_{name}", flush=True)
        importlib.import_module(f"benchmarks.bench_{name}").main()
        print(f"== bench_{name} done in {time.perf_counter() - t0:.1f} s", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
