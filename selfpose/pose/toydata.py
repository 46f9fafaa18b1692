"""Small ray-cast RGB-D data for the learned models' tests and smoke runs.

A coloured composite box object (a robot-like body, deck and wheels, asymmetric) on a
floor, seen by random cameras around it, rendered with :class:`selfpose.render.SceneRenderer`
and shaded by ``ambient + max(0, n . light)`` times the face colour. Frames can be held in
memory (:func:`render_toy_frames`) or written as a BOP dataset (:func:`write_toy_dataset`)
in the layout of docs/architecture.md §3 (models/, scenes/<scene_id>/ with GT, masks, gt_info).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from selfpose.geometry import invert_transform, look_at, make_transform, transform_points
from selfpose.io import bop
from selfpose.io.models import ObjectModel, mesh_diameter, save_model, vertex_normals
from selfpose.pose.data import Frame, Instance
from selfpose.render import SceneRenderer, mask_bbox

_BOX_FACES = np.array(
    [[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4],
     [1, 2, 6], [1, 6, 5], [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7]], dtype=np.int32,
)


def box_mesh(centre: NDArray, size: NDArray) -> tuple[NDArray[np.float64], NDArray[np.int32]]:
    """Axis-aligned box (8 vertices, 12 outward triangles), metres."""
    c, h = np.asarray(centre, float), np.asarray(size, float) / 2
    s = np.array([[-1, -1, -1], [1, -1, -1], [1, 1, -1], [-1, 1, -1],
                  [-1, -1, 1], [1, -1, 1], [1, 1, 1], [-1, 1, 1]], float)
    return c + s * h, _BOX_FACES.copy()


def toy_object_model(obj_id: int = 1, scale: float = 1.0) -> ObjectModel:
    """An asymmetric robot-like composite of boxes (about 0.5 x 0.4 x 0.25 m at scale 1).

    Per-face-unique vertices so each part keeps its colour; origin at the body centre."""
    parts = [  # centre, size, colour
        ((0.0, 0.0, 0.0), (0.44, 0.32, 0.14), (0.85, 0.15, 0.1)),
        ((0.08, 0.0, 0.10), (0.18, 0.24, 0.06), (0.1, 0.25, 0.85)),
        ((-0.15, 0.08, 0.09), (0.06, 0.06, 0.04), (0.95, 0.85, 0.1)),
        ((0.15, 0.19, -0.05), (0.12, 0.06, 0.12), (0.12, 0.12, 0.12)),
        ((0.15, -0.19, -0.05), (0.12, 0.06, 0.12), (0.12, 0.12, 0.12)),
        ((-0.15, 0.19, -0.05), (0.12, 0.06, 0.12), (0.12, 0.12, 0.12)),
        ((-0.15, -0.19, -0.05), (0.12, 0.06, 0.12), (0.12, 0.12, 0.12)),
    ]
    verts, faces, cols = [], [], []
    for c, s, col in parts:
        v, f = box_mesh(np.asarray(c) * scale, np.asarray(s) * scale)
        tri = v[f].reshape(-1, 3)
        faces.append(np.arange(len(tri), dtype=np.int32).reshape(-1, 3) + sum(len(x) for x in verts))
        verts.append(tri)
        cols.append(np.tile(col, (len(tri), 1)))
    V, F, C = np.concatenate(verts), np.concatenate(faces), np.concatenate(cols)
    return ObjectModel(obj_id, V, F, C, vertex_normals(V, F), mesh_diameter(V))


def default_K(width: int, height: int, f_scale: float = 0.7875) -> NDArray[np.float64]:
    """Pinhole K with fx = fy = f_scale * width and the principal point at the image centre."""
    f = f_scale * width
    return np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]], float)


def render_toy_frames(
    n: int,
    seed: int = 0,
    width: int = 160,
    height: int = 144,
    model: ObjectModel | None = None,
    distance_m: tuple[float, float] = (0.8, 1.6),
    light: float = 1.0,
    depth_noise_m: float = 0.001,
) -> tuple[list[Frame], ObjectModel]:
    """``n`` frames of the toy object on a grey floor from random cameras (seeded).

    The object sits on the floor at a random yaw and position in each frame; the
    camera looks at it from a random azimuth, elevation 20-60 deg and distance."""
    rng = np.random.default_rng(seed)
    model = model or toy_object_model()
    K = default_K(width, height)
    floor_v = np.array([[-5, -5, 0], [5, -5, 0], [5, 5, 0], [-5, 5, 0]], float)
    floor_f = np.array([[0, 1, 2], [0, 2, 3]], np.int32)
    z0 = -model.vertices[:, 2].min()
    face_col = model.colors[model.faces[:, 0]]
    frames = []
    for i in range(n):
        yaw = rng.uniform(-np.pi, np.pi)
        Rz = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
        T_world_obj = make_transform(Rz, [rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3), z0])
        az, el = rng.uniform(-np.pi, np.pi), np.deg2rad(rng.uniform(20, 60))
        d = rng.uniform(*distance_m)
        target = T_world_obj[:3, 3] + rng.normal(0, 0.04, 3)
        eye = target + d * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        T_world_cam = look_at(eye, target)
        r = SceneRenderer()
        r.add_mesh(transform_points(T_world_obj, model.vertices), model.faces)
        r.add_mesh(floor_v, floor_f)
        res = r.render(K, width, height, T_world_cam)
        obj = res.geometry == 0
        light_dir = np.array([0.3, 0.2, 1.0]) / np.linalg.norm([0.3, 0.2, 1.0])
        shade = 0.3 + light * np.clip(np.abs(res.normal_world @ light_dir), 0, 1)
        col = np.full((height, width, 3), 0.55)
        col[obj] = face_col[res.primitive[obj]]
        rgb = np.clip(col * shade[..., None] + rng.normal(0, 0.01, col.shape), 0, 1)
        depth = res.depth + rng.normal(0, depth_noise_m, res.depth.shape).astype(np.float32) * (res.depth > 0)
        T_cam_obj = invert_transform(T_world_cam) @ T_world_obj
        frames.append(
            Frame(
                rgb=(rgb * 255).astype(np.uint8), depth_m=depth.astype(np.float32), K=K,
                instances=[Instance(model.obj_id, T_cam_obj, obj, mask_bbox(obj))],
                scene_id="toy", frame_id=i, T_world_cam=T_world_cam,
            )
        )
    return frames, model


def write_toy_dataset(
    root: str | Path, scenes: dict[str, int], seed: int = 0, width: int = 160, height: int = 144
) -> ObjectModel:
    """Write a BOP dataset ``root/models`` + ``root/scenes/<id>/`` with ``scenes[id]`` frames each."""
    root = Path(root)
    model = toy_object_model()
    save_model(root / "models", model)
    for k, (sid, n) in enumerate(sorted(scenes.items())):
        frames, _ = render_toy_frames(n, seed + 1000 * k, width, height, model)
        write_frames_as_bop(root / "scenes" / sid, frames, depth_scale_m=0.0001)
    return model


def write_frames_as_bop(scene_dir: Path, frames: list[Frame], depth_scale_m: float) -> None:
    """Write frames (with GT) as one BOP scene, masks being the visible masks."""
    cams, gt, info = {}, {}, {}
    for f in frames:
        bop.write_rgb(scene_dir, f.frame_id, f.rgb)
        bop.write_depth(scene_dir, f.frame_id, f.depth_m, depth_scale_m)
        cams[f.frame_id] = bop.FrameCamera(f.K, depth_scale_m, f.T_world_cam)
        gt[f.frame_id] = [bop.GtInstance(i.obj_id, i.T_cam_obj) for i in f.instances]
        info[f.frame_id] = []
        for g, inst in enumerate(f.instances):
            bop.write_mask(scene_dir, f.frame_id, g, inst.mask_visib, visib=False)
            bop.write_mask(scene_dir, f.frame_id, g, inst.mask_visib, visib=True)
            n_vis = int(inst.mask_visib.sum())
            valid = int((inst.mask_visib & (f.depth_m > 0)).sum())
            box = mask_bbox(inst.mask_visib)
            info[f.frame_id].append(bop.GtInfo(box, box, n_vis, valid, n_vis, 1.0 if n_vis else 0.0))
    bop.write_scene_camera(scene_dir, cams)
    bop.write_scene_gt(scene_dir / "scene_gt.json", gt)
    bop.write_scene_gt_info(scene_dir / "scene_gt_info.json", info)
