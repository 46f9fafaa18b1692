"""What stages 2 and 3 need from learned models: a small, documented protocol.

Any object with these methods plugs into :func:`selfpose.annotate.boxes.run_boxes` and
:func:`selfpose.annotate.initial_pose.run_initial_pose` (the champion detector and
6DPoseCNN from the MLflow registry, or anything else). Inputs per frame:

- ``rgb``: (H, W, 3) uint8, RGB order;
- ``depth_m``: (H, W) float32 metres, 0 = missing;
- ``K``: (3, 3) float64 OpenCV intrinsics (pixel centres at integer u, v).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray


@dataclass
class Detection:
    """One detected object: ``obj_id``, box ``[x, y, w, h]`` pixels (BOP), score in [0, 1]."""

    obj_id: int
    bbox: list[float]
    score: float = 1.0


@dataclass
class PoseHypothesis:
    """One object pose hypothesis in a frame.

    T_cam_obj: (4, 4) float64, metres, object -> camera (docs/architecture.md §2).
    confidence: [0, 1].
    mask: (H, W) bool segmentation of the object's visible pixels, or None (then the stage
        derives it from the model rendered at ``T_cam_obj`` and the observed depth).
    bbox: [x, y, w, h] pixels, or None (then taken from the mask).
    """

    obj_id: int
    T_cam_obj: NDArray[np.float64]
    confidence: float = 1.0
    mask: NDArray[np.bool_] | None = None
    bbox: list[float] | None = None


@runtime_checkable
class BoxDetector(Protocol):
    """Stage 2: finds the target objects of one frame."""

    def detect(self, rgb: NDArray[np.uint8], depth_m: NDArray[np.float32], K: NDArray[np.float64]) -> list[Detection]:
        """All detections of known objects in the frame (any order)."""
        ...


@runtime_checkable
class PosePredictor(Protocol):
    """Stage 3: initial pose and segmentation of the objects of one frame.

    ``detections`` are stage 2's boxes of this frame (may be empty; a predictor that
    detects on its own may ignore them). A predictor may also have
    ``predict_frames(frames)``: ``frames`` a sequence of ``(rgb, depth_m, K, detections)``,
    returning one such list per frame; stage 3 then hands it several frames at once
    (:data:`selfpose.annotate.initial_pose.PREDICT_FRAMES_AT_ONCE`), which a network batches.
    """

    def predict(
        self,
        rgb: NDArray[np.uint8],
        depth_m: NDArray[np.float32],
        K: NDArray[np.float64],
        detections: Sequence[Detection] = (),
    ) -> list[PoseHypothesis]:
        """Pose hypotheses, at most one per detected instance."""
        ...
