"""Stage 4, selection: automatic (confidence, mask size, depth validity) with a manual
override file (``--selection``); every decision is recorded with its reason.

Override file: JSON ``{"<frame_id>": true | false | {"<obj_id>": true | false}}``; ``true``
keeps a prediction the automatic rule rejected, ``false`` drops one it kept. Stage 7 reads
the same file: a ``false`` there also withholds that frame's (object's) label, as
``selfpose review`` writes it for a person's rejections.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING

from selfpose.annotate.collect import frame_rows
from selfpose.annotate.records import StageRecord
from selfpose.annotate.scale import resolve_for_rows
from selfpose.config import AnnotateConfig
from selfpose.errors import InputError
from selfpose.io.files import read_json
from selfpose.io.schemas import PREDICTIONS, SELECTION
from selfpose.io.store import read_table, to_table, write_table

if TYPE_CHECKING:
    from selfpose.annotate.modelset import PreparedModel


def read_selection_file(path: str | Path) -> dict[int, bool | dict[int, bool]]:
    """Read a manual selection override file; InputError when malformed."""
    path = Path(path)
    raw = read_json(path)
    if not isinstance(raw, dict):
        raise InputError(path, "selection file must map frame ids to true/false or {obj_id: true/false}")
    out: dict[int, bool | dict[int, bool]] = {}
    for k, v in raw.items():
        try:
            fid = int(k)
            if isinstance(v, bool):
                out[fid] = v
            elif isinstance(v, dict) and all(isinstance(b, bool) for b in v.values()):
                out[fid] = {int(o): b for o, b in v.items()}
            else:
                raise ValueError
        except ValueError:
            raise InputError(path, f"entry {k!r}: expected true/false or {{obj_id: true/false}}") from None
    return out


def manual_override(override: Mapping[int, bool | dict[int, bool]] | None, frame_id: int, obj_id: int
                    ) -> bool | None:
    """The override file's decision for one object in one frame (None: no decision)."""
    o = (override or {}).get(int(frame_id))
    return o.get(int(obj_id)) if isinstance(o, dict) else o


def auto_decision(pred: dict, cfg: AnnotateConfig) -> tuple[bool, str]:
    """(selected, reason) of the automatic rule for one predictions row."""
    if pred["mask_px"] == 0:
        return False, "auto: empty mask (object out of view or no depth on it)"
    if pred["confidence"] < cfg.min_confidence:
        return False, f"auto: confidence {pred['confidence']:.2f} < {cfg.min_confidence}"
    if pred["mask_px"] < cfg.min_mask_px:
        return False, f"auto: mask {pred['mask_px']} px < {cfg.min_mask_px}"
    frac = pred["mask_valid_depth_px"] / pred["mask_px"]
    if frac < cfg.min_mask_depth_fraction:
        return False, f"auto: valid depth on mask {frac:.2f} < {cfg.min_mask_depth_fraction}"
    return True, "auto: passed"


def select_predictions(
    preds: list[dict], cfg: AnnotateConfig, override: dict[int, bool | dict[int, bool]] | None = None
) -> list[dict]:
    """Selection rows (schema SELECTION), one per prediction."""
    out = []
    for p in preds:
        keep, reason = auto_decision(p, cfg)
        o = manual_override(override, p["frame_id"], p["obj_id"])
        if o is not None:
            if o and p["mask_px"] == 0:
                reason = "manual: keep overruled, mask is empty"
                keep = False
            else:
                keep, reason = bool(o), f"manual: {'kept' if o else 'dropped'} ({reason})"
        out.append({k: p[k] for k in ("scene_id", "frame_id", "inst_id", "obj_id")} | {"selected": keep, "reason": reason})
    return out


def run_select(
    frames_path: str | Path, predictions_path: str | Path, store_root: str | Path, cfg: AnnotateConfig,
    models: Mapping[int, PreparedModel], selection_file: str | Path | None = None
) -> StageRecord:
    """Stage 4: the selection table; each object's pixel minimums from its expected image
    size at its median range in the scene (:mod:`selfpose.annotate.scale`)."""
    t0 = time.perf_counter()
    preds = read_table(predictions_path, PREDICTIONS).select(
        ["scene_id", "frame_id", "inst_id", "obj_id", "T_cam_obj", "confidence", "mask_px",
         "mask_valid_depth_px"]).to_pylist()
    override = read_selection_file(selection_file) if selection_file is not None else None
    cfgs = resolve_for_rows(cfg, {oid: m.model.diameter_m for oid, m in models.items()}, preds,
                            frame_rows(frames_path))
    rows = [row for p in preds for row in select_predictions([p], cfgs.get(int(p["obj_id"]), cfg), override)]
    ref = write_table(store_root, "selection", to_table(rows, SELECTION))
    n_sel = sum(r["selected"] for r in rows)
    return StageRecord("select", {"selection": ref}, time.perf_counter() - t0, len({r["frame_id"] for r in rows}),
                       {"n_selected": n_sel, "n_rejected": len(rows) - n_sel})
