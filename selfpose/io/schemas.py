"""Explicit Arrow schemas of the tables every stage writes (DESIGN.md §4).

Transforms are fixed-size lists of 16 float64, row-major (DESIGN.md §2); boxes are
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
