"""Synthetic scenes with symmetric objects and several objects per frame, for the annotation
tests (not a test module).

:func:`can_model` is a plain closed cylinder (a can) whose ``models_info.json`` entry lists
its symmetries: continuous about its axis and the upside-down flip. :func:`make_multi_scene`
renders any set of posed objects on a floor from a list of cameras (depth with Gaussian
noise, shaded RGB), and writes a BOP scene with ground truth per instance, device camera
poses (the true ones) and initial poses perturbed by a few degrees and centimetres, where
chosen views' initial poses are also turned by one of the object's symmetries.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import open3d as o3d

from selfpose.geometry import invert_transform, make_transform, perturb_pose
from selfpose.io import bop
from selfpose.io.models import ObjectModel, mesh_diameter, save_model, vertex_normals
from selfpose.render import SceneRenderer, mask_bbox


def can_model(obj_id: int, radius_m: float = 0.17, height_m: float = 0.34) -> ObjectModel:
    """A closed cylinder, base centre at the origin, axis +z (metres), with its symmetries:
    continuous about z through (0, 0, h/2) and the 180 deg flip about x through that point."""
    mesh = o3d.geometry.TriangleMesh.create_cylinder(radius_m, height_m, resolution=48, split=6)
    v = np.asarray(mesh.vertices) + [0.0, 0.0, height_m / 2]
    f = np.asarray(mesh.triangles, dtype=np.int32)
    centre = [0.0, 0.0, height_m / 2]
    flip = make_transform(np.diag([1.0, -1.0, -1.0]), [0.0, 0.0, height_m])
    return ObjectModel(obj_id, v, f, np.tile([0.3, 0.5, 0.8], (len(v), 1)), vertex_normals(v, f), mesh_diameter(v),
                       symmetries_discrete=[flip], symmetries_continuous=[{"axis": [0.0, 0.0, 1.0], "offset": centre}])


@dataclass
class Placed:
    """One object instance of a scene: its model and ``T_world_obj`` (4, 4, metres)."""

    model: ObjectModel
    T_world_obj: np.ndarray


@dataclass
class MultiScene:
    scene_dir: Path
    models_dir: Path
    init_poses: Path
    objects: list[Placed]
    cams: list[np.ndarray]
    info: dict[int, list[bop.GtInfo]]


def make_multi_scene(
    root: str | Path,
    objects: Sequence[Placed],
    cams: Sequence[np.ndarray],
    width: int = 160,
    height: int = 144,
    f: float = 130.0,
    seed: int = 0,
    noise_sigma_m: float = 0.001,
    init_rot_deg: float = 5.0,
    init_trans_m: float = 0.01,
    turn: Callable[[int, int], np.ndarray | None] | None = None,
    scene_name: str = "multi",
) -> MultiScene:
    """Write ``root/scenes/<scene_name>`` and ``root/models`` (BOP). ``turn(frame_id, k)``
    gives a (4, 4) symmetry applied (``T_cam_obj @ S``) to instance k's initial pose in that
    frame, or None. Ground truth and initial poses list every instance in every frame, in
    ``objects`` order; scene_gt_info as BOP's: boxes and masks inside the image,
    ``px_count_all`` and ``visib_fract`` over the whole silhouette (a canvas three times the
    image), so an object partly out of view has a small ``visib_fract``."""
    rng = np.random.default_rng(seed)
    root = Path(root)
    models_dir, scene_dir = root / "models", root / "scenes" / scene_name
    for m in {p.model.obj_id: p.model for p in objects}.values():
        save_model(models_dir, m)
    r = SceneRenderer()
    floor_v = np.array([[-3, -3, 0], [3, -3, 0], [3, 3, 0], [-3, 3, 0]], float)
    r.add_mesh(floor_v, [[0, 1, 2], [0, 2, 3]])
    alone = []
    for p in objects:
        r.add_posed_mesh(p.model.vertices, p.model.faces, p.T_world_obj)
        one = SceneRenderer()
        one.add_posed_mesh(p.model.vertices, p.model.faces, p.T_world_obj)
        alone.append(one)
    K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]])
    K_large = K + [[0, 0, width], [0, 0, height], [0, 0, 0]]
    scale_m = 0.0001
    palette = np.array([[120, 120, 110]] + [[200 - 40 * k, 120, 50 + 50 * k] for k in range(len(objects))], float)
    cams_json, gt, info, init = {}, {}, {}, {}
    for i, T_wc in enumerate(cams):
        res = r.render(K, width, height, T_wc)
        depth = res.depth.copy()
        hit = depth > 0
        depth[hit] += rng.normal(0, 1, hit.sum()) * noise_sigma_m * depth[hit] ** 2
        shade = np.abs(np.einsum("hwc,c->hw", res.normal_world, T_wc[:3, 2]))
        rgb = palette[np.clip(res.geometry + 1, 0, len(palette) - 1)] * (0.4 + 0.6 * shade[..., None])
        bop.write_rgb(scene_dir, i, np.clip(rgb + rng.normal(0, 3, rgb.shape), 0, 255).astype(np.uint8))
        bop.write_depth(scene_dir, i, depth, scale_m)
        cams_json[i] = bop.FrameCamera(K, scale_m, T_wc)
        gt[i], info[i], init[i] = [], [], []
        for k, p in enumerate(objects):
            T_co = invert_transform(T_wc) @ p.T_world_obj
            large = alone[k].render(K_large, 3 * width, 3 * height, T_wc).depth > 0  # BOP's canvas
            full = large[height:2 * height, width:2 * width]
            visib = res.mask(k + 1)
            gt[i].append(bop.GtInstance(p.model.obj_id, T_co))
            info[i].append(bop.GtInfo(mask_bbox(full), mask_bbox(visib), int(large.sum()), int((full & hit).sum()),
                                      int(visib.sum()), float(visib.sum() / max(large.sum(), 1))))
            bop.write_mask(scene_dir, i, k, full, visib=False)
            bop.write_mask(scene_dir, i, k, visib, visib=True)
            T0 = perturb_pose(T_co, rng, init_rot_deg, init_trans_m)
            S = turn(i, k) if turn is not None else None
            init[i].append(bop.GtInstance(p.model.obj_id, T0 if S is None else T0 @ S))
    bop.write_scene_camera(scene_dir, cams_json)
    bop.write_scene_gt(scene_dir / "scene_gt.json", gt)
    bop.write_scene_gt_info(scene_dir / "scene_gt_info.json", info)
    init_path = root / f"{scene_name}_init_poses.json"
    bop.write_scene_gt(init_path, init)
    return MultiScene(scene_dir, models_dir, init_path, list(objects), list(cams), info)
