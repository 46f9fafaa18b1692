"""Learned models on the synthetic captured stages (docs/architecture.md §7, paper §3.3 / Table 3).

- 6DPoseCNN vs the DenseFusion-style baseline, both trained on the same captured-stage
  frames (GT labels) and tested on the same others: each stage is split into contiguous
  blocks (docs/architecture.md §7; ``round.split_fractions``, order from ``round.split_seed``):
  both train on the train blocks, make their choices (epoch kept, refiner on or off) on the
  validation blocks, and are scored once on the test blocks: ADD(-S) < 2 cm and AUC, with
  detector boxes and GT boxes, over BOP's targets (visib_fract >= 0.1; a target the model
  finds nothing for is a miss).
  Both get the same detector boxes, their own learned segmentation at train and test time
  (6DPoseCNN's head; the baseline's separate segmentation net), the same re-crop, and
  their refiner (6DPoseCNN's model-aware correspondence refiner; DenseFusion's iterative
  residual-pose refiner).
- One row per model and variant, so each component's part shows: no refiner (the net's
  first pass), refiner (with the re-crop; forced on, whatever the validation chose:
  ``use_refiner_val``), and each with depth ICP (the "+ICP" of PoseCNN / DenseFusion:
  :class:`selfpose.pose.depth_refine.DepthRefiner` on the model's own mask; ``icp_accepted``:
  the share of poses ICP replaced). The baseline told the GT visible masks (an oracle, GT
  boxes) is a row apart.
- Domain gap: a model trained on the physics simulation alone, tested on the same frames.
- Inference latency, detector + pose + refiner, one object, 320x288 (median ms).
- Training throughput (samples/s) and pad-and-mask batches vs batch-1 gradient accumulation.

``python -m benchmarks.bench_pose [--dataset DIR] [--config FILE] [--max-frames N] [--epochs E R]
[--segment-epochs S] [--config-stages] [--train-sim | --from-sim]``. ``--from-sim``: the
round's recipe with ground-truth labels, each compared model trained on the simulated scenes and
then fine-tuned from those weights on the stages' train blocks (:func:`_fine_tuned`). ``--train-sim``: the two compared models
train on the simulated training scenes beside the stages' train blocks (stages composited into
a real capture hold the object in a minority of their frames, too few to train from scratch),
and the sim-only row is left out.
Without ``--dataset`` the protocol's dataset is simulated first: the config's training
scenes, and the captured stages of docs/architecture.md §7 that ``bench_annotate`` uses
(:func:`benchmarks.common.protocol_stages`: 389 / 415 / 429 frames: 822 train / 206 validation / 205 test frames);
``--config-stages`` simulates the config's own stages instead (a smoke run:
``--config configs/tiny.yaml --config-stages --epochs 2 1 --segment-epochs 1 --name pose_smoke``). Without
``--config`` and ``--epochs`` the refiner trains 40 epochs (``default.yaml`` has 12, for
the main job's minutes). Writes
``results/NAME.{json,md}`` and the accuracy/loss plots under ``results/NAME/`` (``--name``, default ``pose``).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from benchmarks.common import RESULTS_DIR, markdown, protocol_stages, write_results
from selfpose.config import load_config
from selfpose.io.models import load_models
from selfpose.pose.checkpoint import POSE_FORMAT, PoseSystem, load_checkpoint
from selfpose.pose.data import (
    PoseCropDataset,
    build_crop_items,
    build_detection_items,
    collate_pose,
    list_scenes,
    read_bop_frames,
)
from selfpose.pose.depth_refine import DepthRefiner
from selfpose.pose.evaluate import (
    evaluate_detection,
    evaluate_pose,
    plot_accuracy_curves,
    plot_loss_curves,
)
from selfpose.pose.inference import PoseEstimator
from selfpose.pose.train import (
    _predict_step,
    train_detector,
    train_pose,
)
from selfpose.split import block_order, hold_out_frames, split_blocks

PROTOCOL_REFINE_EPOCHS = 40


# the variants each model is scored in: (name, refiner and re-crop, depth ICP)
VARIANTS = (("no refiner", False, False), ("no refiner + ICP", False, True),
            ("refiner", True, False), ("refiner + ICP", True, True))


def _train_models(name, train_frames, val_frames, models, pc, out: Path, baseline: bool, detector: bool):
    obj_ids = sorted({i.obj_id for f in train_frames for i in f.instances if i.obj_id in models})
    det_path = None
    t0 = time.perf_counter()
    if detector:
        det_path = train_detector(build_detection_items(train_frames, obj_ids, pc.detector.input_scale),
                                  build_detection_items(val_frames, obj_ids, pc.detector.input_scale),
                                  obj_ids, pc.detector, pc.train, out / "detector.pt", resume=False)
    t_det = time.perf_counter() - t0
    tr = build_crop_items(train_frames, pc.model, pc.train, pc.train.seed, train=True, obj_ids=obj_ids)
    va = build_crop_items(val_frames, pc.model, pc.train, pc.train.seed + 1, train=False, obj_ids=obj_ids)
    t0 = time.perf_counter()
    pose_path = train_pose(tr, va, models, pc.model, pc.train, out / "pose.pt", baseline=baseline, resume=False,
                           callback=lambda r: print(f"  {name} {r.stage} {r.epoch}: loss {r.train_loss:.4f} "
                                                    f"{ {k: round(v, 4) for k, v in r.metrics.items()} } "
                                                    f"{r.samples_per_s:.0f}/s", flush=True))
    t_pose = time.perf_counter() - t0
    return pose_path, det_path, t_det, t_pose, len(tr)


def _fine_tuned(name, stage_frames, sim_fit, sim_val, val_frames, models, cfg, out: Path, baseline: bool,
                detector: bool):
    """The round's recipe with ground-truth labels: the model trained on the simulation first
    (``sim_fit`` / ``sim_val``, the config's epochs), then fine-tuned from those weights on
    ``stage_frames`` with the round's fine-tuning settings (epochs, learning rate, crops per
    label, weight average) and ``round.finetune_replay_share`` of simulated frames replayed,
    validated on ``val_frames``; the detector, as the round's, from new weights on the
    stages' frames alone. Returns :func:`_train_models`' tuple (times summed) and the
    simulation-trained (pose, detector) checkpoints (no detector for the baseline)."""
    from selfpose.flows.self_learning_round import finetune_config
    from selfpose.pose.train import replay_frames

    sim_path, sim_det, _, t_sim, _ = _train_models(f"{name} (simulation)", sim_fit, sim_val, models, cfg.pose,
                                                   out / "sim", baseline, detector)
    ft = finetune_config(cfg).pose
    det_path, t_det = None, 0.0
    if detector:
        obj_ids = sorted({i.obj_id for f in stage_frames for i in f.instances if i.obj_id in models})
        t0 = time.perf_counter()
        det_path = train_detector(build_detection_items(stage_frames, obj_ids, ft.detector.input_scale),
                                  build_detection_items(val_frames, obj_ids, ft.detector.input_scale),
                                  obj_ids, ft.detector, ft.train, out / "detector.pt", resume=False)
        t_det = time.perf_counter() - t0
    frames = stage_frames + replay_frames(sim_fit, len(stage_frames), cfg.round.finetune_replay_share, ft.train.seed)
    obj_ids = sorted({i.obj_id for f in frames for i in f.instances if i.obj_id in models})
    tr = build_crop_items(frames, ft.model, ft.train, ft.train.seed, train=True, obj_ids=obj_ids)
    va = build_crop_items(val_frames, ft.model, ft.train, ft.train.seed + 1, train=False, obj_ids=obj_ids)
    t0 = time.perf_counter()
    pose_path = train_pose(tr, va, models, ft.model, ft.train, out / "pose.pt", baseline=baseline, resume=False,
                           init_checkpoint=sim_path,
                           callback=lambda r: print(f"  {name} fine-tune {r.stage} {r.epoch}: loss {r.train_loss:.4f} "
                                                    f"{ {k: round(v, 4) for k, v in r.metrics.items()} }", flush=True))
    return pose_path, det_path, t_det, t_sim + time.perf_counter() - t0, len(tr), (sim_path, sim_det)


def _latency(est: PoseEstimator, frames, n: int = 40) -> dict[str, float]:
    f = frames[0]
    for _ in range(3):
        est.predict(f.rgb, f.depth_m, f.K)
    tt, td = [], []
    for i in range(n):
        g = frames[i % len(frames)]
        t0 = time.perf_counter()
        est.detect(g.rgb)
        t1 = time.perf_counter()
        est.predict(g.rgb, g.depth_m, g.K)
        t2 = time.perf_counter()
        td.append(t1 - t0)
        tt.append(t2 - t1)
    return {"latency_ms_median": 1000 * float(np.median(tt)), "latency_ms_p90": 1000 * float(np.percentile(tt, 90)),
            "detector_ms_median": 1000 * float(np.median(td)), "threads": torch.get_num_threads()}


def _batching(train_frames, models, pc, n_steps: int = 12) -> dict[str, float]:
    """Samples/s of one optimiser step on B padded crops vs B batch-1 steps accumulated."""
    items = build_crop_items(train_frames[:64], pc.model, pc.train, 0, train=True)
    obj_ids = sorted({it.obj_id for it in items})
    ds = PoseCropDataset(items, models, obj_ids, pc.model, pc.train, train=True)
    sys_ = PoseSystem("posecnn", pc.model, obj_ids)
    B = pc.train.batch_size
    out = {}
    for mode in ("pad_and_mask", "accumulate_batch1"):
        t0 = time.perf_counter()
        n = 0
        for s in range(n_steps):
            samples = [ds[(s * B + k) % len(ds)] for k in range(B)]
            groups = [samples] if mode == "pad_and_mask" else [[x] for x in samples]
            for g in groups:
                loss = _predict_step(sys_, collate_pose(g), pc.model) * (len(g) / B)
                loss.backward()
            sys_.zero_grad(set_to_none=True)
            n += B
        out[f"{mode}_samples_per_s"] = n / (time.perf_counter() - t0)
    return out


def stage_blocks(frames: list, fractions, order) -> dict[str, list]:
    """The frames of each captured stage split into contiguous (train, val, test) blocks along
    the stage's frame ids (:func:`selfpose.split.split_blocks`), the blocks of all stages
    joined: {"train": [...], "val": [...], "test": [...]} in input order."""
    by_scene: dict[str, list] = {}
    for f in frames:
        by_scene.setdefault(f.scene_id, []).append(f)
    out: dict[str, list] = {"train": [], "val": [], "test": []}
    for fs in by_scene.values():
        ids = split_blocks([f.frame_id for f in fs], fractions, order)
        for b, keep in ids.items():
            keep_set = set(keep)
            out[b] += [f for f in fs if f.frame_id in keep_set]
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", type=Path, default=None)
    ap.add_argument("--config", type=Path, default=None, help="default configs/default.yaml")
    ap.add_argument("--max-frames", type=int, default=None, help="frames per scene (smaller scale)")
    ap.add_argument("--epochs", type=int, nargs=2, default=None, metavar=("PREDICT", "REFINE"))
    ap.add_argument("--segment-epochs", type=int, default=None,
                    help="the baseline segmentation net's epochs (default: the config's epochs_segment)")
    ap.add_argument("--config-stages", action="store_true",
                    help="without --dataset: simulate the config's stages, not the protocol's (smoke runs)")
    ap.add_argument("--train-sim", action="store_true",
                    help="both models train on the simulated training scenes as well as the stages' train blocks "
                         "(as the round's fine-tune replays them): the composited stages' case")
    ap.add_argument("--from-sim", action="store_true",
                    help="the round's recipe with ground-truth labels: each compared model trained on the simulated "
                         "scenes, then fine-tuned from those weights on the stages' train blocks (round.finetune_*, "
                         "simulated frames replayed)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--name", default="pose", help="results/NAME.{json,md} and results/NAME/ (smoke runs: "
                    "another name, so the protocol's results stay)")
    ap.add_argument("--keep", type=Path, default=None, help="keep the trained checkpoints in this folder")
    args = ap.parse_args([] if argv is None else argv)  # run_all calls main(): its own argv is not ours
    cfg = load_config(args.config)
    if args.epochs is None and args.config is None:
        args.epochs = [cfg.pose.train.epochs_predict, PROTOCOL_REFINE_EPOCHS]
    upd = {"epochs_predict": args.epochs[0], "epochs_refine": args.epochs[1]} if args.epochs else {}
    if args.segment_epochs is not None:
        upd["epochs_segment"] = args.segment_epochs
    if upd:
        cfg = cfg.model_copy(update={"pose": cfg.pose.model_copy(update={"train": cfg.pose.train.model_copy(
            update=upd)})})
    pc = cfg.pose
    torch.set_num_threads(args.threads)
    tmp = tempfile.TemporaryDirectory(prefix="bench_pose_")
    work = Path(tmp.name)
    ds = args.dataset
    if ds is None:
        from selfpose.sim.scene import generate_dataset

        ds = work / "dataset"
        protocol = cfg if args.config_stages else \
            cfg.model_copy(update={"sim": cfg.sim.model_copy(update={"stages": protocol_stages()})})
        generate_dataset(protocol, ds, None, train=True, stages=True, show_progress=False)
    scenes = list_scenes(ds)
    stages = [s for s in scenes if not s.startswith("sim_")]
    sims = [s for s in scenes if s.startswith("sim_")]
    models = load_models(ds / "models")
    stage_frames = list(read_bop_frames(ds, stages, args.max_frames))
    blocks = stage_blocks(stage_frames, cfg.round.split_fractions, block_order(cfg.round.split_seed))
    fit_f, val_f, test_f = blocks["train"], blocks["val"], blocks["test"]
    sim_frames = list(read_bop_frames(ds, sims, args.max_frames))
    sim_fit, sim_val = hold_out_frames(sim_frames, pc.train.val_fraction, cfg.seed + 1)
    print(f"stages {stages}: {len(fit_f)} train / {len(val_f)} validation / {len(test_f)} test frames (contiguous "
          f"blocks); sim {sims}: {len(sim_frames)}", flush=True)
    out_dir = RESULTS_DIR / args.name
    refiner = DepthRefiner.from_models_dir(ds / "models", cfg.annotate)
    if args.train_sim and args.from_sim:
        sys.exit("bench_pose: --train-sim and --from-sim are two recipes; give one")
    both = fit_f + sim_fit if args.train_sim else fit_f  # what the two compared models train on
    runs = {
        "6DPoseCNN": (both, val_f, False, True),
        "DenseFusion-style": (both, val_f, True, False),
        "6DPoseCNN sim-only": (sim_fit, sim_val, False, True),
    }
    if args.train_sim:  # the compared models train on the simulation too: no sim-only row to set apart
        del runs["6DPoseCNN sim-only"]
    records, curves, hists, estimators, info = [], {}, {}, {}, {}
    sim_trained: dict[str, tuple] = {}
    for name, (fr, va, baseline, det) in runs.items():
        wd = work / name.replace(" ", "_")
        if args.from_sim and name in ("6DPoseCNN", "DenseFusion-style"):
            pose_path, det_path, t_det, t_pose, n_crops, sim_trained[name] = _fine_tuned(
                name, fit_f, sim_fit, sim_val, val_f, models, cfg, wd, baseline, det)
        elif args.from_sim:  # the sim-only row: the 6DPoseCNN fine-tune's own start
            (pose_path, det_path), t_det, t_pose, n_crops = sim_trained["6DPoseCNN"], 0.0, 0.0, 0
        else:
            pose_path, det_path, t_det, t_pose, n_crops = _train_models(name, fr, va, models, pc, wd, baseline, det)
        if det_path is None:  # the baseline uses the 6DPoseCNN run's detector (same train frames)
            det_path = work / "6DPoseCNN" / "detector.pt"
        est = PoseEstimator.load(pose_path, det_path)
        estimators[name] = est
        hist = load_checkpoint(pose_path, POSE_FORMAT)["history"]
        hists[name] = hist
        thr = [r["samples_per_s"] for r in hist if r["stage"] == "predict"]
        seg = [r["metrics"]["seg_acc"] for r in hist if "seg_acc" in r.get("metrics", {})]
        base = {"model": name, "train_frames": len(fr), "val_frames": len(va), "train_crops": n_crops,
                "test_frames": len(test_f), "choices_made_on": "validation block", "figures_from": "test block",
                "train_pose_s": t_pose, "train_detector_s": t_det, "use_refiner_val": est.use_refiner,
                "val_seg_acc": seg[-1] if seg else None,
                "train_samples_per_s": float(np.median(thr)) if thr else 0.0}
        if det:
            d = evaluate_detection(est, test_f)
            base.update({"box_ap50": d["ap50"], "box_mean_iou": d["mean_iou"]})
        info[name] = base
        use_val = est.use_refiner
        rows = {v[0]: {**base, "variant": v[0], "refiner": v[1], "depth_icp": v[2]} for v in VARIANTS}
        for refine in (False, True):
            est.use_refiner = refine or use_val  # the "refiner" rows force it on (recorded: use_refiner_val)
            for boxes in ("detector", "gt"):
                res = evaluate_pose(est, test_f, models, use_gt_boxes=boxes == "gt", refine=refine,
                                    depth_refiner=refiner)
                s = res.summary()
                for icp in (False, True):
                    row = rows[next(v[0] for v in VARIANTS if v[1:] == (refine, icp))]
                    p = "icp_" if icp else ""
                    row.update({f"acc2cm_{boxes}": 100 * s[f"{p}acc_2cm"], f"auc_{boxes}": s[f"{p}auc"],
                                f"mean_cm_{boxes}": 100 * s[f"{p}mean_m"], f"missed_{boxes}": s[f"{p}missed"]})
                    if icp:
                        row[f"icp_accepted_{boxes}"] = 1 - s["icp_kept_network_pose"] / max(s["n"], 1)
                    if boxes == "detector":
                        curves[f"{name} {row['variant']} (detector boxes)"] = res.errors_icp if icp else res.errors
        est.use_refiner = use_val
        records += list(rows.values())
        if baseline:  # the baseline told the GT visible mask (an oracle segmentation; GT boxes)
            est.use_refiner = True
            res = evaluate_pose(est, test_f, models, use_gt_masks=True, depth_refiner=refiner)
            est.use_refiner = use_val
            s = res.summary()
            for icp in (False, True):
                p = "icp_" if icp else ""
                records.append({**base, "variant": "refiner, GT masks (oracle)" + (" + ICP" if icp else ""),
                                "refiner": True, "depth_icp": icp, "acc2cm_gt": 100 * s[f"{p}acc_2cm"],
                                "auc_gt": s[f"{p}auc"], "mean_cm_gt": 100 * s[f"{p}mean_m"]})
            curves[f"{name} refiner (GT masks, oracle)"] = res.errors
        for r in records[-len(rows) - (2 if baseline else 0):]:
            print({k: r.get(k) for k in ("model", "variant", "auc_detector", "auc_gt", "icp_accepted_detector")},
                  flush=True)

    def auc(model: str, variant: str) -> float:
        return next(r["auc_detector"] for r in records if r["model"] == model and r["variant"] == variant)

    summary = {"model": "6DPoseCNN", **{k: v for k, v in _latency(estimators["6DPoseCNN"], test_f).items()},
               **_batching(fit_f, models, pc)}
    for v in VARIANTS:  # 6DPoseCNN minus the baseline, same variant, detector boxes
        summary[f"auc_gain_vs_baseline ({v[0]})"] = auc("6DPoseCNN", v[0]) - auc("DenseFusion-style", v[0])
    if "6DPoseCNN sim-only" in runs:
        summary["domain_gap_auc (refiner)"] = auc("6DPoseCNN", "refiner") - auc("6DPoseCNN sim-only", "refiner")
    records.append({**summary, "variant": "summary"})
    out_dir.mkdir(parents=True, exist_ok=True)
    plot_accuracy_curves(curves, out_dir / "accuracy_curve.png", "captured stages, test split")
    plot_loss_curves(hists, out_dir / "loss_curve.png")
    cols = ["model", "variant", "acc2cm_detector", "auc_detector", "acc2cm_gt", "auc_gt", "mean_cm_detector",
            "missed_detector", "icp_accepted_detector"]
    table = markdown([r for r in records if r["variant"] != "summary"], cols)
    tcols = ["model", "train_frames", "val_frames", "test_frames", "train_crops", "use_refiner_val", "val_seg_acc", "box_ap50",
             "box_mean_iou", "train_samples_per_s", "train_pose_s", "train_detector_s"]
    table += "\n\n" + markdown(list(info.values()), tcols)
    table += "\n\n" + markdown([summary], list(summary.keys()))
    table += ("\n\nEach stage in contiguous blocks (train / validation / test, round.split_fractions "
              f"{tuple(round(x, 3) for x in cfg.round.split_fractions)}, order {'/'.join(block_order(cfg.round.split_seed))}); "
              "the epoch kept and the refiner switch chosen on the validation blocks; the test blocks scored "
              "once per row." + (" The sim-only model trains on the simulation alone, validated on held-out "
                                 "simulated frames." if "6DPoseCNN sim-only" in runs else ""))
    table += ("\n\nBoth compared models train on the simulated training scenes and the stages' train blocks."
              if args.train_sim else
              "\n\nBoth compared models train on the simulated training scenes, then are fine-tuned from those weights "
              "on the stages' train blocks with the round's settings (simulated frames replayed); the sim-only row is "
              "the 6DPoseCNN fine-tune's start." if args.from_sim else
              "\n\nBoth compared models train on the stages' train blocks only.")
    table += f"\n\ndataset: {args.dataset or 'simulated (protocol stages)'}; config: {args.config or 'configs/default.yaml'}; max frames per scene: {args.max_frames}; " \
             f"epochs {pc.train.epochs_predict}+{pc.train.epochs_refine} (baseline segmentation " \
             f"{pc.train.epochs_segment}); threads {args.threads}\n"
    write_results(args.name, records, table)
    print(table)
    if args.keep is not None:
        import shutil

        shutil.copytree(work, args.keep, dirs_exist_ok=True, ignore=shutil.ignore_patterns("dataset"))
    tmp.cleanup()


if __name__ == "__main__":
    main(sys.argv[1:])
