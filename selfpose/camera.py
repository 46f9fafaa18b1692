"""Pinhole camera (OpenCV convention, docs/architecture.md §2): back-projection, projection, rays.

Pixel (u, v) is the point (u, v) that K maps to: a pixel's centre has integer
coordinates. Depth is z along the optical axis, metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from selfpose.errors import InputError


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of an image of ``width`` x ``height`` pixels; ``K`` is (3, 3) float64."""

    K: NDArray[np.float64]
    width: int
    height: int

    @staticmethod
    def from_fov(width: int, height: int, fx: float, fy: float | None = None) -> Intrinsics:
        """Intrinsics with the principal point at the image centre ((w-1)/2, (h-1)/2)."""
        fy = fx if fy is None else fy
        K = np.array([[fx, 0, (width - 1) / 2], [0, fy, (height - 1) / 2], [0, 0, 1]], dtype=np.float64)
        return Intrinsics(K, int(width), int(height))

    def validate(self, source: str = "intrinsics") -> None:
        """Raise :class:`InputError` if K is not a plausible pinhole matrix for this image size."""
        K = np.asarray(self.K)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)):
            raise InputError(source, f"cam_K must be a finite 3x3 matrix, got shape {K.shape}")
        if K[0, 0] <= 0 or K[1, 1] <= 0 or K[2, 2] != 1 or K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0:
            raise InputError(source, f"cam_K is not a pinhole matrix: {K.tolist()}")
        # A real principal point sits near the image centre; one outside the central half
        # of the image means K belongs to another resolution (intrinsics/size mismatch).
        cx, cy = K[0, 2], K[1, 2]
        if not (0.25 * self.width <= cx <= 0.75 * self.width and 0.25 * self.height <= cy <= 0.75 * self.height):
            raise InputError(
                source,
                f"principal point ({cx:.1f}, {cy:.1f}) is far from the centre of the {self.width}x{self.height} "
                "image (intrinsics/size mismatch)",
            )


def pixel_grid(width: int, height: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(H, W) arrays u (column) and v (row) of pixel-centre coordinates."""
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    return u, v


def camera_rays(K: ArrayLike, width: int, height: int) -> NDArray[np.float64]:
    """(H, W, 3) ray directions in the camera frame through each pixel centre, with z = 1.

    Built from K (not Open3D's ``create_rays_pinhole``, which casts through u + 0.5):
    a hit at ray parameter t has depth z = t.
    """
    K_inv = np.linalg.inv(np.asarray(K, dtype=np.float64))
    u, v = pixel_grid(width, height)
    pix = np.stack([u, v, np.ones_like(u)], axis=-1)
    rays = pix @ K_inv.T
    return rays / rays[..., 2:3]


def backproject_depth(
    depth_m: ArrayLike, K: ArrayLike, mask: ArrayLike | None = None
) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Back-project a (H, W) depth image (metres; 0 or NaN = missing) to camera-frame points.

    Returns ``points`` (N, 3) float64, metres, camera frame, and ``pixels`` (N, 2) int64 as
    (v, u) = (row, column) of each point. ``mask`` (H, W) bool restricts the pixels used.
    """
    depth = np.asarray(depth_m, dtype=np.float64)
    K = np.asarray(K, dtype=np.float64)
    valid = np.isfinite(depth) & (depth > 0)
    if mask is not None:
        valid &= np.asarray(mask, dtype=bool)
    v, u = np.nonzero(valid)
    z = depth[v, u]
    x = (u - K[0, 2]) * z / K[0, 0]
    y = (v - K[1, 2]) * z / K[1, 1]
    return np.stack([x, y, z], axis=1), np.stack([v, u], axis=1).astype(np.int64)


def project_points(points: ArrayLike, K: ArrayLike) -> NDArray[np.float64]:
    """Project (N, 3) camera-frame points (metres, z > 0) to (N, 2) pixels (u, v)."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    K = np.asarray(K, dtype=np.float64)
    z = p[:, 2:3]
    uv = (p[:, :2] / z) @ K[:2, :2].T + K[:2, 2]
    return uv


def depth_from_png(raw: ArrayLike, depth_scale_m: float) -> NDArray[np.float32]:
    """uint16 depth PNG values to (H, W) float32 metres (0 stays 0 = missing)."""
    return np.asarray(raw, dtype=np.float32) * np.float32(depth_scale_m)


def depth_to_png(depth_m: ArrayLike, depth_scale_m: float) -> NDArray[np.uint16]:
    """(H, W) metres (NaN/<=0 = missing) to uint16 units of ``depth_scale_m`` metres."""
    d = np.nan_to_num(np.asarray(depth_m, dtype=np.float64), nan=0.0)
    units = np.round(d / depth_scale_m)
    return np.clip(units, 0, 65535).astype(np.uint16)
