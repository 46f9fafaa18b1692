"""Annotation with a trained champion in the loop: label accuracy and the rate of stages 2-7.

Stage 2's boxes come from the champion's detector and stage 3's poses and masks from its
6DPoseCNN (``detector.pt`` beside ``pose.pt``), as in a self-learning round, instead of
perturbed ground-truth poses (``bench_annotate``). Each scene is annotated from scratch (a
fresh output folder) with the config's annotate section. This re-measures Table 2 of
``bench_round`` (which annotates inside its rounds) for a champion that a round has already
made, without training again; it needs one, so ``run_all`` does not run it.

``python -m benchmarks.annotate_champion --checkpoint CKPT/pose.pt --scene SCENE_DIR
[--scene ...] [--config FILE] [--name NAME]``: the models are ``SCENE_DIR/../../models``
(a BOP dataset's layout). Writes ``results/NAME.{json,md}`` (default ``annotate_champion``).
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
from pathlib import Path

from benchmarks.common import markdown, write_results
from selfpose.annotate.pipeline import AnnotateInputs, run_annotation
from selfpose.config import load_config
from selfpose.selflearn.champion import LearnedAnnotator

COLUMNS = ["scene", "frames", "frames_with_target", "labelled", "median_add_mm", "share_add_lt_1cm", "mean_box_iou",
           "label_auc", "wrong_labels", "frames_per_min_2_7", "capture_frames_per_min_2_7", "seconds_2_7", "s_detect_boxes",
           "s_initial_pose", "s_select", "s_local_icp", "s_camera_poses", "s_fusion", "s_labels"]


def bench_scene(scene_dir: Path, checkpoint: Path, cfg_path: Path | None, work: Path) -> dict:
    """One scene annotated with the champion: its summary's accuracy, rate and stage seconds."""
    out = work / scene_dir.name
    shutil.rmtree(out, ignore_errors=True)
    champion = LearnedAnnotator(checkpoint, checkpoint.parent / "detector.pt")
    s = run_annotation(AnnotateInputs(scene_dir, scene_dir.parent.parent / "models", out, detector=champion,
                                      predictor=champion), load_config(cfg_path).annotate)
    a = s["accuracy"] or {}
    sec = {st["stage"]: st["seconds"] for st in s["stages"]}
    n_frames = s["stage_extra"]["collect"]["n_frames"]
    return {"scene": str(scene_dir), "frames": n_frames, "frames_with_target": a.get("n_gt_instances"),
            "labelled": s["frames_labelled"],
            "median_add_mm": None if a.get("median_add_m") is None else 1000 * a["median_add_m"],
            "share_add_lt_1cm": a.get("share_add_below_1cm"), "mean_box_iou": a.get("mean_box_iou"),
            "label_auc": a.get("label_auc"), "wrong_labels": a.get("n_wrong_labels"),
            "frames_per_min_2_7": s["frames_per_min_stages_2_7"],
            "capture_frames_per_min_2_7": round(60.0 * n_frames / s["seconds_stages_2_7"], 1),
            "seconds_2_7": s["seconds_stages_2_7"], "reject_reasons": s["label_quality"]["reject_reasons"]} \
        | {f"s_{st}": v for st, v in sec.items() if st != "collect"}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", type=Path, required=True, help="the champion's pose.pt (detector.pt beside it)")
    ap.add_argument("--scene", type=Path, action="append", required=True, help="a BOP scene folder (repeatable)")
    ap.add_argument("--config", type=Path, default=None, help="default configs/default.yaml")
    ap.add_argument("--name", default="annotate_champion")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="bench_annotate_champion_") as tmp:
        recs = []
        for sd in args.scene:
            rec = bench_scene(sd.resolve(), args.checkpoint.resolve(), args.config, Path(tmp))
            print(rec, flush=True)
            recs.append(rec)
    md = (f"Champion: `{args.checkpoint}`; config: `{args.config or 'configs/default.yaml'}`.\n\n"
          + markdown(recs, COLUMNS)
          + "\n\nframes_per_min_2_7: frames labelled per minute of stages 2-7 (the annotation summary's rate); "
            "capture_frames_per_min_2_7: the capture's frames per minute of stages 2-7. Label accuracy against "
            "the scene's ground truth over its evaluation targets (visib_fract >= 0.1); wrong_labels: accepted labels "
            "further than 1 cm or 3 % of the diameter from the ground truth (or with none), at any visibility. Target (issue 18): 600 frames/min for stages 2-7. "
            "s_* = seconds per stage (Table 2 rows).\n")
    write_results(args.name, recs, md)
    print(md)


if __name__ == "__main__":
    main()
