"""Starting guesses that do not depend on the previous sample's solution.

:func:`guess_from_imu_and_lengths`: the attitude from the IMU channels and the position from a
least-squares fit of the cable lengths. Used by batch DK for every row and by per-sample DK to
re-seed (after a failed or implausible sample and on samples with exactly 6 residuals).
"""

from __future__ import annotations

import numpy as np

from cablepose.models.measurements import predict
from cablepose.models.robot import Robot
from cablepose.models.rotations import rotation_from_rpy

__all__ = ["guess_from_imu_and_lengths"]


def guess_from_imu_and_lengths(robot: Robot, Z: np.ndarray, iterations: int = 6,
                               fallback_rpy=None) -> tuple[np.ndarray, np.ndarray]:
    """Per-sample guess with no sequential dependency: attitude from the IMU channels and the
    position from a least-squares fit of the cable lengths.

    With R known, a_i = p + R a'_i lies on a sphere about d_i of radius l_i - delta_i, where
    delta_i (the wound arc and the pulley offset) is taken from the model at the workspace
    centre below the pulleys; a few vectorized Gauss-Newton steps on the sphere residuals,
    started below the pulleys' centroid (so on the physical branch), give p. ``fallback_rpy``
    ((N, 3) or (3,), rad) fills missing IMU angles (e.g. the last solution's yaw during a yaw
    dropout). Returns (xyz_rpy (N, 6), ok (N,)); ok is False where an attitude angle (after the
    fallback) or a length is missing or the fit did not settle.
    """
    n = robot.n_cables
    Z = np.asarray(Z, dtype=float)
    rpy = Z[:, 2 * n : 2 * n + 3].copy()
    if fallback_rpy is not None:
        fb = np.broadcast_to(np.asarray(fallback_rpy, dtype=float), rpy.shape)
        rpy = np.where(np.isfinite(rpy), rpy, fb)
    L = Z[:, :n]
    ok = np.isfinite(rpy).all(axis=1) & np.isfinite(L).all(axis=1)
    D = robot.entry_points_m
    centre = D.mean(axis=0) - np.array([0.0, 0.0, 0.6 * np.ptp(D[:, 0]) + 0.5])
    ref = predict(robot, np.eye(3), centre, jacobians=False)
    a_ref = centre + robot.attachments_m
    delta = ref.h[0, :n] - np.linalg.norm(a_ref - D, axis=1)
    R = rotation_from_rpy(np.where(np.isfinite(rpy), rpy, 0.0))
    c = D[None] - np.einsum("nij,cj->nci", R, robot.attachments_m)  # sphere centres for p, (N, n, 3)
    rad = np.where(np.isfinite(L), L, 1.0) - delta
    p = np.tile(centre, (Z.shape[0], 1))
    res = np.zeros((Z.shape[0], n))
    for _ in range(iterations):
        v = p[:, None, :] - c
        dist = np.linalg.norm(v, axis=-1)
        J = v / dist[..., None]
        res = dist - rad
        step = np.linalg.solve(J.transpose(0, 2, 1) @ J + 1e-9 * np.eye(3), np.einsum("nki,nk->ni", J, res)[..., None])
        p = p - step[..., 0]
    ok &= np.isfinite(p).all(axis=1) & (np.abs(res).max(axis=1) < 0.05)
    out = np.concatenate([p, rpy], axis=1)
    out[~ok] = np.nan
    return out, ok
