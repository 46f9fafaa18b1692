"""SE(3) helpers in the ``T_a_b`` convention (docs/architecture.md §2).

``T_a_b`` is a (4, 4) float64 homogeneous transform that maps points of frame
b into frame a: ``x_a = T_a_b @ x_b``. Rotations are (3, 3) float64, unit
quaternions are (4,) ``[w, x, y, z]``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

F64 = NDArray[np.float64]


def make_transform(R: ArrayLike, t: ArrayLike) -> F64:
    """Build a (4, 4) float64 transform from a (3, 3) rotation and a (3,) translation."""
    T = np.eye(4, dtype=np.float64)
    T[:3, :3] = np.asarray(R, dtype=np.float64)
    T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def invert_transform(T: ArrayLike) -> F64:
    """Inverse of a rigid (4, 4) transform: ``T_b_a`` from ``T_a_b``, without a general inverse."""
    T = np.asarray(T, dtype=np.float64)
    R = T[:3, :3]
    t = T[:3, 3]
    return make_transform(R.T, -R.T @ t)


def nearest_rotation(M: ArrayLike) -> F64:
    """The rotation nearest to a (3, 3) matrix in the Frobenius norm (the polar factor, by SVD),
    for rotations stored with rounding or scale, e.g. 7-Scenes' reference poses (singular
    values 0.9998-0.9999). Returns (3, 3) float64 with det +1.

    Raises:
        ValueError: when ``M`` is not (3, 3) or not finite.
    """
    M = np.asarray(M, dtype=np.float64)
    if M.shape != (3, 3) or not np.all(np.isfinite(M)):
        raise ValueError(f"expected a finite (3, 3) matrix, got shape {M.shape}")
    U, _, Vt = np.linalg.svd(M)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def transform_points(T: ArrayLike, points: ArrayLike) -> F64:
    """Apply ``T_a_b`` (4, 4) to (N, 3) points of frame b; returns (N, 3) float64 in frame a."""
    T = np.asarray(T, dtype=np.float64)
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    return p @ T[:3, :3].T + T[:3, 3]


def fit_rigid_transforms(P: ArrayLike, Q: ArrayLike) -> F64:
    """Batched least-squares rigid fit (Kabsch): the ``T`` with ``Q ~ R P + t`` for each batch.

    Args:
        P: (B, k, 3) points, k >= 3, in frame b.
        Q: (B, k, 3) corresponding points in frame a.

    Returns:
        (B, 4, 4) float64 ``T_a_b``, proper rotations (det +1).

    Raises:
        ValueError: when the shapes differ or are not (B, k, 3).
    """
    P = np.asarray(P, dtype=np.float64)
    Q = np.asarray(Q, dtype=np.float64)
    if P.shape != Q.shape or P.ndim != 3 or P.shape[2] != 3:
        raise ValueError(f"P and Q must both be (B, k, 3), got {P.shape} and {Q.shape}")
    mp, mq = P.mean(1, keepdims=True), Q.mean(1, keepdims=True)
    H = np.swapaxes(P - mp, 1, 2) @ (Q - mq)
    U, _, Vt = np.linalg.svd(H)
    V = np.swapaxes(Vt, 1, 2)
    V[:, :, 2] *= np.sign(np.linalg.det(V @ np.swapaxes(U, 1, 2)))[:, None]  # a proper rotation
    R = V @ np.swapaxes(U, 1, 2)
    T = np.zeros((len(P), 4, 4))
    T[:, :3, :3] = R
    T[:, :3, 3] = mq[:, 0] - (R @ mp[:, 0, :, None])[:, :, 0]
    T[:, 3, 3] = 1
    return T


def axis_angle_to_matrix(axis_angle: ArrayLike) -> F64:
    """Rodrigues: a (3,) rotation vector (radians) to a (3, 3) rotation matrix."""
    r = np.asarray(axis_angle, dtype=np.float64).reshape(3)
    theta = float(np.linalg.norm(r))
    if theta < 1e-12:
        return np.eye(3)
    k = r / theta
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(theta) * Kx + (1 - np.cos(theta)) * (Kx @ Kx)


def matrix_to_axis_angle(R: ArrayLike) -> F64:
    """Inverse of :func:`axis_angle_to_matrix`: (3, 3) rotation to a (3,) rotation vector."""
    R = np.asarray(R, dtype=np.float64)
    q = matrix_to_quaternion(R)
    w = np.clip(q[0], -1.0, 1.0)
    s = np.linalg.norm(q[1:])
    if s < 1e-12:
        return np.zeros(3)
    angle = 2.0 * np.arctan2(s, w)
    return q[1:] / s * angle


def rotation_angle(R_a: ArrayLike, R_b: ArrayLike) -> float:
    """Geodesic angle in radians between two (3, 3) rotations, in [0, pi]."""
    R = np.asarray(R_a, dtype=np.float64).T @ np.asarray(R_b, dtype=np.float64)
    c = (np.trace(R) - 1.0) / 2.0
    return float(np.arccos(np.clip(c, -1.0, 1.0)))


def quaternion_to_matrix(q: ArrayLike) -> F64:
    """Unit quaternion (4,) ``[w, x, y, z]`` (normalised here) to a (3, 3) rotation."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quaternion(R: ArrayLike) -> F64:
    """(3, 3) rotation to a unit quaternion (4,) ``[w, x, y, z]`` with w >= 0."""
    R = np.asarray(R, dtype=np.float64)
    m = R
    tr = np.trace(m)
    if tr > 0:
        s = np.sqrt(tr + 1.0) * 2
        q = np.array([0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s])
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        q = np.array([(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s])
    elif m[1, 1] > m[2, 2]:
        s = np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        q = np.array([(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s])
    else:
        s = np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        q = np.array([(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s])
    q = q / np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def average_rotations(rotations: ArrayLike, weights: ArrayLike | None = None) -> F64:
    """Chordal L2 mean of (M, 3, 3) rotations (optionally weighted (M,)); returns (3, 3).

    The weighted sum of matrices projected back onto SO(3) by SVD.
    """
    Rs = np.asarray(rotations, dtype=np.float64).reshape(-1, 3, 3)
    w = np.ones(len(Rs)) if weights is None else np.asarray(weights, dtype=np.float64)
    M = np.einsum("m,mij->ij", w, Rs)
    U, _, Vt = np.linalg.svd(M)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def look_at(eye: ArrayLike, target: ArrayLike, up: ArrayLike = (0.0, 0.0, 1.0)) -> F64:
    """Camera pose ``T_world_cam`` (4, 4) for an OpenCV camera at ``eye`` looking at ``target``.

    OpenCV axes: x right, y down, z forward. ``up`` is the world's up direction (3,).
    """
    eye = np.asarray(eye, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - eye
    z /= np.linalg.norm(z)
    up = np.asarray(up, dtype=np.float64)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(z, np.array([1.0, 0.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return make_transform(np.stack([x, y, z], axis=1), eye)


def random_rotation(rng: np.random.Generator) -> F64:
    """A (3, 3) rotation drawn uniformly from SO(3) (via a uniform unit quaternion)."""
    q = rng.normal(size=4)
    return quaternion_to_matrix(q)


def perturb_pose(
    T: ArrayLike, rng: np.random.Generator, rot_deg: float, trans_m: float
) -> F64:
    """Perturb a pose by a rotation of exactly ``rot_deg`` degrees about a random axis
    (applied in the object frame) and a translation of exactly ``trans_m`` metres in a
    random direction (camera frame). Returns (4, 4) float64."""
    T = np.asarray(T, dtype=np.float64)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    dR = axis_angle_to_matrix(axis * np.deg2rad(rot_deg))
    return make_transform(T[:3, :3] @ dR, T[:3, 3] + direction * trans_m)


def transform_to_list(T: ArrayLike) -> list[float]:
    """Row-major list of 16 floats (the Parquet encoding of a transform, docs/architecture.md §2)."""
    return [float(v) for v in np.asarray(T, dtype=np.float64).reshape(16)]


def transform_from_list(values: ArrayLike) -> F64:
    """Inverse of :func:`transform_to_list`: 16 row-major values to (4, 4) float64."""
    return np.asarray(values, dtype=np.float64).reshape(4, 4)
