"""CPU ray-cast rendering with Open3D's RaycastingScene, rays built from K.

Rays go through pixel centres (u, v) the OpenCV/BOP way (docs/architecture.md §2), not through
(u + 0.5, v + 0.5) as ``create_rays_pinhole`` does. Each ray's camera-frame direction
has z = 1, so the hit parameter ``t`` is the depth z in metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d
from numpy.typing import ArrayLike, NDArray

from selfpose.camera import camera_rays
from selfpose.geometry import transform_points

INVALID_ID = int(o3d.t.geometry.RaycastingScene.INVALID_ID)


@dataclass
class RenderResult:
    """Per-pixel ray-cast output of one view, all (H, W) unless said.

    depth: float32 metres along the optical axis, 0 where nothing is hit.
    geometry: int32 index of the hit mesh in the order it was added, -1 where nothing.
    primitive: int64 triangle index within that mesh, -1 where nothing.
    uv: (H, W, 2) float32 barycentric coordinates (of vertices 1 and 2) of the hit.
    normal_world: (H, W, 3) float32 unit face normals, world frame.
    """

    depth: NDArray[np.float32]
    geometry: NDArray[np.int32]
    primitive: NDArray[np.int64]
    uv: NDArray[np.float32]
    normal_world: NDArray[np.float32]

    def mask(self, geometry_index: int) -> NDArray[np.bool_]:
        """(H, W) bool: pixels where mesh ``geometry_index`` is the first hit."""
        return self.geometry == geometry_index


class SceneRenderer:
    """A static set of triangle meshes placed in a world frame, rendered from any camera.

    Build once (the BVH), then :meth:`render` many views: the cost per view is the
    ray casting alone.
    """

    def __init__(self) -> None:
        self._scene = o3d.t.geometry.RaycastingScene()
        self._ids: list[int] = []
        self.faces: list[NDArray[np.int32]] = []

    def add_mesh(self, vertices_world: ArrayLike, faces: ArrayLike) -> int:
        """Add a mesh given by (N, 3) world-frame vertices (metres) and (F, 3) faces.

        Returns its geometry index (0, 1, ... in the order added)."""
        v = o3d.core.Tensor(np.asarray(vertices_world, dtype=np.float32))
        f = o3d.core.Tensor(np.asarray(faces, dtype=np.uint32))
        self._ids.append(int(self._scene.add_triangles(v, f)))
        self.faces.append(np.asarray(faces, dtype=np.int32))
        return len(self._ids) - 1

    def add_posed_mesh(self, vertices_obj: ArrayLike, faces: ArrayLike, T_world_obj: ArrayLike) -> int:
        """Add a mesh given in its own frame, placed at ``T_world_obj`` (4, 4)."""
        return self.add_mesh(transform_points(T_world_obj, vertices_obj), faces)

    def render(self, K: ArrayLike, width: int, height: int, T_world_cam: ArrayLike) -> RenderResult:
        """Ray-cast the scene from a camera at ``T_world_cam`` with intrinsics K (3, 3)."""
        T = np.asarray(T_world_cam, dtype=np.float64)
        d_cam = camera_rays(K, width, height).reshape(-1, 3)
        d_world = d_cam @ T[:3, :3].T
        rays = np.empty((d_world.shape[0], 6), dtype=np.float32)
        rays[:, :3] = T[:3, 3]
        rays[:, 3:] = d_world
        ans = self._scene.cast_rays(o3d.core.Tensor(rays))
        t = ans["t_hit"].numpy()
        gid = ans["geometry_ids"].numpy().astype(np.int64)
        hit = np.isfinite(t) & (gid != INVALID_ID)
        lut = np.full(max(self._ids, default=0) + 1, -1, dtype=np.int32)
        lut[self._ids] = np.arange(len(self._ids), dtype=np.int32)
        geometry = np.full(gid.shape, -1, dtype=np.int32)
        geometry[hit] = lut[gid[hit]]
        depth = np.where(hit, t, 0.0).astype(np.float32)
        prim = np.where(hit, ans["primitive_ids"].numpy().astype(np.int64), -1)
        shape = (height, width)
        return RenderResult(
            depth=depth.reshape(shape),
            geometry=geometry.reshape(shape),
            primitive=prim.reshape(shape),
            uv=ans["primitive_uvs"].numpy().reshape(height, width, 2),
            normal_world=ans["primitive_normals"].numpy().reshape(height, width, 3),
        )


def render_object_depth(
    vertices_obj: ArrayLike, faces: ArrayLike, T_cam_obj: ArrayLike, K: ArrayLike, width: int, height: int
) -> NDArray[np.float32]:
    """(H, W) float32 depth (metres, 0 = background) of one model at ``T_cam_obj``."""
    r = SceneRenderer()
    r.add_posed_mesh(vertices_obj, faces, T_cam_obj)
    return r.render(K, width, height, np.eye(4)).depth


def canvas_box(
    corners_cam: ArrayLike, K: ArrayLike, width: int, height: int, margin_px: int = 1
) -> tuple[int, int, int, int] | None:
    """The pixel box ``(u0, v0, u1, v1)`` (end exclusive, ``margin_px`` margin) of the
    projection of (N, 3) camera-frame ``corners_cam`` (metres) on BOP's canvas of three times
    the image around it (``[-width, 2 width) x [-height, 2 height)``), when it reaches outside
    the image; None when it lies inside the image, is empty, or a point is behind the camera."""
    pc = np.asarray(corners_cam, dtype=np.float64)
    if len(pc) == 0 or np.any(pc[:, 2] <= 1e-3):
        return None
    Km = np.asarray(K, dtype=np.float64)
    uv = pc[:, :2] / pc[:, 2:3] @ Km[:2, :2].T + Km[:2, 2]
    u0, v0 = np.floor(uv.min(0)).astype(int) - margin_px
    u1, v1 = np.ceil(uv.max(0)).astype(int) + margin_px + 1
    if u0 >= 0 and v0 >= 0 and u1 <= width and v1 <= height:
        return None
    u0, v0, u1, v1 = max(u0, -width), max(v0, -height), min(u1, 2 * width), min(v1, 2 * height)
    return (int(u0), int(v0), int(u1), int(v1)) if u1 > u0 and v1 > v0 else None


def box_intrinsics(K: ArrayLike, box: tuple[int, int, int, int]) -> NDArray[np.float64]:
    """K (3, 3) of the sub-image ``box`` ``(u0, v0, u1, v1)`` (pixels; may reach outside the
    image): the principal point shifted by ``(u0, v0)``, the same pixel centres."""
    Kb = np.asarray(K, dtype=np.float64).copy()
    Kb[0, 2] -= box[0]
    Kb[1, 2] -= box[1]
    return Kb


def mask_bbox(mask: ArrayLike) -> list[int]:
    """BOP box ``[x, y, w, h]`` (pixels, inclusive extent) of a (H, W) mask; [-1,-1,-1,-1] if empty."""
    m = np.asarray(mask, dtype=bool)
    ys, xs = np.nonzero(m)
    if len(xs) == 0:
        return [-1, -1, -1, -1]
    x0, x1, y0, y1 = int(xs.min()), int(xs.max()), int(ys.min()), int(ys.max())
    return [x0, y0, x1 - x0 + 1, y1 - y0 + 1]
