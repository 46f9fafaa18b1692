"""Camera motion between two RGB-D frames from matched ORB keypoints.

Dense RGB-D odometry converges only from a start close to the true motion; a head turn of
several degrees per frame, a dropped frame or a jerk puts the constant-velocity start out
of its reach, and its own overlap does not tell (it can settle 0.4 m off at 0.7 overlap).
Keypoints are global: ORB corners (OpenCV) lifted to 3D with the frame's depth, matched
by mutual nearest Hamming distance, and a seeded 3-point RANSAC over the 3D-3D matches
gives the motion and the matches it explains. The slam module starts odometry from it and
checks odometry's result against those matches (:func:`feature_agreement`).

Deterministic: ORB and the matcher are, and the RANSAC draws from a fixed seed.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from selfpose.geometry import fit_rigid_transforms

ORB_DESCRIPTOR_BYTES = 32


@dataclass(frozen=True)
class Keypoints3D:
    """Keypoints of one frame with valid depth: ``points`` (N, 3) float64, metres, camera
    frame; ``descriptors`` (N, 32) uint8 ORB descriptors, row for row."""

    points: NDArray[np.float64]
    descriptors: NDArray[np.uint8]


@dataclass(frozen=True)
class FeatureMotion:
    """The motion ``T_b_a`` ((4, 4) float64) of frame a's points into frame b, and the
    matched keypoints it explains: ``inliers_a`` (M, 3) in frame a, ``inliers_b`` (M, 3) in
    frame b, within ``tolerance_m`` of each other after the motion."""

    T_b_a: NDArray[np.float64]
    inliers_a: NDArray[np.float64]
    inliers_b: NDArray[np.float64]
    tolerance_m: float


def frame_keypoints(rgb: NDArray[np.uint8], depth_m: NDArray[np.float32], K: NDArray[np.float64],
                    n_features: int, max_depth_m: float) -> Keypoints3D:
    """ORB keypoints of ``rgb`` (H, W, 3) uint8 lifted to 3D with ``depth_m`` (H, W) metres
    (0 invalid) through the (3, 3) intrinsics ``K``; keypoints without valid depth up to
    ``max_depth_m`` at their pixel are dropped.

    Raises:
        ValueError: when ``rgb`` and ``depth_m`` differ in size or ``n_features`` < 1.
    """
    if rgb.shape[:2] != depth_m.shape:
        raise ValueError(f"rgb {rgb.shape[:2]} and depth {depth_m.shape} must have the same size")
    if n_features < 1:
        raise ValueError(f"n_features must be at least 1, got {n_features}")
    grey = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY)
    kps, des = cv2.ORB_create(nfeatures=n_features).detectAndCompute(grey, None)
    if des is None or not kps:
        return Keypoints3D(np.zeros((0, 3)), np.zeros((0, ORB_DESCRIPTOR_BYTES), np.uint8))
    uv = np.array([k.pt for k in kps], dtype=np.float64)
    col = np.clip(np.round(uv[:, 0]).astype(int), 0, depth_m.shape[1] - 1)
    row = np.clip(np.round(uv[:, 1]).astype(int), 0, depth_m.shape[0] - 1)
    z = depth_m[row, col].astype(np.float64)
    ok = (z > 0) & (z <= max_depth_m)
    x = (uv[ok, 0] - K[0, 2]) * z[ok] / K[0, 0]
    y = (uv[ok, 1] - K[1, 2]) * z[ok] / K[1, 1]
    return Keypoints3D(np.stack([x, y, z[ok]], axis=1), np.ascontiguousarray(des[ok]))


def match_keypoints(a: Keypoints3D, b: Keypoints3D) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Mutual nearest neighbours in Hamming distance: ((M, 3) points of a, (M, 3) points of
    b), row for row."""
    if len(a.points) == 0 or len(b.points) == 0:
        return np.zeros((0, 3)), np.zeros((0, 3))
    matches = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True).match(a.descriptors, b.descriptors)
    ia = np.array([m.queryIdx for m in matches], dtype=int)
    ib = np.array([m.trainIdx for m in matches], dtype=int)
    return a.points[ia], b.points[ib]


def feature_motion(a: Keypoints3D, b: Keypoints3D, tolerance_m: float, min_inliers: int,
                   hypotheses: int = 256, seed: int = 0) -> FeatureMotion | None:
    """The motion of frame a into frame b that the most matched keypoints agree with.

    Args:
        a, b: the two frames' keypoints.
        tolerance_m: metres; a match is explained when its two points are this close
            after the motion.
        min_inliers: fewer explained matches: no motion (None).
        hypotheses: 3-match samples drawn (from ``seed``).

    Returns:
        The motion refitted on its inliers (twice), or None.
    """
    P, Q = match_keypoints(a, b)
    if len(P) < max(3, min_inliers):
        return None
    idx = np.random.default_rng(seed).integers(0, len(P), size=(hypotheses, 3))
    T = fit_rigid_transforms(P[idx], Q[idx])
    moved = P @ np.swapaxes(T[:, :3, :3], 1, 2) + T[:, None, :3, 3]  # (hypotheses, M, 3)
    inlier = np.einsum("bmi,bmi->bm", moved - Q, moved - Q) < tolerance_m**2
    keep = inlier[int(np.argmax(inlier.sum(1)))]
    for _ in range(2):  # refit on the inliers, then take the inliers of the refit
        if keep.sum() < 3:
            return None
        T_b_a = fit_rigid_transforms(P[keep][None], Q[keep][None])[0]
        keep = explained(P, Q, T_b_a, tolerance_m)
    if keep.sum() < min_inliers:
        return None
    return FeatureMotion(T_b_a, P[keep], Q[keep], tolerance_m)


def feature_agreement(motion: FeatureMotion, T_b_a: NDArray[np.float64]) -> float:
    """Share of ``motion``'s inlier matches that the (4, 4) motion ``T_b_a`` also brings
    within the motion's tolerance: 1 for the motion itself, near 0 for a motion that
    misses the matched structure."""
    return float(np.mean(explained(motion.inliers_a, motion.inliers_b, T_b_a, motion.tolerance_m)))


def explained(P: NDArray[np.float64], Q: NDArray[np.float64], T_b_a: NDArray[np.float64],
              tolerance_m: float) -> NDArray[np.bool_]:
    """(M,) bool: the matches (P (M, 3) in frame a, Q (M, 3) in frame b) that the (4, 4)
    motion ``T_b_a`` brings within ``tolerance_m`` metres of each other."""
    return np.linalg.norm(P @ T_b_a[:3, :3].T + T_b_a[:3, 3] - Q, axis=1) < tolerance_m
