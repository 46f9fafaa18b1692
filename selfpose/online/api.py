"""Python API of the online phase: one call per frame, pose and overlay image out.

For a headset client or a streaming service::

    session = OverlaySession.from_files("data/models", "data/guidance/scout_mini.yaml")
    for rgb, depth_m, K in frames:                      # RGB uint8, metres, (3, 3)
        out = session.process(rgb, depth_m, K)
        show(out.overlay); send(out.T_cam_obj, out.quality)

The estimator used to (re)detect the object is the trained 6DPoseCNN when a checkpoint
is given (``selfpose.pose.inference.PoseEstimator``), else the GT-free registration
estimator (:class:`selfpose.online.registration.RegistrationEstimator`).
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from selfpose.config import OnlineConfig
from selfpose.errors import InputError
from selfpose.io.models import ObjectModel, load_models
from selfpose.online.guidance import GuidanceSpec, load_guidance
from selfpose.online.overlay import draw_overlay
from selfpose.online.registration import RegistrationEstimator
from selfpose.online.tracker import FrameEstimator, Quality, Tracker, TrackStep


@dataclass(frozen=True)
class FrameResult:
    """One processed frame: ``T_cam_obj`` (4, 4) or None when lost, ``quality``
    (tracked | redetected | lost), ``overlay`` RGB uint8 image (None if not drawn),
    ``latency_s`` of the tracking step alone, and the full :class:`TrackStep`."""

    T_cam_obj: NDArray[np.float64] | None
    quality: Quality
    overlay: NDArray[np.uint8] | None
    latency_s: float
    track: TrackStep


class PoseCnnEstimator:
    """The trained 6DPoseCNN (``selfpose.pose.inference.PoseEstimator``) as a
    :class:`FrameEstimator`: ``predict`` as is, ``refine`` returning the refined
    ``T_cam_obj`` (4, 4) (the initial pose when the crop has no depth)."""

    def __init__(self, estimator) -> None:
        self.estimator = estimator

    def predict(self, rgb, depth_m, K):
        return self.estimator.predict(rgb, depth_m, K)

    def refine(self, rgb, depth_m, K, obj_id: int, T_cam_obj) -> NDArray[np.float64]:
        pred = self.estimator.refine(rgb, depth_m, K, obj_id, T_cam_obj)
        return np.asarray(T_cam_obj if pred is None else pred.T_cam_obj, dtype=np.float64)


def make_estimator(
    models: list[ObjectModel], checkpoint: str | Path | None = None, config: OnlineConfig | None = None
) -> tuple[FrameEstimator, str]:
    """The per-frame estimator and its name: the 6DPoseCNN loaded from ``checkpoint`` (a
    ``pose.pt`` file, or its folder with ``detector.pt`` beside it), or (no checkpoint) the
    GT-free registration estimator. A checkpoint that does not load is an InputError."""
    if checkpoint is None:
        return RegistrationEstimator(models, config), "registration"
    path = Path(checkpoint)
    if not path.exists():
        raise InputError(path, "checkpoint not found")
    try:
        inference = importlib.import_module("selfpose.pose.inference")
    except ImportError as err:
        raise InputError(path, f"the 6DPoseCNN inference module is not available ({err})") from None
    estimator = inference.PoseEstimator.load(path)
    missing = [m.obj_id for m in models if m.obj_id not in estimator.obj_ids]
    if missing:
        raise InputError(path, f"the checkpoint has no pose model for obj_id {missing}")
    return PoseCnnEstimator(estimator), "6dposecnn"


class OverlaySession:
    """Per-frame tracking plus overlay drawing for one object and its guidance."""

    def __init__(
        self,
        model: ObjectModel,
        guidance: GuidanceSpec,
        estimator: FrameEstimator | None,
        config: OnlineConfig | None = None,
        scale: int = 2,
    ) -> None:
        if guidance.obj_id != model.obj_id:
            raise InputError("guidance", f"guidance is for obj_id {guidance.obj_id}, model is {model.obj_id}")
        self.model = model
        self.guidance = guidance
        self.config = config or OnlineConfig()
        self.tracker = Tracker(model, estimator, self.config)
        self.scale = int(scale)

    @staticmethod
    def from_files(
        models_dir: str | Path,
        guidance_path: str | Path,
        checkpoint: str | Path | None = None,
        config: OnlineConfig | None = None,
        scale: int = 2,
    ) -> OverlaySession:
        """Load a BOP models folder and a guidance YAML; the guidance's ``obj_id`` picks the model."""
        spec = load_guidance(guidance_path)
        models = load_models(models_dir)
        if spec.obj_id not in models:
            raise InputError(guidance_path, f"obj_id {spec.obj_id} is not in {models_dir} (has {sorted(models)})")
        model = models[spec.obj_id]
        estimator, _ = make_estimator([model], checkpoint, config)
        return OverlaySession(model, spec, estimator, config, scale)

    def reset(self) -> None:
        """Forget the track (e.g. after a cut in the stream)."""
        self.tracker.reset()

    def process(
        self,
        rgb: NDArray[np.uint8],
        depth_m: NDArray[np.float32],
        K: ArrayLike,
        step: int | None = 0,
        draw: bool = True,
        T_world_cam: ArrayLike | None = None,
    ) -> FrameResult:
        """Track one frame (rgb (H, W, 3) uint8, depth (H, W) float32 metres, K (3, 3)) and
        draw the guidance of ``step`` (0-based; None: markers only) on it. ``T_world_cam``
        (4, 4), the device's head/camera pose if it has one, predicts the frame's motion."""
        if step is not None and not (0 <= step < max(len(self.guidance.steps), 1)):
            raise InputError("step", f"step {step} out of range (guidance has {len(self.guidance.steps)} steps)")
        tr = self.tracker.step(rgb, depth_m, K, T_world_cam)
        overlay = None
        if draw:
            status = f"{tr.latency_s * 1000:.0f} ms"
            overlay = draw_overlay(rgb, self.guidance, self.model, tr.T_cam_obj, K, step, tr.quality, status, self.scale)
        return FrameResult(tr.T_cam_obj, tr.quality, overlay, tr.latency_s, tr)
