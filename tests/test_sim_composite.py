"""Captured stages composited into real RGB-D (selfpose.sim.composite, support_plane,
backgrounds): the pure pieces on constructed inputs, then one short stage on real 7-Scenes
frames, one on a TUM-layout copy of them and the refusal of a capture without poses
(skipped when ../shared/data is absent)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from conftest import SHARED_DATA

from selfpose.config import CompositeStageConfig, NoiseConfig, load_config
from selfpose.geometry import axis_angle_to_matrix, invert_transform, look_at, transform_points
from selfpose.sim.backgrounds import downscale_intrinsics, downscale_rgbd
from selfpose.sim.composite import ObjectLayer, composite_layer, estimate_light, occluded_by_real
from selfpose.sim.noise import axial_sigma
from selfpose.sim.support_plane import (
    Plane,
    fit_axial_base,
    free_positions,
    gravity_up,
    horizontal_planes,
    plane_depth_noise,
    segment_planes,
    upright_pose,
)

RAW_KITCHEN = SHARED_DATA / "7scenes_kitchen_raw_500_999"


def _angle_deg(a, b) -> float:
    return float(np.degrees(np.arccos(np.clip(np.dot(a, b) / np.linalg.norm(a) / np.linalg.norm(b), -1, 1))))


# ---------------------------------------------------------------- gravity and planes


def test_gravity_up_comes_from_the_cameras_level_x_axes() -> None:
    """Cameras looking 35 deg down at a table, walking around it without roll, in a world
    whose up is an arbitrary direction: up is recovered within 1 deg, while the mean -y axis
    (tilted by the pitch) is off by far more."""
    R_tilt = axis_angle_to_matrix([0.4, -0.9, 0.3])
    up_true = R_tilt @ np.array([0.0, 0.0, 1.0])
    poses = []
    for az in np.linspace(0, 1.2 * np.pi, 30):
        eye = np.array([1.5 * np.cos(az), 1.5 * np.sin(az), 1.05 + 0.75])
        T = look_at(eye, [0, 0, 0.75])
        T[:3] = R_tilt @ T[:3]
        poses.append(T)
    up = gravity_up(np.stack(poses))
    assert _angle_deg(up, up_true) < 1.0
    mean_minus_y = -np.stack(poses)[:, :3, 1].mean(0)
    assert _angle_deg(mean_minus_y, up_true) > 10.0


def _square(rng, centre, half, n, z_noise=0.002) -> np.ndarray:
    xy = rng.uniform(-1, 1, (n, 2)) * half + np.asarray(centre[:2])
    return np.column_stack([xy, np.full(n, centre[2]) + rng.normal(0, z_noise, n)])


def test_planes_are_patches_and_only_horizontal_ones_are_kept() -> None:
    """A floor, a table top, a second table at the same height 1 m away, and a wall: the
    horizontal patches are the floor and both tables as separate connected patches, normals
    up, offsets at their heights; the wall is dropped."""
    rng = np.random.default_rng(0)
    floor = _square(rng, (0, 0, 0.0), np.array([1.5, 1.5]), 6000)
    table = _square(rng, (0, 0, 0.75), np.array([0.5, 0.4]), 2500)
    table2 = _square(rng, (1.3, 0, 0.75), np.array([0.2, 0.2]), 700)
    floor = floor[~((np.abs(floor[:, 0]) < 0.5) & (np.abs(floor[:, 1]) < 0.4))]  # under the table: unseen
    wall = np.column_stack([np.full(3000, -1.5), rng.uniform(-1.5, 1.5, 3000), rng.uniform(0, 2.5, 3000)])
    up = np.array([0.0, 0.0, 1.0])
    planes = segment_planes(np.concatenate([floor, table, table2, wall]), up, 0.01, 6, 200, 0.08, seed=1)
    flat = horizontal_planes(planes, up, 10.0)
    heights = sorted(round(-p.offset, 2) for p in flat)
    assert heights == [0.0, 0.75, 0.75]
    assert all(p.normal @ up > 0.99 for p in flat)
    assert len(planes) == 4 and sum(p.tilt_deg(up) > 80 for p in planes) == 1  # the wall, not kept
    tables = sorted((p for p in flat if abs(p.offset + 0.75) < 0.01), key=lambda p: len(p.points))
    assert np.abs(tables[0].points[:, 0] - 1.3).max() < 0.25  # the small table is its own patch
    assert np.abs(tables[1].points[:, 0]).max() < 0.55


def test_free_positions_keep_the_footprint_on_the_patch_and_off_the_clutter() -> None:
    """A 1 x 1 m table with a mug (points 2-10 cm high) at (0.2, 0.1): every free position
    keeps a 0.2 x 0.2 m footprint on the table and away from the mug; positions exist."""
    rng = np.random.default_rng(1)
    table = _square(rng, (0, 0, 0.75), np.array([0.5, 0.5]), 8000, 0.0)
    mug = np.column_stack([rng.normal(0.2, 0.02, 300), rng.normal(0.1, 0.02, 300), 0.75 + rng.uniform(0.02, 0.1, 300)])
    plane = Plane(np.array([0.0, 0.0, 1.0]), -0.75, table)
    T_wp = plane.frame(np.array([0.0, 0.0, 1.0]))
    foot = np.array([[-0.1, -0.1], [0.1, -0.1], [0.1, 0.1], [-0.1, 0.1]])
    xy = free_positions(plane, T_wp, np.concatenate([table, mug]), foot, 0.15, 0.02, 0.015)
    w = transform_points(T_wp, np.column_stack([xy, np.zeros(len(xy))]))
    assert len(w) > 50
    assert np.abs(w[:, :2]).max() <= 0.5 - 0.1 + 0.03  # footprint inside the table (a cell of slack)
    d_mug = np.abs(w[:, :2] - [0.2, 0.1]).max(1)  # Chebyshev distance to the mug's centre
    assert d_mug.min() > 0.1 + 0.02  # the footprint's half side plus the mug's radius-ish
    # without the mug the spot is free
    xy0 = free_positions(plane, T_wp, table, foot, 0.15, 0.02, 0.015)
    w0 = transform_points(T_wp, np.column_stack([xy0, np.zeros(len(xy0))]))
    assert np.abs(w0[:, :2] - [0.2, 0.1]).max(1).min() < 0.03


def test_upright_pose_stands_the_model_on_the_plane() -> None:
    """The lowest vertex touches the plane, the model's +z is the normal, the xy centre is
    over the asked point."""
    rng = np.random.default_rng(2)
    v = rng.uniform([-0.3, -0.2, -0.1], [0.3, 0.25, 0.15], (500, 3))
    T_wp = np.eye(4)
    T_wp[:3, :3] = axis_angle_to_matrix([0.3, 0.1, -0.5])
    T_wp[:3, 3] = [0.4, -0.2, 1.1]
    T = upright_pose(T_wp, (0.12, -0.05), 0.7, v)
    pw = transform_points(invert_transform(T_wp), transform_points(T, v))
    assert pw[:, 2].min() == pytest.approx(0.0, abs=1e-9)
    assert np.allclose(T[:3, 2], T_wp[:3, 2])
    assert np.allclose((pw[:, :2].max(0) + pw[:, :2].min(0)) / 2, [0.12, -0.05], atol=0.05)


# ---------------------------------------------------------------- per-pixel pieces


def test_occlusion_z_test() -> None:
    """Real depth in front beyond the tolerance occludes; within it, behind, or missing does not."""
    obj = np.array([[1.0, 1.0, 1.0, 1.0, 0.0]], dtype=np.float32)
    real = np.array([[0.9, 0.99, 1.3, 0.0, 0.5]], dtype=np.float32)
    assert occluded_by_real(obj, real, 0.02).tolist() == [[True, False, False, False, False]]


def test_light_estimate_follows_brightness_and_colour_cast() -> None:
    """A brighter surround gives a larger gain; a warm cast raises red over blue by the
    colour-balance share; an empty region gives 1."""
    region = np.ones((10, 10), dtype=bool)
    grey = lambda v: np.full((10, 10, 3), v, dtype=np.uint8)  # noqa: E731
    g_dark, g_bright = estimate_light(grey(60), region, 0.35, 0.5), estimate_light(grey(200), region, 0.35, 0.5)
    assert np.allclose(g_dark, g_dark[0]) and g_bright[0] > 3 * g_dark[0]
    assert g_bright[0] == pytest.approx((200 / 255) ** 2.2 / 0.35)
    warm = np.zeros((10, 10, 3), dtype=np.uint8) + np.array([200, 150, 100], dtype=np.uint8)
    none, half, full = (estimate_light(warm, region, 0.35, b) for b in (0.0, 0.5, 1.0))
    assert np.allclose(none, none[0])
    assert full[0] > half[0] > none[0] > half[2] > full[2]
    assert np.allclose(estimate_light(warm, np.zeros((10, 10), bool), 0.35, 1.0), 1.0)


def test_composite_layer_hides_what_the_real_scene_covers() -> None:
    """An object layer at 2 m, real depth 1 m in front of its left half and 3 m elsewhere:
    the mask is the whole object, mask_visib its right half; hidden pixels keep the real
    colour (times exposure) and depth, visible ones take the object's depth."""
    h, w = 20, 30
    real_rgb = np.full((h, w, 3), 100, dtype=np.uint8)
    real_depth = np.full((h, w), 3.0, dtype=np.float32)
    real_depth[:, :15] = 1.0
    box = (5, 5, 25, 15)
    d = np.full((10, 20), 2.0, dtype=np.float32)
    layer = ObjectLayer(box, d, d + 0.001, np.zeros((10, 20), np.int32), np.full((10, 20, 3), 30, np.uint8))
    ccfg = load_config(None).sim.composite
    rgb, depth, masks, visibs, _ = composite_layer(real_rgb, real_depth, layer, 1, ccfg, exposure=0.5)
    obj = np.zeros((h, w), bool)
    obj[5:15, 5:25] = True
    assert (masks[0] == obj).all()
    assert (visibs[0] == (obj & (np.arange(w) >= 15)[None])).all()
    hidden = obj & ~visibs[0]
    assert np.all(depth[hidden] == 1.0) and np.all(rgb[hidden] == 50)
    assert np.allclose(depth[visibs[0]], 2.001)
    assert np.all(rgb[~obj] == 50) and np.all(rgb[7:13, 17:23] != 50)


def test_downscale_keeps_pixel_centres_and_depth_edges() -> None:
    """K scaled so a point projects to the centre of its 2x2 block; depth blocks average a
    surface, keep the nearer one across an edge, ignore missing readings."""
    K = np.array([[585.0, 0, 320], [0, 585.0, 240], [0, 0, 1]])
    Ks = downscale_intrinsics(K, 2)
    p = np.array([0.3, -0.2, 1.7])
    u, v = (K @ p / p[2])[:2]
    us, vs = (Ks @ p / p[2])[:2]
    assert us == pytest.approx((u + 0.5) / 2 - 0.5) and vs == pytest.approx((v + 0.5) / 2 - 0.5)
    d = np.array([[1.0, 1.01, 1.0, 3.0, 0.0, 0.0], [1.0, 1.01, 1.0, 3.0, 0.0, 2.0]], dtype=np.float32)
    rgb = np.zeros((2, 6, 3), np.uint8)
    _, ds = downscale_rgbd(rgb, d, 2, 0.05)
    assert ds.shape == (1, 3)
    assert ds[0, 0] == pytest.approx(1.005) and ds[0, 1] == 1.0 and ds[0, 2] == 2.0


def test_plane_noise_is_measured_and_fitted() -> None:
    """Depth of a tilted plane at about 1.2 m with 4 mm Gaussian noise and a box lying on it:
    the measured sigma is 4 mm within 10 %, and the fitted axial_base_m reproduces it."""
    rng = np.random.default_rng(3)
    K = np.array([[290.0, 0, 159.5], [0, 290.0, 119.5], [0, 0, 1]])
    n_cam = np.array([0.0, -0.8, -0.6])  # facing the camera, seen from above
    v, u = np.mgrid[0:240, 0:320].astype(np.float64)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    z = 0.72 / (rays @ -n_cam)  # the plane n . x = -0.72, through (0, 0, 1.2)
    z = z + rng.normal(0, 0.004, z.shape)
    z[100:130, 150:200] -= 0.05  # a book lying on it
    depth = z.astype(np.float32)
    T = np.eye(4)
    plane = Plane(n_cam, float(-n_cam @ [0, 0, 1.2]), np.array([[0, 0, 1.2], [0.5, 0, 1.2], [0, 0.5, 0.8]]))
    samples = plane_depth_noise([depth], [T], K, plane, 0.03)
    assert len(samples) == 1 and samples[0][1] == pytest.approx(0.004, rel=0.1)
    noise = NoiseConfig()
    base = fit_axial_base(samples, noise)
    assert float(axial_sigma(samples[0][0], noise.model_copy(update={"axial_base_m": base}))) == pytest.approx(
        samples[0][1], rel=1e-6)


# ---------------------------------------------------------------- a short stage on real frames


@pytest.fixture(scope="module")
def kitchen_stage(tmp_path_factory) -> dict:
    """One 10-frame stage composited into real 7-Scenes kitchen frames (capture frames
    520-529, the capture cut to frames 500-580 for the fusion), robot at half size."""
    if not RAW_KITCHEN.is_dir():
        pytest.skip("../shared/data/7scenes_kitchen_raw_500_999 is not present")
    from selfpose.sim.backgrounds import open_sequence
    from selfpose.sim.composite import composite_stage, install_scaled_models, prepare_capture
    from selfpose.sim.scene import _scene_models

    out = tmp_path_factory.mktemp("composite")
    cfg = load_config(None)
    stage = CompositeStageConfig(name="stage1", first_frame=20, n_frames=10, seed=4, exposure=0.8)
    comp = cfg.sim.composite.model_copy(update={"object_scale": 0.5, "fusion_every": 2, "placement_views": 10,
                                                "stages": [stage]})
    cfg = cfg.model_copy(update={"sim": cfg.sim.model_copy(update={"composite": comp})})
    seq = open_sequence(RAW_KITCHEN)
    seq = dataclasses.replace(seq, frame_ids=[f for f in seq.frame_ids if 500 <= f <= 580])
    models_dir = install_scaled_models(out, None, 0.5)
    cap = prepare_capture(seq, comp, cfg.sim.noise.edge_jump_m)
    scene, rows = composite_stage(cfg, stage, cap, _scene_models(models_dir), out)
    return {"scene": scene, "models": models_dir, "rows": rows, "cfg": cfg, "seq": seq, "out": out}


def test_stage_reads_back_with_the_capture_camera(kitchen_stage: dict) -> None:
    """BOP readers read the stage: 10 frames at 320x240 with the depth camera's K halved,
    camera poses the capture's reference poses (scene_camera.json and
    groundtruth_camera_poses.json), the scaled model's diameter in models_info.json."""
    from selfpose.io import bop
    from selfpose.io.models import load_models_info

    scene, seq = kitchen_stage["scene"], kitchen_stage["seq"]
    cams = bop.read_scene_camera(scene)
    meta = json.loads((scene / "composite.json").read_text())
    assert list(cams) == list(range(10)) and len(kitchen_stage["rows"]) == 10
    assert [meta["source_frames"][str(i)] for i in range(10)] == list(range(520, 530))
    gtc = json.loads((scene / "groundtruth_camera_poses.json").read_text())
    for fid, c in cams.items():
        assert np.allclose(c.K, downscale_intrinsics(seq.K, 2))
        T_ref = seq.poses[520 + fid]  # the reference pose, rotation re-orthonormalised (by about 1e-4)
        assert np.allclose(T_ref, np.loadtxt(RAW_KITCHEN / f"frame-{520 + fid:06d}.pose.txt"), atol=1e-3)
        assert np.allclose(c.T_world_cam, T_ref, atol=1e-6)
        assert np.allclose(np.reshape(gtc[str(fid)]["T_world_cam"], (4, 4)), T_ref)
        assert bop.read_rgb(scene, fid).shape == (240, 320, 3)
        assert bop.read_depth(scene, fid, c.depth_scale_m).shape == (240, 320)
    assert load_models_info(kitchen_stage["models"])[1]["diameter"] == pytest.approx(802.76 / 2, rel=1e-3)
    assert len(bop.read_scene_gt(scene / "scene_gt.json")) == 10
    assert len(bop.read_scene_gt_info(scene / "scene_gt_info.json")) == 10


def _real(kitchen_stage: dict, fid: int):
    from selfpose.sim.composite import read_frame

    return read_frame(kitchen_stage["seq"], 520 + fid, 2, kitchen_stage["cfg"].sim.noise.edge_jump_m)


def test_gt_pose_masks_and_occlusion_agree_with_the_composite(kitchen_stage: dict) -> None:
    """Per frame: the model rendered at the written GT pose is the written mask; mask_visib is
    the mask less the pixels where the real depth lies in front of the rendered model (none
    of which shows the object); the visible pixels carry the object's noisy depth and not the
    real one; the object is in view in every frame."""
    from selfpose.io import bop
    from selfpose.io.models import load_models
    from selfpose.render import render_object_depth

    scene = kitchen_stage["scene"]
    model = load_models(kitchen_stage["models"])[1]
    cams = bop.read_scene_camera(scene)
    gt = bop.read_scene_gt(scene / "scene_gt.json")
    info = bop.read_scene_gt_info(scene / "scene_gt_info.json")
    tol = kitchen_stage["cfg"].sim.composite.occlusion_tolerance_m
    for fid, cam in cams.items():
        rend = render_object_depth(model.vertices, model.faces, gt[fid][0].T_cam_obj, cam.K, 320, 240)
        mask, visib = bop.read_mask(scene, fid, 0, False), bop.read_mask(scene, fid, 0, True)
        assert mask.sum() > 500 and (mask == (rend > 0)).mean() > 0.999
        real_rgb, real_depth = _real(kitchen_stage, fid)
        hidden = occluded_by_real(rend, real_depth, tol)
        assert not (visib & hidden).any()
        assert (visib == (mask & ~hidden)).mean() > 0.999
        depth = bop.read_depth(scene, fid, cam.depth_scale_m)
        both = visib & (depth > 0)
        assert both.sum() > 0.5 * visib.sum()
        assert np.median(np.abs(depth[both] - rend[both])) < 0.01
        # BOP's px_count_all: the whole silhouette, on a canvas three times the image
        K3 = cam.K.copy()
        K3[:2, 2] += (320, 240)
        whole = int((render_object_depth(model.vertices, model.faces, gt[fid][0].T_cam_obj, K3, 960, 720) > 0).sum())
        assert info[fid][0].px_count_visib == int(visib.sum())
        assert info[fid][0].px_count_all == pytest.approx(whole, rel=0.003, abs=2)
        assert info[fid][0].px_count_all >= int(mask.sum())
        assert info[fid][0].visib_fract == pytest.approx(visib.sum() / info[fid][0].px_count_all)


def test_object_stands_on_the_real_surface(kitchen_stage: dict) -> None:
    """The object's lowest point lies on the found plane (1 mm), upright, and the plane is
    real: the capture's depth next to the object's footprint lies on it within 2.5 cm."""
    from selfpose.camera import backproject_depth
    from selfpose.io.models import load_models

    scene = kitchen_stage["scene"]
    meta = json.loads((scene / "composite.json").read_text())
    n, off = np.array(meta["plane"]["normal"]), meta["plane"]["offset_m"]
    T_wo = np.reshape(meta["placements"][0]["T_world_obj"], (4, 4))
    model = load_models(kitchen_stage["models"])[1]
    h = transform_points(T_wo, model.vertices) @ n + off
    assert h.min() == pytest.approx(0.0, abs=1e-3) and h.max() == pytest.approx(0.125, abs=2e-3)
    assert T_wo[:3, 2] @ n > 0.999
    centre = T_wo[:3, 3]
    _, real_depth = _real(kitchen_stage, 5)
    K = downscale_intrinsics(kitchen_stage["seq"].K, 2)
    pts, _ = backproject_depth(real_depth, K)
    pw = transform_points(kitchen_stage["seq"].poses[525], pts)
    r = np.linalg.norm((pw - centre) - np.outer((pw - centre) @ n, n), axis=1)
    ring = pw[(r > 0.25) & (r < 0.35) & (np.abs(pw @ n + off) < 0.1)]
    assert len(ring) > 100
    assert np.median(np.abs(ring @ n + off)) < 0.025


def test_annotate_labels_the_composited_stage(kitchen_stage: dict) -> None:
    """``selfpose annotate --init-poses`` (the pipeline the verb runs, without Prefect) on the
    stage with device camera poses and GT moved by 8 deg / 2 cm: most frames labelled, the
    labels within 1 cm ADD of the ground truth."""
    from selfpose.annotate.pipeline import AnnotateInputs, run_annotation
    from selfpose.geometry import perturb_pose
    from selfpose.io import bop

    scene, out = kitchen_stage["scene"], kitchen_stage["out"]
    rng = np.random.default_rng(0)
    gt = bop.read_scene_gt(scene / "scene_gt.json")
    init = bop.write_scene_gt(out / "init.json", {f: [bop.GtInstance(i.obj_id, perturb_pose(i.T_cam_obj, rng, 8.0, 0.02))
                                                      for i in v] for f, v in gt.items()})
    cfg = load_config(Path(__file__).resolve().parent.parent / "configs" / "tiny.yaml").annotate
    s = run_annotation(AnnotateInputs(scene, kitchen_stage["models"], out / "ann", init_poses=init,
                                      camera_poses="device"), cfg)
    assert s["frames_labelled"] >= 7
    assert s["accuracy"]["median_add_m"] < 0.01


def test_real_table_hides_an_object_put_under_it(kitchen_stage: dict) -> None:
    """The stage's object moved 0.3 m below the real table top and composited into a real
    frame: where the real table (valid depth) lies in front, nothing of it is visible, and
    the frame keeps the real colour (times exposure) and depth there; the moved object is
    mostly hidden."""
    from selfpose.io.models import load_models
    from selfpose.render import SceneRenderer
    from selfpose.sim.composite import composite_layer, object_box, render_layer
    from selfpose.sim.shading import ShadingScene

    scene, cfg = kitchen_stage["scene"], kitchen_stage["cfg"]
    meta = json.loads((scene / "composite.json").read_text())
    n = np.array(meta["plane"]["normal"])
    T_wo = np.reshape(meta["placements"][0]["T_world_obj"], (4, 4)).copy()
    T_wo[:3, 3] -= 0.3 * n
    model = load_models(kitchen_stage["models"])[1]
    r = SceneRenderer()
    r.add_posed_mesh(model.vertices, model.faces, T_wo)
    K = downscale_intrinsics(kitchen_stage["seq"].K, 2)
    T_wc = kitchen_stage["seq"].poses[525]
    real_rgb, real_depth = _real(kitchen_stage, 5)
    box = object_box(transform_points(T_wo, model.vertices), K, T_wc, 320, 240, 3)
    layer = render_layer(r, ShadingScene.build([(model.faces, model.colors)]), box, K, T_wc,
                         cfg.sim.stages[0].appearance, n, cfg.sim.noise, np.random.default_rng(0))
    rgb, depth, masks, visibs, _ = composite_layer(real_rgb, real_depth, layer, 1, cfg.sim.composite, 0.8)
    mask, visib = masks[0], visibs[0]
    hidden = mask & (real_depth > 0) & (real_depth < layer.full(layer.depth_clean, (240, 320), 0.0) - 0.02)
    assert hidden.sum() > 0.8 * mask.sum() > 400
    assert not (visib & hidden).any()
    assert np.array_equal(depth[hidden], real_depth[hidden])
    expect = np.clip(real_rgb[hidden].astype(np.float32) * 0.8 + 0.5, 0, 255).astype(np.uint8)
    assert np.abs(rgb[hidden].astype(int) - expect).max() <= 1


def test_up_is_refined_to_the_largest_level_plane() -> None:
    """A camera estimate 25 deg off: up becomes the normal of the biggest plane within 35 deg
    (the floor), not a smaller tilted ramp nor the wall; with no plane near, it is kept."""
    rng = np.random.default_rng(5)
    up0 = np.array([0.0, np.sin(np.radians(25)), np.cos(np.radians(25))])
    floor = Plane(np.array([0.0, 0.0, 1.0]), 0.0, rng.normal(size=(900, 3)))
    ramp = Plane(np.array([0.0, np.sin(0.3), np.cos(0.3)]), 0.0, rng.normal(size=(300, 3)))
    wall = Plane(np.array([1.0, 0.0, 0.0]), 0.0, rng.normal(size=(3000, 3)))
    from selfpose.sim.support_plane import refine_up

    assert np.allclose(refine_up([ramp, wall, floor], up0, 35.0), [0, 0, 1])
    assert np.allclose(refine_up([wall], up0, 35.0), up0)


def test_a_bop_scene_with_camera_poses_is_a_background(kitchen_stage: dict) -> None:
    """A BOP scene with cam_R_w2c/cam_t_w2c (here the composited stage itself) opens as a
    background with its K, frames, poses and images; one without camera poses (the 50-frame
    kitchen scene) is refused with one line saying scene_camera.json has none."""
    from selfpose.errors import InputError
    from selfpose.io import bop
    from selfpose.sim.backgrounds import open_sequence

    scene = kitchen_stage["scene"]
    seq = open_sequence(scene)
    assert seq.format == "bop" and seq.skipped == [] and (seq.width, seq.height) == (320, 240) and seq.frame_ids == list(range(10))
    assert np.allclose(seq.K, downscale_intrinsics(kitchen_stage["seq"].K, 2))
    assert all(np.allclose(seq.poses[f], kitchen_stage["seq"].poses[520 + f], atol=1e-6) for f in range(10))
    rgb, depth = seq.read(3)
    assert np.array_equal(rgb, bop.read_rgb(scene, 3))
    assert np.allclose(depth, bop.read_depth(scene, 3, 0.001))
    no_poses = SHARED_DATA / "7scenes_kitchen_seq"
    if no_poses.is_dir():
        with pytest.raises(InputError, match="no frame has a device pose.*cam_R_w2c.*scene_camera.json") as err:
            open_sequence(no_poses)
        assert "\n" not in str(err.value)


def test_a_tum_capture_is_a_background(kitchen_stage: dict, tmp_path: Path) -> None:
    """A TUM-layout copy of kitchen frames 500-580 (every 2nd; the ground truth of one frame
    with no other sample within 20 ms removed; K given as --K would) opens through the TUM reader: the frames with a pose in
    rgb.txt order, poses and pixels those of the 7-Scenes frames, depth the same metres;
    that frame and the colour and depth images without a partner are left out with their
    reasons. A 4-frame stage composited into it has the object in view, the GT pose's
    render as its mask, the TUM poses as cameras, and lists the left-out frames."""
    from kitchen_copies import make_tum_copy

    from selfpose.capture.calib import user_k
    from selfpose.io import bop
    from selfpose.io.models import load_models
    from selfpose.render import render_object_depth
    from selfpose.sim.backgrounds import open_sequence
    from selfpose.sim.composite import composite_stage, prepare_capture
    from selfpose.sim.scene import _scene_models

    nums = list(range(500, 581, 2))
    tum = tmp_path / "tum"
    times = make_tum_copy(tum, nums)  # {frame: depth time, s}
    t_depth = [times[n] for n in nums]
    drop = next(i for i in range(1, len(nums) - 1) if min(t_depth[i] - t_depth[i - 1], t_depth[i + 1] - t_depth[i]) > 0.02)
    gt_lines = (tum / "groundtruth.txt").read_text().splitlines()  # line 0: a comment
    (tum / "groundtruth.txt").write_text("\n".join(gt_lines[: drop + 1] + gt_lines[drop + 2 :]) + "\n")
    seq = open_sequence(tum, given_k=user_k("585,585,320,240", None))
    ref = kitchen_stage["seq"]
    assert seq.format == "tum" and (seq.width, seq.height) == (640, 480) and np.array_equal(seq.K, ref.K)
    assert seq.frame_ids == [i for i in range(len(nums)) if i != drop]
    why = {s.get("index"): (s["kind"], s["reason"]) for s in seq.skipped}
    assert sorted(why, key=str) == sorted([drop, len(nums), None], key=str)
    assert why[drop][0] == "no_pose" and "no ground-truth pose within 20 ms" in why[drop][1]
    assert why[len(nums)][0] == why[None][0] == "unmatched"
    for i in seq.frame_ids:
        assert np.abs(seq.poses[i] - ref.poses[nums[i]]).max() < 1e-8
    ids = seq.frame_ids[10:14]
    rgb, depth = seq.read(ids[0])
    rgb7, depth7 = ref.read(nums[ids[0]])
    assert np.array_equal(rgb, rgb7) and np.allclose(depth, depth7, rtol=1e-6, atol=0)

    cfg = kitchen_stage["cfg"]
    stage = CompositeStageConfig(name="tum_stage", first_frame=10, n_frames=4, seed=4, exposure=0.8)
    comp = cfg.sim.composite.model_copy(update={"fusion_every": 1, "stages": [stage]})
    cfg = cfg.model_copy(update={"sim": cfg.sim.model_copy(update={"composite": comp})})
    cap = prepare_capture(seq, comp, cfg.sim.noise.edge_jump_m)
    scene, rows = composite_stage(cfg, stage, cap, _scene_models(kitchen_stage["models"]), tmp_path / "ds")
    meta = json.loads((scene / "composite.json").read_text())
    assert meta["layout"] == "tum" and [meta["source_frames"][str(f)] for f in range(4)] == ids
    assert sorted(s["kind"] for s in meta["source_frames_skipped"]) == ["no_pose", "unmatched", "unmatched"]
    model = load_models(kitchen_stage["models"])[1]
    cams, gt = bop.read_scene_camera(scene), bop.read_scene_gt(scene / "scene_gt.json")
    assert len(rows) == len(cams) == 4
    for fid, cam in cams.items():
        assert np.allclose(cam.T_world_cam, seq.poses[ids[fid]], atol=1e-6)
        rend = render_object_depth(model.vertices, model.faces, gt[fid][0].T_cam_obj, cam.K, 320, 240)
        mask = bop.read_mask(scene, fid, 0, False)
        assert mask.sum() > 500 and (mask == (rend > 0)).mean() > 0.999
        assert bop.read_mask(scene, fid, 0, True).sum() > 0.5 * mask.sum()


def test_a_capture_without_poses_is_refused_in_one_line(tmp_path: Path) -> None:
    """``synth --backgrounds`` on an image folder of kitchen frames (K given with --K; the
    folder format has no camera poses): exit 2, one line saying no frame has a device pose
    and why, nothing written."""
    import subprocess
    import sys

    if not RAW_KITCHEN.is_dir():
        pytest.skip("../shared/data/7scenes_kitchen_raw_500_999 is not present")
    src = tmp_path / "folder"
    (src / "rgb").mkdir(parents=True)
    (src / "depth").mkdir()
    for n in (600, 601, 602):
        (src / "rgb" / f"{n}.jpg").write_bytes((RAW_KITCHEN / f"frame-{n:06d}.color.jpg").read_bytes())
        (src / "depth" / f"{n}.png").write_bytes((RAW_KITCHEN / f"frame-{n:06d}.depth.png").read_bytes())
    out = tmp_path / "ds"
    r = subprocess.run([sys.executable, "-m", "selfpose.cli.app", "synth", "--no-progress", "--no-train",
                        "--backgrounds", str(src), "--K", "585,585,320,240", "--out", str(out)],
                       capture_output=True, text=True, cwd=Path(__file__).resolve().parent.parent, timeout=300)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1, r.stderr
    assert "no frame has a device pose (3 skipped" in lines[0] and "folder format has no poses" in lines[0]
    assert not out.exists()
