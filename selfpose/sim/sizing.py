"""Simulated lengths derived from the object's diameter (docs/architecture.md §8).

A stage's walking radius and eye height, the training cameras' distances and the
distractor sizes follow the target's diameter (``models_info.json``, metres) unless the
config sets them. Each derived range is linear in the diameter through two anchors: the
shipped robot (diameter 0.80 m, today's values, reproduced exactly) and a 5 cm object
(seen from about 0.3-0.6 m). A walking radius never comes closer than 1.2 x the depth
sensor's minimum range.
"""

from __future__ import annotations

from selfpose.config import NoiseConfig, SimTrainConfig, StageConfig

# The shipped robot's models_info.json diameter (mm) in metres, as the model loader computes it.
REFERENCE_DIAMETER_M = 802.7608610289866 / 1000.0
SMALL_DIAMETER_M = 0.05
# (value for the robot, value for a 5 cm object) per derived length, metres.
RADIUS_ANCHORS = ((0.9, 0.25), (2.2, 0.5))
HEIGHT_ANCHORS = ((1.2, 0.2), (1.7, 0.4))
TRAIN_DISTANCE_ANCHORS = ((0.8, 0.25), (2.5, 0.7))
MIN_RANGE_MARGIN = 1.2
MIN_LENGTH_M = 0.05


def _check_diameter(diameter_m: float) -> None:
    if not diameter_m > 0:
        raise ValueError(f"object diameter must be > 0 m, got {diameter_m}")


def anchored(at_reference: float, at_small: float, diameter_m: float) -> float:
    """The length (m) for an object of ``diameter_m`` on the line through (0.80 m robot,
    ``at_reference``) and (5 cm, ``at_small``), at least 5 cm. Exactly ``at_reference``
    for the robot's diameter."""
    _check_diameter(diameter_m)
    slope = (at_reference - at_small) / (REFERENCE_DIAMETER_M - SMALL_DIAMETER_M)
    return max(at_reference + slope * (diameter_m - REFERENCE_DIAMETER_M), MIN_LENGTH_M)


def _range(anchors: tuple[tuple[float, float], tuple[float, float]], diameter_m: float) -> tuple[float, float]:
    (lo_ref, lo_small), (hi_ref, hi_small) = anchors
    return anchored(lo_ref, lo_small, diameter_m), anchored(hi_ref, hi_small, diameter_m)


def stage_radius_m(stage: StageConfig, diameter_m: float, noise: NoiseConfig | None = None) -> tuple[float, float]:
    """(low, high) walking distance from the object (m): the stage's own, else derived
    from ``diameter_m`` and kept at least 1.2 x ``noise.min_range_m`` away."""
    if stage.radius_m is not None:
        return stage.radius_m
    lo, hi = _range(RADIUS_ANCHORS, diameter_m)
    floor = MIN_RANGE_MARGIN * noise.min_range_m if noise is not None else 0.0
    return (lo, hi) if lo >= floor else (floor, max(hi, floor))


def stage_height_m(stage: StageConfig, diameter_m: float) -> tuple[float, float]:
    """(low, high) eye height above the floor (m): the stage's own, else derived."""
    return stage.height_m if stage.height_m is not None else _range(HEIGHT_ANCHORS, diameter_m)


def train_distance_m(cfg: SimTrainConfig, diameter_m: float) -> tuple[float, float]:
    """(low, high) training camera distance (m): the config's own, else derived."""
    return cfg.camera_distance_m if cfg.camera_distance_m is not None else _range(TRAIN_DISTANCE_ANCHORS, diameter_m)


def distractor_scale(configured: float | None, diameter_m: float) -> float:
    """Scale of the distractor sizes: ``configured``, else diameter / the robot's (1.0 for it)."""
    if configured is not None:
        return configured
    _check_diameter(diameter_m)
    return diameter_m / REFERENCE_DIAMETER_M


def resolve_stage(stage: StageConfig, diameter_m: float, noise: NoiseConfig | None = None) -> StageConfig:
    """A copy of ``stage`` with ``radius_m``, ``height_m`` and ``distractor_scale`` set
    (derived from ``diameter_m`` where the stage leaves them None)."""
    return stage.model_copy(update={
        "radius_m": stage_radius_m(stage, diameter_m, noise),
        "height_m": stage_height_m(stage, diameter_m),
        "distractor_scale": distractor_scale(stage.distractor_scale, diameter_m),
    })


def resolve_train(cfg: SimTrainConfig, diameter_m: float) -> SimTrainConfig:
    """A copy of ``cfg`` with ``camera_distance_m`` and ``distractor_scale`` set."""
    return cfg.model_copy(update={
        "camera_distance_m": train_distance_m(cfg, diameter_m),
        "distractor_scale": distractor_scale(cfg.distractor_scale, diameter_m),
    })
