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
from selfpose.pose.densefusion import DenseFusionNet
from selfpose.pose.detector import Detector
from selfpose.pose.posecnn import CorrespondenceRefiner, PoseCNN6D, PoseRefiner, select_pose

POSE_FORMAT = "selfpose-pose-v1"
DETECTOR_FORMAT = "selfpose-detector-v1"


class PoseSystem(nn.Module):
    """A pose net (6DPoseCNN or the DenseFusion-style baseline) and its refiner."""

    def __init__(self, kind: str, mcfg: PoseModelConfig, obj_ids: list[int]) -> None:
        super().__init__()
        if kind not in ("posecnn", "densefusion"):
            raise ValueError(f"unknown pose model kind {kind!r}")
        self.kind, self.mcfg, self.obj_ids = kind, mcfg, list(obj_ids)
        cls = PoseCNN6D if kind == "posecnn" else DenseFusionNet
        self.net = cls(mcfg, len(obj_ids))
        if kind == "posecnn" and mcfg.refiner == "correspondence":
            self.refiner = CorrespondenceRefiner(mcfg.rgb_channels, mcfg.refine_dims, len(obj_ids),
                                                 mcfg.refine_model_points, mcfg.refine_solver)
        else:
            self.refiner = PoseRefiner(mcfg.rgb_channels, mcfg.refine_dims, len(obj_ids))

    def set_models(self, models: Mapping[int, ObjectModel]) -> None:
        """Give a correspondence refiner its objects' surfaces (seeded samples with normals)."""
        if isinstance(self.refiner, CorrespondenceRefiner):
            for k, o in enumerate(self.obj_ids):
                pts, nrm = surface_points(models[o], self.mcfg.refine_model_points, seed=o)
                self.refiner.set_model(k, torch.from_numpy(pts), torch.from_numpy(nrm))

    @torch.no_grad()
    def estimate(self, batch: dict[str, torch.Tensor], refine: bool = True) -> dict[str, torch.Tensor]:
        """Poses for a collated batch: T (B, 4, 4) (refined when ``refine``), T_init, conf (B,),
        target (B, N) bool points labelled target."""
        out = self.net(batch["rgb"], batch["points"], batch["pix"], batch["mask"], batch["obj_index"])
        T0, conf, target = select_pose(out, batch["mask"], self.mcfg.seg_threshold, self.mcfg.pose_top_k)
        T = T0
        if refine and self.mcfg.refine_iterations > 0:
            T = self.refiner.iterate(batch["points"], out.colour, target, T0, batch["obj_index"],
                                     self.mcfg.refine_iterations)[-1]
        return {"T": T, "T_init": T0, "conf": conf, "target": target}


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
    # checkpoints written before the correspondence refiner have a regression refiner, and
    # those before the point-to-plane solve a Kabsch one
    mc = {"refiner": "regression", "refine_solver": "point_to_point", **ck["model_config"]}
    sys_ = PoseSystem(ck["kind"], PoseModelConfig.model_validate(mc), ck["obj_ids"])
    sys_.net.load_state_dict(ck["net"])
    sys_.refiner.load_state_dict(ck["refiner"])
    return sys_.eval()


def detector_from_checkpoint(ck: dict[str, Any]) -> Detector:
    """Rebuild a :class:`Detector` from a loaded detector checkpoint dict."""
    det = Detector(DetectorConfig.model_validate(ck["config"]), ck["obj_ids"])
    det.load_state_dict(ck["state_dict"])
    return det.eval()
