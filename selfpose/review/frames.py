"""Per-frame review records (quality fields of the frame's labels) and their sorting and
filtering, done on the server so the page stays plain.

A frame can hold several labels (one per object instance); its record takes the worst of
them: the lowest fitness and depth agreement, the largest multi-view disagreement.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

from selfpose.review.selection import Entry, frame_decision

# sortable quality fields: name -> (label column, worst-of aggregate, scale to display units)
QUALITY_FIELDS: dict[str, tuple[str, str, float]] = {
    "local_icp_fitness": ("local_icp_fitness", "min", 1.0),
    "global_icp_fitness": ("global_icp_fitness", "min", 1.0),
    "depth_agreement": ("depth_inlier_fraction", "min", 1.0),
    "multiview_agreement_mm": ("multiview_agreement_m", "max", 1000.0),
    "depth_residual_mm": ("depth_median_abs_residual_m", "max", 1000.0),
    "visib_fract": ("visib_fract", "min", 1.0),
}
SORT_KEYS = ("frame_id", *QUALITY_FIELDS)
LABEL_STATES = ("all", "accepted", "rejected")
DECISION_STATES = ("all", "undecided", "accepted", "rejected", "mixed")


def _finite(v: Any) -> float | None:
    return float(v) if isinstance(v, int | float) and math.isfinite(v) else None


def label_quality(label: Mapping[str, Any]) -> dict[str, float | None]:
    """One label row's quality fields in display units (None where not finite)."""
    out = {}
    for name, (col, _, scale) in QUALITY_FIELDS.items():
        v = _finite(label.get(col))
        out[name] = None if v is None else v * scale
    return out


def frame_record(frame_id: int, labels: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """The review record of one frame: ``frame_id``, ``n_labels``, ``n_accepted``,
    ``label_state`` (accepted: every label accepted, rejected: none, partial), the
    worst-of quality fields and the rejection reasons joined (``obj N: ...`` with several)."""
    rec: dict[str, Any] = {"frame_id": int(frame_id), "n_labels": len(labels),
                           "n_accepted": sum(bool(lab["accepted"]) for lab in labels)}
    rec["label_state"] = ("accepted" if labels and rec["n_accepted"] == len(labels)
                          else "rejected" if rec["n_accepted"] == 0 else "partial")
    quals = [label_quality(lab) for lab in labels]
    for name, (_, agg, _) in QUALITY_FIELDS.items():
        vals = [q[name] for q in quals if q[name] is not None]
        rec[name] = (min(vals) if agg == "min" else max(vals)) if vals else None
    reasons = [(int(lab["obj_id"]), lab["reject_reason"]) for lab in labels if lab["reject_reason"]]
    rec["reject_reason"] = "; ".join(r if len(labels) == 1 else f"obj {o}: {r}" for o, r in reasons)
    return rec


def frame_records(labels: Mapping[int, Sequence[Mapping[str, Any]]]) -> list[dict[str, Any]]:
    """Records of all frames, ascending frame id."""
    return [frame_record(f, labels[f]) for f in sorted(labels)]


def with_decisions(records: Iterable[Mapping[str, Any]], selection: Mapping[int, Entry]) -> list[dict[str, Any]]:
    """Records with ``decision`` (accepted / rejected / undecided / mixed) from the selection."""
    return [{**r, "decision": frame_decision(selection, r["frame_id"])} for r in records]


def sort_filter(
    records: Iterable[Mapping[str, Any]],
    sort: str = "frame_id",
    descending: bool = False,
    label_state: str = "all",
    decision: str = "all",
    field: str | None = None,
    min_value: float | None = None,
    max_value: float | None = None,
) -> list[dict[str, Any]]:
    """Records filtered (label state, decision, ``min_value <= field <= max_value``; a record
    without that field's value fails a bound) and sorted by ``sort`` (ties by frame id;
    missing values last in either order). ValueError for an unknown key or state."""
    if sort not in SORT_KEYS:
        raise ValueError(f"unknown sort key {sort!r} (one of {', '.join(SORT_KEYS)})")
    if label_state not in LABEL_STATES:
        raise ValueError(f"unknown label state {label_state!r}")
    if decision not in DECISION_STATES:
        raise ValueError(f"unknown decision {decision!r}")
    if field is not None and field not in QUALITY_FIELDS:
        raise ValueError(f"unknown quality field {field!r}")
    out = []
    for r in records:
        if label_state == "accepted" and r["label_state"] != "accepted":
            continue
        if label_state == "rejected" and r["label_state"] == "accepted":
            continue
        if decision != "all" and r.get("decision", "undecided") != decision:
            continue
        if field is not None and (min_value is not None or max_value is not None):
            v = r.get(field)
            if v is None or (min_value is not None and v < min_value) or (max_value is not None and v > max_value):
                continue
        out.append(dict(r))
    present = [r for r in out if r.get(sort) is not None]
    missing = [r for r in out if r.get(sort) is None]
    present.sort(key=lambda r: r["frame_id"])
    present.sort(key=lambda r: r[sort], reverse=descending)  # stable: ties stay by frame id
    missing.sort(key=lambda r: r["frame_id"])
    return present + missing
