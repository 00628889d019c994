"""Pose covariance (J^T Q^-1 J)^-1 and its conversion to x, y, z, roll, pitch, yaw std.

Covariances are in the Pose3 tangent [omega, v] at the estimate (as GTSAM's marginals).
"""

from __future__ import annotations

import numpy as np

from cablepose.models.rotations import rotation_from_rpy, rpy_jacobian

__all__ = ["condition_number", "whitened_covariance", "spd_inverse", "pose_std_from_covariance"]


def spd_inverse(H: np.ndarray) -> np.ndarray:
    """Inverses of many small symmetric positive-definite matrices (N, n, n) by Gauss-Jordan
    elimination vectorized over N (no pivoting is needed for SPD matrices). For n = 6 this is
    several times faster than numpy's per-matrix LAPACK loop."""
    H = np.asarray(H, dtype=float)
    N, n, _ = H.shape
    A = np.concatenate([H, np.broadcast_to(np.eye(n), H.shape)], axis=2)  # (N, n, 2n)
    for j in range(n):
        A[:, j, :] /= A[:, j, j, None]
        col = A[:, :, j].copy()
        col[:, j] = 0.0
        A -= col[:, :, None] * A[:, j, None, :]
    inv = A[:, :, n:]
    return 0.5 * (inv + inv.transpose(0, 2, 1))


_DGESDD = None  # scipy.linalg.lapack.dgesdd, imported at the first call (scipy costs about 0.2 s to import)


def condition_number(J_whitened: np.ndarray) -> float:
    """s_max / s_min of one whitened Jacobian (w, 6); inf when it is rank deficient."""
    global _DGESDD
    if _DGESDD is None:
        from scipy.linalg import lapack

        _DGESDD = lapack.dgesdd
    _, s, _, info = _DGESDD(J_whitened, compute_uv=0)
    if info != 0 or s[-1] <= 0:
        return float("inf")
    return float(s[0] / s[-1])


def whitened_covariance(J_whitened: np.ndarray) -> np.ndarray:
    """(J^T Q^-1 J)^-1 from a whitened Jacobian (..., w, 6) (check its condition number first)."""
    Jw = np.asarray(J_whitened)
    return np.linalg.inv(np.swapaxes(Jw, -1, -2) @ Jw)


def pose_std_from_covariance(xyz_rpy: np.ndarray, covariance: np.ndarray, kernel: str | None = None) -> np.ndarray:
    """Standard deviations of [x, y, z, roll, pitch, yaw] (N, 6) from tangent covariances (N, 6, 6).

    To first order dp = R v and d(rpy) = E(rpy) omega, so Sigma_p = R Sigma_vv R^T and
    Sigma_rpy = E Sigma_ww E^T.

    ``kernel``: ``"numba"`` (:func:`cablepose.solvers.leverage.pose_std_rows`, one pass; equal to
    rounding), ``"numpy"`` (the reference) or None: numba for 1,000+ rows when it is installed,
    else numpy (a rule of the input only, so the same rows give the same numbers in every process).
    """
    xyz_rpy = np.atleast_2d(xyz_rpy)
    if kernel == "numba" or (kernel is None and xyz_rpy.shape[0] >= 1000):
        from cablepose.solvers.kernels import resolve

        if resolve("numba" if kernel == "numba" else None) == "numba":
            from cablepose.solvers.leverage import pose_std_rows

            return pose_std_rows(xyz_rpy, covariance)
    elif kernel not in (None, "numpy"):
        raise ValueError(f"kernel: expected 'numba', 'numpy' or None, got {kernel!r}")
    cov = covariance.reshape(-1, 6, 6)
    R = rotation_from_rpy(xyz_rpy[:, 3:])
    E = rpy_jacobian(xyz_rpy[:, 3:])
    # only the diagonals: diag(R S R^T)_i = sum_k (R S)_ik R_ik
    var = np.empty((R.shape[0], 6))
    np.sum((R @ cov[:, 3:, 3:]) * R, axis=2, out=var[:, :3])
    np.sum((E @ cov[:, :3, :3]) * E, axis=2, out=var[:, 3:])
    return np.sqrt(np.clip(var, 0.0, None))
