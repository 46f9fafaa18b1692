"""Symmetry-aware distances (selfpose/annotate/symmetry.py): properties over random poses and
symmetries, the closed-form continuous case against a fine grid, bad input."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from selfpose.annotate.symmetry import (
    NO_SYMMETRY,
    axis_rotation,
    canonical_representative,
    object_symmetries,
    symmetric_add,
    symmetric_pose_distance,
    symmetric_rotation_distance,
    symmetry_transforms,
)
from selfpose.geometry import axis_angle_to_matrix, make_transform, random_rotation, rotation_angle
from selfpose.metrics import add, adds


def _flip(axis: int, through: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> np.ndarray:
    """180 deg about object axis ``axis`` through the point ``through`` (metres)."""
    R = -np.eye(3)
    R[axis, axis] = 1.0
    o = np.asarray(through)
    return make_transform(R, o - R @ o)


# a can (continuous z through (0, 0, 0.05) plus the upside-down flip through the same point),
# a box (the three 180 deg flips, listed as generators only), a 4-fold prism, and no symmetry
CAN = object_symmetries([_flip(0, (0, 0, 0.05))], [{"axis": [0, 0, 2.0], "offset": [0, 0, 0.05]}])
BOX = object_symmetries([_flip(0), _flip(1)])
PRISM = object_symmetries([make_transform(axis_angle_to_matrix([0, 0, np.pi / 2]), [0, 0, 0])])
GROUPS = {"can": CAN, "box": BOX, "prism": PRISM, "none": NO_SYMMETRY}

seeds = st.integers(0, 2**31 - 1)
groups = st.sampled_from(sorted(GROUPS))


def _pose(rng: np.random.Generator) -> np.ndarray:
    return make_transform(random_rotation(rng), rng.normal(0, 0.5, 3))


def test_discrete_generators_are_closed_into_their_group():
    assert len(BOX.discrete) == 4 and len(PRISM.discrete) == 4 and len(CAN.discrete) == 2
    assert np.allclose(BOX.discrete[0], np.eye(4))
    assert np.allclose(CAN.fixed_point, [0, 0, 0.05])
    for S in symmetry_transforms(CAN, 30.0):  # every discretised symmetry fixes the fixed point
        assert np.allclose(S[:3, :3] @ CAN.fixed_point + S[:3, 3], CAN.fixed_point)
    assert len(symmetry_transforms(CAN, 5.0)) == 72 * 2


@settings(max_examples=60, deadline=None)
@given(seeds, groups, st.floats(0.0, 2 * np.pi))
def test_a_pose_turned_by_any_symmetry_is_at_distance_zero(seed, name, theta):
    rng = np.random.default_rng(seed)
    syms = GROUPS[name]
    T = _pose(rng)
    S = syms.discrete[rng.integers(len(syms.discrete))]
    if syms.axis is not None:
        S = axis_rotation(syms.axis, syms.offset, theta) @ S
    deg, m = symmetric_pose_distance(T, T @ S, syms)
    assert deg < 1e-4 and m < 1e-9
    assert symmetric_rotation_distance(T[:3, :3], (T @ S)[:3, :3], syms) < 1e-4
    assert np.allclose(canonical_representative(T @ S, T, syms), T, atol=1e-7)
    pts = rng.normal(0, 0.1, (200, 3))
    assert symmetric_add(T, T @ S, pts, syms) < 1e-8


@settings(max_examples=60, deadline=None)
@given(seeds, groups)
def test_the_representative_is_an_equivalent_no_farther_than_any_other(seed, name):
    """canonical_representative gives T @ S for a symmetry S, and no symmetric equivalent of T
    (on a 1 deg grid of the continuous part) is nearer the reference in rotation."""
    rng = np.random.default_rng(seed)
    syms = GROUPS[name]
    T, T_ref = _pose(rng), _pose(rng)
    rep = canonical_representative(T, T_ref, syms)
    S = np.linalg.inv(T) @ rep
    deg, m = symmetric_pose_distance(np.eye(4), S, syms)  # S is a symmetry
    assert deg < 1e-4 and m < 1e-9
    got = np.rad2deg(rotation_angle(rep[:3, :3], T_ref[:3, :3]))
    grid = min(np.rad2deg(rotation_angle((T @ Q)[:3, :3], T_ref[:3, :3])) for Q in symmetry_transforms(syms, 1.0))
    assert got <= grid + 1e-6
    assert got == pytest.approx(symmetric_rotation_distance(T_ref[:3, :3], T[:3, :3], syms), abs=1e-4)
    assert got > grid - 0.51  # the grid is at most half a step from the exact minimum


@settings(max_examples=40, deadline=None)
@given(seeds, groups)
def test_distances_are_symmetric_bounded_and_plain_without_symmetry(seed, name):
    rng = np.random.default_rng(seed)
    syms = GROUPS[name]
    A, B = _pose(rng), _pose(rng)
    d_ab = symmetric_rotation_distance(A[:3, :3], B[:3, :3], syms)
    plain = np.rad2deg(rotation_angle(A[:3, :3], B[:3, :3]))
    assert 0 <= d_ab <= plain + 1e-6
    assert d_ab == pytest.approx(symmetric_rotation_distance(B[:3, :3], A[:3, :3], syms), abs=1e-4)
    pts = rng.normal(0, 0.1, (300, 3))
    assert symmetric_rotation_distance(A[:3, :3], B[:3, :3], NO_SYMMETRY) == pytest.approx(plain, abs=1e-4)
    assert symmetric_add(A, B, pts, NO_SYMMETRY) == add(A, B, pts)
    assert np.array_equal(canonical_representative(A, B, NO_SYMMETRY), A)


def test_symmetric_add_is_zero_for_a_turned_can_and_at_least_adds():
    """On points of a real can surface (a cylinder about z), a pose turned by 50 deg about the
    axis has ADD of centimetres, symmetric ADD 0 and ADD-S (nearest point) about 0."""
    rng = np.random.default_rng(0)
    phi, z = rng.uniform(0, 2 * np.pi, 3000), rng.uniform(0, 0.1, 3000)
    pts = np.c_[0.04 * np.cos(phi), 0.04 * np.sin(phi), z]
    T = _pose(rng)
    T2 = T @ axis_rotation(CAN.axis, CAN.offset, np.deg2rad(50))
    assert add(T, T2, pts) > 0.02
    assert symmetric_add(T, T2, pts, CAN) < 1e-9
    T3 = T2 @ make_transform(np.eye(3), [0.003, 0, 0])  # off by 3 mm: never below ADD-S
    assert symmetric_add(T, T3, pts, CAN) >= adds(T, T3, pts) - 1e-9


@pytest.mark.parametrize("discrete, continuous, match", [
    ([np.ones((4, 4))], [], "not a rigid transform"),
    ([np.eye(3)], [], "16 finite values"),
    ([make_transform(axis_angle_to_matrix([0, 0, np.deg2rad(0.7)]), [0, 0, 0])], [], "not a finite"),
    ([], [{"axis": [0, 0, 0], "offset": [0, 0, 0]}], "non-zero"),
    ([], [{"axis": [0, 0, 1], "offset": [0, 0, 0]}, {"axis": [1, 0, 0], "offset": [0, 0, 0]}], "at most one"),
    ([], [{"offset": [0, 0, 0]}], "expected"),
    ([PRISM.discrete[1]], [{"axis": [1, 0, 0], "offset": [0, 0, 0]}], "does not map the continuous axis"),
])
def test_bad_symmetries_are_value_errors(discrete, continuous, match):
    with pytest.raises(ValueError, match=match):
        object_symmetries(discrete, continuous)


def test_bad_poses_and_steps_are_value_errors():
    with pytest.raises(ValueError, match="4, 4"):
        canonical_representative(np.eye(3), np.eye(4), CAN)
    with pytest.raises(ValueError, match="finite"):
        symmetric_pose_distance(np.full((4, 4), np.nan), np.eye(4), CAN)
    with pytest.raises(ValueError, match="3, 3"):
        symmetric_rotation_distance(np.eye(4), np.eye(3), CAN)
    with pytest.raises(ValueError, match="step_deg"):
        symmetry_transforms(CAN, 0.0)
