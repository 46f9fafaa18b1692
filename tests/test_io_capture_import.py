"""``selfpose import`` (docs/architecture.md §5): captures in the layouts sensors and data sets ship
become BOP scenes.

Real data: the 7-Scenes kitchen frames 500-999 in ../shared/data (skipped where absent); a
TUM RGB-D copy of some of them built here; a RealSense .bag recorded here by pyrealsense2's
software device and recorder (no camera), played back by Open3D's real reader.
"""

from __future__ import annotations

import json
import sqlite3
import subprocess
import sys
import textwrap
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import REPO_ROOT
from kitchen_copies import RAW, make_tum_copy, orthonormal, pose_file

from selfpose.capture.azure import frame_from_rgbd
from selfpose.capture.frames import SkipFrame
from selfpose.capture.register import register_color_to_depth
from selfpose.capture.tum import pose_at
from selfpose.errors import InputError
from selfpose.geometry import (
    axis_angle_to_matrix,
    make_transform,
    matrix_to_quaternion,
    rotation_angle,
)
from selfpose.io import bop

K_KITCHEN = np.array([[585.0, 0, 320], [0, 585, 240], [0, 0, 1]])


@pytest.fixture(scope="module")
def raw() -> Path:
    if not RAW.is_dir():
        pytest.skip("../shared/data/7scenes_kitchen_raw_500_999 is not present")
    return RAW


def run_import(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "selfpose.cli.app", "import", *map(str, args)],
                          capture_output=True, text=True, timeout=timeout, cwd=REPO_ROOT)


def assert_one_line_exit_2(res: subprocess.CompletedProcess, *words: str) -> str:
    """Exit status 2, stderr exactly one line (no traceback) containing ``words``."""
    lines = res.stderr.strip().splitlines()
    assert res.returncode == 2, (res.returncode, res.stderr)
    assert len(lines) == 1, res.stderr
    assert "Traceback" not in res.stderr
    for w in words:
        assert w in lines[0], lines[0]
    return lines[0]


def copy_sevenscenes(dst: Path, nums: list[int], intrinsics: bool = True) -> Path:
    """A 7-Scenes-layout folder holding the given frames of the kitchen sequence."""
    dst.mkdir()
    for n in nums:
        for ext in ("color.jpg", "depth.png", "pose.txt"):
            (dst / f"frame-{n:06d}.{ext}").write_bytes((RAW / f"frame-{n:06d}.{ext}").read_bytes())
    if intrinsics:
        (dst / "camera-intrinsics.txt").write_bytes((RAW / "camera-intrinsics.txt").read_bytes())
    return dst


# ---------------------------------------------------------------- 7-Scenes


def test_sevenscenes_slice_keeps_pixels_poses_and_reports(raw, tmp_path):
    out = tmp_path / "scene"
    res = run_import(raw, "--out", out, "--max-frames", "4", "--stride", "3")
    assert res.returncode == 0, res.stderr
    assert "imported 4 frames" in res.stdout
    cams = bop.read_scene_camera(out)
    assert list(cams) == [500, 503, 506, 509]  # the file names' frame numbers, every 3rd
    for fid, cam in cams.items():
        assert np.array_equal(cam.K, K_KITCHEN) and cam.depth_scale_m == pytest.approx(0.001)
        assert np.abs(cam.T_world_cam - pose_file(fid)).max() < 1e-6
        rgb = bop.read_rgb(out, fid)
        assert np.array_equal(rgb, cv2.cvtColor(cv2.imread(str(raw / f"frame-{fid:06d}.color.jpg")), cv2.COLOR_BGR2RGB))
        depth = cv2.imread(str(bop.depth_path(out, fid)), cv2.IMREAD_UNCHANGED)
        assert depth.dtype == np.uint16
        assert np.array_equal(depth, cv2.imread(str(raw / f"frame-{fid:06d}.depth.png"), cv2.IMREAD_UNCHANGED))
    report = json.loads((out / "import_report.json").read_text())
    assert report["format"] == "7scenes" and report["frames_written"] == 4 and report["frames_read"] == 4
    assert report["frames_with_device_pose"] == 4 and report["skipped"] == []
    assert report["frame_sources"]["503"] == "frame-000503"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scene"]  # no temporary folder left beside it


def test_sevenscenes_all_500_device_poses_match_the_dataset(raw, tmp_path):
    # --rgb-format jpg copies the JPEGs as they are, which keeps this full import short.
    out = tmp_path / "all"
    res = run_import(raw, "--out", out, "--rgb-format", "jpg")
    assert res.returncode == 0, res.stderr
    cams = bop.read_scene_camera(out)
    assert list(cams) == list(range(500, 1000))
    err = max(np.abs(c.T_world_cam - pose_file(fid)).max() for fid, c in cams.items())
    assert err < 1e-6, err
    assert len(list((out / "rgb").glob("*.jpg"))) == len(list((out / "depth").glob("*.png"))) == 500
    assert (out / "rgb" / "000731.jpg").read_bytes() == (raw / "frame-000731.color.jpg").read_bytes()


def test_unusable_frames_are_skipped_and_reported(raw, tmp_path):
    src = copy_sevenscenes(tmp_path / "src", [600, 601, 602, 603])
    (src / "frame-000601.color.jpg").write_bytes(b"not a jpeg")
    cv2.imwrite(str(src / "frame-000602.depth.png"), np.zeros((480, 640), np.uint16))
    (src / "frame-000603.pose.txt").write_text("garbage\n")
    out = tmp_path / "scene"
    res = run_import(src, "--out", out)
    assert res.returncode == 0, res.stderr
    assert "skipped frame-000601" in res.stdout and "skipped frame-000602" in res.stdout
    cams = bop.read_scene_camera(out)
    assert list(cams) == [600, 603]
    assert cams[600].T_world_cam is not None and cams[603].T_world_cam is None
    report = json.loads((out / "import_report.json").read_text())
    kinds = {s["frame"]: s["kind"] for s in report["skipped"]}
    assert kinds == {"frame-000601": "unreadable", "frame-000602": "zero_depth"}
    assert [p["frame_id"] for p in report["frames_without_pose"]] == [603]


def test_track_camera_tracks_every_imported_frame(raw, prefect_server, tmp_path):
    from selfpose.capture.formats import open_capture
    from selfpose.capture.writer import write_scene
    from selfpose.config import AnnotateConfig
    from selfpose.flows.track_camera import track_camera_flow
    from selfpose.metrics import ate_rmse

    scene = tmp_path / "kitchen_30"
    write_scene(open_capture(raw, "auto"), scene, max_frames=30, progress=False)
    out = tmp_path / "track"
    # depth-only odometry: 7-Scenes colour is not registered to its depth (tests/test_annotate_track.py)
    r = track_camera_flow(str(scene), str(out), cfg=AnnotateConfig(odometry_method="point_to_plane"))
    assert r["n_frames"] == r["n_tracked"] == 30 and not r["lost"]
    tracked = bop.read_scene_camera(out)
    assert list(tracked) == list(range(500, 530))
    assert all(c.T_world_cam is not None for c in tracked.values())
    device = bop.read_scene_camera(scene)
    ate = ate_rmse(np.array([tracked[i].T_world_cam for i in tracked]), np.array([device[i].T_world_cam for i in tracked]))
    assert ate < 0.03  # the device (reference) poses are themselves good to 2-3 cm


# ---------------------------------------------------------------- TUM RGB-D


def test_tum_copy_with_jittered_timestamps_imports_the_same_frames(raw, tmp_path):
    nums = list(range(700, 712))
    make_tum_copy(tmp_path / "tum", nums)
    (tmp_path / "tum" / "camera.txt").write_text("# fx fy cx cy\n585 585 320 240\n")
    ref = tmp_path / "ref"
    assert run_import(copy_sevenscenes(tmp_path / "7s", nums), "--out", ref).returncode == 0
    out = tmp_path / "from_tum"
    res = run_import(tmp_path / "tum", "--out", out)
    assert res.returncode == 0, res.stderr
    a, b = bop.read_scene_camera(ref), bop.read_scene_camera(out)
    assert list(b) == list(range(len(nums)))  # frame ids: positions in rgb.txt
    assert b[0].depth_scale_m == pytest.approx(0.0002)
    for (fa, ca), (fb, cb) in zip(a.items(), b.items(), strict=True):
        assert np.array_equal(ca.K, cb.K)
        assert np.array_equal(bop.read_rgb(ref, fa), bop.read_rgb(out, fb))
        da = cv2.imread(str(bop.depth_path(ref, fa)), cv2.IMREAD_UNCHANGED).astype(np.int64)  # mm
        db = cv2.imread(str(bop.depth_path(out, fb)), cv2.IMREAD_UNCHANGED).astype(np.int64)  # 0.2 mm
        assert np.array_equal(db, 5 * da)  # the same depth in metres
        # TUM carries rotations as quaternions: the orthonormalised 7-Scenes rotation comes back
        # to float precision; the raw one (singular values ~0.9999) to its own tolerance.
        assert np.abs(cb.T_world_cam[:3, :3] - orthonormal(ca.T_world_cam[:3, :3])).max() < 1e-9
        assert np.abs(cb.T_world_cam[:3, 3] - ca.T_world_cam[:3, 3]).max() < 1e-8
        assert np.abs(cb.T_world_cam - ca.T_world_cam).max() < 5e-4
    report = json.loads((out / "import_report.json").read_text())
    assert report["frames_written"] == len(nums) and report["skipped_by_kind"] == {"unmatched": 2}
    assert report["info"]["intrinsics_from"].endswith("camera.txt")


def test_tum_pose_is_interpolated_between_ground_truth_samples():
    times = np.array([10.0, 10.01])
    pos = np.array([[0.0, 0, 0], [0.1, 0, 0]])
    q0 = matrix_to_quaternion(np.eye(3))
    q1 = matrix_to_quaternion(axis_angle_to_matrix([0, 0, np.deg2rad(10)]))
    T, how = pose_at(times, pos, np.array([q0, q1]), 10.0025, tolerance_s=0.02)
    assert how == "interpolated"
    assert np.allclose(T[:3, 3], [0.025, 0, 0], atol=1e-12)
    assert rotation_angle(np.eye(3), T[:3, :3]) == pytest.approx(np.deg2rad(2.5), abs=1e-9)
    T, how = pose_at(times, pos, np.array([q0, q1]), 10.025, tolerance_s=0.02)
    assert how == "nearest" and np.allclose(T[:3, 3], [0.1, 0, 0])
    T, how = pose_at(times, pos, np.array([q0, q1]), 10.05, tolerance_s=0.02)
    assert T is None and "20 ms" in how


def test_tum_without_intrinsics_is_one_line_exit_2(raw, tmp_path):
    make_tum_copy(tmp_path / "tum", [500, 501])
    out = tmp_path / "out"
    line = assert_one_line_exit_2(run_import(tmp_path / "tum", "--out", out), "camera.txt", "--K")
    assert "intrinsics" in line
    assert not out.exists()


# ---------------------------------------------------------------- bad input through the CLI


def test_missing_intrinsics_file_is_one_line_exit_2(raw, tmp_path):
    src = copy_sevenscenes(tmp_path / "src", [500], intrinsics=False)
    out = tmp_path / "out"
    assert_one_line_exit_2(run_import(src, "--out", out), "camera-intrinsics.txt", "not found")
    assert_one_line_exit_2(run_import(src, "--out", out, "--intrinsics", tmp_path / "nope.txt"), "nope.txt", "not found")
    assert not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["src"]


def _folder(dst: Path, color_size: tuple[int, int], n: int = 2) -> Path:
    """rgb/ and depth/ folders: a 160x120 depth plane at 1 m, colour of ``color_size``."""
    (dst / "rgb").mkdir(parents=True)
    (dst / "depth").mkdir()
    w, h = color_size
    for i in range(n):
        u = np.arange(w, dtype=np.float64)[None, :].repeat(h, 0)
        img = np.stack([(u * 255 / w).astype(np.uint8)] * 3, axis=-1)
        cv2.imwrite(str(dst / "rgb" / f"{i:04d}.png"), img)
        cv2.imwrite(str(dst / "depth" / f"{i:04d}.png"), np.full((120, 160), 1000, np.uint16))
    return dst


def test_mismatched_colour_and_depth_sizes_without_extrinsic_is_one_line_exit_2(tmp_path):
    src = _folder(tmp_path / "src", (320, 240))
    out = tmp_path / "out"
    assert_one_line_exit_2(run_import(src, "--out", out, "--K", "150,150,80,60"), "320x240", "160x120", "--depth-to-color")
    assert not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["src"]  # no temporary folder left either
    # with the extrinsic and the colour K the same capture imports, colour registered to depth
    (tmp_path / "T.txt").write_text("1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n")
    res = run_import(src, "--out", out, "--K", "150,150,80,60", "--depth-to-color", tmp_path / "T.txt",
                     "--color-K", "300,300,160,120")
    assert res.returncode == 0, res.stderr
    rgb = bop.read_rgb(out, 0)
    assert rgb.shape == (120, 160, 3)
    # same field of view at twice the resolution: depth pixel u sees colour pixel 2u
    assert np.abs(rgb[60, :, 0].astype(int) - (2 * np.arange(160) * 255 / 320).astype(int)).max() <= 1


@pytest.mark.parametrize("kind", ["random", "truncated_header", "ros2_db3"])
def test_corrupt_bag_is_one_line_exit_2(tmp_path, kind):
    bag = tmp_path / "rec.bag"
    if kind == "random":
        bag.write_bytes(np.random.default_rng(0).bytes(4096))
    elif kind == "truncated_header":
        bag.write_bytes(b"#ROSBAG V2.0\n" + np.random.default_rng(1).bytes(4096))
    else:
        with sqlite3.connect(bag) as db:  # what librealsense >= 2.58 records
            db.execute("CREATE TABLE messages (id INTEGER)")
    out = tmp_path / "out"
    line = assert_one_line_exit_2(run_import(bag, "--out", out), "rec.bag")
    if kind == "ros2_db3":
        assert "ROS 2" in line
    assert not out.exists()


@pytest.mark.parametrize("kind", ["random", "matroska_header_then_garbage"])
def test_corrupt_mkv_is_one_line_exit_2(tmp_path, kind):
    mkv = tmp_path / "rec.mkv"
    head = b"\x1a\x45\xdf\xa3" if kind != "random" else b""
    mkv.write_bytes(head + np.random.default_rng(0).bytes(4096))
    out = tmp_path / "out"
    assert_one_line_exit_2(run_import(mkv, "--out", out), "rec.mkv")
    assert not out.exists()


def test_existing_non_empty_out_is_refused_and_kept(tmp_path):
    src = _folder(tmp_path / "src", (160, 120))
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    assert_one_line_exit_2(run_import(src, "--out", out, "--K", "150,150,80,60"), "out", "not empty")
    assert [p.name for p in out.iterdir()] == ["keep.txt"] and (out / "keep.txt").read_text() == "mine"


# ---------------------------------------------------------------- RealSense .bag, recorded here

RECORD_BAG = textwrap.dedent("""
    # Records a small .bag with pyrealsense2's software device and recorder (no camera).
    import sys, time
    import numpy as np
    import pyrealsense2 as rs

    path, n = sys.argv[1], int(sys.argv[2])
    W, H = 64, 48
    dev = rs.software_device()
    if dev.supports(rs.camera_info.name):
        dev.update_info(rs.camera_info.name, "selfpose software camera")
    else:  # librealsense's playback needs a device name and serial number in the file
        dev.register_info(rs.camera_info.name, "selfpose software camera")
    dev.register_info(rs.camera_info.serial_number, "0001")
    depth_sensor, color_sensor = dev.add_sensor("Depth"), dev.add_sensor("Color")

    def stream(kind, fmt, bpp, uid):
        k = rs.intrinsics()
        k.width, k.height, k.fx, k.fy, k.ppx, k.ppy = W, H, 50.0, 50.0, 32.0, 24.0
        k.model, k.coeffs = rs.distortion.none, [0.0] * 5
        s = rs.video_stream()
        s.type, s.index, s.uid, s.width, s.height, s.fps, s.bpp, s.fmt, s.intrinsics = kind, 0, uid, W, H, 30, bpp, fmt, k
        return s

    dp = depth_sensor.add_video_stream(stream(rs.stream.depth, rs.format.z16, 2, 0))
    cp = color_sensor.add_video_stream(stream(rs.stream.color, rs.format.rgb8, 3, 1))
    depth_sensor.add_read_only_option(rs.option.depth_units, 0.001)
    ext = rs.extrinsics()
    ext.rotation, ext.translation = [1, 0, 0, 0, 1, 0, 0, 0, 1], [0, 0, 0]
    dp.register_extrinsics_to(cp, ext)
    dev.create_matcher(rs.matchers.default)
    rec = rs.recorder(path, dev)
    sync = rs.syncer()
    depth_sensor.open(dp); color_sensor.open(cp); depth_sensor.start(sync); color_sensor.start(sync)
    v, u = np.mgrid[0:H, 0:W]
    for i in range(n):
        time.sleep(1 / 30)  # the recorder stamps frames as they arrive: keep the stream's pace
        depth = (1000 + 10 * i + u).astype(np.uint16)
        color = np.stack([(4 * u) % 256, (5 * v) % 256, np.full_like(u, 20 * i)], axis=-1).astype(np.uint8)
        for sensor, prof, arr, bpp in ((depth_sensor, dp, depth, 2), (color_sensor, cp, color, 3)):
            f = rs.software_video_frame()
            f.pixels, f.bpp, f.stride = arr, bpp, W * bpp
            f.timestamp, f.domain, f.frame_number = i * 1000 / 30, rs.timestamp_domain.hardware_clock, i + 1
            f.profile = prof.as_video_stream_profile()
            if bpp == 2:
                f.depth_units = 0.001
            sensor.on_video_frame(f)
        sync.wait_for_frames()
    for s in (depth_sensor, color_sensor):
        s.stop(); s.close()
    del rec
""")


def test_realsense_bag_recorded_without_a_camera_imports(tmp_path):
    pytest.importorskip("pyrealsense2", reason="pyrealsense2 (a dev dependency) is not installed")
    bag = tmp_path / "rec.bag"
    (tmp_path / "record.py").write_text(RECORD_BAG)
    n = 12
    # in its own process: pyrealsense2 and Open3D each carry a librealsense
    rec = subprocess.run([sys.executable, str(tmp_path / "record.py"), str(bag), str(n)],
                         capture_output=True, text=True, timeout=120)
    assert rec.returncode == 0 and bag.is_file(), rec.stderr
    out = tmp_path / "scene"
    res = run_import(bag, "--out", out)
    assert res.returncode == 0, res.stderr
    cams = bop.read_scene_camera(out)
    # playback drops the first frameset (and, on a busy machine, maybe another): most come out
    assert n // 2 <= len(cams) <= n
    v, u = np.mgrid[0:48, 0:64]
    seen = []
    for fid, cam in cams.items():
        assert np.array_equal(cam.K, [[50, 0, 32], [0, 50, 24], [0, 0, 1]]) and cam.T_world_cam is None
        assert cam.depth_scale_m == pytest.approx(0.001, rel=1e-9)
        rgb = bop.read_rgb(out, fid)
        i = int(rgb[0, 0, 2]) // 20  # the recorded frame this is
        assert np.array_equal(rgb[..., 0], (4 * u) % 256) and np.array_equal(rgb[..., 1], (5 * v) % 256)
        assert np.all(rgb[..., 2] == 20 * i)
        raw_depth = cv2.imread(str(bop.depth_path(out, fid)), cv2.IMREAD_UNCHANGED)
        assert np.array_equal(raw_depth, 1000 + 10 * i + u)  # depth paired with its own colour frame
        seen.append(i)
    assert seen == sorted(set(seen))  # in recording order, none twice
    report = json.loads((out / "import_report.json").read_text())
    assert report["format"] == "realsense-bag" and report["info"]["device"] == "selfpose software camera"


# ---------------------------------------------------------------- pure functions


def test_azure_frame_conversion_from_reader_arrays():
    color = np.zeros((6, 8, 4), np.uint8)
    color[..., 0] = 7
    color[..., 3] = 255
    depth = np.full((6, 8, 1), 1234, np.uint16)
    f = frame_from_rgbd(color, depth, "rec.mkv")
    assert f.rgb.shape == (6, 8, 3) and np.all(f.rgb[..., 0] == 7) and np.all(f.rgb[..., 1:] == 0)
    assert f.depth.shape == (6, 8) and f.depth.dtype == np.uint16 and np.all(f.depth == 1234)
    assert f.T_world_cam is None
    with pytest.raises(SkipFrame):
        frame_from_rgbd(None, depth, "rec.mkv")
    with pytest.raises(InputError, match="differ in size"):
        frame_from_rgbd(color[:4], depth, "rec.mkv")
    with pytest.raises(InputError, match="uint16"):
        frame_from_rgbd(color, depth.astype(np.float32), "rec.mkv")


def test_azure_mkv_cannot_be_written_here():
    """No .mkv can be recorded on this machine: Open3D's AzureKinectRecorder needs a
    connected device, and its reader needs the Azure Kinect SDK's libk4arecord.so, which is
    not installed (no registry ships it for Open3D to load by that name). The reader path is
    tested above on corrupt files and on the arrays its frames hold."""
    import open3d as o3d

    assert hasattr(o3d.io, "AzureKinectMKVReader") and hasattr(o3d.io, "AzureKinectRecorder")
    pytest.skip("no Azure Kinect device or SDK here to write an .mkv")


def _colour_by_column(w: int, h: int) -> np.ndarray:
    u = np.arange(w)[None, :].repeat(h, 0)
    return np.stack([u % 256, u // 256, np.full_like(u, 9)], axis=-1).astype(np.uint8)


def test_register_identity_keeps_the_colour_image():
    rgb = _colour_by_column(40, 30)
    K = np.array([[30.0, 0, 19.5], [0, 30, 14.5], [0, 0, 1]])
    out, valid = register_color_to_depth(rgb, K, np.full((30, 40), 2.0), K, np.eye(4))
    assert valid.all() and np.array_equal(out, rgb)


def test_register_shifts_by_the_baseline_parallax():
    # colour camera 5 cm to the right of depth (x_color = x_depth - 0.05); plane at z = 1 m:
    # depth pixel u sees colour pixel u - fx * 0.05 / 1 = u - 10 (fx 200)
    Kd = np.array([[200.0, 0, 79.5], [0, 200, 59.5], [0, 0, 1]])
    rgb = _colour_by_column(160, 120)
    depth = np.full((120, 160), 1.0)
    depth[5, 50] = 0.0  # no reading
    T = make_transform(np.eye(3), [-0.05, 0, 0])
    out, valid = register_color_to_depth(rgb, Kd, depth, Kd, T)
    u = np.arange(160)
    inside = u - 10 >= 0
    assert np.array_equal(valid[60], inside)
    assert np.array_equal(out[60, inside, 0], (u[inside] - 10).astype(np.uint8))
    assert not valid[5, 50] and np.all(out[5, 50] == 0) and np.all(out[60, ~inside] == 0)
    # a nearer plane (0.5 m) shifts twice as far
    out2, _ = register_color_to_depth(rgb, Kd, np.full((120, 160), 0.5), Kd, T)
    assert out2[60, 100, 0] == 80


def test_register_point_behind_the_colour_camera_is_invalid():
    K = np.array([[50.0, 0, 15.5], [0, 50, 11.5], [0, 0, 1]])
    T = make_transform(np.eye(3), [0, 0, -3.0])  # colour camera 3 m in front of the 1 m plane
    out, valid = register_color_to_depth(_colour_by_column(32, 24), K, np.ones((24, 32)), K, T)
    assert not valid.any() and not out.any()
