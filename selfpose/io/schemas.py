"""Explicit Arrow schemas of the tables every stage writes (docs/architecture.md §4).

Transforms are fixed-size lists of 16 float64, row-major (docs/architecture.md §2); boxes are
[x, y, w, h] pixels as 4 float64.
"""

from __future__ import annotations

import pyarrow as pa

TRANSFORM = pa.list_(pa.float64(), 16)
MATRIX3 = pa.list_(pa.float64(), 9)
BOX = pa.list_(pa.float64(), 4)

FRAMES = pa.schema(
    [
        ("scene_id", pa.string()),
        ("frame_id", pa.int64()),
        ("rgb_path", pa.string()),
        ("depth_path", pa.string()),
        ("width", pa.int32()),
        ("height", pa.int32()),
        ("cam_K", MATRIX3),
        ("depth_scale_m", pa.float64()),
        ("T_world_cam", TRANSFORM),  # null when the scene gives no camera pose
        ("valid_depth_fraction", pa.float64()),
        ("accepted", pa.bool_()),
        ("reject_reason", pa.string()),
    ]
)

TIMINGS = pa.schema(
    [("stage", pa.string()), ("seconds", pa.float64()), ("frames", pa.int64())]
)

CAMERA_POSES = pa.schema(
    [
        ("scene_id", pa.string()),
        ("frame_id", pa.int64()),
        ("T_world_cam", TRANSFORM),
        ("source", pa.string()),  # device | slam | identity
        ("tracked", pa.bool_()),
        ("fitness", pa.float64()),
        ("reject_reason", pa.string()),
        ("segment", pa.int32()),  # SLAM track segment (its own world frame until stage 6b ties it to the object)
    ]
)

FUSED_CLOUD = pa.schema(
    [(c, pa.float32()) for c in ("x", "y", "z")]
    + [(c, pa.uint8()) for c in ("r", "g", "b")]
    + [(c, pa.float32()) for c in ("nx", "ny", "nz")]
)

GT_INSTANCES = pa.schema(
    [
        ("scene_id", pa.string()),
        ("frame_id", pa.int64()),
        ("gt_id", pa.int32()),
        ("obj_id", pa.int32()),
        ("T_cam_obj", TRANSFORM),
        ("bbox_obj", BOX),
        ("bbox_visib", BOX),
        ("px_count_visib", pa.int64()),
        ("visib_fract", pa.float64()),
    ]
)

# --- annotation module (selfpose/annotate/) -------------------------------------------------

DETECTIONS = pa.schema(
    [
        ("scene_id", pa.string()),
        ("frame_id", pa.int64()),
        ("obj_id", pa.int32()),
        ("bbox", BOX),
        ("score", pa.float64()),
        ("source", pa.string()),  # detector | file | init_poses
    ]
)

PREDICTIONS = pa.schema(
    [
        ("scene_id", pa.string()),
        ("frame_id", pa.int64()),
        ("inst_id", pa.int32()),  # index of the prediction within its frame
        ("obj_id", pa.int32()),
        ("T_cam_obj", TRANSFORM),
        ("confidence", pa.float64()),
        ("bbox", BOX),
        ("mask_png", pa.binary()),  # segmentation mask, PNG-encoded (H, W) 0/255 uint8
        ("mask_px", pa.int64()),
        ("mask_valid_depth_px", pa.int64()),
        ("source", pa.string()),  # model | init_poses
    ]
)

SELECTION = pa.schema(
    [
        ("scene_id", pa.string()),
        ("frame_id", pa.int64()),
        ("inst_id", pa.int32()),
        ("obj_id", pa.int32()),
        ("selected", pa.bool_()),
        ("reason", pa.string()),  # why kept or rejected ("auto: ...", "manual: ...")
    ]
)

LOCAL_ICP = pa.schema(
    [
        ("scene_id", pa.string()),
        ("frame_id", pa.int64()),
        ("inst_id", pa.int32()),
        ("obj_id", pa.int32()),
        ("T_cam_obj_init", TRANSFORM),
        ("T_cam_obj", TRANSFORM),
        ("fitness", pa.float64()),
        ("inlier_rmse", pa.float64()),
        ("n_points", pa.int64()),
        ("converged", pa.bool_()),
        ("reject_reason", pa.string()),
    ]
)

GLOBAL_POSE = pa.schema(
    [
        ("scene_id", pa.string()),
        ("instance", pa.int32()),  # physical object instance in the scene
        ("obj_id", pa.int32()),
        ("T_world_obj_first", TRANSFORM),  # robust average of the per-view estimates
        ("T_world_obj", TRANSFORM),  # after ICP against the fused cloud (Eq. 2)
        ("n_views", pa.int64()),
        ("n_outlier_views", pa.int64()),
        ("fitness", pa.float64()),
        ("inlier_rmse", pa.float64()),
        ("n_fused_points", pa.int64()),
        ("confirmed_view_share", pa.float64()),  # of the confident local ICP views, those agreeing with the label
        ("n_confident_views", pa.int64()),
        ("accepted", pa.bool_()),
        ("reject_reason", pa.string()),
    ]
)

LABELS = pa.schema(
    [
        ("scene_id", pa.string()),
        ("frame_id", pa.int64()),
        ("instance", pa.int32()),
        ("gt_id", pa.int32()),  # index in the written scene_gt.json frame list, -1 if rejected
        ("obj_id", pa.int32()),
        ("T_cam_obj", TRANSFORM),
        ("bbox_obj", BOX),
        ("bbox_visib", BOX),
        ("px_count_all", pa.int64()),
        ("px_count_valid", pa.int64()),
        ("px_count_visib", pa.int64()),
        ("visib_fract", pa.float64()),
        ("global_icp_fitness", pa.float64()),
        ("global_icp_rmse", pa.float64()),
        ("local_icp_fitness", pa.float64()),  # NaN when the view had no local ICP
        ("local_icp_rmse", pa.float64()),
        ("multiview_agreement_m", pa.float64()),  # ADD between Eq. 3 label and local ICP
        ("depth_inlier_fraction", pa.float64()),  # visible px whose depth agrees
        ("depth_see_through_fraction", pa.float64()),  # mask px where the sensor sees behind
        ("depth_median_abs_residual_m", pa.float64()),
        ("accepted", pa.bool_()),
        ("reject_reason", pa.string()),
    ]
)

# Online phase (selfpose overlay): one row per frame and tracked object.
ONLINE_POSES = pa.schema(
    [
        ("scene_id", pa.string()),
        ("frame_id", pa.int64()),
        ("obj_id", pa.int32()),
        ("T_cam_obj", TRANSFORM),  # null when the track is lost
        ("quality", pa.string()),  # tracked | redetected | lost
        ("reason", pa.string()),  # why the track was lost ('' when tracked)
        ("fitness", pa.float64()),  # ICP: share of frame points matched
        ("inlier_rmse_m", pa.float64()),
        ("depth_agreement", pa.float64()),  # share of valid model pixels the depth confirms
        ("visible_fraction", pa.float64()),
        ("latency_s", pa.float64()),  # the whole tracking step
        ("detect_s", pa.float64()),  # of which in the estimator
        ("step", pa.int32()),  # guidance step drawn (null: none)
    ]
)
