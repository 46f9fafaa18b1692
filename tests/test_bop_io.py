"""BOP reader/writer round trips (mm on disk <-> metres in memory), object models, bad
input as InputError naming the file, and atomic writes."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest

import selfpose.io.files as files_mod
from selfpose.errors import InputError
from selfpose.geometry import axis_angle_to_matrix, look_at, make_transform
from selfpose.io.bop import (
    FrameCamera,
    GtInfo,
    GtInstance,
    depth_path,
    frame_intrinsics,
    mask_path,
    read_depth,
    read_mask,
    read_rgb,
    read_scene_camera,
    read_scene_gt,
    read_scene_gt_info,
    rgb_path,
    scene_frame_ids,
    write_depth,
    write_mask,
    write_rgb,
    write_scene_camera,
    write_scene_gt,
    write_scene_gt_info,
)
from selfpose.io.files import (
    atomic_write_bytes,
    atomic_write_json,
    file_digest,
    read_json,
    read_png,
    tree_digest,
)
from selfpose.io.models import (
    ObjectModel,
    load_model,
    load_models,
    mesh_diameter,
    model_from_mesh_file,
    model_path,
    save_model,
    surface_points,
    vertex_normals,
)

K = np.array([[252.0, 0.0, 159.5], [0.0, 252.0, 143.5], [0.0, 0.0, 1.0]])


def hidden_files(d: Path) -> list[str]:
    return sorted(p.name for p in d.rglob("*") if p.name.startswith(".") or p.suffix == ".tmp")


def box_model(obj_id: int = 1, size=(0.6, 0.5, 0.25), **kw) -> ObjectModel:
    mesh = o3d.geometry.TriangleMesh.create_box(*size)
    mesh.translate(-np.asarray(size) / 2)
    v = np.asarray(mesh.vertices, dtype=np.float64)
    f = np.asarray(mesh.triangles, dtype=np.int32)
    rng = np.random.default_rng(obj_id)
    return ObjectModel(
        obj_id=obj_id,
        vertices=v,
        faces=f,
        colors=rng.integers(0, 256, (len(v), 3)) / 255.0,
        normals=vertex_normals(v, f),
        diameter_m=float(np.linalg.norm(size)),
        **kw,
    )


# -- scene_camera ------------------------------------------------------------------


def test_scene_camera_round_trip_without_poses(tmp_path: Path) -> None:
    K7 = np.array([[300.0, 0.0, 100.0], [0.0, 310.0, 90.0], [0.0, 0.0, 1.0]])
    cams = {7: FrameCamera(K7, 0.001), 0: FrameCamera(K, 0.0001)}
    write_scene_camera(tmp_path, cams)
    raw = json.loads((tmp_path / "scene_camera.json").read_text())
    assert set(raw) == {"0", "7"}
    assert raw["0"]["depth_scale"] == pytest.approx(0.1)  # mm per unit on disk
    assert raw["7"]["depth_scale"] == pytest.approx(1.0)
    assert "cam_R_w2c" not in raw["0"]
    back = read_scene_camera(tmp_path)
    assert list(back) == [0, 7] and scene_frame_ids(tmp_path) == [0, 7]
    np.testing.assert_array_equal(back[0].K, K)
    np.testing.assert_array_equal(back[7].K, K7)
    assert back[0].depth_scale_m == pytest.approx(0.0001, rel=1e-12)
    assert back[7].depth_scale_m == pytest.approx(0.001, rel=1e-12)
    assert back[0].T_world_cam is None


def test_scene_camera_round_trip_with_poses(tmp_path: Path) -> None:
    T_world_cam = look_at([1.2, -0.8, 1.5], [0.0, 0.1, 0.2])
    write_scene_camera(tmp_path, {3: FrameCamera(K, 0.0001, T_world_cam)})
    raw = json.loads((tmp_path / "scene_camera.json").read_text())["3"]
    # On disk: world-to-camera, translation in millimetres.
    T_cam_world = np.linalg.inv(T_world_cam)
    np.testing.assert_allclose(np.reshape(raw["cam_R_w2c"], (3, 3)), T_cam_world[:3, :3], atol=1e-12)
    np.testing.assert_allclose(raw["cam_t_w2c"], T_cam_world[:3, 3] * 1000.0, atol=1e-9)
    back = read_scene_camera(tmp_path)[3]
    np.testing.assert_allclose(back.T_world_cam, T_world_cam, atol=1e-12)


def test_scene_camera_reads_hand_written_bop(tmp_path: Path) -> None:
    # A camera 2 m up the world z axis looking down: w2c translation (0, 0, 2000) mm.
    entry = {"cam_K": K.reshape(9).tolist(), "depth_scale": 0.1,
             "cam_R_w2c": np.diag([1.0, -1.0, -1.0]).reshape(9).tolist(), "cam_t_w2c": [0, 0, 2000]}
    (tmp_path / "scene_camera.json").write_text(json.dumps({"12": entry}))
    cam = read_scene_camera(tmp_path)[12]
    np.testing.assert_allclose(cam.T_world_cam[:3, 3], [0.0, 0.0, 2.0], atol=1e-12)
    np.testing.assert_allclose(cam.T_world_cam[:3, 2], [0.0, 0.0, -1.0], atol=1e-12)
    assert cam.depth_scale_m == pytest.approx(0.0001)
    (tmp_path / "scene_camera.json").write_text(json.dumps({"1": {"cam_K": K.reshape(9).tolist()}}))
    assert read_scene_camera(tmp_path)[1].depth_scale_m == pytest.approx(0.001)  # BOP default 1 mm


@pytest.mark.parametrize(
    ("content", "problem"),
    [
        ("{not json", "malformed JSON"),
        ("[]", "non-empty mapping"),
        ("{}", "non-empty mapping"),
        ('{"0": {"depth_scale": 1.0}}', "frame 0: missing 'cam_K'"),
        ('{"0": {"cam_K": [1, 0, 0, 0, 1, 0, 0, 0]}}', "'cam_K' must be 9 finite numbers, got 8"),
        ('{"0": {"cam_K": "abc"}}', "'cam_K'"),
        ('{"0": {"cam_K": [1, 0, 0, 0, 1, 0, 0, 0, 1], "depth_scale": -1}}', "depth_scale must be > 0"),
        ('{"x": {"cam_K": [1, 0, 0, 0, 1, 0, 0, 0, 1]}}', "not an integer image id"),
        ('{"0": [1, 2]}', "entry must be an object"),
        ('{"0": {"cam_K": [1, 0, 0, 0, 1, 0, 0, 0, 1], "cam_R_w2c": [1, 0, 0, 0, 1, 0, 0, 0, 1]}}',
         "missing 'cam_t_w2c'"),
    ],
)
def test_malformed_scene_camera_names_the_file(tmp_path: Path, content: str, problem: str) -> None:
    path = tmp_path / "scene_camera.json"
    path.write_text(content)
    with pytest.raises(InputError) as err:
        read_scene_camera(tmp_path)
    assert str(err.value).startswith(f"{path}: ")
    assert problem in str(err.value)
    assert "\n" not in str(err.value)


def test_missing_scene_camera(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="scene_camera.json: file not found"):
        read_scene_camera(tmp_path)


def test_frame_intrinsics_rejects_size_mismatch(tmp_path: Path) -> None:
    cam = FrameCamera(K, 0.0001)
    assert frame_intrinsics(cam, 320, 288, "s").width == 320
    with pytest.raises(InputError, match="intrinsics/size mismatch"):
        frame_intrinsics(cam, 128, 96, str(tmp_path / "scene_camera.json"))


# -- scene_gt / scene_gt_info --------------------------------------------------------


def test_scene_gt_round_trip_mm_and_metres(tmp_path: Path) -> None:
    T1 = make_transform(axis_angle_to_matrix([0.3, -0.2, 1.1]), [0.12, -0.05, 1.5])
    T2 = make_transform(np.eye(3), [0.0, 0.0, 0.8])
    gt = {0: [GtInstance(1, T1), GtInstance(3, T2)], 5: [], 2: [GtInstance(1, T2)]}
    path = tmp_path / "scene_gt.json"
    write_scene_gt(path, gt)
    raw = json.loads(path.read_text())
    np.testing.assert_allclose(raw["0"][0]["cam_t_m2c"], [120.0, -50.0, 1500.0])
    assert raw["0"][1]["obj_id"] == 3 and raw["5"] == []
    back = read_scene_gt(path)
    assert list(back) == [0, 2, 5]
    assert [i.obj_id for i in back[0]] == [1, 3]
    np.testing.assert_allclose(back[0][0].T_cam_obj, T1, atol=1e-12)
    np.testing.assert_allclose(back[2][0].T_cam_obj, T2, atol=1e-12)


@pytest.mark.parametrize(
    ("content", "problem"),
    [
        ('{"0": [{"cam_R_m2c": [1, 0, 0, 0, 1, 0, 0, 0, 1], "cam_t_m2c": [0, 0, 1]}]}', "lacks 'obj_id'"),
        ('{"0": [{"obj_id": 1, "cam_t_m2c": [0, 0, 1]}]}', "missing 'cam_R_m2c'"),
        ('{"0": {"obj_id": 1}}', "expected a list"),
        ('{"0": [{"obj_id": "abc", "cam_R_m2c": [1, 0, 0, 0, 1, 0, 0, 0, 1], "cam_t_m2c": [0, 0, 1]}]}',
         "obj_id must be an integer"),
        ("[1]", "must map frame ids"),
    ],
)
def test_malformed_scene_gt(tmp_path: Path, content: str, problem: str) -> None:
    path = tmp_path / "scene_gt.json"
    path.write_text(content)
    with pytest.raises(InputError, match=problem) as err:
        read_scene_gt(path)
    assert str(err.value).startswith(str(path))


def test_scene_gt_info_round_trip(tmp_path: Path) -> None:
    info = {
        4: [GtInfo([10, 20, 30, 40], [12, 22, 20, 30], 1200, 1100, 600, 0.5)],
        1: [GtInfo([-1, -1, -1, -1], [-1, -1, -1, -1], 0, 0, 0, 0.0), GtInfo([0, 0, 5, 5], [0, 0, 5, 5], 25, 25, 25, 1.0)],
    }
    path = tmp_path / "scene_gt_info.json"
    write_scene_gt_info(path, info)
    back = read_scene_gt_info(path)
    assert list(back) == [1, 4]
    assert back == {k: info[k] for k in (1, 4)}
    assert json.loads(path.read_text())["4"][0]["visib_fract"] == 0.5


@pytest.mark.parametrize(
    ("content", "problem"),
    [
        ('{"0": [{"bbox_obj": [0, 0, 1, 1]}]}', "malformed gt_info"),
        ("[1, 2]", "malformed gt_info"),
        ('{"a": []}', "not an integer image id"),
    ],
)
def test_malformed_scene_gt_info(tmp_path: Path, content: str, problem: str) -> None:
    path = tmp_path / "scene_gt_info.json"
    path.write_text(content)
    with pytest.raises(InputError, match=problem):
        read_scene_gt_info(path)


# -- images and masks --------------------------------------------------------------


def test_rgb_round_trip_keeps_channel_order(tmp_path: Path) -> None:
    rgb = np.zeros((6, 8, 3), dtype=np.uint8)
    rgb[..., 0] = 200  # red
    rgb[2, 3] = [1, 2, 3]
    write_rgb(tmp_path, 9, rgb)
    assert rgb_path(tmp_path, 9) == tmp_path / "rgb" / "000009.png"
    np.testing.assert_array_equal(read_rgb(tmp_path, 9), rgb)
    # Stored BGR as PNGs are, so another reader sees red in the last OpenCV channel.
    import cv2

    assert cv2.imread(str(rgb_path(tmp_path, 9)))[0, 0].tolist() == [0, 0, 200]


@pytest.mark.parametrize("scale", [0.0001, 0.001])
def test_depth_png_is_exact_at_the_depth_scale(tmp_path: Path, scale: float) -> None:
    rng = np.random.default_rng(0)
    units = rng.integers(1, 60000, size=(12, 16)).astype(np.uint16)
    units[0, :4] = 0  # missing
    depth_m = units.astype(np.float64) * scale
    write_depth(tmp_path, 3, depth_m, scale)
    raw = read_png(depth_path(tmp_path, 3), color=False)
    assert raw.dtype == np.uint16
    np.testing.assert_array_equal(raw, units)
    back = read_depth(tmp_path, 3, scale)
    assert back.dtype == np.float32
    np.testing.assert_allclose(back, depth_m, rtol=1e-6)
    assert np.all(back[0, :4] == 0)
    # Re-writing what was read gives the same units: float32 metres survive the trip.
    write_depth(tmp_path, 4, back, scale)
    np.testing.assert_array_equal(read_png(depth_path(tmp_path, 4), color=False), units)


def test_depth_png_must_be_uint16(tmp_path: Path) -> None:
    from selfpose.io.files import write_png

    write_png(depth_path(tmp_path, 0), np.zeros((4, 4), dtype=np.uint8))
    with pytest.raises(InputError, match="must be uint16"):
        read_depth(tmp_path, 0, 0.001)


def test_mask_round_trip(tmp_path: Path) -> None:
    m = np.zeros((7, 9), dtype=bool)
    m[2:5, 1:4] = True
    for visib in (False, True):
        write_mask(tmp_path, 12, 3, m if visib else ~m, visib)
    assert mask_path(tmp_path, 12, 3, True) == tmp_path / "mask_visib" / "000012_000003.png"
    np.testing.assert_array_equal(read_mask(tmp_path, 12, 3, True), m)
    np.testing.assert_array_equal(read_mask(tmp_path, 12, 3, False), ~m)
    assert set(np.unique(read_png(mask_path(tmp_path, 12, 3, True), color=False))) == {0, 255}


def test_missing_and_corrupt_images(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="image file not found"):
        read_rgb(tmp_path, 1)
    p = rgb_path(tmp_path, 2)
    p.parent.mkdir(parents=True)
    p.write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    with pytest.raises(InputError, match="not a readable image") as err:
        read_rgb(tmp_path, 2)
    assert str(err.value).startswith(str(p))


# -- object models -----------------------------------------------------------------


def test_save_then_load_model_gives_metres_back(tmp_path: Path) -> None:
    sym = make_transform(axis_angle_to_matrix([0, 0, np.pi]), [0.01, 0.0, 0.0])
    m = box_model(
        2,
        symmetries_discrete=[sym],
        symmetries_continuous=[{"axis": [0.0, 0.0, 1.0], "offset": [0.0, 0.02, 0.0]}],
    )
    path = save_model(tmp_path, m)
    assert path == model_path(tmp_path, 2) == tmp_path / "obj_000002.ply"
    assert hidden_files(tmp_path) == []
    info = json.loads((tmp_path / "models_info.json").read_text())["2"]
    assert info["diameter"] == pytest.approx(m.diameter_m * 1000)  # mm on disk
    assert info["size_x"] == pytest.approx(600.0) and info["min_z"] == pytest.approx(-125.0)
    assert info["symmetries_discrete"][0][3] == pytest.approx(10.0)  # t in mm
    assert info["symmetries_continuous"][0]["offset"] == pytest.approx([0.0, 20.0, 0.0])
    # The PLY itself is in millimetres.
    raw = np.asarray(o3d.io.read_triangle_mesh(str(path)).vertices)
    assert raw.max() == pytest.approx(300.0)

    back = load_model(tmp_path, 2)
    np.testing.assert_allclose(back.vertices, m.vertices, atol=1e-9)
    np.testing.assert_array_equal(back.faces, m.faces)
    np.testing.assert_allclose(back.colors, m.colors, atol=1 / 255 + 1e-9)
    np.testing.assert_allclose(back.extent_m, [0.6, 0.5, 0.25], atol=1e-9)
    assert back.diameter_m == pytest.approx(m.diameter_m)
    assert back.symmetric
    np.testing.assert_allclose(back.symmetries_discrete[0], sym, atol=1e-12)
    assert back.symmetries_continuous == [{"axis": [0.0, 0.0, 1.0], "offset": pytest.approx([0.0, 0.02, 0.0])}]
    np.testing.assert_allclose(np.linalg.norm(back.normals, axis=1), 1.0, atol=1e-6)


def test_save_model_adds_entries_and_load_models(tmp_path: Path) -> None:
    save_model(tmp_path, box_model(3, size=(0.1, 0.1, 0.1)))
    save_model(tmp_path, box_model(1))
    save_model(tmp_path, box_model(3, size=(0.2, 0.1, 0.1)))  # replaces obj 3
    info = json.loads((tmp_path / "models_info.json").read_text())
    assert list(info) == ["1", "3"]
    models = load_models(tmp_path)
    assert list(models) == [1, 3]
    np.testing.assert_allclose(models[3].extent_m, [0.2, 0.1, 0.1], atol=1e-9)
    assert not models[1].symmetric
    assert hidden_files(tmp_path) == []


def test_ply_in_metres_is_rejected(tmp_path: Path) -> None:
    mesh = o3d.geometry.TriangleMesh.create_box(0.6, 0.5, 0.25)  # metres, as a user might
    ply = tmp_path / "obj_000001.ply"
    o3d.io.write_triangle_mesh(str(ply), mesh)
    atomic_write_json(tmp_path / "models_info.json", {"1": {"diameter": 820.0}})
    with pytest.raises(InputError) as err:
        load_model(tmp_path, 1)
    assert str(err.value).startswith(str(ply))
    assert "metres" in str(err.value)
    # The same file imported with its real units works.
    m = model_from_mesh_file(ply, 1, units_per_m=1.0)
    np.testing.assert_allclose(m.extent_m, [0.6, 0.5, 0.25])
    assert m.diameter_m == pytest.approx(np.linalg.norm([0.6, 0.5, 0.25]))


def test_missing_model_file_and_info(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="models_info.json: file not found"):
        load_model(tmp_path, 1)
    atomic_write_json(tmp_path / "models_info.json", {"1": {"diameter": 100.0}})
    with pytest.raises(InputError, match="obj_000001.ply: model file not found"):
        load_model(tmp_path, 1)
    with pytest.raises(InputError, match="no entry for obj_id 5"):
        load_model(tmp_path, 5)
    atomic_write_json(tmp_path / "models_info.json", {"1": {"size_x": 1.0}})
    with pytest.raises(InputError, match="lacks 'diameter'"):
        load_model(tmp_path, 1)
    with pytest.raises(InputError, match="model file not found"):
        model_from_mesh_file(tmp_path / "nope.obj", 1)


def test_unreadable_mesh_is_rejected(tmp_path: Path) -> None:
    p = tmp_path / "junk.ply"
    p.write_text("ply\nformat ascii 1.0\nend_header\n")
    with pytest.raises(InputError, match="not a readable triangle mesh"):
        model_from_mesh_file(p, 1)


def test_model_from_obj_in_millimetres_with_symmetry(tmp_path: Path) -> None:
    mesh = o3d.geometry.TriangleMesh.create_cylinder(radius=50.0, height=120.0, resolution=24)
    p = tmp_path / "can.obj"
    o3d.io.write_triangle_mesh(str(p), mesh)
    m = model_from_mesh_file(p, 4, symmetric=True)
    np.testing.assert_allclose(m.extent_m[2], 0.12, atol=1e-6)
    assert m.symmetric and m.symmetries_continuous[0]["axis"] == [0.0, 0.0, 1.0]
    assert m.diameter_m == pytest.approx(np.hypot(0.1, 0.12), rel=1e-3)


def test_surface_points_lie_on_the_surface() -> None:
    m = box_model(1, size=(0.4, 0.2, 0.1))
    pts, nrm = surface_points(m, 500, seed=3)
    np.testing.assert_array_equal(pts, m.sample_points(500, seed=3))
    half = np.array([0.2, 0.1, 0.05])
    # Every point lies on some face of the box, inside the others' bounds.
    on_face = np.isclose(np.abs(pts), half, atol=1e-12).any(axis=1)
    assert on_face.all() and np.all(np.abs(pts) <= half + 1e-12)
    np.testing.assert_allclose(np.linalg.norm(nrm, axis=1), 1.0)
    assert mesh_diameter(m.vertices) == pytest.approx(np.linalg.norm([0.4, 0.2, 0.1]))


# -- atomic writes and digests -----------------------------------------------------


def test_atomic_writes_leave_no_temp_files(tmp_path: Path) -> None:
    atomic_write_bytes(tmp_path / "a" / "b.bin", b"x" * 100)
    atomic_write_json(tmp_path / "c.json", {"k": [1, 2]})
    write_scene_camera(tmp_path, {0: FrameCamera(K, 0.001)})
    write_depth(tmp_path, 0, np.ones((4, 4)), 0.001)
    assert hidden_files(tmp_path) == []
    assert read_json(tmp_path / "c.json") == {"k": [1, 2]}


def test_interrupted_write_keeps_the_existing_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    target = tmp_path / "scene_gt.json"
    write_scene_gt(target, {0: [GtInstance(1, np.eye(4))]})
    before = target.read_bytes()
    real_fdopen = os.fdopen

    class FailingFile:
        """Writes half of what it is given to the real temp file, then fails like a full disk."""

        def __init__(self, f):
            self.f = f

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.f.close()
            return False

        def write(self, data: bytes) -> int:
            self.f.write(data[: len(data) // 2])
            self.f.flush()
            raise OSError(28, "No space left on device")

    monkeypatch.setattr(files_mod.os, "fdopen", lambda fd, mode: FailingFile(real_fdopen(fd, mode)))
    with pytest.raises(OSError, match="No space left"):
        write_scene_gt(target, {0: [GtInstance(2, np.eye(4))], 1: []})
    monkeypatch.undo()
    assert target.read_bytes() == before
    assert hidden_files(tmp_path) == []
    assert read_scene_gt(target)[0][0].obj_id == 1


def test_failed_rename_keeps_the_existing_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    target = tmp_path / "x.json"
    atomic_write_json(target, {"v": 1})

    def crash(src, dst):
        raise KeyboardInterrupt  # killed between write and rename

    monkeypatch.setattr(files_mod.os, "replace", crash)
    with pytest.raises(KeyboardInterrupt):
        atomic_write_json(target, {"v": 2})
    monkeypatch.undo()
    assert read_json(target) == {"v": 1}
    assert hidden_files(tmp_path) == []


def test_unserialisable_json_touches_nothing(tmp_path: Path) -> None:
    target = tmp_path / "x.json"
    atomic_write_json(target, {"v": 1})
    with pytest.raises(TypeError):
        atomic_write_json(target, {"v": object()})
    assert read_json(target) == {"v": 1} and hidden_files(tmp_path) == []


def test_digests(tmp_path: Path) -> None:
    a, b = tmp_path / "a", tmp_path / "b"
    for root in (a, b):
        atomic_write_bytes(root / "x" / "1.bin", b"one")
        atomic_write_bytes(root / "2.bin", b"two")
    assert file_digest(a / "2.bin") == file_digest(b / "2.bin")
    assert tree_digest(a) == tree_digest(b)
    atomic_write_bytes(b / "2.bin", b"TWO")
    assert tree_digest(a) != tree_digest(b)
