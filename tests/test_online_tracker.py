"""Online tracking: ICP tracking of the shipped robot, the fall-back path when it leaves the
view (lost, then re-detected by the GT-free registration estimator when it returns)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from small_objects import small_block

from selfpose.annotate.scale import depth_sigma_m, resolve_online
from selfpose.camera import Intrinsics
from selfpose.config import (
    ROBOT_DIAMETER_M,
    ROBOT_FOCAL_PX,
    ROBOT_RANGE_M,
    NoiseConfig,
    OnlineConfig,
    RegistrationConfig,
    config_from_dict,
)
from selfpose.errors import InputError
from selfpose.geometry import invert_transform, look_at, make_transform
from selfpose.io.models import ObjectModel, load_model
from selfpose.metrics import add
from selfpose.online.registration import RegistrationEstimator
from selfpose.online.tracker import FrameEstimator, Tracker, depth_check, model_spacing_m
from selfpose.render import SceneRenderer
from selfpose.sim.noise import apply_depth_noise

MODELS = Path(__file__).resolve().parent.parent / "data" / "models"
INTR = Intrinsics.from_fov(160, 144, 126.0)
T_WORLD_OBJ = make_transform(np.eye(3), [0.0, 0.0, 0.125])  # standing on the floor z = 0
FAST = OnlineConfig(registration=RegistrationConfig(ransac_iterations=20000, attempts=2))


@pytest.fixture(scope="module")
def robot() -> ObjectModel:
    return load_model(MODELS, 1)


def render_frames(
    model: ObjectModel, cams: list[np.ndarray], seed: int = 0
) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(rgb, noisy depth m, T_cam_obj) per camera pose ``T_world_cam``: the model standing on
    a floor, ray-cast at 160x144 with the simulator's depth noise."""
    r = SceneRenderer()
    r.add_posed_mesh(model.vertices, model.faces, T_WORLD_OBJ)
    r.add_mesh(np.array([[-6, -6, 0], [6, -6, 0], [6, 6, 0], [-6, 6, 0]], float), np.array([[0, 1, 2], [0, 2, 3]]))
    rng = np.random.default_rng(seed)
    out = []
    for T_wc in cams:
        res = r.render(INTR.K, INTR.width, INTR.height, T_wc)
        depth = apply_depth_noise(res.depth, np.ones_like(res.depth), np.full(res.depth.shape, 0.5), NoiseConfig(), rng)
        rgb = np.where((res.geometry == 0)[..., None], 200, 90).astype(np.uint8).repeat(3, axis=2)
        out.append((rgb, depth, invert_transform(T_wc) @ T_WORLD_OBJ))
    return out


def orbit(n: int, az0: float = 0.5, daz: float = 0.015, look_away: set[int] | None = None) -> list[np.ndarray]:
    """Camera poses walking a small arc around the robot at 1.4 m; frames in ``look_away``
    look at a point 3 m to the side (the robot out of view)."""
    cams = []
    for i in range(n):
        az = az0 + i * daz
        eye = np.array([1.1 * np.cos(az), 1.1 * np.sin(az), 0.9])
        target = np.array([0.0, 0.0, 0.1])
        if look_away and i in look_away:
            side = np.array([-np.sin(az), np.cos(az), 0.0])
            target = eye + 3.0 * side - np.array([0, 0, 0.9])
        cams.append(look_at(eye, target))
    return cams


def test_registration_estimator_is_a_frame_estimator_and_finds_the_robot(robot: ObjectModel) -> None:
    est = RegistrationEstimator([robot], FAST)
    assert isinstance(est, FrameEstimator)
    rgb, depth, T_gt = render_frames(robot, orbit(1))[0]
    preds = est.predict(rgb, depth, INTR.K)
    assert len(preds) == 1 and preds[0].obj_id == 1
    assert add(preds[0].T_cam_obj, T_gt, robot.sample_points(300)) < 0.01
    assert 0.5 < preds[0].confidence <= 1.0


def test_tracking_follows_the_robot_from_a_perturbed_start(robot: ObjectModel) -> None:
    frames = render_frames(robot, orbit(6), seed=1)
    tracker = Tracker(robot, None, FAST)
    tracker._T = frames[0][2] @ make_transform(np.eye(3), [0.015, -0.01, 0.01])  # 2 cm off
    pts = robot.sample_points(300)
    for rgb, depth, T_gt in frames[1:]:
        step = tracker.step(rgb, depth, INTR.K)
        assert step.quality == "tracked", step.reason
        assert add(step.T_cam_obj, T_gt, pts) < 0.005
        assert step.latency_s > 0 and step.detect_s == 0.0


def test_lost_when_the_object_leaves_the_view_then_redetected(robot: ObjectModel) -> None:
    away = {3, 4}
    frames = render_frames(robot, orbit(8, look_away=away), seed=2)
    tracker = Tracker(robot, RegistrationEstimator([robot], FAST), FAST)
    qualities, reasons = [], []
    for rgb, depth, _ in frames:
        step = tracker.step(rgb, depth, INTR.K)
        qualities.append(step.quality)
        reasons.append(step.reason)
        assert (step.T_cam_obj is None) == (step.quality == "lost")
    assert qualities == ["redetected", "tracked", "tracked", "lost", "lost", "redetected", "tracked", "tracked"], reasons
    assert reasons[0] == "no previous pose"
    assert reasons[3] != ""
    # Back in view, the re-detected pose is right.
    assert add(tracker.pose, frames[-1][2], robot.sample_points(300)) < 0.005


def test_lost_without_an_estimator_and_depth_check_rejects_a_wrong_pose(robot: ObjectModel) -> None:
    rgb, depth, T_gt = render_frames(robot, orbit(1), seed=3)[0]
    tracker = Tracker(robot, None, FAST)
    step = tracker.step(rgb, depth, INTR.K)
    assert step.quality == "lost" and step.T_cam_obj is None
    good = depth_check(tracker.geometry, T_gt, depth, INTR.K, 0.02, 1)
    shifted = T_gt @ make_transform(np.eye(3), [0.0, 0.0, 0.3])  # floating 30 cm above
    bad = depth_check(tracker.geometry, shifted, depth, INTR.K, 0.02, 1)
    assert good.agreement > 0.9 and bad.agreement < 0.3
    assert good.model_px > 500


def test_the_robot_resolves_to_the_former_tracker_values_and_a_length_is_given_once() -> None:
    c = resolve_online(OnlineConfig(), ROBOT_DIAMETER_M, ROBOT_RANGE_M, ROBOT_FOCAL_PX)
    assert (c.model_spacing_m, c.crop_margin_m, c.icp_distances_m, c.agree_tol_m, c.max_rmse_m, c.min_visible_px) == (
        0.012, 0.02, (0.04, 0.015), 0.02, 0.012, 300)
    assert (c.registration.voxel_m, c.registration.plane_distance_m) == (0.02, 0.012)
    assert model_spacing_m(OnlineConfig(), ROBOT_DIAMETER_M) == 0.012
    assert resolve_online(c, 0.05, 0.5, 525.0) == c  # resolved once: absolute values stay
    small = resolve_online(OnlineConfig(), 0.05, 0.5, 525.0)  # noise floor: sized as 110 sigmas (0.134 m)
    assert small.icp_distances_m[0] == pytest.approx(0.04 / ROBOT_DIAMETER_M * 110 * depth_sigma_m(0.5, NoiseConfig()))
    with pytest.raises(InputError, match="agree_tol and agree_tol_m both set"):
        config_from_dict({"online": {"agree_tol": 0.05, "agree_tol_m": 0.01}})
    with pytest.raises(InputError, match="voxel and voxel_m both set"):
        config_from_dict({"online": {"registration": {"voxel": 0.05, "voxel_m": 0.01}}})


K_SMALL = Intrinsics.from_fov(320, 240, 525.0)  # Kinect-like
T_WORLD_BLOCK = make_transform(np.eye(3), [0.0, 0.0, 0.015])  # the 3 cm high block on a table z = 0


def _small_block_frames(model: ObjectModel, n: int, seed: int) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(rgb, noisy depth m, T_cam_obj) of the block on a table, the camera walking an arc 0.5 m away."""
    r = SceneRenderer()
    r.add_posed_mesh(model.vertices, model.faces, T_WORLD_BLOCK)
    r.add_mesh(np.array([[-2, -2, 0], [2, -2, 0], [2, 2, 0], [-2, 2, 0]], float), np.array([[0, 1, 2], [0, 2, 3]]))
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        az = 0.5 + 0.02 * i
        T_wc = look_at([0.35 * np.cos(az), 0.35 * np.sin(az), 0.35], [0.0, 0.0, 0.015])
        res = r.render(K_SMALL.K, K_SMALL.width, K_SMALL.height, T_wc)
        depth = apply_depth_noise(res.depth, np.ones_like(res.depth), np.full(res.depth.shape, 0.5), NoiseConfig(), rng)
        out.append((np.zeros((*depth.shape, 3), np.uint8), depth, invert_transform(T_wc) @ T_WORLD_BLOCK))
    return out


def test_a_small_object_on_a_table_is_tracked_with_its_own_lengths_not_the_robots() -> None:
    block = small_block(7)
    frames = _small_block_frames(block, 6, seed=1)
    pts = block.sample_points(300)
    start = make_transform(np.eye(3), [0.004, -0.003, 0.003])  # 6 mm off

    def errors(cfg: OnlineConfig) -> list[float]:
        tracker = Tracker(block, None, cfg)
        tracker._T = frames[0][2] @ start
        out = []
        for rgb, depth, T_gt in frames[1:]:
            step = tracker.step(rgb, depth, K_SMALL.K)
            assert step.quality == "tracked", step.reason
            out.append(add(step.T_cam_obj, T_gt, pts))
        return out

    # measured: 0.11-0.17 mm with the block's own lengths (ICP 1.7 / 0.6 cm at 0.5 m, noise-floored)
    assert max(errors(FAST)) < 0.001
    # the robot's 4 / 1.5 cm and 2 cm margin take in the table: measured 2.1-7.5 mm off, and accepted
    robot = resolve_online(FAST, ROBOT_DIAMETER_M, ROBOT_RANGE_M, ROBOT_FOCAL_PX)
    assert max(errors(robot)) > 0.002
