"""Object- and sensor-scaled lengths of the annotation module (selfpose/annotate/scale.py)."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest
from small_objects import small_block

from selfpose.annotate.boxes import projected_box
from selfpose.annotate.icp import local_icp
from selfpose.annotate.initial_pose import segment_by_model, support_band_m
from selfpose.annotate.modelset import PreparedModel
from selfpose.annotate.scale import depth_sigma_m, resolve_lengths
from selfpose.camera import camera_rays
from selfpose.config import (
    ROBOT_DIAMETER_M,
    ROBOT_FOCAL_PX,
    ROBOT_RANGE_M,
    SCALED_FIELDS,
    AnnotateConfig,
    NoiseConfig,
    config_from_dict,
)
from selfpose.errors import InputError
from selfpose.geometry import axis_angle_to_matrix, make_transform, perturb_pose
from selfpose.io.models import surface_points
from selfpose.metrics import add
from selfpose.sim.noise import axial_sigma

# today's (former) absolute values on the robot, metres and pixels
ROBOT_VALUES = {
    "seg_distance_m": 0.08, "icp_voxel_m": 0.01, "icp_scale_voxels_m": (0.025, 0.015, 0.01),
    "icp_thresholds_m": (0.06, 0.025, 0.01), "icp_max_rmse_m": 0.006, "fusion_distance_m": 0.012,
    "fusion_voxel_m": 0.005, "outlier_translation_m": 0.03, "global_icp_thresholds_m": (0.02, 0.008, 0.004),
    "global_icp_scale_voxels_m": None, "global_registration_voxel_m": 0.015, "global_registration_plane_m": 0.01,
    "global_registration_cluster_m": 0.03, "graph_seg_distance_m": 0.02, "graph_icp_thresholds_m": (0.015, 0.006),
    "graph_projective_thresholds_m": (0.04, 0.015), "graph_first_projective_thresholds_m": (0.05, 0.015),
    "graph_first_seg_distance_m": 0.05, "graph_first_icp_thresholds_m": (0.04, 0.015, 0.006),
    "graph_voxel_m": 0.015, "visib_delta_m": 0.015, "agree_tolerance_m": 0.02, "max_view_disagreement_m": 0.01,
    "box_margin_px": 12, "min_mask_px": 150, "min_visib_px": 50,
}


def test_the_robot_resolves_to_the_former_absolute_values():
    assert {a for _, a in SCALED_FIELDS} == set(ROBOT_VALUES)
    for r in (1.6, ROBOT_RANGE_M, 2.15):  # lengths: unchanged over the robot's ranges; pixels: at 2.05 m
        cfg = resolve_lengths(AnnotateConfig(), ROBOT_DIAMETER_M, r, ROBOT_FOCAL_PX)
        for rel, absolute in SCALED_FIELDS:
            if absolute.endswith("_m"):
                assert getattr(cfg, absolute) == ROBOT_VALUES[absolute], (absolute, r)
            assert getattr(cfg, rel) is None
    cfg = resolve_lengths(AnnotateConfig(), ROBOT_DIAMETER_M, ROBOT_RANGE_M, ROBOT_FOCAL_PX)
    assert (cfg.box_margin_px, cfg.min_mask_px, cfg.min_visib_px) == (12, 150, 50)
    assert resolve_lengths(cfg, 0.05, 0.3, 500.0) == cfg  # resolved once: absolute values stay


def test_a_5cm_object_gets_proportional_lengths_above_the_noise_floor():
    quiet = AnnotateConfig(depth_noise=NoiseConfig(axial_base_m=0.0002, axial_quadratic=0.0))
    small = resolve_lengths(quiet, 0.05, 0.4, 525.0)  # 0.2 mm noise: the diameter decides
    k = 0.05 / ROBOT_DIAMETER_M
    assert small.icp_thresholds_m == pytest.approx(tuple(v * k for v in (0.06, 0.025, 0.01)), abs=1e-9)
    assert small.icp_voxel_m == pytest.approx(0.01 * k, abs=1e-9)
    assert small.seg_distance_m == pytest.approx(0.08 * k, abs=1e-9)
    # the image size decides the pixel minimums: 525 * 0.05 / 0.4 = 65.6 px across
    s = 525.0 * 0.05 / 0.4
    assert small.box_margin_px == round(12 / (ROBOT_FOCAL_PX * ROBOT_DIAMETER_M / ROBOT_RANGE_M) * s)
    assert small.min_mask_px < 150
    # the default (Kinect-like) noise at 0.6 m: 1.28 mm sigma, the object sized as 110 sigmas
    noisy = resolve_lengths(AnnotateConfig(), 0.05, 0.6, 525.0)
    sigma = depth_sigma_m(0.6, NoiseConfig())
    floor = 110 * sigma / ROBOT_DIAMETER_M
    assert noisy.icp_thresholds_m[-1] == pytest.approx(0.01 * floor, abs=1e-9)
    assert noisy.icp_thresholds_m[-1] > 0.01 * k
    assert noisy.icp_max_rmse_m == pytest.approx(0.006 * floor, abs=1e-9)
    assert noisy.icp_thresholds_m[-1] > sigma and noisy.icp_voxel_m > sigma


def test_a_length_given_twice_is_an_error_naming_the_key():
    with pytest.raises(InputError, match="icp_thresholds and icp_thresholds_m both set"):
        config_from_dict({"annotate": {"icp_thresholds": [0.1, 0.04, 0.016], "icp_thresholds_m": [0.06, 0.02, 0.01]}})
    with pytest.raises(InputError, match="min_mask_area and min_mask_px"):
        config_from_dict({"annotate": {"min_mask_area": 0.01, "min_mask_px": 100}})
    cfg = config_from_dict({"annotate": {"icp_thresholds_m": [0.03, 0.01, 0.004]}}).annotate
    assert cfg.icp_thresholds is None and cfg.scaled("icp_thresholds") == (0.03, 0.01, 0.004)
    assert AnnotateConfig.model_validate(cfg.model_dump(mode="json")) == cfg  # a dump loads again
    assert resolve_lengths(cfg, 0.05, 0.5, 525.0).icp_thresholds_m == (0.03, 0.01, 0.004)
    with pytest.raises(ValueError, match="diameter_m"):
        resolve_lengths(cfg, 0.0, 1.0, 525.0)
    with pytest.raises(ValueError, match="range_m"):
        resolve_lengths(cfg, 0.1, float("nan"), 525.0)


def _small_object() -> PreparedModel:
    """The asymmetric 8 x 5 x 3 cm block with a bump (tests/small_objects.py), prepared."""
    model = small_block()
    pts, nrm = surface_points(model, 8000, 0)
    return PreparedModel(model, pts, nrm)


def _render(model: PreparedModel, T_cam_obj, K, width: int, height: int, rng) -> np.ndarray:
    """(H, W) float32 depth (metres) of the object on a table 1 cm below it, Kinect-like noise."""
    scene = o3d.t.geometry.RaycastingScene()
    v = model.model.vertices @ T_cam_obj[:3, :3].T + T_cam_obj[:3, 3]
    scene.add_triangles(o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(model.model.faces.astype(np.uint32)))
    table = o3d.geometry.TriangleMesh.create_box(1.0, 1.0, 0.01).translate((-0.5, -0.5, -0.035))
    tv = np.asarray(table.vertices) @ T_cam_obj[:3, :3].T + T_cam_obj[:3, 3]
    scene.add_triangles(o3d.core.Tensor(tv.astype(np.float32)),
                        o3d.core.Tensor(np.asarray(table.triangles).astype(np.uint32)))
    rays = camera_rays(K, width, height).reshape(-1, 3)
    ans = scene.cast_rays(o3d.core.Tensor(np.concatenate([np.zeros_like(rays), rays], 1).astype(np.float32)))
    z = ans["t_hit"].numpy().reshape(height, width).astype(np.float64)
    z[~np.isfinite(z)] = 0.0
    noisy = z + rng.normal(0, 1, z.shape) * axial_sigma(z, NoiseConfig())  # the simulator's noise model
    return np.where(z > 0, noisy, 0.0).astype(np.float32)


def _icp_from_perturbed(cfg: AnnotateConfig, n: int = 6) -> list[tuple[str, float]]:
    """(reject reason, ADD metres) of local ICP (stage 3's segmentation, its support plane
    removed as ``cfg`` says, then stage 5) from ``n`` initial poses 15 deg / 2 cm off, on a
    320 x 240 Kinect-like frame (f = 525 px) of the small object 0.5 m away on a table."""
    model = _small_object()
    K = np.array([[525.0, 0, 159.5], [0, 525.0, 119.5], [0, 0, 1]])
    T_gt = make_transform(axis_angle_to_matrix([2.2, 0.3, 0.2]), [0.01, -0.01, 0.5])
    rng = np.random.default_rng(0)
    depth = _render(model, T_gt, K, 320, 240, rng)
    ocfg = resolve_lengths(cfg, model.model.diameter_m, 0.5, 525.0)
    out = []
    for _ in range(n):
        T0 = perturb_pose(T_gt, rng, 15.0, 0.02)
        box = projected_box(model, T0, K, 320, 240, ocfg.box_margin_px)
        mask = segment_by_model(depth, K, model, T0, box, ocfg.seg_distance_m, support_band_m(cfg, 0.5))
        T, _, reason = local_icp(depth, K, mask, model, T0, ocfg)
        out.append((reason, add(T, T_gt, model.eval_points)))
    return out


def test_local_icp_on_a_small_object_on_a_table_passes_once_the_table_is_removed():
    # the initial poses are 2 cm off: local ICP's first scale must reach that far
    # (icp_capture_m), whatever the object's size
    derived = _icp_from_perturbed(AnnotateConfig(icp_model_points=8000, icp_capture_m=0.02, support_plane_sigmas=3.0))
    # measured: 6 of 6 pass, ADD 0.08-0.22 mm
    assert all(reason == "" for reason, _ in derived), derived
    assert max(a for _, a in derived) < 0.001, derived
    # without the support plane removed the segmentation takes in the table around the block's base:
    # measured, one view is rejected (fitness 0.50) and one passes 6.9 mm off
    kept = _icp_from_perturbed(AnnotateConfig(icp_model_points=8000, icp_capture_m=0.02, support_plane_sigmas=None))
    assert not all(reason == "" and a < 0.001 for reason, a in kept), kept
    # without the capture range the view that starts 2 cm off ends 2 cm off (fitness 0.38, rejected)
    near = _icp_from_perturbed(AnnotateConfig(icp_model_points=8000, support_plane_sigmas=3.0))
    assert sum(reason == "" for reason, _ in near) == 5, near
    # the former code: the robot's absolute values, the table kept. Measured: 5 of 6 fail the
    # fitness gate (0.43-0.49), the one that passes is 5.7 mm off. (With the table removed the
    # robot's lengths pass 6 of 6 at 0.17-0.48 mm, the block's own at 0.08-0.22 mm.)
    robot = resolve_lengths(AnnotateConfig(icp_model_points=8000, support_plane_sigmas=None), ROBOT_DIAMETER_M,
                            ROBOT_RANGE_M, ROBOT_FOCAL_PX)
    old = _icp_from_perturbed(robot)
    assert sum(reason == "" for reason, _ in old) <= 1, old
