"""Review decisions and the selection file they are written to.

The file is exactly stage 4's override format (:func:`selfpose.annotate.select.
read_selection_file`): ``{"<frame_id>": true | false | {"<obj_id>": true | false}}``.
A decision made on the page is per frame (all its objects); per-object entries already in
the file are kept until the frame is decided as a whole.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from pathlib import Path

from selfpose.io.files import atomic_write_json

Entry = bool | dict[int, bool]
Selection = dict[int, Entry]


def load_selection(path: str | Path) -> Selection:
    """The decisions in a selection file; {} when it does not exist yet (InputError when it
    exists but is malformed)."""
    from selfpose.annotate.select import read_selection_file

    return read_selection_file(path) if Path(path).is_file() else {}


def frame_range(frame_ids: Iterable[int], first: int, last: int) -> list[int]:
    """The frame ids in ``frame_ids`` from ``first`` to ``last`` inclusive (either order),
    sorted."""
    lo, hi = sorted((int(first), int(last)))
    return sorted({int(f) for f in frame_ids if lo <= int(f) <= hi})


def apply_decision(selection: Mapping[int, Entry], frame_ids: Iterable[int], decision: bool | None) -> Selection:
    """A new selection with ``decision`` set for each of ``frame_ids`` (True accept, False
    reject, None: no decision, the entry is removed); other frames are left as they were."""
    out: Selection = dict(selection)
    for f in frame_ids:
        if decision is None:
            out.pop(int(f), None)
        else:
            out[int(f)] = bool(decision)
    return out


def frame_decision(selection: Mapping[int, Entry], frame_id: int) -> str:
    """How a frame stands: ``"accepted"``, ``"rejected"``, ``"undecided"`` or ``"mixed"``
    (per-object entries that disagree)."""
    e = selection.get(int(frame_id))
    if e is None:
        return "undecided"
    if isinstance(e, dict):
        vals = set(e.values())
        if not vals:
            return "undecided"
        if len(vals) > 1:
            return "mixed"
        e = vals.pop()
    return "accepted" if e else "rejected"


def selection_json(selection: Mapping[int, Entry]) -> dict[str, bool | dict[str, bool]]:
    """The file's JSON object: frame ids as strings in ascending order."""
    return {str(f): (v if isinstance(v, bool) else {str(o): bool(b) for o, b in sorted(v.items())})
            for f, v in sorted(selection.items())}


def write_selection(path: str | Path, selection: Mapping[int, Entry]) -> Path:
    """Write the selection file atomically (temp file + ``os.replace``)."""
    return atomic_write_json(path, selection_json(selection))
