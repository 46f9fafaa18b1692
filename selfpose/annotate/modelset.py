"""Object models prepared for the annotation stages: surface samples, normals, KD-trees."""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
import open3d as o3d
from numpy.typing import NDArray
from scipy.spatial import ConvexHull, QhullError, cKDTree

from selfpose.annotate.symmetry import Symmetries, model_symmetries
from selfpose.errors import InputError
from selfpose.io.models import ObjectModel, load_models, surface_points


@dataclass
class PreparedModel:
    """An :class:`ObjectModel` with ``points`` (N, 3) and ``normals`` (N, 3) sampled on its
    surface (object frame, metres)."""

    model: ObjectModel
    points: NDArray[np.float64]
    normals: NDArray[np.float64]

    @cached_property
    def kdtree(self) -> cKDTree:
        return cKDTree(self.points)

    @cached_property
    def hull_points(self) -> NDArray[np.float64]:
        """(M, 3) the samples that are vertices of their convex hull (object frame, metres);
        all samples when the hull is degenerate (a flat model). Projected from in front of the
        camera, these span the same image box as all samples: perspective projection maps a
        convex body in front of the camera onto a convex region spanned by its vertices."""
        try:
            return self.points[ConvexHull(self.points).vertices]
        except (QhullError, ValueError):
            return self.points

    @cached_property
    def o3d_cloud(self) -> o3d.geometry.PointCloud:
        """Legacy Open3D cloud of the samples with their exact normals (ICP target)."""
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(self.points))
        pcd.normals = o3d.utility.Vector3dVector(self.normals)
        return pcd

    @cached_property
    def indexed(self):
        """The samples as an :class:`~selfpose.annotate.registration.IndexedTarget`."""
        from selfpose.annotate.registration import IndexedTarget

        return IndexedTarget(self.points, self.normals, self.kdtree)

    @cached_property
    def raycaster(self):
        """The mesh as a :class:`~selfpose.annotate.registration.ModelRaycaster` (object frame)."""
        from selfpose.annotate.registration import ModelRaycaster

        return ModelRaycaster(self.model.vertices, self.model.faces)

    @cached_property
    def symmetries(self) -> Symmetries:
        """The model's symmetry group (object frame, metres); only the identity for an
        asymmetric model. ValueError for a models_info entry that is no symmetry group."""
        return model_symmetries(self.model)

    @property
    def eval_points(self) -> NDArray[np.float64]:
        """Up to 2000 model points for ADD evaluation (a fixed subset of the samples)."""
        return self.points[:: max(1, len(self.points) // 2000)]


def prepare_models(models_dir: str | Path, n_points: int, seed: int = 0) -> dict[int, PreparedModel]:
    """Load every model of a BOP models dir (metres) and sample ``n_points`` per model."""
    models = load_models(models_dir)
    if not models:
        raise InputError(models_dir, "no object models (obj_NNNNNN.ply) found")
    out = {}
    for oid, m in models.items():
        pts, nrm = surface_points(m, n_points, seed)
        out[oid] = PreparedModel(m, pts, nrm)
        try:
            _ = out[oid].symmetries
        except ValueError as e:
            raise InputError(Path(models_dir) / "models_info.json", f"obj_id {oid}: {e}") from None
    return out
