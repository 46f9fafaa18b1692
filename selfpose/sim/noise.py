"""Depth sensor noise model (Kinect-like), vectorised numpy, pure and seeded.

Applied to a clean ray-cast depth image (H, W) in metres, 0 = no return:

1. lateral noise: pixels within one pixel of a depth edge (a jump above
   ``edge_jump_m``) take the depth of a neighbour displaced by Gaussian noise of
   ``lateral_px`` pixels, which gives ragged silhouettes; flat surfaces keep their pixel;
2. axial noise: Gaussian with sigma(z) = ``axial_base_m`` + ``axial_quadratic`` (z - 0.4)^2
   (Nguyen et al. 2012);
3. dropouts (depth set to 0): at depth edges with probability ``edge_dropout``; on
   grazing surfaces (|n . view| < ``grazing_cos``); on dark surfaces (albedo below
   ``dark_albedo``) with probability ``dark_dropout``; at random with ``random_dropout``;
   outside [``min_range_m``, ``max_range_m``];
4. disparity quantisation (structured light, ``disparity_step_per_m`` > 0): 1/z is
   rounded to multiples of the step, so depth comes in steps of about z^2 x step.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from selfpose.config import NoiseConfig


def axial_sigma(z_m: ArrayLike, cfg: NoiseConfig) -> NDArray[np.float64]:
    """Axial noise sigma (metres) at depth ``z_m`` (metres, any shape)."""
    z = np.asarray(z_m, dtype=np.float64)
    return cfg.axial_base_m + cfg.axial_quadratic * (z - 0.4) ** 2


def depth_edges(depth_m: NDArray, jump_m: float) -> NDArray[np.bool_]:
    """(H, W) bool: pixels whose 4-neighbourhood holds a depth jump above ``jump_m``
    (a missing neighbour against a valid pixel counts as a jump)."""
    d = np.asarray(depth_m, dtype=np.float32)
    edge = np.zeros(d.shape, dtype=bool)
    dy = np.abs(d[1:, :] - d[:-1, :]) > jump_m
    dx = np.abs(d[:, 1:] - d[:, :-1]) > jump_m
    edge[1:, :] |= dy
    edge[:-1, :] |= dy
    edge[:, 1:] |= dx
    edge[:, :-1] |= dx
    return edge


def apply_depth_noise(
    depth_m: ArrayLike,
    cos_view: ArrayLike,
    albedo: ArrayLike,
    cfg: NoiseConfig,
    rng: np.random.Generator,
) -> NDArray[np.float32]:
    """The noisy (H, W) float32 depth (metres, 0 = missing) of a clean depth image.

    cos_view: (H, W) |cosine| between the surface normal and the viewing ray (1 = facing
    the camera); albedo: (H, W) surface brightness in [0, 1] (e.g. mean of RGB).
    """
    d = np.asarray(depth_m, dtype=np.float32)
    h, w = d.shape
    valid = d > 0
    edge = depth_edges(d, cfg.edge_jump_m)
    out = d.copy()
    if cfg.lateral_px > 0:
        ev, eu = np.nonzero(edge)
        sv = np.clip(np.rint(ev + rng.normal(scale=cfg.lateral_px, size=ev.size)), 0, h - 1).astype(np.intp)
        su = np.clip(np.rint(eu + rng.normal(scale=cfg.lateral_px, size=eu.size)), 0, w - 1).astype(np.intp)
        out[ev, eu] = d[sv, su]
    valid = out > 0
    out = out + (rng.standard_normal(d.shape) * axial_sigma(out, cfg)).astype(np.float32)
    u = rng.random((3, h, w))
    drop = ~valid
    drop |= edge & (u[0] < cfg.edge_dropout)
    drop |= np.abs(np.asarray(cos_view)) < cfg.grazing_cos
    drop |= (np.asarray(albedo) < cfg.dark_albedo) & (u[1] < cfg.dark_dropout)
    drop |= u[2] < cfg.random_dropout
    drop |= (out < cfg.min_range_m) | (out > cfg.max_range_m)
    out[drop] = 0.0
    if cfg.disparity_step_per_m > 0:
        out = quantise_disparity(out, cfg.disparity_step_per_m)
    return out.astype(np.float32)


def quantise_disparity(depth_m: NDArray, step_per_m: float) -> NDArray[np.float32]:
    """(H, W) float32 depth (m, 0 = missing) with 1/z rounded to multiples of ``step_per_m``
    (1/m); missing pixels stay 0."""
    d = np.asarray(depth_m, dtype=np.float64)
    out = np.zeros(d.shape, dtype=np.float32)
    ok = d > 0
    k = np.maximum(np.rint(1.0 / (d[ok] * step_per_m)), 1.0)
    out[ok] = (1.0 / (k * step_per_m)).astype(np.float32)
    return out
