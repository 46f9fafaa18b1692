"""Lengths of the annotation module sized for one object (docs/architecture.md §8).

An :class:`~selfpose.config.AnnotateConfig` gives each object-dependent length once, relative
to the object's diameter (``icp_thresholds``) or absolute in metres (``icp_thresholds_m``), and
each pixel minimum relative to the object's expected image size or in pixels
(``min_mask_px``). :func:`resolve_lengths` turns a config into the one for an object of a
given diameter seen at a given range: a copy whose absolute fields are all set, which the
stages read (``cfg.icp_thresholds_m``, ``cfg.min_mask_px``).

- A relative length L becomes ``L x max(diameter, noise_diameter_sigmas x sigma_z(range))``
  metres: an object is sized as at least ``noise_diameter_sigmas`` depth-noise sigmas across
  (``sigma_z`` is the axial noise of ``cfg.depth_noise``), so no length of a small or far
  object falls below the sensor's noise. The defaults reproduce the robot's former metre
  values exactly (to the nanometre) up to 2.19 m.
- A relative pixel size p becomes ``round(p x s)`` pixels for a length and
  ``round(p x s^2)`` for an area, with ``s = focal_px x diameter / range`` the object's image
  size; the defaults give the former 12 / 150 / 50 px on the robot at 2.05 m with f = 252 px.
- Absolute values are kept as given.

The online tracker's lengths (:class:`~selfpose.config.OnlineConfig`, its registration
fall-back included) resolve the same way (:func:`resolve_online`), at the object's range in
each frame; the refiner's training perturbation is relative to the diameter alone
(:func:`diameter_length_m`).
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from selfpose.config import (
    ONLINE_SCALED,
    REGISTRATION_SCALED,
    SCALED_FIELDS,
    AnnotateConfig,
    NoiseConfig,
    OnlineConfig,
)

PIXEL_LENGTHS = frozenset({"box_margin"})
PIXEL_AREAS = frozenset({"min_mask_area", "min_visib_area", "min_visible_area"})


def depth_sigma_m(range_m: float, noise: NoiseConfig) -> float:
    """Axial depth noise sigma (metres) at depth ``range_m`` (metres): ``axial_base_m +
    axial_quadratic (z - 0.4)^2`` (Nguyen et al. 2012, as the simulator's noise model)."""
    return float(noise.axial_base_m + noise.axial_quadratic * (range_m - 0.4) ** 2)


def length_scale_m(cfg: AnnotateConfig | OnlineConfig, diameter_m: float, range_m: float) -> float:
    """The length (metres) relative lengths are multiplied by: ``max(diameter_m,
    cfg.noise_diameter_sigmas x sigma_z(range_m))``."""
    _check(diameter_m, range_m, 1.0)
    return max(diameter_m, cfg.noise_diameter_sigmas * depth_sigma_m(range_m, cfg.depth_noise))


def _times(value: Any, k: float) -> Any:
    """``value`` (a float, a tuple with None entries or None) times ``k``, metres rounded to 1 nm."""
    if value is None:
        return None
    if isinstance(value, tuple):
        return tuple(_times(v, k) for v in value)
    return round(float(value) * k, 9)


def _check(diameter_m: float, range_m: float, focal_px: float) -> None:
    for name, v in (("diameter_m", diameter_m), ("range_m", range_m), ("focal_px", focal_px)):
        if not (np.isfinite(v) and v > 0):
            raise ValueError(f"{name} must be a finite number > 0, got {v}")


def resolve_lengths(cfg: AnnotateConfig, diameter_m: float, range_m: float, focal_px: float) -> AnnotateConfig:
    """``cfg`` for one object: a copy with every scaled field's absolute form set (metres or
    pixels, from :data:`~selfpose.config.SCALED_FIELDS`) and its relative form None.

    ``diameter_m``: the object's diameter (models_info.json, metres); ``range_m``: its depth
    in the camera (metres, e.g. :func:`object_range_m` of its poses); ``focal_px``: the
    camera's focal length (pixels). ValueError unless all three are finite and > 0. A config
    resolved already comes back unchanged (its absolute values are kept)."""
    _check(diameter_m, range_m, focal_px)
    update = _absolute(cfg, SCALED_FIELDS, length_scale_m(cfg, diameter_m, range_m), focal_px * diameter_m / range_m)
    thr = update.get("icp_thresholds_m", cfg.icp_thresholds_m)
    if cfg.icp_capture_m is not None and thr[0] < cfg.icp_capture_m:  # the first scale covers the initial error
        update["icp_thresholds_m"] = (cfg.icp_capture_m, *thr[1:])
    return cfg.model_copy(update=update)


def _absolute(cfg: Any, pairs: tuple[tuple[str, str], ...], scale_m: float, image_px: float) -> dict[str, Any]:
    """The update that sets each (relative, absolute) field pair of ``cfg`` in its absolute
    form: lengths x ``scale_m`` (metres), pixel lengths x ``image_px``, pixel areas x its square;
    an absolute value given is kept; the relative form becomes None."""
    update: dict[str, Any] = {}
    for rel, absolute in pairs:
        value = getattr(cfg, rel)
        if getattr(cfg, absolute) is not None or value is None:
            update[rel] = None
            continue
        if rel in PIXEL_LENGTHS:
            update[absolute] = int(round(value * image_px))
        elif rel in PIXEL_AREAS:
            update[absolute] = max(1, int(round(value * image_px**2)))
        else:
            update[absolute] = _times(value, scale_m)
        update[rel] = None
    return update


def resolve_online(cfg: OnlineConfig, diameter_m: float, range_m: float, focal_px: float) -> OnlineConfig:
    """:func:`resolve_lengths` for the online tracker: ``cfg`` with every length of
    :data:`~selfpose.config.ONLINE_SCALED` and of its registration
    (:data:`~selfpose.config.REGISTRATION_SCALED`) in metres / pixels for an object of
    ``diameter_m`` at ``range_m`` (metres) seen with ``focal_px``; ValueError unless all three
    are finite and > 0. The robot's defaults give its former values (0.04 / 0.015 m ICP
    distances, 300 px at 2.05 m with f = 252 px)."""
    _check(diameter_m, range_m, focal_px)
    scale_m, image_px = length_scale_m(cfg, diameter_m, range_m), focal_px * diameter_m / range_m
    reg = cfg.registration.model_copy(update=_absolute(cfg.registration, REGISTRATION_SCALED, scale_m, image_px))
    return cfg.model_copy(update={**_absolute(cfg, ONLINE_SCALED, scale_m, image_px), "registration": reg})


def diameter_length_m(relative: float | None, absolute_m: float | None, diameter_m: float) -> float:
    """A length given once, for an object of ``diameter_m`` metres: ``absolute_m`` when set,
    else ``relative`` x the diameter (metres, rounded to 1 nm, so the robot's former values
    come back exactly). ValueError when neither is set."""
    if absolute_m is not None:
        return float(absolute_m)
    if relative is None:
        raise ValueError("a length needs its relative or its absolute form")
    return _times(relative, diameter_m)


def object_range_m(T_cam_obj: Iterable[NDArray[np.float64]]) -> float:
    """Median depth (metres, camera z) of an object's centre over its poses ``T_cam_obj``
    (each (4, 4), or a row-major list of 16); ValueError when there is none in front."""
    z = [float(np.asarray(T, dtype=np.float64).reshape(4, 4)[2, 3]) for T in T_cam_obj]
    z = [v for v in z if np.isfinite(v) and v > 0]
    if not z:
        raise ValueError("no pose with the object in front of the camera to measure its range from")
    return float(np.median(z))


def resolve_for_poses(cfg: AnnotateConfig, diameter_m: float, T_cam_obj: Iterable[NDArray[np.float64]],
                      focal_px: float) -> AnnotateConfig:
    """:func:`resolve_lengths` at the median range of the object's poses ``T_cam_obj``."""
    return resolve_lengths(cfg, diameter_m, object_range_m(T_cam_obj), focal_px)


def resolve_by_object(cfg: AnnotateConfig, diameters_m: dict[int, float],
                      poses: Iterable[tuple[int, NDArray[np.float64]]], focal_px: float) -> dict[int, AnnotateConfig]:
    """{obj_id: ``cfg`` resolved for that object} for the objects of ``diameters_m`` that have
    poses in ``poses`` ((obj_id, T_cam_obj) pairs, T (4, 4) or 16 floats): each at the median
    range of its own poses."""
    by_obj: dict[int, list] = {}
    for oid, T in poses:
        by_obj.setdefault(int(oid), []).append(T)
    return {oid: resolve_for_poses(cfg, diameters_m[oid], Ts, focal_px) for oid, Ts in by_obj.items()
            if oid in diameters_m}


def focal_px(frame_rows: Iterable[dict]) -> float:
    """The median focal length (pixels, K[0, 0]) of frames-table rows (``cam_K`` row-major);
    ValueError for no rows."""
    f = [float(r["cam_K"][0]) for r in frame_rows]
    if not f:
        raise ValueError("no frames to read the focal length from")
    return float(np.median(f))


def resolve_for_rows(cfg: AnnotateConfig, diameters_m: dict[int, float], rows: Iterable[dict],
                     frame_rows: Iterable[dict]) -> dict[int, AnnotateConfig]:
    """:func:`resolve_by_object` over table rows with ``obj_id`` and ``T_cam_obj`` (16 floats;
    predictions or local_icp rows), at the frames' :func:`focal_px`."""
    frame_rows = list(frame_rows)
    if not frame_rows:
        return {}
    return resolve_by_object(cfg, diameters_m, ((r["obj_id"], r["T_cam_obj"]) for r in rows), focal_px(frame_rows))
