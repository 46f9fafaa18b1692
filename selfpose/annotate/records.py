"""The small record each stage returns: table references, seconds, frames (JSON-able)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from selfpose.io.store import TableRef


@dataclass
class StageRecord:
    """Result of one stage: ``tables`` name -> TableRef, wall ``seconds``, ``frames`` handled,
    and ``extra`` small JSON values (counts, paths)."""

    stage: str
    tables: dict[str, TableRef]
    seconds: float
    frames: int
    extra: dict[str, Any] = field(default_factory=dict)

    def ref(self, name: str) -> TableRef:
        return self.tables[name]

    def to_json(self) -> dict[str, Any]:
        return {
            "stage": self.stage,
            "tables": {k: v.to_json() for k, v in self.tables.items()},
            "seconds": self.seconds,
            "frames": self.frames,
            "extra": self.extra,
        }

    @staticmethod
    def from_json(d: dict[str, Any]) -> StageRecord:
        tables = {k: TableRef(v["name"], v["version"], Path(v["path"])) for k, v in d["tables"].items()}
        return StageRecord(d["stage"], tables, float(d["seconds"]), int(d["frames"]), dict(d.get("extra", {})))
