"""Procedural target objects besides the robot, for matrices over object size and symmetry.

Each builder returns an :class:`ObjectModel` (metres, vertex colours, object frame at the
bounding-box centre, z up when standing) built from Open3D primitives:

- ``small``: a 5 cm toy block (body, cap, knob, stripe; no symmetry);
- ``can``: a 12 cm drink can with colour bands around it (continuous symmetry about z,
  ``symmetries_continuous`` in models_info.json; the bands differ top to bottom, so no
  flip symmetry);
- ``cart``: a 1 m service cart (two shelves, legs, wheels, a handle at one end, a crate
  at one corner; no symmetry);
- ``bracket``: a 0.3 m angle bracket with a boss and a rib (no symmetry), the kind of
  part a user brings as a PLY (:func:`bracket_mesh`).

:func:`write_models_folder` writes models as a BOP models folder (PLY in mm and
models_info.json).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import open3d as o3d

from selfpose.io.models import ObjectModel, mesh_diameter, save_model, vertex_normals
from selfpose.sim.robot import _box, _cylinder, _merge, _Part


def _model(parts: list[_Part], obj_id: int, symmetries_continuous: list[dict] | None = None) -> ObjectModel:
    v, f, c = _merge(parts)
    v = v - (v.max(0) + v.min(0)) / 2
    return ObjectModel(obj_id=obj_id, vertices=v, faces=f, colors=c, normals=vertex_normals(v, f),
                       diameter_m=mesh_diameter(v), symmetries_continuous=symmetries_continuous or [])


def small_parts() -> list[_Part]:
    """A 4 x 2.4 x 1.4 cm block with a red cap at +x, a yellow knob at the rear left and a
    white stripe on the right side (metres, z = 0 at the bottom)."""
    return [
        _box((-0.02, -0.012, 0.0), (0.014, 0.012, 0.014), (0.1, 0.35, 0.8)),
        _box((0.014, -0.012, 0.0), (0.02, 0.012, 0.014), (0.85, 0.12, 0.1)),
        _cylinder((-0.011, 0.005, 0.019), 0.005, 0.01, "z", (0.95, 0.8, 0.1), 24),
        _box((-0.016, -0.0122, 0.004), (0.01, -0.0118, 0.008), (0.95, 0.95, 0.95)),
    ]


def make_small_object(obj_id: int = 2) -> ObjectModel:
    """The 5 cm toy block (diameter about 0.05 m)."""
    return _model(small_parts(), obj_id)


def can_parts(radius: float = 0.033, height: float = 0.12) -> list[_Part]:
    """A can standing on z = 0: silver rim, red, white and red bands, a dark lid (metres)."""
    bands = [(0.0, 0.008, (0.75, 0.75, 0.78)), (0.008, 0.06, (0.8, 0.1, 0.12)),
             (0.06, 0.08, (0.95, 0.95, 0.92)), (0.08, 0.112, (0.8, 0.1, 0.12)), (0.112, 1.0, (0.3, 0.3, 0.33))]
    parts = []
    for lo, hi, col in bands:
        z0, z1 = lo * height / 0.12, min(hi * height / 0.12, height)
        parts.append(_cylinder((0.0, 0.0, (z0 + z1) / 2), radius, z1 - z0, "z", col, 48))
    return parts


def make_can(obj_id: int = 3) -> ObjectModel:
    """The drink can (6.6 cm x 12 cm, diameter about 0.137 m), continuous symmetry about its
    z axis through the bounding-box centre."""
    return _model(can_parts(), obj_id, [{"axis": [0.0, 0.0, 1.0], "offset": [0.0, 0.0, 0.0]}])


def cart_parts() -> list[_Part]:
    """A 0.76 x 0.46 x 0.5 m cart (metres, z = 0 on the ground)."""
    steel, blue, wood, black = (0.6, 0.62, 0.65), (0.12, 0.25, 0.6), (0.7, 0.5, 0.28), (0.05, 0.05, 0.05)
    parts: list[_Part] = []
    for x in (-0.34, 0.34):
        for y in (-0.19, 0.19):
            parts.append(_box((x - 0.015, y - 0.015, 0.06), (x + 0.015, y + 0.015, 0.46), steel))
            parts.append(_cylinder((x, y, 0.03), 0.03, 0.025, "y", black, 16))
    parts.append(_box((-0.37, -0.22, 0.12), (0.37, 0.22, 0.15), blue))
    parts.append(_box((-0.37, -0.22, 0.43), (0.37, 0.22, 0.46), wood))
    # Handle at -x, a green crate on the top at the front left, an orange bin below.
    parts.append(_cylinder((-0.38, 0.0, 0.48), 0.012, 0.38, "y", (0.85, 0.1, 0.1), 16))
    parts.append(_box((0.12, 0.02, 0.46), (0.34, 0.2, 0.5), (0.15, 0.6, 0.2)))
    parts.append(_box((-0.3, -0.2, 0.15), (-0.05, 0.0, 0.3), (0.95, 0.5, 0.05)))
    return parts


def make_cart(obj_id: int = 4) -> ObjectModel:
    """The service cart (diameter about 1 m)."""
    return _model(cart_parts(), obj_id)


def bracket_parts() -> list[_Part]:
    """A 0.24 x 0.12 x 0.16 m angle bracket: base plate, upright plate at -x, a triangular-ish
    rib (a box) on the right, a cylindrical boss on the base (metres, z = 0 at the bottom)."""
    steel, orange, dark = (0.55, 0.57, 0.6), (0.95, 0.45, 0.05), (0.15, 0.15, 0.18)
    return [
        _box((-0.12, -0.06, 0.0), (0.12, 0.06, 0.015), steel),
        _box((-0.12, -0.06, 0.015), (-0.1, 0.06, 0.16), orange),
        _box((-0.1, -0.06, 0.015), (-0.02, -0.05, 0.08), dark),
        _cylinder((0.06, 0.02, 0.035), 0.022, 0.04, "z", (0.2, 0.45, 0.85), 32),
    ]


def bracket_mesh() -> o3d.geometry.TriangleMesh:
    """The bracket as an Open3D mesh with vertex colours (metres, bbox-centred)."""
    m = make_bracket()
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(m.vertices), o3d.utility.Vector3iVector(m.faces))
    mesh.vertex_colors = o3d.utility.Vector3dVector(m.colors)
    mesh.compute_vertex_normals()
    return mesh


def make_bracket(obj_id: int = 5) -> ObjectModel:
    """The angle bracket (diameter about 0.33 m)."""
    return _model(bracket_parts(), obj_id)


OBJECTS: dict[str, Callable[[], ObjectModel]] = {
    "small": make_small_object, "can": make_can, "cart": make_cart, "bracket": make_bracket,
}


def write_models_folder(models_dir: str | Path, models: list[ObjectModel]) -> Path:
    """Write ``models`` as a BOP models folder (``obj_NNNNNN.ply`` in mm, models_info.json
    with diameters and symmetries). Returns the folder. ValueError for no models."""
    if not models:
        raise ValueError("no models to write")
    for m in models:
        save_model(models_dir, m)
    return Path(models_dir)

