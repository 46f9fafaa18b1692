"""Procedural textures of the simulated room (selfpose/sim/shading.py)."""

import numpy as np

from selfpose.sim.shading import Texture


def checker(tile_m: float = 0.4) -> Texture:
    """A floor checker without waves: two colours only."""
    return Texture(color_a=np.array([0.2, 0.2, 0.2]), color_b=np.array([0.8, 0.8, 0.8]), tile_m=tile_m,
                   checker=1.0, wave_dirs=np.zeros((1, 3)), wave_phase=np.zeros(1), wave_amp=0.0)


def test_floor_colour_is_stable_under_rounding_of_its_height() -> None:
    # points ray-cast onto the floor (z = 0) land a float rounding above or below it; the
    # floor must look the same from every view, not flip tiles from pixel to pixel
    rng = np.random.default_rng(0)
    xy = rng.uniform(-2.0, 2.0, (5000, 2))
    on = np.c_[xy, np.zeros(len(xy))]
    jittered = np.c_[xy, rng.normal(0.0, 1e-6, len(xy))]
    tex = checker()
    np.testing.assert_array_equal(tex.sample(on), tex.sample(jittered))


def test_checker_alternates_between_neighbouring_tiles() -> None:
    tex = checker(0.4)
    # centres of two tiles side by side along x, and the one after
    pts = np.array([[0.0, 0.0, 0.0], [0.4, 0.0, 0.0], [0.8, 0.0, 0.0]])
    c = tex.sample(pts)
    assert not np.allclose(c[0], c[1])
    np.testing.assert_allclose(c[0], c[2])
