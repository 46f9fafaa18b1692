"""Stage 6b's re-anchoring of the camera track onto the object, run by run."""

from __future__ import annotations

import numpy as np
import pytest

from selfpose.annotate.fusion import robust_pose
from selfpose.annotate.object_runs import (
    anchor_corrections,
    apply_corrections,
    blend_transforms,
    view_runs,
)
from selfpose.geometry import (
    axis_angle_to_matrix,
    invert_transform,
    look_at,
    make_transform,
    rotation_angle,
)


def _consensus(Ts):
    return robust_pose(Ts, 10.0, 0.012)


def _walk(n: int) -> dict[int, np.ndarray]:
    """True ``T_world_cam`` of a camera circling an object at the origin, 1.2 m away."""
    out = {}
    for f in range(n):
        a = np.radians(0.5 * f)
        eye = [1.2 * np.cos(a), 1.2 * np.sin(a), 0.5]
        out[f] = look_at(eye, [0.0, 0.0, 0.1])
    return out


def test_view_runs_cut_at_gaps():
    assert view_runs([5, 1, 2, 3, 30, 31, 50], 10) == [[1, 2, 3, 5], [30, 31], [50]]
    assert view_runs(range(10), 3, max_span=4) == [[0, 1, 2, 3], [4, 5, 6, 7], [8, 9]]
    with pytest.raises(ValueError):
        view_runs([1], 0)
    with pytest.raises(ValueError):
        view_runs([1], 1, max_span=0)


def test_blend_goes_from_a_to_b():
    A = make_transform(axis_angle_to_matrix([0, 0, 0.2]), [0.1, 0, 0])
    B = make_transform(axis_angle_to_matrix([0, 0.3, 0]), [0, 0.2, 0])
    np.testing.assert_allclose(blend_transforms(A, B, 0.0), A, atol=1e-12)
    np.testing.assert_allclose(blend_transforms(A, B, 1.0), B, atol=1e-12)
    M = blend_transforms(A, B, 0.5)
    ang = rotation_angle(A[:3, :3], B[:3, :3])
    assert rotation_angle(A[:3, :3], M[:3, :3]) == pytest.approx(ang / 2, rel=1e-6)


def test_a_run_seen_after_drift_is_put_back_onto_the_object():
    """The object is seen in frames 0-19 and 200-219; the track drifted 8 cm and 4 deg in
    between. The second run's cameras come back to the truth, the gap's frames part of the way,
    the first run's stay."""
    true = _walk(220)
    T_wo = make_transform(axis_angle_to_matrix([0, 0, 0.7]), [0.0, 0.0, 0.1])
    D = make_transform(axis_angle_to_matrix([0, np.radians(4), 0]), [0.08, -0.03, 0.02])
    cams = {f: (D @ T if f >= 100 else T) for f, T in true.items()}  # the drift appeared in the gap
    seen = list(range(20)) + list(range(200, 220))
    views = [(f, invert_transform(true[f]) @ T_wo) for f in seen]
    corr = anchor_corrections(views, cams, 15, 3, 10.0, 0.012, 0.3, consensus=_consensus)
    assert [(a, b) for a, b, _ in corr] == [(0, 19), (200, 219)]
    fixed = apply_corrections(cams, corr)
    for f in seen:
        np.testing.assert_allclose(fixed[f], true[f], atol=1e-9)
    mid = np.linalg.norm(fixed[110][:3, 3] - true[110][:3, 3])
    assert 0.0 < mid < np.linalg.norm(cams[110][:3, 3] - true[110][:3, 3])


def test_runs_that_agree_are_left_alone():
    true = _walk(120)
    T_wo = np.eye(4)
    views = [(f, invert_transform(true[f]) @ T_wo) for f in list(range(10)) + list(range(100, 110))]
    assert anchor_corrections(views, true, 15, 3, 10.0, 0.012, 0.3, consensus=_consensus) == []
    assert anchor_corrections(views[:10], true, 15, 3, 10.0, 0.012, 0.3, consensus=_consensus) == []  # one run
    assert apply_corrections(true, []) == true


def test_a_run_of_a_false_detection_elsewhere_moves_nothing():
    """A run that puts 'the object' a metre away (a false detection that stays put, seen in
    more views than either of the object's runs) is neither corrected nor the anchor."""
    true = _walk(320)
    T_wo = np.eye(4)
    T_false = make_transform(np.eye(3), [1.0, 0.5, 0.0])
    D = make_transform(np.eye(3), [0.06, 0.0, 0.0])
    cams = {f: (D @ T if f >= 150 else T) for f, T in true.items()}
    views = [(f, invert_transform(true[f]) @ T_wo) for f in range(20)]
    views += [(f, invert_transform(cams[f]) @ T_false) for f in range(100, 130)]  # stays put in the track
    views += [(f, invert_transform(true[f]) @ T_wo) for f in range(290, 310)]
    corr = anchor_corrections(views, cams, 15, 3, 10.0, 0.012, 0.3, consensus=_consensus)
    fixed = apply_corrections(cams, corr)
    for f in list(range(20)) + list(range(290, 310)):
        np.testing.assert_allclose(fixed[f], true[f], atol=1e-9)
    for f in range(100, 130):
        np.testing.assert_allclose(fixed[f], cams[f], atol=1e-9)


def test_a_track_drifting_while_the_object_stays_in_view_is_re_anchored_piece_by_piece():
    """The object is in view in every frame while the track drifts 1 mm a frame: with runs cut
    every 20 frames each piece comes back to within the drift of one piece; uncut, nothing moves."""
    true = _walk(120)
    T_wo = np.eye(4)
    cams = {f: make_transform(np.eye(3), [0.001 * f, 0.0, 0.0]) @ T for f, T in true.items()}
    views = [(f, invert_transform(true[f]) @ T_wo) for f in range(120)]
    assert anchor_corrections(views, cams, 15, 3, 10.0, 0.012, 0.3, consensus=_consensus) == []
    corr = anchor_corrections(views, cams, 15, 3, 10.0, 0.012, 0.3, consensus=_consensus, max_span=20)
    fixed = apply_corrections(cams, corr)
    before = max(np.linalg.norm(cams[f][:3, 3] - true[f][:3, 3]) for f in range(120))
    after = max(np.linalg.norm(fixed[f][:3, 3] - true[f][:3, 3]) for f in range(120))
    assert before > 0.1 and after < 0.025
