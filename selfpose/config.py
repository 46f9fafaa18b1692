"""The one config system: pydantic models loaded from YAML in ``configs/``.

Unknown keys and bad values are rejected at load time with the key's dotted path
(``sim.stages.1.n_frames: Input should be greater than 0``). Each section belongs to
one part of the library; a YAML file may leave out any key to take its default.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from selfpose.errors import InputError

CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs"


class Strict(BaseModel):
    """Base for every config section: unknown keys are errors, models are immutable."""

    model_config = ConfigDict(extra="forbid", frozen=True)


class CameraConfig(Strict):
    """Pinhole camera of the simulated depth sensor (depth and RGB aligned), pixels."""

    width: int = Field(320, gt=0)
    height: int = Field(288, gt=0)
    fx: float = Field(252.0, gt=0)
    fy: float = Field(252.0, gt=0)
    cx: float | None = Field(None, description="principal point x; default (width - 1) / 2")
    cy: float | None = Field(None, description="principal point y; default (height - 1) / 2")
    depth_scale_m: float = Field(0.0001, gt=0, description="metres per depth PNG unit")

    @model_validator(mode="after")
    def _principal_point_inside(self) -> CameraConfig:
        for name, c, size in (("cx", self.cx, self.width), ("cy", self.cy, self.height)):
            if c is not None and not (0 <= c < size):
                raise ValueError(f"{name}={c} lies outside the image of size {size}")
        return self


class NoiseConfig(Strict):
    """Depth sensor noise model (Kinect-like; Nguyen et al. 2012 axial noise)."""

    axial_base_m: float = Field(0.0012, ge=0, description="axial sigma at 0.4 m")
    axial_quadratic: float = Field(0.0019, ge=0, description="sigma grows by this x (z - 0.4)^2")
    lateral_px: float = Field(0.5, ge=0, description="lateral jitter sigma, pixels")
    edge_dropout: float = Field(0.6, ge=0, le=1, description="drop probability at depth edges")
    edge_jump_m: float = Field(0.05, gt=0, description="depth jump that makes an edge")
    grazing_cos: float = Field(0.2, ge=0, le=1, description="drop when |n . view| is below this")
    dark_albedo: float = Field(0.08, ge=0, le=1, description="drop dark surfaces below this albedo")
    dark_dropout: float = Field(0.5, ge=0, le=1)
    random_dropout: float = Field(0.01, ge=0, le=1, description="share of pixels missing at random")
    min_range_m: float = Field(0.25, gt=0)
    max_range_m: float = Field(4.5, gt=0)


class AppearanceConfig(Strict):
    """Lighting and object appearance of one data source (simulation or a captured stage)."""

    light_intensity: float = Field(1.0, gt=0, description="key light scale")
    ambient: float = Field(0.25, ge=0, le=1)
    hue_shift_deg: float = Field(0.0, ge=-180, le=180, description="object colour hue shift")
    saturation: float = Field(1.0, ge=0, le=2)
    specular: float = Field(0.0, ge=0, le=1, description="specular highlight strength")
    rgb_noise: float = Field(0.01, ge=0, le=0.2, description="sensor noise sigma, 0-1 units")
    color_temperature_shift: float = Field(0.0, ge=-1, le=1, description="-1 blue .. +1 warm")


class StageConfig(Strict):
    """One "captured" stage: a still object, a head-mounted-like camera walk."""

    name: str
    n_frames: int = Field(gt=0)
    seed: int = 0
    radius_m: tuple[float, float] = (0.9, 2.2)
    arc_deg: float = Field(300.0, gt=0, le=720, description="azimuth travelled by the walk")
    height_m: tuple[float, float] = (1.2, 1.7)
    head_bob_m: float = Field(0.03, ge=0)
    look_jitter_deg: float = Field(4.0, ge=0)
    n_distractors: int = Field(3, ge=0)
    appearance: AppearanceConfig = AppearanceConfig()
    device_drift_m_per_frame: float = Field(0.0005, ge=0, description="device pose drift (random walk)")
    device_drift_deg_per_frame: float = Field(0.02, ge=0)

    @model_validator(mode="after")
    def _ranges_ordered(self) -> StageConfig:
        for name, (lo, hi) in (("radius_m", self.radius_m), ("height_m", self.height_m)):
            if not 0 < lo <= hi:
                raise ValueError(f"{name} must be 0 < low <= high, got {[lo, hi]}")
        return self


class SimTrainConfig(Strict):
    """The physics-simulated initial training set (random drops, cameras, lights)."""

    n_scenes: int = Field(4, gt=0)
    frames_per_scene: int = Field(50, gt=0)
    n_distractors: tuple[int, int] = (2, 5)
    camera_distance_m: tuple[float, float] = (0.8, 2.5)
    camera_elevation_deg: tuple[float, float] = (15.0, 70.0)
    light_intensity: tuple[float, float] = (0.7, 1.3)
    appearance: AppearanceConfig = AppearanceConfig()
    seed: int = 1000


class SimConfig(Strict):
    """Everything the simulator (``selfpose synth``) needs."""

    camera: CameraConfig = CameraConfig()
    noise: NoiseConfig = NoiseConfig()
    train: SimTrainConfig = SimTrainConfig()
    stages: list[StageConfig] = Field(
        default_factory=lambda: [
            StageConfig(name="stage1", n_frames=389, seed=1, appearance=AppearanceConfig(light_intensity=0.6)),
            StageConfig(name="stage2", n_frames=415, seed=2, appearance=AppearanceConfig(light_intensity=1.4)),
            StageConfig(name="stage3", n_frames=429, seed=3, appearance=AppearanceConfig(light_intensity=0.9)),
        ]
    )
    physics_steps: int = Field(1500, gt=0, description="MuJoCo steps (2 ms) to let objects settle")
    write_workers: int = Field(2, ge=1, description="threads writing PNGs")


class SelfposeConfig(Strict):
    """The whole configuration of one selfpose run."""

    seed: int = 0
    workdir: Path = Path("outputs")
    sim: SimConfig = SimConfig()

    def digest(self) -> str:
        """Content hash (sha256 hex, 16 chars) of the canonical JSON of this config."""
        payload = json.dumps(self.model_dump(mode="json"), sort_keys=True)
        return hashlib.sha256(payload.encode()).hexdigest()[:16]


def format_validation_error(err: ValidationError, source: str) -> str:
    """One line per problem: ``source: dotted.key.path: message``."""
    lines = []
    for e in err.errors():
        path = ".".join(str(p) for p in e["loc"]) or "<root>"
        lines.append(f"{source}: {path}: {e['msg']}")
    return "; ".join(lines)


def config_from_dict(data: dict[str, Any], source: str = "<dict>") -> SelfposeConfig:
    """Validate a plain dict into :class:`SelfposeConfig`; raises :class:`InputError`."""
    try:
        return SelfposeConfig.model_validate(data)
    except ValidationError as err:
        raise InputError(source, format_validation_error(err, "config").removeprefix("config: ")) from None


def load_config(path: str | Path | None = None, overrides: dict[str, Any] | None = None) -> SelfposeConfig:
    """Load a YAML config (default ``configs/default.yaml``), deep-merge ``overrides``, validate.

    Raises :class:`InputError` naming the file and the dotted key path of each problem.
    """
    path = Path(path) if path is not None else CONFIG_DIR / "default.yaml"
    if not path.is_file():
        raise InputError(path, "config file not found")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as err:
        raise InputError(path, f"not valid YAML: {str(err).splitlines()[0]}") from None
    if not isinstance(data, dict):
        raise InputError(path, "a config must be a mapping at the top level")
    if overrides:
        data = deep_merge(data, overrides)
    return config_from_dict(data, str(path))


def deep_merge(base: dict[str, Any], extra: dict[str, Any]) -> dict[str, Any]:
    """Recursive dict merge; values of ``extra`` win. Returns a new dict."""
    out = dict(base)
    for k, v in extra.items():
        out[k] = deep_merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


ConfigName = Literal["default", "tiny", "paper"]


def named_config(name: ConfigName) -> SelfposeConfig:
    """Load one of the shipped configs by name."""
    return load_config(CONFIG_DIR / f"{name}.yaml")
