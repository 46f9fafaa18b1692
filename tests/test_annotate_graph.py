"""Stage 6's object graph: the camera correction of its first round, its nodes, the depth
check of its object observations, and the two odometry chains of the SLAM track."""

from __future__ import annotations

import numpy as np
from annotate_scene import make_scene
from hypothesis import given, settings
from hypothesis import strategies as st

from selfpose.annotate import collect, slam
from selfpose.annotate.collect import Frame
from selfpose.annotate.fusion import FrameCache, depth_checked_views
from selfpose.annotate.modelset import PreparedModel
from selfpose.annotate.objectgraph import (
    Observation,
    between_nodes,
    camera_correction,
    chained_information,
    graph_node_positions,
    observation_rejected,
    observe,
    observed_cameras,
)
from selfpose.annotate.scale import resolve_lengths
from selfpose.camera import camera_rays
from selfpose.config import AnnotateConfig
from selfpose.geometry import (
    axis_angle_to_matrix,
    invert_transform,
    make_transform,
    rotation_angle,
    transform_to_list,
)
from selfpose.io.models import surface_points
from selfpose.metrics import ate_rmse
from selfpose.sim.robot import make_robot_model


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 10_000), st.floats(0.0, 0.1), st.floats(0.0, 5.0))
def test_camera_correction_recovers_a_common_drift(seed, shift_m, angle_deg):
    """Observations made from cameras that all drifted by the same D give C = inv(D)."""
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    D = make_transform(axis_angle_to_matrix(axis / np.linalg.norm(axis) * np.deg2rad(angle_deg)),
                       rng.normal(size=3) * shift_m)
    T_wo = make_transform(axis_angle_to_matrix(rng.normal(size=3)), rng.normal(size=3))
    true = {k: make_transform(axis_angle_to_matrix(rng.normal(size=3)), rng.normal(size=3)) for k in range(6)}
    cams = {k: D @ T for k, T in true.items()}  # the drifted track
    obs = [Observation(k, 0, invert_transform(true[k]) @ T_wo, 0.8, 0.002, np.eye(6)) for k in true]
    C = camera_correction(obs, cams, {0: T_wo})
    assert np.allclose(C @ D, np.eye(4), atol=1e-6)
    assert camera_correction([], cams, {0: T_wo}) is None


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 10_000))
def test_observed_cameras_start_where_their_observations_place_them(seed):
    """Each observed camera of a track drifted differently per frame moves to the camera its
    observations imply (two objects: both agree); an unobserved camera stays where it was."""
    rng = np.random.default_rng(seed)

    def pose(scale_m):
        return make_transform(axis_angle_to_matrix(rng.normal(size=3) * 0.05), rng.normal(size=3) * scale_m)

    objects = {0: pose(1.0), 1: pose(1.0)}
    true = {k: pose(1.0) for k in range(5)}
    cams = {k: pose(0.03) @ T for k, T in true.items()}  # a different drift in every frame
    obs = [Observation(k, i, invert_transform(true[k]) @ T_wo, 0.8, 0.002, np.eye(6))
           for k in range(4) for i, T_wo in objects.items() if k or i == 0]
    out = observed_cameras(obs, cams, objects)
    for k in range(4):
        assert np.allclose(out[k], true[k], atol=1e-6)
    assert np.array_equal(out[4], cams[4])


def test_graph_nodes_are_the_observed_frames_the_ends_and_segment_changes():
    ids = list(range(10, 20))  # segment 0 up to frame 14, segment 1 from frame 15: the join between positions 4 and 5
    assert graph_node_positions(ids, {12, 15}, {4}) == [0, 2, 4, 5, 9]
    assert graph_node_positions(ids, set(ids), set()) == list(range(10))


def test_chained_information_adds_the_steps_covariances():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(6, 6))
    info = A @ A.T + 6 * np.eye(6)
    assert np.array_equal(chained_information([info]), info)
    assert np.allclose(chained_information([info] * 4), info / 4)
    assert np.allclose(chained_information([info, 3 * info]), info * 0.75)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 10_000))
def test_frames_between_nodes_follow_the_nodes_along_the_track(seed):
    """Node frames take their solved poses; where the solved nodes share one world correction,
    every frame between them gets it too; between two different corrections the frames move
    from one to the other (each stays between its two carried poses)."""
    rng = np.random.default_rng(seed)

    def pose(angle, shift):
        axis = rng.normal(size=3)
        return make_transform(axis_angle_to_matrix(axis / np.linalg.norm(axis) * angle), rng.normal(size=3) * shift)

    ids = list(range(8))
    cams = {k: pose(0.3, 1.0) for k in ids}
    nodes = [0, 3, 7]
    C = pose(0.1, 0.05)
    out = between_nodes(ids, nodes, {ids[p]: C @ cams[ids[p]] for p in nodes}, cams)
    for k in ids:
        assert np.allclose(out[k], C @ cams[k], atol=1e-9)
    D = pose(0.1, 0.05)
    solved = {0: C @ cams[0], 3: D @ cams[3], 7: D @ cams[7]}
    out = between_nodes(ids, nodes, solved, cams)
    assert all(np.array_equal(out[k], solved[k]) for k in (0, 3, 7))
    for k in (1, 2):
        a, b = C @ cams[k], D @ cams[k]
        gap = np.linalg.norm(a[:3, 3] - b[:3, 3])
        assert np.linalg.norm(out[k][:3, 3] - a[:3, 3]) <= gap * k / 3 + 1e-9
        assert np.linalg.norm(out[k][:3, 3] - b[:3, 3]) <= gap * (3 - k) / 3 + 1e-9
        assert rotation_angle(out[k][:3, :3], a[:3, :3]) <= rotation_angle(a[:3, :3], b[:3, :3]) + 1e-9


def test_two_odometry_chains_track_like_one(tmp_path):
    """With two workers the sequence's halves are tracked at once and joined: every frame
    tracked, and the trajectory as good as the single chain's."""
    sc = make_scene(tmp_path / "orbit", n_frames=30, arc_deg=25.0, seed=3)
    cfg = AnnotateConfig(icp_model_points=8000, odometry_method="point_to_plane")
    rows = collect.frame_rows(collect.run_collect(sc.scene_dir, tmp_path / "t", cfg).ref("frames").path)
    frames = [collect.load_frame(r, cfg) for r in rows]
    G = np.array([sc.cams[f.frame_id] for f in frames])
    errs = {}
    for workers in (1, 2):
        track = slam.estimate_camera_poses(frames, cfg.model_copy(update={"workers": workers}), "slam")
        assert len(track.T_world_cam) == 30 and not track.lost
        E = np.array([track.T_world_cam[f.frame_id] for f in frames])
        errs[workers] = ate_rmse(E, G)
        rel = invert_transform(E[14]) @ E[15]  # the join between the halves is a plausible step
        rel_gt = invert_transform(G[14]) @ G[15]
        assert np.linalg.norm(rel[:3, 3] - rel_gt[:3, 3]) < 0.01
        assert np.rad2deg(rotation_angle(rel[:3, :3], rel_gt[:3, :3])) < 1.0
    assert errs[2] < 0.03 and errs[2] < errs[1] + 0.01



def _robot_and_plane():
    """The robot 2.4 m ahead, seen obliquely from above: (model, cfg, T_cam_obj, a start 8 mm
    off, the frame that shows it, a frame where it is gone and only a plane against its top
    face remains)."""
    K = np.array([[250.0, 0, 160], [0, 250.0, 144], [0, 0, 1]])
    W, H = 320, 288
    robot = make_robot_model()
    m = PreparedModel(robot, *surface_points(robot, 20000, 0))
    cfg = resolve_lengths(AnnotateConfig(), robot.diameter_m, 2.4, 250.0)
    T = make_transform(axis_angle_to_matrix(np.array([-2.2, 0.3, 0.2])), np.array([0.05, -0.02, 2.4]))
    T_pred = T @ make_transform(axis_angle_to_matrix(np.deg2rad([0.5, -0.5, 0.3])), np.array([0.006, -0.004, 0.003]))
    seen = Frame(0, None, m.raycaster.depth(K, W, H, T, [0, 0, W, H]), K, None)
    normal, on_top = T[:3, 2], T[:3, :3] @ [0.0, 0.0, m.points[:, 2].max()] + T[:3, 3]
    t = (on_top @ normal) / (camera_rays(K, W, H) @ normal)  # each pixel's ray meets the plane at depth t (z = 1)
    plane = Frame(1, None, np.where(t > 0, t, 0.0).astype(np.float32), K, None)
    return m, cfg, T, T_pred, seen, plane


def test_an_observation_of_clutter_where_the_object_is_not_is_rejected():
    """Where the frame shows the robot, ICP from 8 mm off observes it. Where only a plane
    against its top face remains, ICP pulls the model behind the plane onto the few points
    near its outline and passes its fitness gate; the depth check rejects that observation:
    at that pose the robot would be hidden."""
    m, cfg, T, T_pred, seen, plane = _robot_and_plane()
    K, (H, W) = seen.K, seen.depth.shape
    box = [100, 90, 80, 60]  # a box's depth is the whole image's, inside the box
    part = m.raycaster.depth(K, W, H, T, box)
    assert np.allclose(part[90:150, 100:180], seen.depth[90:150, 100:180], atol=1e-6)
    assert (seen.depth[90:150, 100:180] > 0).any() and not part[:90].any() and not part[:, :100].any()
    got = observe(seen, m, m.indexed, T_pred, cfg)
    assert got is not None and np.linalg.norm(got[0][:3, 3] - T[:3, 3]) < 0.002
    assert observation_rejected(seen, m, got[0], cfg) == ""
    unchecked = observe(plane, m, m.indexed, T_pred, cfg.model_copy(update={"graph_depth_check": False}))
    assert unchecked is not None and unchecked[1] >= cfg.icp_min_fitness
    assert observation_rejected(plane, m, unchecked[0], cfg).startswith("object barely visible")
    assert observe(plane, m, m.indexed, T_pred, cfg) is None


def test_the_weak_confirmation_check_counts_only_views_that_explain_their_depth():
    """depth_checked_views keeps a confident local pose that fits its frame, drops one that
    the plane's frame does not show (the clutter fit above) and one below the confidence."""
    m, cfg, T, T_pred, seen, plane = _robot_and_plane()
    clutter = observe(plane, m, m.indexed, T_pred, cfg.model_copy(update={"graph_depth_check": False}))[0]
    frames = FrameCache({}, cfg)
    frames.keep(0, seen)
    frames.keep(1, plane)
    rows = [{"frame_id": 0, "obj_id": 1, "fitness": 0.95, "T_cam_obj": transform_to_list(T)},
            {"frame_id": 1, "obj_id": 1, "fitness": 0.95, "T_cam_obj": transform_to_list(clutter)},
            {"frame_id": 0, "obj_id": 1, "fitness": 0.5, "T_cam_obj": transform_to_list(T)}]
    assert depth_checked_views(rows, frames, {1: m}, cfg) == rows[:1]
