"""MuJoCo drops: objects end resting on the floor and stay there; runs are seeded."""

from __future__ import annotations

import numpy as np

from selfpose.geometry import transform_points
from selfpose.sim.physics import drop_objects, settle
from selfpose.sim.robot import make_distractor, make_robot_model


def _objects(seed: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [make_robot_model().vertices] + [make_distractor(rng).vertices for _ in range(3)]


def test_objects_rest_on_the_floor_and_stay_still() -> None:
    verts = _objects(0)
    poses = drop_objects(verts, np.random.default_rng(3), 1500, upright=[True, False, False, False])
    for v, T in zip(verts, poses, strict=True):
        np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-9)
        z = transform_points(T, v)[:, 2]
        assert abs(z.min()) < 2e-3, z.min()  # touching the floor, not floating or sunk
    assert poses[0][2, 2] > 0.99  # the upright robot stands on its wheels
    again, steps = settle(verts, poses, 400)
    for a, b in zip(poses, again, strict=True):
        assert np.abs(a[:3, 3] - b[:3, 3]).max() < 2e-3
        assert np.abs(a[:3, :3] - b[:3, :3]).max() < 1e-2


def test_drop_is_seeded() -> None:
    verts = _objects(1)
    a = drop_objects(verts, np.random.default_rng(9), 600)
    b = drop_objects(verts, np.random.default_rng(9), 600)
    c = drop_objects(verts, np.random.default_rng(10), 600)
    np.testing.assert_array_equal(np.stack(a), np.stack(b))
    assert np.abs(np.stack(a) - np.stack(c)).max() > 1e-3


def test_no_objects() -> None:
    assert settle([], [], 10) == ([], 0)
