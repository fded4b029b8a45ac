"""Reading whitespace/comma separated number tables (pose files, ground-truth files).

One reader for every text pose format, so every one of them reports bad input the
same way: the file, the line, and what was expected.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from forestbench.core.errors import InputError

#: Largest accepted deviation of a pose quaternion's norm from 1.
QUAT_NORM_TOL = 1e-2


def read_number_rows(
    path: str | Path, columns: tuple[int, ...], layout: str, what: str = "pose file"
) -> tuple[np.ndarray, list[int]]:
    """Rows of numbers of a text file as float64, with their 1-based line numbers.

    Blank lines and ``#`` comments are skipped; commas count as separators. Every row
    must have one of ``columns`` counts (the first count is used in messages together
    with ``layout``, e.g. "tx ty tz qx qy qz qw") and only finite numbers; all rows
    must have the count of the first row.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise InputError(f"{what} not found", path) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read {what} ({getattr(exc, 'strerror', None) or exc})", path) from None
    rows, lines = [], []
    for lineno, raw in enumerate(text.splitlines(), start=1):
        s = raw.split("#", 1)[0].strip()
        if not s:
            continue
        parts = s.replace(",", " ").split()
        if len(parts) not in columns:
            raise InputError(f"expected {columns[0]} columns ({layout}), found {len(parts)}", path, lineno)
        if rows and len(parts) != len(rows[0]):
            raise InputError(
                f"expected {len(rows[0])} columns like the first row, found {len(parts)}", path, lineno
            )
        try:
            rows.append([float(p) for p in parts])
        except ValueError:
            raise InputError(
                f"expected {columns[0]} numbers ({layout}), found {s[:80]!r}", path, lineno
            ) from None
        lines.append(lineno)
    if not rows:
        raise InputError(f"{what} has no pose lines", path)
    arr = np.asarray(rows, dtype=np.float64)
    bad = ~np.isfinite(arr).all(axis=1)
    if bad.any():
        raise InputError("NaN or infinite value; every pose must be finite", path, lines[int(np.argmax(bad))])
    return arr, lines


def read_pose7_file(path: str | Path, quat_tol: float = QUAT_NORM_TOL) -> np.ndarray:
    """A TartanAir/TUM-style pose file as (N, 7) float64 rows ``tx ty tz qx qy qz qw``.

    Raises InputError naming the file and line for a wrong column count, a non-number,
    NaN/inf, or a quaternion whose norm differs from 1 by more than ``quat_tol``.
    """
    arr, lines = read_number_rows(path, (7,), "tx ty tz qx qy qz qw")
    return check_quaternions(arr, lines, path, quat_tol)


def check_quaternions(
    pose7: np.ndarray, lines: list[int], path: str | Path, quat_tol: float = QUAT_NORM_TOL
) -> np.ndarray:
    """``pose7`` (rows ``tx ty tz qx qy qz qw``) unchanged; InputError naming the file and line of the
    first quaternion whose norm differs from 1 by more than ``quat_tol``."""
    qn = np.linalg.norm(pose7[:, 3:7], axis=1)
    bad = np.abs(qn - 1.0) > quat_tol
    if bad.any():
        i = int(np.argmax(bad))
        raise InputError(
            f"quaternion (qx qy qz qw) has norm {qn[i]:.6g}, expected 1 (tolerance {quat_tol:g})",
            path,
            lines[i],
        )
    return pose7
