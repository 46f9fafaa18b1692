"""Multi-scale RGB-D odometry whose result is the same on every call.

Open3D's ``t.pipelines.odometry.rgbd_odometry_multi_scale`` builds its intensity pyramid
with ``Image.pyrdown``, whose output differs in the last bit from one call to the next on
the same input (measured with one Open3D thread: 6e-8 on a 160x120 intensity image, so the
pose differs by 3-5e-8). A chain of a few hundred such steps, followed by loop closures and
map refinement with their thresholds, turns that into centimetres between two runs of the
same capture.

Here the pyramid is built in numpy (:func:`pyr_down_depth`, :func:`pyr_down_intensity`), the
per-level maps with Open3D's ``Image`` operations (vertex and normal maps, bilateral and
Sobel filters, all repeatable), and each Gauss-Newton step is Open3D's own kernel
(``compute_odometry_result_point_to_plane`` / ``_hybrid`` / ``_intensity``) with Open3D's
multi-scale schedule and stopping rule. Images: (H, W) float32, depth in metres with NaN
where invalid, intensity in [0, 1]; K (3, 3) pixels; poses T_target_source (4, 4) metres.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import open3d as o3d
from numpy.typing import NDArray

odo = o3d.t.pipelines.odometry

METHODS = ("point_to_plane", "hybrid", "intensity")
GAUSS_5 = np.array([0.0625, 0.25, 0.375, 0.25, 0.0625], dtype=np.float32)  # Open3D's PyrDownDepth weights


@dataclass
class OdometryLevel:
    """One pyramid level of a frame as Open3D tensors: ``depth`` (H, W, 1) metres, NaN
    invalid; ``intensity`` (H, W, 1) or None; ``vertex`` (H, W, 3) camera frame (the
    source's, and the target's for point-to-plane; else None); the target-side ``normal``
    (H, W, 3), ``depth_dx``/``depth_dy`` and
    ``intensity_dx``/``intensity_dy`` (H, W, 1) Sobel gradients, each None when the method
    does not need it; ``K`` (3, 3) float64."""

    depth: o3d.core.Tensor
    intensity: o3d.core.Tensor | None
    vertex: o3d.core.Tensor | None
    normal: o3d.core.Tensor | None
    depth_dx: o3d.core.Tensor | None
    depth_dy: o3d.core.Tensor | None
    intensity_dx: o3d.core.Tensor | None
    intensity_dy: o3d.core.Tensor | None
    K: o3d.core.Tensor


def _pyr_down(img: NDArray[np.float32], diff_threshold: float | None) -> NDArray[np.float32]:
    """5x5 Gaussian average of ``img`` (H, W) around every second pixel over the finite
    neighbours inside the image (within ``diff_threshold`` of the centre unless None),
    the weights renormalised: (H // 2, W // 2) float32, NaN where none counts."""
    h, w = img.shape
    ho, wo = h // 2, w // 2
    pad = np.full((h + 4, w + 4), np.nan, dtype=np.float32)
    pad[2:-2, 2:-2] = img
    centre = pad[2:2 + 2 * ho:2, 2:2 + 2 * wo:2]
    total = np.zeros((ho, wo), dtype=np.float32)
    weight = np.zeros((ho, wo), dtype=np.float32)
    with np.errstate(invalid="ignore"):
        for dy in range(5):
            for dx in range(5):
                v = pad[dy:dy + 2 * ho:2, dx:dx + 2 * wo:2]
                use = np.isfinite(v)
                if diff_threshold is not None:
                    use &= np.abs(v - centre) < diff_threshold
                wt = GAUSS_5[dy] * GAUSS_5[dx]
                total += np.where(use, v, 0.0) * wt
                weight += use * wt
        return np.where(weight > 0, total / np.maximum(weight, 1e-12), np.nan).astype(np.float32)


def block_average_depth(depth: NDArray[np.float32], scale: int, diff_threshold: float) -> NDArray[np.float32]:
    """Depth reduced by an integer ``scale``: each ``scale`` x ``scale`` block becomes the
    mean of its valid depths within ``diff_threshold`` of their (lower) median (no mixing
    across a depth edge), 0 where fewer than a quarter of the block's pixels count. Averaging, not
    striding, keeps a fine sensor's noise and quantisation from passing to odometry whole.

    Args:
        depth: (H, W) float32 metres, 0 (or non-finite) invalid.
        scale: >= 1.
        diff_threshold: metres.
    Returns:
        (H // scale, W // scale) float32 metres, 0 invalid. Pixel centres: output (i, j) is
        the centre of its block, so K scales as :func:`block_intrinsics`.
    """
    if depth.ndim != 2 or scale < 1:
        raise ValueError(f"depth must be (H, W) and scale >= 1, got {depth.shape} and {scale}")
    h, w = depth.shape[0] // scale, depth.shape[1] // scale
    blocks = np.asarray(depth[: h * scale, : w * scale], dtype=np.float32).reshape(h, scale, w, scale)
    blocks = blocks.transpose(0, 2, 1, 3).reshape(h, w, scale * scale)
    with np.errstate(invalid="ignore"):
        v = np.sort(np.where(np.isfinite(blocks) & (blocks > 0), blocks, np.inf), axis=2)  # invalid last
        n_valid = np.isfinite(v).sum(axis=2)
        median = np.take_along_axis(v, np.maximum(n_valid - 1, 0)[..., None] // 2, axis=2)  # the lower median
        use = np.isfinite(v) & (np.abs(v - median) < diff_threshold)
        n = use.sum(axis=2)
        mean = np.where(use, v, 0.0).sum(axis=2) / np.maximum(n, 1)
    return np.where(4 * n >= scale * scale, mean, 0.0).astype(np.float32)


def block_average(img: NDArray[np.float32], scale: int) -> NDArray[np.float32]:
    """(H // scale, W // scale) float32 mean of each ``scale`` x ``scale`` block of ``img``
    (H, W)."""
    if img.ndim != 2 or scale < 1:
        raise ValueError(f"image must be (H, W) and scale >= 1, got {img.shape} and {scale}")
    h, w = img.shape[0] // scale, img.shape[1] // scale
    return np.asarray(img[: h * scale, : w * scale], dtype=np.float32).reshape(h, scale, w, scale).mean(
        axis=(1, 3)).astype(np.float32)


def block_intrinsics(K: NDArray[np.float64], scale: int) -> NDArray[np.float64]:
    """(3, 3) intrinsics of an image reduced by :func:`block_average` from one with ``K``:
    focal lengths / scale, principal point (c - (scale - 1) / 2) / scale."""
    Ks = np.asarray(K, dtype=np.float64).copy()
    Ks[0, 0] /= scale
    Ks[1, 1] /= scale
    Ks[0, 2] = (Ks[0, 2] - (scale - 1) / 2) / scale
    Ks[1, 2] = (Ks[1, 2] - (scale - 1) / 2) / scale
    return Ks


def pyr_down_depth(depth: NDArray[np.float32], diff_threshold: float) -> NDArray[np.float32]:
    """Half-resolution depth: a 5x5 Gaussian average around every second pixel over the
    valid neighbours within ``diff_threshold`` metres of it (NaN where that pixel is
    invalid), as Open3D's ``PyrDownDepth``.

    Args:
        depth: (H, W) float32 metres, NaN invalid.
        diff_threshold: metres.
    Returns:
        (H // 2, W // 2) float32 metres, NaN invalid.
    """
    if depth.ndim != 2:
        raise ValueError(f"depth must be (H, W), got {depth.shape}")
    out = _pyr_down(depth.astype(np.float32, copy=False), diff_threshold)
    out[~np.isfinite(depth[: 2 * out.shape[0]:2, : 2 * out.shape[1]:2])] = np.nan
    return out


def pyr_down_intensity(img: NDArray[np.float32]) -> NDArray[np.float32]:
    """Half-resolution intensity: a 5x5 Gaussian average around every second pixel, the
    weights renormalised at the border.

    Args:
        img: (H, W) float32, finite.
    Returns:
        (H // 2, W // 2) float32.
    """
    if img.ndim != 2:
        raise ValueError(f"image must be (H, W), got {img.shape}")
    return _pyr_down(img.astype(np.float32, copy=False), None)


def _image(a: NDArray[np.float32]) -> o3d.t.geometry.Image:
    return o3d.t.geometry.Image(o3d.core.Tensor(np.ascontiguousarray(a, dtype=np.float32)))


def image_pyramid(depth: NDArray[np.float32], intensity: NDArray[np.float32] | None, n_levels: int,
                  depth_max: float, depth_outlier_trunc: float = 0.07
                  ) -> list[tuple[NDArray[np.float32], NDArray[np.float32] | None]]:
    """The depth and intensity pyramid of one frame, finest level first.

    Args:
        depth: (H, W) float32 metres; 0, non-finite or >= ``depth_max`` is invalid (NaN in
            the pyramid).
        intensity: (H, W) float32 in [0, 1], or None.
        n_levels: levels, each half the size of the one before (:func:`pyr_down_depth`,
            :func:`pyr_down_intensity`).
        depth_max: metres.
        depth_outlier_trunc: metres; the depth pyramid averages within twice this.
    Returns:
        ``n_levels`` (depth, intensity or None) pairs, finest first.
    """
    if n_levels < 1:
        raise ValueError(f"n_levels must be >= 1, got {n_levels}")
    with np.errstate(invalid="ignore"):
        d = np.where(np.isfinite(depth) & (depth > 0) & (depth < depth_max), depth, np.nan).astype(np.float32)
    g = None if intensity is None else intensity.astype(np.float32)
    out = [(d, g)]
    for _ in range(n_levels - 1):
        d = pyr_down_depth(d, 2 * depth_outlier_trunc)
        g = None if g is None else pyr_down_intensity(g)
        out.append((d, g))
    return out


def odometry_levels(depth: NDArray[np.float32], intensity: NDArray[np.float32] | None, K: NDArray[np.float64],
                    n_levels: int, method: str, role: str, depth_max: float,
                    depth_outlier_trunc: float = 0.07) -> list[OdometryLevel]:
    """The image pyramid of one frame, coarsest level first (Open3D's order of criteria):
    :func:`image_pyramid`, then :func:`pyramid_levels`. Arguments as theirs."""
    g = None if method == "point_to_plane" else intensity  # pyramid_levels checks that it is there
    return pyramid_levels(image_pyramid(depth, g, n_levels, depth_max, depth_outlier_trunc), K, method, role)


def pyramid_levels(pyramid: Sequence[tuple[NDArray[np.float32], NDArray[np.float32] | None]],
                   K: NDArray[np.float64], method: str, role: str) -> list[OdometryLevel]:
    """Open3D's per-level images of one frame from its :func:`image_pyramid`, coarsest first.

    Args:
        pyramid: (depth, intensity) per level, finest first, as :func:`image_pyramid`.
        K: (3, 3) pixels of the finest level.
        method: one of :data:`METHODS` ("hybrid" and "intensity" need the intensity).
        role: "source" or "target" (the target side carries normals or gradients).
    Returns:
        One :class:`OdometryLevel` per pyramid level, coarsest first.
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if role not in ("source", "target"):
        raise ValueError(f"role must be 'source' or 'target', got {role!r}")
    if method != "point_to_plane" and pyramid[0][1] is None:
        raise ValueError(f"odometry method {method!r} needs an intensity image")
    Kl = np.asarray(K, dtype=np.float64).copy()
    levels: list[OdometryLevel] = []
    for d, g in pyramid:
        if method == "point_to_plane":
            g = None
        dimg = _image(d)
        Kt = o3d.core.Tensor(Kl)
        needs_vertex = role == "source" or method == "point_to_plane"
        vertex = dimg.create_vertex_map(Kt, float("nan")).as_tensor() if needs_vertex else None
        normal = depth_dx = depth_dy = int_dx = int_dy = None
        gi = None if g is None else _image(g)
        if role == "target":
            if method == "point_to_plane":
                smooth = dimg.filter_bilateral(5, 5, 10)
                normal = smooth.create_vertex_map(Kt, float("nan")).create_normal_map(float("nan")).as_tensor()
            else:
                int_dx, int_dy = (t.as_tensor() for t in gi.filter_sobel())  # type: ignore[union-attr]
                if method == "hybrid":
                    depth_dx, depth_dy = (t.as_tensor() for t in dimg.filter_sobel())
        levels.append(OdometryLevel(dimg.as_tensor(), None if gi is None else gi.as_tensor(), vertex, normal,
                                    depth_dx, depth_dy, int_dx, int_dy, Kt))
        Kl[:2] /= 2
    return levels[::-1]


@dataclass
class OdometryResult:
    """``T`` (4, 4) T_target_source metres, ``fitness`` (share of source pixels with a
    correspondence at the last step), ``rmse`` (inlier residual at the last step)."""

    T: NDArray[np.float64]
    fitness: float
    rmse: float


def multi_scale_odometry(source: Sequence[OdometryLevel], target: Sequence[OdometryLevel],
                         init: NDArray[np.float64], iterations: Sequence[int], method: str,
                         depth_outlier_trunc: float = 0.07, depth_huber_delta: float = 0.05,
                         intensity_huber_delta: float = 0.1, relative_fitness: float = 1e-6,
                         relative_rmse: float = 1e-6) -> OdometryResult:
    """Gauss-Newton RGB-D odometry over the pyramid, coarsest level first: up to
    ``iterations[i]`` Open3D steps at level ``i``, a level ending early once fitness and
    RMSE change by less than their relative tolerances (Open3D's rule).

    Args:
        source, target: :func:`odometry_levels` of the two frames (roles "source", "target").
        init: (4, 4) T_target_source start.
        iterations: per level, coarsest first; as many as there are levels.
        method: one of :data:`METHODS`.
    Returns:
        :class:`OdometryResult`. Raises RuntimeError where Open3D cannot solve a step.
    """
    if not len(source) == len(target) == len(iterations):
        raise ValueError(f"levels {len(source)} / {len(target)} and iterations {len(iterations)} must agree")
    T = o3d.core.Tensor(np.asarray(init, dtype=np.float64))
    fitness, rmse = 1.0, 0.0
    for s, t, n in zip(source, target, iterations, strict=True):
        for _ in range(n):
            if method == "point_to_plane":
                r = odo.compute_odometry_result_point_to_plane(
                    s.vertex, t.vertex, t.normal, s.K, T, depth_outlier_trunc, depth_huber_delta)
            elif method == "hybrid":
                r = odo.compute_odometry_result_hybrid(
                    s.depth, t.depth, s.intensity, t.intensity, t.depth_dx, t.depth_dy, t.intensity_dx,
                    t.intensity_dy, s.vertex, s.K, T, depth_outlier_trunc, depth_huber_delta, intensity_huber_delta)
            else:
                r = odo.compute_odometry_result_intensity(
                    s.depth, t.depth, s.intensity, t.intensity, t.intensity_dx, t.intensity_dy, s.vertex, s.K, T,
                    depth_outlier_trunc, intensity_huber_delta)
            T = r.transformation.matmul(T)
            converged = (abs(fitness - r.fitness) / fitness < relative_fitness
                         and (rmse > 0 and abs(rmse - r.inlier_rmse) / rmse < relative_rmse))
            if converged:
                break
            fitness, rmse = float(r.fitness), float(r.inlier_rmse)
    return OdometryResult(T.numpy().astype(np.float64), fitness, rmse)
