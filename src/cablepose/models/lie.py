"""The SO(3) / SE(3) exponential and logarithm maps, vectorized (leading sample axis), as GTSAM's
``Rot3.Expmap`` / ``Rot3.Logmap`` / ``Pose3.Expmap`` / ``Pose3.Logmap`` (the full exponential
chart of ``Pose3.retract``; GTSAM_NOTES "Conventions").

Tangent order [omega, v] (body frame, rotation first): T.retract(xi) = T * Exp(xi), with
Exp(xi) = (Exp_SO3(omega), V(omega) v) and Log(R, p) = (Log_SO3(R), V(omega)^-1 p), where
V = I + B W + C W^2, V^-1 = I - W / 2 + D W^2 (W = skew(omega), theta = |omega|):

- A = sin t / t, B = (1 - cos t) / t^2, C = (t - sin t) / t^3, D = (1 - A / (2 B)) / t^2
  (1 - cos t evaluated as 2 sin^2(t / 2));
- one small-angle rule everywhere: below :data:`SMALL_ANGLE_RAD` the coefficients are their
  Taylor series to t^4 (the closed forms lose digits to cancellation there; the series' first
  omitted term is below 1e-15 relative);
- the log's angle is atan2(|vee(R - R^T)| / 2, (tr R - 1) / 2), accurate at every angle (arccos
  loses half the digits near 0); within :data:`NEAR_PI_RAD` of pi the axis comes from the
  symmetric part (R + R^T) / 2 - cos(t) I = (1 - cos t) n n^T, signed by vee(R - R^T).

The compiled kernels (:mod:`cablepose.smoothing.chain_kernels`) keep numba twins of these maps
with the same rules; ``tests/test_lie.py`` holds both equal to these and to GTSAM.
"""

from __future__ import annotations

import numpy as np

from cablepose.models.rotations import skew

__all__ = ["SMALL_ANGLE_RAD", "NEAR_PI_RAD", "so3_exp", "so3_log", "se3_exp", "se3_log", "retract"]

#: below this rotation angle the coefficients are Taylor series (rad)
SMALL_ANGLE_RAD = 1e-2
#: within this of pi the log's rotation axis comes from the symmetric part of R (rad)
NEAR_PI_RAD = 1e-3


def _coefficients(theta: np.ndarray):
    """A, B, C of the module docstring (series below :data:`SMALL_ANGLE_RAD`)."""
    small = theta < SMALL_ANGLE_RAD
    t = np.where(small, 1.0, theta)
    t2 = t * t
    s2 = theta * theta
    A = np.where(small, 1.0 - s2 / 6.0 + s2 * s2 / 120.0, np.sin(t) / t)
    B = np.where(small, 0.5 - s2 / 24.0 + s2 * s2 / 720.0, 2.0 * np.sin(0.5 * t) ** 2 / t2)  # 1 - cos = 2 sin^2(t/2)
    C = np.where(small, 1.0 / 6.0 - s2 / 120.0 + s2 * s2 / 5040.0, (t - np.sin(t)) / (t2 * t))
    return A, B, C


def so3_exp(omega: np.ndarray) -> np.ndarray:
    """Rodrigues, as ``gtsam.Rot3.Expmap``: rotation vectors (..., 3) -> rotations (..., 3, 3)."""
    omega = np.asarray(omega, dtype=float)
    theta = np.linalg.norm(omega, axis=-1)
    A, B, _ = _coefficients(theta)
    W = skew(omega)
    return np.eye(3) + A[..., None, None] * W + B[..., None, None] * (W @ W)


def so3_log(R: np.ndarray) -> np.ndarray:
    """As ``gtsam.Rot3.Logmap``: rotations (..., 3, 3) -> rotation vectors (..., 3), angle in [0, pi]."""
    R = np.asarray(R, dtype=float)
    d = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], axis=-1)
    c = 0.5 * (np.trace(R, axis1=-2, axis2=-1) - 1.0)
    theta = np.arctan2(0.5 * np.linalg.norm(d, axis=-1), c)
    small = theta < SMALL_ANGLE_RAD
    s2 = theta * theta
    scale = np.where(small, 0.5 + s2 / 12.0 + 7.0 * s2 * s2 / 720.0,
                     theta / (2.0 * np.sin(np.where(small, 1.0, theta))))
    w = d * scale[..., None]
    near = theta >= np.pi - NEAR_PI_RAD
    if np.any(near):  # axis from the symmetric part: S = (R + R^T)/2 - c I = (1 - c) n n^T
        Rn, dn, cn = R[near], d[near], c[near]
        S = 0.5 * (Rn + np.swapaxes(Rn, -1, -2)) - cn[:, None, None] * np.eye(3)
        col = np.argmax(np.diagonal(S, axis1=-2, axis2=-1), axis=-1)  # the largest diagonal: a well-scaled column
        n = S[np.arange(S.shape[0]), :, col]
        n /= np.linalg.norm(n, axis=-1, keepdims=True)
        sign = np.where(np.einsum("ni,ni->n", n, dn) < 0, -1.0, 1.0)
        w[near] = (sign * theta[near])[:, None] * n
    return w


def se3_exp(xi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """As ``gtsam.Pose3.Expmap``: [omega, v] (..., 6) -> rotations (..., 3, 3) and translations (..., 3)."""
    xi = np.asarray(xi, dtype=float)
    omega, v = xi[..., :3], xi[..., 3:]
    theta = np.linalg.norm(omega, axis=-1)
    A, B, C = _coefficients(theta)
    W = skew(omega)
    W2 = W @ W
    R = np.eye(3) + A[..., None, None] * W + B[..., None, None] * W2
    V = np.eye(3) + B[..., None, None] * W + C[..., None, None] * W2
    return R, np.einsum("...ij,...j->...i", V, v)


def se3_log(R: np.ndarray, p: np.ndarray) -> np.ndarray:
    """As ``gtsam.Pose3.Logmap``: poses (R (..., 3, 3), p (..., 3)) -> [omega, v] (..., 6),
    omega = Log(R), v = V(omega)^-1 p."""
    omega = so3_log(R)
    p = np.asarray(p, dtype=float)
    theta = np.linalg.norm(omega, axis=-1)
    small = theta < SMALL_ANGLE_RAD
    t = np.where(small, 1.0, theta)
    s2 = theta * theta
    h = 0.5 * t  # t sin t / (2 (1 - cos t)) = (t/2) / tan(t/2): no 1 - cos t (it loses digits near 0)
    D = np.where(small, 1.0 / 12.0 + s2 / 720.0 + s2 * s2 / 30240.0, (1.0 - h / np.tan(h)) / (t * t))
    W = skew(omega)
    Vinv = np.eye(3) - 0.5 * W + D[..., None, None] * (W @ W)
    return np.concatenate([omega, np.einsum("...ij,...j->...i", Vinv, p)], axis=-1)


def retract(world_R_platform: np.ndarray, world_p_platform: np.ndarray, xi: np.ndarray):
    """T * Exp(xi) for stacks of poses: returns (R', p')."""
    dR, dp = se3_exp(xi)
    R = np.asarray(world_R_platform)
    return R @ dR, np.asarray(world_p_platform) + np.einsum("...ij,...j->...i", R, dp)
