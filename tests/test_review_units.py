"""selfpose review, pure parts: decisions and the selection file (read back by stage 4's
reader and applied by stage 4), per-frame quality records and their sorting/filtering, the
review clock and sidecar, the depth-residual colour map and the overlay drawing."""

from __future__ import annotations

import json

import numpy as np
import pytest

from selfpose.annotate.select import read_selection_file, select_predictions
from selfpose.config import AnnotateConfig
from selfpose.review.frames import frame_record, frame_records, sort_filter, with_decisions
from selfpose.review.images import (
    ACCEPTED_RGB,
    NO_DEPTH_RGB,
    axis_points,
    draw_overlay,
    residual_image,
    upscale_factor,
)
from selfpose.review.selection import (
    apply_decision,
    frame_decision,
    frame_range,
    load_selection,
    write_selection,
)
from selfpose.review.session import (
    ReviewClock,
    active_seconds,
    prior_seconds,
    review_summary,
    write_summary,
)

NAN = float("nan")


# --- decisions and the selection file ---------------------------------------------------

def test_range_is_inclusive_either_order_and_only_existing_frames():
    ids = [0, 1, 2, 4, 5, 9]
    assert frame_range(ids, 1, 5) == [1, 2, 4, 5]
    assert frame_range(ids, 5, 1) == [1, 2, 4, 5]
    assert frame_range(ids, 6, 8) == []


def test_decisions_merge_ranges_and_clear_without_touching_other_frames():
    sel = {3: {1: True, 2: False}, 8: True}
    s1 = apply_decision(sel, frame_range(range(10), 0, 4), False)
    assert s1 == {0: False, 1: False, 2: False, 3: False, 4: False, 8: True}
    assert sel == {3: {1: True, 2: False}, 8: True}  # input not mutated
    s2 = apply_decision(s1, [2, 8], None)
    assert s2 == {0: False, 1: False, 3: False, 4: False}
    s3 = apply_decision(s2, [4], True)
    assert s3[4] is True
    assert [frame_decision(sel, f) for f in (3, 8, 5)] == ["mixed", "accepted", "undecided"]
    assert frame_decision({3: {1: False, 2: False}}, 3) == "rejected"


def test_selection_file_is_what_stage_4_reads_and_applies(tmp_path):
    path = tmp_path / "out" / "selection.json"
    assert load_selection(path) == {}
    sel = apply_decision({12: {1: False, 2: True}}, [10, 2], False) | {5: True}
    write_selection(path, sel)
    raw = json.loads(path.read_text())
    assert list(raw) == ["2", "5", "10", "12"]  # ascending frame ids, as strings
    assert raw == {"2": False, "5": True, "10": False, "12": {"1": False, "2": True}}
    assert read_selection_file(path) == sel == load_selection(path)
    assert [p.name for p in path.parent.iterdir()] == ["selection.json"]  # no temp file left
    # stage 4 applies it: frame 2 dropped, frame 5 kept although the automatic rule rejects it
    pred = {"scene_id": "s", "inst_id": 0, "obj_id": 1, "confidence": 0.9, "mask_px": 5000,
            "mask_valid_depth_px": 5000}
    rows = select_predictions([pred | {"frame_id": 2}, pred | {"frame_id": 5, "confidence": 0.01},
                               pred | {"frame_id": 7}], AnnotateConfig(min_mask_px=150), read_selection_file(path))
    assert [(r["frame_id"], r["selected"]) for r in rows] == [(2, False), (5, True), (7, True)]
    assert rows[0]["reason"].startswith("manual: dropped") and rows[1]["reason"].startswith("manual: kept")


def test_rewriting_replaces_the_file_whole(tmp_path):
    path = tmp_path / "selection.json"
    write_selection(path, {i: False for i in range(50)})
    write_selection(path, {1: True})
    assert json.loads(path.read_text()) == {"1": True}


# --- per-frame records, sorting and filtering ---------------------------------------------

def _label(fid, obj=1, accepted=True, fit=0.8, depth=0.95, mv=0.003, reason=""):
    return {"frame_id": fid, "obj_id": obj, "accepted": accepted, "reject_reason": reason,
            "local_icp_fitness": fit, "global_icp_fitness": 0.9, "depth_inlier_fraction": depth,
            "multiview_agreement_m": mv, "depth_median_abs_residual_m": 0.001, "visib_fract": 0.9}


def test_frame_record_takes_the_worst_label_and_names_objects_in_reasons():
    r = frame_record(4, [_label(4, 1, fit=0.9, depth=0.99, mv=0.002),
                         _label(4, 2, accepted=False, fit=0.4, depth=0.5, mv=0.03, reason="label disagrees")])
    assert r["label_state"] == "partial" and r["n_accepted"] == 1 and r["n_labels"] == 2
    assert r["local_icp_fitness"] == 0.4 and r["depth_agreement"] == 0.5
    assert r["multiview_agreement_mm"] == pytest.approx(30.0)
    assert r["reject_reason"] == "obj 2: label disagrees"
    one = frame_record(5, [_label(5, fit=NAN, mv=NAN, accepted=False, reason="object out of view")])
    assert one["local_icp_fitness"] is None and one["multiview_agreement_mm"] is None
    assert one["label_state"] == "rejected" and one["reject_reason"] == "object out of view"


def _records():
    labels = {0: [_label(0, fit=0.7, depth=0.9)], 1: [_label(1, fit=0.9, depth=0.6, accepted=False, reason="x")],
              2: [_label(2, fit=NAN, depth=0.99)], 3: [_label(3, fit=0.7, depth=0.95)]}
    return with_decisions(frame_records(labels), {1: False, 3: True})


def test_sort_by_quality_ties_by_frame_and_missing_values_last():
    recs = _records()
    assert [r["frame_id"] for r in sort_filter(recs, "local_icp_fitness")] == [0, 3, 1, 2]
    assert [r["frame_id"] for r in sort_filter(recs, "local_icp_fitness", descending=True)] == [1, 0, 3, 2]
    assert [r["frame_id"] for r in sort_filter(recs, "depth_agreement")] == [1, 0, 3, 2]
    assert [r["frame_id"] for r in sort_filter(recs, "frame_id", descending=True)] == [3, 2, 1, 0]


def test_filters_by_label_state_decision_and_bounds():
    recs = _records()
    ids = lambda rs: [r["frame_id"] for r in rs]  # noqa: E731
    assert ids(sort_filter(recs, label_state="rejected")) == [1]
    assert ids(sort_filter(recs, label_state="accepted")) == [0, 2, 3]
    assert ids(sort_filter(recs, decision="undecided")) == [0, 2]
    assert ids(sort_filter(recs, decision="rejected")) == [1]
    assert ids(sort_filter(recs, field="depth_agreement", max_value=0.92)) == [0, 1]
    assert ids(sort_filter(recs, field="local_icp_fitness", min_value=0.75)) == [1]  # frame 2 has none
    assert ids(sort_filter(recs, field="local_icp_fitness")) == [0, 1, 2, 3]  # no bound: no filter
    for bad in ({"sort": "nope"}, {"label_state": "maybe"}, {"decision": "x"}, {"field": "nope", "max_value": 1}):
        with pytest.raises(ValueError):
            sort_filter(recs, **bad)


# --- review time and the sidecar ----------------------------------------------------------

def test_active_seconds_caps_idle_gaps():
    assert active_seconds([0.0, 2.0, 5.0, 500.0, 501.0], idle_cap_s=60.0) == pytest.approx(2 + 3 + 60 + 1)
    assert active_seconds([]) == 0.0 and active_seconds([3.0]) == 0.0
    c = ReviewClock(idle_cap_s=10.0, prior_s=100.0)
    for t, f in ((0.0, 1), (4.0, 2), (100.0, 2), (101.5, None)):
        c.tick(t, f)
    assert c.session_s == pytest.approx(4 + 10 + 1.5) and c.seconds == pytest.approx(115.5)
    assert c.frames_viewed == {1, 2}


def test_review_summary_counts_decided_frames_and_carries_over_seconds(tmp_path):
    sel_file = tmp_path / "selection.json"
    s = review_summary({0: True, 2: False, 3: {1: True, 2: False}, 99: False}, range(5), 30.0, 4, sel_file)
    assert (s["frames_total"], s["frames_reviewed"], s["frames_accepted"], s["frames_rejected"],
            s["frames_mixed"]) == (5, 3, 1, 1, 1)  # frame 99 is not in the output
    assert s["seconds_per_frame"] == pytest.approx(10.0) and s["frames_per_min"] == pytest.approx(6.0)
    assert prior_seconds(sel_file) == 0.0
    write_summary(sel_file, s)
    assert (tmp_path / "review_summary.json").is_file()
    assert prior_seconds(sel_file) == pytest.approx(30.0)
    assert prior_seconds(tmp_path / "other.json") == 0.0  # a sidecar of another selection file
    assert review_summary({}, range(3), 0.0, 0, sel_file)["frames_per_min"] is None


# --- images -------------------------------------------------------------------------------

def test_residual_colours_follow_the_sign_and_saturate_at_the_scale():
    d_label = np.zeros((4, 6), np.float32)
    d_label[1:3, 1:5] = 1.0
    d_obs = np.full((4, 6), 2.0, np.float32)
    d_obs[1, 1] = 1.0  # agrees
    d_obs[1, 2] = 1.05  # sensor sees 5 cm behind the label: saturated red
    d_obs[1, 3] = 0.95  # sensor sees something 5 cm in front: saturated blue
    d_obs[1, 4] = 1.005  # half the scale behind: pink
    d_obs[2, 1] = 0.0  # no observed depth under the label
    d_obs[0, 0] = 0.0  # no depth, no label
    img = residual_image(d_label, d_obs, scale_m=0.01)
    assert img.shape == (4, 6, 3) and img.dtype == np.uint8
    assert tuple(img[1, 1]) == (255, 255, 255)
    r, b = img[1, 2].astype(int), img[1, 3].astype(int)
    assert r[0] > 200 and r[1] < 80 and r[2] < 80
    assert b[2] > 200 and b[0] < 80
    assert 200 < img[1, 4, 0] and 120 < img[1, 4, 1] < 200
    assert tuple(img[2, 1]) == NO_DEPTH_RGB
    assert tuple(img[0, 0]) == (0, 0, 0)
    g = img[3, 3]
    assert g[0] == g[1] == g[2] and 0 < g[0] < 200  # outside the label: observed depth in grey


def test_axes_project_through_the_pinhole_model():
    K = np.array([[100.0, 0, 40.0], [0, 100.0, 30.0], [0, 0, 1]])
    T = np.eye(4)
    T[:3, 3] = [0, 0, 2.0]
    uv = axis_points(T, K, 0.2)
    np.testing.assert_allclose(uv, [[40, 30], [50, 30], [40, 40], [40, 30]], atol=1e-9)
    T[2, 3] = -1.0
    assert axis_points(T, K, 0.2) is None  # behind the camera


def test_overlay_outlines_the_mask_and_draws_axes_on_an_upscaled_image():
    rgb = np.full((20, 30, 3), 40, np.uint8)
    mask = np.zeros((20, 30), bool)
    mask[5:15, 8:20] = True
    s = upscale_factor(30, 90)
    assert s == 3
    img = draw_overlay(rgb, [(mask, ACCEPTED_RGB)], [np.array([[2.0, 2.0], [6.0, 2.0], [2.0, 6.0], [2.0, 2.0]])], s)
    assert img.shape == (60, 90, 3)
    green = np.all(np.abs(img.astype(int) - ACCEPTED_RGB) < 40, axis=2)
    assert green[15, 24:60].mean() > 0.8  # top edge of the mask (rows 5 * 3)
    assert not green[30, 40] and tuple(img[30, 40]) == (40, 40, 40)  # interior untouched
    assert img[7, 13, 0] > 150 and img[7, 13, 1] < 120  # x axis in red, right of the origin
