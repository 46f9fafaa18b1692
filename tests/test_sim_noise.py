"""Depth sensor noise model: statistics, dropout rules, range limits, seeding."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from selfpose.config import NoiseConfig
from selfpose.sim.noise import apply_depth_noise, axial_sigma, depth_edges

QUIET = NoiseConfig(random_dropout=0.0, edge_dropout=0.0, dark_dropout=0.0, lateral_px=0.0)


def _flat(z: float, shape=(120, 160)) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return np.full(shape, z, np.float32), np.ones(shape, np.float32), np.full(shape, 0.5, np.float32)


def test_axial_std_grows_with_distance_as_modelled() -> None:
    stds = []
    for z in (0.5, 1.5, 3.0):
        d, c, a = _flat(z)
        noisy = apply_depth_noise(d, c, a, QUIET, np.random.default_rng(0))
        assert (noisy > 0).all()
        err = noisy - z
        assert abs(err.mean()) < 3 * axial_sigma(z, QUIET) / np.sqrt(err.size) + 1e-6
        stds.append(err.std())
        np.testing.assert_allclose(err.std(), axial_sigma(z, QUIET), rtol=0.03)
    assert stds[0] < stds[1] < stds[2]


@given(st.floats(0.3, 4.0), st.floats(0.3, 4.0))
@settings(max_examples=30, deadline=None)
def test_sigma_monotonic_beyond_04(z1: float, z2: float) -> None:
    cfg = NoiseConfig()
    lo, hi = sorted((max(z1, 0.4), max(z2, 0.4)))
    assert axial_sigma(lo, cfg) <= axial_sigma(hi, cfg)


def test_dropout_rules() -> None:
    cfg = NoiseConfig(random_dropout=0.0, lateral_px=0.0)
    d, c, a = _flat(1.0)
    d[:, 80:] = 2.0  # a depth edge at column 80
    c[:10] = 0.05  # grazing rows
    a[20:30] = 0.02  # dark rows
    d[40:50, :20] = 0.1  # too near
    d[50:60, :20] = 6.0  # too far
    d[60:70, :20] = 0.0  # no return
    out = apply_depth_noise(d, c, a, cfg, np.random.default_rng(1))
    assert (out[:10] == 0).all()
    dark = (out[20:30] == 0).mean()
    assert abs(dark - cfg.dark_dropout) < 0.08
    assert (out[40:70, :20] == 0).all()
    edge = depth_edges(d, cfg.edge_jump_m)
    assert edge[100, 79] and edge[100, 80] and not edge[100, 40]
    rows = slice(70, 120)
    edge_drop = (out[rows][edge[rows]] == 0).mean()
    assert abs(edge_drop - cfg.edge_dropout) < 0.12
    interior = out[70:120, 30:60]
    assert (interior > 0).all()


def test_random_dropout_rate_and_lateral_edges_only() -> None:
    cfg = NoiseConfig(random_dropout=0.05, edge_dropout=0.0, axial_base_m=0.0, axial_quadratic=0.0)
    d, c, a = _flat(1.2, (200, 200))
    d[:, 100:] = 2.0
    out = apply_depth_noise(d, c, a, cfg, np.random.default_rng(2))
    assert abs((out == 0).mean() - 0.05) < 0.01
    valid = out > 0
    # Lateral noise only moves values across edges: away from the edge depth is exact.
    np.testing.assert_array_equal(out[:, :90][valid[:, :90]], np.float32(1.2))
    swapped = valid[:, 99] & (out[:, 99] == 2.0)
    assert swapped.any()  # ragged silhouette


def test_seeded() -> None:
    d, c, a = _flat(1.0)
    d[:, 50:] = 1.5
    x = apply_depth_noise(d, c, a, NoiseConfig(), np.random.default_rng(7))
    y = apply_depth_noise(d, c, a, NoiseConfig(), np.random.default_rng(7))
    z = apply_depth_noise(d, c, a, NoiseConfig(), np.random.default_rng(8))
    np.testing.assert_array_equal(x, y)
    assert not np.array_equal(x, z)
    assert x.dtype == np.float32
