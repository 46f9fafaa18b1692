"""Checkpoints of the pose models and the detector: their formats, saving and loading, and
the models rebuilt from a loaded checkpoint. Training (:mod:`selfpose.pose.train`) writes
them; inference, evaluation and the depth refiner read them through this module alone, so
none of them imports training.

A checkpoint is a ``torch.save`` dict with a ``format`` (:data:`POSE_FORMAT`,
:data:`DETECTOR_FORMAT`), the state_dicts, the model config and obj_ids (and, from
training, data hashes, the history, the optimiser state and the weight average).
"""

from __future__ import annotations

import io
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import nn

from selfpose.config import DetectorConfig, PoseModelConfig
from selfpose.errors import InputError
from selfpose.io.files import atomic_write_bytes
from selfpose.io.models import ObjectModel, surface_points
from selfpose.pose.densefusion import (
    DenseFusionNet,
    PointSegmentationNet,
    gather_crop_points,
    sample_segmented,
    segmented_target,
)
from selfpose.pose.detector import Detector
from selfpose.pose.posecnn import (
    CorrespondenceRefiner,
    PointPoseOutput,
    PoseCNN6D,
    PoseRefiner,
    select_pose,
)

POSE_FORMAT = "selfpose-pose-v1"
DETECTOR_FORMAT = "selfpose-detector-v1"


class PoseSystem(nn.Module):
    """A pose net (6DPoseCNN or the DenseFusion-style baseline), its refiner and, for the
    baseline with ``mcfg.baseline_segmentation == "learned"``, its segmentation net
    (``segmenter``; None otherwise).

    Batches are collated crops (:func:`selfpose.pose.data.collate_pose`): rgb (B, 3, S, S),
    points (B, N, 3) m camera frame, pix (B, N, 2), mask (B, N), obj_index (B,) (labels
    (B, N) in training). The baseline's segmenter picks its points from them, in training and
    at test alike (:meth:`forward_net`)."""

    def __init__(self, kind: str, mcfg: PoseModelConfig, obj_ids: list[int]) -> None:
        super().__init__()
        if kind not in ("posecnn", "densefusion"):
            raise ValueError(f"unknown pose model kind {kind!r}")
        self.kind, self.mcfg, self.obj_ids = kind, mcfg, list(obj_ids)
        cls = PoseCNN6D if kind == "posecnn" else DenseFusionNet
        self.net = cls(mcfg, len(obj_ids))
        self.segmenter = PointSegmentationNet(mcfg, len(obj_ids)) \
            if kind == "densefusion" and mcfg.baseline_segmentation == "learned" else None
        if kind == "posecnn" and mcfg.refiner == "correspondence":
            self.refiner = CorrespondenceRefiner(mcfg.rgb_channels, mcfg.refine_dims, len(obj_ids),
                                                 mcfg.refine_model_points, mcfg.refine_solver, mcfg.refine_gate)
        else:  # DenseFusion's refiner: residual pose regression on the points in the estimate's frame
            self.refiner = PoseRefiner(mcfg.rgb_channels, mcfg.refine_dims, len(obj_ids))

    def set_models(self, models: Mapping[int, ObjectModel]) -> None:
        """Give a correspondence refiner its objects' surfaces (seeded samples with normals)."""
        if isinstance(self.refiner, CorrespondenceRefiner):
            for k, o in enumerate(self.obj_ids):
                pts, nrm = surface_points(models[o], self.mcfg.refine_model_points, seed=o)
                self.refiner.set_model(k, torch.from_numpy(pts), torch.from_numpy(nrm))

    def segment(self, batch: dict[str, torch.Tensor], generator: torch.Generator | None = None
                ) -> tuple[dict[str, torch.Tensor], torch.Tensor | None]:
        """The pose net's input and the segmentation it came from: for the baseline with a
        segmenter, ``mcfg.baseline_points`` points drawn per crop among those it segments as
        target (``seg_threshold``; no gradient: the segmenter trains in its own stage) and that
        target (B, N) bool over the batch's points; otherwise the batch itself and None. A batch
        with ``presegmented`` True (its points already the object's: an oracle mask) skips the
        segmenter and draws among all its valid points."""
        if self.segmenter is None:
            return batch, None
        with torch.no_grad():
            if bool(batch.get("presegmented", False)):
                target = batch["mask"]
            else:
                logits = self.segmenter(batch["rgb"], batch["points"], batch["pix"], batch["mask"], batch["obj_index"])
                target = segmented_target(logits, batch["mask"], self.mcfg.seg_threshold)
            index = sample_segmented(target, self.mcfg.baseline_points, generator)
        return gather_crop_points(batch, index), target

    def forward_net(self, batch: dict[str, torch.Tensor], generator: torch.Generator | None = None
                    ) -> tuple[PointPoseOutput, dict[str, torch.Tensor], torch.Tensor | None]:
        """(net output on the segmented batch, that batch, the segmentation target or None):
        the one path by which training and inference run the pose net (:meth:`segment`)."""
        nb, seg = self.segment(batch, generator)
        return self.net(nb["rgb"], nb["points"], nb["pix"], nb["mask"], nb["obj_index"]), nb, seg

    @torch.no_grad()
    def run(self, batch: dict[str, torch.Tensor], refine: bool = True, T_init: torch.Tensor | None = None,
            iterations: int | None = None, generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        """Poses for a collated batch: T (B, 4, 4) after ``iterations`` refiner steps (default
        ``refine_iterations``; none unless ``refine``) from T_init (default the net's pose),
        T_init, conf (B,) of the net's best point, target (B, N) bool: the batch's points
        segmented as target (the segmenter's for the baseline, the net's for 6DPoseCNN)."""
        out, nb, seg = self.forward_net(batch, generator)
        T0, conf, target = select_pose(out, nb["mask"], self.mcfg.seg_threshold, self.mcfg.pose_top_k)
        if T_init is not None:
            if T_init.shape != T0.shape:
                raise ValueError(f"T_init {tuple(T_init.shape)} expected {tuple(T0.shape)}")
            T0 = T_init.to(T0)
        n = (self.mcfg.refine_iterations if iterations is None else int(iterations)) if refine else 0
        T = self.refiner.iterate(nb["points"], out.colour, target, T0, nb["obj_index"], n)[-1] if n > 0 else T0
        return {"T": T, "T_init": T0, "conf": conf, "target": seg if seg is not None else target}

    @torch.no_grad()
    def estimate(self, batch: dict[str, torch.Tensor], refine: bool = True,
                 generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        """Poses for a collated batch: T (B, 4, 4) (refined when ``refine``), T_init, conf (B,),
        target (B, N) bool points labelled target (see :meth:`run`)."""
        return self.run(batch, refine=refine, generator=generator)


def save_checkpoint(path: str | Path, obj: dict[str, Any]) -> Path:
    """Write a checkpoint dict with ``torch.save``, atomically."""
    buf = io.BytesIO()
    torch.save(obj, buf)
    return atomic_write_bytes(path, buf.getvalue())


def load_checkpoint(path: str | Path, expected_format: str) -> dict[str, Any]:
    """Load a checkpoint dict (CPU) and check its format; InputError otherwise."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "checkpoint not found")
    try:
        ck = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as err:  # noqa: BLE001 - any unpickling failure is bad input
        raise InputError(path, f"not a readable torch checkpoint ({type(err).__name__})") from None
    if not isinstance(ck, dict) or ck.get("format") != expected_format:
        raise InputError(path, f"not a {expected_format} checkpoint")
    return ck


def pose_system_from_checkpoint(ck: dict[str, Any]) -> PoseSystem:
    """Rebuild a :class:`PoseSystem` from a loaded pose checkpoint dict."""
    # checkpoints written before the correspondence refiner have a regression refiner, those
    # before the point-to-plane solve a Kabsch one, and baselines before the learned
    # segmentation were trained on ground-truth-mask points and tested on a depth gate
    mc = {"refiner": "regression", "refine_solver": "point_to_point", "baseline_segmentation": "depth_gate",
          **ck["model_config"]}
    sys_ = PoseSystem(ck["kind"], PoseModelConfig.model_validate(mc), ck["obj_ids"])
    sys_.net.load_state_dict(ck["net"])
    sys_.refiner.load_state_dict(ck["refiner"])
    if sys_.segmenter is not None:
        if "segmenter" not in ck:
            raise InputError("checkpoint", "a baseline with a learned segmentation but no segmenter weights")
        sys_.segmenter.load_state_dict(ck["segmenter"])
    return sys_.eval()


def detector_from_checkpoint(ck: dict[str, Any]) -> Detector:
    """Rebuild a :class:`Detector` from a loaded detector checkpoint dict."""
    det = Detector(DetectorConfig.model_validate(ck["config"]), ck["obj_ids"])
    det.load_state_dict(ck["state_dict"])
    return det.eval()
