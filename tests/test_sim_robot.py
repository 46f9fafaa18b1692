"""The procedural SCOUT-MINI-like robot, its shipped BOP model, and distractors."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from selfpose.io.models import load_model, load_models_info
from selfpose.sim.robot import ROBOT_OBJ_ID, ROBOT_SIZE_M, make_distractor, make_robot_model

SHIPPED = Path(__file__).resolve().parent.parent / "data" / "models"


def test_shipped_model_equals_regenerated() -> None:
    fresh = make_robot_model()
    shipped = load_model(SHIPPED, ROBOT_OBJ_ID)
    assert shipped.obj_id == fresh.obj_id == 1
    np.testing.assert_array_equal(shipped.faces, fresh.faces)
    np.testing.assert_allclose(shipped.vertices, fresh.vertices, atol=1e-6)
    np.testing.assert_allclose(shipped.colors, fresh.colors, atol=1 / 255)
    assert abs(shipped.diameter_m - fresh.diameter_m) < 1e-6
    assert set(load_models_info(SHIPPED)) == {1}


def test_robot_size_frame_and_triangles() -> None:
    m = make_robot_model()
    np.testing.assert_allclose(m.extent_m, ROBOT_SIZE_M, atol=0.012)
    np.testing.assert_allclose((m.vertices.max(0) + m.vertices.min(0)) / 2, 0, atol=1e-12)  # bbox centre
    assert len(m.faces) < 20_000
    assert np.all((m.colors >= 0) & (m.colors <= 1))
    # Dark tyres touch the ground (lowest vertices), not the chassis.
    low = m.vertices[:, 2] < m.vertices[:, 2].min() + 0.005
    assert m.colors[low].max() < 0.1


def test_robot_is_asymmetric() -> None:
    """No half-turn about z or mirror maps the robot onto itself (the pose is unambiguous)."""
    v = make_robot_model().vertices
    rng = np.random.default_rng(0)
    pts = v[rng.choice(len(v), 300, replace=False)]
    for flip in (np.diag([-1.0, -1.0, 1.0]), np.diag([1.0, -1.0, 1.0]), np.diag([-1.0, 1.0, 1.0])):
        moved = pts @ flip.T
        nearest = np.min(np.linalg.norm(moved[:, None] - v[None], axis=-1), axis=1)
        assert nearest.max() > 0.03


def test_distractors_are_seeded_and_varied() -> None:
    a = [make_distractor(np.random.default_rng(5)) for _ in range(2)]
    np.testing.assert_array_equal(a[0].vertices, a[1].vertices)
    rng = np.random.default_rng(1)
    ds = [make_distractor(rng) for _ in range(12)]
    assert len({len(d.faces) for d in ds}) >= 2  # several shape kinds
    for d in ds:
        assert d.obj_id == 0
        assert 0.03 < d.extent_m.max() < 0.35
