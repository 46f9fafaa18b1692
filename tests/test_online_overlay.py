"""Overlay: guidance projection against hand-computed pixels, the depth test (hidden vs
visible), drawing, and ``selfpose overlay`` writing Parquet + MP4 + PNG."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest
from test_online_tracker import INTR, MODELS, orbit, render_frames
from typer.testing import CliRunner

from selfpose.geometry import axis_angle_to_matrix, make_transform
from selfpose.io.bop import (
    FrameCamera,
    GtInstance,
    write_depth,
    write_rgb,
    write_scene_camera,
    write_scene_gt,
)
from selfpose.io.models import ObjectModel, load_model
from selfpose.online.api import OverlaySession
from selfpose.online.guidance import guidance_from_dict, load_guidance
from selfpose.online.overlay import (
    HIDDEN_RGB,
    MARKER_RGB,
    draw_overlay,
    guidance_pixel_errors,
    project_guidance,
    project_object_points,
    visible_against_depth,
)
from selfpose.render import render_object_depth

GUIDANCE = MODELS.parent / "guidance" / "scout_mini.yaml"
K = np.array([[100.0, 0.0, 50.0], [0.0, 100.0, 40.0], [0.0, 0.0, 1.0]])


@pytest.fixture(scope="module")
def robot() -> ObjectModel:
    return load_model(MODELS, 1)


def _spec(points: dict[str, list[float]]):
    return guidance_from_dict({"obj_id": 1, "parts": {k: {"label": k, "anchor": v} for k, v in points.items()}})


def test_projection_matches_hand_computed_pixels() -> None:
    # Object 2 m in front of the camera, turned 90 deg about its z axis, raised 0.1 m.
    T = make_transform(axis_angle_to_matrix([0, 0, np.pi / 2]), [0.0, -0.1, 2.0])
    spec = _spec({"a": [0.0, 0.0, 0.0], "b": [0.2, 0.0, 0.0], "c": [0.0, 0.4, 0.5]})
    uv, z = project_object_points(spec.point_table().points_obj, T, K)
    # a: camera (0, -0.1, 2) -> u = 50, v = 40 + 100 * -0.1 / 2 = 35
    # b: R x = (0, 0.2, 0) -> (0, 0.1, 2) -> (50, 45)
    # c: R x = (-0.4, 0, 0.5) -> (-0.4, -0.1, 2.5) -> (50 - 16, 40 - 4) = (34, 36)
    np.testing.assert_allclose(uv, [[50.0, 35.0], [50.0, 45.0], [34.0, 36.0]], atol=1e-9)
    np.testing.assert_allclose(z, [2.0, 2.0, 2.5])
    # Behind the camera: NaN pixel, negative depth.
    uv2, z2 = project_object_points([[0.0, 0.0, -3.0]], make_transform(np.eye(3), [0, 0, 1.0]), K)
    assert np.isnan(uv2).all() and z2[0] == -2.0
    assert np.allclose(guidance_pixel_errors(spec, T, T, K), 0.0)
    shifted = make_transform(T[:3, :3], T[:3, 3] + [0.02, 0.0, 0.0])  # 2 cm right at 2 m = 1 px
    np.testing.assert_allclose(guidance_pixel_errors(spec, shifted, T, K)[:2], [1.0, 1.0])


def test_depth_test_hides_points_behind_the_model(robot: ObjectModel) -> None:
    # Robot 1.5 m ahead, seen from its front (+x towards the camera): object x -> camera -z.
    R = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [-1.0, 0.0, 0.0]])
    T = make_transform(R, [0.0, 0.0, 1.5])
    w, h = 100, 80
    depth = render_object_depth(robot.vertices, robot.faces, T, K, w, h)
    # Bumper front face (x = +0.305) is visible, rear bumper (x = -0.305) hidden by the body,
    # a point in the air in front is visible, one outside the image is not.
    spec = _spec({"front": [0.305, 0.0, -0.035], "rear": [-0.305, 0.0, -0.035], "air": [0.5, 0.0, 0.0],
                  "out": [0.0, 3.0, 0.0]})
    proj = project_guidance(spec, T, K, depth)
    assert proj.visible.tolist() == [True, False, True, False]
    assert visible_against_depth(np.array([[50.0, 40.0]]), np.array([1.0]), depth).tolist() == [True]


# Robot 1.5 m ahead, seen from its front: object (x, y, z) -> camera (-y, -z, 1.5 - x).
FRONT = make_transform(np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [-1.0, 0.0, 0.0]]), [0.0, 0.0, 1.5])


def _blobs(img: np.ndarray, rgb: tuple[int, int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Centroids (n, 2) (x, y) and areas (n,) of the 8-connected pixel sets of exactly colour ``rgb``."""
    m = np.all(img == np.asarray(rgb, np.uint8), axis=2).astype(np.uint8)
    n, _, stats, centroids = cv2.connectedComponentsWithStats(m, connectivity=8)
    order = np.lexsort((centroids[1:, 1], centroids[1:, 0]))
    return centroids[1:][order], stats[1:, cv2.CC_STAT_AREA][order]


@pytest.mark.parametrize(("crop", "scale"), [(None, 2.0), ((10, 5, 90, 65), 3.0)])
def test_drawn_markers_land_where_the_pose_projects_them(robot: ObjectModel, crop, scale) -> None:
    """The filled markers' centres in the drawn image are the guidance points projected by
    hand through K at the pose (within half a drawn pixel); a marker hidden behind the
    robot is drawn as a hollow ring at its projection, not as a filled marker."""
    # Camera points by hand: left (0.5, 0.3, 0) -> (-0.3, 0, 1.0) -> (50 - 30, 40) = (20, 40);
    # upper (0.5, -0.2, 0.2) -> (0.2, -0.2, 1.0) -> (70, 20); above (0.3, 0, 0.3) -> (0, -0.3, 1.2)
    # -> (50, 15): all in front of the robot or beside it. rear (-0.305, 0, -0.035), the rear
    # bumper, -> (0, 0.035, 1.805) -> (50, 41.94): behind the robot's body, hidden.
    visible = {"left": [0.5, 0.3, 0.0], "upper": [0.5, -0.2, 0.2], "above": [0.3, 0.0, 0.3]}
    src_uv = np.array([[20.0, 40.0], [50.0, 15.0], [70.0, 20.0]])  # sorted by u as _blobs sorts
    u0, v0 = (0, 0) if crop is None else crop[:2]
    expected = (src_uv - [u0, v0] + 0.5) * scale - 0.5  # pixel centres of the magnified view
    rgb = np.full((80, 100, 3), 90, np.uint8)
    img = draw_overlay(rgb, _spec({**visible, "rear": [-0.305, 0.0, -0.035]}), robot, FRONT, K, scale=scale,
                       crop=crop)
    w_out = 100 if crop is None else crop[2] - crop[0]
    assert img.shape[1] == round(w_out * scale)
    centres, areas = _blobs(img, MARKER_RGB)
    assert len(centres) == 3, centres  # the three visible markers, filled; the hidden one is not
    np.testing.assert_allclose(centres, expected, atol=0.5 + 1e-9)
    assert (areas >= 0.8 * np.pi * (1.2 * scale) ** 2).all()  # filled discs, not outlines
    # The hidden marker: what it adds to the image is a ring centred on its projection.
    without = draw_overlay(rgb, _spec(visible), robot, FRONT, K, scale=scale, crop=crop)
    ring = np.abs(img.astype(int) - without.astype(int)).sum(axis=2) > 0
    ys, xs = np.nonzero(ring)
    centre = (np.array([50.0, 40.0 + 100 * 0.035 / 1.805]) - [u0, v0] + 0.5) * scale - 0.5
    np.testing.assert_allclose([xs.mean(), ys.mean()], centre, atol=1.0)
    assert not ring[int(round(centre[1])), int(round(centre[0]))]  # hollow
    assert np.hypot(xs - centre[0], ys - centre[1]).max() < 3 * 1.5 * 1.2 * scale
    assert not np.all(img[ring] == np.asarray(MARKER_RGB, np.uint8), axis=1).any()
    grey = np.abs(img[ring].astype(int) - np.asarray(HIDDEN_RGB)).max(axis=1) <= 10  # anti-aliased grey line
    assert grey.sum() >= 5


def test_draw_overlay_marks_the_robot_and_leaves_background(robot: ObjectModel) -> None:
    rgb, _, T = render_frames(robot, orbit(1))[0]
    spec = load_guidance(GUIDANCE)
    img = draw_overlay(rgb, spec, robot, T, INTR.K, step=1, quality="tracked", scale=2)
    assert img.shape == (2 * INTR.height, 2 * INTR.width, 3) and img.dtype == np.uint8
    lost = draw_overlay(rgb, spec, robot, None, INTR.K, step=1, quality="lost", scale=2)
    # Drawing changed pixels on the robot; the lost frame only got the banner and status.
    diff = np.abs(img.astype(int) - lost.astype(int)).sum(axis=2) > 0
    sil = render_object_depth(robot.vertices, robot.faces, T, INTR.K, INTR.width, INTR.height) > 0
    mask = cv2.resize(sil.astype(np.uint8), (2 * INTR.width, 2 * INTR.height), interpolation=cv2.INTER_NEAREST) > 0
    assert diff[mask].mean() > 0.9  # silhouette tint
    far = cv2.dilate(mask.astype(np.uint8), np.ones((61, 61), np.uint8)) == 0
    far[:40] = False  # banner and status text
    assert diff[far].mean() < 0.02
    crop = draw_overlay(rgb, spec, robot, T, INTR.K, step=0, scale=3.0, crop=(40, 30, 120, 102))
    assert crop.shape == (216, 240, 3)


def test_session_rejects_bad_step(robot: ObjectModel) -> None:
    from selfpose.errors import InputError

    s = OverlaySession(robot, load_guidance(GUIDANCE), None)
    rgb, depth, _ = render_frames(robot, orbit(1))[0]
    with pytest.raises(InputError, match="step 9"):
        s.process(rgb, depth, INTR.K, step=9)


def _write_scene(scene: Path, frames, cams) -> None:
    for fid, (rgb, depth, _) in enumerate(frames):
        write_rgb(scene, fid, rgb)
        write_depth(scene, fid, depth, 0.0001)
    write_scene_camera(scene, {i: FrameCamera(INTR.K, 0.0001, c) for i, c in enumerate(cams)})
    write_scene_gt(scene / "scene_gt.json", {i: [GtInstance(1, f[2])] for i, f in enumerate(frames)})


def test_overlay_cli_writes_parquet_mp4_png(tmp_path: Path, robot: ObjectModel) -> None:
    from selfpose.cli.app import app

    cams = orbit(5)
    frames = render_frames(robot, cams, seed=4)
    scene = tmp_path / "stage_x"
    _write_scene(scene, frames, cams)
    out = tmp_path / "out"
    res = CliRunner().invoke(
        app, ["overlay", str(scene), "--models", str(MODELS), "--guidance", str(GUIDANCE), "--out", str(out),
              "--step", "2", "--fps", "5", "--sheet", str(tmp_path / "sheet.png")],
    )
    assert res.exit_code == 0, res.output
    cap = cv2.VideoCapture(str(out / "overlay.mp4"))
    n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    ok, first = cap.read()
    cap.release()
    assert ok and n == 5 and first.shape == (2 * INTR.height, 2 * INTR.width, 3)
    sheet = cv2.imread(str(out / "contact_sheet.png"))
    assert sheet is not None and sheet.shape[1] == 4 * 480
    assert (tmp_path / "sheet.png").is_file()
    summary = json.loads((out / "summary.json").read_text())
    table = pq.read_table(summary["poses_table"]).to_pylist()
    assert [r["quality"] for r in table] == ["redetected"] + ["tracked"] * 4
    assert all(r["step"] == 1 for r in table) and all(r["T_cam_obj"] is not None for r in table)
    assert summary["guidance_px_error_median"] < 1.0


def test_overlay_cli_bad_guidance_is_exit_2(tmp_path: Path) -> None:
    bad = tmp_path / "g.yaml"
    bad.write_text("obj_id: 1\nparts: {tyre: {label: t, anchor: [0, 0]}}\n")
    import subprocess
    import sys

    p = subprocess.run(
        [sys.executable, "-c", "from selfpose.cli.app import main; main()", "overlay", str(tmp_path), "--models",
         str(MODELS), "--guidance", str(bad), "--out", str(tmp_path / "o")],
        capture_output=True, text=True,
    )
    assert p.returncode == 2
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1, p.stderr  # one line naming the file and the key
    assert "parts.tyre.anchor" in lines[0] and str(bad) in lines[0]
    assert not (tmp_path / "o").exists()  # refused before anything was written
