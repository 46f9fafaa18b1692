"""Shared benchmark helpers: machine info and result files under ``benchmarks/results``."""

from __future__ import annotations

import datetime as _dt
import os
import platform
import sys
from importlib import metadata
from pathlib import Path
from typing import Any

from selfpose.io.files import atomic_write_json, atomic_write_text

RESULTS_DIR = Path(__file__).resolve().parent / "results"


def protocol_stages() -> list:
    """The three simulated captured stages of ``bench_annotate`` and ``bench_pose`` (389 / 415
    / 429 frames, the protocol's sizes), which differ from the simulation in light alone:
    plainer than the shipped ``sim.stages``, which also shift the object's appearance."""
    from selfpose.config import AppearanceConfig, StageConfig

    return [StageConfig(name=f"stage{i + 1}", n_frames=n, seed=i + 1, appearance=AppearanceConfig(light_intensity=li))
            for i, (n, li) in enumerate(((389, 0.6), (415, 1.4), (429, 0.9)))]


def _version(dist: str) -> str | None:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return None


def machine_info() -> dict[str, Any]:
    """CPU count, load average, platform, Python and key library versions, UTC date."""
    return {
        "cpu_count": os.cpu_count(),
        "load_avg_1m": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "python": sys.version.split()[0],
        "torch": _version("torch"),
        "open3d": _version("open3d-cpu") or _version("open3d"),
        "mujoco": _version("mujoco"),
        "numpy": _version("numpy"),
        "date": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
    }


def write_results(name: str, records: list[dict[str, Any]], markdown_table: str) -> Path:
    """Write ``results/NAME.json`` ({name, machine, records}) and ``results/NAME.md`` (the
    table with a machine line); returns the JSON path. Both writes are atomic."""
    machine = machine_info()
    path = atomic_write_json(RESULTS_DIR / f"{name}.json", {"name": name, "machine": machine, "records": records})
    head = (
        f"# {name}\n\n{machine['date']}, {machine['cpu_count']} CPUs (load {machine['load_avg_1m']:.2f}), "
        f"{machine['platform']}, Python {machine['python']}, torch {machine['torch']}, open3d {machine['open3d']}\n\n"
    )
    atomic_write_text(RESULTS_DIR / f"{name}.md", head + markdown_table.rstrip() + "\n")
    return path


def markdown(rows: list[dict[str, Any]], columns: list[str]) -> str:
    """A GitHub markdown table of ``rows`` with the given ``columns`` (floats to 3 significant digits)."""

    def fmt(v: Any) -> str:
        return f"{v:.3g}" if isinstance(v, float) else str(v)

    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(fmt(r.get(c, "")) for c in columns) + " |" for r in rows]
    return "\n".join(lines)
