"""Stage 2, target detection boxes: from a detector, from a manual boxes file, or from the
initial poses (the model projected into the image, grown by a margin).

Boxes file (``--boxes``): JSON ``{"<frame_id>": [{"obj_id": 1, "bbox": [x, y, w, h]}, ...]}``
(pixels; ``score`` optional, default 1).
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from selfpose.annotate.collect import frame_rows, load_frame
from selfpose.annotate.modelset import PreparedModel
from selfpose.annotate.protocols import BoxDetector
from selfpose.annotate.records import StageRecord
from selfpose.annotate.scale import focal_px, resolve_by_object
from selfpose.camera import project_points
from selfpose.config import AnnotateConfig
from selfpose.errors import InputError
from selfpose.geometry import transform_points
from selfpose.io.bop import GtInstance
from selfpose.io.files import read_json
from selfpose.io.schemas import DETECTIONS
from selfpose.io.store import to_table, write_table


def projected_box(
    model: PreparedModel, T_cam_obj: np.ndarray, K: np.ndarray, width: int, height: int, margin_px: int
) -> list[float] | None:
    """Box [x, y, w, h] (pixels) of the model's surface samples projected at ``T_cam_obj``,
    grown by ``margin_px`` and clipped to the image; None when nothing lies in view. With the
    whole model in front of the camera only its hull's samples are projected
    (:attr:`PreparedModel.hull_points`, the same box); else every sample in front."""
    p = transform_points(T_cam_obj, model.hull_points)
    if not np.all(p[:, 2] > 1e-3):
        p = transform_points(T_cam_obj, model.points)
        p = p[p[:, 2] > 1e-3]
    if len(p) == 0:
        return None
    uv = project_points(p, K)
    x0, y0 = np.floor(uv.min(0)) - margin_px
    x1, y1 = np.ceil(uv.max(0)) + margin_px
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, width - 1), min(y1, height - 1)
    if x1 < x0 or y1 < y0:
        return None
    return [float(x0), float(y0), float(x1 - x0 + 1), float(y1 - y0 + 1)]


def read_boxes_file(path: str | Path) -> dict[int, list[dict]]:
    """Read a manual boxes file: {frame_id: [{"obj_id", "bbox", "score"}]}; InputError if bad."""
    path = Path(path)
    raw = read_json(path)
    if not isinstance(raw, dict):
        raise InputError(path, "boxes file must map frame ids to lists of boxes")
    out: dict[int, list[dict]] = {}
    for key, items in raw.items():
        try:
            fid = int(key)
        except ValueError:
            raise InputError(path, f"frame key {key!r} is not an integer") from None
        if not isinstance(items, list):
            raise InputError(path, f"frame {fid}: expected a list of boxes")
        rows = []
        for it in items:
            try:
                box = [float(v) for v in it["bbox"]]
                oid = int(it["obj_id"])
                score = float(it.get("score", 1.0))
            except (KeyError, TypeError, ValueError):
                raise InputError(path, f"frame {fid}: each box needs obj_id and bbox [x, y, w, h]") from None
            if len(box) != 4 or not np.all(np.isfinite(box)) or box[2] <= 0 or box[3] <= 0:
                raise InputError(path, f"frame {fid}: bbox must be 4 finite numbers with w, h > 0")
            rows.append({"obj_id": oid, "bbox": box, "score": score})
        out[fid] = rows
    return out


def run_boxes(
    frames_path: str | Path,
    store_root: str | Path,
    cfg: AnnotateConfig,
    models: Mapping[int, PreparedModel],
    *,
    boxes_file: str | Path | None = None,
    init_poses: Mapping[int, list[GtInstance]] | None = None,
    detector: BoxDetector | None = None,
) -> StageRecord:
    """Stage 2: the detections table from (in order of precedence) ``boxes_file``,
    ``detector`` or ``init_poses``. Frames rejected in stage 1 get no boxes."""
    t0 = time.perf_counter()
    rows_f = frame_rows(frames_path)
    out: list[dict] = []
    if boxes_file is not None:
        given = read_boxes_file(boxes_file)
        for r in rows_f:
            for b in given.get(int(r["frame_id"]), []):
                out.append({"scene_id": r["scene_id"], "frame_id": r["frame_id"], "obj_id": b["obj_id"],
                            "bbox": b["bbox"], "score": b["score"], "source": "file"})
    elif detector is not None:
        for r in rows_f:
            f = load_frame(r, cfg)
            rgb = f.rgb if f.rgb is not None else np.zeros((*f.depth.shape, 3), np.uint8)
            for d in detector.detect(rgb, f.depth, f.K):
                out.append({"scene_id": r["scene_id"], "frame_id": r["frame_id"], "obj_id": int(d.obj_id),
                            "bbox": [float(v) for v in d.bbox], "score": float(d.score), "source": "detector"})
    elif init_poses is not None:
        cfgs = resolve_by_object(cfg, {oid: m.model.diameter_m for oid, m in models.items()},
                                 ((i.obj_id, i.T_cam_obj) for insts in init_poses.values() for i in insts),
                                 focal_px(rows_f)) if rows_f else {}
        for r in rows_f:
            K = np.asarray(r["cam_K"]).reshape(3, 3)
            for inst in init_poses.get(int(r["frame_id"]), []):
                if inst.obj_id not in models:
                    continue
                box = projected_box(models[inst.obj_id], inst.T_cam_obj, K, r["width"], r["height"],
                                    cfgs[inst.obj_id].box_margin_px)
                if box is not None:
                    out.append({"scene_id": r["scene_id"], "frame_id": r["frame_id"], "obj_id": inst.obj_id,
                                "bbox": box, "score": 1.0, "source": "init_poses"})
    else:
        raise InputError("--boxes", "stage 2 needs a boxes file, a detector or initial poses")
    ref = write_table(store_root, "detections", to_table(out, DETECTIONS))
    return StageRecord("detect_boxes", {"detections": ref}, time.perf_counter() - t0, len(rows_f),
                       {"n_boxes": len(out)})
