"""Training of the detector and of the pose models (pure library, no MLflow/Prefect).

Pose training has the paper's two stages: (1) prediction: the CNN, RandLA-Net, fusion
and heads with L = w1 L_ct + w2 L_s; (2) refinement: the refiner alone, everything else
frozen, on the detached estimates of the frozen net. The DenseFusion-style baseline with a
learned segmentation has a stage before them, as DenseFusion does: (0) segmentation: its
segmentation net alone, focal loss on the crops' target/background labels; the prediction
and refinement stages then run the pose net on the points it segments (frozen), as
inference does (:meth:`selfpose.pose.checkpoint.PoseSystem.forward_net`). Adam, seeds fixed, data order and
augmentation a function of (seed, epoch). Variable point counts are handled by
pad-and-mask (see :mod:`selfpose.pose.data`), so batches of crops with different
point counts run as one step.

Checkpoints (:mod:`selfpose.pose.checkpoint`) are ``torch.save`` dicts: state_dicts, the
model/train configs, obj_ids, data hashes, the history and the optimiser state (and the
weight average, with ``ema_decay``); the last one (``*.last.pt``) lets a run resume after an interruption at the
next epoch. Each finished epoch is reported through an optional callback (MLflow logging
hooks in there).
"""

from __future__ import annotations

import random
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.utils.data import DataLoader

from selfpose.annotate.scale import diameter_length_m
from selfpose.config import DetectorConfig, PoseModelConfig, TrainConfig
from selfpose.errors import InputError
from selfpose.io.files import file_digest
from selfpose.io.models import ObjectModel
from selfpose.pose.checkpoint import (
    DETECTOR_FORMAT,
    POSE_FORMAT,
    PoseSystem,
    detector_from_checkpoint,
    load_checkpoint,
    save_checkpoint,
)
from selfpose.pose.data import (
    CropItem,
    DetectionItem,
    Frame,
    PoseCropDataset,
    collate_pose,
    object_size_px,
)
from selfpose.pose.detector import (
    Detection,
    Detector,
    average_precision,
    decode_detections,
    detector_loss,
    input_scale_for,
    prepare_images,
)
from selfpose.pose.layers import masked_mean, perturb_poses
from selfpose.pose.losses import focal_loss, pose_distance, pose_loss
from selfpose.pose.posecnn import (
    select_pose,
    to_object_frame,
)
from selfpose.split import hold_out_frames

# the seed offset of each stage's data order (fixed per stage, so adding a stage leaves the others' orders)
STAGE_SEED = {"predict": 0, "refine": 1, "segment": 2}


@dataclass
class EpochReport:
    """One finished epoch. ``model``: posecnn | densefusion | detector; ``stage``: segment |
    predict | refine | detect; ``epoch``: index within the stage; metrics: validation figures
    (metres for add_*, shares 0-1 for acc_*)."""

    model: str
    stage: str
    epoch: int
    train_loss: float
    metrics: dict[str, float] = field(default_factory=dict)
    seconds: float = 0.0
    samples_per_s: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


EpochCallback = Callable[[EpochReport], None]


def seed_everything(seed: int) -> None:
    """Seed Python, NumPy and torch (CPU) RNGs."""
    random.seed(seed)
    np.random.seed(seed % (2**32))
    torch.manual_seed(seed)


@torch.no_grad()
def evaluate_crops(system: PoseSystem, ds: PoseCropDataset, batch_size: int = 16) -> dict[str, float]:
    """Validation figures on crops: mean ADD(-S) of the initial and refined pose (m), share < 2 cm,
    and point segmentation accuracy (6DPoseCNN's head, the baseline's segmenter)."""
    system.eval()
    d_init, d_ref, seg_ok, seg_n = [], [], 0, 0
    for batch in DataLoader(ds, batch_size=batch_size, shuffle=False, collate_fn=collate_pose):
        est = system.estimate(batch, refine=True)
        d_init.append(pose_distance(est["T_init"], batch["model_points"], batch["T_gt"], batch["symmetric"]))
        d_ref.append(pose_distance(est["T"], batch["model_points"], batch["T_gt"], batch["symmetric"]))
        if system.net.has_segmentation or system.segmenter is not None:
            pred = est["target"]
            lab = batch["labels"].bool()
            seg_ok += int(((pred == lab) & batch["mask"]).sum())
            seg_n += int(batch["mask"].sum())
    di, dr = torch.cat(d_init).numpy(), torch.cat(d_ref).numpy()
    out = {"add_init": float(di.mean()), "add_refined": float(dr.mean()),
           "acc2cm_init": float((di < 0.02).mean()), "acc2cm_refined": float((dr < 0.02).mean())}
    if seg_n:
        out["seg_acc"] = seg_ok / seg_n
    return out


class WeightAverage:
    """Exponential moving average of a module's parameters (buffers are not averaged).

    ``update`` after each optimiser step: avg <- d avg + (1 - d) w, with the decay ramped as
    min(decay, (1 + t) / (10 + t)) over the first steps t, so the average does not remember the
    starting weights for long. ``copy_to`` writes the average into the module."""

    def __init__(self, module: nn.Module, decay: float) -> None:
        self.decay, self.steps = float(decay), 0
        self.shadow = {k: p.detach().clone() for k, p in module.named_parameters()}

    @torch.no_grad()
    def update(self, module: nn.Module) -> None:
        d = min(self.decay, (1 + self.steps) / (10 + self.steps))
        for k, p in module.named_parameters():
            self.shadow[k].mul_(d).add_(p.detach(), alpha=1 - d)
        self.steps += 1

    @torch.no_grad()
    def copy_to(self, module: nn.Module) -> None:
        for k, p in module.named_parameters():
            p.copy_(self.shadow[k])

    def state_dict(self) -> dict[str, Any]:
        return {"decay": self.decay, "steps": self.steps, "shadow": self.shadow}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.decay, self.steps = float(state["decay"]), int(state["steps"])
        self.shadow = {k: v.clone() for k, v in state["shadow"].items()}


def train_pose(
    train_items: list[CropItem],
    val_items: list[CropItem],
    models: dict[int, ObjectModel],
    mcfg: PoseModelConfig,
    tcfg: TrainConfig,
    out_path: str | Path,
    baseline: bool = False,
    callback: EpochCallback | None = None,
    data_hashes: dict[str, str] | None = None,
    resume: bool = True,
    init_checkpoint: str | Path | None = None,
) -> Path:
    """Train 6DPoseCNN (or, ``baseline=True``, the DenseFusion-style net) in two stages.

    Writes ``out_path`` (final checkpoint) and ``out_path.last.pt`` after every epoch
    (resumed from when ``resume`` and its configs and data hashes match).
    ``init_checkpoint``: start from these weights (fine-tuning on pseudo-labels).
    Returns ``out_path``."""
    if not train_items:
        raise InputError("training data", "no crops with enough target depth points")
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    last_path = out_path.with_suffix(".last.pt")
    torch.set_num_threads(tcfg.num_threads)
    seed_everything(tcfg.seed)
    obj_ids = sorted({it.obj_id for it in train_items})
    kind = "densefusion" if baseline else "posecnn"
    system = PoseSystem(kind, mcfg, obj_ids)
    if init_checkpoint is not None:
        ck0 = load_checkpoint(init_checkpoint, POSE_FORMAT)
        if ck0["kind"] != kind or ck0["obj_ids"] != obj_ids:
            raise InputError(init_checkpoint, f"checkpoint is {ck0['kind']} for {ck0['obj_ids']}, need {kind} for {obj_ids}")
        ref0 = ck0["model_config"].get("refiner", "regression")
        if kind == "posecnn" and ref0 != mcfg.refiner:
            raise InputError(init_checkpoint, f"checkpoint has a {ref0} refiner, the config a {mcfg.refiner} one")
        system.net.load_state_dict(ck0["net"])
        if system.segmenter is not None and "segmenter" in ck0:
            system.segmenter.load_state_dict(ck0["segmenter"])
        # the surface samples are refilled from the models below, at this config's density
        surface = {"model_xyz", "model_normals"}
        learned = {k: v for k, v in ck0["refiner"].items() if k not in surface}
        missing, unexpected = system.refiner.load_state_dict(learned, strict=False)
        if unexpected or set(missing) - surface:
            raise InputError(init_checkpoint, f"refiner weights do not fit this config: missing {missing}, "
                             f"unexpected {unexpected}")
    system.set_models(models)
    perturb_m = refine_perturbations_m(tcfg, [models[o].diameter_m for o in obj_ids])
    hashes = dict(data_hashes or {})
    meta = {"format": POSE_FORMAT, "kind": kind, "obj_ids": obj_ids, "model_config": mcfg.model_dump(mode="json"),
            "train_config": tcfg.model_dump(mode="json"), "data_hashes": hashes,
            "n_train": len(train_items), "n_val": len(val_items),
            "diameters": {str(o): float(models[o].diameter_m) for o in obj_ids},
            "symmetric": {str(o): bool(models[o].symmetric) for o in obj_ids},
            "model_points": {str(o): models[o].sample_points(300, seed=o).round(6).tolist() for o in obj_ids}}
    # a baseline with a learned segmentation gets the crops' points as 6DPoseCNN does and picks its
    # own among them; the old baseline drew them from the ground-truth mask
    gt_points = baseline and system.segmenter is None
    ds = PoseCropDataset(train_items, models, obj_ids, mcfg, tcfg, train=True, baseline=gt_points, seed=tcfg.seed)
    val_ds = PoseCropDataset(val_items, models, obj_ids, mcfg, tcfg, train=False, baseline=gt_points,
                             seed=tcfg.seed) if val_items else None
    stages = [("segment", tcfg.epochs_segment if system.segmenter is not None else 0),
              ("predict", tcfg.epochs_predict), ("refine", tcfg.epochs_refine if mcfg.refine_iterations else 0)]
    history: list[dict[str, Any]] = []
    start_stage, start_epoch, opt_state = 0, 0, None
    avg_state: dict[str, Any] | None = None
    if resume and last_path.is_file():
        ck = load_checkpoint(last_path, POSE_FORMAT)
        same = all(ck[k] == meta[k] for k in ("kind", "obj_ids", "model_config", "train_config", "data_hashes"))
        if same:
            system.net.load_state_dict(ck["net"])
            system.refiner.load_state_dict(ck["refiner"])
            if system.segmenter is not None:
                system.segmenter.load_state_dict(ck["segmenter"])
            history = ck["history"]
            start_stage, start_epoch, opt_state = ck["stage_index"], ck["epoch"] + 1, ck["optimizer"]
            avg_state = ck.get("weight_average")
            torch.set_rng_state(ck["torch_rng"])
    for si, (stage, n_epochs) in enumerate(stages):
        if si < start_stage:
            continue
        refine = stage == "refine"
        for p in system.net.parameters():
            p.requires_grad_(stage == "predict")
        trained = {"segment": system.segmenter, "predict": system.net, "refine": system.refiner}[stage]
        if trained is None:  # no segmenter: its stage has no epochs
            continue
        opt = torch.optim.Adam(list(trained.parameters()), lr=tcfg.refine_lr if refine else tcfg.lr)
        avg = WeightAverage(trained, tcfg.ema_decay) if tcfg.ema_decay and n_epochs > 0 else None
        first = start_epoch if si == start_stage else 0
        if si == start_stage and opt_state is not None:
            opt.load_state_dict(opt_state)
            if avg is not None and avg_state is not None:
                avg.load_state_dict(avg_state)
        base_lr = tcfg.refine_lr if refine else tcfg.lr
        for epoch in range(first, n_epochs):
            t0 = time.perf_counter()
            frac = epoch / max(n_epochs - 1, 1)
            for grp in opt.param_groups:
                grp["lr"] = base_lr * (tcfg.lr_final_fraction + (1 - tcfg.lr_final_fraction)
                                       * 0.5 * (1 + np.cos(np.pi * frac)))
            warm = not refine and epoch < tcfg.confidence_warmup_epochs
            ds.set_epoch(epoch + 1000 * STAGE_SEED[stage])
            gen = torch.Generator().manual_seed(tcfg.seed * 7919 + epoch + 1000 * STAGE_SEED[stage])
            loader = DataLoader(ds, batch_size=tcfg.batch_size, shuffle=True, collate_fn=collate_pose, generator=gen)
            system.train()
            total, n_seen = 0.0, 0
            for batch in loader:
                if refine:
                    loss = _refine_step(system, batch, tcfg.refine_perturb_deg, perturb_m)
                elif stage == "segment":
                    loss = _segment_step(system, batch, mcfg.focal_gamma)
                else:
                    loss = _predict_step(system, batch, mcfg, warm)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                if avg is not None:
                    avg.update(trained)
                total += float(loss.detach()) * len(batch["rgb"])
                n_seen += len(batch["rgb"])
            secs = time.perf_counter() - t0
            if avg is not None and epoch == n_epochs - 1:
                avg.copy_to(trained)  # the stage ends on the average: validated, saved, used by the next stage
            metrics = evaluate_crops(system, val_ds) if val_ds is not None else {}
            rep = EpochReport(kind, stage, epoch, total / max(n_seen, 1), metrics, secs, n_seen / max(secs, 1e-9))
            history.append(rep.to_dict())
            save_checkpoint(last_path, {**meta, **_weights(system), "optimizer": opt.state_dict(), "stage_index": si, "epoch": epoch,
                              "history": history, "torch_rng": torch.get_rng_state(),
                              "weight_average": avg.state_dict() if avg is not None else None})
            if callback is not None:
                callback(rep)
        start_epoch, opt_state, avg_state = 0, None, None
    for p in system.net.parameters():
        p.requires_grad_(True)
    save_checkpoint(out_path, {**meta, **_weights(system), "history": history, "use_refiner": refiner_helps(history)})
    return out_path


def _weights(system: PoseSystem) -> dict[str, Any]:
    """The state_dicts a pose checkpoint holds: net, refiner and (the baseline's) segmenter."""
    out = {"net": system.net.state_dict(), "refiner": system.refiner.state_dict()}
    if system.segmenter is not None:
        out["segmenter"] = system.segmenter.state_dict()
    return out


def refiner_helps(history: list[dict[str, Any]]) -> bool:
    """Whether inference should apply the refiner: the last validation of the run shows a
    refined mean ADD no higher than the initial one (True when there was no validation).
    A refiner trained for a few epochs on a small set can make poses worse; model selection
    on the validation split decides, as it would for any other hyper-parameter."""
    m = history[-1]["metrics"] if history else {}
    if "add_init" not in m or "add_refined" not in m:
        return True
    return bool(m["add_refined"] <= m["add_init"])


def _segment_step(system: PoseSystem, batch: dict[str, torch.Tensor], gamma: float) -> torch.Tensor:
    """The baseline segmenter's focal loss on the crops' target/background labels (valid points)."""
    if system.segmenter is None:
        raise ValueError("this pose system has no segmentation net")
    logits = system.segmenter(batch["rgb"], batch["points"], batch["pix"], batch["mask"], batch["obj_index"])
    return focal_loss(logits, batch["labels"], batch["mask"], gamma)


def _predict_step(
    system: PoseSystem, batch: dict[str, torch.Tensor], mcfg: PoseModelConfig, warmup: bool = False
) -> torch.Tensor:
    out, batch, _ = system.forward_net(batch)  # the baseline: on the points its segmenter picks
    parts = pose_loss(out.R, out.t, out.conf, out.seg_logit, batch["labels"], batch["mask"], batch["model_points"],
                      batch["T_gt"], batch["symmetric"], mcfg.confidence_w, mcfg.focal_gamma, mcfg.w_pose, mcfg.w_seg,
                      warmup)
    return parts.total


def refine_perturbations_m(tcfg: TrainConfig, diameters_m: list[float]) -> torch.Tensor:
    """(n_objects,) float64: the refiner's training translation sigma (metres) per object, in
    the order of ``diameters_m`` (the pose system's obj_ids): ``refine_perturb`` x each
    diameter, or ``refine_perturb_m`` for all (the robot's defaults give its former 8 mm)."""
    return torch.tensor([diameter_length_m(tcfg.refine_perturb, tcfg.refine_perturb_m, d) for d in diameters_m],
                        dtype=torch.float64)


def _refine_step(system: PoseSystem, batch: dict[str, torch.Tensor], perturb_deg: float = 0.0,
                 perturb_m: float | torch.Tensor = 0.0) -> torch.Tensor:
    """Mean ADD(-S) over the refiner's iterations from the frozen net's estimates; with
    ``perturb_deg`` / ``perturb_m`` the estimates get random extra errors first, so the
    refiner sees a wider spread of errors than the net's own on its training crops.
    ``perturb_m``: metres for every crop, or (n_objects,) per object (indexed by the batch's
    ``obj_index``, :func:`refine_perturbations_m`)."""
    mcfg = system.mcfg
    sigma = perturb_m[batch["obj_index"]] if isinstance(perturb_m, torch.Tensor) else perturb_m
    with torch.no_grad():
        out, batch, _ = system.forward_net(batch)
        T0, _, target = select_pose(out, batch["mask"], mcfg.seg_threshold, mcfg.pose_top_k)
        if perturb_deg > 0 or float(torch.as_tensor(sigma).max()) > 0:
            T0 = perturb_poses(T0, perturb_deg, sigma)
    # ADD of every step; a refiner that predicts the points' model coordinates also pays their
    # error on the target points against T_gt^-1 p (dense supervision)
    T_gt = batch["T_gt"]
    truth = to_object_frame(batch["points"], T_gt)
    on = target & batch["labels"].bool() & ~batch["symmetric"][:, None]
    losses, T = [], T0
    for _ in range(mcfg.refine_iterations):
        T, model_xyz = system.refiner.step(batch["points"], out.colour, target, T.detach(), batch["obj_index"])
        loss = pose_distance(T, batch["model_points"], T_gt, batch["symmetric"]).mean()
        if model_xyz is not None:
            loss = loss + masked_mean((model_xyz - truth).norm(dim=-1), on, dim=(0, 1))
        losses.append(loss)
    return torch.stack(losses).mean()


@torch.no_grad()
def evaluate_detector(det: Detector, items: list[DetectionItem], batch_size: int = 16) -> dict[str, float]:
    """Box AP50 and mean best IoU per GT box on detector items (pixels of the detector's scale)."""
    det.eval()
    dets: list[list[Detection]] = []
    for i in range(0, len(items), batch_size):
        chunk = items[i : i + batch_size]
        dets += decode_detections(det(prepare_images([c.image for c in chunk])), det.cfg, det.obj_ids, 1.0)
    ap50, miou = average_precision(dets, [(c.boxes, c.classes) for c in items], det.n_classes)
    return {"ap50": ap50, "mean_iou": miou}


def _flip_item(it: DetectionItem) -> DetectionItem:
    w = it.image.shape[1]
    b = it.boxes.copy()
    b[:, 0] = w - b[:, 0] - b[:, 2]
    return DetectionItem(np.ascontiguousarray(it.image[:, ::-1]), b, it.classes)


def sized_detector_config(dcfg: DetectorConfig, frames: list[Frame], obj_ids: list[int]) -> DetectorConfig:
    """``dcfg`` with the input scale for the training frames' objects
    (:func:`~selfpose.pose.detector.input_scale_for` of their median box side,
    :func:`~selfpose.pose.data.object_size_px`); the detector's checkpoint keeps it, so
    inference resizes as training did."""
    return dcfg.model_copy(update={"input_scale": input_scale_for(dcfg, object_size_px(frames, obj_ids))})


def train_detector(
    train_items: list[DetectionItem],
    val_items: list[DetectionItem],
    obj_ids: list[int],
    dcfg: DetectorConfig,
    tcfg: TrainConfig,
    out_path: str | Path,
    callback: EpochCallback | None = None,
    data_hashes: dict[str, str] | None = None,
    resume: bool = True,
    init_checkpoint: str | Path | None = None,
) -> Path:
    """Train the detector (Adam, seeded; horizontal-flip and brightness augmentation), from
    scratch or, with ``init_checkpoint``, fine-tuned from that detector's weights (its
    architecture and input scale kept; ``dcfg``'s epochs, batch size and learning rate).

    Checkpoint: {format, config, obj_ids, state_dict, data_hashes, history}; ``.last.pt``
    after each epoch for resuming. Returns ``out_path``."""
    if not train_items:
        raise InputError("training data", "no detector training frames")
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    last_path = out_path.with_suffix(".last.pt")
    torch.set_num_threads(tcfg.num_threads)
    seed_everything(tcfg.seed + 1)
    init_digest = None
    if init_checkpoint is None:
        det = Detector(dcfg, obj_ids)
    else:
        ck0 = load_checkpoint(init_checkpoint, DETECTOR_FORMAT)
        if list(ck0["obj_ids"]) != list(obj_ids):
            raise InputError(init_checkpoint, f"detector is for objects {ck0['obj_ids']}, the data has {obj_ids}")
        det = detector_from_checkpoint(ck0)
        dcfg = det.cfg.model_copy(update={k: getattr(dcfg, k) for k in ("epochs", "batch_size", "lr")})
        det.cfg = dcfg
        init_digest = file_digest(init_checkpoint)
    opt = torch.optim.Adam(det.parameters(), lr=dcfg.lr)
    meta = {"format": DETECTOR_FORMAT, "config": dcfg.model_dump(mode="json"), "obj_ids": list(obj_ids),
            "data_hashes": dict(data_hashes or {}), "seed": tcfg.seed, "init_digest": init_digest}
    history: list[dict[str, Any]] = []
    first = 0
    if resume and last_path.is_file():
        ck = load_checkpoint(last_path, DETECTOR_FORMAT)
        if all(ck.get(k) == meta[k] for k in ("config", "obj_ids", "data_hashes", "seed", "init_digest")):
            det.load_state_dict(ck["state_dict"])
            opt.load_state_dict(ck["optimizer"])
            history, first = ck["history"], ck["epoch"] + 1
    for epoch in range(first, dcfg.epochs):
        t0 = time.perf_counter()
        rng = np.random.default_rng((tcfg.seed, epoch))
        order = rng.permutation(len(train_items))
        det.train()
        total, n_seen = 0.0, 0
        for i in range(0, len(order), dcfg.batch_size):
            chunk = [train_items[j] for j in order[i : i + dcfg.batch_size]]
            chunk = [_flip_item(c) if rng.random() < 0.5 else c for c in chunk]
            imgs = prepare_images([c.image for c in chunk])
            imgs = (imgs * torch.from_numpy(rng.uniform(0.7, 1.3, (len(chunk), 1, 1, 1))).float()).clamp(0, 1)
            loss = detector_loss(det(imgs), [torch.from_numpy(c.boxes) for c in chunk],
                                 [torch.from_numpy(c.classes) for c in chunk], dcfg, tuple(imgs.shape[-2:]))
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(chunk)
            n_seen += len(chunk)
        secs = time.perf_counter() - t0
        metrics = evaluate_detector(det, val_items) if val_items else {}
        rep = EpochReport("detector", "detect", epoch, total / max(n_seen, 1), metrics, secs, n_seen / max(secs, 1e-9))
        history.append(rep.to_dict())
        save_checkpoint(last_path, {**meta, "state_dict": det.state_dict(), "optimizer": opt.state_dict(),
                          "epoch": epoch, "history": history})
        if callback is not None:
            callback(rep)
    save_checkpoint(out_path, {**meta, "state_dict": det.state_dict(), "history": history})
    return out_path


@dataclass
class TrainResult:
    """Paths written by :func:`train_from_dataset` and the per-epoch history of each model."""

    pose_checkpoint: Path
    detector_checkpoint: Path | None
    history: dict[str, list[dict[str, Any]]]
    n_train_frames: int  # the pose model's, replayed frames included
    n_val_frames: int
    seconds: float
    n_detector_frames: int = 0  # the detector's training frames (the scenes' own; 0: no detector trained)


def replay_frames(pool: list, n_train: int, share: float, seed: int) -> list:
    """Frames from ``pool`` to add to ``n_train`` training frames so that they make ``share``
    of the whole: ``round(n_train * share / (1 - share))`` of them, drawn seeded without
    repeats (the pool cycled in a new order if it is smaller). Returns them in draw order;
    an empty list for an empty pool or ``share`` 0. Raises ValueError for ``share`` outside
    [0, 1)."""
    if not 0.0 <= share < 1.0:
        raise ValueError(f"share must be in [0, 1), got {share}")
    n = int(round(n_train * share / (1.0 - share)))
    if not pool or n == 0:
        return []
    rng = np.random.default_rng(seed)
    idx: list[int] = []
    while len(idx) < n:
        idx += rng.permutation(len(pool)).tolist()
    return [pool[i] for i in idx[:n]]


def train_from_dataset(
    dataset_dir: str | Path,
    scenes: list[str],
    out_dir: str | Path,
    cfg: Any,
    baseline: bool = False,
    detector: bool = True,
    callback: EpochCallback | None = None,
    init_checkpoint: str | Path | None = None,
    val_scenes: list[str] | None = None,
    resume: bool = True,
    replay_scenes: list[str] | None = None,
    replay_share: float = 0.0,
    init_detector: str | Path | None = None,
) -> TrainResult:
    """Train the detector and the pose model (``baseline``: DenseFusion-style) on BOP scenes.
    ``init_checkpoint`` / ``init_detector``: fine-tune from these pose / detector checkpoints
    (a fine-tuned detector keeps the champion's input scale and architecture).

    cfg: a :class:`selfpose.config.SelfposeConfig` (its ``pose`` section is used).
    Validation: ``val_scenes`` if given, else a seeded ``val_fraction`` of the frames.
    Replay: with ``replay_scenes`` (scenes of the same dataset) and ``replay_share`` in
    [0, 1), frames drawn from those scenes (seeded, without repeats while they last) are
    added to the pose model's training frames so that they make ``replay_share`` of them;
    the detector trains on ``scenes``' own frames, and validation never includes replayed ones.
    Writes ``out_dir/pose.pt``, ``out_dir/detector.pt`` (if ``detector``), ``history.json``
    and ``loss_curve.png``."""
    from selfpose.io.files import atomic_write_json
    from selfpose.io.models import load_models
    from selfpose.pose.data import (
        build_crop_items,
        build_detection_items,
        dataset_digest,
        read_bop_frames,
    )
    from selfpose.pose.evaluate import plot_loss_curves

    t0 = time.perf_counter()
    pc = cfg.pose
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    models = load_models(Path(dataset_dir) / "models")
    frames = list(read_bop_frames(dataset_dir, scenes, pc.train.max_train_frames))
    if val_scenes:
        train_frames, val_frames = frames, list(read_bop_frames(dataset_dir, val_scenes, pc.train.max_train_frames))
    else:
        train_frames, val_frames = hold_out_frames(frames, pc.train.val_fraction, pc.train.seed)
    if not 0.0 <= replay_share < 1.0:
        raise ValueError(f"replay_share must be in [0, 1), got {replay_share}")
    own_frames = train_frames  # the detector's: the boxes the pose model crops from are found in these scenes
    # what each model trains on, for resuming from a checkpoint: the detector the scenes' own frames,
    # the pose model those and the replayed frames (their scenes and share)
    det_hashes = hashes = dataset_digest(dataset_dir, list(scenes) + list(val_scenes or []))
    if replay_scenes and replay_share > 0:
        pool = list(read_bop_frames(dataset_dir, replay_scenes, pc.train.max_train_frames))
        train_frames = train_frames + replay_frames(pool, len(train_frames), replay_share, pc.train.seed)
        hashes = det_hashes | dataset_digest(dataset_dir, replay_scenes) | {"replay_share": repr(float(replay_share))}
    obj_ids = sorted({i.obj_id for f in train_frames for i in f.instances if i.obj_id in models})
    if not obj_ids:
        raise InputError(Path(dataset_dir) / "scenes", f"no GT instances of known models in scenes {scenes}")
    history: dict[str, list[dict[str, Any]]] = {}
    det_path = None
    if detector:
        dcfg = (sized_detector_config(pc.detector, own_frames, obj_ids) if init_detector is None else
                DetectorConfig.model_validate(load_checkpoint(init_detector, DETECTOR_FORMAT)["config"]))
        tr_d = build_detection_items(own_frames, obj_ids, dcfg.input_scale)
        va_d = build_detection_items(val_frames, obj_ids, dcfg.input_scale)
        det_path = train_detector(tr_d, va_d, obj_ids, dcfg if init_detector is None else pc.detector, pc.train,
                                  out_dir / "detector.pt", callback, det_hashes, resume, init_detector)
        history["detector"] = load_checkpoint(det_path, DETECTOR_FORMAT)["history"]
        del tr_d, va_d
    tr = build_crop_items(train_frames, pc.model, pc.train, pc.train.seed, train=True, obj_ids=obj_ids)
    va = build_crop_items(val_frames, pc.model, pc.train, pc.train.seed + 1, train=False, obj_ids=obj_ids)
    n_tr, n_va, n_det = len(train_frames), len(val_frames), len(own_frames) if detector else 0
    del frames, train_frames, val_frames, own_frames
    pose_path = train_pose(tr, va, models, pc.model, pc.train, out_dir / "pose.pt", baseline, callback,
                           hashes, resume, init_checkpoint)
    kind = "densefusion" if baseline else "posecnn"
    history[kind] = load_checkpoint(pose_path, POSE_FORMAT)["history"]
    atomic_write_json(out_dir / "history.json", history)
    plot_loss_curves(history, out_dir / "loss_curve.png")
    return TrainResult(pose_path, det_path, history, n_tr, n_va, time.perf_counter() - t0, n_det)
