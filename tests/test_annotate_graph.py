"""Stage 6's drift handling: the camera correction of the object graph's first round and the
two odometry chains of the SLAM track."""

from __future__ import annotations

import numpy as np
from annotate_scene import make_scene
from hypothesis import given, settings
from hypothesis import strategies as st

from selfpose.annotate import collect, slam
from selfpose.annotate.objectgraph import Observation, camera_correction, observed_cameras
from selfpose.config import AnnotateConfig
from selfpose.geometry import axis_angle_to_matrix, invert_transform, make_transform, rotation_angle
from selfpose.metrics import ate_rmse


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
