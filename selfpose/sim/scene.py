"""Scene generation: physics drops, a room, cameras, rendering, noise, BOP writing.

A *world* is one static scene: labelled target models and unlabelled distractors resting
where MuJoCo dropped them, inside a textured room (floor at z = 0, walls), lit by one
directional key light. It is ray-cast once per view; the target-alone silhouette (BOP
``mask``) is ray-cast only inside the target's projected box.

Dataset layout written (BOP scenes, docs/architecture.md §3): ``DATASET/models/``,
``DATASET/scenes/<scene_id>/`` (BOP scene; ``groundtruth_camera_poses.json`` for stages)
and ``DATASET/tables/frames/<version>.parquet`` (absolute image paths).
"""

from __future__ import annotations

import shutil
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
from numpy.typing import NDArray

from selfpose.camera import camera_rays, depth_to_png
from selfpose.config import AppearanceConfig, NoiseConfig, SelfposeConfig, StageConfig
from selfpose.errors import InputError
from selfpose.geometry import invert_transform, transform_points, transform_to_list
from selfpose.io.bop import (
    FrameCamera,
    GtInfo,
    GtInstance,
    depth_path,
    mask_path,
    rgb_path,
    write_scene_camera,
    write_scene_gt,
    write_scene_gt_info,
)
from selfpose.io.files import atomic_write_bytes, atomic_write_json
from selfpose.io.models import ObjectModel, load_models, load_models_info, model_path
from selfpose.io.schemas import FRAMES
from selfpose.io.store import TableRef, to_table, write_table
from selfpose.render import RenderResult, SceneRenderer, box_intrinsics, canvas_box, mask_bbox
from selfpose.sim.noise import apply_depth_noise
from selfpose.sim.physics import drop_objects
from selfpose.sim.robot import make_distractor
from selfpose.sim.shading import (
    TEXTURE_FLOOR,
    TEXTURE_WALL,
    ShadingScene,
    Texture,
    adjust_colors,
    shade,
)
from selfpose.sim.sizing import resolve_stage, resolve_train, stage_radius_m, train_distance_m
from selfpose.sim.trajectory import device_poses, head_mounted_trajectory, random_training_cameras

SHIPPED_MODELS_DIR = Path(__file__).resolve().parents[2] / "data" / "models"
WALL_HEIGHT_M = 2.8


@dataclass
class World:
    """A static simulated scene. ``targets``: labelled (model, ``T_world_obj``) pairs, which
    are meshes 0..len(targets)-1 of ``renderer``; distractors and the room follow."""

    targets: list[tuple[ObjectModel, NDArray[np.float64]]]
    distractors: list[tuple[ObjectModel, NDArray[np.float64]]]
    renderer: SceneRenderer
    shading: ShadingScene
    light_dir_world: NDArray[np.float64]
    appearance: AppearanceConfig
    target_scenes: list[o3d.t.geometry.RaycastingScene] = field(default_factory=list)
    target_vertices_world: list[NDArray[np.float64]] = field(default_factory=list)


@dataclass
class FrameRender:
    """One rendered view: (H, W, 3) uint8 rgb, (H, W) float32 clean and noisy depth (m),
    per target (H, W) bool ``masks`` (silhouette alone) and ``masks_visib``, and the
    labels ``gt`` (T_cam_obj) and ``gt_info``."""

    rgb: NDArray[np.uint8]
    depth_clean: NDArray[np.float32]
    depth: NDArray[np.float32]
    masks: list[NDArray[np.bool_]]
    masks_visib: list[NDArray[np.bool_]]
    gt: list[GtInstance]
    gt_info: list[GtInfo]
    result: RenderResult


def _quad(corners: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.int32]]:
    return corners, np.array([[0, 1, 2], [0, 2, 3]], dtype=np.int32)


def room_meshes(centre_xy: NDArray[np.float64], half_m: float) -> list[tuple[NDArray[np.float64], NDArray[np.int32]]]:
    """Floor (z = 0) and four walls of a square room, (vertices world m, faces) each."""
    cx, cy = centre_xy
    a, h = half_m, WALL_HEIGHT_M
    c = [(cx - a, cy - a), (cx + a, cy - a), (cx + a, cy + a), (cx - a, cy + a)]
    floor = _quad(np.array([[x, y, 0.0] for x, y in c]))
    walls = []
    for i in range(4):
        (x0, y0), (x1, y1) = c[i], c[(i + 1) % 4]
        walls.append(_quad(np.array([[x0, y0, 0.0], [x1, y1, 0.0], [x1, y1, h], [x0, y0, h]])))
    return [floor, *walls]


def build_world(
    targets: list[ObjectModel],
    target_poses: list[NDArray[np.float64]],
    distractors: list[ObjectModel],
    distractor_poses: list[NDArray[np.float64]],
    rng: np.random.Generator,
    appearance: AppearanceConfig,
    room_half_m: float,
) -> World:
    """Place posed models in a random textured room with a random key light (elevation
    35-75 deg). Target colours get the appearance's hue shift and saturation."""
    renderer = SceneRenderer()
    meshes: list[tuple[NDArray[np.int32], NDArray[np.float64]]] = []
    tv_world = []
    for m, T in zip(targets, target_poses, strict=True):
        renderer.add_posed_mesh(m.vertices, m.faces, T)
        meshes.append((m.faces, adjust_colors(m.colors, appearance.hue_shift_deg, appearance.saturation)))
        tv_world.append(transform_points(T, m.vertices))
    for m, T in zip(distractors, distractor_poses, strict=True):
        renderer.add_posed_mesh(m.vertices, m.faces, T)
        meshes.append((m.faces, m.colors))
    centre = np.asarray(target_poses[0][:2, 3]) if target_poses else np.zeros(2)
    textures: dict[int, Texture] = {}
    floor_tex = Texture.random(rng, TEXTURE_FLOOR)
    wall_tex = Texture.random(rng, TEXTURE_WALL)
    for k, (v, f) in enumerate(room_meshes(centre, room_half_m)):
        idx = renderer.add_mesh(v, f)
        textures[idx] = floor_tex if k == 0 else wall_tex
        meshes.append((f, np.zeros((len(v), 3))))
    el, az = np.deg2rad(rng.uniform(35, 75)), rng.uniform(0, 2 * np.pi)
    light = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    scenes = []
    for v, m in zip(tv_world, targets, strict=True):
        s = o3d.t.geometry.RaycastingScene()
        s.add_triangles(o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(m.faces.astype(np.uint32)))
        scenes.append(s)
    return World(
        targets=list(zip(targets, target_poses, strict=True)),
        distractors=list(zip(distractors, distractor_poses, strict=True)),
        renderer=renderer,
        shading=ShadingScene.build(meshes, textures),
        light_dir_world=light,
        appearance=appearance,
        target_scenes=scenes,
        target_vertices_world=tv_world,
    )


def _silhouette_px_outside(
    world: World, j: int, K: NDArray[np.float64], width: int, height: int, T_world_cam: NDArray[np.float64]
) -> int:
    """Pixels of target j's silhouette on BOP's canvas of three times the image when its
    projection reaches outside the image (BOP's ``px_count_all``), else 0."""
    pc = transform_points(invert_transform(T_world_cam), world.target_vertices_world[j])
    box = canvas_box(pc, K, width, height)
    if box is None:
        return 0
    return int(_silhouette(world, j, camera_rays(box_intrinsics(K, box), box[2] - box[0], box[3] - box[1]),
                           box_intrinsics(K, box), T_world_cam).sum())


def _silhouette(
    world: World, j: int, rays_cam: NDArray[np.float64], K: NDArray[np.float64], T_world_cam: NDArray[np.float64]
) -> NDArray[np.bool_]:
    """(H, W) bool silhouette of target j alone, ray-cast inside its projected box only."""
    h, w = rays_cam.shape[:2]
    pc = transform_points(invert_transform(T_world_cam), world.target_vertices_world[j])
    mask = np.zeros((h, w), dtype=bool)
    if np.all(pc[:, 2] > 1e-3):
        uv = pc[:, :2] / pc[:, 2:3] @ K[:2, :2].T + K[:2, 2]
        u0, v0 = np.maximum(np.floor(uv.min(0)).astype(int) - 1, 0)
        u1 = min(int(np.ceil(uv[:, 0].max())) + 2, w)
        v1 = min(int(np.ceil(uv[:, 1].max())) + 2, h)
        if u0 >= u1 or v0 >= v1:
            return mask
    else:
        u0, v0, u1, v1 = 0, 0, w, h
    d = rays_cam[v0:v1, u0:u1].reshape(-1, 3) @ T_world_cam[:3, :3].T
    rays = np.empty((len(d), 6), dtype=np.float32)
    rays[:, :3] = T_world_cam[:3, 3]
    rays[:, 3:] = d
    t = world.target_scenes[j].cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    mask[v0:v1, u0:u1] = np.isfinite(t).reshape(v1 - v0, u1 - u0)
    return mask


def render_frame(
    world: World,
    K: NDArray[np.float64],
    width: int,
    height: int,
    T_world_cam: NDArray[np.float64],
    noise: NoiseConfig,
    rng: np.random.Generator,
) -> FrameRender:
    """Render one view of ``world`` from ``T_world_cam`` (4, 4): RGB, clean and noisy depth,
    masks and labels of every target."""
    T_world_cam = np.asarray(T_world_cam, dtype=np.float64)
    res = world.renderer.render(K, width, height, T_world_cam)
    rgb, lum, cos_view = shade(res, world.shading, K, T_world_cam, world.appearance, world.light_dir_world, rng)
    depth = apply_depth_noise(res.depth, cos_view, lum, noise, rng)
    rays_cam = camera_rays(K, width, height)
    T_cam_world = invert_transform(T_world_cam)
    masks, visibs, gts, infos = [], [], [], []
    for j, (m, T_wo) in enumerate(world.targets):
        mask = _silhouette(world, j, rays_cam, K, T_world_cam)
        visib = res.geometry == j
        n_all, n_vis = max(int(mask.sum()), _silhouette_px_outside(world, j, K, width, height, T_world_cam)), \
            int(visib.sum())
        infos.append(
            GtInfo(
                bbox_obj=mask_bbox(mask),
                bbox_visib=mask_bbox(visib),
                px_count_all=n_all,
                px_count_valid=int((mask & (depth > 0)).sum()),
                px_count_visib=n_vis,
                visib_fract=n_vis / n_all if n_all else 0.0,
            )
        )
        gts.append(GtInstance(obj_id=m.obj_id, T_cam_obj=T_cam_world @ T_wo))
        masks.append(mask)
        visibs.append(visib)
    return FrameRender(rgb, res.depth, depth, masks, visibs, gts, infos, res)


def write_png_rle(path: Path, image_bgr_or_gray: NDArray) -> Path:
    """Atomic PNG write with zlib's RLE strategy: on noisy sensor images it is about 3x
    faster than the default filter search at level 1 and gives smaller files."""
    ok, buf = cv2.imencode(
        ".png", image_bgr_or_gray, [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE]
    )
    if not ok:
        raise OSError(f"could not encode PNG for {path}")
    return atomic_write_bytes(path, buf.tobytes())


class SceneWriter:
    """Renders and writes the frames of one BOP scene on a small thread pool (``workers``
    frames in flight; ray casting, numpy and PNG encoding release the GIL). Each frame has
    its own random stream seeded by (``seed``, frame id), so output does not depend on
    the thread schedule."""

    def __init__(self, scene_dir: Path, world: World, cfg: SelfposeConfig, seed: int) -> None:
        self.dir = Path(scene_dir)
        if (self.dir / "scene_camera.json").exists():  # a previous generation: replace it
            shutil.rmtree(self.dir)
        self.world, self.cfg, self.seed = world, cfg, seed
        self.K, self.width, self.height = camera_matrix(cfg)
        self.depth_scale_m = cfg.sim.camera.depth_scale_m
        self.pool = ThreadPoolExecutor(max_workers=cfg.sim.write_workers)
        self.futures: dict[int, Future] = {}
        self.cams: dict[int, FrameCamera] = {}
        self.gt_cam: dict[int, NDArray[np.float64]] = {}

    def _frame(self, fid: int, T_world_cam: NDArray[np.float64]) -> tuple[FrameRender, float]:
        rng = np.random.default_rng([self.seed, fid])
        fr = render_frame(self.world, self.K, self.width, self.height, T_world_cam, self.cfg.sim.noise, rng)
        write_png_rle(rgb_path(self.dir, fid), cv2.cvtColor(fr.rgb, cv2.COLOR_RGB2BGR))
        write_png_rle(depth_path(self.dir, fid), depth_to_png(fr.depth, self.depth_scale_m))
        for g, (m, mv) in enumerate(zip(fr.masks, fr.masks_visib, strict=True)):
            write_png_rle(mask_path(self.dir, fid, g, False), m.astype(np.uint8) * 255)
            write_png_rle(mask_path(self.dir, fid, g, True), mv.astype(np.uint8) * 255)
        return fr, float((fr.depth > 0).mean())

    def add(self, fid: int, T_world_cam: NDArray[np.float64], T_world_cam_written: NDArray[np.float64] | None,
            keep_gt_camera: bool) -> None:
        """Queue frame ``fid`` seen from ``T_world_cam`` (true pose); scene_camera.json gets
        ``T_world_cam_written`` (device pose, true pose or None); ``keep_gt_camera`` adds the
        true pose to groundtruth_camera_poses.json."""
        self.futures[fid] = self.pool.submit(self._frame, fid, T_world_cam)
        self.cams[fid] = FrameCamera(self.K, self.depth_scale_m, T_world_cam_written)
        if keep_gt_camera:
            self.gt_cam[fid] = T_world_cam

    def close(self, show_progress: bool = False) -> list[dict]:
        """Wait for the frames, write the JSON files; returns the frames-table rows."""
        gt: dict[int, list[GtInstance]] = {}
        info: dict[int, list[GtInfo]] = {}
        rows = []
        for fid in _progress(sorted(self.futures), self.dir.name, show_progress):
            fr, valid = self.futures[fid].result()
            gt[fid], info[fid] = fr.gt, fr.gt_info
            cam = self.cams[fid]
            rows.append(
                {
                    "scene_id": self.dir.name,
                    "frame_id": fid,
                    "rgb_path": str(rgb_path(self.dir, fid).resolve()),
                    "depth_path": str(depth_path(self.dir, fid).resolve()),
                    "width": self.width,
                    "height": self.height,
                    "cam_K": [float(x) for x in self.K.reshape(9)],
                    "depth_scale_m": self.depth_scale_m,
                    "T_world_cam": None if cam.T_world_cam is None else transform_to_list(cam.T_world_cam),
                    "valid_depth_fraction": valid,
                    "accepted": True,
                    "reject_reason": None,
                }
            )
        self.pool.shutdown()
        write_scene_camera(self.dir, self.cams)
        write_scene_gt(self.dir / "scene_gt.json", gt)
        write_scene_gt_info(self.dir / "scene_gt_info.json", info)
        if self.gt_cam:
            atomic_write_json(
                self.dir / "groundtruth_camera_poses.json",
                {str(k): {"T_world_cam": transform_to_list(T)} for k, T in sorted(self.gt_cam.items())},
            )
        return rows


def camera_matrix(cfg: SelfposeConfig) -> tuple[NDArray[np.float64], int, int]:
    """K (3, 3), width, height of the simulated sensor."""
    c = cfg.sim.camera
    cx = (c.width - 1) / 2 if c.cx is None else c.cx
    cy = (c.height - 1) / 2 if c.cy is None else c.cy
    return np.array([[c.fx, 0, cx], [0, c.fy, cy], [0, 0, 1]], dtype=np.float64), c.width, c.height


def _progress(items: list, label: str, show: bool):
    if not show:
        return items
    from rich.progress import track

    return track(items, description=label, transient=True)


def _drop_world(
    models: list[ObjectModel],
    n_distractors: int,
    rng: np.random.Generator,
    steps: int,
    appearance: AppearanceConfig,
    upright_probability: float,
    room_half_m: float,
    distractor_scale: float = 1.0,
) -> World:
    distractors = [make_distractor(rng, distractor_scale) for _ in range(n_distractors)]
    upright = [upright_probability >= 1 or bool(rng.random() < upright_probability) for _ in models] + [False] * n_distractors
    poses = drop_objects([m.vertices for m in models] + [d.vertices for d in distractors], rng, steps, upright)
    n = len(models)
    return build_world(models, poses[:n], distractors, poses[n:], rng, appearance, room_half_m)


def _scene_models(models_dir: Path) -> list[ObjectModel]:
    models = list(load_models(models_dir).values())
    if not models:
        raise InputError(models_dir / "models_info.json", "no models listed")
    return models


def _training_scenes(
    cfg: SelfposeConfig, models_dir: Path, dataset_dir: Path, show_progress: bool
) -> tuple[list[Path], list[dict]]:
    models = _scene_models(models_dir)
    diameter = max(m.diameter_m for m in models)
    tc = resolve_train(cfg.sim.train, diameter)
    paths, rows = [], []
    for i in range(tc.n_scenes):
        rng = np.random.default_rng([tc.seed, i])
        app = tc.appearance.model_copy(update={"light_intensity": float(rng.uniform(*tc.light_intensity))})
        n_d = int(rng.integers(tc.n_distractors[0], tc.n_distractors[1] + 1))
        half = max(3.0, train_distance_m(tc, diameter)[1] + 0.8)
        world = _drop_world(models, n_d, rng, cfg.sim.physics_steps, app, tc.upright_probability,
                            float(rng.uniform(half, half + 1.0)), tc.distractor_scale or 1.0)
        centre = world.targets[0][1][:3, 3]
        cams = random_training_cameras(tc, rng, centre, tc.frames_per_scene, diameter_m=diameter)
        scene_dir = dataset_dir / "scenes" / f"sim_{i:04d}"
        writer = SceneWriter(scene_dir, world, cfg, int(rng.integers(2**31)))
        for fid, T in enumerate(cams):
            writer.add(fid, T, T, keep_gt_camera=False)
        rows += writer.close(show_progress)
        paths.append(scene_dir)
    return paths, rows


def _stage_scene(
    cfg: SelfposeConfig, stage: StageConfig, models_dir: Path, dataset_dir: Path, show_progress: bool
) -> tuple[Path, list[dict]]:
    models = _scene_models(models_dir)
    diameter = max(m.diameter_m for m in models)
    stage = resolve_stage(stage, diameter, cfg.sim.noise)
    rng = np.random.default_rng([stage.seed, 77])
    half = max(3.0, stage_radius_m(stage, diameter)[1] + 1.0)
    world = _drop_world(models, stage.n_distractors, rng, cfg.sim.physics_steps, stage.appearance, 1.0, half,
                        stage.distractor_scale or 1.0)
    centre = np.mean([T[:3, 3] for _, T in world.targets], axis=0)
    gt_cams = head_mounted_trajectory(stage, centre, diameter_m=diameter)
    dev = device_poses(gt_cams, stage.device_drift_m_per_frame, stage.device_drift_deg_per_frame, stage.seed + 1)
    dropped = dropped_frames(stage)
    scene_dir = dataset_dir / "scenes" / stage.name
    writer = SceneWriter(scene_dir, world, cfg, int(rng.integers(2**31)))
    for fid, (T, T_dev) in enumerate(zip(gt_cams, dev, strict=True)):
        if fid not in dropped:
            writer.add(fid, T, T_dev, keep_gt_camera=True)
    return scene_dir, writer.close(show_progress)


def dropped_frames(stage: StageConfig) -> set[int]:
    """Frame ids a stage drops: round(``drop_fraction`` x ``n_frames``) of 1..n-1 drawn
    from a stream seeded by (seed, 2); the first frame is always kept."""
    n_drop = min(int(round(stage.drop_fraction * stage.n_frames)), stage.n_frames - 1)
    if n_drop <= 0:
        return set()
    rng = np.random.default_rng([stage.seed, 2])
    return {int(i) for i in rng.choice(np.arange(1, stage.n_frames), size=n_drop, replace=False)}


def generate_training_scenes(
    cfg: SelfposeConfig, models_dir: str | Path, dataset_dir: str | Path, show_progress: bool = False
) -> list[Path]:
    """Physics-simulated training scenes ``DATASET/scenes/sim_0000..`` (random drops of
    every model in ``models_dir`` plus distractors, random cameras, light and textures).
    scene_camera.json carries the exact camera poses. Returns the scene folders."""
    return _training_scenes(cfg, Path(models_dir), Path(dataset_dir), show_progress)[0]


def generate_stage(
    cfg: SelfposeConfig, stage: StageConfig, models_dir: str | Path, dataset_dir: str | Path, show_progress: bool = False
) -> Path:
    """One captured stage ``DATASET/scenes/<stage.name>``: the models standing still on the
    floor, a head-mounted-like walk of ``stage.n_frames`` frames (less those
    :func:`dropped_frames` leaves out: their ids are missing); walking radius, eye height
    and distractor sizes from the largest model's diameter unless the stage sets them
    (:mod:`selfpose.sim.sizing`); device poses (with drift) in scene_camera.json, true ones
    in groundtruth_camera_poses.json. Returns the folder."""
    return _stage_scene(cfg, stage, Path(models_dir), Path(dataset_dir), show_progress)[0]


def install_models(dataset_dir: str | Path, models_dir: str | Path | None = None) -> Path:
    """Validate a BOP models folder (default: the shipped robot, ``data/models``) and copy
    its models_info.json and listed PLYs into ``DATASET/models``. Returns that folder."""
    src = Path(models_dir) if models_dir is not None else SHIPPED_MODELS_DIR
    if not src.is_dir():
        raise InputError(src, "models folder not found")
    load_models(src)  # raises InputError on a missing PLY, wrong units, bad info
    dst = Path(dataset_dir) / "models"
    if dst.resolve() != src.resolve():
        for oid in load_models_info(src):
            atomic_write_bytes(model_path(dst, oid), model_path(src, oid).read_bytes())
        atomic_write_bytes(dst / "models_info.json", (src / "models_info.json").read_bytes())
    return dst


def generate_dataset(
    cfg: SelfposeConfig,
    dataset_dir: str | Path,
    models_dir: str | Path | None = None,
    train: bool = True,
    stages: bool = True,
    show_progress: bool = False,
) -> TableRef:
    """The whole synthetic dataset: models, training scenes, all configured stages and the
    frames table (``DATASET/tables/frames``). Returns the frames table reference."""
    dataset_dir = Path(dataset_dir)
    models = install_models(dataset_dir, models_dir)
    rows: list[dict] = []
    if train:
        rows += _training_scenes(cfg, models, dataset_dir, show_progress)[1]
    if stages:
        for st in cfg.sim.stages:
            rows += _stage_scene(cfg, st, models, dataset_dir, show_progress)[1]
    return write_table(dataset_dir / "tables", "frames", to_table(rows, FRAMES))
