"""Trajectory files for evo and other tools: TUM, KITTI, EuRoC-style CSV.

- ``tum``: one line per pose, ``timestamp tx ty tz qx qy qz qw`` (space separated; seconds with
  nanosecond digits, printed exactly from the stamp's decimal value; quaternion scalar last).
  ``evo_ape tum gt.tum est.tum``.
- ``kitti``: one line per pose, the 3x4 matrix [R | t] row-major (12 numbers), no stamps;
  ``evo_ape kitti gt.kitti est.kitti`` needs both files on the same rows, so export the truth
  with the estimate (``--truth-out``).
- ``csv``: EuRoC ground-truth layout, ``#timestamp [ns],p_RS_R_x [m],p_RS_R_y [m],p_RS_R_z [m],
  q_RS_w [],q_RS_x [],q_RS_y [],q_RS_z []`` (integer nanoseconds, quaternion scalar first),
  which ``evo_traj euroc`` reads.

No NaN row is ever written: rows without a pose are left out and counted. Quaternions are
normalised with a non-negative scalar part. Files are written atomically.
"""

from __future__ import annotations

from decimal import ROUND_HALF_EVEN, Decimal
from pathlib import Path

import numpy as np

from cablepose.io.atomic import atomic_path
from cablepose.models.rotations import rotation_from_rpy

__all__ = ["FORMATS", "quaternions_xyzw", "stamp_ns", "write_trajectory"]

FORMATS = ("tum", "kitti", "csv")
_NS = Decimal(1)


def stamp_ns(t: float) -> int:
    """The stamp in integer nanoseconds from the float's exact decimal value (no float rounding
    of t * 1e9, which loses digits for epoch stamps)."""
    return int((Decimal(float(t)) * Decimal(10**9)).quantize(_NS, rounding=ROUND_HALF_EVEN))


def _stamp_s(t: float) -> str:
    ns = stamp_ns(t)
    sign = "-" if ns < 0 else ""
    ns = abs(ns)
    return f"{sign}{ns // 10**9}.{ns % 10**9:09d}"


def quaternions_xyzw(rpy_rad) -> np.ndarray:
    """Unit quaternions [qx, qy, qz, qw] (qw >= 0) of R = Rz(yaw) Ry(pitch) Rx(roll)."""
    from scipy.spatial.transform import Rotation

    R = rotation_from_rpy(np.asarray(rpy_rad, dtype=float).reshape(-1, 3))
    q = Rotation.from_matrix(R).as_quat()  # x, y, z, w
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 3] < 0] *= -1.0
    return q


def write_trajectory(path, t, xyz_rpy, fmt: str) -> int:
    """Write the finite rows of ``xyz_rpy`` (N, 6) at stamps ``t`` as ``fmt``; returns the
    number of rows written."""
    if fmt not in FORMATS:
        raise ValueError(f"--format: unknown format {fmt!r}; use one of {', '.join(FORMATS)}")
    t = np.asarray(t, dtype=float)
    X = np.asarray(xyz_rpy, dtype=float).reshape(-1, 6)
    keep = np.isfinite(X).all(axis=1) & np.isfinite(t)
    t, X = t[keep], X[keep]
    lines = []
    if fmt == "tum":
        q = quaternions_xyzw(X[:, 3:])
        for k in range(len(t)):
            lines.append(" ".join([_stamp_s(t[k]), *(repr(float(v)) for v in X[k, :3]), *(repr(float(v)) for v in q[k])]))
        text = "\n".join(lines)
    elif fmt == "kitti":
        R = rotation_from_rpy(X[:, 3:])
        for k in range(len(t)):
            M = np.concatenate([R[k], X[k, :3, None]], axis=1)
            lines.append(" ".join(repr(float(v)) for v in M.ravel()))
        text = "\n".join(lines)
    else:
        q = quaternions_xyzw(X[:, 3:])
        lines.append("#timestamp [ns],p_RS_R_x [m],p_RS_R_y [m],p_RS_R_z [m],q_RS_w [],q_RS_x [],q_RS_y [],q_RS_z []")
        for k in range(len(t)):
            vals = [*X[k, :3], q[k, 3], q[k, 0], q[k, 1], q[k, 2]]
            lines.append(",".join([str(stamp_ns(t[k])), *(repr(float(v)) for v in vals)]))
        text = "\n".join(lines)
    with atomic_path(Path(path)) as tmp:
        tmp.write_text(text + ("\n" if lines else ""))
    return int(len(t))
