"""A small asymmetric test object shared by the scale tests (annotation and online tracking)."""

from __future__ import annotations

import numpy as np
import open3d as o3d

from selfpose.io.models import ObjectModel


def small_block(obj_id: int = 1) -> ObjectModel:
    """An asymmetric 8 x 5 x 3 cm block with a 3 cm bump on one end (metres, object frame,
    origin at the block's centre; diameter 0.112 m), grey."""
    body = o3d.geometry.TriangleMesh.create_box(0.08, 0.05, 0.03).translate((-0.04, -0.025, -0.015))
    bump = o3d.geometry.TriangleMesh.create_box(0.03, 0.03, 0.03).translate((0.01, -0.025, 0.015))
    mesh = body + bump
    mesh.compute_vertex_normals()
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.triangles, np.int32)
    diameter = float(np.max(np.linalg.norm(v[:, None] - v[None], axis=-1)))
    return ObjectModel(obj_id, v, f, np.full((len(v), 3), 0.5), np.asarray(mesh.vertex_normals), diameter)
