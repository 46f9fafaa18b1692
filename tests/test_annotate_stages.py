"""Each annotation stage on a small synthetic scene (tests/annotate_scene.py)."""

from __future__ import annotations

import shutil

import numpy as np
import open3d as o3d
import pytest
from annotate_scene import make_scene
from hypothesis import given, settings
from hypothesis import strategies as st

from selfpose.annotate import boxes, collect, icp, initial_pose, labels, select, slam
from selfpose.annotate.fusion import (
    FusedInstance,
    FusionState,
    confirmed_view_share,
    final_pose_rows,
    group_instances,
    pose_row,
    robust_pose,
)
from selfpose.annotate.modelset import prepare_models
from selfpose.annotate.registration import IndexedTarget, point_to_plane_icp
from selfpose.annotate.scale import resolve_lengths
from selfpose.config import ROBOT_DIAMETER_M, ROBOT_FOCAL_PX, ROBOT_RANGE_M, AnnotateConfig
from selfpose.errors import InputError
from selfpose.geometry import (
    axis_angle_to_matrix,
    invert_transform,
    make_transform,
    perturb_pose,
    transform_to_list,
)
from selfpose.io import bop
from selfpose.io.files import atomic_write_json
from selfpose.io.schemas import DETECTIONS, LOCAL_ICP, PREDICTIONS
from selfpose.io.store import read_table
from selfpose.metrics import add, ate_rmse

CFG = AnnotateConfig(icp_model_points=8000)
# the lengths the stages resolve for the robot at its typical range: what functions below a stage read
RCFG = resolve_lengths(CFG, ROBOT_DIAMETER_M, ROBOT_RANGE_M, ROBOT_FOCAL_PX)


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return make_scene(tmp_path_factory.mktemp("stages"), n_frames=16, arc_deg=40.0, seed=3)


@pytest.fixture(scope="module")
def models(scene):
    return prepare_models(scene.models_dir, CFG.icp_model_points)


@pytest.fixture(scope="module")
def staged(scene, models, tmp_path_factory):
    """Stages 1-5 run once; returns (store root, records)."""
    st_ = tmp_path_factory.mktemp("store")
    init = bop.read_scene_gt(scene.init_poses)
    r1 = collect.run_collect(scene.scene_dir, st_, CFG)
    fr = r1.ref("frames").path
    r2 = boxes.run_boxes(fr, st_, CFG, models, init_poses=init)
    r3 = initial_pose.run_initial_pose(fr, r2.ref("detections").path, st_, CFG, models, init_poses=init)
    r4 = select.run_select(fr, r3.ref("predictions").path, st_, CFG, models)
    r5 = icp.run_local_icp(fr, r3.ref("predictions").path, r4.ref("selection").path, st_, CFG, models)
    return st_, {"frames": r1, "boxes": r2, "pred": r3, "sel": r4, "icp": r5}


def test_collect_accepts_good_frames_and_rejects_bad_ones(scene, tmp_path):
    sd = tmp_path / "scene"
    shutil.copytree(scene.scene_dir, sd)
    (sd / "depth" / "000003.png").write_bytes(b"not a png")
    (sd / "depth" / "000005.png").unlink()
    bop.write_depth(sd, 7, np.zeros((144, 160)), 0.0001)
    bop.write_depth(sd, 9, np.ones((100, 100)), 0.0001)
    rows = {r["frame_id"]: r for r in collect.collect_frames(sd, CFG).to_pylist()}
    assert len(rows) == 16
    assert not rows[3]["accepted"] and "unreadable" in rows[3]["reject_reason"]
    assert not rows[5]["accepted"] and "missing" in rows[5]["reject_reason"]
    assert not rows[7]["accepted"] and "too little valid depth" in rows[7]["reject_reason"]
    assert not rows[9]["accepted"] and ("differs" in rows[9]["reject_reason"] or "intrinsics" in rows[9]["reject_reason"])
    assert sum(r["accepted"] for r in rows.values()) == 12


def test_corrupt_scene_camera_is_an_input_error(scene, tmp_path):
    sd = tmp_path / "scene"
    shutil.copytree(scene.scene_dir, sd)
    (sd / "scene_camera.json").write_text("{ broken")
    with pytest.raises(InputError, match="scene_camera.json"):
        collect.collect_frames(sd, CFG)


def test_boxes_from_init_poses_cover_the_object(scene, staged):
    info = bop.read_scene_gt_info(scene.scene_dir / "scene_gt_info.json")
    dets = read_table(staged[1]["boxes"].ref("detections").path).to_pylist()
    assert len(dets) == 16
    for d in dets:
        x, y, w, h = d["bbox"]
        gx, gy, gw, gh = info[d["frame_id"]][0].bbox_visib
        inter = max(0, min(x + w, gx + gw) - max(x, gx)) * max(0, min(y + h, gy + gh) - max(y, gy))
        assert inter / (gw * gh) > 0.8  # init poses are 15 deg / 2 cm off, the box still covers the object


def test_boxes_file_is_read_and_validated(tmp_path):
    good = tmp_path / "b.json"
    atomic_write_json(good, {"0": [{"obj_id": 1, "bbox": [1, 2, 30, 40]}]})
    assert boxes.read_boxes_file(good)[0][0]["bbox"] == [1.0, 2.0, 30.0, 40.0]
    bad = tmp_path / "bad.json"
    atomic_write_json(bad, {"0": [{"obj_id": 1, "bbox": [1, 2, -3, 4]}]})
    with pytest.raises(InputError, match="bbox"):
        boxes.read_boxes_file(bad)


def test_initial_masks_overlap_the_visible_object(scene, staged):
    from selfpose.annotate.masks import decode_mask
    from selfpose.metrics import mask_iou

    preds = read_table(staged[1]["pred"].ref("predictions").path, PREDICTIONS).to_pylist()
    ious = [mask_iou(decode_mask(p["mask_png"]), bop.read_mask(scene.scene_dir, p["frame_id"], 0, True))
            for p in preds]
    assert np.median(ious) > 0.6


def test_selection_auto_rules_and_manual_override(tmp_path):
    base = {"scene_id": "s", "inst_id": 0, "obj_id": 1, "confidence": 0.9, "mask_px": 500, "mask_valid_depth_px": 500}
    preds = [base | {"frame_id": 0}, base | {"frame_id": 1, "confidence": 0.1}, base | {"frame_id": 2, "mask_px": 0,
                                                                                        "mask_valid_depth_px": 0}]
    rows = select.select_predictions(preds, RCFG)
    assert [r["selected"] for r in rows] == [True, False, False]
    assert "confidence" in rows[1]["reason"] and "empty mask" in rows[2]["reason"]
    f = tmp_path / "sel.json"
    atomic_write_json(f, {"0": False, "1": {"1": True}, "2": True})
    rows = select.select_predictions(preds, RCFG, select.read_selection_file(f))
    assert [r["selected"] for r in rows] == [False, True, False]
    assert all(r["reason"].startswith("manual") for r in rows)
    atomic_write_json(f, {"0": "yes"})
    with pytest.raises(InputError):
        select.read_selection_file(f)


def test_local_icp_recovers_the_pose_from_15_degrees_off(scene, models, staged):
    gt = bop.read_scene_gt(scene.scene_dir / "scene_gt.json")
    rows = read_table(staged[1]["icp"].ref("local_icp").path, LOCAL_ICP).to_pylist()
    pts = models[1].eval_points
    before = [add(np.reshape(r["T_cam_obj_init"], (4, 4)), gt[r["frame_id"]][0].T_cam_obj, pts) for r in rows]
    after = [add(np.reshape(r["T_cam_obj"], (4, 4)), gt[r["frame_id"]][0].T_cam_obj, pts) for r in rows]
    assert np.median(before) > 0.03
    assert np.median(after) < 0.005
    assert all(r["converged"] for r in rows if r["fitness"] >= CFG.icp_min_fitness and r["reject_reason"] == "")


def test_local_icp_rejects_a_view_without_points(models):
    depth = np.zeros((50, 60), np.float32)
    K = np.array([[60.0, 0, 30], [0, 60, 25], [0, 0, 1]])
    T, res, reason = icp.local_icp(depth, K, np.ones_like(depth, bool), models[1], np.eye(4), RCFG)
    assert res is None and "too few" in reason


@settings(max_examples=15, deadline=None)
@given(st.lists(st.floats(-1, 1), min_size=6, max_size=6))
def test_point_to_plane_icp_recovers_small_motions(v):
    rng = np.random.default_rng(0)
    # three orthogonal planes: every motion is observable
    p = rng.uniform(-0.3, 0.3, (3000, 3))
    p[:1000, 0] = 0
    p[1000:2000, 1] = 0
    p[2000:, 2] = 0
    n = np.zeros_like(p)
    n[:1000, 0] = n[1000:2000, 1] = n[2000:, 2] = 1
    target = IndexedTarget.build(p, n)
    T_true = make_transform(axis_angle_to_matrix(np.array(v[:3]) * np.deg2rad(3)), np.array(v[3:]) * 0.01)
    src = (p[::3] - T_true[:3, 3]) @ T_true[:3, :3]  # source = inv(T_true) applied to target points
    T, fit, rmse = point_to_plane_icp(src, target, np.eye(4), (0.05, 0.01), 20)
    assert np.allclose(T, T_true, atol=1e-4)
    assert fit > 0.99


def test_robust_pose_rejects_outlier_views():
    rng = np.random.default_rng(1)
    T0 = make_transform(axis_angle_to_matrix([0.1, 0.2, 0.3]), [1.0, 2.0, 0.5])
    good = [perturb_pose(T0, rng, 0.5, 0.002) for _ in range(20)]
    bad = [perturb_pose(T0, rng, 40.0, 0.1) for _ in range(6)]
    T, inl = robust_pose(good + bad, 10.0, 0.03)
    assert inl[:20].all() and not inl[20:].any()
    assert np.linalg.norm(T[:3, 3] - T0[:3, 3]) < 0.002
    assert group_instances(good + [make_transform(np.eye(3), [5, 5, 5])], 0.5) == [0] * 20 + [1]


def test_confirmed_view_share_counts_the_confident_views_whose_local_pose_agrees(models):
    """Views 0-5 see the object where the global pose puts it, views 6-9 through a drifted
    camera (3 cm); view 10's local ICP is not confident and does not count."""
    model = next(iter(models.values()))
    T_wo = make_transform(axis_angle_to_matrix([0.2, -0.1, 0.3]), [0.1, 0.0, 1.2])
    cams, loc = {}, []
    for fid in range(11):
        T_wc = make_transform(axis_angle_to_matrix([0.0, 0.05 * fid, 0.0]), [0.02 * fid, 0.0, 0.0])
        T_co = invert_transform(T_wc) @ T_wo
        if 6 <= fid <= 9:
            T_wc = T_wc @ make_transform(np.eye(3), [0.03, 0.0, 0.0])  # the track drifted
        cams[fid] = T_wc
        loc.append({"frame_id": fid, "obj_id": model.model.obj_id, "T_cam_obj": transform_to_list(T_co),
                    "fitness": 0.5 if fid == 10 else 0.95})
    g = {"obj_id": model.model.obj_id, "T_world_obj": transform_to_list(T_wo)}
    share, n = confirmed_view_share(g, loc, cams, model, RCFG)
    assert n == 10 and share == pytest.approx(0.6)
    assert confirmed_view_share(g, [], cams, model, RCFG)[1] == 0


def test_a_better_confirmed_consensus_is_not_replaced_by_a_better_fitting_registration(models):
    """Ten confident views agree with the consensus pose; a registration 4 cm and 20 deg off
    (a model fitting part of the cloud) is confirmed by none: the consensus is kept."""
    from selfpose.annotate.fusion import FusionInputs, better_confirmed

    model = next(iter(models.values()))
    T_wo = make_transform(axis_angle_to_matrix([0.2, -0.1, 0.3]), [0.1, 0.0, 1.2])
    cams = {fid: make_transform(axis_angle_to_matrix([0.0, 0.05 * fid, 0.0]), [0.02 * fid, 0.0, 0.0])
            for fid in range(10)}
    loc = [{"frame_id": fid, "obj_id": model.model.obj_id, "fitness": 0.95,
            "T_cam_obj": transform_to_list(invert_transform(T_wc) @ T_wo)} for fid, T_wc in cams.items()]
    inp = FusionInputs("s", {}, [], cams, loc, [], False)
    consensus = pose_row("s", 0, model.model.obj_id, T_wo, T_wo, 10, 0, 0.29, 0.001, 1000)
    wrong = T_wo @ make_transform(axis_angle_to_matrix([np.deg2rad(20), 0, 0]), [0.04, 0, 0])
    registration = pose_row("s", 1, model.model.obj_id, wrong, wrong, 10, 0, 0.35, 0.001, 1000)
    assert better_confirmed([consensus], registration, inp, model, RCFG)
    assert not better_confirmed([registration], consensus, inp, model, RCFG)
    unseen = FusionInputs("s", {}, [], cams, [], [], False)  # no confident views: the fitness decides
    assert not better_confirmed([consensus], registration, unseen, model, RCFG)


def test_a_global_pose_that_no_confident_view_confirms_is_rejected(models):
    """Instance 0: 0 of 12 confident views confirm it (rejected); instance 1: 0 of 2 (fewer than
    min_instance_views to judge, kept); instance 2: 1 of 12 (kept); instance 3: 0 of 3 (rejected)."""
    model = next(iter(models.values()))
    rows = [pose_row("s", i, model.model.obj_id, np.eye(4), np.eye(4), 20, 0, 0.5, 0.001, 1000) for i in range(4)]
    fused = {i: FusedInstance(model, [], None) for i in range(4)}
    state = FusionState(rows, fused, {}, shares={0: (0.0, 12), 1: (0.0, 2), 2: (1 / 12, 12), 3: (0.0, 3)})
    out = final_pose_rows(state, RCFG)
    assert RCFG.min_instance_views == 3
    assert [g["accepted"] for g in out] == [False, True, True, False]
    assert out[0]["reject_reason"] == "no confident view confirms the global pose (0 of 12)"
    assert out[0]["n_confident_views"] == 12 and rows[0]["accepted"]  # the state's rows are left as they were


def test_a_landmark_the_pose_graph_barely_observed_is_rejected(models):
    """Instances the joint refinement observed in 0, 2 and 3 frames, and one that was no
    landmark: the first two are rejected (fewer than min_instance_views frames), the others
    kept; without the graph's depth check the counts decide nothing."""
    model = next(iter(models.values()))
    rows = [pose_row("s", i, model.model.obj_id, np.eye(4), np.eye(4), 20, 0, 0.5, 0.001, 1000) for i in range(4)]
    state = FusionState(rows, {i: FusedInstance(model, [], None) for i in range(4)}, {},
                        observed={0: 0, 1: 2, 2: 3})
    out = final_pose_rows(state, RCFG)
    assert [g["accepted"] for g in out] == [False, False, True, True]
    assert out[1]["reject_reason"] == "the pose graph observed it in 2 frames (< 3): a false detection"
    unchecked = final_pose_rows(state, RCFG.model_copy(update={"graph_depth_check": False}))
    assert all(g["accepted"] for g in unchecked)

def test_depth_check_rejects_a_label_that_disagrees_with_depth():
    d_model = np.zeros((40, 40), np.float32)
    d_model[10:30, 10:30] = 1.0
    ok = labels.depth_check(d_model, d_model + 0.002, RCFG)
    assert labels.reject_reason(ok, RCFG) == "" and ok["visib_fract"] == 1.0
    behind = labels.depth_check(d_model, np.full_like(d_model, 1.5), RCFG)  # sensor sees through the object
    assert "disagrees with observed depth" in labels.reject_reason(behind, RCFG)
    assert labels.reject_reason(labels.depth_check(np.zeros_like(d_model), d_model, RCFG), RCFG) == "object out of view"
    occluded = labels.depth_check(d_model, np.full_like(d_model, 0.5), RCFG)  # something in front: not visible
    assert occluded["px_count_visib"] == 0 and "barely visible" in labels.reject_reason(occluded, RCFG)


def test_a_label_far_from_its_views_confident_local_pose_is_rejected():
    """A camera that drifted along the surface passes the depth test; the view's own local ICP
    pose, when it fits the depth well, vetoes the label."""
    d_model = np.zeros((40, 40), np.float32)
    d_model[10:30, 10:30] = 1.0
    ok = labels.depth_check(d_model, d_model + 0.002, RCFG)
    far, near = RCFG.max_view_disagreement_m * 2, RCFG.max_view_disagreement_m / 2
    assert "local ICP pose" in labels.reject_reason(ok, RCFG, RCFG.view_check_min_fitness, far)
    assert labels.reject_reason(ok, RCFG, RCFG.view_check_min_fitness, near) == ""
    assert labels.reject_reason(ok, RCFG, RCFG.view_check_min_fitness - 0.1, far) == ""  # local ICP not confident
    assert labels.reject_reason(ok, RCFG) == ""  # no local ICP pose for this view


def test_a_label_with_a_fifth_of_its_pixels_off_the_depth_is_rejected():
    d_model = np.zeros((40, 40), np.float32)
    d_model[10:30, 10:30] = 1.0
    d_obs = d_model + 0.002
    d_obs[10:14, 10:30] += 3 * RCFG.agree_tolerance_m  # 20 % of the visible pixels lie behind the label's surface
    chk = labels.depth_check(d_model, d_obs, RCFG)
    assert chk["depth_inlier_fraction"] < CFG.min_depth_inlier_fraction
    assert "disagrees with observed depth" in labels.reject_reason(chk, RCFG)


def _frames(scene_dir, tmp):
    r1 = collect.run_collect(scene_dir, tmp, CFG)
    return [collect.load_frame(r, CFG) for r in collect.frame_rows(r1.ref("frames").path)]


def test_slam_tracks_the_synthetic_orbit(tmp_path):
    dense = make_scene(tmp_path / "dense", n_frames=30, arc_deg=25.0, seed=3)  # ~0.9 deg per frame
    frames = _frames(dense.scene_dir, tmp_path)
    p2p = CFG.model_copy(update={"odometry_method": "point_to_plane"})  # flat-shaded fixture: no texture
    track = slam.estimate_camera_poses(frames, p2p, "slam")
    ids = sorted(track.T_world_cam)
    assert len(ids) == 30 and not track.lost
    E = np.array([track.T_world_cam[i] for i in ids])
    G = np.array([dense.cams[i] for i in ids])
    assert ate_rmse(E, G) < 0.03
    plain = slam.frame_to_frame_track(frames, p2p)
    assert len(plain.T_world_cam) == 30
    one = slam.estimate_camera_poses(frames[:1], CFG, "slam")  # one frame: the camera is the world
    assert np.array_equal(one.T_world_cam[0], np.eye(4)) and one.source == "identity"


def test_a_frame_from_elsewhere_is_a_lost_track(scene, tmp_path):
    sd = tmp_path / "scene"
    shutil.copytree(scene.scene_dir, sd)
    bop.write_depth(sd, 8, np.full((144, 160), 0.6) + np.linspace(0, 0.3, 160)[None], 0.0001)  # a slanted wall
    frames = _frames(sd, tmp_path / "t")
    track = slam.estimate_camera_poses(frames, CFG.model_copy(update={"odometry_method": "point_to_plane"}), "slam")
    assert 8 in track.lost and "lost track" in track.lost[8]
    assert len(track.T_world_cam) == 15
    dev = slam.device_track(frames)
    assert len(dev.T_world_cam) == 16


def test_device_track_without_poses_is_recorded(scene):
    f = collect.Frame(0, None, np.ones((4, 4), np.float32), np.eye(3), None)
    tr = slam.device_track([f])
    assert tr.lost == {0: "no device camera pose in scene_camera.json"}
    assert invert_transform(np.eye(4)).shape == (4, 4)


class _Frames:
    """Stands in for fusion's FrameCache: small flat frames by id."""

    def peek(self, fid, with_rgb=True):
        return collect.Frame(fid, None, np.full((8, 8), 1.0, np.float32), np.array([[8.0, 0, 4], [0, 8.0, 4], [0, 0, 1]]),
                             None)


def test_a_joint_refinement_that_breaks_a_landmark_is_retried_with_the_most_seen_instance_then_dropped(models, monkeypatch):
    """Instance 0 (60 views) and a false instance 1 (10 views): the graph with both breaks them
    (fitness below global_min_fitness), so it is tried with instance 0 alone, kept when that
    holds (even a little less fit than before); when both tries break it the tracked cameras
    and the rows stay."""
    from dataclasses import replace

    from selfpose.annotate import fusion

    model = next(iter(models.values()))
    oid = model.model.obj_id
    rows = [pose_row("s", 0, oid, np.eye(4), np.eye(4), 60, 140, 0.43, 0.001, 5000),
            pose_row("s", 1, oid, np.eye(4), make_transform(np.eye(3), [0.5, 0, 0]), 10, 90, 0.50, 0.001, 900)]
    state = FusionState(rows, {i: FusedInstance(model, [], None) for i in range(2)}, {})
    cams = {0: np.eye(4), 1: make_transform(np.eye(3), [0.05, 0, 0])}
    inp = fusion.FusionInputs("s", {0: {}, 1: {}}, [], cams, [], [], False)
    moved = {f: make_transform(np.eye(3), [0.9, 0, 0]) @ T for f, T in cams.items()}
    calls = []

    def graph(fits):
        def refined(state, inp, landmarks, loaded, od, infos, cfg, consensus_priors=False):
            ids = tuple(sorted(i for i, _, _ in landmarks))
            calls.append(ids)
            assert consensus_priors == (len(calls) == 2)  # the retry's rescue starts: the consensus views
            new = [dict(g, fitness=fits[ids]) if g["instance"] in ids else dict(g) for g in state.rows]
            return replace(state, rows=new, cams=moved, n_obs=7)
        return refined

    assert RCFG.graph_min_fitness <= 0.43 and 0.2 < RCFG.global_min_fitness <= 0.40
    monkeypatch.setattr(fusion, "refined_with_landmarks", graph({(0, 1): 0.0, (0,): 0.40}))
    out = fusion.refine_jointly(state, inp, models, _Frames(), RCFG)
    assert calls == [(0, 1), (0,)] and out.n_obs == 7 and out.rows[0]["fitness"] == 0.40
    calls.clear()
    monkeypatch.setattr(fusion, "refined_with_landmarks", graph({(0, 1): 0.0, (0,): 0.2}))
    out = fusion.refine_jointly(state, inp, models, _Frames(), RCFG)
    assert calls == [(0, 1), (0,)] and out.n_obs == 0
    assert all(np.array_equal(out.cams[f], cams[f]) for f in cams) and out.rows == state.rows


@given(st.sets(st.integers(0, 60), max_size=40), st.sets(st.integers(0, 60), max_size=40), st.integers(1, 7))
@settings(max_examples=60, deadline=None)
def test_predicted_frames_are_every_kth_boxed_frame(frame_ids, boxed_ids, every):
    rows = [{"frame_id": f} for f in sorted(frame_ids, reverse=True)]
    by_frame = {f: [{"obj_id": 1}] for f in boxed_ids}
    got = [int(r["frame_id"]) for r in initial_pose.predicted_frames(rows, by_frame, every)]
    boxed = sorted(frame_ids & boxed_ids)
    assert got == boxed[::every]
    assert all(f in by_frame for f in got)
    if boxed:
        assert got[0] == boxed[0] and len(got) == -(-len(boxed) // every)


def test_predicted_frames_rejects_a_stride_below_one():
    with pytest.raises(ValueError, match="at least 1"):
        initial_pose.predicted_frames([], {}, 0)


class GtPredictor:
    """A pose predictor that returns the scene's ground-truth poses and records the frames
    (by their depth image) it is asked about."""

    def __init__(self, poses_by_depth: dict) -> None:
        self.poses_by_depth = poses_by_depth
        self.calls: list[int] = []

    def predict(self, rgb, depth_m, K, detections=()):  # noqa: ANN001
        from selfpose.annotate.protocols import PoseHypothesis

        fid, insts = self.poses_by_depth[depth_m.tobytes()]
        self.calls.append(fid)
        return [PoseHypothesis(i.obj_id, i.T_cam_obj, 0.9, None, list(d.bbox)) for i, d in zip(insts, detections, strict=True)]


@pytest.mark.parametrize("every", [1, 3])
def test_the_pose_model_runs_on_every_kth_boxed_frame(scene, models, staged, tmp_path, every):
    st_, rec = staged
    fr = rec["frames"].ref("frames").path
    gt = bop.read_scene_gt(scene.scene_dir / "scene_gt.json")
    rows = collect.frame_rows(fr)
    by_depth = {collect.load_frame(r, CFG).depth.tobytes(): (int(r["frame_id"]), gt[int(r["frame_id"])])
                for r in rows}
    pred = GtPredictor(by_depth)
    cfg = CFG.model_copy(update={"predict_every": every})
    r3 = initial_pose.run_initial_pose(fr, rec["boxes"].ref("detections").path, tmp_path, cfg, models,
                                       predictor=pred)
    table = read_table(r3.ref("predictions").path, PREDICTIONS).to_pylist()
    boxed = sorted({int(d["frame_id"]) for d in read_table(rec["boxes"].ref("detections").path, DETECTIONS).to_pylist()})
    assert pred.calls == boxed[::every]
    assert sorted({int(p["frame_id"]) for p in table}) == boxed[::every]
    assert r3.extra["n_frames_predicted"] == len(boxed[::every])


def test_the_retry_reuses_the_objects_registration_from_scratch(models, monkeypatch):
    """with_global_fallback forced twice on one object with one ``registrations`` memo (the
    fall-back, then the weak-confirmation retry, at the same unrefined cameras) registers the
    object once and appends the same pose both times; without the memo it registers twice."""
    from selfpose.annotate import fusion

    model = next(iter(models.values()))
    oid = model.model.obj_id
    cams = {fid: make_transform(np.eye(3), [0.02 * fid, 0.0, 0.0]) for fid in range(4)}
    preds = [{"frame_id": f, "inst_id": 0, "obj_id": oid, "T_cam_obj": transform_to_list(np.eye(4)),
              "confidence": 0.9, "mask_png": b""} for f in cams]
    inp = fusion.FusionInputs("s", {}, [], cams, [], preds, False)
    state = FusionState([], {}, {})
    T = make_transform(axis_angle_to_matrix([0.1, 0.2, 0.0]), [0.0, 0.1, 1.0])
    calls = []

    def register(mine, masks, cams_, frames, m, cfg):
        calls.append(len(mine))
        return T, T, 0.6, 0.001, [], o3d.geometry.PointCloud()

    monkeypatch.setattr(fusion, "register_from_scratch", register)
    memo: dict = {}
    first = fusion.with_global_fallback(state, inp, models, _Frames(), RCFG, frozenset({oid}), registrations=memo)
    again = fusion.with_global_fallback(first, inp, models, _Frames(), RCFG, frozenset({oid}), registrations=memo)
    assert calls == [4] and set(memo) == {oid}
    assert [g["accepted"] for g in again.rows] == [False, True]
    assert again.rows[0]["T_world_obj"] == again.rows[1]["T_world_obj"] == transform_to_list(T)
    fusion.with_global_fallback(state, inp, models, _Frames(), RCFG, frozenset({oid}))
    fusion.with_global_fallback(state, inp, models, _Frames(), RCFG, frozenset({oid}))
    assert calls == [4, 4, 4]


def test_an_instance_its_confident_views_refute_is_no_landmark_unless_most_seen(models, monkeypatch):
    """Instance 0 (most views) and 1 are refuted by their confident views at the tracked
    cameras, instance 2 is confirmed: the graph's landmarks are 0 (its object's most seen
    instance, kept whatever its views say) and 2, not 1."""
    from dataclasses import replace

    from selfpose.annotate import fusion

    model = next(iter(models.values()))
    oid = model.model.obj_id
    rows = [pose_row("s", i, oid, np.eye(4), make_transform(np.eye(3), [0.5 * i, 0, 0]), n, 0, 0.6, 0.001, 900)
            for i, n in enumerate((60, 20, 10))]
    state = FusionState(rows, {i: FusedInstance(model, [], None) for i in range(3)}, {})
    cams = {0: np.eye(4), 1: make_transform(np.eye(3), [0.05, 0, 0])}
    inp = fusion.FusionInputs("s", {0: {}, 1: {}}, [], cams, [], [], False)
    shares = {0: (0.0, 5), 1: (0.0, 5), 2: (1.0, 5)}
    monkeypatch.setattr(fusion, "confirmed_view_share", lambda g, loc, cams_, m, cfg: shares[g["instance"]])
    calls = []

    def refined(state, inp, landmarks, loaded, od, infos, cfg, consensus_priors=False):
        calls.append(tuple(sorted(i for i, _, _ in landmarks)))
        return replace(state, n_obs=3)

    monkeypatch.setattr(fusion, "refined_with_landmarks", refined)
    assert fusion.no_view_confirms(0.0, RCFG.min_instance_views, RCFG)
    assert not fusion.no_view_confirms(0.0, RCFG.min_instance_views - 1, RCFG)
    fusion.refine_jointly(state, inp, models, _Frames(), RCFG)
    assert calls == [(0, 2)]
    shares[1] = (0.5, 5)  # confirmed by half its views: a landmark again
    calls.clear()
    fusion.refine_jointly(state, inp, models, _Frames(), RCFG)
    assert calls == [(0, 1, 2)]
