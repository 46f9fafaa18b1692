"""Symmetry-aware pose distances (docs/architecture.md §8).

A symmetry ``S`` of an object is a rigid (4, 4) transform of its own frame that maps the
object's appearance onto itself: the poses ``T`` and ``T @ S`` look the same, so a view may
converge to either. BOP lists them in ``models_info.json`` as ``symmetries_discrete`` (4x4,
translation in mm) and ``symmetries_continuous`` (an ``axis`` and an ``offset`` point on it,
mm); :func:`selfpose.io.models.load_model` converts both to metres, and everything here is
metres, radians inside, degrees in the names that say so.

The group used here is ``{Sc(theta) @ D}``: ``D`` runs over the finite part (identity first,
closed under composition) and ``Sc(theta)`` over rotations by any angle about the continuous
axis, when there is one. The continuous part is handled exactly (the best angle in closed
form), not on a grid; :func:`symmetry_transforms` gives the discretised set where a finite
list is wanted.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from selfpose.geometry import axis_angle_to_matrix, transform_points

F64 = NDArray[np.float64]

MAX_DISCRETE = 512
"""More distinct discrete symmetries than this: not a finite group (a bad models_info entry)."""
_ROT_TOL = 1e-3  # orthonormality and group-closure tolerance on rotation entries
_TRANS_TOL_M = 1e-3  # closure and axis tolerance on translations, metres


@dataclass(frozen=True)
class Symmetries:
    """An object's symmetry group in its own frame (metres).

    ``discrete``: (K, 4, 4) float64, the finite part, ``discrete[0]`` the identity, closed
    under composition. ``axis``: (3,) unit vector of the continuous symmetry (object frame)
    or None. ``offset``: (3,) metres, a point on that axis (zeros without one)."""

    discrete: F64
    axis: F64 | None
    offset: F64

    @property
    def trivial(self) -> bool:
        """True when the identity is the only symmetry (every distance is the plain one)."""
        return self.axis is None and len(self.discrete) == 1

    @property
    def fixed_point(self) -> F64:
        """(3,) metres, object frame: a point that every symmetry leaves where it is (the
        discrete group's mean image of the axis point, or of the origin without an axis).
        Positions compared across symmetric views are this point's, not the origin's."""
        return np.mean(self.discrete[:, :3, :3] @ self.offset + self.discrete[:, :3, 3], axis=0)


NO_SYMMETRY = Symmetries(np.eye(4)[None], None, np.zeros(3))


def _rigid(S: ArrayLike, what: str) -> F64:
    """(4, 4) float64 from a 4x4 or 16-value rigid transform; ValueError when it is not one."""
    T = np.asarray(S, dtype=np.float64)
    if T.size != 16 or not np.all(np.isfinite(T)):
        raise ValueError(f"{what}: expected 16 finite values (a 4x4 transform), got shape {T.shape}")
    T = T.reshape(4, 4)
    R = T[:3, :3]
    if (np.abs(R.T @ R - np.eye(3)).max() > _ROT_TOL or np.linalg.det(R) < 0
            or np.abs(T[3] - [0, 0, 0, 1]).max() > 1e-9):
        raise ValueError(f"{what}: not a rigid transform (rotation not orthonormal with det +1, "
                         "or last row not [0, 0, 0, 1])")
    return T


def _close_group(generators: list[F64]) -> F64:
    """(K, 4, 4) closure under composition of the identity and ``generators`` (breadth
    first: every element times every generator); ValueError beyond :data:`MAX_DISCRETE`."""
    group = [np.eye(4)]

    def known(T: F64) -> bool:
        G = np.asarray(group)
        return bool(np.any((np.abs(G[:, :3, :3] - T[:3, :3]).max(axis=(1, 2)) < _ROT_TOL)
                           & (np.abs(G[:, :3, 3] - T[:3, 3]).max(axis=1) < _TRANS_TOL_M)))

    k = 0
    while k < len(group):
        for g in generators:
            C = group[k] @ g
            if not known(C):
                group.append(C)
                if len(group) > MAX_DISCRETE:
                    raise ValueError(f"symmetries_discrete generate more than {MAX_DISCRETE} "
                                     "transforms: not a finite symmetry group")
        k += 1
    return np.asarray(group)


def object_symmetries(discrete: Sequence[ArrayLike] = (), continuous: Sequence[Mapping] = ()) -> Symmetries:
    """The :class:`Symmetries` of BOP-style lists, in metres (as
    :class:`~selfpose.io.models.ObjectModel` holds them): ``discrete`` 4x4 (or 16 row-major
    values) rigid transforms, ``continuous`` dicts ``{"axis": (3,), "offset": (3,) m}``.

    ValueError: a discrete entry that is not rigid, a non-finite group, an axis of zero
    length, more than one continuous axis (a sphere has no pose), or a discrete symmetry
    that does not map the continuous axis onto itself."""
    elems = [_rigid(S, f"symmetries_discrete[{i}]") for i, S in enumerate(discrete)]
    group = _close_group(elems)
    if len(continuous) > 1:
        raise ValueError(f"{len(continuous)} continuous symmetry axes: at most one is supported")
    if not continuous:
        return Symmetries(group, None, np.zeros(3))
    c = continuous[0]
    try:
        a = np.asarray(c["axis"], dtype=np.float64).reshape(3)
        o = np.asarray(c.get("offset", (0.0, 0.0, 0.0)), dtype=np.float64).reshape(3)
    except (KeyError, TypeError, ValueError, AttributeError):
        raise ValueError("symmetries_continuous[0]: expected {'axis': [3 values], 'offset': [3 values]}") from None
    n = float(np.linalg.norm(a))
    if not (np.isfinite(n) and n > 1e-9 and np.all(np.isfinite(o))):
        raise ValueError("symmetries_continuous[0]: axis must be finite and non-zero, offset finite")
    a = a / n
    for i, D in enumerate(group[1:], 1):
        moved = D[:3, :3] @ o + D[:3, 3] - o
        if abs(abs(D[:3, :3] @ a @ a) - 1) > _ROT_TOL or np.linalg.norm(np.cross(moved, a)) > _TRANS_TOL_M:
            raise ValueError(f"discrete symmetry {i} does not map the continuous axis onto itself")
    return Symmetries(group, a, o)


def model_symmetries(model: object) -> Symmetries:
    """:func:`object_symmetries` of an :class:`~selfpose.io.models.ObjectModel` (its
    ``symmetries_discrete`` / ``symmetries_continuous``, metres)."""
    return object_symmetries(getattr(model, "symmetries_discrete", ()), getattr(model, "symmetries_continuous", ()))


def axis_rotation(axis: F64, offset: F64, theta: float) -> F64:
    """(4, 4) rotation by ``theta`` radians about the line through ``offset`` (3,) m along
    the unit ``axis`` (3,): ``[R, offset - R offset]``."""
    R = axis_angle_to_matrix(np.asarray(axis, dtype=np.float64) * theta)
    S = np.eye(4)
    S[:3, :3] = R
    S[:3, 3] = offset - R @ offset
    return S


def symmetry_transforms(syms: Symmetries, step_deg: float = 3.0) -> F64:
    """(K, 4, 4) float64, every symmetry with the continuous one discretised every
    ``step_deg`` degrees (``Sc(theta) @ D``, identity first). ValueError unless 0 < step_deg <= 180."""
    if not (np.isfinite(step_deg) and 0 < step_deg <= 180):
        raise ValueError(f"step_deg must be in (0, 180], got {step_deg}")
    if syms.axis is None:
        return syms.discrete.copy()
    n = int(np.ceil(360.0 / step_deg))
    conts = [axis_rotation(syms.axis, syms.offset, 2 * np.pi * k / n) for k in range(n)]
    return np.asarray([C @ D for C in conts for D in syms.discrete])


def _as_transforms(T: ArrayLike, what: str) -> F64:
    """(M, 4, 4) float64 from (4, 4) or (M, 4, 4); ValueError on another shape or non-finite values."""
    A = np.asarray(T, dtype=np.float64)
    if A.shape[-2:] != (4, 4) or A.ndim not in (2, 3) or not np.all(np.isfinite(A)):
        raise ValueError(f"{what}: expected finite (4, 4) or (M, 4, 4) transforms, got shape {A.shape}")
    return A.reshape(-1, 4, 4)


def _best_symmetry(R: F64, R_ref: F64, syms: Symmetries) -> tuple[NDArray[np.intp], F64, F64]:
    """For (M, 3, 3) ``R``: per row the discrete index k, continuous angle theta (radians) and
    the residual cos of the angle between ``R @ Sc(theta) R_Dk`` and (3, 3) ``R_ref``, at the
    (k, theta) that maximise it. Closed form over theta: with ``Q = R^T R_ref R_Dk^T``,
    ``tr(Sc(theta)^T Q) = a'Qa + cos(theta) (tr Q - a'Qa) + sin(theta) <[a]x, Q>``."""
    RD = syms.discrete[:, :3, :3]  # (K, 3, 3)
    Q = np.einsum("mji,jl,kpl->mkip", R, R_ref, RD)  # R^T R_ref R_D^T, (M, K, 3, 3)
    trQ = np.einsum("mkii->mk", Q)
    if syms.axis is None:
        theta = np.zeros(trQ.shape)
        tr = trQ
    else:
        a = syms.axis
        ax = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
        aQa = np.einsum("i,mkij,j->mk", a, Q, a)
        A, B = trQ - aQa, np.einsum("ij,mkij->mk", ax, Q)
        theta = np.arctan2(B, A)
        tr = aQa + np.hypot(A, B)
    k = np.argmax(tr, axis=1)
    rows = np.arange(len(R))
    return k, theta[rows, k], np.clip((tr[rows, k] - 1) / 2, -1.0, 1.0)


def canonical_representatives(Ts: ArrayLike, T_ref: ArrayLike, syms: Symmetries) -> tuple[F64, F64]:
    """Each of (M, 4, 4) poses ``Ts`` replaced by its symmetric equivalent ``T @ S`` whose
    rotation is nearest (geodesic) to (4, 4) ``T_ref``; returns ((M, 4, 4) poses, (M,)
    remaining rotation angles in degrees). The frames are the caller's (any ``T_a_obj``);
    translations in metres. Without symmetries the poses come back unchanged."""
    A = _as_transforms(Ts, "Ts")
    ref = _as_transforms(T_ref, "T_ref")
    if len(ref) != 1:
        raise ValueError(f"T_ref: expected one (4, 4) transform, got shape {np.shape(T_ref)}")
    k, theta, cos = _best_symmetry(A[:, :3, :3], ref[0, :3, :3], syms)
    if syms.trivial:
        return A.copy(), np.rad2deg(np.arccos(cos))
    out = np.empty_like(A)
    for m in range(len(A)):
        S = syms.discrete[k[m]]
        if syms.axis is not None:
            S = axis_rotation(syms.axis, syms.offset, float(theta[m])) @ S
        out[m] = A[m] @ S
    return out, np.rad2deg(np.arccos(cos))


def canonical_representative(T: ArrayLike, T_ref: ArrayLike, syms: Symmetries) -> F64:
    """(4, 4): the symmetric equivalent ``T @ S`` of the (4, 4) pose ``T`` whose rotation is
    nearest ``T_ref`` (4, 4, same frames as ``T``). ``T`` itself without symmetries."""
    if np.asarray(T).shape != (4, 4):
        raise ValueError(f"T: expected a (4, 4) transform, got shape {np.shape(T)}")
    return canonical_representatives(T, T_ref, syms)[0][0]


def symmetric_rotation_distance(R_a: ArrayLike, R_b: ArrayLike, syms: Symmetries) -> float:
    """Degrees, in [0, 180]: the smallest geodesic angle between the (3, 3) rotation ``R_a``
    and ``R_b @ R_S`` over the symmetries ``S`` (the plain angle without symmetries)."""
    Ra, Rb = np.asarray(R_a, dtype=np.float64), np.asarray(R_b, dtype=np.float64)
    if Ra.shape != (3, 3) or Rb.shape != (3, 3) or not (np.all(np.isfinite(Ra)) and np.all(np.isfinite(Rb))):
        raise ValueError(f"R_a, R_b: expected finite (3, 3) rotations, got shapes {Ra.shape}, {Rb.shape}")
    _, _, cos = _best_symmetry(Rb[None], Ra, syms)
    return float(np.rad2deg(np.arccos(cos[0])))


def symmetric_pose_distance(T_a: ArrayLike, T_b: ArrayLike, syms: Symmetries) -> tuple[float, float]:
    """(degrees, metres) between the (4, 4) pose ``T_a`` and the symmetric equivalent of
    ``T_b`` nearest it in rotation (:func:`canonical_representative`): its rotation angle and
    the distance between the two translations."""
    A = _as_transforms(T_a, "T_a")[0]
    rep, deg = canonical_representatives(_as_transforms(T_b, "T_b")[:1], A, syms)
    return float(deg[0]), float(np.linalg.norm(rep[0, :3, 3] - A[:3, 3]))


def symmetric_add(T_est: ArrayLike, T_ref: ArrayLike, model_points: ArrayLike, syms: Symmetries) -> float:
    """Metres: ADD (mean point distance over (N, 3) object-frame ``model_points``) between
    ``T_est`` and the symmetric equivalent of ``T_ref`` nearest it
    (:func:`canonical_representative`). Plain ADD without symmetries; with them a pose turned
    by a symmetry scores 0, and on a symmetric shape's points never less than ADD-S."""
    rep = canonical_representative(T_ref, T_est, syms)
    P = np.asarray(model_points, dtype=np.float64)
    return float(np.linalg.norm(transform_points(T_est, P) - transform_points(rep, P), axis=1).mean())
