"""Pairwise ICP check of a camera track against its own depth (selfpose/annotate/track_consistency.py),
on a small rendered orbit (tests/annotate_scene.py) with its ground-truth cameras."""

from __future__ import annotations

import numpy as np
import pytest
from annotate_scene import make_scene

from selfpose.annotate import collect
from selfpose.annotate.track_consistency import track_pair_shifts
from selfpose.config import AnnotateConfig
from selfpose.geometry import axis_angle_to_matrix, make_transform

CFG = AnnotateConfig()
KW = {"gap": 4, "every": 4}  # the default voxel (1 cm) and ICP distances (5 cm, 2 cm)


@pytest.fixture(scope="module")
def orbit(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("consistency")
    sc = make_scene(tmp, n_frames=17, arc_deg=26.0, seed=3, width=320, height=288, f=260.0)  # 4.6 mm pixels
    r1 = collect.run_collect(sc.scene_dir, tmp / "store", CFG)
    frames = [collect.load_frame(r, CFG) for r in collect.frame_rows(r1.ref("frames").path)]
    return frames, {f.frame_id: np.asarray(T) for f, T in zip(frames, sc.cams, strict=True)}


def test_the_true_cameras_need_almost_no_correction(orbit):
    frames, cams = orbit
    shifts = track_pair_shifts(frames, cams, **KW)
    assert len(shifts) == 4
    assert max(p.shift_m for p in shifts) < 0.004  # under one voxel
    assert max(p.shift_deg for p in shifts) < 0.3
    assert min(p.fitness for p in shifts) > 0.5


def test_a_camera_placed_off_is_corrected_by_about_its_error(orbit):
    frames, cams = orbit
    off = dict(cams)
    b = frames[4].frame_id  # the second frame of the first pair (frames 0 and 4)
    off[b] = cams[b] @ make_transform(axis_angle_to_matrix([0.0, 0.0, np.deg2rad(1.0)]), [0.02, 0.0, 0.0])
    shifts = {(p.a, p.b): p for p in track_pair_shifts(frames, off, **KW)}
    first = shifts[(frames[0].frame_id, b)]
    assert first.shift_m == pytest.approx(0.02, abs=0.005) and first.shift_deg == pytest.approx(1.0, abs=0.4)
    assert shifts[(b, frames[8].frame_id)].shift_m > 0.012  # b is the first frame of the next pair
    assert max(p.shift_m for k, p in shifts.items() if b not in k) < 0.004


def test_untracked_frames_are_left_out_and_bad_arguments_refused(orbit):
    frames, cams = orbit
    part = {k: v for k, v in cams.items() if k != frames[4].frame_id}
    assert len(track_pair_shifts(frames, part, **KW)) == 2
    with pytest.raises(ValueError, match="gap"):
        track_pair_shifts(frames, cams, gap=0)


def test_frame_pairs_follow_the_capture_order_and_the_summary_counts_them():
    from selfpose.annotate.track_consistency import PairShift, frame_pairs, shift_summary

    assert frame_pairs([5, 7, 9, 11, 13, 15], gap=2, every=3) == [(5, 9), (11, 15)]
    assert frame_pairs([1, 2], gap=2) == []
    with pytest.raises(ValueError, match="every"):
        frame_pairs([1, 2, 3], gap=1, every=0)
    s = shift_summary([PairShift(0, 1, 0.001 * k, 0.1, 0.9) for k in (1, 2, 3, 10)])
    assert s["pairs"] == 4 and s["median_shift_mm"] == pytest.approx(2.5) and s["p90_shift_mm"] > 3.0
    assert shift_summary([])["median_shift_mm"] is None
