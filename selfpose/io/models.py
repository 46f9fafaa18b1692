"""Object models: BOP ``models/obj_NNNNNN.ply`` (millimetres on disk) and ``models_info.json``.

In memory everything is metres (docs/architecture.md §2): :func:`load_model` divides by 1000,
:func:`save_model` multiplies back.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from selfpose.errors import InputError
from selfpose.io.files import atomic_write_bytes, atomic_write_json, read_json

if TYPE_CHECKING:
    import open3d as o3d

MM_PER_M = 1000.0
# A BOP model's extent in millimetres must lie in this range; outside it the file is
# almost surely in other units (metres give extents of ~0.1-2).
PLAUSIBLE_EXTENT_MM = (5.0, 20000.0)


@dataclass
class ObjectModel:
    """A triangle mesh in the object frame, metres.

    vertices (N, 3) float64 m; faces (F, 3) int32; colors (N, 3) float64 in [0, 1];
    normals (N, 3) float64 unit; symmetries_discrete: list of (4, 4) float64 (t in m);
    symmetries_continuous: list of dicts ``{"axis": [3], "offset": [3] m}``.
    """

    obj_id: int
    vertices: NDArray[np.float64]
    faces: NDArray[np.int32]
    colors: NDArray[np.float64]
    normals: NDArray[np.float64]
    diameter_m: float
    symmetries_discrete: list[NDArray[np.float64]] = field(default_factory=list)
    symmetries_continuous: list[dict] = field(default_factory=list)

    @property
    def symmetric(self) -> bool:
        """True if the object has any symmetry (evaluate with ADD-S)."""
        return bool(self.symmetries_discrete or self.symmetries_continuous)

    @property
    def extent_m(self) -> NDArray[np.float64]:
        """(3,) size of the axis-aligned bounding box, metres."""
        return self.vertices.max(0) - self.vertices.min(0)

    def to_open3d(self) -> o3d.geometry.TriangleMesh:
        """An Open3D legacy mesh of this model (metres, object frame)."""
        import open3d as o3d

        mesh = o3d.geometry.TriangleMesh(
            o3d.utility.Vector3dVector(self.vertices), o3d.utility.Vector3iVector(self.faces)
        )
        mesh.vertex_colors = o3d.utility.Vector3dVector(self.colors)
        mesh.vertex_normals = o3d.utility.Vector3dVector(self.normals)
        return mesh

    def sample_points(self, n: int, seed: int = 0) -> NDArray[np.float64]:
        """(n, 3) points sampled uniformly on the surface (metres, object frame), seeded."""
        return surface_points(self, n, seed)[0]


def surface_points(
    model: ObjectModel, n: int, seed: int = 0
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(n, 3) surface points and their (n, 3) unit face normals, area-weighted, seeded."""
    rng = np.random.default_rng(seed)
    v = model.vertices[model.faces]
    cross = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    area = 0.5 * np.linalg.norm(cross, axis=1)
    idx = rng.choice(len(area), size=n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    w = np.stack([1 - s, s * (1 - r2), s * r2], axis=1)
    pts = np.einsum("nk,nkd->nd", w, v[idx])
    nrm = cross[idx] / np.maximum(np.linalg.norm(cross[idx], axis=1, keepdims=True), 1e-12)
    return pts, nrm


def model_path(models_dir: str | Path, obj_id: int) -> Path:
    """``models_dir/obj_NNNNNN.ply``."""
    return Path(models_dir) / f"obj_{obj_id:06d}.ply"


def mesh_diameter(vertices: NDArray[np.float64]) -> float:
    """Largest distance between two vertices (metres), exact on the convex hull."""
    import open3d as o3d
    from scipy.spatial.distance import cdist

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(vertices))
    try:
        hull, _ = pcd.compute_convex_hull()
        pts = np.asarray(hull.vertices)
    except RuntimeError:
        pts = vertices
    # rows in chunks: a dense surface's hull can have thousands of vertices
    return float(max(cdist(pts[i:i + 1024], pts).max() for i in range(0, len(pts), 1024)))


def read_mesh_file(path: str | Path, units_per_m: float = MM_PER_M) -> tuple[NDArray, NDArray, NDArray]:
    """Read a PLY/OBJ mesh and return (vertices m, faces, colors 0-1).

    ``units_per_m`` gives the file's units (1000 for BOP millimetres). The extent is
    checked: a file whose size in millimetres is implausible is rejected with a clear
    :class:`InputError` that suggests the likely units.
    """
    import open3d as o3d

    path = Path(path)
    if not path.is_file():
        raise InputError(path, "model file not found")
    mesh = o3d.io.read_triangle_mesh(str(path), enable_post_processing=False, print_progress=False)
    verts = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.triangles, dtype=np.int32)
    if len(verts) == 0 or len(faces) == 0:
        raise InputError(path, "not a readable triangle mesh (no vertices or faces)")
    if not np.all(np.isfinite(verts)):
        raise InputError(path, "mesh has non-finite vertex coordinates")
    extent_mm = float((verts.max(0) - verts.min(0)).max()) / units_per_m * MM_PER_M
    lo, hi = PLAUSIBLE_EXTENT_MM
    if not lo <= extent_mm <= hi:
        guess = "metres" if extent_mm < lo else "micrometres or another unit"
        raise InputError(
            path,
            f"model extent {extent_mm:.3g} mm is implausible for the expected units "
            f"({units_per_m:g} per metre); the file looks like it is in {guess}",
        )
    colors = (
        np.asarray(mesh.vertex_colors, dtype=np.float64)
        if mesh.has_vertex_colors()
        else np.full((len(verts), 3), 0.6)
    )
    return verts / units_per_m, faces, colors


def vertex_normals(vertices: NDArray[np.float64], faces: NDArray[np.int32]) -> NDArray[np.float64]:
    """(N, 3) area-weighted unit vertex normals."""
    import open3d as o3d

    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices), o3d.utility.Vector3iVector(faces))
    mesh.compute_vertex_normals()
    return np.asarray(mesh.vertex_normals, dtype=np.float64)


def load_models_info(models_dir: str | Path) -> dict[int, dict]:
    """Read ``models_info.json`` (BOP, mm) into {obj_id: info} with lengths left in mm."""
    path = Path(models_dir) / "models_info.json"
    raw = read_json(path)
    if not isinstance(raw, dict):
        raise InputError(path, "models_info.json must map obj_id to an info object")
    info = {}
    for k, v in raw.items():
        try:
            oid = int(k)
        except ValueError:
            raise InputError(path, f"obj_id key {k!r} is not an integer") from None
        if not isinstance(v, dict) or "diameter" not in v:
            raise InputError(path, f"entry {k} lacks 'diameter'")
        info[oid] = v
    return info


def load_model(models_dir: str | Path, obj_id: int) -> ObjectModel:
    """Load ``obj_NNNNNN.ply`` (mm) and its ``models_info.json`` entry into metres."""
    models_dir = Path(models_dir)
    infos = load_models_info(models_dir)
    if obj_id not in infos:
        raise InputError(models_dir / "models_info.json", f"no entry for obj_id {obj_id}")
    info = infos[obj_id]
    verts, faces, colors = read_mesh_file(model_path(models_dir, obj_id))
    sym_d = []
    for s in info.get("symmetries_discrete", []):
        T = np.asarray(s, dtype=np.float64).reshape(4, 4).copy()
        T[:3, 3] /= MM_PER_M
        sym_d.append(T)
    sym_c = [
        {"axis": list(map(float, s["axis"])), "offset": [float(o) / MM_PER_M for o in s["offset"]]}
        for s in info.get("symmetries_continuous", [])
    ]
    return ObjectModel(
        obj_id=obj_id,
        vertices=verts,
        faces=faces,
        colors=colors,
        normals=vertex_normals(verts, faces),
        diameter_m=float(info["diameter"]) / MM_PER_M,
        symmetries_discrete=sym_d,
        symmetries_continuous=sym_c,
    )


def load_models(models_dir: str | Path) -> dict[int, ObjectModel]:
    """All models listed in ``models_info.json``, {obj_id: ObjectModel}."""
    return {oid: load_model(models_dir, oid) for oid in sorted(load_models_info(models_dir))}


def models_info_entry(model: ObjectModel) -> dict:
    """The BOP ``models_info.json`` entry of a model (millimetres)."""
    vmin = model.vertices.min(0) * MM_PER_M
    size = model.extent_m * MM_PER_M
    entry: dict = {
        "diameter": model.diameter_m * MM_PER_M,
        "min_x": float(vmin[0]), "min_y": float(vmin[1]), "min_z": float(vmin[2]),
        "size_x": float(size[0]), "size_y": float(size[1]), "size_z": float(size[2]),
    }
    if model.symmetries_discrete:
        syms = []
        for T in model.symmetries_discrete:
            S = np.asarray(T, dtype=np.float64).copy()
            S[:3, 3] *= MM_PER_M
            syms.append([float(x) for x in S.reshape(16)])
        entry["symmetries_discrete"] = syms
    if model.symmetries_continuous:
        entry["symmetries_continuous"] = [
            {"axis": s["axis"], "offset": [o * MM_PER_M for o in s["offset"]]}
            for s in model.symmetries_continuous
        ]
    return entry


def save_model(models_dir: str | Path, model: ObjectModel) -> Path:
    """Write ``obj_NNNNNN.ply`` in millimetres (binary, vertex colours and normals) and
    add/replace its entry in ``models_info.json``. Both writes are atomic."""
    import open3d as o3d

    models_dir = Path(models_dir)
    models_dir.mkdir(parents=True, exist_ok=True)
    path = model_path(models_dir, model.obj_id)
    mesh = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(model.vertices * MM_PER_M), o3d.utility.Vector3iVector(model.faces)
    )
    mesh.vertex_colors = o3d.utility.Vector3dVector(np.clip(model.colors, 0, 1))
    mesh.vertex_normals = o3d.utility.Vector3dVector(model.normals)
    tmp = path.with_name(f".{path.name}.tmp.ply")
    if not o3d.io.write_triangle_mesh(str(tmp), mesh, write_ascii=False, compressed=False):
        raise OSError(f"could not write {path}")
    atomic_write_bytes(path, tmp.read_bytes())
    tmp.unlink()
    info_path = models_dir / "models_info.json"
    infos = {str(k): v for k, v in load_models_info(models_dir).items()} if info_path.exists() else {}
    infos[str(model.obj_id)] = models_info_entry(model)
    atomic_write_json(info_path, dict(sorted(infos.items(), key=lambda kv: int(kv[0]))))
    return path


def model_from_mesh_file(
    path: str | Path, obj_id: int, units_per_m: float = MM_PER_M, symmetric: bool = False
) -> ObjectModel:
    """Import any user PLY/OBJ (in the given units) as an :class:`ObjectModel` (metres).

    ``symmetric=True`` marks a continuous symmetry about the model's z axis through
    its bounding-box centre (evaluated with ADD-S).
    """
    verts, faces, colors = read_mesh_file(path, units_per_m)
    centre = (verts.max(0) + verts.min(0)) / 2
    sym_c = [{"axis": [0.0, 0.0, 1.0], "offset": centre.tolist()}] if symmetric else []
    return ObjectModel(
        obj_id=obj_id,
        vertices=verts,
        faces=faces,
        colors=colors,
        normals=vertex_normals(verts, faces),
        diameter_m=mesh_diameter(verts),
        symmetries_continuous=sym_c,
    )
