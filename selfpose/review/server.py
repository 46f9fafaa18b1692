"""The review web app (FastAPI): one page (``static/``) and a small JSON API over one
annotation output. Decisions are written to the selection file and its sidecar
``review_summary.json`` at once, atomically, after every change.

API: ``GET /api/info``; ``GET /api/frames?sort=&desc=&label=&decision=&field=&min=&max=``
(records, :func:`selfpose.review.frames.sort_filter`); ``GET /api/frame/{id}`` (record,
its labels, image URLs); ``GET /img/{id}/{overlay|residual}.png``; ``POST /api/decide``
with ``{"frame_ids": [..]}`` or ``{"first": a, "last": b}`` and ``"decision": true | false |
null``.
"""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Any

from fastapi import FastAPI, HTTPException
from fastapi.responses import FileResponse, HTMLResponse
from pydantic import BaseModel

from selfpose.review.frames import (
    DECISION_STATES,
    LABEL_STATES,
    QUALITY_FIELDS,
    SORT_KEYS,
    frame_records,
    label_quality,
    sort_filter,
    with_decisions,
)
from selfpose.review.images import FrameImages
from selfpose.review.output import AnnotationOutput
from selfpose.review.selection import (
    apply_decision,
    frame_decision,
    frame_range,
    load_selection,
    write_selection,
)
from selfpose.review.session import ReviewClock, prior_seconds, review_summary, write_summary

STATIC_DIR = Path(__file__).resolve().parent / "static"
STATIC_FILES = {"review.js": "text/javascript", "review.css": "text/css"}


class Decision(BaseModel):
    """A decision on frames: a list of ids, or the range ``first``..``last`` (inclusive)."""

    decision: bool | None
    frame_ids: list[int] | None = None
    first: int | None = None
    last: int | None = None


class ReviewState:
    """The output under review, the decisions so far and the review clock (thread-safe)."""

    def __init__(self, output: AnnotationOutput, selection_file: Path) -> None:
        self.output = output
        self.selection_file = Path(selection_file).resolve()
        self.selection = load_selection(self.selection_file)
        self.records = frame_records(output.labels)
        self.images = FrameImages(output)
        self.clock = ReviewClock(prior_s=prior_seconds(self.selection_file))
        self.lock = threading.Lock()

    def summary(self) -> dict:
        return review_summary(self.selection, self.output.frame_ids, self.clock.seconds,
                              len(self.clock.frames_viewed), self.selection_file)

    def decide(self, frame_ids: list[int], decision: bool | None) -> dict:
        """Apply a decision, write the selection file and the sidecar; the new summary."""
        self.clock.tick()
        with self.lock:
            self.selection = apply_decision(self.selection, frame_ids, decision)
            write_selection(self.selection_file, self.selection)
            s = self.summary()
            write_summary(self.selection_file, s)
            return s


def create_app(output: AnnotationOutput, selection_file: str | Path) -> FastAPI:
    """The FastAPI app over ``output`` writing decisions to ``selection_file``."""
    st = ReviewState(output, Path(selection_file))
    app = FastAPI(title="selfpose review", docs_url=None, redoc_url=None, openapi_url=None)
    app.state.review = st

    @app.get("/", response_class=HTMLResponse)
    def index() -> str:
        return (STATIC_DIR / "index.html").read_text()

    @app.get("/favicon.ico", status_code=204)
    def favicon() -> None:
        return None

    @app.get("/static/{name}")
    def static(name: str) -> FileResponse:
        if name not in STATIC_FILES:
            raise HTTPException(404, "no such file")
        return FileResponse(STATIC_DIR / name, media_type=STATIC_FILES[name])

    @app.get("/api/info")
    def info() -> dict[str, Any]:
        st.clock.tick()
        return {"scene_id": output.scene_id, "out_dir": str(output.out_dir), "n_frames": len(output.frame_ids),
                "frame_ids": output.frame_ids, "stage1_rejected": {str(k): v for k, v in output.stage1_rejected.items()},
                "selection_file": str(st.selection_file), "sort_keys": list(SORT_KEYS),
                "quality_fields": list(QUALITY_FIELDS), "label_states": list(LABEL_STATES),
                "decision_states": list(DECISION_STATES), "summary": st.summary()}

    @app.get("/api/frames")
    def frames(sort: str = "frame_id", desc: bool = False, label: str = "all", decision: str = "all",
               field: str | None = None, min: float | None = None, max: float | None = None) -> dict[str, Any]:
        with st.lock:
            recs = with_decisions(st.records, st.selection)
            summary = st.summary()
        try:
            out = sort_filter(recs, sort, desc, label, decision, field or None, min, max)
        except ValueError as err:
            raise HTTPException(400, str(err)) from None
        return {"frames": out, "summary": summary}

    @app.get("/api/frame/{frame_id}")
    def frame(frame_id: int) -> dict[str, Any]:
        if frame_id not in output.labels:
            raise HTTPException(404, f"frame {frame_id} has no labels in this output")
        st.clock.tick(frame_id=frame_id)
        rec = next(r for r in st.records if r["frame_id"] == frame_id)
        labels = [{"obj_id": int(lab["obj_id"]), "instance": int(lab["instance"]), "accepted": bool(lab["accepted"]),
                   "reject_reason": lab["reject_reason"], **label_quality(lab)}
                  for lab in output.labels[frame_id]]
        v = output.labels_version[:12]
        with st.lock:
            decision = frame_decision(st.selection, frame_id)
            summary = st.summary()
        return {**rec, "decision": decision, "labels": labels, "summary": summary,
                "residual_scale_mm": round(1000 * st.images.residual_scale_m(frame_id), 1),
                "images": {k: f"/img/{frame_id}/{k}.png?v={v}" for k in ("overlay", "residual")}}

    @app.get("/img/{frame_id}/{kind}.png")
    def image(frame_id: int, kind: str) -> FileResponse:
        if frame_id not in output.labels or kind not in ("overlay", "residual"):
            raise HTTPException(404, "no such image")
        return FileResponse(st.images.path(frame_id, kind), media_type="image/png",
                            headers={"Cache-Control": "max-age=3600"})

    @app.post("/api/decide")
    def decide(d: Decision) -> dict[str, Any]:
        if d.frame_ids is not None:
            unknown = sorted(set(d.frame_ids) - set(output.labels))
            if unknown:
                raise HTTPException(400, f"frames without labels in this output: {unknown}")
            ids = sorted(set(d.frame_ids))
        elif d.first is not None and d.last is not None:
            ids = frame_range(output.frame_ids, d.first, d.last)
        else:
            raise HTTPException(400, "give frame_ids or first and last")
        s = st.decide(ids, d.decision)
        return {"frame_ids": ids, "decision": d.decision, "summary": s}

    return app


def serve(output: AnnotationOutput, selection_file: str | Path, host: str, port: int) -> None:
    """Run the app with uvicorn until interrupted (Ctrl-C)."""
    import uvicorn

    uvicorn.run(create_app(output, selection_file), host=host, port=port, log_level="warning")
