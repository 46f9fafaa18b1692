"""Small synthetic captured scenes for the annotation tests and benchmark (not a test module).

A composite, asymmetric object (a box with a block on top and a post) stands on a floor
with two distractor boxes; a camera orbits it (look-at with jitter), renders depth and RGB
with :class:`selfpose.render.SceneRenderer`, adds Gaussian depth noise (sigma grows with
z^2), and the scene is written in BOP format with scene_gt / scene_gt_info / device camera
poses (optionally drifting) / groundtruth_camera_poses.json.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import open3d as o3d

from selfpose.geometry import (
    axis_angle_to_matrix,
    invert_transform,
    look_at,
    make_transform,
    perturb_pose,
)
from selfpose.io import bop
from selfpose.io.files import atomic_write_json
from selfpose.io.models import ObjectModel, mesh_diameter, save_model, vertex_normals
from selfpose.render import SceneRenderer, mask_bbox


def _box(size, center) -> o3d.geometry.TriangleMesh:
    m = o3d.geometry.TriangleMesh.create_box(*size)
    m.translate(np.asarray(center) - np.asarray(size) / 2.0)
    return m


def composite_model(obj_id: int = 1, scale: float = 1.0) -> ObjectModel:
    """An asymmetric robot-like object, about 0.5 x 0.4 x 0.3 m at scale 1, origin at the
    centre of its base, z up."""
    parts = [
        _box((0.5, 0.4, 0.18), (0.0, 0.0, 0.09)),
        _box((0.2, 0.25, 0.08), (0.1, 0.02, 0.22)),
        _box((0.04, 0.04, 0.12), (-0.19, 0.14, 0.24)),
        _box((0.12, 0.06, 0.06), (-0.29, -0.1, 0.05)),
    ]
    mesh = parts[0]
    for p in parts[1:]:
        mesh += p
    mesh = mesh.subdivide_midpoint(1)
    v = np.asarray(mesh.vertices) * scale
    f = np.asarray(mesh.triangles, dtype=np.int32)
    colors = np.tile([0.8, 0.5, 0.2], (len(v), 1))
    return ObjectModel(obj_id, v, f, colors, vertex_normals(v, f), mesh_diameter(v))


@dataclass
class SyntheticScene:
    scene_dir: Path
    models_dir: Path
    init_poses: Path
    T_world_obj: np.ndarray
    cams: list[np.ndarray]


def make_scene(
    root: str | Path,
    n_frames: int = 24,
    width: int = 160,
    height: int = 144,
    f: float = 130.0,
    seed: int = 0,
    noise_sigma_m: float = 0.001,
    device_drift_m: float = 0.0,
    device_drift_deg: float = 0.0,
    init_rot_deg: float = 15.0,
    init_trans_m: float = 0.02,
    arc_deg: float = 300.0,
    radius_m: float = 1.2,
    scene_name: str = "synth",
) -> SyntheticScene:
    """Write a BOP scene ``root/scenes/<scene_name>`` and models ``root/models``; return paths."""
    rng = np.random.default_rng(seed)
    root = Path(root)
    models_dir, scene_dir = root / "models", root / "scenes" / scene_name
    model = composite_model()
    save_model(models_dir, model)
    T_world_obj = make_transform(axis_angle_to_matrix([0, 0, 0.4]), [0.05, -0.03, 0.0])
    r = SceneRenderer()
    floor_v = np.array([[-3, -3, 0], [3, -3, 0], [3, 3, 0], [-3, 3, 0]], float)
    r.add_mesh(floor_v, [[0, 1, 2], [0, 2, 3]])
    r.add_posed_mesh(model.vertices, model.faces, T_world_obj)
    for c, s in (((0.9, 0.5, 0.2), (0.3, 0.3, 0.4)), ((-0.7, -0.8, 0.15), (0.4, 0.2, 0.3))):
        b = _box(s, c)
        r.add_mesh(np.asarray(b.vertices), np.asarray(b.triangles))
    obj_only = SceneRenderer()
    obj_only.add_posed_mesh(model.vertices, model.faces, T_world_obj)
    K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]])
    scale_m = 0.0001
    cams_json: dict[int, bop.FrameCamera] = {}
    gt, info, gt_cams = {}, {}, {}
    T_drift = np.eye(4)
    cams = []
    palette = np.array([[120, 120, 110], [200, 120, 50], [60, 90, 200], [70, 160, 80]], float)
    for i in range(n_frames):
        a = np.deg2rad(arc_deg) * i / max(n_frames - 1, 1)
        rad = radius_m * (1 + 0.08 * np.sin(3 * a))
        eye = [rad * np.cos(a), rad * np.sin(a), 0.8 + 0.1 * np.sin(2 * a) + rng.normal(0, 0.005)]
        target = rng.normal(0, 0.03, 3) + [0, 0, 0.12]
        T_wc = look_at(eye, target)
        cams.append(T_wc)
        res = r.render(K, width, height, T_wc)
        depth = res.depth.copy()
        hit = depth > 0
        depth[hit] += rng.normal(0, 1, hit.sum()) * noise_sigma_m * depth[hit] ** 2
        shade = np.abs(np.einsum("hwc,c->hw", res.normal_world, T_wc[:3, 2]))
        rgb = palette[np.clip(res.geometry + 1, 0, 3)] * (0.4 + 0.6 * shade[..., None])
        rgb = np.clip(rgb + rng.normal(0, 3, rgb.shape), 0, 255).astype(np.uint8)
        bop.write_rgb(scene_dir, i, rgb)
        bop.write_depth(scene_dir, i, depth, scale_m)
        if device_drift_m or device_drift_deg:
            dR = axis_angle_to_matrix(rng.normal(0, 1, 3) * np.deg2rad(device_drift_deg))
            T_drift = T_drift @ make_transform(dR, rng.normal(0, 1, 3) * device_drift_m)
        cams_json[i] = bop.FrameCamera(K, scale_m, T_drift @ T_wc)
        gt_cams[str(i)] = {"T_world_cam": [float(v) for v in T_wc.reshape(16)]}
        T_co = invert_transform(T_wc) @ T_world_obj
        gt[i] = [bop.GtInstance(1, T_co)]
        full = obj_only.render(K, width, height, T_wc).depth > 0
        visib = res.mask(1)
        info[i] = [bop.GtInfo(mask_bbox(full), mask_bbox(visib), int(full.sum()),
                              int((full & hit).sum()), int(visib.sum()),
                              float(visib.sum() / max(full.sum(), 1)))]
        bop.write_mask(scene_dir, i, 0, full, visib=False)
        bop.write_mask(scene_dir, i, 0, visib, visib=True)
    bop.write_scene_camera(scene_dir, cams_json)
    bop.write_scene_gt(scene_dir / "scene_gt.json", gt)
    bop.write_scene_gt_info(scene_dir / "scene_gt_info.json", info)
    atomic_write_json(scene_dir / "groundtruth_camera_poses.json", gt_cams)
    init = {fid: [bop.GtInstance(1, perturb_pose(g[0].T_cam_obj, rng, init_rot_deg, init_trans_m))]
            for fid, g in gt.items()}
    init_path = root / f"{scene_name}_init_poses.json"
    bop.write_scene_gt(init_path, init)
    return SyntheticScene(scene_dir, models_dir, init_path, T_world_obj, cams)
