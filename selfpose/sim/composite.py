"""Captured stages composited into a real RGB-D capture (``selfpose synth --backgrounds``).

The real frames give the camera path (their reference poses, written as device poses to
``cam_R_w2c``/``cam_t_w2c`` and to ``groundtruth_camera_poses.json``), the colour, and the
depth with its noise and clutter. The models are ray-cast (:class:`selfpose.render.
SceneRenderer`, rays from K at pixel centres) standing upright on a real horizontal surface
found in the fused capture (:mod:`selfpose.sim.support_plane`), and:

- hidden where the real depth is in front of them: per pixel, real depth nearer than the
  rendered depth by more than ``occlusion_tolerance_m`` occludes; missing real depth never
  does (:func:`occluded_by_real`);
- shaded by :func:`selfpose.sim.shading.shade` with the stage's appearance, then multiplied
  by the real frame's light around the placement (:func:`estimate_light`: mean colour of a
  ring around the object's box, in linear units, over ``grey_reference``, with a share
  ``color_balance`` of its colour cast), so a darker, warmer frame gives a darker, warmer
  object;
- given depth with the simulator's Kinect-like noise (:mod:`selfpose.sim.noise`), its axial
  sigma fitted to the real depth on the support plane unless ``fit_noise`` is off.

The capture is any :func:`selfpose.sim.backgrounds.open_sequence` opens (a BOP scene with
camera poses, or a capture ``selfpose import`` reads); its frames without a device pose are
left out and listed in ``composite.json`` (``source_frames_skipped``).

Colour registration: 7-Scenes colour and depth come from different, unregistered cameras;
the colour is treated as aligned to depth (as the BOP scenes made from that set are used
here) and the object is composited into both at the depth camera's K.

Labels (``scene_gt``, ``scene_gt_info``, ``mask``, ``mask_visib``) come from the composite;
``composite.json`` in each scene records the source frames, surface, placements, noise fit
and light estimates.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from selfpose.config import (
    AppearanceConfig,
    CameraConfig,
    CompositeConfig,
    CompositeStageConfig,
    NoiseConfig,
    SelfposeConfig,
)
from selfpose.errors import InputError
from selfpose.geometry import invert_transform, transform_points, transform_to_list
from selfpose.io.bop import GtInfo, GtInstance
from selfpose.io.files import atomic_write_json
from selfpose.io.models import ObjectModel
from selfpose.render import SceneRenderer, box_intrinsics, canvas_box, mask_bbox
from selfpose.sim.backgrounds import (
    RealSequence,
    downscale_intrinsics,
    downscale_rgbd,
    open_sequence,
)
from selfpose.sim.noise import apply_depth_noise
from selfpose.sim.scene import SceneWriter
from selfpose.sim.shading import ShadingScene, adjust_colors, shade
from selfpose.sim.support_plane import (
    Plane,
    fit_axial_base,
    free_positions,
    fuse_points,
    gravity_up,
    horizontal_planes,
    plane_depth_noise,
    refine_up,
    segment_planes,
    upright_pose,
    visible_fraction,
)

GAMMA = 2.2
UP_REFINE_DEG = 35.0  # the cameras' up estimate may be off by a camera pitch (about 25 deg)


# ---------------------------------------------------------------- pure per-pixel pieces


def occluded_by_real(object_depth_m: ArrayLike, real_depth_m: ArrayLike, tolerance_m: float) -> NDArray[np.bool_]:
    """(H, W) bool: pixels where the rendered object (depth > 0, metres) lies behind the real
    surface by more than ``tolerance_m``. Missing real depth (0) never occludes."""
    o = np.asarray(object_depth_m, dtype=np.float32)
    r = np.asarray(real_depth_m, dtype=np.float32)
    return (o > 0) & (r > 0) & (r < o - np.float32(tolerance_m))


def estimate_light(
    rgb: NDArray[np.uint8], region: NDArray[np.bool_], grey_reference: float, color_balance: float
) -> NDArray[np.float64]:
    """(3,) linear RGB light gain of a real (H, W, 3) uint8 image around the object.

    The mean colour of the ``region`` (H, W) pixels, linearised (gamma 2.2), gives the light:
    its luminance over ``grey_reference`` is the brightness, and its colour cast (mean / its
    luminance) enters with weight ``color_balance`` (0: none, 1: all of it; the surroundings'
    own colour is not the light's). An empty region gives (1, 1, 1)."""
    if not np.any(region):
        return np.ones(3)
    lin = (np.asarray(rgb, dtype=np.float64)[region] / 255.0) ** GAMMA
    m = lin.mean(0)
    lum = float(m @ [0.299, 0.587, 0.114])
    if lum <= 1e-6:
        return np.full(3, 1e-3)
    cast = m / lum
    return (lum / grey_reference) * (1.0 + color_balance * (cast - 1.0))


def light_ring(box: tuple[int, int, int, int], shape: tuple[int, int], ring_px: int) -> NDArray[np.bool_]:
    """(H, W) bool ring of ``ring_px`` pixels around the box ``(u0, v0, u1, v1)`` (end
    exclusive), clipped to the image of ``shape`` (H, W)."""
    h, w = shape
    u0, v0, u1, v1 = box
    ring = np.zeros((h, w), dtype=bool)
    ring[max(v0 - ring_px, 0) : min(v1 + ring_px, h), max(u0 - ring_px, 0) : min(u1 + ring_px, w)] = True
    ring[max(v0, 0) : min(v1, h), max(u0, 0) : min(u1, w)] = False
    return ring


def apply_light(rgb: NDArray[np.uint8], gain_linear: ArrayLike) -> NDArray[np.float32]:
    """(H, W, 3) float32 display values (0-255) of an object rendered by the simulator,
    lit by a linear ``gain_linear`` (3,): the gain enters as gain ** (1 / 2.2)."""
    g = np.power(np.maximum(np.asarray(gain_linear, dtype=np.float64), 1e-6), 1.0 / GAMMA)
    return np.asarray(rgb, dtype=np.float32) * g.astype(np.float32)


# ---------------------------------------------------------------- one rendered object layer


@dataclass
class ObjectLayer:
    """The models rendered alone inside the box ``(u0, v0, u1, v1)`` (end exclusive) of a
    (H, W) view: (h, w) float32 clean and noisy depth (metres, 0 = nothing), (h, w) int32
    model index (-1 = nothing) and (h, w, 3) uint8 shaded colour."""

    box: tuple[int, int, int, int]
    depth_clean: NDArray[np.float32]
    depth: NDArray[np.float32]
    geometry: NDArray[np.int32]
    rgb: NDArray[np.uint8]

    def full(self, crop: NDArray, shape: tuple[int, int], fill: float) -> NDArray:
        """A crop-sized array placed into a full (H, W) image filled with ``fill``."""
        u0, v0, u1, v1 = self.box
        out = np.full(shape + crop.shape[2:], fill, dtype=crop.dtype)
        out[v0:v1, u0:u1] = crop
        return out


def object_box(
    corners_world: NDArray[np.float64], K: NDArray[np.float64], T_world_cam: NDArray[np.float64],
    width: int, height: int, pad_px: int,
) -> tuple[int, int, int, int] | None:
    """Pixel box ``(u0, v0, u1, v1)`` (end exclusive, clipped, grown by ``pad_px``) that holds
    the projection of the (N, 3) world ``corners_world``; the whole image if a corner is
    behind the camera; None if the box misses the image."""
    pc = transform_points(invert_transform(T_world_cam), corners_world)
    if np.any(pc[:, 2] <= 1e-3):
        return 0, 0, width, height
    uv = pc[:, :2] / pc[:, 2:3] @ K[:2, :2].T + K[:2, 2]
    u0, v0 = np.floor(uv.min(0)).astype(int) - pad_px
    u1, v1 = np.ceil(uv.max(0)).astype(int) + pad_px + 1
    u0, v0, u1, v1 = max(u0, 0), max(v0, 0), min(u1, width), min(v1, height)
    return None if u0 >= u1 or v0 >= v1 else (int(u0), int(v0), int(u1), int(v1))


def render_layer(
    renderer: SceneRenderer, shading: ShadingScene, box: tuple[int, int, int, int], K: NDArray[np.float64],
    T_world_cam: NDArray[np.float64], appearance: AppearanceConfig, light_dir_world: NDArray[np.float64],
    noise: NoiseConfig, rng: np.random.Generator,
) -> ObjectLayer:
    """Ray-cast, shade and add depth noise to the models of ``renderer`` inside ``box`` only
    (K shifted to the box: the same pixel centres as a full render)."""
    u0, v0, u1, v1 = box
    Kc = box_intrinsics(K, box)
    res = renderer.render(Kc, u1 - u0, v1 - v0, T_world_cam)
    rgb, lum, cos_view = shade(res, shading, Kc, T_world_cam, appearance, light_dir_world, rng)
    depth = apply_depth_noise(res.depth, cos_view, lum, noise, rng)
    return ObjectLayer(box, res.depth, depth, res.geometry, rgb)


@dataclass
class CompositeFrame:
    """One composited view: (H, W, 3) uint8 rgb, (H, W) float32 depth (metres), per model
    (H, W) bool ``masks`` and ``masks_visib``, labels ``gt``/``gt_info`` and the (3,) linear
    light gain used."""

    rgb: NDArray[np.uint8]
    depth: NDArray[np.float32]
    masks: list[NDArray[np.bool_]]
    masks_visib: list[NDArray[np.bool_]]
    gt: list[GtInstance]
    gt_info: list[GtInfo]
    light: NDArray[np.float64]


def composite_layer(
    real_rgb: NDArray[np.uint8], real_depth: NDArray[np.float32], layer: ObjectLayer | None, n_models: int,
    ccfg: CompositeConfig, exposure: float,
) -> tuple[NDArray[np.uint8], NDArray[np.float32], list[NDArray[np.bool_]], list[NDArray[np.bool_]], NDArray[np.float64]]:
    """Put a rendered ``layer`` into a real frame ((H, W, 3) uint8, (H, W) float32 metres).

    The real colour is scaled by ``exposure`` first; model pixels the real depth occludes
    (:func:`occluded_by_real`) keep the real colour and depth; the others take the layer's
    colour lit by :func:`estimate_light` (blended with the real one on the inner edge) and its
    noisy depth (0 where the noise model dropped it). Noisy object depth that spills past the
    silhouette is kept where the real surface is behind it. Returns rgb, depth, per-model
    masks and visible masks, and the light gain."""
    h, w = real_depth.shape
    rgb = np.clip(real_rgb.astype(np.float32) * np.float32(exposure), 0, 255)
    depth = real_depth.astype(np.float32).copy()
    if layer is None:
        empty = [np.zeros((h, w), dtype=bool) for _ in range(n_models)]
        return rgb.astype(np.uint8), depth, empty, [m.copy() for m in empty], np.ones(3)
    geo = layer.full(layer.geometry, (h, w), -1)
    clean = layer.full(layer.depth_clean, (h, w), 0.0)
    noisy = layer.full(layer.depth, (h, w), 0.0)
    any_obj = geo >= 0
    visib = any_obj & ~occluded_by_real(clean, real_depth, ccfg.occlusion_tolerance_m)
    gain = estimate_light(rgb.astype(np.uint8), light_ring(layer.box, (h, w), ccfg.light_ring_px) & ~any_obj,
                          ccfg.grey_reference, ccfg.color_balance)
    obj_rgb = layer.full(apply_light(layer.rgb, gain), (h, w), 0.0)
    alpha = visib.astype(np.float32)
    alpha *= cv2.blur(alpha, (3, 3))  # soften the inner edge a little, like a real camera's
    rgb = rgb * (1 - alpha[..., None]) + obj_rgb * alpha[..., None]
    spill = (noisy > 0) & ~any_obj & ~occluded_by_real(noisy, real_depth, ccfg.occlusion_tolerance_m)
    take = visib | spill
    depth[take] = noisy[take]
    masks = [geo == j for j in range(n_models)]
    return (np.clip(rgb + 0.5, 0, 255).astype(np.uint8), depth, masks, [m & visib for m in masks], gain)


# ---------------------------------------------------------------- a stage


@dataclass
class Placement:
    """Where one model stands: ``T_world_obj`` (4, 4), plane-frame ``xy`` (2,) metres,
    ``yaw_deg`` about the normal, and ``seen`` (share of sampled views that see it well)."""

    obj_id: int
    T_world_obj: NDArray[np.float64]
    xy: NDArray[np.float64]
    yaw_deg: float
    seen: float

    def to_json(self) -> dict:
        return {"obj_id": self.obj_id, "T_world_obj": transform_to_list(self.T_world_obj),
                "plane_xy_m": [float(v) for v in self.xy], "yaw_deg": self.yaw_deg, "seen_fraction": self.seen}


@dataclass
class CaptureScene:
    """What all stages share: the open ``seq``, working-resolution K (3, 3) and size,
    the fused cloud (N, 3) and its horizontal planes, and the ``up`` estimate (3,)."""

    seq: RealSequence
    K: NDArray[np.float64]
    width: int
    height: int
    cloud: NDArray[np.float64]
    planes: list[Plane]
    up: NDArray[np.float64]
    seconds: float
    placed: list[NDArray[np.float64]] = field(default_factory=list)  # earlier stages' centres (world)


def read_frame(seq: RealSequence, frame_id: int, downscale: int, jump_m: float) -> tuple[NDArray[np.uint8], NDArray[np.float32]]:
    """RGB (h, w, 3) uint8 and depth (h, w) float32 metres of a capture frame at working size."""
    rgb, depth = seq.read(frame_id)
    return downscale_rgbd(rgb, depth, downscale, jump_m)


def prepare_capture(seq: RealSequence, ccfg: CompositeConfig, jump_m: float) -> CaptureScene:
    """Fuse the capture's depth with its reference poses and find its horizontal patches."""
    t0 = time.perf_counter()
    if seq.width % ccfg.downscale or seq.height % ccfg.downscale:
        raise InputError(seq.source, f"{seq.width}x{seq.height} frames do not divide by downscale {ccfg.downscale}")
    ids = seq.frame_ids[:: ccfg.fusion_every]
    depths = [seq.read(f)[1] for f in ids]
    cloud = fuse_points(depths, [seq.poses[f] for f in ids], seq.K, ccfg.fusion_stride_px, ccfg.fusion_voxel_m,
                        ccfg.fusion_max_depth_m)
    up0 = gravity_up(np.stack([seq.poses[f] for f in seq.frame_ids]))
    planes = segment_planes(cloud, up0, ccfg.plane_distance_m, ccfg.max_planes, ccfg.plane_min_points,
                            ccfg.plane_cluster_m)
    up = refine_up(planes, up0, UP_REFINE_DEG)
    flat = horizontal_planes(planes, up, ccfg.max_tilt_deg)
    if not flat:
        raise InputError(seq.source, f"no roughly horizontal surface (within {ccfg.max_tilt_deg} deg of the cameras' "
                         "up) found in the fused capture to stand the object on")
    K = downscale_intrinsics(seq.K, ccfg.downscale)
    return CaptureScene(seq, K, seq.width // ccfg.downscale, seq.height // ccfg.downscale, cloud, flat, up,
                        time.perf_counter() - t0)


def stage_frames(seq: RealSequence, stage: CompositeStageConfig) -> list[int]:
    """The capture frame ids of a stage, in its order; :class:`InputError` if the capture
    is too short for it."""
    n = len(seq.frame_ids)
    step = -1 if stage.reverse else 1
    last = stage.first_frame + step * (stage.n_frames - 1)
    if not (0 <= stage.first_frame < n and 0 <= last < n):
        raise InputError(f"sim.composite.stages ({stage.name})",
                         f"frames {stage.first_frame}..{last} do not fit the capture's {n} frames ({seq.source})")
    return [seq.frame_ids[i] for i in range(stage.first_frame, last + step, step)]


def bbox_corners(vertices: NDArray[np.float64]) -> NDArray[np.float64]:
    """(8, 3) corners of the axis-aligned bounding box of (N, 3) vertices."""
    lo, hi = vertices.min(0), vertices.max(0)
    return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])


def place_models(
    cap: CaptureScene, models: list[ObjectModel], views: list[int], depths: list[NDArray[np.float32]],
    stage: CompositeStageConfig, ccfg: CompositeConfig, rng: np.random.Generator,
) -> tuple[Plane, list[Placement]]:
    """Stand each model upright on the stage's surface (``stage.surface``-th best patch by
    how well the sampled ``views`` (capture ids, with their working-size ``depths``) see a
    placement on it), at a free spot drawn among the well-seen ones (within
    ``placement_slack`` of the best) more than a diameter from the earlier stages'
    placements; failing that among those seen at least half as well, failing that the one
    of those farthest from them. Later models avoid the earlier ones."""
    poses = [cap.seq.poses[f] for f in views]
    yaws = rng.uniform(0, 2 * np.pi, len(models))
    cloud = cap.cloud
    ranked: list[tuple[float, Plane]] = []
    for plane in cap.planes:
        T_wp = plane.frame(cap.up)
        best = _candidates(plane, T_wp, cloud, models[0], yaws[0], poses, depths, cap.K, ccfg, rng)
        if best is not None:
            ranked.append((float(best[1].max()), plane))
    ranked.sort(key=lambda t: -t[0])
    if stage.surface >= len(ranked):
        raise InputError(f"sim.composite.stages ({stage.name})",
                         f"surface {stage.surface} asked for, {len(ranked)} horizontal patches have room for the object")
    plane = ranked[stage.surface][1]
    T_wp = plane.frame(cap.up)
    placements: list[Placement] = []
    for m, yaw in zip(models, yaws, strict=True):
        cand = _candidates(plane, T_wp, cloud, m, yaw, poses, depths, cap.K, ccfg, rng)
        if cand is None:
            raise InputError(f"sim.composite.stages ({stage.name})", f"no free room left for obj {m.obj_id}")
        xy, seen, T_list = cand
        good = np.flatnonzero(seen >= seen.max() * (1 - ccfg.placement_slack))
        if cap.placed:
            centres = np.array([T[:3, 3] for T in T_list])
            dist = np.min(np.linalg.norm(centres[:, None] - np.array(cap.placed)[None], axis=2), axis=1)
            fair = np.flatnonzero(seen >= 0.5 * seen.max())
            if (dist[good] > m.diameter_m).any():
                good = good[dist[good] > m.diameter_m]
            elif (dist[fair] > m.diameter_m).any():  # a little less well seen, but elsewhere
                good = fair[dist[fair] > m.diameter_m]
            else:
                good = fair[[int(np.argmax(dist[fair]))]]
        k = int(rng.choice(good))
        placements.append(Placement(m.obj_id, T_list[k], xy[k], float(np.degrees(yaw)), float(seen[k])))
        cloud = np.concatenate([cloud, transform_points(T_list[k], m.vertices)])
    return plane, placements


def _candidates(
    plane: Plane, T_wp: NDArray[np.float64], cloud: NDArray[np.float64], m: ObjectModel, yaw: float,
    poses: list[NDArray[np.float64]], depths: list[NDArray[np.float32]], K: NDArray[np.float64],
    ccfg: CompositeConfig, rng: np.random.Generator, max_candidates: int = 1500,
) -> tuple[NDArray[np.float64], NDArray[np.float64], list[NDArray[np.float64]]] | None:
    """Free placements of ``m`` on ``plane`` at ``yaw``: plane xy (M, 2), seen share (M,), poses."""
    T0 = upright_pose(np.eye(4), (0.0, 0.0), yaw, m.vertices)
    foot = transform_points(T0, m.vertices)[:, :2]
    height = float(np.ptp(m.vertices[:, 2]))
    xy = free_positions(plane, T_wp, cloud, foot, height, ccfg.cell_m, ccfg.clearance_m)
    if len(xy) == 0:
        return None
    if len(xy) > max_candidates:
        xy = xy[np.sort(rng.choice(len(xy), max_candidates, replace=False))]
    T_list = [upright_pose(T_wp, p, yaw, m.vertices) for p in xy]
    corners = bbox_corners(m.vertices)
    boxes = np.stack([transform_points(T, corners) for T in T_list])
    seen = visible_fraction(boxes, poses, depths, K, ccfg.view_margin_px, 0.3, ccfg.occlusion_tolerance_m)
    return xy, seen, T_list


class CompositeWriter(SceneWriter):
    """:class:`selfpose.sim.scene.SceneWriter` whose frames are composites of capture frames
    (``source_ids``: BOP frame id -> capture frame id) and the posed models."""

    def __init__(self, scene_dir: Path, cfg: SelfposeConfig, seed: int, cap: CaptureScene,
                 models: list[ObjectModel], placements: list[Placement], stage: CompositeStageConfig,
                 noise: NoiseConfig, light_dir_world: NDArray[np.float64], source_ids: dict[int, int]) -> None:
        super().__init__(scene_dir, None, cfg, seed)  # type: ignore[arg-type]  # no simulated world
        self.cap, self.models, self.stage, self.noise = cap, models, stage, noise
        self.ccfg = cfg.sim.composite
        self.light_dir = light_dir_world
        self.source_ids = source_ids
        self.renderer = SceneRenderer()
        meshes = []
        corners = []
        for m, p in zip(models, placements, strict=True):
            self.renderer.add_posed_mesh(m.vertices, m.faces, p.T_world_obj)
            meshes.append((m.faces, adjust_colors(m.colors, stage.appearance.hue_shift_deg, stage.appearance.saturation)))
            corners.append(transform_points(p.T_world_obj, bbox_corners(m.vertices)))
        self.shading = ShadingScene.build(meshes)
        self.corners = np.concatenate(corners)
        self.T_world_obj = [p.T_world_obj for p in placements]
        self.model_corners = [bbox_corners(m.vertices) for m in models]  # object frame
        self.lights: dict[int, NDArray[np.float64]] = {}

    def silhouettes_outside(self, T_world_cam: NDArray[np.float64]) -> dict[int, int]:
        """{model index: pixels of its silhouette on BOP's canvas of three times the image}
        for the models whose projected box reaches outside the image (BOP's ``px_count_all``
        counts the whole silhouette, so ``visib_fract`` of an object half out of view is at
        most about 0.5)."""
        out: dict[int, int] = {}
        T_cw = invert_transform(T_world_cam)
        for j, T_wo in enumerate(self.T_world_obj):
            box = canvas_box(transform_points(T_cw @ T_wo, self.model_corners[j]), self.K, self.width, self.height)
            if box is not None:
                res = self.renderer.render(box_intrinsics(self.K, box), box[2] - box[0], box[3] - box[1], T_world_cam)
                out[j] = int((res.geometry == j).sum())
        return out

    def _frame(self, fid: int, T_world_cam: NDArray[np.float64]) -> tuple[CompositeFrame, float]:  # type: ignore[override]
        from selfpose.camera import depth_to_png
        from selfpose.io.bop import depth_path, mask_path, rgb_path
        from selfpose.sim.scene import write_png_rle

        rng = np.random.default_rng([self.seed, fid])
        real_rgb, real_depth = read_frame(self.cap.seq, self.source_ids[fid], self.ccfg.downscale,
                                          self.noise.edge_jump_m)
        box = object_box(self.corners, self.K, T_world_cam, self.width, self.height, pad_px=3)
        layer = None if box is None else render_layer(self.renderer, self.shading, box, self.K, T_world_cam,
                                                      self.stage.appearance, self.light_dir, self.noise, rng)
        rgb, depth, masks, visibs, light = composite_layer(real_rgb, real_depth, layer, len(self.models), self.ccfg,
                                                           self.stage.exposure)
        T_cam_world = invert_transform(T_world_cam)
        gts, infos = [], []
        outside = self.silhouettes_outside(T_world_cam)
        for j, (m, T_wo, mask, vis) in enumerate(zip(self.models, self.T_world_obj, masks, visibs, strict=True)):
            n_all, n_vis = max(int(mask.sum()), outside.get(j, 0)), int(vis.sum())
            infos.append(GtInfo(bbox_obj=mask_bbox(mask), bbox_visib=mask_bbox(vis), px_count_all=n_all,
                                px_count_valid=int((mask & (depth > 0)).sum()), px_count_visib=n_vis,
                                visib_fract=n_vis / n_all if n_all else 0.0))
            gts.append(GtInstance(obj_id=m.obj_id, T_cam_obj=T_cam_world @ T_wo))
        write_png_rle(rgb_path(self.dir, fid), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        write_png_rle(depth_path(self.dir, fid), depth_to_png(depth, self.depth_scale_m))
        for g, (mk, mv) in enumerate(zip(masks, visibs, strict=True)):
            write_png_rle(mask_path(self.dir, fid, g, False), mk.astype(np.uint8) * 255)
            write_png_rle(mask_path(self.dir, fid, g, True), mv.astype(np.uint8) * 255)
        self.lights[fid] = light
        return CompositeFrame(rgb, depth, masks, visibs, gts, infos, light), float((depth > 0).mean())


def stage_config(cfg: SelfposeConfig, cap: CaptureScene) -> SelfposeConfig:
    """``cfg`` with ``sim.camera`` set to the capture's working-size camera and the
    composite's depth scale, so :class:`SceneWriter` writes that K."""
    K = cap.K
    cam = CameraConfig(width=cap.width, height=cap.height, fx=float(K[0, 0]), fy=float(K[1, 1]), cx=float(K[0, 2]),
                       cy=float(K[1, 2]), depth_scale_m=cfg.sim.composite.depth_scale_m)
    return cfg.model_copy(update={"sim": cfg.sim.model_copy(update={"camera": cam})})


def composite_stage(
    cfg: SelfposeConfig, stage: CompositeStageConfig, cap: CaptureScene, models: list[ObjectModel],
    dataset_dir: Path, show_progress: bool = False,
) -> tuple[Path, list[dict]]:
    """Write one composited stage ``DATASET/scenes/<stage.name>``; returns it and its
    frames-table rows. The stage's placement centres are added to ``cap.placed``."""
    t0 = time.perf_counter()
    ccfg = cfg.sim.composite
    rng = np.random.default_rng([stage.seed, 91])
    ids = stage_frames(cap.seq, stage)
    views = [ids[i] for i in np.unique(np.linspace(0, len(ids) - 1, ccfg.placement_views).astype(int))]
    depths = [read_frame(cap.seq, f, ccfg.downscale, cfg.sim.noise.edge_jump_m)[1] for f in views]
    plane, placements = place_models(cap, models, views, depths, stage, ccfg, rng)
    cap.placed += [p.T_world_obj[:3, 3] for p in placements]
    noise = cfg.sim.noise
    samples: list[tuple[float, float]] = []
    if ccfg.fit_noise:
        samples = plane_depth_noise(depths, [cap.seq.poses[f] for f in views], cap.K, plane, ccfg.noise_band_m)
        noise = noise.model_copy(update={"axial_base_m": fit_axial_base(samples, noise)})
    az = rng.uniform(0, 2 * np.pi)
    T_wp = plane.frame(cap.up)
    light_dir = plane.normal + 0.6 * (np.cos(az) * T_wp[:3, 0] + np.sin(az) * T_wp[:3, 1])
    light_dir /= np.linalg.norm(light_dir)
    scfg = stage_config(cfg, cap)
    source_ids = dict(enumerate(ids))
    writer = CompositeWriter(dataset_dir / "scenes" / stage.name, scfg, int(rng.integers(2**31)), cap, models,
                             placements, stage, noise, light_dir, source_ids)
    for fid, src in source_ids.items():
        T = cap.seq.poses[src]
        writer.add(fid, T, T, keep_gt_camera=True)
    rows = writer.close(show_progress)
    lights = np.array([writer.lights[f] for f in sorted(writer.lights)])
    seconds = time.perf_counter() - t0
    meta = {
        "source": str(cap.seq.source.resolve()), "layout": cap.seq.format,
        "source_frames": {str(k): v for k, v in source_ids.items()},
        "source_frames_skipped": cap.seq.skipped,
        "first_source_frame": ids[0], "last_source_frame": ids[-1], "reverse": stage.reverse,
        "downscale": ccfg.downscale, "width": cap.width, "height": cap.height, "cam_K": cap.K.reshape(9).tolist(),
        "color_registration": "colour taken as aligned to depth at the depth camera's K (not registered)",
        "object_scale": ccfg.object_scale,
        "up_world": cap.up.tolist(),
        "plane": {"normal": plane.normal.tolist(), "offset_m": plane.offset, "tilt_deg": plane.tilt_deg(cap.up),
                  "points": len(plane.points), "T_world_plane": transform_to_list(T_wp)},
        "placements": [p.to_json() for p in placements],
        "light_dir_world": light_dir.tolist(), "exposure": stage.exposure,
        "appearance": stage.appearance.model_dump(),
        "light_gain": {"mean": lights.mean(0).tolist(), "min": lights.min(0).tolist(), "max": lights.max(0).tolist()},
        "noise": noise.model_dump(), "noise_fit_samples_z_sigma_m": samples,
        "visible_frames": int(sum(1 for r in _visib(writer.dir) if r > 0)),
        "seconds": round(seconds, 2),
    }
    atomic_write_json(writer.dir / "composite.json", meta)
    return writer.dir, rows


def _visib(scene_dir: Path) -> list[float]:
    from selfpose.io.bop import read_scene_gt_info

    return [max((i.visib_fract for i in v), default=0.0) for v in read_scene_gt_info(scene_dir / "scene_gt_info.json").values()]


# ---------------------------------------------------------------- a dataset


def install_scaled_models(dataset_dir: str | Path, models_dir: str | Path | None, scale: float) -> Path:
    """Validate and copy a BOP models folder (default: the shipped robot) into
    ``DATASET/models``, its models scaled by ``scale`` (vertices, diameter, symmetry offsets;
    models_info.json rewritten consistently). Scale 1 copies the files as they are."""
    from selfpose.io.models import load_models, save_model
    from selfpose.sim.scene import install_models

    if scale == 1.0:
        return install_models(dataset_dir, models_dir)
    from selfpose.sim.scene import SHIPPED_MODELS_DIR

    src = Path(models_dir) if models_dir is not None else SHIPPED_MODELS_DIR
    if not src.is_dir():
        raise InputError(src, "models folder not found")
    dst = Path(dataset_dir) / "models"
    if dst.resolve() == src.resolve():
        raise InputError(src, "cannot scale a models folder in place: give another --models or --out")
    for m in load_models(src).values():
        syms = []
        for T in m.symmetries_discrete:
            S = np.asarray(T, dtype=np.float64).copy()
            S[:3, 3] *= scale
            syms.append(S)
        save_model(dst, ObjectModel(
            obj_id=m.obj_id, vertices=m.vertices * scale, faces=m.faces, colors=m.colors, normals=m.normals,
            diameter_m=m.diameter_m * scale, symmetries_discrete=syms,
            symmetries_continuous=[{"axis": s["axis"], "offset": [o * scale for o in s["offset"]]}
                                   for s in m.symmetries_continuous]))
    return dst


def generate_composite_stages(
    cfg: SelfposeConfig, backgrounds: str | Path | RealSequence, models_dir: str | Path, dataset_dir: str | Path,
    show_progress: bool = False,
) -> tuple[list[Path], list[dict]]:
    """Every ``sim.composite.stages`` entry composited into the capture ``backgrounds`` (an
    opened sequence, or a path :func:`selfpose.sim.backgrounds.open_sequence` opens: a BOP
    scene with camera poses or a capture ``selfpose import`` reads) with the models of
    ``models_dir`` (used as they are: scale them first with :func:`install_scaled_models`).
    Returns the scene folders and their frames-table rows."""
    from selfpose.sim.scene import _scene_models

    seq = backgrounds if isinstance(backgrounds, RealSequence) else open_sequence(backgrounds)
    models = _scene_models(Path(models_dir))
    cap = prepare_capture(seq, cfg.sim.composite, cfg.sim.noise.edge_jump_m)
    dirs, rows = [], []
    for st in cfg.sim.composite.stages:
        d, r = composite_stage(cfg, st, cap, models, Path(dataset_dir), show_progress)
        dirs.append(d)
        rows += r
    return dirs, rows


def generate_composite_dataset(
    cfg: SelfposeConfig, dataset_dir: str | Path, backgrounds: str | Path | RealSequence,
    models_dir: str | Path | None = None, train: bool = True, show_progress: bool = False,
):
    """The dataset with composited stages (``backgrounds`` as in
    :func:`generate_composite_stages`): models (scaled by ``sim.composite.object_scale``)
    in ``DATASET/models``, the physics training scenes (unless ``train`` is off), the
    composited stages and the frames table. Returns the frames table reference."""
    from selfpose.io.schemas import FRAMES
    from selfpose.io.store import to_table, write_table
    from selfpose.sim.scene import _training_scenes

    dataset_dir = Path(dataset_dir)
    models = install_scaled_models(dataset_dir, models_dir, cfg.sim.composite.object_scale)
    rows: list[dict] = []
    if train:
        rows += _training_scenes(cfg, models, dataset_dir, show_progress)[1]
    rows += generate_composite_stages(cfg, backgrounds, models, dataset_dir, show_progress)[1]
    return write_table(dataset_dir / "tables", "frames", to_table(rows, FRAMES))


def composite_contact_sheet(
    scene_dirs: list[Path], out_path: str | Path, frames_per_scene: int = 2, max_bytes: int = 400_000
) -> Path:
    """A PNG of ``frames_per_scene`` frames per scene where the object is well in view
    (RGB | depth | masks, :func:`selfpose.sim.preview.frame_tile`), shrunk and its colours
    quantised until the file is under ``max_bytes``. Returns ``out_path``."""
    from selfpose.io.bop import read_scene_gt_info
    from selfpose.io.files import atomic_write_bytes
    from selfpose.sim.preview import frame_tile

    rows = []
    for sd in scene_dirs:
        info = read_scene_gt_info(Path(sd) / "scene_gt_info.json")
        good = [f for f, v in info.items() if v and max(i.visib_fract for i in v) > 0.5] or list(info)
        pick = [good[int((k + 0.5) / frames_per_scene * len(good))] for k in range(frames_per_scene)]
        rows += [frame_tile(sd, f) for f in dict.fromkeys(pick)]
    width = max(r.shape[1] for r in rows)
    sheet = np.concatenate([np.pad(r, ((0, 2), (0, width - r.shape[1]), (0, 0)), constant_values=255) for r in rows])
    scale, levels = 1.0, 64
    while True:
        img = sheet if scale == 1.0 else cv2.resize(sheet, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
        q = (img // (256 // levels)) * (256 // levels) + (128 // levels)
        ok, buf = cv2.imencode(".png", cv2.cvtColor(q.astype(np.uint8), cv2.COLOR_RGB2BGR),
                               [cv2.IMWRITE_PNG_COMPRESSION, 9])
        if not ok:
            raise OSError(f"could not encode {out_path}")
        if len(buf) <= max_bytes or scale < 0.3:
            return atomic_write_bytes(out_path, buf.tobytes())
        if levels > 16:
            levels //= 2
        else:
            scale *= 0.85
