"""SE(3) helpers: hand-worked values and hypothesis properties (T_a_b convention)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from selfpose.geometry import (
    average_rotations,
    axis_angle_to_matrix,
    fit_rigid_transforms,
    invert_transform,
    look_at,
    make_transform,
    matrix_to_axis_angle,
    matrix_to_quaternion,
    nearest_rotation,
    perturb_pose,
    quaternion_to_matrix,
    random_rotation,
    rotation_angle,
    transform_from_list,
    transform_points,
    transform_to_list,
)

finite = st.floats(-10.0, 10.0, allow_nan=False, allow_infinity=False)
seeds = st.integers(0, 2**32 - 1)


def rotation_from_seed(seed: int) -> np.ndarray:
    return random_rotation(np.random.default_rng(seed))


def transform_from_seed(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return make_transform(random_rotation(rng), rng.uniform(-3, 3, size=3))


def test_axis_angle_hand_values() -> None:
    # 90 deg about z maps x to y and y to -x.
    Rz = axis_angle_to_matrix([0, 0, np.pi / 2])
    np.testing.assert_allclose(Rz @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(Rz @ [0, 1, 0], [-1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(axis_angle_to_matrix([0, 0, 0]), np.eye(3))
    # 180 deg about x flips y and z.
    np.testing.assert_allclose(axis_angle_to_matrix([np.pi, 0, 0]), np.diag([1, -1, -1]), atol=1e-12)


def test_quaternion_hand_values() -> None:
    # q = [cos(45), 0, 0, sin(45)] is 90 deg about z; [w, x, y, z] order.
    q = np.array([np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)])
    np.testing.assert_allclose(quaternion_to_matrix(q), axis_angle_to_matrix([0, 0, np.pi / 2]), atol=1e-12)
    np.testing.assert_allclose(matrix_to_quaternion(np.eye(3)), [1, 0, 0, 0])
    # Not normalised on input: normalised here.
    np.testing.assert_allclose(quaternion_to_matrix(3 * q), quaternion_to_matrix(q), atol=1e-12)


def test_transform_points_convention() -> None:
    # T_a_b: x_a = R x_b + t.
    T_a_b = make_transform(axis_angle_to_matrix([0, 0, np.pi / 2]), [1, 2, 3])
    np.testing.assert_allclose(transform_points(T_a_b, [[1, 0, 0]]), [[1, 3, 3]], atol=1e-12)
    np.testing.assert_allclose(transform_points(invert_transform(T_a_b), [[1, 3, 3]]), [[1, 0, 0]], atol=1e-12)


def test_rotation_angle_hand_values() -> None:
    assert rotation_angle(np.eye(3), axis_angle_to_matrix([0, 0.3, 0])) == pytest.approx(0.3)
    assert rotation_angle(np.eye(3), np.diag([1.0, -1.0, -1.0])) == pytest.approx(np.pi)


def test_look_at_is_opencv_camera() -> None:
    # Camera at (0, -2, 1) looking at (0, 0, 1), world z up: camera z = +y world,
    # camera x (right) = +x world, camera y (down) = -z world.
    T = look_at([0, -2, 1], [0, 0, 1])
    np.testing.assert_allclose(T[:3, 2], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(T[:3, 0], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(T[:3, 1], [0, 0, -1], atol=1e-12)
    np.testing.assert_allclose(T[:3, 3], [0, -2, 1])
    # The target lies on the optical axis, 2 m ahead.
    np.testing.assert_allclose(transform_points(invert_transform(T), [[0, 0, 1]]), [[0, 0, 2]], atol=1e-12)
    assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0)


def test_look_at_straight_down_is_still_a_rotation() -> None:
    T = look_at([0, 0, 3], [0, 0, 0])
    np.testing.assert_allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-12)
    assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0)
    np.testing.assert_allclose(T[:3, 2], [0, 0, -1], atol=1e-12)


def test_transform_list_round_trip_is_row_major() -> None:
    T = make_transform(np.eye(3), [1, 2, 3])
    values = transform_to_list(T)
    assert len(values) == 16 and values[3] == 1.0 and values[7] == 2.0 and values[11] == 3.0
    np.testing.assert_array_equal(transform_from_list(values), T)


@given(seeds)
def test_random_rotation_is_in_so3(seed: int) -> None:
    R = rotation_from_seed(seed)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-10)
    assert np.linalg.det(R) == pytest.approx(1.0)


@given(seeds)
def test_invert_transform_times_transform_is_identity(seed: int) -> None:
    T = transform_from_seed(seed)
    np.testing.assert_allclose(invert_transform(T) @ T, np.eye(4), atol=1e-10)
    np.testing.assert_allclose(T @ invert_transform(T), np.eye(4), atol=1e-10)


@given(st.lists(finite, min_size=4, max_size=4).filter(lambda q: np.linalg.norm(q) > 1e-3))
def test_quaternion_matrix_round_trip(q: list[float]) -> None:
    q = np.asarray(q) / np.linalg.norm(q)
    R = quaternion_to_matrix(q)
    q2 = matrix_to_quaternion(R)
    assert q2[0] >= 0
    # q and -q are the same rotation.
    assert min(np.linalg.norm(q2 - q), np.linalg.norm(q2 + q)) < 1e-8
    np.testing.assert_allclose(quaternion_to_matrix(q2), R, atol=1e-10)


@given(seeds)
def test_matrix_quaternion_round_trip(seed: int) -> None:
    R = rotation_from_seed(seed)
    np.testing.assert_allclose(quaternion_to_matrix(matrix_to_quaternion(R)), R, atol=1e-10)


@given(seeds, st.floats(1e-3, np.pi - 1e-3))
def test_axis_angle_round_trip(seed: int, angle: float) -> None:
    axis = np.random.default_rng(seed).normal(size=3)
    r = axis / np.linalg.norm(axis) * angle
    R = axis_angle_to_matrix(r)
    np.testing.assert_allclose(matrix_to_axis_angle(R), r, atol=1e-8)
    assert rotation_angle(np.eye(3), R) == pytest.approx(angle, abs=1e-7)


@given(seeds, st.integers(1, 6))
def test_average_of_copies_is_the_rotation(seed: int, n: int) -> None:
    R = rotation_from_seed(seed)
    np.testing.assert_allclose(average_rotations(np.stack([R] * n)), R, atol=1e-10)
    w = np.random.default_rng(seed).uniform(0.1, 2.0, size=n)
    np.testing.assert_allclose(average_rotations(np.stack([R] * n), w), R, atol=1e-10)


def test_average_of_symmetric_pair_is_the_midpoint() -> None:
    # +-20 deg about z average to the identity; weights 1:0 pick the first.
    a, b = axis_angle_to_matrix([0, 0, 0.35]), axis_angle_to_matrix([0, 0, -0.35])
    np.testing.assert_allclose(average_rotations(np.stack([a, b])), np.eye(3), atol=1e-12)
    np.testing.assert_allclose(average_rotations(np.stack([a, b]), [1.0, 0.0]), a, atol=1e-12)


@settings(max_examples=50)
@given(seeds, st.floats(0.0, 90.0), st.floats(0.0, 0.5))
def test_perturb_pose_has_exact_magnitudes(seed: int, rot_deg: float, trans_m: float) -> None:
    T = transform_from_seed(seed)
    P = perturb_pose(T, np.random.default_rng(seed + 1), rot_deg, trans_m)
    assert np.rad2deg(rotation_angle(T[:3, :3], P[:3, :3])) == pytest.approx(rot_deg, abs=1e-5)
    assert np.linalg.norm(P[:3, 3] - T[:3, 3]) == pytest.approx(trans_m, abs=1e-9)


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 10_000))
def test_fit_rigid_transforms_recovers_each_batch_and_stays_proper(seed):
    rng = np.random.default_rng(seed)
    R = np.stack([axis_angle_to_matrix(rng.normal(size=3)) for _ in range(5)])
    t = rng.normal(size=(5, 3))
    P = rng.normal(size=(5, 6, 3))
    Q = P @ np.swapaxes(R, 1, 2) + t[:, None]
    T = fit_rigid_transforms(P, Q)
    assert np.allclose(T[:, :3, :3], R, atol=1e-8) and np.allclose(T[:, :3, 3], t, atol=1e-8)
    mirrored = P * np.array([1.0, 1.0, -1.0])  # the best fit would be a reflection: a rotation is returned
    assert np.allclose(np.linalg.det(fit_rigid_transforms(P, mirrored)[:, :3, :3]), 1.0)


def test_fit_rigid_transforms_rejects_mismatched_shapes():
    with pytest.raises(ValueError, match="B, k, 3"):
        fit_rigid_transforms(np.zeros((2, 4, 3)), np.zeros((2, 5, 3)))
    with pytest.raises(ValueError, match="B, k, 3"):
        fit_rigid_transforms(np.zeros((4, 3)), np.zeros((4, 3)))


@settings(max_examples=30, deadline=None)
@given(seeds, st.floats(0.99, 1.01))
def test_nearest_rotation_undoes_scale_and_keeps_a_rotation(seed, scale):
    R = random_rotation(np.random.default_rng(seed))
    assert np.allclose(nearest_rotation(scale * R), R, atol=1e-9)
    assert np.allclose(nearest_rotation(R), R, atol=1e-9)
    mirrored = R @ np.diag([1.0, 1.0, -1.0])
    assert np.linalg.det(nearest_rotation(mirrored)) == pytest.approx(1.0)


def test_nearest_rotation_rejects_bad_input():
    with pytest.raises(ValueError, match="finite"):
        nearest_rotation(np.zeros((4, 4)))
    with pytest.raises(ValueError, match="finite"):
        nearest_rotation(np.full((3, 3), np.nan))
