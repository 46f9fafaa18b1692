"""The one config system: pydantic models loaded from YAML in ``configs/``.

Unknown keys and bad values are rejected at load time with the key's dotted path
(``sim.stages.1.n_frames: Input should be greater than 0``). Each section belongs to
one part of the library; a YAML file may leave out any key to take its default.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Annotated, Any, ClassVar, Literal, Self

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from selfpose.errors import InputError

CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs"


class Strict(BaseModel):
    """Base for every config section: unknown keys are errors, models are immutable."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    def digest(self) -> str:
        """Content hash (sha256 hex, 16 chars) of this section's canonical JSON: cache keys use it."""
        payload = json.dumps(self.model_dump(mode="json"), sort_keys=True)
        return hashlib.sha256(payload.encode()).hexdigest()[:16]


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
    disparity_step_per_m: float = Field(
        0.0, ge=0, description="structured-light disparity quantisation: inverse depth 1/z is rounded to steps of "
        "this (1/m), so depth steps grow as z^2 x this; 0 = none (Kinect v1: 1/8 px / (585 px x 7.5 cm) = 0.00285)")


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
    n_frames: int = Field(gt=0, description="frames of the walk, dropped ones included")
    seed: int = 0
    radius_m: tuple[float, float] | None = Field(
        None, description="walking distance from the object, metres; None: from the object's diameter "
        "(selfpose.sim.sizing: 0.9-2.2 m for the 0.80 m robot, 0.25-0.5 m for a 5 cm object, linear between)")
    arc_deg: float = Field(300.0, gt=0, le=720, description="azimuth travelled by the walk")
    height_m: tuple[float, float] | None = Field(
        None, description="eye height above the floor, metres; None: from the object's diameter "
        "(1.2-1.7 m for the robot, 0.2-0.4 m for a 5 cm object, linear between)")
    head_bob_m: float = Field(0.03, ge=0)
    look_jitter_deg: float = Field(4.0, ge=0)
    capture_fps: float = Field(15.0, gt=0, description="frames per second of the walk (walking cadence is 1.8 "
                                                       "steps/s): a low rate means more motion per frame")
    head_turn_deg: float = Field(0.0, ge=0, le=45, description="amplitude of head turns: the gaze swings off the "
                                                                "object in yaw (and half of it in pitch)")
    head_turn_hz: float = Field(0.4, gt=0, description="frequency of the head turns, per second of the walk")
    jerk_deg: float = Field(0.0, ge=0, le=45, description="size of sudden head jerks (a gaze jump that decays "
                                                          "by half each frame)")
    jerk_probability: float = Field(0.0, ge=0, le=1, description="chance per frame that a jerk starts")
    drop_fraction: float = Field(0.0, ge=0, lt=1, description="share of frames dropped at random (never the "
                                                              "first): their ids are missing from the scene")
    n_distractors: int = Field(3, ge=0)
    distractor_scale: float | None = Field(
        None, gt=0, description="distractor sizes (0.06-0.3 m at 1) are scaled by this; None: object diameter / "
        "the robot's 0.80 m")
    appearance: AppearanceConfig = AppearanceConfig()
    device_drift_m_per_frame: float = Field(0.0005, ge=0, description="device pose drift (random walk)")
    device_drift_deg_per_frame: float = Field(0.02, ge=0)

    @model_validator(mode="after")
    def _ranges_ordered(self) -> StageConfig:
        for name, rng in (("radius_m", self.radius_m), ("height_m", self.height_m)):
            if rng is None:
                continue
            lo, hi = rng
            if not 0 < lo <= hi:
                raise ValueError(f"{name} must be 0 < low <= high, got {[lo, hi]}")
        return self


class SimTrainConfig(Strict):
    """The physics-simulated initial training set (random drops, cameras, lights)."""

    n_scenes: int = Field(16, gt=0)
    frames_per_scene: int = Field(50, gt=0)
    n_distractors: tuple[int, int] = (2, 5)
    camera_distance_m: tuple[float, float] | None = Field(
        None, description="camera to object distance, metres; None: from the object's diameter (0.8-2.5 m for "
        "the 0.80 m robot, 0.25-0.7 m for a 5 cm object, linear between)")
    distractor_scale: float | None = Field(
        None, gt=0, description="distractor sizes (0.06-0.3 m at 1) are scaled by this; None: object diameter / "
        "the robot's 0.80 m")
    camera_elevation_deg: tuple[float, float] = (15.0, 70.0)
    light_intensity: tuple[float, float] = (0.8, 1.2)
    appearance: AppearanceConfig = AppearanceConfig()
    upright_probability: float = Field(0.8, ge=0, le=1, description="share of drops that start the target upright")
    seed: int = 1000


# The shipped robot (data/models/models_info.json diameter, mm, in metres as the model loader
# computes it), the median depth of its centre in the shipped captured stages and the helmet's
# focal length: the relative lengths and pixel sizes of AnnotateConfig default to today's
# robot values at these (selfpose.annotate.scale).
ROBOT_DIAMETER_M = 802.7608610289866 / 1000.0
ROBOT_RANGE_M = 2.05
ROBOT_FOCAL_PX = 252.0
ROBOT_IMAGE_PX = ROBOT_FOCAL_PX * ROBOT_DIAMETER_M / ROBOT_RANGE_M


def _robot_relative(value: float | tuple[float | None, ...]) -> float | tuple[float | None, ...]:
    """A length (metres, or a tuple of them) on the robot in robot diameters."""
    if isinstance(value, tuple):
        return tuple(None if v is None else v / ROBOT_DIAMETER_M for v in value)
    return value / ROBOT_DIAMETER_M


def _one_form(data: Any, pairs: tuple[tuple[str, str], ...]) -> Any:
    """Raw config ``data`` with each length of ``pairs`` ((relative, absolute) field names) in
    one form: an absolute value given replaces the relative default; both given is an error
    naming the key."""
    if not isinstance(data, dict):
        return data
    data = dict(data)
    for rel, absolute in pairs:
        if data.get(absolute) is not None:
            if data.get(rel) is not None:
                raise ValueError(f"{rel} and {absolute} both set: give this length once, relative to the "
                                 f"object ({rel}) or absolute ({absolute})")
            data[rel] = None
    return data


def _check_set(model: BaseModel, pairs: tuple[tuple[str, str], ...], optional: frozenset[str] = frozenset()) -> None:
    """ValueError naming the first length of ``pairs`` set in neither form (unless ``optional``)."""
    for rel, absolute in pairs:
        if getattr(model, rel) is None and getattr(model, absolute) is None and rel not in optional:
            raise ValueError(f"set {rel} (relative to the object) or {absolute} (absolute)")


class ScaledSection(Strict):
    """A config section whose object-dependent lengths, ``SCALED`` ((relative, absolute) field
    pairs), are each given once: relative to the object, or absolute (both: an error)."""

    SCALED: ClassVar[tuple[tuple[str, str], ...]] = ()

    @model_validator(mode="before")
    @classmethod
    def _length_once(cls, data: Any) -> Any:
        return _one_form(data, cls.SCALED)

    @model_validator(mode="after")
    def _lengths_set(self) -> Self:
        _check_set(self, self.SCALED)
        return self


class AnnotateConfig(Strict):
    """The annotation module (``selfpose annotate``, stages 1-7).

    Each length that depends on the object is given once: relative to the object's
    diameter (``icp_thresholds``, the shipped form) or in metres (``icp_thresholds_m``);
    pixel minimums relative to the object's expected image size f x diameter / range, or in
    pixels (``min_mask_px``). :func:`selfpose.annotate.scale.resolve_lengths` turns them into
    metres and pixels for one object; a relative length is never below its share of
    ``noise_diameter_sigmas`` x the depth noise sigma at the object's range."""

    # 1 collect
    min_valid_depth_fraction: float = Field(0.05, ge=0, le=1, description="frames with less valid depth are rejected")
    depth_min_m: float = Field(0.1, gt=0, description="depth below this counts as missing")
    depth_max_m: float = Field(6.0, gt=0, description="depth above this counts as missing")
    # 2-3 boxes, initial pose, segmentation from the model at the initial pose
    box_margin: float | None = Field(
        12 / ROBOT_IMAGE_PX, ge=0, description="boxes from initial poses grow by this, in image sizes")
    box_margin_px: int | None = Field(None, ge=0, description="box_margin in pixels")
    seg_distance: float | None = Field(
        _robot_relative(0.08), gt=0, description="depth points this close to the posed model are segmented, in object "
        "diameters")
    seg_distance_m: float | None = Field(None, gt=0, description="seg_distance in metres")
    support_plane_sigmas: float | None = Field(
        None, gt=0, description="segmentation from the model leaves out the dominant plane around the object (the "
        "surface it stands on) within this many depth-noise sigmas of it, e.g. 3 for small objects on a table "
        "(None: keeps it; removing it costs the robot labels: docs/experiments.md)")
    predict_every: int = Field(
        1, ge=1, description="stage 3 runs the trained pose model on every k-th frame that has a stage-2 box (the "
        "first, then every k-th after it): the global pose is fused from those views and every tracked frame is "
        "still labelled, but the consensus and the view checks that reject a false instance see k times fewer "
        "views; given initial poses (--init-poses) are used on every frame")
    # 4 selection
    min_confidence: float = Field(0.15, ge=0, le=1, description="6DPoseCNN confidence x detector score below: not selected")
    min_mask_area: float | None = Field(
        150 / ROBOT_IMAGE_PX**2, gt=0, description="masks smaller than this are not selected, in squared image sizes")
    min_mask_px: int | None = Field(None, ge=1, description="min_mask_area in pixels")
    min_mask_depth_fraction: float = Field(0.3, ge=0, le=1, description="share of mask pixels with valid depth")
    # per-frame work of stages 5-6 (ICP, odometry, object observations)
    workers: int = Field(
        2, ge=1, description="threads for per-frame work in stages 5-6; Open3D runs single-threaded inside them, "
        "so results do not depend on this or on thread timing")
    # 5 local ICP (Eq. 1), multi-scale, Tukey kernel, point-to-plane against the model's normals
    icp_model_points: int = Field(20000, ge=100, description="points sampled on the model surface")
    icp_target_points: int = Field(
        20000, ge=100, description="local ICP's (stage 5) Open3D target: the first this many model samples (at most "
        "icp_model_points, exact normals); Open3D rebuilds the target's KD-tree every call, so a smaller target is "
        "faster and coarser")
    icp_facing_min_cos: float | None = Field(
        -0.3, ge=-1, le=1, description="local ICP's target keeps the model samples whose normal faces the camera "
        "at the initial pose with a cosine above this (None: the whole model)")
    icp_voxel: float | None = Field(
        _robot_relative(0.01), gt=0, description="observed points are voxel-downsampled by this, in object diameters")
    icp_voxel_m: float | None = Field(None, gt=0, description="icp_voxel in metres")
    icp_scale_voxels: tuple[float, ...] | None = Field(
        _robot_relative((0.025, 0.015, 0.01)), description="per ICP scale, a further voxel of the observed points: "
        "coarse scales on fewer points (None: icp_voxel_m at every scale), in object diameters")
    icp_scale_voxels_m: tuple[float, ...] | None = Field(None, description="icp_scale_voxels in metres")
    icp_thresholds: tuple[float, ...] | None = Field(
        _robot_relative((0.06, 0.025, 0.01)), description="correspondence distance per scale, in object diameters")
    icp_thresholds_m: tuple[float, ...] | None = Field(None, description="icp_thresholds in metres")
    icp_iterations: tuple[int, ...] = Field((12, 8, 6), description="iterations per scale")
    icp_capture_m: float | None = Field(
        None, gt=0, description="local ICP's first scale matches at least this far (metres): the initial poses' "
        "translation error, which is the pose source's, not the object's (None: the derived thresholds)")
    icp_min_points: int = Field(60, ge=3, description="fewer segmented points: the view is rejected")
    icp_min_fitness: float = Field(0.5, ge=0, le=1, description="lower final fitness: ICP failed")
    icp_max_rmse: float | None = Field(
        _robot_relative(0.006), gt=0, description="local ICP fails with a larger inlier RMSE, in object diameters")
    icp_max_rmse_m: float | None = Field(None, gt=0, description="icp_max_rmse in metres")
    # 6 camera poses, fusion, global ICP (Eq. 2)
    camera_poses: Literal["slam", "device"] = "slam"
    odometry_method: Literal["point_to_plane", "hybrid", "intensity"] = "hybrid"
    odometry_max_width: int = Field(
        160, ge=32, description="odometry images are subsampled to at most this width (the object pose graph "
        "removes the drift that a coarser image leaves; a wider one costs time in proportion)")
    odometry_iterations: tuple[int, ...] = Field(
        (10, 6, 4), min_length=1, description="Gauss-Newton steps per pyramid level, coarsest first (each level halves "
        "the resolution)")
    odometry_max_depth_m: float = Field(4.0, gt=0)
    odometry_max_motion_m: float = Field(0.3, gt=0, description="larger frame-to-frame motion: lost track")
    odometry_max_deviation_m: float = Field(
        0.08, gt=0, description="a step farther than this from its prediction (constant velocity, or the matched "
        "keypoints' motion) has failed (retried against the frame before, then lost track)")
    odometry_min_fitness: float = Field(0.3, ge=0, le=1, description="lower overlap: lost track")
    odometry_anchor_check: float = Field(
        0.5, ge=0, description="a step that carries an object's stage-2 detection (its anchor) more than this many box "
        "sizes from the object's box in the next frame is redone from a start that carries it there, and the redo kept "
        "if it halves that distance: a floor or table plane slides under odometry (selfpose/annotate/anchors.py; 0: off)")
    odometry_features: int = Field(
        1000, ge=0, description="ORB keypoints per frame (selfpose/annotate/features.py): their matches give the "
        "motion that odometry restarts from when its constant-velocity result disagrees with them, and place a lost "
        "frame against keyframes (0: off; unused by point_to_plane odometry and on frames without colour)")
    odometry_feature_tolerance_m: float = Field(
        0.03, gt=0, description="matched keypoints this close after a motion agree with it (RANSAC and the check)")
    odometry_feature_min_inliers: int = Field(
        15, ge=3, description="a feature motion explaining fewer matches is not used")
    odometry_feature_min_agreement: float = Field(
        0.5, ge=0, le=1, description="an odometry result that keeps a smaller share of the feature motion's matches "
        "disagrees with it")
    loop_closure_stride: int = Field(10, ge=1, description="keyframe spacing for loop-closure candidates")
    loop_closure_min_gap: int = Field(
        30, ge=2, description="frames apart in capture order (frame-id steps, lost frames counted) for a loop-closure edge")
    loop_closure_max_distance_m: float = Field(0.5, gt=0)
    loop_closure_max_angle_deg: float = Field(30.0, gt=0)
    loop_closure_min_agreement: float = Field(
        0.75, ge=0, le=1, description="a loop closure counts when at least this share of its later frame's depth "
        "agrees with the earlier frame's (within relocalise_depth_tolerance_m), as a relocalisation must")
    slam_method: Literal["odometry", "model"] = Field(
        "odometry", description="SLAM camera poses: 'odometry' (frame-to-frame odometry chain, loop closures, pose "
        "graph) or 'model' (frame-to-model tracking against a TSDF model, constant-velocity prior, relocalisation; "
        "selfpose/annotate/model_track.py)")
    model_max_width: int = Field(320, ge=32, description="frame-to-model tracking: images subsampled to at most this width")
    model_voxel_m: float = Field(0.01, gt=0, description="frame-to-model tracking: TSDF voxel")
    model_block_resolution: int = Field(16, ge=4, description="TSDF voxel blocks of this many voxels a side")
    model_block_count: int = Field(10000, ge=100, description="TSDF voxel blocks allocated at first")
    model_trunc_voxels: float = Field(8.0, gt=0, description="TSDF truncation distance in voxels")
    model_depth_max_m: float = Field(3.0, gt=0, description="frame-to-model tracking and the model: farther depth is unused")
    model_depth_diff_m: float = Field(0.07, gt=0, description="frame-to-model correspondences: depth difference")
    model_iterations: tuple[int, ...] = Field((6, 3, 1), description="frame-to-model iterations per level, coarse first")
    model_min_fitness: float = Field(0.3, ge=0, le=1, description="lower overlap with the ray-cast model: step failed")
    model_max_step_m: float = Field(
        0.15, gt=0, description="a step farther than this per frame interval from its prediction is implausible")
    model_max_step_deg: float = Field(20.0, gt=0, description="the same, rotation")
    model_velocity_max_gap: int = Field(
        3, ge=1, description="after a gap of more frame intervals the motion prior is dropped (no motion)")
    model_velocity_damping: float = Field(
        0.5, ge=0, le=1, description="the motion prior is this share of the last step (1: constant velocity; less "
        "keeps a weakly constrained direction from running away)")
    relocalise: bool = Field(
        True, description="a failed step is relocalised against keyframes (frame-to-model tracking: checked against "
        "the model; the odometry chain: odometry started from matched keypoints)")
    keyframe_stride: int = Field(10, ge=1, description="every this many tracked frames a keyframe is kept")
    relocalise_keyframes: int = Field(8, ge=1, description="keyframes tried per relocalisation")
    relocalise_accept_fitness: float = Field(
        0.9, ge=0, le=1, description="a relocalisation with this agreement ends the search")
    relocalise_depth_tolerance_m: float = Field(
        0.03, gt=0, description="relocalisation check: frame depth this close to the ray-cast model agrees")
    relocalise_min_coverage: float = Field(
        0.5, ge=0, le=1, description="relocalisation check: least share of the frame's depth the model sees")
    relocalise_min_agreement: float = Field(
        0.75, ge=0, le=1, description="relocalisation check: least share of the covered depth that agrees")
    relocalise_global_every: int = Field(
        5, ge=1, description="global registration (FPFH + RANSAC) on every this-many-th failed frame in a row")
    relocalise_global_voxel_m: float = Field(0.05, gt=0, description="global registration voxel")
    relocalise_global_iterations: int = Field(100000, ge=100, description="global registration RANSAC hypotheses")
    relocalise_search_deg: tuple[Annotated[float, Field(ge=0)], Annotated[float, Field(ge=0)]] = Field(
        (40.0, 20.0), description="relocalisation by depth alone (selfpose/annotate/view_search.py): registration "
        "started from the last pose turned by every yaw and pitch within these half-ranges, degrees ((0, 0): off); on "
        "every relocalise_global_every-th failed frame in a row")
    relocalise_search_step_deg: float = Field(10.0, gt=0, description="grid step of that rotation search, degrees")
    new_segment_after: int = Field(
        3, ge=0, description="odometry chain: the this-many-th failed frame with depth in a row starts a new track "
        "segment (its own world frame; the failed frames before it are placed backwards from it), which stage 6b ties "
        "to the object; track-camera keeps the first segment only (0: never, the track waits for a relocalisation)")
    refine_camera_poses: int = Field(0, ge=0, description="rounds of frame-to-map ICP after the pose graph")
    map_voxel_m: float = Field(0.01, gt=0, description="voxel of the scene map used to refine camera poses")
    map_pixel_stride: int = Field(3, ge=1, description="depth pixels sampled per frame for the map")
    map_icp_threshold_m: tuple[float, ...] = Field((0.03, 0.01), description="frame-to-map ICP per scale")
    map_icp_iterations: int = Field(8, ge=1, description="frame-to-map ICP iterations per scale")
    map_source_voxel_m: float = Field(0.02, gt=0, description="frame points registered to the map: voxel")
    fusion_distance: float | None = Field(
        _robot_relative(0.012), gt=0, description="view points this close to the local pose are fused, in object "
        "diameters")
    fusion_distance_m: float | None = Field(None, gt=0, description="fusion_distance in metres")
    fusion_voxel: float | None = Field(
        _robot_relative(0.005), gt=0, description="voxel of the fused cloud, in object diameters")
    fusion_voxel_m: float | None = Field(None, gt=0, description="fusion_voxel in metres")
    outlier_rotation_deg: float = Field(10.0, gt=0, description="views farther from the consensus are outliers")
    outlier_translation: float | None = Field(
        _robot_relative(0.03), gt=0, description="views farther (translation) from the consensus are outliers, in "
        "object diameters")
    outlier_translation_m: float | None = Field(None, gt=0, description="outlier_translation in metres")
    global_icp_thresholds: tuple[float, ...] | None = Field(
        _robot_relative((0.02, 0.008, 0.004)), description="global ICP (Eq. 2) correspondence distance per scale, in "
        "object diameters")
    global_icp_thresholds_m: tuple[float, ...] | None = Field(None, description="global_icp_thresholds in metres")
    global_icp_iterations: tuple[int, ...] = Field((8, 8, 8))
    global_icp_scale_voxels: tuple[float | None, ...] | None = Field(
        None, description="per global-ICP scale, the fused cloud is voxel-downsampled by this (None: as fused), in "
        "object diameters")
    global_icp_scale_voxels_m: tuple[float | None, ...] | None = Field(
        None, description="global_icp_scale_voxels in metres")
    global_min_fitness: float = Field(0.3, ge=0, le=1)
    global_registration_fallback: bool = Field(
        True, description="register the model to all views' segmented points when the view consensus is weak")
    global_fallback_view_share: float = Field(
        0.2, ge=0, le=1, description="weak: fewer consensus views than this share of views with a prediction")
    global_registration_voxel: float | None = Field(
        _robot_relative(0.015), gt=0, description="FPFH feature voxel of the fallback, in object diameters")
    global_registration_voxel_m: float | None = Field(None, gt=0, description="global_registration_voxel in metres")
    global_registration_iterations: int = Field(20000, gt=0, description="RANSAC hypotheses of the fallback")
    global_registration_plane: float | None = Field(
        _robot_relative(0.01), gt=0, description="floor-plane distance of the fallback, in object diameters")
    global_registration_plane_m: float | None = Field(None, gt=0, description="global_registration_plane in metres")
    global_registration_cluster: float | None = Field(
        _robot_relative(0.03), gt=0, description="DBSCAN radius of the fallback, in object diameters")
    global_registration_cluster_m: float | None = Field(None, gt=0, description="global_registration_cluster in metres")
    anchor_object_runs: bool = Field(
        True, description="re-anchor the cameras of each run of views of the object (the object left the view and "
        "came back) onto the best-seen run's object pose before the consensus (selfpose.annotate.object_runs)")
    object_run_gap: int = Field(
        15, ge=1, description="frames without a converged view of the object that end a run of views")
    object_run_span: int | None = Field(
        None, ge=1, description="a run of views is also cut after this many frames, so a track that drifts while "
        "the object stays in view is re-anchored piece by piece (None: runs end at gaps only)")
    min_instance_views: int = Field(
        3, ge=1, description="an object instance in fewer consensus views is a false detection, rejected")
    graph_min_fitness: float = Field(0.2, ge=0, le=1, description="instances below this skip the pose graph")
    graph_rounds: int = Field(
        1, ge=1, description="pose-graph rounds (observations re-predicted each round)")
    graph_reregister: bool = Field(False, description="Eq. 2 again on the re-fused cloud after the graph")
    object_pose_graph: bool = Field(True, description="refine cameras and objects jointly (objects as landmarks)")
    graph_seg_distance: float | None = Field(
        _robot_relative(0.02), gt=0, description="points this close to the predicted model are observed, in object "
        "diameters")
    graph_seg_distance_m: float | None = Field(None, gt=0, description="graph_seg_distance in metres")
    graph_icp_thresholds: tuple[float, ...] | None = Field(
        _robot_relative((0.015, 0.006)), description="nearest-point association, in object diameters")
    graph_icp_thresholds_m: tuple[float, ...] | None = Field(None, description="graph_icp_thresholds in metres")
    graph_association: Literal["projective", "nearest"] = Field(
        "projective", description="object observations' ICP partners: where each pixel's ray hits the ray-cast model "
        "(unbiased under depth noise along the ray) or the nearest model sample")
    graph_projective_thresholds: tuple[float, ...] | None = Field(
        _robot_relative((0.04, 0.015)), description="Tukey k per scale of the projective observation ICP (later "
        "rounds), in object diameters")
    graph_projective_thresholds_m: tuple[float, ...] | None = Field(
        None, description="graph_projective_thresholds in metres")
    graph_first_projective_thresholds: tuple[float, ...] | None = Field(
        _robot_relative((0.05, 0.015)), description="the same, first round (unrefined cameras), in object diameters")
    graph_first_projective_thresholds_m: tuple[float, ...] | None = Field(
        None, description="graph_first_projective_thresholds in metres")
    graph_first_seg_distance: float | None = Field(
        _robot_relative(0.05), gt=0, description="first round (unrefined cameras), in object diameters")
    graph_first_seg_distance_m: float | None = Field(None, gt=0, description="graph_first_seg_distance in metres")
    graph_first_icp_thresholds: tuple[float, ...] | None = Field(
        _robot_relative((0.04, 0.015, 0.006)), description="nearest-point association, first round (unrefined "
        "cameras), in object diameters")
    graph_first_icp_thresholds_m: tuple[float, ...] | None = Field(
        None, description="graph_first_icp_thresholds in metres")
    graph_icp_iterations: int = Field(3, ge=1, description="per scale")
    graph_depth_check: bool = Field(
        True, description="an object observation constrains the graph only where a label at its pose passes stage "
        "7's depth checks (visible, agreeing with the frame's depth, not seen through)")
    graph_rescue_fitness_ratio: float = Field(
        0.9, ge=0, le=1, description="first round: an observation below this x the median fitness so far is "
        "redone from the frame's local ICP poses (the fittest is kept); 0 = never")
    graph_rescue_min_gain: float = Field(
        0.05, ge=0, le=1, description="a rescue observation replaces the first one only if its fitness is higher by this")
    graph_drift_chunk: int = Field(
        2, ge=0, description="first round: frames observed in order this many at a time, each chunk predicted "
        "from the camera correction of the chunks before (follows track drift); 0 = all from the raw track")
    graph_start_from_observations: bool = Field(
        True, description="the pose graph starts each observed camera where its object observations place it "
        "(else at the track's pose): Open3D's line process weighs an observation by its residual at the start, so a "
        "correct observation of a drifted camera would be pruned before it could pull the camera")
    graph_motion_weight_device: float = Field(
        1.0, gt=0, description="scales the information of camera-motion edges of device camera poses")
    graph_motion_weight_slam: float = Field(
        0.001, gt=0, description="scales the information of camera-motion edges of SLAM camera poses (Open3D's "
        "odometry information is far more certain than the track's relative motion is: at 1 they hold its drift)")
    graph_object_weight: float = Field(4.0, gt=0, description="scales the information of object observations")
    graph_voxel: float | None = Field(
        _robot_relative(0.015), gt=0, description="observed points of the object edges: voxel, in object diameters")
    graph_voxel_m: float | None = Field(None, gt=0, description="graph_voxel in metres")
    graph_icp_max_points: int = Field(
        800, ge=6, description="object-edge ICP uses at most this many of the voxelised points (a fixed "
        "subsample; the edge's information uses all of them)")
    # 7 labels (Eq. 3) and their checks against observed depth
    visib_delta: float | None = Field(
        _robot_relative(0.015), gt=0, description="BOP depth test tolerance for mask_visib, in object diameters")
    visib_delta_m: float | None = Field(None, gt=0, description="visib_delta in metres")
    agree_tolerance: float | None = Field(
        _robot_relative(0.02), gt=0, description="|observed - rendered| within this agrees, in object diameters")
    agree_tolerance_m: float | None = Field(None, gt=0, description="agree_tolerance in metres")
    min_depth_inlier_fraction: float = Field(
        0.9, ge=0, le=1, description="a label with a smaller share of its visible pixels within "
        "agree_tolerance_m of the observed depth is rejected")
    max_view_disagreement: float | None = Field(
        _robot_relative(0.01), gt=0, description="a label farther (ADD) than this from its view's own confident local "
        "ICP pose: rejected (the camera track drifted along the surface, where the depth check cannot see it), in "
        "object diameters")
    max_view_disagreement_m: float | None = Field(None, gt=0, description="max_view_disagreement in metres")
    view_check_min_fitness: float = Field(
        0.85, ge=0, le=1, description="local ICP poses at least this fit are confident enough to veto a label")
    refutation_window_frames: int = Field(
        30, ge=0, description="a label is rejected when a frame at most this many frames away (capture order) "
        "sees at least as much of the same instance and its depth contradicts most of it (labels."
        "refuted_by_neighbours); 0: off")
    min_confirmed_view_share: float = Field(
        0.75, ge=0, le=1, description="a global pose that fewer of its confident views confirm (after the pose "
        "graph) gets the global-registration fall-back, and the better-confirmed pose is kept")
    view_check_depth: bool = Field(
        True, description="the weakly-confirmed check (and its global-registration retry) counts only confident "
        "views whose own local ICP pose passes stage 7's depth checks")
    view_check_min_views: int = Field(
        10, ge=1, description="the confirmed-view check needs at least this many confident views")
    max_see_through_fraction: float = Field(0.25, ge=0, le=1, description="more px seen behind the model: rejected")
    min_visib_fract: float = Field(0.05, ge=0, le=1, description="less visible: object out of view, rejected")
    min_visib_area: float | None = Field(
        50 / ROBOT_IMAGE_PX**2, gt=0, description="labels with fewer visible pixels are rejected, in squared image "
        "sizes")
    min_visib_px: int | None = Field(None, ge=1, description="min_visib_area in pixels")
    depth_noise: NoiseConfig = Field(
        NoiseConfig(), description="the sensor's depth noise; its axial sigma(z) sets the noise floor of the lengths")
    noise_diameter_sigmas: float = Field(
        110.0, gt=0, description="relative lengths are taken of max(diameter, this x the depth noise sigma at the "
        "object's range): the robot (0.80 m) is unchanged up to 2.19 m, a 5 cm object at 0.6 m is sized as 14 cm")
    seed: int = 0

    @model_validator(mode="before")
    @classmethod
    def _length_once(cls, data: Any) -> Any:
        """A length given in metres (``X_m``) or pixels (``X_px``) replaces its relative form
        ``X``; both given is an error naming the key."""
        return _one_form(data, SCALED_FIELDS)

    def scaled(self, rel: str) -> Any:
        """The length ``rel`` as given: the absolute value (``rel``'s ``_m``/``_px`` field) when
        set, else the relative one; see :func:`selfpose.annotate.scale.resolve_lengths`."""
        absolute = dict(SCALED_FIELDS)[rel]
        value = getattr(self, absolute)
        return value if value is not None else getattr(self, rel)

    @model_validator(mode="after")
    def _scales_match(self) -> AnnotateConfig:
        _check_set(self, SCALED_FIELDS, OPTIONAL_SCALED)
        thr, vox = self.scaled("icp_thresholds"), self.scaled("icp_scale_voxels")
        if len(thr) != len(self.icp_iterations) or not thr:
            raise ValueError("icp_thresholds and icp_iterations must be non-empty and of equal length")
        if vox is not None and len(vox) != len(thr):
            raise ValueError("icp_scale_voxels must have one voxel per ICP scale (icp_thresholds)")
        gthr, gvox = self.scaled("global_icp_thresholds"), self.scaled("global_icp_scale_voxels")
        if len(gthr) != len(self.global_icp_iterations) or not gthr:
            raise ValueError("global_icp_thresholds and global_icp_iterations must match in length")
        if gvox is not None and len(gvox) != len(gthr):
            raise ValueError("global_icp_scale_voxels must have one voxel per global ICP scale")
        if self.depth_min_m >= self.depth_max_m:
            raise ValueError("depth_min_m must be below depth_max_m")
        return self


SCALED_FIELDS: tuple[tuple[str, str], ...] = tuple(
    (name, f"{name}_m") for name in (
        "seg_distance", "icp_voxel", "icp_scale_voxels", "icp_thresholds", "icp_max_rmse", "fusion_distance",
        "fusion_voxel", "outlier_translation", "global_icp_thresholds", "global_icp_scale_voxels",
        "global_registration_voxel", "global_registration_plane", "global_registration_cluster",
        "graph_seg_distance", "graph_icp_thresholds", "graph_projective_thresholds",
        "graph_first_projective_thresholds", "graph_first_seg_distance", "graph_first_icp_thresholds", "graph_voxel",
        "visib_delta", "agree_tolerance", "max_view_disagreement")
) + (("box_margin", "box_margin_px"), ("min_mask_area", "min_mask_px"), ("min_visib_area", "min_visib_px"))
"""AnnotateConfig's object-dependent lengths: (relative field, absolute field) pairs; the
relative one is in object diameters (pixel ones: in object image sizes, see
selfpose.annotate.scale), the absolute one in metres (pixels)."""
OPTIONAL_SCALED = frozenset({"icp_scale_voxels", "global_icp_scale_voxels"})
"""Scaled fields that may be None in both forms (an optional per-scale voxel)."""

class CompositeStageConfig(Strict):
    """One stage composited into a real capture: which of its frames, in which order, where
    the object stands and how it is lit."""

    name: str
    first_frame: int = Field(ge=0, description="position in the capture's frame list (0: its first) of the stage's first frame")
    n_frames: int = Field(gt=0)
    reverse: bool = Field(False, description="walk the capture backwards from first_frame")
    seed: int = Field(0, description="placement (position, yaw) and noise draws")
    surface: int = Field(0, ge=0, description="which horizontal patch holds the object, by how well the stage's "
                         "views see a placement on it (0: the best)")
    exposure: float = Field(1.0, gt=0, description="gain on the whole composited colour image: the stage's light level")
    appearance: AppearanceConfig = AppearanceConfig()


class CompositeConfig(Strict):
    """Captured stages composited into a real RGB-D capture (``selfpose synth --backgrounds``):
    the capture gives the camera path, colour, depth noise and clutter; the models are
    rendered standing on a real horizontal surface; lengths in metres."""

    downscale: int = Field(2, ge=1, le=4, description="real frames shrink by this factor, K scaled (2: 640x480 -> 320x240)")
    object_scale: float = Field(1.0, gt=0, description="models are scaled by this and written so to DATASET/models "
                                "(diameter too); 1: true size")
    depth_scale_m: float = Field(0.001, gt=0, description="metres per written depth PNG unit")
    fusion_every: int = Field(5, ge=1, description="every this-th capture frame is fused into the scene cloud")
    fusion_stride_px: int = Field(4, ge=1, description="pixel stride of the fused depth")
    fusion_voxel_m: float = Field(0.02, gt=0, description="voxel of the fused scene cloud")
    fusion_max_depth_m: float = Field(3.0, gt=0, description="depth beyond this is not fused")
    plane_distance_m: float = Field(0.015, gt=0, description="RANSAC inlier distance of the support planes")
    max_planes: int = Field(8, ge=1, description="planar patches searched for")
    plane_min_points: int = Field(200, ge=3, description="smaller patches are ignored")
    plane_cluster_m: float = Field(0.05, gt=0, description="patch connectivity radius (DBSCAN)")
    max_tilt_deg: float = Field(15.0, ge=0, le=90, description="support patches: normal within this of the estimated up")
    cell_m: float = Field(0.02, gt=0, description="grid cell of the free-area search on a patch")
    clearance_m: float = Field(0.02, gt=0, description="points less high above the patch are surface, higher ones clutter")
    placement_views: int = Field(40, ge=1, description="views of a stage sampled to score placements")
    placement_slack: float = Field(0.1, ge=0, le=1, description="placement drawn among those within this share of the "
                                   "best-seen one (and away from earlier stages' placements)")
    view_margin_px: float = Field(4.0, ge=0, description="a well-seen placement lies this far inside the image")
    occlusion_tolerance_m: float = Field(0.02, gt=0, description="real depth nearer than the rendered object by more "
                                         "than this hides it (missing real depth never does)")
    fit_noise: bool = Field(True, description="fit the noise model's axial_base_m to the real depth on the support plane")
    noise_band_m: float = Field(0.03, gt=0, description="real points this close to the support plane measure its noise")
    grey_reference: float = Field(0.35, gt=0, le=1, description="mean linear brightness of the surroundings that counts "
                                  "as light 1 for the rendered object")
    color_balance: float = Field(0.5, ge=0, le=1, description="share of the surroundings' colour cast given to the object")
    light_ring_px: int = Field(12, ge=1, description="the light is estimated in this ring around the object's box")
    stages: list[CompositeStageConfig] = Field(
        default_factory=lambda: [
            CompositeStageConfig(name="stage1", first_frame=0, n_frames=389, seed=1, exposure=0.7,
                                 appearance=AppearanceConfig(light_intensity=0.6)),
            CompositeStageConfig(name="stage2", first_frame=85, n_frames=415, seed=2, exposure=1.3,
                                 appearance=AppearanceConfig(light_intensity=1.4, hue_shift_deg=-6.0)),
            CompositeStageConfig(name="stage3", first_frame=499, n_frames=429, reverse=True, seed=3,
                                 appearance=AppearanceConfig(light_intensity=0.9, hue_shift_deg=8.0, specular=0.2)),
        ]
    )


class SimConfig(Strict):
    """Everything the simulator (``selfpose synth``) needs."""

    camera: CameraConfig = CameraConfig()
    noise: NoiseConfig = NoiseConfig()
    train: SimTrainConfig = SimTrainConfig()
    stages: list[StageConfig] = Field(
        default_factory=lambda: [
            StageConfig(name="stage1", n_frames=389, seed=1, appearance=AppearanceConfig(
                light_intensity=0.55, hue_shift_deg=8.0, saturation=0.8, specular=0.3, color_temperature_shift=0.3,
                rgb_noise=0.02)),
            StageConfig(name="stage2", n_frames=415, seed=2, appearance=AppearanceConfig(
                light_intensity=1.5, hue_shift_deg=-6.0, saturation=1.2, specular=0.5, color_temperature_shift=-0.3,
                rgb_noise=0.015)),
            StageConfig(name="stage3", n_frames=429, seed=3, appearance=AppearanceConfig(
                light_intensity=0.8, hue_shift_deg=12.0, saturation=0.9, specular=0.2, color_temperature_shift=0.5,
                rgb_noise=0.025)),
        ]
    )
    composite: CompositeConfig = CompositeConfig()
    physics_steps: int = Field(1500, gt=0, description="MuJoCo steps (2 ms) to let objects settle")
    write_workers: int = Field(2, ge=1, description="threads writing PNGs")


class DetectorConfig(Strict):
    """Compact YOLO-style anchor-free detector (``selfpose.pose.detector``)."""

    input_scale: float = Field(0.5, gt=0, le=1, description="image is resized by this before the net (at least; "
                               "see min_object_strides)")
    min_object_strides: float | None = Field(
        2.0, gt=0, description="training raises input_scale (up to 1) until the median training box's longer side "
        "spans this many of the finest head stride in the net's input (None: input_scale as given)")
    widths: tuple[int, int, int, int] = (16, 32, 48, 64)
    strides: tuple[int, ...] = Field((8, 16), description="head strides, each one of 8, 16")
    center_radius: float = Field(1.5, gt=0, description="positives: cells within this many strides of the box centre")
    score_threshold: float = Field(0.3, ge=0, le=1)
    nms_iou: float = Field(0.5, gt=0, le=1)
    max_detections: int = Field(10, gt=0)
    epochs: int = Field(20, ge=0)
    batch_size: int = Field(8, gt=0)
    lr: float = Field(3e-3, gt=0)


class PoseModelConfig(Strict):
    """6DPoseCNN and the DenseFusion-style baseline (``selfpose.pose``); lengths in metres."""

    crop_size: int = Field(64, ge=16, description="RGB crop side, pixels (square)")
    box_margin: float = Field(0.1, ge=0, description="crop = box grown by this share per side")
    max_points: int = Field(256, ge=16, description="depth points per crop (random sample)")
    min_points: int = Field(24, ge=4, description="crops with fewer valid depth points are skipped")
    baseline_points: int = Field(256, ge=16, description="DenseFusion-style fixed point count")
    baseline_segmentation: Literal["learned", "depth_gate"] = Field(
        "learned", description="where the DenseFusion-style baseline's points come from, in training and at test "
        "alike: 'learned': its own per-point segmentation net (DenseFusion's separate segmentation stage) on the "
        "crop's depth points, trained first (``epochs_segment``), and the pose net trained and run on points sampled "
        "among those it segments as target; 'depth_gate': the old scheme (trained on ground-truth-mask points, "
        "tested on a depth gate of the box), kept to load checkpoints written before the learned segmentation")
    baseline_seg_dims: tuple[int, int] = Field(
        (32, 64), description="the baseline segmentation net's per-point MLP widths (its global feature has the last)")
    rgb_channels: int = Field(32, gt=0, description="per-pixel colour feature width")
    rgb_widths: tuple[int, int, int] = (16, 32, 64)
    randla_dims: tuple[int, ...] = (16, 32, 64)
    knn: int = Field(12, ge=2)
    decimation: int = Field(4, ge=2, description="RandLA random-sampling ratio per level")
    fusion_dims: tuple[int, int] = (128, 64)
    refine_iterations: int = Field(2, ge=0)
    refine_dims: tuple[int, int] = (64, 128)
    refiner: Literal["regression", "correspondence"] = Field(
        "correspondence", description="6DPoseCNN's refiner: DenseFusion's pose regression from pooled features, or "
        "per-point model correspondences (nearest model surface point + a learned correction and weight) "
        "solved for the pose by ``refine_solver`` (the baseline always regresses)")
    refine_solver: Literal["point_to_plane", "point_to_point"] = Field(
        "point_to_plane", description="the correspondence refiner's pose solve: a weighted point-to-plane "
        "Gauss-Newton step, or weighted Kabsch on the corrected correspondences")
    refine_gate: float | None = Field(
        0.1, gt=0, description="correspondence refiner: a step leaves out the target points farther than this "
        "many object diameters from the model surface at the current estimate (ICP's maximum correspondence "
        "distance; at least 3 x the crop's median target distance, so an estimate far off keeps its points), in "
        "training and at inference; None: every target point counts")
    loss_model_points: int = Field(100, ge=8, description="model points in the ADD loss")
    refine_model_points: int = Field(100000, ge=16, description="surface points (with normals) the "
                                     "correspondence refiner matches against; dense enough that their tangent planes "
                                     "follow a curved surface")
    confidence_w: float = Field(0.015, ge=0, description="DenseFusion confidence regulariser w")
    focal_gamma: float = Field(2.0, ge=0)
    w_pose: float = Field(1.0, ge=0, description="w1 on L_ct")
    w_seg: float = Field(1.0, ge=0, description="w2 on L_s")
    seg_threshold: float = Field(0.5, gt=0, lt=1)
    pose_top_k: int = Field(64, ge=1, description="most confident target points whose poses are averaged (1: DenseFusion's argmax)")
    recrop_iterations: int = Field(
        1, ge=0, description="6DPoseCNN inference: crop again around the model projected at the estimate and refine "
        "from it, this many times (detector boxes are looser than the labelled boxes the net trains on; 0: off)")
    recrop_points: int | None = Field(
        1024, ge=16, description="depth points per re-crop (None: ``max_points``); the re-crop starts "
        "near the pose, so more points there average out more depth noise in the refined pose, while the first "
        "pass keeps the training density")


class TrainConfig(ScaledSection):
    """Two-stage training of the pose model (prediction, then refinement) and the detector."""

    epochs_predict: int = Field(36, ge=0)
    epochs_refine: int = Field(12, ge=0)
    epochs_segment: int = Field(
        8, ge=0, description="the DenseFusion-style baseline's segmentation net (``baseline_segmentation`` "
        "'learned'): epochs of its own stage, before the prediction stage, which then trains on its segmentation")
    batch_size: int = Field(8, gt=0, description="crops per step, padded to the largest and masked")
    lr: float = Field(2e-3, gt=0)
    refine_lr: float = Field(1e-3, gt=0)
    refine_perturb_deg: float = Field(6.0, ge=0, le=90, description="refiner training: the net's estimates "
                                      "rotated by up to this angle (uniform; 0: the estimates as they are)")
    refine_perturb: float | None = Field(
        _robot_relative(0.008), ge=0, description="refiner training: Gaussian translation error added to the net's "
        "estimates, sigma per axis, in each object's diameters")
    refine_perturb_m: float | None = Field(None, ge=0, description="refine_perturb in metres, for every object")
    lr_final_fraction: float = Field(0.1, gt=0, le=1, description="cosine decay of lr to this share")
    confidence_warmup_epochs: int = Field(
        24, ge=0, description="first epochs: plain ADD, confidence held at 1 (with the confidence term from the "
        "start the net lowers its confidences instead of learning rotation)")
    val_fraction: float = Field(0.15, ge=0, lt=1)
    box_jitter: float = Field(0.08, ge=0, description="training box jitter, share of box size")
    crops_per_instance: int = Field(1, gt=0, description="jittered crops made per instance")
    color_jitter: float = Field(0.15, ge=0, description="brightness/contrast jitter amplitude")
    hue_jitter_deg: float = Field(
        15.0, ge=0, le=180, description="training images' hue rotated by up to this (about the grey axis): the "
        "simulation renders one object colour, captures differ")
    saturation_jitter: float = Field(0.3, ge=0, le=1, description="saturation scaled by 1 +- up to this")
    temperature_jitter: float = Field(0.08, ge=0, le=0.5, description="red gain 1 + t, blue 1 - t, |t| up to this")
    depth_noise_m: float = Field(0.002, ge=0, description="extra Gaussian noise on points")
    ema_decay: float | None = Field(
        None, gt=0, lt=1, description="end each stage on an exponential moving average of its weights: per step t "
        "avg <- d avg + (1 - d) w with d = min(ema_decay, (1 + t) / (10 + t)), so in short runs the ramp binds and "
        "the average spans about the last tenth of the stage; None: the last weights")
    num_threads: int = Field(2, gt=0, description="torch CPU threads")
    max_train_frames: int | None = Field(None, gt=0, description="cap on frames read (None: all)")
    seed: int = 0

    SCALED: ClassVar[tuple[tuple[str, str], ...]] = (("refine_perturb", "refine_perturb_m"),)


class PoseConfig(Strict):
    """Learned models: detector, pose network, training."""

    detector: DetectorConfig = DetectorConfig()
    model: PoseModelConfig = PoseModelConfig()
    train: TrainConfig = TrainConfig()


class RegistrationConfig(ScaledSection):
    """GT-free global registration (FPFH + RANSAC) of a model against a depth frame; lengths
    relative to the object's diameter (``voxel``) or in metres (``voxel_m``), as in
    :class:`OnlineConfig`."""

    voxel: float | None = Field(_robot_relative(0.02), gt=0, description="FPFH downsampling voxel, in object "
                                "diameters")
    voxel_m: float | None = Field(None, gt=0, description="voxel in metres")
    remove_plane: bool = Field(True, description="drop the dominant plane (floor/table) first")
    plane_distance: float | None = Field(_robot_relative(0.012), gt=0, description="that plane's inlier distance, "
                                         "in object diameters")
    plane_distance_m: float | None = Field(None, gt=0, description="plane_distance in metres")
    max_range_m: float = Field(4.0, gt=0, description="ignore depth beyond this")
    ransac_iterations: int = Field(60000, gt=0)
    ransac_confidence: float = Field(0.999, gt=0, le=1)
    attempts: int = Field(3, ge=1, description="RANSAC runs (seeds); best by depth agreement")
    seed: int = 0

    SCALED: ClassVar[tuple[tuple[str, str], ...]] = (("voxel", "voxel_m"), ("plane_distance", "plane_distance_m"))


class OnlineConfig(ScaledSection):
    """Per-frame tracking for the AR overlay (``selfpose overlay``): ICP from the previous
    pose, quality gates that declare the track lost, and re-detection.

    Each object-dependent length is given once, as in :class:`AnnotateConfig`: relative to the
    object's diameter (``icp_distances``; the defaults are the robot's former metre values over
    its diameter) or in metres (``icp_distances_m``); ``min_visible_area`` relative to the
    object's squared image size, or ``min_visible_px``. :func:`selfpose.annotate.scale.
    resolve_online` sizes them for one object at its range in each frame."""

    model_spacing: float | None = Field(_robot_relative(0.012), gt=0, description="spacing of the model's "
                                        "visible-surface ICP target points, in object diameters")
    model_spacing_m: float | None = Field(None, gt=0, description="model_spacing in metres")
    max_source_points: int = Field(2500, gt=50, description="frame points used by ICP")
    roi_stride: int = Field(2, ge=1, description="pixel stride inside the object's image box")
    crop_margin: float | None = Field(_robot_relative(0.02), ge=0, description="frame points are taken inside the "
                                      "model's bounding box grown by this, in object diameters")
    crop_margin_m: float | None = Field(None, ge=0, description="crop_margin in metres")
    icp_distances: tuple[float, ...] | None = Field(
        _robot_relative((0.04, 0.015)), min_length=1, description="ICP correspondence distance per level, in "
        "object diameters")
    icp_distances_m: tuple[float, ...] | None = Field(None, min_length=1, description="icp_distances in metres")
    icp_iterations: int = Field(15, gt=0, description="per distance level")
    agree_tol: float | None = Field(_robot_relative(0.02), gt=0, description="|measured - model| depth within "
                                    "this agrees, in object diameters")
    agree_tol_m: float | None = Field(None, gt=0, description="agree_tol in metres")
    min_visible_area: float | None = Field(
        300 / ROBOT_IMAGE_PX**2, gt=0, description="fewer model pixels in view: not tracked, in squared image "
        "sizes (f x diameter / range)^2")
    min_visible_px: int | None = Field(None, ge=1, description="min_visible_area in pixels")
    min_agreement: float = Field(0.55, ge=0, le=1, description="agreeing share of valid model px")
    min_fitness: float = Field(0.3, ge=0, le=1, description="lower ICP fitness: the pose is rejected")
    max_rmse: float | None = Field(_robot_relative(0.012), gt=0, description="larger ICP inlier RMSE: the pose "
                                   "is rejected, in object diameters")
    max_rmse_m: float | None = Field(None, gt=0, description="max_rmse in metres")
    redetect_every: int = Field(1, ge=1, description="while lost, try detection every N frames")
    registration: RegistrationConfig = RegistrationConfig()
    depth_noise: NoiseConfig = Field(
        NoiseConfig(), description="the sensor's depth noise; its axial sigma(z) sets the noise floor of the lengths")
    noise_diameter_sigmas: float = Field(
        110.0, gt=0, description="relative lengths are taken of max(diameter, this x the depth noise sigma at the "
        "object's range), as in AnnotateConfig")

    SCALED: ClassVar[tuple[tuple[str, str], ...]] = tuple(
        (n, f"{n}_m") for n in ("model_spacing", "crop_margin", "icp_distances", "agree_tol", "max_rmse")
    ) + (("min_visible_area", "min_visible_px"),)


ONLINE_SCALED = OnlineConfig.SCALED
"""OnlineConfig's object-dependent lengths: (relative, absolute) field pairs."""
REGISTRATION_SCALED = RegistrationConfig.SCALED
"""RegistrationConfig's object-dependent lengths: (relative, absolute) field pairs."""


class RoundConfig(Strict):
    """A self-learning round (``selfpose round``): split, fine-tuning, promotion, tracking.

    Each captured scene's frames (all of them, labelled or not) are split into three
    contiguous blocks (selfpose.split): train (fine-tuning, on the frames the champion
    labelled), validation (the promotion decision) and test (scored once per model, reported
    only)."""

    split_fractions: tuple[float, float, float] = Field(
        (2 / 3, 1 / 6, 1 / 6), description="shares of each scene's frames in the (train, validation, test) "
        "blocks; each > 0, summing to 1 (default: the paper's 2/3 to fine-tune on, the other third halved)")
    split_seed: int = Field(0, description="picks the blocks' order along each sequence: selfpose.split."
                            "block_order, seed % 6 (0: train, validation, test)")
    split_balance: Literal["labelled", "frames"] = Field(
        "labelled", description="what split_fractions share out: the frames the champion labelled (each block "
        "spans the frames nearest its labelled ones: selfpose.split.split_blocks_balanced; a capture that sees the "
        "object part of the time still gives every block its share) or all frames (split_blocks)")
    finetune_epochs_predict: int = Field(12, ge=0, description="prediction-stage epochs when fine-tuning")
    finetune_epochs_refine: int = Field(5, ge=0, description="refinement-stage epochs when fine-tuning")
    finetune_crops_per_instance: int = Field(
        4, gt=0, description="crops per pseudo-label per fine-tuning epoch, each with its own jittered box "
        "(pose.train.box_jitter): a few labelled frames give the net several boxes of each view to learn from, "
        "so that it does not learn the one crop it was shown")
    finetune_lr: float = Field(5e-4, gt=0)
    finetune_ema_decay: float | None = Field(
        0.98, gt=0, lt=1, description="fine-tuning ends each stage on a moving average of its weights "
        "(pose.train.ema_decay); None: the last weights")
    finetune_confidence_warmup_epochs: int = Field(
        0, ge=0, description="plain-ADD epochs before the confidence term when fine-tuning (the champion's "
        "confidence head is trained already)")
    finetune_detector: bool = Field(
        True, description="also train the detector on the pseudo-labels (off: the champion's detector is kept, and "
        "the fine-tuned pose model crops from its boxes)")
    finetune_detector_from: Literal["scratch", "champion"] = Field(
        "scratch", description="the round's detector starts from new weights at pose.detector's learning rate, "
        "specialised to the round's scenes, or from the champion's weights (its input scale kept) at "
        "finetune_detector_lr, which still finds the object in views unlike the round's")
    finetune_detector_epochs: int = Field(20, ge=0, description="detector epochs in the round")
    finetune_detector_lr: float = Field(1e-3, gt=0, description="detector learning rate when starting from the "
                                        "champion's weights")
    finetune_replay_share: float = Field(
        0.5, ge=0, lt=1, description="share of the pose model's fine-tuning frames drawn (seeded) from the "
        "simulated training set the champion was trained on (WORKDIR/dataset's sim_* scenes, simulated again if "
        "absent), so that views the captured train block lacks are still trained on and the model does not "
        "forget them; 0: the pseudo-labels alone. The detector trains on the pseudo-labels alone, and validation "
        "stays on them")
    min_gain: float = Field(0.0, ge=0, description="promote only if the validation AUC rises by more than this")
    eval_max_frames: int | None = Field(None, gt=0, description="cap on validation and on test frames per scene "
                                        "(None: all)")
    eval_depth_icp: bool = Field(True, description="also score the poses after depth ICP refinement (icp_auc); "
                                 "promotion still uses the network's own AUC")
    experiment: str = Field("selfpose", min_length=1, description="MLflow experiment name")

    @model_validator(mode="after")
    def _fractions(self) -> RoundConfig:
        from selfpose.split import check_fractions

        check_fractions(self.split_fractions)
        return self


# the seeds that draw a run's random numbers (path in the config, default), which the
# top-level ``seed`` offsets
RUN_SEEDS: tuple[tuple[tuple[str, ...], int], ...] = (
    (("sim", "train", "seed"), SimTrainConfig.model_fields["seed"].default),
    (("pose", "train", "seed"), TrainConfig.model_fields["seed"].default),
    (("round", "split_seed"), RoundConfig.model_fields["split_seed"].default),
)


def _explicit_fields(node: Any) -> dict[str, Any]:
    """The fields a config section sets itself, as a new dict: a dict as given, a model's set fields."""
    if isinstance(node, BaseModel):
        return node.model_dump(exclude_unset=True)
    return dict(node) if isinstance(node, dict) else {}


class SelfposeConfig(Strict):
    """The whole configuration of one selfpose run.

    ``seed`` is the run's seed: it is added to the seeds that draw the simulated training set
    (``sim.train.seed``, default 1000), training (``pose.train.seed``) and the 2/3 : 1/3 split
    (``round.split_seed``) wherever the config does not set those itself. A validated config
    holds them all explicitly, so dumping and loading it again gives the same seeds. The
    captured stages' seeds stay as given: they name the data, not the run."""

    seed: int = Field(0, ge=0, description="the run's seed, added to the simulation, training and split seeds "
                      "the config does not set itself")
    workdir: Path = Path("outputs")
    sim: SimConfig = SimConfig()
    annotate: AnnotateConfig = AnnotateConfig()
    online: OnlineConfig = OnlineConfig()
    pose: PoseConfig = PoseConfig()
    round: RoundConfig = RoundConfig()

    @model_validator(mode="before")
    @classmethod
    def _offset_run_seeds(cls, data: Any) -> Any:
        if not isinstance(data, dict) or type(data.get("seed", 0)) is not int or data.get("seed", 0) == 0:
            return data
        data = dict(data)
        for path, default in RUN_SEEDS:
            node = data
            for key in path[:-1]:  # copies of the sections on the way, so the input is not changed
                node[key] = _explicit_fields(node.get(key, {}))
                node = node[key]
            node.setdefault(path[-1], default + data["seed"])
        return data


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
