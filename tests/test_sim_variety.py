"""Simulator variety (issue 17): lengths derived from the object's diameter, the robot's
values unchanged, a small object at a sensible pixel size, BOP symmetries of the can,
dropped frames, fast head motion, and the Kinect-like sensor's range-dependent noise."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from benchmarks.bench_generalize import MOTIONS
from selfpose.config import AppearanceConfig, NoiseConfig, SimTrainConfig, StageConfig, named_config
from selfpose.geometry import make_transform, rotation_angle
from selfpose.io.bop import read_scene_gt, rgb_path
from selfpose.io.models import load_model, load_models
from selfpose.metrics import add, adds
from selfpose.sim.noise import apply_depth_noise
from selfpose.sim.objects import make_can, make_cart, make_small_object, write_models_folder
from selfpose.sim.scene import (
    SHIPPED_MODELS_DIR,
    build_world,
    generate_stage,
    install_models,
    render_frame,
)
from selfpose.sim.sensors import SENSORS, sensor
from selfpose.sim.sizing import resolve_stage, resolve_train
from selfpose.sim.trajectory import head_mounted_trajectory

ROBOT_DIAMETER_M = load_models(SHIPPED_MODELS_DIR)[1].diameter_m


def _on_floor(vertices: np.ndarray) -> np.ndarray:
    return make_transform(np.eye(3), [0.0, 0.0, -float(vertices[:, 2].min())])


def test_derived_lengths_for_the_robot_are_todays() -> None:
    st = resolve_stage(StageConfig(name="s", n_frames=5), ROBOT_DIAMETER_M, NoiseConfig())
    assert (st.radius_m, st.height_m, st.distractor_scale) == ((0.9, 2.2), (1.2, 1.7), 1.0)
    tc = resolve_train(SimTrainConfig(), ROBOT_DIAMETER_M)
    assert (tc.camera_distance_m, tc.distractor_scale) == ((0.8, 2.5), 1.0)
    derived = head_mounted_trajectory(StageConfig(name="s", n_frames=40, seed=3), [0, 0, 0.12], diameter_m=ROBOT_DIAMETER_M)
    explicit = head_mounted_trajectory(StageConfig(name="s", n_frames=40, seed=3, radius_m=(0.9, 2.2),
                                                   height_m=(1.2, 1.7)), [0, 0, 0.12])
    assert all(np.array_equal(a, b) for a, b in zip(derived, explicit, strict=True))


def test_derived_lengths_follow_the_diameter_unless_set() -> None:
    small = resolve_stage(StageConfig(name="s", n_frames=5), 0.05)
    big = resolve_stage(StageConfig(name="s", n_frames=5), make_cart().diameter_m, NoiseConfig())
    assert small.radius_m == pytest.approx((0.25, 0.5)) and small.height_m == pytest.approx((0.2, 0.4))
    assert resolve_stage(StageConfig(name="s", n_frames=5), 0.05, NoiseConfig()).radius_m == pytest.approx((0.3, 0.5))
    assert 1.0 < big.radius_m[0] < big.radius_m[1] < 3.0 and big.distractor_scale == pytest.approx(0.97 / 0.80, 0.02)
    # a sensor's minimum range keeps the walk away from the object
    kinect = resolve_stage(StageConfig(name="s", n_frames=5), 0.05, sensor("kinect")[1])
    assert kinect.radius_m[0] == pytest.approx(1.2 * 0.4)
    own = resolve_stage(StageConfig(name="s", n_frames=5, radius_m=(3.0, 4.0), distractor_scale=2.0), 0.05)
    assert own.radius_m == (3.0, 4.0) and own.distractor_scale == 2.0
    with pytest.raises(ValueError, match="diameter"):
        resolve_stage(StageConfig(name="s", n_frames=5), 0.0)


def test_small_object_is_seen_at_a_sensible_size() -> None:
    model = make_small_object()
    assert 0.045 < model.diameter_m < 0.055
    T = _on_floor(model.vertices)
    world = build_world([model], [T], [], [], np.random.default_rng(0), AppearanceConfig(), 3.0)
    stage = StageConfig(name="s", n_frames=60, seed=2)
    cams = head_mounted_trajectory(stage, T[:3, 3], diameter_m=model.diameter_m)[::12]
    cam, noise = SENSORS["helmet"]
    K = np.array([[cam.fx, 0, (cam.width - 1) / 2], [0, cam.fy, (cam.height - 1) / 2], [0, 0, 1]])
    for T_wc in cams:
        dist = np.linalg.norm(T_wc[:3, 3] - T[:3, 3])
        assert 0.3 < dist < 0.65
        fr = render_frame(world, K, cam.width, cam.height, T_wc, noise, np.random.default_rng(1))
        _, _, w, h = fr.gt_info[0].bbox_obj
        assert 15 <= max(w, h) <= 60 and fr.gt_info[0].visib_fract > 0.9


def test_can_symmetry_is_valid_bop(tmp_path: Path) -> None:
    write_models_folder(tmp_path, [make_can()])
    info = json.loads((tmp_path / "models_info.json").read_text())["3"]
    (sym,) = info["symmetries_continuous"]
    assert set(sym) == {"axis", "offset"} and len(sym["axis"]) == 3 and len(sym["offset"]) == 3
    assert np.linalg.norm(sym["axis"]) == pytest.approx(1.0) and "symmetries_discrete" not in info
    assert info["diameter"] == pytest.approx(1000 * np.hypot(0.066, 0.12), rel=1e-3)  # mm
    m = load_model(tmp_path, 3)
    assert m.symmetric
    # the shape and its colours map onto themselves about the axis (ADD-S ~ 0), not by a flip
    axis, offset = np.asarray(sym["axis"]), np.asarray(sym["offset"]) / 1000
    ang = np.deg2rad(7.5 * 5)
    c, s = np.cos(ang), np.sin(ang)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) if np.allclose(axis, [0, 0, 1]) else None
    assert R is not None
    S = make_transform(R, offset - R @ offset)
    pts = m.vertices
    assert adds(S, np.eye(4), pts) < 1e-6 < 0.01 < add(S, np.eye(4), pts)
    rotated = pts @ R.T
    nearest = np.argmin(np.linalg.norm(rotated[:, None] - pts[None], axis=2), axis=1)
    assert np.allclose(m.colors[nearest], m.colors)
    flip = make_transform(np.diag([1.0, -1.0, -1.0]), np.zeros(3))
    top = pts[:, 2] > 0.05
    assert not np.allclose(m.colors[np.argmin(np.linalg.norm((pts[top] @ flip[:3, :3].T)[:, None] - pts[None],
                                                                axis=2), axis=1)], m.colors[top])


def test_dropped_frames_are_missing_from_the_scene(tmp_path: Path) -> None:
    cfg = named_config("tiny")
    stage = StageConfig(name="drops", n_frames=8, seed=4, arc_deg=20.0, n_distractors=0, drop_fraction=0.25)
    sd = generate_stage(cfg, stage, install_models(tmp_path), tmp_path)
    ids = sorted(read_scene_gt(sd / "scene_gt.json"))
    assert len(ids) == 6 and ids[0] == 0 and set(ids) < set(range(8))
    cams = json.loads((sd / "scene_camera.json").read_text())
    gt_cams = json.loads((sd / "groundtruth_camera_poses.json").read_text())
    assert sorted(map(int, cams)) == sorted(map(int, gt_cams)) == ids
    assert [rgb_path(sd, f).is_file() for f in range(8)] == [f in ids for f in range(8)]


def _rotations_deg(poses: list[np.ndarray]) -> np.ndarray:
    """(n - 1,) rotation between consecutive camera poses, degrees."""
    return np.asarray([np.rad2deg(rotation_angle(p[:3, :3], q[:3, :3])) for p, q in zip(poses, poses[1:], strict=False)])


def test_fast_motion_turns_six_degrees_per_frame_with_jerks() -> None:
    target = np.array([0.0, 0.0, 0.125])
    fast = head_mounted_trajectory(StageConfig(name="f", n_frames=100, seed=3, **MOTIONS["fast"]), target)
    walk = head_mounted_trajectory(StageConfig(name="w", n_frames=100, seed=3, **MOTIONS["walk"]), target)
    rf, rw = _rotations_deg(fast), _rotations_deg(walk)
    assert rf.mean() >= 6.0 and rf.max() >= 12.0 and rw.mean() < 2.0
    # the object stays in the helmet's field of view (half-angles 32 x 30 deg)
    for T in fast:
        d = T[:3, :3].T @ (target - T[:3, 3])
        assert np.degrees(np.arctan2(abs(d[0]), d[2])) < 30 and np.degrees(np.arctan2(abs(d[1]), d[2])) < 28


def test_kinect_depth_noise_grows_with_range() -> None:
    _, kinect = SENSORS["kinect"]
    _, helmet = SENSORS["helmet"]

    def spread(z: float, cfg: NoiseConfig) -> tuple[float, int]:
        d = np.full((120, 160), z, dtype=np.float32)
        out = apply_depth_noise(d, np.ones_like(d), np.full_like(d, 0.5), cfg, np.random.default_rng(0))
        ok = out > 0
        return float(np.std(out[ok] - z)), len(np.unique(out[ok]))

    near, far = spread(0.8, kinect), spread(2.5, kinect)
    assert far[0] > 4 * near[0] and far[0] > 1.5 * spread(2.5, helmet)[0]
    # disparity quantisation: at 2.5 m depth comes in steps of about z^2 x 0.00285 = 18 mm
    assert far[1] < 20 < spread(2.5, helmet)[1]
