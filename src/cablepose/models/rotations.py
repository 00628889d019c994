"""Rotation helpers, vectorized over a leading sample axis.

Convention (SPEC section 1): R = Rz(yaw) Ry(pitch) Rx(roll), gtsam ``Rot3.Ypr(yaw, pitch, roll)``.
Jacobians are with respect to the Pose3/Rot3 tangent: a body-frame rotation increment omega,
R -> R Exp(omega) (GTSAM's retract).
"""

from __future__ import annotations

import gtsam
import numpy as np

__all__ = [
    "wrap_angle",
    "skew",
    "rotation_from_rpy",
    "rpy_from_rotation",
    "rpy_jacobian",
    "pose_from_xyz_rpy",
    "xyz_rpy_from_pose",
    "rotation_angle_between",
]


def wrap_angle(angle_rad):
    """Wrap angles to (-pi, pi]."""
    return np.pi - np.mod(np.pi - np.asarray(angle_rad, dtype=float), 2.0 * np.pi)


def skew(v: np.ndarray) -> np.ndarray:
    """Skew-symmetric matrices [v]x of vectors v (..., 3) -> (..., 3, 3)."""
    v = np.asarray(v, dtype=float)
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1] = -v[..., 2]
    out[..., 0, 2] = v[..., 1]
    out[..., 1, 0] = v[..., 2]
    out[..., 1, 2] = -v[..., 0]
    out[..., 2, 0] = -v[..., 1]
    out[..., 2, 1] = v[..., 0]
    return out


def rotation_from_rpy(rpy_rad: np.ndarray) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll) for rpy (..., 3) -> (..., 3, 3)."""
    rpy = np.asarray(rpy_rad, dtype=float)
    cr, sr = np.cos(rpy[..., 0]), np.sin(rpy[..., 0])
    cp, sp = np.cos(rpy[..., 1]), np.sin(rpy[..., 1])
    cy, sy = np.cos(rpy[..., 2]), np.sin(rpy[..., 2])
    R = np.empty(rpy.shape[:-1] + (3, 3))
    R[..., 0, 0] = cy * cp
    R[..., 0, 1] = cy * sp * sr - sy * cr
    R[..., 0, 2] = cy * sp * cr + sy * sr
    R[..., 1, 0] = sy * cp
    R[..., 1, 1] = sy * sp * sr + cy * cr
    R[..., 1, 2] = sy * sp * cr - cy * sr
    R[..., 2, 0] = -sp
    R[..., 2, 1] = cp * sr
    R[..., 2, 2] = cp * cr
    return R


def rpy_from_rotation(R: np.ndarray) -> np.ndarray:
    """Roll, pitch, yaw (..., 3) of rotation matrices (..., 3, 3); pitch in [-pi/2, pi/2]."""
    R = np.asarray(R, dtype=float)
    out = np.empty(R.shape[:-2] + (3,))
    np.arctan2(R[..., 2, 1], R[..., 2, 2], out=out[..., 0])
    np.arctan2(-R[..., 2, 0], np.hypot(R[..., 2, 1], R[..., 2, 2]), out=out[..., 1])
    np.arctan2(R[..., 1, 0], R[..., 0, 0], out=out[..., 2])
    return out


def rpy_jacobian(rpy_rad: np.ndarray) -> np.ndarray:
    """d(roll, pitch, yaw)/d(omega) for R -> R Exp(omega), (..., 3) -> (..., 3, 3).

    Inverse of the body-rate map of ZYX angles; singular at pitch = +-90 deg (cos(pitch) = 0),
    where the entries are inf: callers must treat that as invalid geometry.
    """
    rpy = np.asarray(rpy_rad, dtype=float)
    cr, sr = np.cos(rpy[..., 0]), np.sin(rpy[..., 0])
    cp = np.cos(rpy[..., 1])
    tp = np.tan(rpy[..., 1])  # cos(pitch) is never exactly 0 in floating point
    inv_cp = 1.0 / cp
    J = np.zeros(rpy.shape[:-1] + (3, 3))
    J[..., 0, 0] = 1.0
    J[..., 0, 1] = sr * tp
    J[..., 0, 2] = cr * tp
    J[..., 1, 1] = cr
    J[..., 1, 2] = -sr
    J[..., 2, 1] = sr * inv_cp
    J[..., 2, 2] = cr * inv_cp
    return J


def pose_from_xyz_rpy(xyz_rpy) -> gtsam.Pose3:
    """gtsam.Pose3 from [x, y, z, roll, pitch, yaw] (m, rad)."""
    x, y, z, roll, pitch, yaw = (float(v) for v in xyz_rpy)
    return gtsam.Pose3(gtsam.Rot3.Ypr(yaw, pitch, roll), np.array([x, y, z]))


def xyz_rpy_from_pose(world_T_platform: gtsam.Pose3) -> np.ndarray:
    """[x, y, z, roll, pitch, yaw] (m, rad) of a gtsam.Pose3."""
    out = np.empty(6)
    out[:3] = world_T_platform.translation()
    out[3:] = world_T_platform.rotation().rpy()  # same convention as rpy_from_rotation
    return out


def rotation_angle_between(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray:
    """Angle (rad) of R_a^T R_b for stacks (..., 3, 3) (the paper's orientation error)."""
    M = np.einsum("...ji,...jk->...ik", R_a, R_b)
    cos = (np.trace(M, axis1=-2, axis2=-1) - 1.0) / 2.0
    # arccos loses accuracy near 0; use the skew part as well.
    sin = 0.5 * np.linalg.norm(
        np.stack([M[..., 2, 1] - M[..., 1, 2], M[..., 0, 2] - M[..., 2, 0], M[..., 1, 0] - M[..., 0, 1]], -1), axis=-1
    )
    return np.arctan2(sin, np.clip(cos, -1.0, 1.0))
