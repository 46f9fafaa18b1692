"""RGB images from ray-cast results: per-vertex colours, Lambert + Blinn-Phong lighting,
procedural floor and wall textures, colour temperature and sensor noise. Vectorised.

Colours are linear floats in [0, 1] until :func:`shade` turns them into uint8 RGB.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numpy.typing import ArrayLike, NDArray

from selfpose.camera import camera_rays
from selfpose.config import AppearanceConfig
from selfpose.render import RenderResult

TEXTURE_FLOOR, TEXTURE_WALL = 1, 2


def adjust_colors(colors: ArrayLike, hue_shift_deg: float, saturation: float) -> NDArray[np.float64]:
    """Rotate the hue of (N, 3) RGB colours by ``hue_shift_deg`` and scale their saturation
    (chroma in YIQ space) by ``saturation``; result clipped to [0, 1]."""
    c = np.asarray(colors, dtype=np.float64)
    to_yiq = np.array([[0.299, 0.587, 0.114], [0.596, -0.274, -0.322], [0.211, -0.523, 0.312]])
    a = np.deg2rad(hue_shift_deg)
    rot = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    rot[1:, 1:] *= saturation
    M = np.linalg.inv(to_yiq) @ rot @ to_yiq
    return np.clip(c @ M.T, 0.0, 1.0)


@dataclass
class Texture:
    """A procedural texture in world coordinates: a checker of ``tile_m`` squares between
    two colours (``checker`` = 0 turns it off) modulated by a sum of random plane waves."""

    color_a: NDArray[np.float64]
    color_b: NDArray[np.float64]
    tile_m: float
    checker: float
    wave_dirs: NDArray[np.float64]  # (K, 3) spatial frequencies, radians per metre
    wave_phase: NDArray[np.float64]  # (K,)
    wave_amp: float

    @staticmethod
    def random(rng: np.random.Generator, kind: int) -> Texture:
        """A random floor (checker tiles, wood/stone-like colours) or wall (plain, soft waves)."""
        base = rng.uniform(0.25, 0.8) * np.array([1.0, rng.uniform(0.8, 1.0), rng.uniform(0.6, 1.0)])
        other = np.clip(base * rng.uniform(0.55, 0.85) + rng.uniform(-0.05, 0.05, 3), 0, 1)
        k = 4
        dirs = rng.normal(size=(k, 3)) * rng.uniform(2.0, 25.0, (k, 1))
        return Texture(
            color_a=base,
            color_b=other,
            tile_m=float(rng.uniform(0.25, 0.6)),
            checker=1.0 if kind == TEXTURE_FLOOR and rng.random() < 0.7 else 0.0,
            wave_dirs=dirs,
            wave_phase=rng.uniform(0, 2 * np.pi, k),
            wave_amp=float(rng.uniform(0.03, 0.12)),
        )

    def sample(self, points_world: NDArray) -> NDArray[np.float32]:
        """(N, 3) float32 colours at (N, 3) world points (metres)."""
        p = np.asarray(points_world, dtype=np.float32)
        a = self.color_a.astype(np.float32)
        if self.checker > 0:
            # the lattice is offset by half a tile: a surface on a lattice plane (the floor,
            # z = 0) would otherwise flip parity from pixel to pixel with float rounding
            q = np.floor(p * np.float32(1.0 / self.tile_m) + np.float32(0.5)).astype(np.int32)
            parity = ((q[:, 0] + q[:, 1] + q[:, 2]) & 1).astype(np.float32)
            col = a + parity[:, None] * (self.color_b - self.color_a).astype(np.float32)
        else:
            col = np.broadcast_to(a, p.shape)
        waves = np.zeros(len(p), dtype=np.float32)
        for d, ph in zip(self.wave_dirs.astype(np.float32), self.wave_phase.astype(np.float32), strict=True):
            waves += np.sin(_dot3(p, d) + ph)
        gain = 1.0 + np.float32(2.0 * self.wave_amp / len(self.wave_phase)) * waves
        return col * gain[:, None]


@dataclass
class ShadingScene:
    """Colours of the meshes of one :class:`selfpose.render.SceneRenderer`, in the same order.

    corner_colors: (sum F, 3, 3) colour of each triangle's three vertices, all meshes
    stacked; face_offset: (M,) first row of each mesh; textures: {mesh index: Texture}
    (textured meshes ignore their vertex colours); background: (3,) colour of no-hit pixels.
    """

    corner_colors: NDArray[np.float32]
    face_offset: NDArray[np.int64]
    textures: dict[int, Texture]
    background: NDArray[np.float32]

    @staticmethod
    def build(
        meshes: list[tuple[NDArray[np.int32], NDArray[np.float64]]],
        textures: dict[int, Texture] | None = None,
        background: ArrayLike = (0.1, 0.1, 0.12),
    ) -> ShadingScene:
        """From (faces (F, 3), vertex colours (N, 3)) per mesh, in renderer order."""
        textures = textures or {}
        corners = [np.asarray(colors)[faces].astype(np.float32) for faces, colors in meshes]
        sizes = np.array([len(c) for c in corners], dtype=np.int64)
        return ShadingScene(
            corner_colors=np.concatenate(corners),
            face_offset=np.concatenate([[0], np.cumsum(sizes)[:-1]]),
            textures=textures,
            background=np.asarray(background, dtype=np.float32),
        )


@lru_cache(maxsize=4)
def _noise_bank(size: int) -> NDArray[np.float32]:
    return np.random.default_rng(0x5E1F).standard_normal(2 * size, dtype=np.float32)


def sensor_noise(size: int, rng: np.random.Generator) -> NDArray[np.float32]:
    """``size`` standard normal float32 samples: a window at a random offset (drawn from
    ``rng``) into a fixed bank of 2 x size samples, 20x cheaper than drawing them anew."""
    start = int(rng.integers(size))
    return _noise_bank(size)[start : start + size]


@lru_cache(maxsize=8)
def _unit_rays_cached(key: bytes, width: int, height: int) -> NDArray[np.float32]:
    K = np.frombuffer(key, dtype=np.float64).reshape(3, 3)
    r = camera_rays(K, width, height).reshape(-1, 3)
    return (r / np.linalg.norm(r, axis=1, keepdims=True)).astype(np.float32)


def unit_rays(K: ArrayLike, width: int, height: int) -> NDArray[np.float32]:
    """(H * W, 3) float32 unit camera-frame ray directions through the pixel centres (cached)."""
    return _unit_rays_cached(np.ascontiguousarray(K, dtype=np.float64).tobytes(), int(width), int(height))


def _rotate(R: NDArray[np.float64], v: NDArray[np.float32]) -> NDArray[np.float32]:
    """(N, 3) rows rotated by R (3, 3), elementwise (no BLAS threads)."""
    out = np.empty_like(v)
    for i in range(3):
        out[:, i] = v[:, 0] * np.float32(R[i, 0]) + v[:, 1] * np.float32(R[i, 1]) + v[:, 2] * np.float32(R[i, 2])
    return out


def _dot3(a: NDArray, b: NDArray) -> NDArray:
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def surface_albedo(
    result: RenderResult, scene: ShadingScene, K: ArrayLike, T_world_cam: ArrayLike
) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """(H * W, 3) float32 surface colour (albedo, before lighting) of every pixel and the
    (H * W, 3) unit world-frame viewing ray directions (from the camera), row-major pixels."""
    h, w = result.depth.shape
    T = np.asarray(T_world_cam, dtype=np.float64)
    view = _rotate(T[:3, :3], unit_rays(K, w, h))
    geo = result.geometry.reshape(-1)
    albedo = np.empty((h * w, 3), dtype=np.float32)
    albedo[:] = scene.background
    textured = np.zeros(len(scene.face_offset) + 1, dtype=bool)  # last entry: no hit (-1)
    textured[list(scene.textures)] = True
    plain = np.flatnonzero(~textured[geo])
    plain = plain[geo[plain] >= 0]
    rows = scene.face_offset[geo[plain]] + result.primitive.reshape(-1)[plain]
    uv = result.uv.reshape(-1, 2)[plain]
    cc = scene.corner_colors[rows]
    a, b = uv[:, 0:1], uv[:, 1:2]
    albedo[plain] = cc[:, 0] + a * (cc[:, 1] - cc[:, 0]) + b * (cc[:, 2] - cc[:, 0])
    if scene.textures:
        depth = result.depth.reshape(-1)
        rays_z = unit_rays(K, w, h)[:, 2]
        origin = T[:3, 3].astype(np.float32)
        for tex, members in _texture_groups(scene.textures):
            sel = np.flatnonzero(np.isin(geo, members))
            if len(sel):
                # view rays have unit length and depth is z: the hit lies depth / ray_z along.
                pts = origin + view[sel] * (depth[sel] / rays_z[sel])[:, None]
                albedo[sel] = tex.sample(pts)
    return albedo, view


def _texture_groups(textures: dict[int, Texture]) -> list[tuple[Texture, list[int]]]:
    groups: dict[int, tuple[Texture, list[int]]] = {}
    for mi, tex in textures.items():
        groups.setdefault(id(tex), (tex, []))[1].append(mi)
    return list(groups.values())


def shade(
    result: RenderResult,
    scene: ShadingScene,
    K: ArrayLike,
    T_world_cam: ArrayLike,
    appearance: AppearanceConfig,
    light_dir_world: ArrayLike,
    rng: np.random.Generator,
) -> tuple[NDArray[np.uint8], NDArray[np.float32], NDArray[np.float32]]:
    """Shade one ray-cast view.

    Light: ambient + ``light_intensity`` x Lambert(n . l) for a directional key light
    ``light_dir_world`` (3,) (pointing from surfaces to the light), plus a Blinn-Phong
    highlight of strength ``specular``; colour temperature gain; Gaussian sensor noise.
    Returns (H, W, 3) uint8 RGB, the (H, W) albedo luminance in [0, 1] and the (H, W)
    |cos| between surface normal and viewing ray (for the depth noise model).
    """
    h, w = result.depth.shape
    albedo, view = surface_albedo(result, scene, K, T_world_cam)
    n = result.normal_world.reshape(-1, 3)  # unit face normals from the ray caster
    ndv = _dot3(n, view)
    cos_view = np.abs(ndv)
    sign = np.where(ndv > 0, np.float32(-1), np.float32(1))  # normals face the camera
    light = np.asarray(light_dir_world, dtype=np.float64)
    light = (light / np.linalg.norm(light)).astype(np.float32)
    lam = np.maximum(sign * _dot3(n, light), 0)
    hit = result.geometry.reshape(-1) >= 0
    amb, li = np.float32(appearance.ambient), np.float32(appearance.light_intensity)
    shading = np.where(hit, amb + li * (1 - amb) * lam, amb + np.float32(0.3) * li)
    rgb = albedo * shading[:, None]
    if appearance.specular > 0:
        half = light[None, :] - view
        half /= np.linalg.norm(half, axis=1, keepdims=True) + np.float32(1e-9)
        spec = np.maximum(sign * _dot3(n, half), 0)
        for _ in range(5):  # ** 32 by squaring (np.power is ~10x slower)
            spec *= spec
        rgb += (np.float32(appearance.specular) * li * spec * (lam > 0) * hit)[:, None]
    s = appearance.color_temperature_shift
    gain = np.array([1.0 + 0.15 * s, 1.0 + 0.02 * s, 1.0 - 0.15 * s], dtype=np.float32) * np.float32(255)
    rgb *= gain
    if appearance.rgb_noise > 0:
        rgb += sensor_noise(rgb.size, rng).reshape(rgb.shape) * np.float32(appearance.rgb_noise * 255)
    out = np.clip(rgb + np.float32(0.5), 0, 255).astype(np.uint8).reshape(h, w, 3)
    lum = (albedo[:, 0] * 0.299 + albedo[:, 1] * 0.587 + albedo[:, 2] * 0.114).reshape(h, w)
    return out, lum, cos_view.reshape(h, w)
