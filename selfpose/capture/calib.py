"""Camera calibration given by the user or shipped beside a capture: intrinsics K and the
depth-to-colour extrinsic, parsed and checked (one :class:`InputError` line on bad input).

Intrinsics files: text with 4 numbers ``fx fy cx cy`` or 9 numbers (K row-wise), ``#``
comments allowed (7-Scenes' ``camera-intrinsics.txt`` is the 9-number form); or JSON with
``cam_K`` (9, row-wise, BOP), ``fx``/``fy``/``cx``/``cy``, or ``intrinsic_matrix`` (9,
column-major, Open3D's PinholeCameraIntrinsic). Extrinsic files: ``T_color_depth``, the
(4, 4) transform taking depth-camera points to colour-camera points, metres, as text with
16 (or 12, the top 3x4) numbers row-wise or JSON (a list, or ``{"T_color_depth": [...]}``).
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from selfpose.errors import InputError


def k_matrix(fx: float, fy: float, cx: float, cy: float) -> NDArray[np.float64]:
    """(3, 3) pinhole K from focal lengths and principal point (pixels)."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=np.float64)


def check_k(K: Any, source: str | Path) -> NDArray[np.float64]:
    """``K`` as a (3, 3) float64 pinhole matrix: finite, fx, fy > 0, last row 0 0 1."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise InputError(source, f"intrinsics must be a finite 3x3 matrix, got shape {K.shape}")
    if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]) or K[1, 0] != 0:
        raise InputError(source, f"not a pinhole intrinsics matrix (fx, fy > 0, last row 0 0 1): {K.tolist()}")
    return K


def parse_k_option(text: str, source: str = "--K") -> NDArray[np.float64]:
    """``"fx,fy,cx,cy"`` (pixels) from the command line to a (3, 3) K."""
    vals = _numbers(text, source)
    if len(vals) != 4:
        raise InputError(source, f"expected fx,fy,cx,cy (4 numbers), got {text!r}")
    return check_k(k_matrix(*vals), source)


def _numbers(text: str, source: str | Path) -> list[float]:
    body = "\n".join(line.split("#", 1)[0] for line in text.splitlines())
    try:
        return [float(t) for t in re.split(r"[\s,;]+", body.strip()) if t]
    except ValueError:
        raise InputError(source, "expected only numbers") from None


def _read_text(path: Path, what: str) -> str:
    if not path.is_file():
        raise InputError(path, f"{what} file not found")
    try:
        return path.read_text()
    except (OSError, UnicodeDecodeError) as err:
        raise InputError(path, f"cannot read {what} file ({err})") from None


def _json(path: Path, text: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError as err:
        raise InputError(path, f"malformed JSON ({err})") from None


def read_intrinsics_file(path: str | Path) -> NDArray[np.float64]:
    """(3, 3) K from an intrinsics file (formats in the module docstring)."""
    path = Path(path)
    text = _read_text(path, "intrinsics")
    if path.suffix.lower() == ".json":
        raw = _json(path, text)
        try:
            if isinstance(raw, dict) and "cam_K" in raw:
                return check_k(np.reshape(np.asarray(raw["cam_K"], dtype=np.float64), (3, 3)), path)
            if isinstance(raw, dict) and "intrinsic_matrix" in raw:
                return check_k(np.reshape(np.asarray(raw["intrinsic_matrix"], dtype=np.float64), (3, 3)).T, path)
            if isinstance(raw, dict) and {"fx", "fy", "cx", "cy"} <= set(raw):
                return check_k(k_matrix(*(float(raw[k]) for k in ("fx", "fy", "cx", "cy"))), path)
            vals = [float(v) for v in np.asarray(raw, dtype=np.float64).reshape(-1)]
        except (TypeError, ValueError):
            raise InputError(path, "intrinsics values must be numbers") from None
    else:
        vals = _numbers(text, path)
    if len(vals) == 4:
        return check_k(k_matrix(*vals), path)
    if len(vals) == 9:
        return check_k(np.reshape(vals, (3, 3)), path)
    raise InputError(path, f"expected fx fy cx cy (4 numbers) or a 3x3 K (9 numbers), got {len(vals)} numbers")


def read_extrinsic_file(path: str | Path) -> NDArray[np.float64]:
    """(4, 4) float64 ``T_color_depth`` (metres) from an extrinsic file; the rotation must be
    orthonormal to 1e-3 and the last row 0 0 0 1."""
    path = Path(path)
    text = _read_text(path, "extrinsic")
    if path.suffix.lower() == ".json":
        raw = _json(path, text)
        if isinstance(raw, dict):
            if "T_color_depth" not in raw:
                raise InputError(path, "expected a 'T_color_depth' entry (16 numbers, row-wise, metres)")
            raw = raw["T_color_depth"]
        try:
            vals = [float(v) for v in np.asarray(raw, dtype=np.float64).reshape(-1)]
        except (TypeError, ValueError):
            raise InputError(path, "extrinsic values must be numbers") from None
    else:
        vals = _numbers(text, path)
    if len(vals) == 12:
        vals = vals + [0.0, 0.0, 0.0, 1.0]
    if len(vals) != 16:
        raise InputError(path, f"expected a 4x4 (16 numbers) or 3x4 (12 numbers) transform, got {len(vals)} numbers")
    T = np.reshape(np.asarray(vals, dtype=np.float64), (4, 4))
    R = T[:3, :3]
    if not np.all(np.isfinite(T)) or not np.allclose(T[3], [0, 0, 0, 1]):
        raise InputError(path, "transform must be finite with last row 0 0 0 1")
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-3) or np.linalg.det(R) < 0:
        raise InputError(path, "the rotation part is not a rotation (not orthonormal with det +1)")
    return T


def user_k(K_option: str | None, intrinsics_file: Path | None) -> tuple[NDArray[np.float64] | None, str | None]:
    """K the user gave: ``--K fx,fy,cx,cy`` or ``--intrinsics FILE`` (not both), with where it
    came from; (None, None) if neither."""
    if K_option is not None and intrinsics_file is not None:
        raise InputError("--K", "give either --K or --intrinsics, not both")
    if K_option is not None:
        return parse_k_option(K_option), "--K"
    if intrinsics_file is not None:
        return read_intrinsics_file(intrinsics_file), str(intrinsics_file)
    return None, None


def resolve_k(given: tuple[NDArray[np.float64] | None, str | None], default_file: Path,
              hint: str) -> tuple[NDArray[np.float64], str]:
    """The user's K (from :func:`user_k`) if given, else the one in ``default_file``; neither
    is an :class:`InputError` naming ``default_file`` with ``hint`` (what to give)."""
    if given[0] is not None:
        return given[0], str(given[1])
    if default_file.is_file():
        return read_intrinsics_file(default_file), str(default_file)
    raise InputError(default_file, f"intrinsics file not found; {hint}")
