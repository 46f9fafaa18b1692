"""summary.json of an annotation run: per-stage seconds (the paper's Table 2 rows),
annotation rate, label quality, and accuracy against the scene's scene_gt.json if present."""

from __future__ import annotations

import re
from collections import Counter
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from selfpose.annotate.modelset import PreparedModel
from selfpose.annotate.records import StageRecord
from selfpose.annotate.symmetry import symmetric_add
from selfpose.geometry import transform_from_list
from selfpose.io import bop
from selfpose.io.schemas import LABELS, TIMINGS
from selfpose.io.store import TableRef, read_table, to_table, write_table
from selfpose.metrics import MIN_TARGET_VISIB_FRACT, box_iou, vocap_auc

TABLE2_ROWS = {
    "collect": "1 data collection",
    "detect_boxes": "2 target detection boxes",
    "initial_pose": "3 initial pose prediction and semantic segmentation",
    "select": "4 selection",
    "local_icp": "5 ICP local optimisation (Eq. 1)",
    "camera_poses": "6a camera poses (SLAM / device)",
    "fusion": "6b point-cloud fusion and ICP global optimisation (Eq. 2)",
    "labels": "7 pose solution for each viewpoint (Eq. 3)",
}


def _reason_key(reason: str) -> str:
    """Reason text without its numbers, for counting (e.g. 'lost track: odometry overlap')."""
    return re.split(r"[\d(]", reason, maxsplit=1)[0].strip().rstrip(":<>").strip()


def write_timings(store_root: str | Path, records: Sequence[StageRecord]) -> TableRef:
    """The timings table (stage, seconds, frames) of a run."""
    rows = [{"stage": r.stage, "seconds": r.seconds, "frames": r.frames} for r in records]
    return write_table(store_root, "timings", to_table(rows, TIMINGS))


def match_labels(gts: Sequence[bop.GtInstance], labels: Sequence[dict], models: Mapping[int, PreparedModel]
                 ) -> dict[int, tuple[dict, float]]:
    """One frame's accepted labels matched one to one to its ground-truth instances of the same
    obj_id, smallest error first (:func:`~selfpose.annotate.symmetry.symmetric_add`, metres):
    {GT index: (label, error)}. A GT instance left without a label (two copies of an object,
    one labelled) is missing from the result, never given the other copy's label."""
    pairs = []
    for k, g in enumerate(gts):
        if g.obj_id in models:
            m = models[g.obj_id]
            pairs += [(symmetric_add(transform_from_list(lab["T_cam_obj"]), g.T_cam_obj, m.eval_points, m.symmetries),
                       k, j) for j, lab in enumerate(labels) if int(lab["obj_id"]) == g.obj_id]
    out: dict[int, tuple[dict, float]] = {}
    used: set[int] = set()
    for e, k, j in sorted(pairs, key=lambda p: p[0]):
        if k not in out and j not in used:
            out[k] = (labels[j], e)
            used.add(j)
    return out


def label_accuracy(
    labels: list[dict], scene_dir: str | Path, models: Mapping[int, PreparedModel]
) -> dict | None:
    """Accuracy of accepted labels against ``scene_dir/scene_gt.json`` (None if absent):
    median ADD(-S) (m) and shares below 1 / 2 cm over labelled instances (for a symmetric object
    the ADD to the ground truth's symmetric equivalent nearest the label,
    :func:`~selfpose.annotate.symmetry.symmetric_add`: exact where ADD-S on sampled points
    stays at about half the sample spacing for a label turned about a continuous axis), mean box IoU
    (bbox_visib and bbox_obj vs scene_gt_info.json), label AUC over all GT instances that
    are evaluation targets (visib_fract >= ``MIN_TARGET_VISIB_FRACT`` where scene_gt_info.json
    gives it; a target without a label counts as missed). Labels are matched to GT instances
    one to one (:func:`match_labels`).

    Every accepted label is also checked, target or not: ``n_labels`` counts them and
    ``n_wrong_labels`` those further from their GT instance than ``max(1 cm, 3 % of the
    object's diameter)`` (:func:`label_tolerance_m`) or with no GT instance of their object
    left to match, so that a wrong label on a frame where the object is all but hidden is
    not left out of the figures; ``share_labels_within_tolerance`` is the rest's share."""
    scene_dir = Path(scene_dir)
    if not (scene_dir / "scene_gt.json").is_file():
        return None
    gt = bop.read_scene_gt(scene_dir / "scene_gt.json")
    info = bop.read_scene_gt_info(scene_dir / "scene_gt_info.json") if (scene_dir / "scene_gt_info.json").is_file() else {}
    by_frame: dict[int, list[dict]] = {}
    for lab in labels:
        if lab["accepted"]:
            by_frame.setdefault(int(lab["frame_id"]), []).append(lab)
    errs_all, errs_lab, iou_v, iou_o = [], [], [], []
    n_labels = n_wrong = 0
    for fid in set(by_frame) - set(gt):  # labels on frames without ground truth match nothing
        n_labels += len(by_frame[fid])
        n_wrong += len(by_frame[fid])
    for fid, insts in gt.items():
        mine = by_frame.get(fid, [])
        match = match_labels(insts, mine, models)
        n_labels += len(mine)
        n_wrong += len(mine) - len(match)  # labels left without a GT instance
        n_wrong += sum(e > label_tolerance_m(models[insts[k].obj_id].model.diameter_m) for k, (_, e) in match.items())
        for k, g in enumerate(insts):
            if g.obj_id not in models:
                continue
            if fid in info and k < len(info[fid]) and info[fid][k].visib_fract < MIN_TARGET_VISIB_FRACT:
                continue  # out of view or nearly: not a target
            if k not in match:
                errs_all.append(np.inf)
                continue
            lab, e = match[k]
            errs_all.append(e)
            errs_lab.append(e)
            if fid in info and k < len(info[fid]):
                iou_v.append(box_iou(lab["bbox_visib"], info[fid][k].bbox_visib))
                iou_o.append(box_iou(lab["bbox_obj"], info[fid][k].bbox_obj))
    el = np.asarray(errs_lab)
    return {
        "n_gt_instances": len(errs_all),
        "n_labelled": len(errs_lab),
        "median_add_m": float(np.median(el)) if len(el) else None,
        "mean_add_m": float(np.mean(el)) if len(el) else None,
        "share_add_below_1cm": float(np.mean(el < 0.01)) if len(el) else 0.0,
        "share_add_below_2cm": float(np.mean(el < 0.02)) if len(el) else 0.0,
        "mean_box_iou": float(np.mean(iou_v)) if iou_v else None,
        "mean_box_iou_obj": float(np.mean(iou_o)) if iou_o else None,
        "label_auc": float(vocap_auc(errs_all)) if errs_all else None,
        "n_labels": n_labels,
        "n_wrong_labels": n_wrong,
        "share_labels_within_tolerance": float(1.0 - n_wrong / n_labels) if n_labels else None,
    }


def label_tolerance_m(diameter_m: float) -> float:
    """The error (metres) beyond which a label of an object of ``diameter_m`` (metres) is
    wrong: 1 cm or 3 % of the diameter, whichever is larger."""
    return max(0.01, 0.03 * diameter_m)


def build_summary(
    records: Sequence[StageRecord], labels_path: str | Path, scene_dir: str | Path,
    models: Mapping[int, PreparedModel], extra: dict | None = None,
) -> dict:
    """The summary.json content (see module doc)."""
    labels = read_table(labels_path, LABELS).to_pylist()
    acc = [lab for lab in labels if lab["accepted"]]
    by = {r.stage: r for r in records}
    s27 = sum(r.seconds for r in records if r.stage != "collect")
    n_lab_frames = len({int(lab["frame_id"]) for lab in acc})
    s1 = by["collect"].seconds if "collect" in by else 0.0

    def med(key):
        v = [lab[key] for lab in acc if lab[key] is not None and np.isfinite(lab[key])]
        return float(np.median(v)) if v else None

    rej = Counter(_reason_key(lab["reject_reason"]) for lab in labels if not lab["accepted"])
    out = {
        "scene_id": labels[0]["scene_id"] if labels else Path(scene_dir).name,
        "stages": [{"stage": r.stage, "row": TABLE2_ROWS.get(r.stage, r.stage), "seconds": round(r.seconds, 4),
                    "frames": r.frames, "extra": r.extra} for r in records],
        "seconds_stage_1": round(s1, 4),
        "seconds_stages_2_7": round(s27, 4),
        "frames_labelled": n_lab_frames,
        "frames_per_min_stages_2_7": round(60.0 * n_lab_frames / s27, 2) if s27 > 0 else None,
        "frames_per_min_stages_1_7": round(60.0 * n_lab_frames / (s27 + s1), 2) if s27 + s1 > 0 else None,
        "label_quality": {
            "n_labels": len(acc),
            "n_rejected": len(labels) - len(acc),
            "reject_reasons": dict(rej),
            "median_global_icp_fitness": med("global_icp_fitness"),
            "median_global_icp_rmse_m": med("global_icp_rmse"),
            "median_local_icp_fitness": med("local_icp_fitness"),
            "median_multiview_agreement_m": med("multiview_agreement_m"),
            "median_depth_inlier_fraction": med("depth_inlier_fraction"),
        },
        "stage_extra": {r.stage: r.extra for r in records},
        "accuracy": label_accuracy(labels, scene_dir, models),
    }
    if extra:
        out.update(extra)
    return out


def summary_markdown(s: dict) -> str:
    """Markdown rendering of a summary (for the Prefect artifact and the console)."""
    lines = [f"# Annotation of `{s['scene_id']}`", "", "| stage | seconds | frames |", "|---|---:|---:|"]
    lines += [f"| {st['row']} | {st['seconds']:.2f} | {st['frames']} |" for st in s["stages"]]
    lines += ["", f"Stages 2-7: {s['seconds_stages_2_7']:.2f} s, {s['frames_labelled']} frames labelled, "
              f"**{s['frames_per_min_stages_2_7']} frames/min** ({s['frames_per_min_stages_1_7']} with stage 1).", ""]
    q = s["label_quality"]
    lines += [f"Labels: {q['n_labels']} accepted, {q['n_rejected']} rejected {q['reject_reasons']}."]
    a = s.get("accuracy")
    if a:
        def fmt(v, scale=1.0, nd=3):
            return "n/a" if v is None else f"{v * scale:.{nd}f}"
        lines += ["", "| accuracy vs scene_gt.json | value |", "|---|---:|",
                  f"| median ADD (mm) | {fmt(a['median_add_m'], 1000, 2)} |",
                  f"| share ADD < 1 cm | {fmt(a['share_add_below_1cm'])} |",
                  f"| mean box IoU (visib) | {fmt(a['mean_box_iou'])} |",
                  f"| label AUC | {fmt(a['label_auc'], 1, 2)} |",
                  f"| wrong labels (> 1 cm or 3 % of the diameter, any visibility) | {a['n_wrong_labels']} of "
                  f"{a['n_labels']} |"]
    return "\n".join(lines) + "\n"
