"""Draw assembly guidance registered onto an RGB frame (OpenCV drawing).

Given the object pose ``T_cam_obj`` (4, 4) and intrinsics K (3, 3), the guidance of
:mod:`selfpose.online.guidance` (object-frame points, metres) is projected with the
pinhole model (pixel centres at integer (u, v), docs/architecture.md §2). The model is rendered at
the pose (:func:`selfpose.render.render_object_depth`) for its silhouette, its depth
edges (a wireframe-like outline) and a depth test: a guidance point whose depth lies
behind the rendered model surface at its pixel is hidden by the object itself and is
drawn hollow and dimmed, visible points filled. The current step's parts are drawn
highlighted, with its arrows, title and text.

Images are RGB uint8 (H, W, 3); colours below are RGB.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from selfpose.camera import project_points
from selfpose.geometry import transform_points
from selfpose.io.models import ObjectModel
from selfpose.online.guidance import GuidanceSpec
from selfpose.render import render_object_depth

HIDDEN_TOL_M = 0.01  # a point more than this behind the model surface is hidden
SILHOUETTE_RGB = (60, 200, 255)
EDGE_RGB = (120, 230, 255)
MARKER_RGB = (80, 255, 120)
HIGHLIGHT_RGB = (255, 170, 0)
HIDDEN_RGB = (150, 150, 150)
QUALITY_RGB = {"tracked": (60, 220, 60), "redetected": (255, 200, 0), "lost": (255, 60, 60)}
FONT = cv2.FONT_HERSHEY_SIMPLEX


@dataclass(frozen=True)
class ProjectedGuidance:
    """Guidance markers in one image: ``uv`` (M, 2) float64 pixels, ``z`` (M,) metres
    (camera depth; <= 0 behind the camera), ``visible`` (M,) bool (in front of the model
    surface and inside the image), in the order of ``GuidanceSpec.point_table()``."""

    names: list[str]
    uv: NDArray[np.float64]
    z: NDArray[np.float64]
    visible: NDArray[np.bool_]


def project_object_points(points_obj: ArrayLike, T_cam_obj: ArrayLike, K: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Project (M, 3) object-frame points (metres) at pose ``T_cam_obj``: returns (M, 2)
    pixels (u, v) (NaN behind the camera) and (M,) camera depths z in metres."""
    p = transform_points(T_cam_obj, np.asarray(points_obj, dtype=np.float64).reshape(-1, 3))
    z = p[:, 2]
    uv = np.full((len(p), 2), np.nan)
    front = z > 1e-6
    if front.any():
        uv[front] = project_points(p[front], K)
    return uv, z


def visible_against_depth(
    uv: NDArray[np.float64], z: NDArray[np.float64], model_depth: NDArray[np.float32], tol_m: float = HIDDEN_TOL_M
) -> NDArray[np.bool_]:
    """(M,) True where a point at pixel ``uv`` and depth ``z`` is not behind the rendered
    surface ``model_depth`` (H, W) metres (0 = background) by more than ``tol_m``."""
    h, w = model_depth.shape
    ok = np.isfinite(uv).all(axis=1) & (z > 0)
    out = np.zeros(len(z), dtype=bool)
    if not ok.any():
        return out
    ui = np.rint(uv[ok, 0]).astype(np.int64)
    vi = np.rint(uv[ok, 1]).astype(np.int64)
    inside = (ui >= 0) & (ui < w) & (vi >= 0) & (vi < h)
    d = np.zeros(len(ui), dtype=np.float64)
    d[inside] = model_depth[vi[inside], ui[inside]]
    front = (d <= 0) | (z[ok] <= d + tol_m)
    out[np.flatnonzero(ok)] = inside & front
    return out


def project_guidance(
    spec: GuidanceSpec, T_cam_obj: ArrayLike, K: ArrayLike, model_depth: NDArray[np.float32]
) -> ProjectedGuidance:
    """Project every guidance marker and depth-test it against ``model_depth`` (H, W)."""
    table = spec.point_table()
    uv, z = project_object_points(table.points_obj, T_cam_obj, K)
    return ProjectedGuidance(table.names, uv, z, visible_against_depth(uv, z, model_depth))


def _depth_edges(depth: NDArray[np.float32], jump_m: float) -> NDArray[np.bool_]:
    d = depth.astype(np.float32)
    e = np.zeros(d.shape, dtype=bool)
    dy = np.abs(d[1:] - d[:-1]) > jump_m
    dx = np.abs(d[:, 1:] - d[:, :-1]) > jump_m
    e[1:] |= dy
    e[:, 1:] |= dx
    return e


@dataclass(frozen=True)
class _View:
    """Source image region (u0, v0) .. drawn magnified ``s`` times."""

    u0: int
    v0: int
    s: float

    def pt(self, uv: ArrayLike) -> tuple[int, int]:
        u, v = np.asarray(uv, dtype=np.float64)
        return int(round((u - self.u0 + 0.5) * self.s - 0.5)), int(round((v - self.v0 + 0.5) * self.s - 0.5))


def _dashed(img: NDArray[np.uint8], a: tuple[int, int], b: tuple[int, int], color, thickness: int, dash: int) -> None:
    n = max(int(np.hypot(b[0] - a[0], b[1] - a[1]) / dash), 1)
    for i in range(0, n, 2):
        p = (a[0] + (b[0] - a[0]) * i // n, a[1] + (b[1] - a[1]) * i // n)
        q = (a[0] + (b[0] - a[0]) * (i + 1) // n, a[1] + (b[1] - a[1]) * (i + 1) // n)
        cv2.line(img, p, q, color, thickness, cv2.LINE_AA)


def _text(img: NDArray[np.uint8], text: str, org: tuple[int, int], scale: float, color, thickness: int = 1) -> None:
    cv2.putText(img, text, org, FONT, scale, (0, 0, 0), thickness + 2, cv2.LINE_AA)
    cv2.putText(img, text, org, FONT, scale, color, thickness, cv2.LINE_AA)


def _zoom(mask: NDArray, crop: tuple[int, int, int, int], size: tuple[int, int]) -> NDArray[np.bool_]:
    u0, v0, u1, v1 = crop
    return cv2.resize(mask[v0:v1, u0:u1].astype(np.uint8), size, interpolation=cv2.INTER_NEAREST).astype(bool)


def draw_overlay(
    rgb: NDArray[np.uint8],
    spec: GuidanceSpec,
    model: ObjectModel,
    T_cam_obj: NDArray[np.float64] | None,
    K: ArrayLike,
    step: int | None = None,
    quality: str | None = None,
    status: str = "",
    scale: float = 2.0,
    crop: tuple[int, int, int, int] | None = None,
) -> NDArray[np.uint8]:
    """The guidance overlay of one frame: a new RGB uint8 image of the region ``crop``
    ``(u0, v0, u1, v1)`` (pixels, exclusive ends; default the whole (H, W, 3) ``rgb``)
    magnified ``scale`` times (so labels stay legible at 320x288).

    With a pose: model silhouette (tinted), outline and depth edges (wireframe-like),
    every marker (filled if visible, hollow and grey if hidden by the object itself),
    labels of the highlighted parts, and the current ``step``'s highlighted markers
    (larger, orange), arrows (dashed where the start is hidden), title and text.
    Without a pose (lost) only the banner and the quality.
    """
    h, w = rgb.shape[:2]
    crop = (0, 0, w, h) if crop is None else crop
    u0, v0, u1, v1 = crop
    view = _View(u0, v0, float(scale))
    size = (int(round((u1 - u0) * scale)), int(round((v1 - v0) * scale)))
    img = cv2.resize(np.ascontiguousarray(rgb[v0:v1, u0:u1]), size, interpolation=cv2.INTER_LINEAR)
    fs = size[0] / 1000.0  # font scale: ~0.64 on a 640-px-wide image
    lw = max(1, int(round(size[0] / 400)))
    if T_cam_obj is not None:
        depth = render_object_depth(model.vertices, model.faces, T_cam_obj, K, w, h)
        sil = _zoom(depth > 0, crop, size)
        tint = img.astype(np.float32)
        tint[sil] = 0.8 * tint[sil] + 0.2 * np.asarray(SILHOUETTE_RGB, np.float32)
        img = tint.astype(np.uint8)
        img[_zoom(_depth_edges(depth, 0.03) & (depth > 0), crop, size)] = EDGE_RGB
        contours, _ = cv2.findContours(sil.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(img, contours, -1, SILHOUETTE_RGB, lw, cv2.LINE_AA)

        proj = project_guidance(spec, T_cam_obj, K, depth)
        hi = spec.highlighted(step)
        if step is not None and spec.steps:
            for arrow in spec.steps[step].arrows:
                uv, z = project_object_points([arrow.start, arrow.end], T_cam_obj, K)
                if not np.isfinite(uv).all():
                    continue
                vis = visible_against_depth(uv, z, depth)
                a, b = view.pt(uv[0]), view.pt(uv[1])
                if vis[0]:
                    cv2.arrowedLine(img, a, b, HIGHLIGHT_RGB, 2 * lw, cv2.LINE_AA, tipLength=0.25)
                else:
                    _dashed(img, a, b, HIGHLIGHT_RGB, lw, 4 * lw)
                    cv2.arrowedLine(img, view.pt((uv[0] + 3 * uv[1]) / 4), b, HIGHLIGHT_RGB, lw, cv2.LINE_AA, tipLength=0.5)
                if arrow.label:
                    _text(img, arrow.label, (b[0] + 3, b[1] + 3), fs * 0.8, HIGHLIGHT_RGB)
        table = spec.point_table()
        marker = max(2.0, min(scale * 1.2, 6.0))
        order = sorted(range(len(proj.names)), key=lambda i: proj.names[i] in hi)  # highlighted on top
        for i in order:
            name = proj.names[i]
            if not np.isfinite(proj.uv[i]).all():
                continue
            p = view.pt(proj.uv[i])
            is_anchor = "." not in name
            is_hi = name in hi
            r = int(round(marker * (1.5 if is_anchor else 1.0) * (1.5 if is_hi else 1.0)))
            color = HIGHLIGHT_RGB if is_hi else MARKER_RGB
            if proj.visible[i]:
                cv2.circle(img, p, r, color, -1, cv2.LINE_AA)
                cv2.circle(img, p, r, (0, 0, 0), 1, cv2.LINE_AA)
            else:
                cv2.circle(img, p, r, color if is_hi else HIDDEN_RGB, lw, cv2.LINE_AA)
            if is_anchor and (is_hi or part_highlighted(name, hi)):
                label = spec.parts[table.part_ids[i]].label + ("" if proj.visible[i] else " (hidden)")
                _text(img, label, (p[0] + r + 3, p[1] - r - 3), fs, color if proj.visible[i] else HIDDEN_RGB)
    # Banner: current step, quality.
    bar = int(28 * fs) + 6
    if step is not None and spec.steps:
        st = spec.steps[step]
        cv2.rectangle(img, (0, 0), (size[0], bar), (0, 0, 0), -1)
        _text(img, st.title, (4, bar - 6), fs * 1.1, HIGHLIGHT_RGB)
        if st.text:
            _text(img, st.text, (4, size[1] - 6), fs * 0.8, (255, 255, 255))
    if quality is not None:
        label = f"{quality} {status}".strip()
        (tw, th), _ = cv2.getTextSize(label, FONT, fs * 0.9, 1)
        _text(img, label, (size[0] - tw - 6, bar + th + 6), fs * 0.9, QUALITY_RGB.get(quality, (255, 255, 255)))
    return img


def part_highlighted(part_id: str, highlighted: set[str]) -> bool:
    """True if any marker of part ``part_id`` (its anchor or ``part_id.point``) is highlighted."""
    return part_id in highlighted or any(h.startswith(part_id + ".") for h in highlighted)


def guidance_pixel_errors(
    spec: GuidanceSpec, T_cam_obj_est: ArrayLike, T_cam_obj_gt: ArrayLike, K: ArrayLike
) -> NDArray[np.float64]:
    """(M,) image distance (pixels) between each guidance marker projected with the estimated
    and with the true pose (NaN where either lies behind the camera)."""
    pts = spec.point_table().points_obj
    a, _ = project_object_points(pts, T_cam_obj_est, K)
    b, _ = project_object_points(pts, T_cam_obj_gt, K)
    return np.linalg.norm(a - b, axis=1)


def contact_sheet(images: list[NDArray[np.uint8]], columns: int = 4, captions: list[str] | None = None) -> NDArray[np.uint8]:
    """Tile equal-size RGB images (H, W, 3) into one grid image, row-major, optional captions."""
    if not images:
        raise ValueError("no images for the contact sheet")
    h, w = images[0].shape[:2]
    rows = -(-len(images) // columns)
    sheet = np.zeros((rows * h, columns * w, 3), dtype=np.uint8)
    for k, im in enumerate(images):
        r, c = divmod(k, columns)
        tile = im.copy()
        if captions is not None:
            _text(tile, captions[k], (4, h - 24), 0.5, (255, 255, 255))
        sheet[r * h:(r + 1) * h, c * w:(c + 1) * w] = tile
    return sheet
