"""Projected model boxes (selfpose/annotate/boxes.py ``projected_box``): the hull's samples give
the box of all samples."""

from __future__ import annotations

import numpy as np
import pytest
from annotate_scene import composite_model
from hypothesis import given, settings
from hypothesis import strategies as st

from selfpose.annotate.boxes import projected_box
from selfpose.annotate.modelset import PreparedModel
from selfpose.geometry import look_at, random_rotation
from selfpose.io.models import surface_points

K = np.array([[260.0, 0, 160], [0, 260.0, 144], [0, 0, 1]])
W, H = 320, 288


@pytest.fixture(scope="module")
def model() -> PreparedModel:
    m = composite_model()
    return PreparedModel(m, *surface_points(m, 20000, 0))


def box_of_all_samples(model, T, margin):
    """The box from every sample: the same model with its hull taken as all of its samples."""
    full = PreparedModel(model.model, model.points, model.normals)
    full.__dict__["hull_points"] = full.points  # the cached property, set: every sample is projected
    return projected_box(full, T, K, W, H, margin)


def test_the_hull_is_a_small_part_of_the_samples(model):
    assert 8 <= len(model.hull_points) < len(model.points) // 10


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 10_000), st.floats(0.0, 2.5))
def test_the_box_is_that_of_all_samples(model, seed, distance):
    # from 0 m (the camera inside the object: the fall-back to every sample in front) to 2.5 m
    rng = np.random.default_rng(seed)
    T = np.eye(4)
    T[:3, :3] = random_rotation(rng)
    T[:3, 3] = [rng.uniform(-0.4, 0.4), rng.uniform(-0.3, 0.3), distance]
    assert projected_box(model, T, K, W, H, 3) == box_of_all_samples(model, T, 3)


def test_a_model_behind_the_camera_has_no_box(model):
    T_cam_obj = np.linalg.inv(look_at(np.array([0.0, 0.0, 2.0]), np.zeros(3), np.array([0.0, 0.0, 1.0])))
    T_cam_obj[:3, 3] *= -1  # the object behind the camera
    assert projected_box(model, T_cam_obj, K, W, H, 2) is None
