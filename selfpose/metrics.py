"""Pose, box, mask and trajectory metrics (fixed definitions, docs/architecture.md §6).

One metric per function, bop_toolkit style. Poses are (4, 4) float64 ``T_cam_obj``;
model points are (N, 3) metres in the object frame; distances are metres.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from selfpose.geometry import invert_transform, nearest_rotation, rotation_angle, transform_points

AUC_MAX_DISTANCE_M = 0.1
ACCURACY_THRESHOLD_M = 0.02
# an object instance is an evaluation target when at least this share of its projected
# model is visible (BOP's visib_fract >= 0.1)
MIN_TARGET_VISIB_FRACT = 0.1


def add(T_est: ArrayLike, T_gt: ArrayLike, model_points: ArrayLike) -> float:
    """ADD: mean over model points x of ``|T_est x - T_gt x|`` (metres)."""
    p_est = transform_points(T_est, model_points)
    p_gt = transform_points(T_gt, model_points)
    return float(np.linalg.norm(p_est - p_gt, axis=1).mean())


def adds(T_est: ArrayLike, T_gt: ArrayLike, model_points: ArrayLike) -> float:
    """ADD-S: mean over x of the distance from ``T_gt x`` to the nearest ``T_est y`` (metres).

    For symmetric objects; always <= ADD.
    """
    p_est = transform_points(T_est, model_points)
    p_gt = transform_points(T_gt, model_points)
    dist, _ = cKDTree(p_est).query(p_gt, k=1)
    return float(np.mean(dist))


def pose_error(
    T_est: ArrayLike, T_gt: ArrayLike, model_points: ArrayLike, symmetric: bool = False
) -> float:
    """ADD-S for symmetric objects, else ADD (metres)."""
    return adds(T_est, T_gt, model_points) if symmetric else add(T_est, T_gt, model_points)


def rotation_error_deg(T_est: ArrayLike, T_gt: ArrayLike) -> float:
    """Geodesic rotation error in degrees."""
    return float(np.rad2deg(rotation_angle(np.asarray(T_est)[:3, :3], np.asarray(T_gt)[:3, :3])))


def translation_error(T_est: ArrayLike, T_gt: ArrayLike) -> float:
    """Euclidean translation error in metres."""
    return float(np.linalg.norm(np.asarray(T_est)[:3, 3] - np.asarray(T_gt)[:3, 3]))


def accuracy_below(errors: ArrayLike, threshold_m: float = ACCURACY_THRESHOLD_M) -> float:
    """Share (0-1) of instances with error < ``threshold_m``; NaN/inf (missed) count as failures."""
    e = np.asarray(errors, dtype=np.float64)
    if e.size == 0:
        return 0.0
    return float(np.mean(np.nan_to_num(e, nan=np.inf) < threshold_m))


def vocap_auc(errors: ArrayLike, max_distance_m: float = AUC_MAX_DISTANCE_M) -> float:
    """AUC of the accuracy-threshold curve on [0, max] (YCB-Video toolbox VOCap), 0-100.

    Errors above ``max_distance_m`` and missed instances (NaN/inf) count as infinite.
    As in the toolbox: sort, acc_i = i/n, area under the step curve divided by max, x100.
    """
    d = np.nan_to_num(np.asarray(errors, dtype=np.float64), nan=np.inf)
    n = d.size
    if n == 0:
        return 0.0
    d = np.where(d > max_distance_m, np.inf, d)
    d = np.sort(d)
    acc = np.arange(1, n + 1, dtype=np.float64) / n
    finite = np.isfinite(d)
    if not finite.any():
        return 0.0
    rec, prec = d[finite], acc[finite]
    mrec = np.concatenate([[0.0], rec, [max_distance_m]])
    mpre = np.concatenate([[0.0], prec, [prec[-1]]])
    mpre = np.maximum.accumulate(mpre)
    i = np.nonzero(mrec[1:] != mrec[:-1])[0] + 1
    area = np.sum((mrec[i] - mrec[i - 1]) * mpre[i])
    return float(area / max_distance_m * 100.0)


def accuracy_threshold_curve(
    errors: ArrayLike, max_distance_m: float = AUC_MAX_DISTANCE_M, n_points: int = 101
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Thresholds (n_points,) in metres on [0, max] and the accuracy (0-1) at each (paper Fig. 6)."""
    d = np.nan_to_num(np.asarray(errors, dtype=np.float64), nan=np.inf)
    thresholds = np.linspace(0.0, max_distance_m, n_points)
    if d.size == 0:
        return thresholds, np.zeros_like(thresholds)
    acc = (d[None, :] <= thresholds[:, None]).mean(axis=1)
    return thresholds, acc


def box_iou(box_a: ArrayLike, box_b: ArrayLike) -> float:
    """IoU of two boxes given as BOP ``[x, y, w, h]`` (pixels); 0 if either is empty."""
    xa, ya, wa, ha = (float(v) for v in box_a)
    xb, yb, wb, hb = (float(v) for v in box_b)
    if wa <= 0 or ha <= 0 or wb <= 0 or hb <= 0:
        return 0.0
    iw = max(0.0, min(xa + wa, xb + wb) - max(xa, xb))
    ih = max(0.0, min(ya + ha, yb + hb) - max(ya, yb))
    inter = iw * ih
    return inter / (wa * ha + wb * hb - inter)


def mask_iou(mask_a: ArrayLike, mask_b: ArrayLike) -> float:
    """IoU of two (H, W) boolean masks; 1 if both are empty."""
    a = np.asarray(mask_a, dtype=bool)
    b = np.asarray(mask_b, dtype=bool)
    union = np.logical_or(a, b).sum()
    if union == 0:
        return 1.0
    return float(np.logical_and(a, b).sum() / union)


def label_similarity(
    poses_a: ArrayLike, poses_b: ArrayLike, model_points: ArrayLike, symmetric: bool = False
) -> float:
    """AUC (0-100) of ADD(-S) between two label sets of (M, 4, 4) poses, matched by index.

    A NaN pose in ``poses_a`` (a missing label) counts as a miss.
    """
    A = np.asarray(poses_a, dtype=np.float64)
    B = np.asarray(poses_b, dtype=np.float64)
    errs = [
        np.inf if not np.all(np.isfinite(a)) else pose_error(a, b, model_points, symmetric)
        for a, b in zip(A, B, strict=True)
    ]
    return vocap_auc(errs)


def align_trajectories(positions_est: ArrayLike, positions_ref: ArrayLike) -> NDArray[np.float64]:
    """Rigid (rotation + translation, no scale) Umeyama alignment of (M, 3) estimated positions
    onto reference positions. Returns ``T_ref_est`` (4, 4)."""
    P = np.asarray(positions_est, dtype=np.float64)
    Q = np.asarray(positions_ref, dtype=np.float64)
    mp, mq = P.mean(0), Q.mean(0)
    H = (P - mp).T @ (Q - mq)
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = mq - R @ mp
    return T


def ate_rmse(T_world_cam_est: ArrayLike, T_world_cam_ref: ArrayLike) -> float:
    """Absolute trajectory error: RMSE (metres) of camera positions after rigid alignment.

    Inputs are (M, 4, 4) camera poses of the same frames, in any two world frames.
    """
    E = np.asarray(T_world_cam_est, dtype=np.float64)
    G = np.asarray(T_world_cam_ref, dtype=np.float64)
    if len(E) < 2:
        return 0.0
    T = align_trajectories(E[:, :3, 3], G[:, :3, 3])
    aligned = transform_points(T, E[:, :3, 3])
    return float(np.sqrt(np.mean(np.sum((aligned - G[:, :3, 3]) ** 2, axis=1))))


def rigid_poses(T: ArrayLike) -> NDArray[np.float64]:
    """(M, 4, 4) float64 copies of camera poses with each rotation replaced by its nearest
    rotation (:func:`selfpose.geometry.nearest_rotation`); translations as given."""
    out = np.array(T, dtype=np.float64).reshape(-1, 4, 4)
    for P in out:
        P[:3, :3] = nearest_rotation(P[:3, :3])
    return out


def rpe(
    T_world_cam_est: ArrayLike, T_world_cam_ref: ArrayLike, delta: int = 1
) -> tuple[float, float]:
    """Relative pose error over frame pairs (i, i + delta): (translation RMSE in metres,
    mean rotation error in degrees). Independent of the world frames. Each pose's rotation is
    taken as its nearest rotation (:func:`selfpose.geometry.nearest_rotation`): a stored rotation
    scaled by 1 - 1e-4 would otherwise read as a rotation error of about 1.4 deg per pair."""
    E = rigid_poses(T_world_cam_est)
    G = rigid_poses(T_world_cam_ref)
    if len(E) <= delta:
        return 0.0, 0.0
    t_err, r_err = [], []
    for i in range(len(E) - delta):
        dE = invert_transform(E[i]) @ E[i + delta]
        dG = invert_transform(G[i]) @ G[i + delta]
        err = invert_transform(dG) @ dE
        t_err.append(np.linalg.norm(err[:3, 3]))
        r_err.append(np.rad2deg(rotation_angle(np.eye(3), err[:3, :3])))
    return float(np.sqrt(np.mean(np.square(t_err)))), float(np.mean(r_err))
