"""Depth refinement of a network pose: Open3D point-to-plane ICP of the object model against
the frame's depth points inside the predicted mask (the "+ICP" of PoseCNN / DenseFusion).

The network's estimate is the ICP start; the ICP pose replaces it only when the ICP
converged with the annotation module's quality gates (fitness, inlier RMSE,
:func:`selfpose.annotate.icp.local_icp`), so a failed ICP never makes a pose worse than
the network's. Poses ``T_cam_obj`` (4, 4) float64, metres, camera frame.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from selfpose.annotate.icp import local_icp
from selfpose.annotate.modelset import PreparedModel, prepare_models
from selfpose.annotate.scale import resolve_lengths
from selfpose.config import AnnotateConfig
from selfpose.pose.inference import PoseEstimate


@dataclass
class DepthRefiner:
    """ICP refinement of :class:`~selfpose.pose.inference.PoseEstimate` poses.

    ``models``: prepared models (surface samples with normals, object frame, metres) by
    obj_id; ``cfg``: the ICP settings (``icp_*`` fields of the annotate config), resolved per
    prediction for its object at its depth (:func:`selfpose.annotate.scale.resolve_lengths`)."""

    models: Mapping[int, PreparedModel]
    cfg: AnnotateConfig

    @classmethod
    def from_models_dir(cls, models_dir: str | Path, cfg: AnnotateConfig | None = None) -> DepthRefiner:
        """Refiner for every model of a BOP models folder."""
        cfg = cfg or AnnotateConfig()
        return cls(prepare_models(models_dir, cfg.icp_model_points, cfg.seed), cfg)

    def refine(
        self, pred: PoseEstimate, depth_m: NDArray[np.float32], K: NDArray[np.float64]
    ) -> tuple[PoseEstimate, str]:
        """(refined prediction, "" or why the network pose was kept).

        depth_m (H, W) float32 metres (0 = missing); K (3, 3). The mask is the prediction's."""
        model = self.models.get(int(pred.obj_id))
        if model is None:
            return pred, f"no model for obj_id {pred.obj_id}"
        depth = np.where(np.isfinite(depth_m), depth_m, 0).astype(np.float32)
        T0 = np.asarray(pred.T_cam_obj, np.float64)
        if not T0[2, 3] > 0:
            return pred, "pose behind the camera"
        cfg = resolve_lengths(self.cfg, model.model.diameter_m, float(T0[2, 3]), float(K[0][0]))
        T, _, reason = local_icp(depth, np.asarray(K, np.float64), np.asarray(pred.mask, bool), model, T0, cfg)
        if reason:
            return pred, reason
        return replace(pred, T_cam_obj=T), ""
