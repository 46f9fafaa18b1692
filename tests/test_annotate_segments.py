"""SLAM track segments: a track that cannot be found again restarts as a new segment
(selfpose/annotate/slam.py), stage 6b ties the segments together through the object
(selfpose/annotate/fusion.py ``tie_segments_to_object``), and camera tracking alone keeps
the first segment (selfpose/annotate/camera_track.py ``first_segment_only``).

Synthetic: the rendered orbit of tests/annotate_scene.py walked forward, then a jump 42
degrees ahead along the orbit (a fast head turn with frames dropped), then walked on.
"""

from __future__ import annotations

import shutil

import numpy as np
import pyarrow.parquet as pq
import pytest
from annotate_scene import make_scene

from selfpose.annotate import collect, slam
from selfpose.annotate.camera_track import first_segment_only
from selfpose.annotate.collect import Frame
from selfpose.annotate.fusion import FusionInputs, tie_segments_to_object
from selfpose.annotate.modelset import prepare_models
from selfpose.annotate.pipeline import AnnotateInputs, run_annotation
from selfpose.annotate.scale import resolve_lengths
from selfpose.config import ROBOT_FOCAL_PX, ROBOT_RANGE_M, AnnotateConfig
from selfpose.geometry import (
    axis_angle_to_matrix,
    invert_transform,
    make_transform,
    rotation_angle,
    transform_to_list,
)
from selfpose.io import bop

CFG = AnnotateConfig(odometry_method="point_to_plane", relocalise=False, icp_model_points=4000)
JUMP = 28  # orbit frames skipped (1.5 deg each)


@pytest.fixture(scope="module")
def orbit(tmp_path_factory):
    """(frames, ground-truth T_world_cam per frame id, models) of a sequence: orbit frames
    0-11, then orbit frames 40-51 as frames 12-23."""
    tmp = tmp_path_factory.mktemp("segments")
    sc = make_scene(tmp, n_frames=52, arc_deg=76.5, seed=5)
    r1 = collect.run_collect(sc.scene_dir, tmp / "store", CFG)
    frames = [collect.load_frame(r, CFG) for r in collect.frame_rows(r1.ref("frames").path)]
    order = list(range(12)) + list(range(12 + JUMP, 24 + JUMP))
    seq = [Frame(n, frames[k].rgb, frames[k].depth, frames[k].K, None) for n, k in enumerate(order)]
    return seq, {n: sc.cams[k] for n, k in enumerate(order)}, prepare_models(sc.models_dir, CFG.icp_model_points)


def relative_errors(track, gt, ids) -> list[tuple[float, float]]:
    """(m, deg) of each frame's pose relative to the first of ``ids``, against the ground truth."""
    a = ids[0]
    out = []
    for f in ids:
        E = invert_transform(track.T_world_cam[a]) @ track.T_world_cam[f]
        G = invert_transform(gt[a]) @ gt[f]
        out.append((float(np.linalg.norm(E[:3, 3] - G[:3, 3])), float(np.rad2deg(rotation_angle(E[:3, :3], G[:3, :3])))))
    return out


def test_a_track_that_cannot_be_found_again_goes_on_in_a_new_segment(orbit):
    seq, gt, _ = orbit
    stuck = slam.estimate_camera_poses(seq, CFG.model_copy(update={"new_segment_after": 0}), "slam")
    after = list(range(12, 24))
    assert sum(f in stuck.T_world_cam for f in after) <= 2  # the test's own check: the jump loses the track
    track = slam.estimate_camera_poses(seq, CFG, "slam")
    assert all(f in track.T_world_cam for f in range(24)) and not track.lost  # the failed frames are placed backwards
    assert {track.segment_of(f) for f in range(12)} == {0}
    assert len({track.segment_of(f) for f in after}) == 1 and track.segment_of(12) != 0
    errs = relative_errors(track, gt, after)  # a segment's own frame: its relative poses are right
    assert max(e[0] for e in errs) < 0.02 and max(e[1] for e in errs) < 1.0
    rows = slam.track_to_rows("s", list(range(24)), track)
    assert [r["segment"] for r in rows] == [track.segment_of(f) for f in range(24)]
    # camera tracking alone has nothing to tie the segment with: its frames are lost, with the reason
    first = first_segment_only(track)
    assert sorted(first.T_world_cam) == list(range(12))
    assert all("track segment" in first.lost[f] for f in after)


def _views(cams_true, T_wo, obj_id, ids):
    return [{"frame_id": f, "inst_id": 0, "obj_id": obj_id, "converged": True, "fitness": 0.9,
             "T_cam_obj": transform_to_list(invert_transform(cams_true[f]) @ T_wo)} for f in ids]


def test_segments_are_tied_together_through_the_object_and_an_untied_one_loses_its_poses(orbit):
    _, gt, models = orbit
    oid = next(iter(models))
    T_wo = make_transform(axis_angle_to_matrix([0.0, 0.0, 0.4]), [0.05, -0.03, 0.0])
    X = make_transform(axis_angle_to_matrix([0.3, -0.2, 1.1]), [0.7, -0.4, 0.2])  # segment 1's own frame
    seg = {f: 0 if f < 12 else (1 if f < 22 else 2) for f in range(24)}
    cams = {f: gt[f] if seg[f] == 0 else X @ gt[f] for f in range(24)}
    rows = [{"frame_id": f, "tracked": True, "T_world_cam": transform_to_list(cams[f]), "reject_reason": "",
             "segment": seg[f], "source": "slam"} for f in range(24)]
    loc = _views(gt, T_wo, oid, range(24))
    loc = [r for r in loc if r["frame_id"] not in (22,)]  # segment 2: one view, fewer than min_instance_views
    inp = FusionInputs("s", {}, rows, cams, loc, [], False, {f: s for f, s in seg.items() if s})
    ocfg = resolve_lengths(CFG, models[oid].model.diameter_m, ROBOT_RANGE_M, ROBOT_FOCAL_PX)  # the object's gates
    out = tie_segments_to_object(inp, models, {}, ocfg)
    for f in range(22):  # segment 1 brought into segment 0's world (the larger one)
        assert np.allclose(out.cams[f], gt[f], atol=1e-6)
    assert 22 not in out.cams and 23 not in out.cams
    lost = {r["frame_id"]: r for r in out.camera_rows if not r["tracked"]}
    assert sorted(lost) == [22, 23] and all("not tied to the object" in r["reject_reason"] for r in lost.values())
    assert all(int(r["frame_id"]) < 22 for r in out.local_icp)
    one = FusionInputs("s", {}, rows[:12], {f: cams[f] for f in range(12)}, loc[:12], [], False)
    assert tie_segments_to_object(one, models, {}, ocfg) is one  # one segment: unchanged


def test_appended_chains_keep_their_segments_apart():
    eye = np.eye(4)
    a = slam.Chain({0: eye, 1: eye, 2: eye}, {}, {}, [], [0, 1, 2], eye, segments={2: 1})
    b = slam.Chain({3: eye, 4: eye, 5: eye}, {}, {}, [], [3, 4, 5], eye, segments={5: 1})
    # b's first segment goes on from a's frame 2 (segment 1); b's segment 1 comes after a's last
    assert slam.appended_segments(a, 2, b) == {2: 1, 3: 1, 4: 1, 5: 2}
    assert slam.appended_segments(a, 1, b) == {2: 1, 5: 2}


def jumped_scene(sc, order: list[int], dst) -> tuple:
    """A copy of make_scene's BOP scene ``sc`` with its frames ``order`` renumbered 0, 1, ...
    (images, cameras, ground truth and initial poses). Returns (scene dir, initial poses file)."""
    dst.mkdir(parents=True)
    cams, gt = bop.read_scene_camera(sc.scene_dir), bop.read_scene_gt(sc.scene_dir / "scene_gt.json")
    info, init = bop.read_scene_gt_info(sc.scene_dir / "scene_gt_info.json"), bop.read_scene_gt(sc.init_poses)
    for sub in ("rgb", "depth"):
        (dst / sub).mkdir()
        for n, k in enumerate(order):
            shutil.copy(sc.scene_dir / sub / f"{k:06d}.png", dst / sub / f"{n:06d}.png")
    bop.write_scene_camera(dst, {n: cams[k] for n, k in enumerate(order)})
    bop.write_scene_gt(dst / "scene_gt.json", {n: gt[k] for n, k in enumerate(order)})
    bop.write_scene_gt_info(dst / "scene_gt_info.json", {n: info[k] for n, k in enumerate(order)})
    return dst, bop.write_scene_gt(dst.parent / "init_poses.json", {n: init[k] for n, k in enumerate(order)})


def test_a_capture_whose_track_breaks_is_labelled_through_the_object(tmp_path):
    """Stages 1-7 on the jumped orbit with SLAM camera poses: the frames after the jump are
    a second segment, tied to the first by the object, and labelled as accurately; without
    segments they have no camera pose and no label."""
    sc = make_scene(tmp_path / "orbit", n_frames=52, arc_deg=76.5, seed=5)
    scene, init = jumped_scene(sc, list(range(12)) + list(range(12 + JUMP, 24 + JUMP)), tmp_path / "scenes" / "jump")

    def run(out, cfg):
        return run_annotation(AnnotateInputs(scene, sc.models_dir, out, init_poses=init, camera_poses="slam"), cfg)

    s = run(tmp_path / "out", CFG)
    acc = s["accuracy"]
    assert s["frames_labelled"] >= 22 and acc["share_add_below_1cm"] == 1.0 and acc["median_add_m"] < 0.003
    rows = pq.read_table(s["tables"]["camera_poses"]["path"]).to_pylist()
    assert {r["segment"] for r in rows if r["frame_id"] < 12} == {0}
    assert {r["segment"] for r in rows if r["frame_id"] >= 12 and r["tracked"]} == {1}
    stuck = run(tmp_path / "stuck", CFG.model_copy(update={"new_segment_after": 0}))
    assert stuck["frames_labelled"] <= 14
