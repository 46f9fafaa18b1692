"""Colour registered to depth: each depth pixel gets the colour the colour camera saw at
the same 3-D point (OpenCV pinhole convention, docs/architecture.md §2).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from selfpose.camera import camera_rays


def register_color_to_depth(
    rgb: ArrayLike, K_color: ArrayLike, depth_m: ArrayLike, K_depth: ArrayLike, T_color_depth: ArrayLike
) -> tuple[NDArray[np.uint8], NDArray[np.bool_]]:
    """Reproject a colour image into the depth camera.

    ``rgb`` (Hc, Wc, 3) uint8, colour camera with intrinsics ``K_color`` (3, 3);
    ``depth_m`` (H, W) float, metres along the depth camera's z, 0 or NaN = no reading,
    intrinsics ``K_depth`` (3, 3); ``T_color_depth`` (4, 4) maps depth-camera points to
    colour-camera points, metres. Each depth pixel is back-projected, moved into the colour
    camera, projected with ``K_color`` and the colour sampled there (bilinear).

    Returns ``(rgb_in_depth, valid)``: (H, W, 3) uint8 and (H, W) bool. Pixels with no depth,
    or whose point is behind the colour camera or projects outside its image, are black
    and invalid. There is no occlusion test: a point the colour camera cannot see because
    something nearer hides it gets the colour of what hides it."""
    import cv2

    rgb = np.asarray(rgb)
    depth = np.asarray(depth_m, dtype=np.float64)
    Kc = np.asarray(K_color, dtype=np.float64)
    T = np.asarray(T_color_depth, dtype=np.float64)
    H, W = depth.shape
    Hc, Wc = rgb.shape[:2]
    good = np.isfinite(depth) & (depth > 0)
    pts = camera_rays(K_depth, W, H) * np.where(good, depth, 0.0)[..., None]  # (H, W, 3), depth camera
    pc = pts @ T[:3, :3].T + T[:3, 3]  # (H, W, 3), colour camera
    z = pc[..., 2]
    good &= z > 1e-9
    zs = np.where(good, z, 1.0)
    u = Kc[0, 0] * pc[..., 0] / zs + Kc[0, 1] * pc[..., 1] / zs + Kc[0, 2]
    v = Kc[1, 1] * pc[..., 1] / zs + Kc[1, 2]
    good &= (u >= -0.5) & (u <= Wc - 0.5) & (v >= -0.5) & (v <= Hc - 0.5)
    map_u = np.where(good, u, 0).astype(np.float32)
    map_v = np.where(good, v, 0).astype(np.float32)
    out = cv2.remap(np.ascontiguousarray(rgb), map_u, map_v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    out[~good] = 0
    return out.astype(np.uint8), good
