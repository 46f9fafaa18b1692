"""The two images of a frame on the review page, made on request and cached on disk.

- overlay: the RGB with each label's silhouette outlined (the visible mask from
  ``OUT/mask_visib/`` for accepted labels; for rejected ones, which have no mask file, the
  silhouette rendered from the model) and the object's axes (x red, y green, z blue,
  ``AXIS_FRACTION`` of the object's diameter long) drawn at the label pose.
- residual: observed depth minus the label's rendered depth where both exist (metres,
  camera z), colour-mapped blue (sensor sees something in front of the label) - white (agree)
  - red (sensor sees behind the label), saturating at +-``scale_m``; yellow where the label
  has no observed depth under it; elsewhere the observed depth in grey.

Label depth is rendered with :class:`selfpose.render.SceneRenderer` (rays through pixel
centres, DESIGN.md §2). Images are scaled up by a whole factor (nearest) to at least
``MIN_WIDTH`` pixels so thin outlines stay visible on small frames. Cache:
``OUT/review/cache/<labels version>/<frame>_{overlay,residual}.png``.
"""

from __future__ import annotations

import threading
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

MIN_WIDTH = 480
AXIS_FRACTION = 0.4
RESIDUAL_FRACTION = 0.02  # residual colour scale: this share of the object's diameter
MIN_RESIDUAL_SCALE_M = 0.005
ACCEPTED_RGB = (60, 230, 60)
REJECTED_RGB = (255, 150, 0)
AXIS_RGB = ((230, 40, 40), (40, 210, 40), (60, 110, 255))
NO_DEPTH_RGB = (250, 220, 0)
KINDS = ("overlay", "residual")


def upscale_factor(width: int, min_width: int = MIN_WIDTH) -> int:
    """The whole factor that brings ``width`` to at least ``min_width`` pixels (>= 1)."""
    return max(1, -(-int(min_width) // max(int(width), 1)))


def upscale(img: NDArray[Any], s: int) -> NDArray[Any]:
    """Each pixel repeated ``s`` x ``s`` times ((H, W[, C]) -> (s H, s W[, C]))."""
    return img if s == 1 else np.repeat(np.repeat(img, s, axis=0), s, axis=1)


def residual_image(d_label: NDArray[np.floating], d_obs: NDArray[np.floating], scale_m: float
                   ) -> NDArray[np.uint8]:
    """(H, W, 3) uint8 RGB of ``d_obs - d_label`` (both (H, W) metres, 0 = none), see the
    module doc for the colours; ``scale_m`` > 0 is where the colour saturates."""
    d_label = np.asarray(d_label, np.float64)
    d_obs = np.nan_to_num(np.asarray(d_obs, np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    lab, obs = d_label > 0, d_obs > 0
    out = np.zeros((*d_label.shape, 3), np.float64)
    if obs.any():  # context: observed depth in grey, near bright
        lo, hi = np.percentile(d_obs[obs], [2, 98])
        g = 150.0 - 110.0 * np.clip((d_obs - lo) / max(hi - lo, 1e-6), 0.0, 1.0)
        out[obs] = g[obs, None]
    both = lab & obs
    t = np.clip((d_obs - d_label) / float(scale_m), -1.0, 1.0)
    white = np.array([255.0, 255.0, 255.0])
    neg = np.array([40.0, 90.0, 255.0])
    pos = np.array([255.0, 40.0, 30.0])
    a = np.abs(t)[..., None]
    col = np.where((t < 0)[..., None], white * (1 - a) + neg * a, white * (1 - a) + pos * a)
    out[both] = col[both]
    out[lab & ~obs] = NO_DEPTH_RGB
    return np.clip(np.round(out), 0, 255).astype(np.uint8)


def axis_points(T_cam_obj: NDArray[np.floating], K: NDArray[np.floating], length_m: float
                ) -> NDArray[np.float64] | None:
    """(4, 2) pixels (u, v) of the object origin and the ends of its x, y, z axes of
    ``length_m`` metres at ``T_cam_obj`` (4, 4); None when any lies behind the camera."""
    P = np.vstack([np.zeros(3), np.eye(3) * float(length_m)])
    T = np.asarray(T_cam_obj, np.float64)
    pc = P @ T[:3, :3].T + T[:3, 3]
    if np.any(pc[:, 2] <= 1e-6):
        return None
    Kf = np.asarray(K, np.float64)
    return (pc[:, :2] / pc[:, 2:]) @ Kf[:2, :2].T + Kf[:2, 2]


def draw_overlay(
    rgb: NDArray[np.uint8],
    outlines: Sequence[tuple[NDArray[np.bool_], tuple[int, int, int]]],
    axes: Sequence[NDArray[np.float64]],
    s: int = 1,
) -> NDArray[np.uint8]:
    """(s H, s W, 3) uint8: ``rgb`` (H, W, 3) scaled by ``s`` with each (H, W) mask outlined
    in its colour and each (4, 2) :func:`axis_points` result (pixels of the unscaled image)
    drawn as three lines from the origin."""
    img = np.ascontiguousarray(upscale(np.asarray(rgb, np.uint8), s))
    th = max(1, s // 2)
    for mask, colour in outlines:
        m = upscale(np.asarray(mask, np.uint8), s)
        contours, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(img, contours, -1, tuple(int(c) for c in colour), th, cv2.LINE_AA)
    for uv in axes:
        # pixel centre (u, v) of the small image is (s u + (s - 1) / 2) in the scaled one
        p = np.round(s * np.asarray(uv) + (s - 1) / 2.0).astype(np.int64)
        if np.any(np.abs(p) > 1 << 15):
            continue
        for k in range(3):
            cv2.line(img, (int(p[0, 0]), int(p[0, 1])), (int(p[k + 1, 0]), int(p[k + 1, 1])),
                     AXIS_RGB[k], th + 1, cv2.LINE_AA)
    return img


def has_pose(label: Mapping[str, Any]) -> bool:
    """Whether a labels row carries a pose to draw (stage 7 rendered it in view)."""
    return int(label["px_count_all"]) > 0


class FrameImages:
    """Makes and caches the overlay and residual images of an annotation output's frames.

    ``output``: an :class:`selfpose.review.output.AnnotationOutput` with ``models_dir``."""

    def __init__(self, output: Any) -> None:
        self.output = output
        self.cache_dir = Path(output.out_dir) / "review" / "cache" / (output.labels_version or "unversioned")
        self._lock = threading.Lock()
        self._models: dict[int, Any] = {}
        self._renderers: dict[int, Any] = {}
        self._diameters: dict[int, float] | None = None

    def path(self, frame_id: int, kind: str) -> Path:
        """The cached PNG of one image, made first if it is not there yet."""
        if kind not in KINDS:
            raise ValueError(f"unknown image kind {kind!r}")
        p = self.cache_dir / f"{int(frame_id):06d}_{kind}.png"
        if not p.is_file():
            with self._lock:
                if not p.is_file():
                    self._make(int(frame_id))
        return p

    def _model(self, obj_id: int) -> Any:
        if obj_id not in self._models:
            from selfpose.io.models import load_model
            from selfpose.render import SceneRenderer

            m = load_model(self.output.models_dir, obj_id)
            r = SceneRenderer()
            r.add_mesh(m.vertices, m.faces)  # object frame: rendered from inv(T_cam_obj)
            self._models[obj_id], self._renderers[obj_id] = m, r
        return self._models[obj_id]

    def label_depths(self, frame_id: int, width: int, height: int, K: NDArray[np.float64]
                     ) -> list[NDArray[np.float32]]:
        """(H, W) float32 rendered depth (metres, 0 = none) of each posed label of a frame,
        in the order of its label rows (zeros for labels without a pose)."""
        from selfpose.geometry import invert_transform, transform_from_list

        out = []
        for lab in self.output.labels.get(frame_id, []):
            if not has_pose(lab):
                out.append(np.zeros((height, width), np.float32))
                continue
            self._model(int(lab["obj_id"]))
            T_obj_cam = invert_transform(transform_from_list(lab["T_cam_obj"]))
            out.append(self._renderers[int(lab["obj_id"])].render(K, width, height, T_obj_cam).depth)
        return out

    def _make(self, frame_id: int) -> None:
        from selfpose.geometry import transform_from_list
        from selfpose.io import bop
        from selfpose.io.files import read_png, write_png

        f = self.output.frames[frame_id]
        labels = self.output.labels.get(frame_id, [])
        W, H = int(f["width"]), int(f["height"])
        K = np.asarray(f["cam_K"], np.float64).reshape(3, 3)
        rgb = read_png(f["rgb_path"], color=True)
        d_obs = read_png(f["depth_path"], color=False).astype(np.float32) * np.float32(f["depth_scale_m"])
        depths = self.label_depths(frame_id, W, H, K)
        s = upscale_factor(W)
        outlines, axes = [], []
        for lab, d in zip(labels, depths, strict=True):
            if not has_pose(lab):
                continue
            m = self._model(int(lab["obj_id"]))
            if lab["accepted"] and int(lab["gt_id"]) >= 0 and bop.mask_path(self.output.out_dir, frame_id,
                                                                          int(lab["gt_id"]), True).is_file():
                outlines.append((bop.read_mask(self.output.out_dir, frame_id, int(lab["gt_id"]), True), ACCEPTED_RGB))
            else:
                outlines.append((d > 0, ACCEPTED_RGB if lab["accepted"] else REJECTED_RGB))
            uv = axis_points(transform_from_list(lab["T_cam_obj"]), K, AXIS_FRACTION * m.diameter_m)
            if uv is not None:
                axes.append(uv)
        d_label = np.zeros((H, W), np.float32)
        for d in depths:  # nearest surface of all labels (z-buffer)
            d_label = np.where((d > 0) & ((d_label == 0) | (d < d_label)), d, d_label)
        scale = self.residual_scale_m(frame_id)
        write_png(self.cache_dir / f"{frame_id:06d}_overlay.png", draw_overlay(rgb, outlines, axes, s))
        write_png(self.cache_dir / f"{frame_id:06d}_residual.png", upscale(residual_image(d_label, d_obs, scale), s))

    def residual_scale_m(self, frame_id: int) -> float:
        """The residual image's colour scale for a frame (metres): ``RESIDUAL_FRACTION`` of
        the largest diameter (models_info.json) of its posed labels' objects."""
        if self._diameters is None:
            from selfpose.io.models import load_models_info

            self._diameters = {o: float(v["diameter"]) / 1000.0
                               for o, v in load_models_info(self.output.models_dir).items()}
        diam = [self._diameters.get(int(lab["obj_id"]), 0.0) for lab in self.output.labels.get(frame_id, [])
                if has_pose(lab)]
        return max(MIN_RESIDUAL_SCALE_M, RESIDUAL_FRACTION * max(diam, default=0.0))
