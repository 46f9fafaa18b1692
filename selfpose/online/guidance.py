"""AR assembly-guidance specs: named parts, points, steps and arrows in an object's frame.

A guidance file is YAML (format documented in the README, "Guidance files")::

    format: selfpose-guidance/1
    obj_id: 1                      # the BOP object id it belongs to
    model: obj_000001.ply          # informational: the model it was placed on
    parts:
      tyre_fl:                     # part id: [a-z0-9_]+
        label: front-left tyre     # text drawn next to the part
        anchor: [0.2, 0.29, -0.05] # where its marker and label go, object frame, metres
        points:                    # optional further named markers on the part
          screw_1: [0.2, 0.31, -0.02]
    steps:
      - title: Loosen the front-left hub screws
        text: Undo the four screws on the front-left hub.
        highlight: [tyre_fl]       # part ids (or part.point ids) drawn highlighted
        arrows:
          - {start: [...], end: [...], label: pull}   # object frame, metres

All coordinates are in the object frame of the model (metres, BOP convention: the
frame the model's PLY vertices are given in). Unknown keys are errors; every error
names the file and the dotted key path (``steps.1.highlight.0``).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import numpy as np
import yaml
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from selfpose.errors import InputError

FORMAT = "selfpose-guidance/1"
_ID = re.compile(r"^[a-z0-9_]+$")

# Three finite coordinates, metres, object frame (a list of exactly 3 numbers in YAML).
Vec3 = Annotated[list[float], Field(min_length=3, max_length=3)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


def _finite(v: Vec3) -> Vec3:
    if not all(np.isfinite(v)):
        raise ValueError(f"coordinates must be finite, got {list(v)}")
    return v


class Part(_Strict):
    """A named part: a label, an anchor point and optional further named points (metres)."""

    label: str = Field(min_length=1)
    anchor: Vec3
    points: dict[str, Vec3] = Field(default_factory=dict)

    @field_validator("anchor")
    @classmethod
    def _anchor_finite(cls, v: Vec3) -> Vec3:
        return _finite(v)

    @field_validator("points")
    @classmethod
    def _points_ok(cls, v: dict[str, Vec3]) -> dict[str, Vec3]:
        for name, p in v.items():
            if not _ID.match(name):
                raise ValueError(f"point id {name!r} must match [a-z0-9_]+")
            _finite(p)
        return v


class Arrow(_Strict):
    """An arrow from ``start`` to ``end`` (object frame, metres), optional label."""

    start: Vec3
    end: Vec3
    label: str = ""

    @model_validator(mode="after")
    def _not_degenerate(self) -> Arrow:
        _finite(self.start)
        _finite(self.end)
        if np.linalg.norm(np.subtract(self.end, self.start)) < 1e-6:
            raise ValueError("arrow start and end coincide")
        return self


class Step(_Strict):
    """One assembly step: title, text, highlighted part (or ``part.point``) ids, arrows."""

    title: str = Field(min_length=1)
    text: str = ""
    highlight: list[str] = Field(default_factory=list)
    arrows: list[Arrow] = Field(default_factory=list)


class GuidanceSpec(_Strict):
    """A whole guidance file (see the module docstring)."""

    format: str = FORMAT
    obj_id: int = Field(gt=0)
    model: str = ""
    parts: dict[str, Part] = Field(min_length=1)
    steps: list[Step] = Field(default_factory=list)

    @field_validator("format")
    @classmethod
    def _format_known(cls, v: str) -> str:
        if v != FORMAT:
            raise ValueError(f"unknown format {v!r}, expected {FORMAT!r}")
        return v

    @field_validator("parts")
    @classmethod
    def _part_ids(cls, v: dict[str, Part]) -> dict[str, Part]:
        for pid in v:
            if not _ID.match(pid):
                raise ValueError(f"part id {pid!r} must match [a-z0-9_]+")
        return v

    def point_table(self) -> GuidancePoints:
        """All markers flattened: each part's anchor (``part``) and points (``part.point``)."""
        names: list[str] = []
        parts: list[str] = []
        xyz: list[list[float]] = []
        for pid, part in self.parts.items():
            names.append(pid)
            parts.append(pid)
            xyz.append(part.anchor)
            for name, p in part.points.items():
                names.append(f"{pid}.{name}")
                parts.append(pid)
                xyz.append(p)
        return GuidancePoints(names=names, part_ids=parts, points_obj=np.asarray(xyz, dtype=np.float64))

    def highlighted(self, step: int | None) -> set[str]:
        """Marker names highlighted by step ``step`` (0-based); a part id covers all its points."""
        if step is None or not self.steps:
            return set()
        out: set[str] = set()
        for ref in self.steps[step].highlight:
            if "." in ref:
                out.add(ref)
            else:
                out.add(ref)
                out.update(f"{ref}.{n}" for n in self.parts[ref].points)
        return out


@dataclass(frozen=True)
class GuidancePoints:
    """Flattened markers: ``names`` (M,), ``part_ids`` (M,), ``points_obj`` (M, 3) metres."""

    names: list[str]
    part_ids: list[str]
    points_obj: NDArray[np.float64]


def _check_refs(spec: GuidanceSpec) -> list[tuple[str, str]]:
    """(key path, problem) for each step highlight naming no part or point."""
    problems = []
    for i, step in enumerate(spec.steps):
        for j, ref in enumerate(step.highlight):
            pid, _, point = ref.partition(".")
            if pid not in spec.parts:
                problems.append((f"steps.{i}.highlight.{j}", f"unknown part {pid!r}"))
            elif point and point not in spec.parts[pid].points:
                problems.append((f"steps.{i}.highlight.{j}", f"part {pid!r} has no point {point!r}"))
    return problems


def guidance_from_dict(data: object, source: str = "<dict>") -> GuidanceSpec:
    """Validate a parsed YAML document; raises :class:`InputError` naming each key path."""
    if not isinstance(data, dict):
        raise InputError(source, "a guidance file must be a mapping at the top level")
    try:
        spec = GuidanceSpec.model_validate(data)
    except ValidationError as err:
        lines = []
        for e in err.errors():
            path = ".".join(str(p) for p in e["loc"]) or "<root>"
            lines.append(f"{path}: {e['msg']}")
        raise InputError(source, "; ".join(lines)) from None
    problems = _check_refs(spec)
    if problems:
        raise InputError(source, "; ".join(f"{k}: {m}" for k, m in problems))
    return spec


def load_guidance(path: str | Path) -> GuidanceSpec:
    """Read and validate a guidance YAML file (see the module docstring)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "guidance file not found")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as err:
        raise InputError(path, f"not valid YAML: {str(err).splitlines()[0]}") from None
    return guidance_from_dict(data, str(path))
