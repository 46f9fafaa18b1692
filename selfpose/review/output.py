"""What an annotation output (``selfpose annotate ... --out OUT``) holds for a review.

``OUT/summary.json`` names the run's Parquet tables (``tables.frames``, ``tables.labels``),
the scene and the models folder; the labels table carries the quality fields per label;
``OUT/mask_visib/`` holds the visible masks of the accepted labels. Nothing is re-computed
here.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from selfpose.errors import InputError


@dataclass
class AnnotationOutput:
    """An annotation output folder, read.

    frames: frames-table rows (schema FRAMES) by frame id, stage-1-rejected ones included;
    labels: labels-table rows (schema LABELS) by frame id, in instance order;
    labels_version: the labels table's content version (keys the image cache);
    models_dir: BOP models folder (None when neither summary.json nor the caller names one).
    """

    out_dir: Path
    summary: dict
    frames: dict[int, dict]
    labels: dict[int, list[dict]]
    labels_version: str
    models_dir: Path | None

    @property
    def scene_id(self) -> str:
        return str(self.summary.get("scene_id", self.out_dir.name))

    @property
    def frame_ids(self) -> list[int]:
        """Frames that have label rows (stage-1-rejected frames have none), ascending."""
        return sorted(self.labels)

    @property
    def stage1_rejected(self) -> dict[int, str]:
        """Frames dropped in stage 1, with the reason."""
        return {f: r["reject_reason"] for f, r in self.frames.items() if not r["accepted"]}


def check_output_dir(out_dir: str | Path) -> Path:
    """``OUT/summary.json`` of an annotation output; InputError naming the problem if
    ``out_dir`` is missing or is not one (cheap: reads no table)."""
    out = Path(out_dir)
    if not out.is_dir():
        raise InputError(out, "annotation output folder not found")
    s = out / "summary.json"
    if not s.is_file():
        raise InputError(s, "not an annotation output (no summary.json; run `selfpose annotate ... --out` first)")
    return s


def open_output(out_dir: str | Path, models_dir: str | Path | None = None) -> AnnotationOutput:
    """Read an annotation output; ``models_dir`` overrides the one summary.json names."""
    from selfpose.io.files import read_json
    from selfpose.io.schemas import FRAMES, LABELS
    from selfpose.io.store import read_table

    out = Path(out_dir)
    spath = check_output_dir(out)
    summary = read_json(spath)
    tables = summary.get("tables") if isinstance(summary, dict) else None
    if not isinstance(tables, dict) or not all(isinstance(tables.get(k), dict) for k in ("frames", "labels")):
        raise InputError(spath, "not an annotation summary (no tables.frames / tables.labels)")

    def table_path(name: str) -> Path:
        p = Path(tables[name]["path"])
        # the run's tables live in OUT/tables/; follow the output if it was moved
        local = out / "tables" / name / p.name
        return local if local.is_file() else p

    frames = {int(r["frame_id"]): r for r in read_table(table_path("frames"), FRAMES).to_pylist()}
    labels: dict[int, list[dict]] = {}
    for r in read_table(table_path("labels"), LABELS).to_pylist():
        labels.setdefault(int(r["frame_id"]), []).append(r)
    md = models_dir if models_dir is not None else summary.get("models_dir")
    md = Path(md) if md else None
    if md is not None and not md.is_dir():
        raise InputError(md, "models directory not found (pass --models)")
    return AnnotationOutput(out, summary, frames, labels, str(tables["labels"].get("version", "")), md)
