"""How long a review took and how many frames it covered (the paper's Table 2 row "manual
selection"), kept in a sidecar beside the selection file: ``review_summary.json``.

Review time is *active* time: the sum of the gaps between consecutive actions on the page
(opening it, stepping to a frame, deciding), each gap capped at ``idle_cap_s`` so that a
page left open over lunch does not count. It adds up across sessions: a new server starts
from the seconds already in the sidecar.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

from selfpose.io.files import atomic_write_json, read_json
from selfpose.review.selection import Entry, frame_decision

IDLE_CAP_S = 60.0
TABLE2_ROW = "4 selection (manual, selfpose review)"


def active_seconds(times: Iterable[float], idle_cap_s: float = IDLE_CAP_S) -> float:
    """Sum of the gaps between consecutive action times (seconds, ascending), each gap
    capped at ``idle_cap_s``."""
    ts = list(times)
    return float(sum(min(b - a, idle_cap_s) for a, b in zip(ts, ts[1:], strict=False) if b > a))


@dataclass
class ReviewClock:
    """Active review time: :meth:`tick` at each action; ``prior_s`` from earlier sessions."""

    idle_cap_s: float = IDLE_CAP_S
    prior_s: float = 0.0
    session_s: float = 0.0
    last: float | None = None
    frames_viewed: set[int] = field(default_factory=set)
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def tick(self, now: float | None = None, frame_id: int | None = None) -> None:
        """Record an action at ``now`` (``time.monotonic()`` seconds by default)."""
        now = time.monotonic() if now is None else now
        with self._lock:
            if self.last is not None and now > self.last:
                self.session_s += min(now - self.last, self.idle_cap_s)
            self.last = now if self.last is None else max(self.last, now)
            if frame_id is not None:
                self.frames_viewed.add(int(frame_id))

    @property
    def seconds(self) -> float:
        """Active seconds of this and earlier sessions."""
        return self.prior_s + self.session_s


def review_summary(selection: Mapping[int, Entry], frame_ids: Iterable[int], seconds: float,
                   frames_viewed: int, selection_file: str | Path) -> dict:
    """The sidecar's content: frames of the annotation output, frames reviewed (decided),
    accepted / rejected / mixed, active seconds, seconds per reviewed frame, frames/min."""
    ids = sorted({int(f) for f in frame_ids})
    states = [frame_decision(selection, f) for f in ids]
    n_rev = sum(s != "undecided" for s in states)
    return {
        "row": TABLE2_ROW,
        "selection_file": str(selection_file),
        "frames_total": len(ids),
        "frames_reviewed": n_rev,
        "frames_accepted": states.count("accepted"),
        "frames_rejected": states.count("rejected"),
        "frames_mixed": states.count("mixed"),
        "frames_viewed": int(frames_viewed),
        "seconds": round(float(seconds), 3),
        "seconds_per_frame": round(seconds / n_rev, 3) if n_rev else None,
        "frames_per_min": round(60.0 * n_rev / seconds, 2) if n_rev and seconds > 0 else None,
        "updated_utc": datetime.now(UTC).isoformat(timespec="seconds"),
    }


def summary_path(selection_file: str | Path) -> Path:
    """The sidecar of a selection file: ``review_summary.json`` in the same folder."""
    return Path(selection_file).parent / "review_summary.json"


def prior_seconds(selection_file: str | Path) -> float:
    """Active seconds recorded by earlier sessions for this selection file (0 if none)."""
    p = summary_path(selection_file)
    if not p.is_file():
        return 0.0
    try:
        s = read_json(p)
    except Exception:  # a damaged sidecar is rewritten, never fatal
        return 0.0
    if not isinstance(s, dict) or s.get("selection_file") != str(selection_file):
        return 0.0
    v = s.get("seconds")
    return float(v) if isinstance(v, int | float) else 0.0


def write_summary(selection_file: str | Path, summary: dict) -> Path:
    """Write the sidecar atomically."""
    return atomic_write_json(summary_path(selection_file), summary)
