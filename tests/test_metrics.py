"""Metrics of docs/architecture.md §6 against values worked out by hand, plus hypothesis properties."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from selfpose.geometry import (
    axis_angle_to_matrix,
    invert_transform,
    make_transform,
    random_rotation,
)
from selfpose.metrics import (
    accuracy_below,
    accuracy_threshold_curve,
    add,
    adds,
    align_trajectories,
    ate_rmse,
    box_iou,
    label_similarity,
    mask_iou,
    pose_error,
    rotation_error_deg,
    rpe,
    translation_error,
    vocap_auc,
)

seeds = st.integers(0, 2**32 - 1)
errors_st = st.lists(st.floats(0.0, 0.3, allow_nan=False), min_size=1, max_size=30)
CUBE = np.array([[x, y, z] for x in (-0.05, 0.05) for y in (-0.05, 0.05) for z in (-0.05, 0.05)])


def random_pose(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return make_transform(random_rotation(rng), rng.uniform(-1, 1, 3) + [0, 0, 2])


def random_points(seed: int, n: int = 50) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-0.1, 0.1, (n, 3))


def trajectory(n: int = 12) -> np.ndarray:
    """(n, 4, 4) T_world_cam of a camera walking a curved, rotating path."""
    out = []
    for i in range(n):
        a = 0.3 * i
        R = axis_angle_to_matrix([0.05 * i, 0.0, a])
        out.append(make_transform(R, [np.cos(a) * 2, np.sin(a) * 2, 0.1 * i]))
    return np.stack(out)


# -- ADD / ADD-S -------------------------------------------------------------------


def test_add_of_pure_translation_is_the_translation() -> None:
    T_gt = make_transform(axis_angle_to_matrix([0.2, 0.1, 0.3]), [0.1, 0, 1.0])
    T_est = T_gt.copy()
    T_est[:3, 3] += [0.0, 0.01, 0.0]
    assert add(T_est, T_gt, CUBE) == pytest.approx(0.01)
    assert translation_error(T_est, T_gt) == pytest.approx(0.01)
    assert rotation_error_deg(T_est, T_gt) == pytest.approx(0.0, abs=1e-6)


def test_add_of_rotation_hand_value() -> None:
    # Points at radius 0.1 in the xy-plane rotated 90 deg about z move by 0.1 * sqrt(2).
    pts = np.array([[0.1, 0, 0], [0, 0.1, 0], [-0.1, 0, 0], [0, -0.1, 0]])
    T_gt = np.eye(4)
    T_est = make_transform(axis_angle_to_matrix([0, 0, np.pi / 2]), [0, 0, 0])
    assert add(T_est, T_gt, pts) == pytest.approx(0.1 * np.sqrt(2))
    # The set is symmetric under that rotation: ADD-S is 0.
    assert adds(T_est, T_gt, pts) == pytest.approx(0.0, abs=1e-12)
    assert rotation_error_deg(T_est, T_gt) == pytest.approx(90.0)


def test_adds_of_180_deg_rotation_of_symmetric_set_is_zero() -> None:
    T_gt = make_transform(np.eye(3), [0.0, 0.0, 1.0])
    T_est = make_transform(axis_angle_to_matrix([np.pi, 0, 0]), [0.0, 0.0, 1.0])
    assert adds(T_est, T_gt, CUBE) == pytest.approx(0.0, abs=1e-12)
    assert add(T_est, T_gt, CUBE) > 0.05
    assert pose_error(T_est, T_gt, CUBE, symmetric=True) == pytest.approx(0.0, abs=1e-12)
    assert pose_error(T_est, T_gt, CUBE, symmetric=False) == add(T_est, T_gt, CUBE)


@given(seeds)
def test_add_of_identical_poses_is_zero(seed: int) -> None:
    T = random_pose(seed)
    pts = random_points(seed)
    assert add(T, T, pts) == pytest.approx(0.0, abs=1e-12)
    assert adds(T, T, pts) == pytest.approx(0.0, abs=1e-12)


@given(seeds, seeds)
def test_adds_at_most_add(seed_a: int, seed_b: int) -> None:
    pts = random_points(seed_a)
    T_gt, T_est = random_pose(seed_a), random_pose(seed_b)
    assert adds(T_est, T_gt, pts) <= add(T_est, T_gt, pts) + 1e-12


@given(seeds, seeds)
def test_add_is_invariant_to_a_common_camera_motion(seed_a: int, seed_b: int) -> None:
    pts = random_points(seed_a)
    T_gt, T_est, M = random_pose(seed_a), random_pose(seed_b), random_pose(seed_a ^ seed_b)
    assert add(M @ T_est, M @ T_gt, pts) == pytest.approx(add(T_est, T_gt, pts), rel=1e-9, abs=1e-12)


# -- accuracy and AUC --------------------------------------------------------------


def test_accuracy_below_hand_values() -> None:
    assert accuracy_below([0.01, 0.019, 0.02, 0.05]) == 0.5  # strict < 2 cm
    assert accuracy_below([0.01, np.nan, np.inf, 0.03]) == 0.25  # misses count as failures
    assert accuracy_below([]) == 0.0
    assert accuracy_below([0.04], threshold_m=0.05) == 1.0


def test_vocap_auc_hand_values() -> None:
    # The YCB-Video toolbox VOCap: mrec = [0, d_1..d_n, 0.1], mpre = [0, 1/n..n/n, 1],
    # area = sum over i of (mrec_i - mrec_{i-1}) * mpre_i, /0.1, x100. The step takes the
    # accuracy at the right end of each interval, so for one error d:
    #   [0.05]: mrec = [0, .05, .1], mpre = [0, 1, 1]: (.05 * 1 + .05 * 1) / .1 = 100.
    # (The exact area under acc(t) = 1[t >= 0.05] would be 50; see the curve test below.)
    assert vocap_auc([0.05]) == pytest.approx(100.0)
    # [0.02, 0.06]: mrec = [0, .02, .06, .1], mpre = [0, .5, 1, 1]:
    #   (.02 * .5 + .04 * 1 + .04 * 1) / .1 = 90.
    assert vocap_auc([0.06, 0.02]) == pytest.approx(90.0)
    # [0.01, 0.02, 0.04, 0.08]: .01*.25 + .01*.5 + .02*.75 + .04*1 + .02*1 = .0825 -> 82.5.
    assert vocap_auc([0.08, 0.01, 0.04, 0.02]) == pytest.approx(82.5)


def test_vocap_auc_with_misses() -> None:
    # A miss (NaN), an infinite error and an error above 0.1 m all count as infinite:
    # [0.02, miss]: mrec = [0, .02, .1], mpre = [0, .5, .5]: (.01 + .04) / .1 = 50.
    assert vocap_auc([0.02, np.nan]) == pytest.approx(50.0)
    assert vocap_auc([0.02, np.inf]) == pytest.approx(50.0)
    assert vocap_auc([0.02, 0.25]) == pytest.approx(50.0)
    # An error of exactly 0.1 is kept: mrec = [0, .02, .1, .1], mpre = [0, .5, 1, 1]:
    # .02*.5 + .08*1 = .09 -> 90.
    assert vocap_auc([0.02, 0.1]) == pytest.approx(90.0)
    assert vocap_auc([np.nan, np.nan]) == 0.0
    assert vocap_auc([0.5]) == 0.0
    assert vocap_auc([]) == 0.0


def test_accuracy_threshold_curve_hand_values() -> None:
    t, acc = accuracy_threshold_curve([0.05], n_points=11)
    np.testing.assert_allclose(t, np.linspace(0, 0.1, 11))
    np.testing.assert_allclose(acc, [0, 0, 0, 0, 0, 1, 1, 1, 1, 1, 1])
    t, acc = accuracy_threshold_curve([0.05, np.nan], n_points=1001)
    # Exact area under acc(t) on [0, 0.1] for one hit at 5 cm of two: 0.5 * 0.05 / 0.1 = 25 %.
    assert np.trapezoid(acc, t) / 0.1 * 100 == pytest.approx(25.0, abs=0.1)
    _, acc0 = accuracy_threshold_curve([])
    assert np.all(acc0 == 0)


@given(st.integers(1, 40))
def test_auc_of_all_zero_errors_is_100(n: int) -> None:
    assert vocap_auc(np.zeros(n)) == pytest.approx(100.0)


@given(errors_st)
def test_auc_in_range(errors: list[float]) -> None:
    assert 0.0 <= vocap_auc(errors) <= 100.0 + 1e-9


@given(errors_st, st.data())
def test_auc_monotone_when_errors_shrink(errors: list[float], data: st.DataObject) -> None:
    e = np.asarray(errors)
    factors = np.asarray(data.draw(st.lists(st.floats(0.0, 1.0), min_size=len(e), max_size=len(e))))
    shrunk = e * factors
    assert vocap_auc(shrunk) >= vocap_auc(e) - 1e-9
    assert accuracy_below(shrunk) >= accuracy_below(e)


@given(errors_st)
def test_auc_is_order_invariant(errors: list[float]) -> None:
    assert vocap_auc(errors) == pytest.approx(vocap_auc(list(reversed(errors))))


def test_label_similarity() -> None:
    poses = np.stack([random_pose(s) for s in range(4)])
    assert label_similarity(poses, poses, CUBE) == pytest.approx(100.0)
    missing = poses.copy()
    missing[1] = np.nan
    moved = poses.copy()
    moved[:, :3, 3] += [0.05, 0, 0]  # ADD = 0.05 for every instance
    assert label_similarity(missing, poses, CUBE) == pytest.approx(vocap_auc([0, np.inf, 0, 0]))
    assert label_similarity(moved, poses, CUBE) == pytest.approx(vocap_auc([0.05] * 4))


# -- boxes and masks ---------------------------------------------------------------


def test_box_iou_hand_values() -> None:
    # Two 2x2 boxes overlapping by half: intersection 2, union 6.
    assert box_iou([0, 0, 2, 2], [1, 0, 2, 2]) == pytest.approx(1 / 3)
    assert box_iou([0, 0, 2, 2], [0, 0, 2, 2]) == pytest.approx(1.0)
    assert box_iou([0, 0, 2, 2], [2, 0, 2, 2]) == 0.0  # touching edges
    assert box_iou([0, 0, 4, 4], [1, 1, 2, 2]) == pytest.approx(4 / 16)  # contained
    assert box_iou([0, 0, 0, 2], [0, 0, 2, 2]) == 0.0  # empty box
    assert box_iou([-1, -1, -1, -1], [0, 0, 2, 2]) == 0.0  # BOP's empty bbox


box_st = st.tuples(
    st.floats(-50, 50), st.floats(-50, 50), st.floats(0.1, 60), st.floats(0.1, 60)
)


@given(box_st, box_st)
def test_box_iou_symmetric_and_bounded(a: tuple, b: tuple) -> None:
    iou = box_iou(a, b)
    assert 0.0 <= iou <= 1.0 + 1e-12
    assert iou == pytest.approx(box_iou(b, a))
    assert box_iou(a, a) == pytest.approx(1.0)


def test_mask_iou_hand_values() -> None:
    a = np.zeros((4, 4), dtype=bool)
    b = np.zeros((4, 4), dtype=bool)
    a[:2, :2] = True  # 4 pixels
    b[:2, 1:3] = True  # 4 pixels, 2 shared
    assert mask_iou(a, b) == pytest.approx(2 / 6)
    assert mask_iou(a, a) == 1.0
    assert mask_iou(a, ~a) == 0.0
    assert mask_iou(np.zeros((3, 3)), np.zeros((3, 3))) == 1.0


@given(seeds)
def test_mask_iou_symmetric_and_bounded(seed: int) -> None:
    rng = np.random.default_rng(seed)
    a, b = rng.random((8, 9)) < 0.4, rng.random((8, 9)) < 0.6
    iou = mask_iou(a, b)
    assert 0.0 <= iou <= 1.0 and iou == mask_iou(b, a)


# -- trajectories ------------------------------------------------------------------


def test_ate_of_rigidly_moved_trajectory_is_zero() -> None:
    G = trajectory()
    M = make_transform(axis_angle_to_matrix([0.4, -1.0, 2.0]), [5.0, -3.0, 1.0])
    E = np.einsum("ij,njk->nik", M, G)
    assert ate_rmse(E, G) == pytest.approx(0.0, abs=1e-9)
    T = align_trajectories(E[:, :3, 3], G[:, :3, 3])
    np.testing.assert_allclose(T, invert_transform(M), atol=1e-9)


def test_ate_hand_value() -> None:
    # Reference: the corners of a 2 m square in z = 0. Estimate: each corner 1 cm off the
    # plane, +z on one diagonal and -z on the other. The offsets have zero mean and no
    # correlation with x or y, so the best rigid alignment is the identity and ATE = 1 cm.
    corners = [(1, 1), (1, -1), (-1, -1), (-1, 1)]
    G = np.stack([make_transform(np.eye(3), [x, y, 0.0]) for x, y in corners])
    E = G.copy()
    E[:, 2, 3] = 0.01 * np.array([x * y for x, y in corners])
    assert ate_rmse(E, G) == pytest.approx(0.01, rel=1e-9)
    np.testing.assert_allclose(align_trajectories(E[:, :3, 3], G[:, :3, 3]), np.eye(4), atol=1e-12)
    assert ate_rmse(E[:1], G[:1]) == 0.0


@given(seeds)
def test_ate_invariant_to_rigid_transform_of_estimate(seed: int) -> None:
    rng = np.random.default_rng(seed)
    G = trajectory()
    E = G.copy()
    E[:, :3, 3] += rng.normal(scale=0.02, size=(len(G), 3))
    M = make_transform(random_rotation(rng), rng.uniform(-5, 5, 3))
    E_moved = np.einsum("ij,njk->nik", M, E)
    assert ate_rmse(E_moved, G) == pytest.approx(ate_rmse(E, G), rel=1e-6, abs=1e-10)
    assert rpe(E_moved, G)[0] == pytest.approx(rpe(E, G)[0], rel=1e-6, abs=1e-10)


def test_rpe_of_constant_world_offset_is_zero() -> None:
    G = trajectory()
    M = make_transform(axis_angle_to_matrix([0, 0, 0.7]), [1.0, 2.0, 3.0])
    t_err, r_err = rpe(np.einsum("ij,njk->nik", M, G), G)
    assert t_err == pytest.approx(0.0, abs=1e-9)
    assert r_err == pytest.approx(0.0, abs=1e-5)


def test_rpe_of_constant_drift_per_step() -> None:
    # The estimate drifts 1 cm along world x per frame and 1 deg about z per frame
    # on a reference that stands still: every relative motion is off by exactly that.
    n = 8
    G = np.stack([np.eye(4)] * n)
    E = np.stack([make_transform(axis_angle_to_matrix([0, 0, np.deg2rad(i)]), [0.01 * i, 0, 0]) for i in range(n)])
    t_err, r_err = rpe(E, G)
    assert t_err == pytest.approx(0.01)
    assert r_err == pytest.approx(1.0)
    t2, r2 = rpe(E, G, delta=2)
    assert t2 == pytest.approx(0.02) and r2 == pytest.approx(2.0)
    assert rpe(E[:1], G[:1]) == (0.0, 0.0)


@settings(max_examples=30)
@given(seeds)
def test_rpe_of_identical_trajectories_is_zero(seed: int) -> None:
    rng = np.random.default_rng(seed)
    G = np.stack([make_transform(random_rotation(rng), rng.uniform(-2, 2, 3)) for _ in range(5)])
    t_err, r_err = rpe(G, G)
    assert t_err == pytest.approx(0.0, abs=1e-9) and r_err == pytest.approx(0.0, abs=1e-4)


def test_rpe_reads_slightly_scaled_stored_rotations_as_the_rotations_they_are() -> None:
    # 7-Scenes' reference rotations have singular values 0.9998-0.9999; read as exact, a
    # pair of such poses looked about 1.4 deg apart from the same motion.
    G = trajectory()
    E = G.copy()
    G_stored = G.copy()
    G_stored[:, :3, :3] *= 1.0 - 1e-4
    t_err, r_err = rpe(E, G_stored)
    assert r_err == pytest.approx(0.0, abs=1e-3)
    assert t_err == pytest.approx(0.0, abs=1e-5)
