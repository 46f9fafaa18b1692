"""Copies of the real 7-Scenes kitchen frames (../shared/data) in the layouts other
capture formats ship, built by the tests that read them (tests/test_io_capture_import.py,
tests/test_sim_composite.py)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from conftest import SHARED_DATA

from selfpose.geometry import matrix_to_quaternion

RAW = SHARED_DATA / "7scenes_kitchen_raw_500_999"


def pose_file(n: int) -> np.ndarray:
    """(4, 4) camera-to-world pose of kitchen frame ``n`` as the data set gives it."""
    return np.loadtxt(RAW / f"frame-{n:06d}.pose.txt")


def orthonormal(R: np.ndarray) -> np.ndarray:
    """The rotation (3, 3) nearest to ``R`` (SVD)."""
    U, _, Vt = np.linalg.svd(R)
    return U @ Vt


def make_tum_copy(dst: Path, nums: list[int], seed: int = 0) -> dict[int, float]:
    """A TUM-layout folder of 7-Scenes frames: colour PNGs, depth in 1/5000 m, colour times
    jittered by up to 3 ms around 30 Hz, depth times by up to 10 ms around colour, ground
    truth sampled at the depth times (quaternions of the orthonormalised rotations), plus
    one colour image with no depth and one depth image with no colour. Returns the depth
    time of each frame."""
    rng = np.random.default_rng(seed)
    (dst / "rgb").mkdir(parents=True)
    (dst / "depth").mkdir()
    rgb_lines, depth_lines, gt_lines, t_depth = ["# colour images"], ["# depth images"], ["# timestamp tx ty tz qx qy qz qw"], {}
    for i, n in enumerate(nums):
        t_rgb = 1305031100.0 + i / 30.0 + rng.uniform(-0.003, 0.003)
        t_d = t_rgb + rng.uniform(-0.010, 0.010)
        t_depth[n] = t_d
        cv2.imwrite(str(dst / "rgb" / f"{t_rgb:.6f}.png"), cv2.imread(str(RAW / f"frame-{n:06d}.color.jpg")))
        mm = cv2.imread(str(RAW / f"frame-{n:06d}.depth.png"), cv2.IMREAD_UNCHANGED).astype(np.uint32)
        cv2.imwrite(str(dst / "depth" / f"{t_d:.6f}.png"), (mm * 5).astype(np.uint16))
        rgb_lines.append(f"{t_rgb:.6f} rgb/{t_rgb:.6f}.png")
        depth_lines.append(f"{t_d:.6f} depth/{t_d:.6f}.png")
        T = pose_file(n)
        w, x, y, z = matrix_to_quaternion(orthonormal(T[:3, :3]))
        gt_lines.append(f"{t_d:.6f} {T[0, 3]:.9f} {T[1, 3]:.9f} {T[2, 3]:.9f} {x:.12f} {y:.12f} {z:.12f} {w:.12f}")
    t_end = 1305031100.0 + len(nums) / 30.0 + 1.0
    rgb_lines.append(f"{t_end:.6f} rgb/lonely.png")  # no depth within 20 ms
    depth_lines.append(f"{t_end + 1:.6f} depth/lonely.png")  # no colour within 20 ms
    # written with 6 decimals, read back as written: the times the importer sees
    t_depth = {n: float(f"{t:.6f}") for n, t in t_depth.items()}
    (dst / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (dst / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    (dst / "groundtruth.txt").write_text("\n".join(gt_lines) + "\n")
    return t_depth
