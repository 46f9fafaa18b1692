"""Procedural objects of the simulator: the SCOUT-MINI-like target robot and distractors.

The robot resembles the AGILEX SCOUT MINI (0.61 x 0.58 x 0.25 m): a dark chassis,
four wheels with dark tyres and grey hubs, an aluminium top plate, front bumper with
headlights, and asymmetric details (a lidar mast at the rear left, an antenna at the
rear right, a camera block at the front left, an orange status light at the front
right) so that no rotation maps it onto itself. Built from Open3D primitives, coloured
per vertex, metres, object frame at the bounding-box centre with x forward, z up.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d
from numpy.typing import NDArray

from selfpose.io.models import ObjectModel, mesh_diameter, vertex_normals

ROBOT_OBJ_ID = 1
# Obj id of distractor shapes: not a target, never labelled in scene_gt.json.
DISTRACTOR_OBJ_ID = 0
ROBOT_SIZE_M = (0.61, 0.58, 0.25)

_Part = tuple[NDArray[np.float64], NDArray[np.int32], NDArray[np.float64]]


def _part(mesh: o3d.geometry.TriangleMesh, color: tuple[float, float, float]) -> _Part:
    v = np.asarray(mesh.vertices, dtype=np.float64)
    f = np.asarray(mesh.triangles, dtype=np.int32)
    return v, f, np.tile(np.asarray(color, dtype=np.float64), (len(v), 1))


def _box(lo: tuple[float, float, float], hi: tuple[float, float, float], color) -> _Part:
    """Axis-aligned box from corner ``lo`` to corner ``hi`` (metres)."""
    size = np.asarray(hi) - np.asarray(lo)
    m = o3d.geometry.TriangleMesh.create_box(float(size[0]), float(size[1]), float(size[2]))
    m.translate(np.asarray(lo, dtype=np.float64))
    return _part(m, color)


def _cylinder(centre, radius: float, length: float, axis: str, color, resolution: int = 24) -> _Part:
    """Closed cylinder of ``radius`` and ``length`` along world ``axis`` ('x'|'y'|'z')."""
    m = o3d.geometry.TriangleMesh.create_cylinder(radius, length, resolution, 1)
    if axis == "y":
        m.rotate(o3d.geometry.get_rotation_matrix_from_xyz((np.pi / 2, 0.0, 0.0)), center=(0, 0, 0))
    elif axis == "x":
        m.rotate(o3d.geometry.get_rotation_matrix_from_xyz((0.0, np.pi / 2, 0.0)), center=(0, 0, 0))
    m.translate(np.asarray(centre, dtype=np.float64))
    return _part(m, color)


def _merge(parts: list[_Part]) -> tuple[NDArray[np.float64], NDArray[np.int32], NDArray[np.float64]]:
    verts, faces, cols, off = [], [], [], 0
    for v, f, c in parts:
        verts.append(v)
        faces.append(f + off)
        cols.append(c)
        off += len(v)
    return np.concatenate(verts), np.concatenate(faces).astype(np.int32), np.concatenate(cols)


def robot_parts() -> list[_Part]:
    """The primitives of the robot in a frame with z = 0 on the ground (metres)."""
    dark = (0.16, 0.17, 0.19)
    tyre = (0.05, 0.05, 0.05)
    hub = (0.55, 0.56, 0.58)
    plate = (0.72, 0.73, 0.75)
    yellow = (0.95, 0.72, 0.10)
    parts: list[_Part] = []
    r_wheel, w_wheel = 0.0875, 0.085
    for x in (-0.19, 0.19):
        for side in (-1, 1):
            y = side * (0.29 - w_wheel / 2)
            parts.append(_cylinder((x, y, r_wheel), r_wheel, w_wheel, "y", tyre, 32))
            parts.append(_cylinder((x, y, r_wheel), 0.05, w_wheel + 0.004, "y", hub, 16))
    # Chassis between the wheels, yellow side stripes, top plate.
    parts.append(_box((-0.27, -0.2, 0.045), (0.27, 0.2, 0.17), dark))
    parts.append(_box((-0.24, -0.203, 0.12), (0.24, 0.203, 0.135), yellow))
    parts.append(_box((-0.255, -0.19, 0.17), (0.255, 0.19, 0.182), plate))
    # Front bumper (x > 0) with two headlights, short rear bumper.
    parts.append(_box((0.27, -0.17, 0.06), (0.305, 0.17, 0.12), dark))
    for y in (-0.12, 0.12):
        parts.append(_box((0.3, y - 0.03, 0.085), (0.3052, y + 0.03, 0.105), (0.97, 0.97, 0.92)))
    parts.append(_box((-0.305, -0.15, 0.07), (-0.27, 0.15, 0.11), dark))
    # Asymmetric details: lidar mast rear left, antenna rear right, camera front left,
    # orange status light front right.
    parts.append(_cylinder((-0.17, 0.11, 0.2), 0.018, 0.036, "z", dark, 16))
    parts.append(_cylinder((-0.17, 0.11, 0.2325), 0.045, 0.035, "z", (0.1, 0.35, 0.75), 32))
    parts.append(_cylinder((-0.22, -0.15, 0.215), 0.006, 0.07, "z", (0.1, 0.1, 0.1), 8))
    parts.append(_box((0.17, 0.06, 0.182), (0.23, 0.15, 0.225), (0.85, 0.12, 0.1)))
    parts.append(_box((0.20, -0.16, 0.182), (0.24, -0.11, 0.2), (1.0, 0.5, 0.05)))
    return parts


def make_robot_model(obj_id: int = ROBOT_OBJ_ID) -> ObjectModel:
    """The SCOUT-MINI-like target as an :class:`ObjectModel` (metres, bbox-centred, z up,
    x forward; about 0.61 x 0.58 x 0.25 m, a few thousand triangles). Deterministic."""
    v, f, c = _merge(robot_parts())
    v = v - (v.max(0) + v.min(0)) / 2
    return ObjectModel(
        obj_id=obj_id, vertices=v, faces=f, colors=c, normals=vertex_normals(v, f), diameter_m=mesh_diameter(v)
    )


def make_distractor(rng: np.random.Generator, scale: float = 1.0) -> ObjectModel:
    """A random box, cylinder or sphere (0.06-0.3 m, times ``scale``) of one random colour,
    centred at its bbox centre. ``obj_id`` is :data:`DISTRACTOR_OBJ_ID` (not a target)."""
    kind = rng.integers(3)
    color = tuple(float(x) for x in rng.uniform(0.1, 0.95, 3))
    if kind == 0:
        size = rng.uniform(0.06, 0.3, 3)
        v, f, c = _box(tuple(-size / 2), tuple(size / 2), color)
    elif kind == 1:
        r, h = rng.uniform(0.03, 0.12), rng.uniform(0.06, 0.3)
        v, f, c = _cylinder((0, 0, 0), r, h, "z", color, 24)
    else:
        m = o3d.geometry.TriangleMesh.create_sphere(float(rng.uniform(0.04, 0.12)), 12)
        v, f, c = _part(m, color)
    v = (v - (v.max(0) + v.min(0)) / 2) * scale
    return ObjectModel(
        obj_id=DISTRACTOR_OBJ_ID, vertices=v, faces=f, colors=c, normals=vertex_normals(v, f), diameter_m=mesh_diameter(v)
    )
