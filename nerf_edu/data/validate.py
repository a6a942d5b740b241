"""Readers of a dataset's fields that check as they read: each raises one
:class:`~nerf_edu.data.errors.DatasetError` line naming the file, the field and the fix.

Shared by the loaders of every dataset form: :mod:`nerf_edu.data.transforms` (Blender,
instant-ngp, nerfstudio) and :mod:`nerf_edu.avatar.insta` (INSTA's per-frame meshes).

>>> number(2, "transforms.json", "fl_x", positive=True)
2.0
>>> camera_to_world([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]], "t.json", "frames[0]").shape
(4, 4)
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from nerf_edu.data.errors import DatasetError, where

__all__ = ["camera_to_world", "check_inside", "inside", "missing_key", "misspelt", "number",
           "pixel_size", "require"]


def number(value, file, name: str, *, positive: bool = False) -> float:
    """A finite JSON number (> 0 with ``positive``) as float; bools and strings are refused."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise DatasetError(
            f"{where(file, name)}: expected a number, got {type(value).__name__} {value!r}; "
            "write a plain JSON number"
        )
    if not math.isfinite(value):
        raise DatasetError(f"{where(file, name)}: is {value}; write a finite number")
    if positive and value <= 0:
        raise DatasetError(f"{where(file, name)}: must be > 0, got {value}; fix the value")
    return float(value)


def pixel_size(value, file, name: str) -> int:
    """A whole, positive number of pixels (an image's width or height)."""
    v = number(value, file, name, positive=True)
    if v != int(v):
        raise DatasetError(
            f"{where(file, name)}: image size must be a whole number of pixels, got {value}; "
            "write the image's size in pixels"
        )
    return int(v)


def camera_to_world(value, file, name: str) -> np.ndarray:
    """A 4x4 rigid camera-to-world matrix (3x4 accepted; the last row is then added)."""
    try:
        m = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise DatasetError(
            f"{where(file, name)}: not a matrix of numbers; write 4 rows of 4 numbers"
        ) from None
    if m.shape == (3, 4):
        m = np.vstack([m, [0.0, 0.0, 0.0, 1.0]])
    if m.shape != (4, 4):
        raise DatasetError(
            f"{where(file, name)}: shape {list(m.shape)}, expected 4x4; write 4 rows of 4 numbers"
        )
    if not np.isfinite(m).all():
        raise DatasetError(f"{where(file, name)}: contains NaN or infinity; write a finite matrix")
    if not np.allclose(m[3], [0, 0, 0, 1], atol=1e-6):
        raise DatasetError(
            f"{where(file, name)}: last row is {m[3].tolist()}, expected [0, 0, 0, 1]; "
            "write a camera-to-world (rigid) matrix"
        )
    rot = m[:3, :3]
    orth = np.abs(rot.T @ rot - np.eye(3)).max()
    det = np.linalg.det(rot)
    if orth > 1e-3 or det <= 0:
        raise DatasetError(
            f"{where(file, name)}: not a rigid transform (|R^T R - I| = {orth:.2g}, "
            f"det R = {det:.3g}); write a rotation (orthonormal, det +1) in the 3x3 block"
        )
    return m


def misspelt(obj: dict, key: str, known=()) -> str | None:
    """A key of ``obj`` that looks like a misspelling of ``key`` (None when there is none);
    keys in ``known`` (other valid names) are not candidates.

    >>> misspelt({"transform_matrx": 1, "file_path": 2}, "transform_matrix")
    'transform_matrx'
    >>> misspelt({"fl_X": 1, "fl_y": 2}, "fl_x", known=("fl_y",))
    'fl_X'
    """
    import difflib

    names = [k for k in obj if isinstance(k, str) and k != key and k not in known]
    same = [k for k in names if k.lower() == key.lower()]
    close = same or difflib.get_close_matches(key, names, n=1, cutoff=0.75)
    return close[0] if close else None


def missing_key(obj: dict, key: str, file, prefix: str = "") -> DatasetError:
    """The error for ``key`` absent from ``obj``: names a likely misspelling when there is one."""
    near = misspelt(obj, key)
    if near is not None:
        return DatasetError(f"{where(file, prefix + key)}: missing key, but '{prefix}{near}' is "
                            f"present; rename '{near}' to '{key}'")
    have = ", ".join(sorted(map(str, obj))) or "none"
    return DatasetError(
        f"{where(file, prefix + key)}: missing key (keys present: {have}); add '{key}'"
    )


def require(obj: dict, key: str, file, prefix: str = "") -> object:
    """``obj[key]``, or the :func:`missing_key` error."""
    if key not in obj:
        raise missing_key(obj, key, file, prefix)
    return obj[key]


def inside(root: Path, file_path, file, name: str, allow_outside: bool,
           what: str = "image", how: str = "allow_outside=True (--allow-outside-paths)") -> Path:
    """``root / file_path``, refused (one line naming ``file`` and field ``name``) when
    ``file_path`` is not a non-empty string or, unless ``allow_outside``, when it leads outside
    ``root`` — through ``..``, an absolute path or a symbolic link (see :func:`check_inside`)."""
    if not isinstance(file_path, str) or not file_path:
        raise DatasetError(
            f"{where(file, name)}: expected a relative path string, got {file_path!r}; write "
            f"the {what}'s path relative to the dataset folder"
        )
    path = root / file_path
    check_inside(root, path, file_path, file, name, allow_outside, what, how)
    return path


def check_inside(root: Path, path: Path, file_path: str, file, name: str, allow_outside: bool,
                 what: str = "image",
                 how: str = "allow_outside=True (--allow-outside-paths)") -> None:
    """Refuse ``path`` (written ``file_path`` in field ``name`` of ``file``) when, resolved
    (``..`` and symbolic links followed), it is not inside ``root``, unless ``allow_outside``."""
    if not allow_outside and not path.resolve().is_relative_to(root.resolve()):
        raise DatasetError(
            f"{where(file, name)}: '{file_path}' points outside the dataset folder {root}; "
            f"move the {what} inside it, or pass {how}"
        )
