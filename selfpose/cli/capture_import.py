"""``selfpose import`` (docs/architecture.md §5): a capture in the layout a sensor or a data set ships
becomes a BOP scene."""

from __future__ import annotations

from pathlib import Path

import typer

from selfpose.cli.app import app
from selfpose.errors import InputError

_FORMATS = "auto|7scenes|tum|realsense-bag|azure-mkv|folder"


@app.command(name="import")
def import_capture(
    src: Path = typer.Argument(..., help="the capture: a folder (7-Scenes, TUM RGB-D, images) or a .bag / .mkv file"),
    out: Path = typer.Option(..., "--out", help="new BOP scene folder (must not exist, or be empty)"),
    fmt: str = typer.Option("auto", "--format", help=f"{_FORMATS}; auto: .bag, .mkv by suffix, folders by their files"),
    stride: int = typer.Option(1, "--stride", help="read every N-th source frame"),
    max_frames: int | None = typer.Option(None, "--max-frames", help="write at most N frames"),
    k: str | None = typer.Option(None, "--K", help="depth camera intrinsics fx,fy,cx,cy (pixels); overrides the format's"),
    intrinsics: Path | None = typer.Option(
        None, "--intrinsics",
        help="intrinsics file: 'fx fy cx cy' or a 3x3 K as text, or JSON (cam_K, fx/fy/cx/cy, Open3D intrinsic_matrix)"),
    depth_scale_mm: float | None = typer.Option(
        None, "--depth-scale-mm", help="millimetres per depth unit (TUM default 0.2, folder default 1)"),
    depth_to_color: Path | None = typer.Option(
        None, "--depth-to-color",
        help="4x4 extrinsic T_color_depth (metres, depth-camera points to colour-camera points) as text or JSON: "
             "colour is reprojected into the depth camera (needs --color-K or --color-intrinsics)"),
    color_k: str | None = typer.Option(None, "--color-K", help="colour camera intrinsics fx,fy,cx,cy, with --depth-to-color"),
    color_intrinsics: Path | None = typer.Option(None, "--color-intrinsics", help="colour camera intrinsics file"),
    tolerance_ms: float = typer.Option(20.0, "--tolerance-ms", help="TUM: largest colour/depth/pose time difference"),
    rgb_format: str = typer.Option("png", "--rgb-format", help="png (lossless) | jpg (copies JPEG sources as they are)"),
) -> None:
    """Import a capture as a BOP scene: rgb/, depth/ (uint16), scene_camera.json (cam_K, depth_scale in mm per unit, cam_R_w2c/cam_t_w2c in mm where the format has device poses) and import_report.json.

    7scenes: frame-*.color.jpg, .depth.png, .pose.txt and camera-intrinsics.txt; the poses become device poses.

    tum: rgb.txt, depth.txt and optional groundtruth.txt, paired by nearest timestamp within --tolerance-ms. TUM files carry no intrinsics: give --K or --intrinsics, or put 'fx fy cx cy' in camera.txt beside rgb.txt.

    realsense-bag: a ROS 1 .bag from librealsense (< 2.58); intrinsics and depth scale come from the bag, depth aligned to colour.

    azure-mkv: a k4arecorder .mkv; needs the Azure Kinect SDK's libk4arecord.so.

    folder: rgb/ (or color/) and depth/ images paired by name, with --K or --intrinsics (or camera.txt) and --depth-scale-mm.

    Colour and depth of different sizes need --depth-to-color and the colour intrinsics, else the import stops. Unusable frames are skipped and listed in the report. The scene is built in a temporary folder and renamed to OUT at the end: a failed import leaves nothing at OUT."""
    from selfpose.capture.calib import (
        parse_k_option,
        read_extrinsic_file,
        read_intrinsics_file,
        user_k,
    )
    from selfpose.capture.formats import open_capture
    from selfpose.capture.writer import Registration, check_out_dir, report_lines, write_scene

    if depth_scale_mm is not None and not depth_scale_mm > 0:
        raise InputError("--depth-scale-mm", f"must be > 0, got {depth_scale_mm}")
    if not tolerance_ms > 0:
        raise InputError("--tolerance-ms", f"must be > 0, got {tolerance_ms}")
    check_out_dir(out)
    registration = None
    if depth_to_color is not None:
        if (color_k is None) == (color_intrinsics is None):
            raise InputError("--depth-to-color", "needs the colour camera's intrinsics: give --color-K or --color-intrinsics")
        K_color = parse_k_option(color_k, "--color-K") if color_k else read_intrinsics_file(color_intrinsics)
        registration = Registration(K_color=K_color, T_color_depth=read_extrinsic_file(depth_to_color))
    elif color_k is not None or color_intrinsics is not None:
        raise InputError("--color-K", "colour intrinsics are only used with --depth-to-color")
    capture = open_capture(src, fmt, user_k(k, intrinsics),
                           depth_scale_m=depth_scale_mm / 1000.0 if depth_scale_mm is not None else None,
                           tolerance_s=tolerance_ms / 1000.0)
    report = write_scene(capture, out, stride=stride, max_frames=max_frames, registration=registration,
                         rgb_format=rgb_format)
    for line in report_lines(report, out):
        typer.echo(line)
