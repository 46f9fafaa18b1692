"""Simulated depth sensors: camera intrinsics with their noise model, by name.

``helmet``: the 320x288 head-mounted depth camera of the captured stages (252 px focal,
the defaults of :class:`~selfpose.config.CameraConfig` and :class:`~selfpose.config.NoiseConfig`).
``kinect``: a 640x480 Kinect-v1-like structured-light sensor (585 px focal, millimetre
depth PNGs): stronger axial noise growing with (z - 0.4)^2, a wider ragged band and more
dropout at depth edges, more grazing and random dropout, 0.4-4 m range and disparity
quantisation (depth steps of about 2.9 mm x z^2 / m^2).
"""

from __future__ import annotations

from selfpose.config import CameraConfig, NoiseConfig, SelfposeConfig

SENSORS: dict[str, tuple[CameraConfig, NoiseConfig]] = {
    "helmet": (CameraConfig(), NoiseConfig()),
    "kinect": (
        CameraConfig(width=640, height=480, fx=585.0, fy=585.0, depth_scale_m=0.001),
        NoiseConfig(axial_base_m=0.0015, axial_quadratic=0.0035, lateral_px=1.0, edge_dropout=0.85,
                    edge_jump_m=0.03, grazing_cos=0.3, dark_dropout=0.6, random_dropout=0.02, min_range_m=0.4,
                    max_range_m=4.0, disparity_step_per_m=0.00285),
    ),
}


def sensor(name: str) -> tuple[CameraConfig, NoiseConfig]:
    """(camera, noise) of the named sensor; ValueError for an unknown name."""
    if name not in SENSORS:
        raise ValueError(f"unknown sensor {name!r}; known: {sorted(SENSORS)}")
    return SENSORS[name]


def with_sensor(cfg: SelfposeConfig, name: str) -> SelfposeConfig:
    """``cfg`` with ``sim.camera`` and ``sim.noise`` of the named sensor."""
    cam, noise = sensor(name)
    return cfg.model_copy(update={"sim": cfg.sim.model_copy(update={"camera": cam, "noise": noise})})
