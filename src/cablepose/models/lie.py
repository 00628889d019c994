"""Vectorized SE(3)/SO(3) exponential maps matching GTSAM's ``Pose3.retract`` (full Expmap).

Tangent order [omega, v] (body frame, rotation first): T.retract(xi) = T * Exp(xi), with
Exp(xi) = (Exp_SO3(omega), V(omega) v).
"""

from __future__ import annotations

import numpy as np

from cablepose.models.rotations import skew

__all__ = ["so3_exp", "se3_exp", "retract"]


def _coefficients(theta: np.ndarray):
    """A = sin t / t, B = (1 - cos t) / t^2, C = (t - sin t) / t^3 with Taylor series near 0."""
    small = theta < 1e-4
    t = np.where(small, 1.0, theta)
    t2 = t * t
    A = np.where(small, 1.0 - theta**2 / 6.0, np.sin(t) / t)
    B = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(t)) / t2)
    C = np.where(small, 1.0 / 6.0 - theta**2 / 120.0, (t - np.sin(t)) / (t2 * t))
    return A, B, C


def so3_exp(omega: np.ndarray) -> np.ndarray:
    """Rodrigues: (N, 3) -> (N, 3, 3)."""
    omega = np.asarray(omega, dtype=float)
    theta = np.linalg.norm(omega, axis=-1)
    A, B, _ = _coefficients(theta)
    W = skew(omega)
    return np.eye(3) + A[..., None, None] * W + B[..., None, None] * (W @ W)


def se3_exp(xi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exp of [omega, v] (N, 6) -> rotations (N, 3, 3) and translations (N, 3)."""
    xi = np.asarray(xi, dtype=float)
    omega, v = xi[..., :3], xi[..., 3:]
    theta = np.linalg.norm(omega, axis=-1)
    A, B, C = _coefficients(theta)
    W = skew(omega)
    W2 = W @ W
    R = np.eye(3) + A[..., None, None] * W + B[..., None, None] * W2
    V = np.eye(3) + B[..., None, None] * W + C[..., None, None] * W2
    return R, np.einsum("...ij,...j->...i", V, v)


def retract(world_R_platform: np.ndarray, world_p_platform: np.ndarray, xi: np.ndarray):
    """T * Exp(xi) for stacks of poses: returns (R', p')."""
    dR, dp = se3_exp(xi)
    R = np.asarray(world_R_platform)
    return R @ dR, np.asarray(world_p_platform) + np.einsum("...ij,...j->...i", R, dp)
