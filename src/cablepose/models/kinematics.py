"""Geometric model of the cables with swivel pulleys (paper eqs. 1-3, SPEC section 2).

Every function is vectorized over a leading sample axis N: rotations ``world_R_platform``
(N, 3, 3) and positions ``world_p_platform`` (N, 3). Jacobians are with respect to the Pose3
tangent xi = [omega, v] (body frame, rotation first) of the chart T -> T Exp(xi), evaluated
at xi = 0, so da/dxi = [-R [a']x, R].

Validity is reported per sample and cable (``valid``): the model holds while rho_u > 0 and
the square-root argument of eq. 2 is > 0 (the attachment point lies outside the pulley
circle). Invalid entries carry NaN values, and ``valid`` says so.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass, fields

import numpy as np

from cablepose.models.robot import Robot
from cablepose.models.rotations import skew

__all__ = [
    "CableKinematics",
    "cable_kinematics",
    "attachment_points",
    "swivel_angles",
    "tangency_angles",
    "exit_points",
    "cable_lengths",
]


@dataclass(frozen=True)
class CableKinematics:
    """All per-cable quantities at N poses; ``d_*`` are Jacobians w.r.t. [omega, v] (6 columns)."""

    attachment_m: np.ndarray  # a_i, (N, n, 3)
    swivel_rad: np.ndarray  # sigma_i, (N, n)            eq. 1
    tangency_rad: np.ndarray  # psi_i, (N, n)            eq. 2
    exit_point_m: np.ndarray  # b_i, (N, n, 3)
    length_m: np.ndarray  # l_i, (N, n)                  eq. 3
    valid: np.ndarray  # (N, n) bool
    d_attachment: np.ndarray | None = None  # (N, n, 3, 6), with point_jacobians
    d_swivel: np.ndarray | None = None  # (N, n, 6)
    d_tangency: np.ndarray | None = None  # (N, n, 6)
    d_exit_point: np.ndarray | None = None  # (N, n, 3, 6), with point_jacobians
    d_length: np.ndarray | None = None  # (N, n, 6)


def _as_batch(world_R_platform, world_p_platform) -> tuple[np.ndarray, np.ndarray]:
    R = np.asarray(world_R_platform, dtype=float)
    p = np.asarray(world_p_platform, dtype=float)
    if R.ndim == 2:
        R = R[None]
    if p.ndim == 1:
        p = p[None]
    if R.shape[1:] != (3, 3) or p.shape[1:] != (3,) or R.shape[0] != p.shape[0]:
        raise ValueError(f"expected rotations (N, 3, 3) and positions (N, 3), got {R.shape} and {p.shape}")
    return R, p


#: Samples per block: keeps the temporaries in cache (about 2x faster on long arrays).
CHUNK = 2048


def cable_kinematics(
    robot: Robot, world_R_platform, world_p_platform, jacobians: bool = True, point_jacobians: bool = False
) -> CableKinematics:
    """Attachment points, swivel angles (eq. 1), tangency angles (eq. 2), exit points and cable
    lengths (eq. 3) of every cable at N poses.

    eq. 1 (SPEC form): sigma_i = atan2(rho_i . y_i, rho_i . x_i), rho_i = a_i - d_i.
    eq. 2: psi_i = 2 atan(rho_z/rho_u + sqrt((rho_z/rho_u)^2 + 1 - 2 r_i/rho_u)).
    eq. 3: l_i = r_i (pi - psi_i) + ||a_i - b_i||, b_i = c_i + r_i (cos psi_i u_i + sin psi_i z_i).

    ``jacobians``: d_swivel, d_tangency, d_length (N, n, 6). ``point_jacobians``: also the
    Jacobians of the points a_i and b_i (N, n, 3, 6), which the estimators do not need.
    Internally vectors are laid out component-first, (3, N, n): few, large, contiguous
    array operations (fast for large N, and few calls for N = 1).
    """
    R, p = _as_batch(world_R_platform, world_p_platform)
    if R.shape[0] <= CHUNK:
        return _block(robot, R, p, jacobians, point_jacobians)
    parts = [_block(robot, R[s : s + CHUNK], p[s : s + CHUNK], jacobians, point_jacobians)
             for s in range(0, R.shape[0], CHUNK)]
    return CableKinematics(*(
        None if getattr(parts[0], f.name) is None else np.concatenate([getattr(b, f.name) for b in parts])
        for f in fields(CableKinematics)
    ))


def _block(robot: Robot, R: np.ndarray, p: np.ndarray, jacobians: bool, point_jacobians: bool) -> CableKinematics:
    # invalid geometry divides by zero or takes sqrt of negatives: reported through ``valid``
    with np.errstate(divide="ignore", invalid="ignore"):
        return _block_body(robot, R, p, jacobians, point_jacobians)


def _block_body(robot: Robot, R: np.ndarray, p: np.ndarray, jacobians: bool, point_jacobians: bool) -> CableKinematics:
    geo = _geometry(robot)
    Rc = np.ascontiguousarray(R.transpose(1, 2, 0))  # (3, 3, N): Rc[j, k] = R[:, j, k]
    # a_i = p + R a'_i                                          (3, N, n)
    A = geo.A  # (3, 1, n)
    a = p.T[:, :, None] + Rc[:, 0, :, None] * A[0] + Rc[:, 1, :, None] * A[1] + Rc[:, 2, :, None] * A[2]
    rho = a - geo.D
    X, Y, Z = geo.X, geo.Y, geo.Z
    rx = rho[0] * X[0] + rho[1] * X[1] + rho[2] * X[2]
    ry = rho[0] * Y[0] + rho[1] * Y[1] + rho[2] * Y[2]
    rz = rho[0] * Z[0] + rho[1] * Z[1] + rho[2] * Z[2]
    r = geo.r
    sigma = np.arctan2(ry, rx)
    ru = np.hypot(rx, ry)  # rho_u = rho . u_i, non-negative by construction of sigma
    cs, sn = rx / ru, ry / ru
    t = rz / ru
    disc = t * t + 1.0 - 2.0 * r / ru
    valid = (ru > 0) & (disc > 0) & np.isfinite(disc)
    S = np.sqrt(np.where(valid, disc, np.nan))
    q = t + S
    psi = 2.0 * np.arctan(q)
    u = cs * geo.X + sn * geo.Y  # (3, N, n)
    cpsi, spsi = np.cos(psi), np.sin(psi)
    k_u = r * (1.0 + cpsi)
    b = geo.D + k_u * u + (r * spsi) * geo.Z
    ab = a - b
    L = np.sqrt((ab * ab).sum(axis=0))
    length = r * (np.pi - psi) + L
    sigma = np.where(valid, sigma, np.nan)
    a_arr, b_arr = a.transpose(1, 2, 0), b.transpose(1, 2, 0)
    if not (jacobians or point_jacobians):
        return CableKinematics(a_arr, sigma, psi, b_arr, length, valid)

    ru2 = ru * ru
    G = np.empty((3,) + a.shape)  # gradients w.r.t. a_i of l_i, sigma_i, psi_i: (3, 3, N, n)
    np.divide(ab, L, out=G[0])  # dl/da: the wrapped-arc term cancels (SPEC section 2)
    np.divide(rx * geo.Y - ry * geo.X, ru2, out=G[1])  # dsigma/da
    # d rho_u / da = u (rho . du/dsigma = 0), d rho_z / da = z_i
    dt = geo.Z / ru - (rz / ru2) * u
    np.multiply(2.0 / (1.0 + q * q), dt + (t * dt + (r / ru2) * u) / S, out=G[2])  # dpsi/da
    # rows g^T da/dxi with da/dxi = [-R [a']x, R]: with g_b = R^T g, [a' x g_b, g_b]
    gb = G[:, 0, None] * Rc[0, :, :, None] + G[:, 1, None] * Rc[1, :, :, None] + G[:, 2, None] * Rc[2, :, :, None]
    rows = np.empty((3, 6) + a.shape[1:])
    rows[:, 0] = A[1] * gb[:, 2] - A[2] * gb[:, 1]
    rows[:, 1] = A[2] * gb[:, 0] - A[0] * gb[:, 2]
    rows[:, 2] = A[0] * gb[:, 1] - A[1] * gb[:, 0]
    rows[:, 3:] = gb
    rows = rows.transpose(0, 2, 3, 1)  # (3, N, n, 6)
    d_l, d_sigma, d_psi = rows[0], rows[1], rows[2]
    d_a = d_b = None
    if point_jacobians:
        Am = robot.attachments_m
        d_a = np.empty(a_arr.shape + (6,))
        d_a[..., :3] = -np.matmul(R[:, None], skew(Am)[None])
        d_a[..., 3:] = R[:, None]
        w = (cs * geo.Y - sn * geo.X).transpose(1, 2, 0)  # du/dsigma, (N, n, 3)
        # db = r (1 + cos psi) w dsigma + r (-sin psi u + cos psi z) dpsi
        e_psi = (r * (cpsi * geo.Z - spsi * u)).transpose(1, 2, 0)
        e_sig = k_u[..., None] * w
        d_b = e_sig[..., :, None] * d_sigma[..., None, :] + e_psi[..., :, None] * d_psi[..., None, :]
    return CableKinematics(a_arr, sigma, psi, b_arr, length, valid, d_a, d_sigma, d_psi, d_b, d_l)


@dataclass(frozen=True)
class _Geometry:
    """Robot geometry laid out component-first for broadcasting against (3, N, n)."""

    A: np.ndarray  # a'_i, (3, 1, n)
    D: np.ndarray  # d_i
    X: np.ndarray  # x_i
    Y: np.ndarray
    Z: np.ndarray
    r: np.ndarray  # (n,)


_GEOMETRY: "weakref.WeakKeyDictionary[Robot, _Geometry]" = weakref.WeakKeyDictionary()


def _geometry(robot: Robot) -> _Geometry:
    geo = _GEOMETRY.get(robot)
    if geo is None:
        def cf(v):  # (n, 3) -> (3, 1, n)
            return np.ascontiguousarray(np.asarray(v).T[:, None, :])

        ax = robot.pulley_axes_world
        geo = _Geometry(cf(robot.attachments_m), cf(robot.entry_points_m), cf(ax[:, 0]), cf(ax[:, 1]), cf(ax[:, 2]),
                        np.asarray(robot.radii_m))
        _GEOMETRY[robot] = geo
    return geo


def attachment_points(robot: Robot, world_R_platform, world_p_platform, jacobians: bool = True):
    """a_i = p + R a'_i, (N, n, 3); with ``jacobians`` also da_i/dxi (N, n, 3, 6)."""
    k = cable_kinematics(robot, world_R_platform, world_p_platform, False, point_jacobians=jacobians)
    return (k.attachment_m, k.d_attachment) if jacobians else k.attachment_m


def swivel_angles(robot: Robot, world_R_platform, world_p_platform, jacobians: bool = True):
    """Swivel angles sigma_i (eq. 1), (N, n), the valid mask, and (with ``jacobians``) (N, n, 6)."""
    k = cable_kinematics(robot, world_R_platform, world_p_platform, jacobians)
    return (k.swivel_rad, k.valid, k.d_swivel) if jacobians else (k.swivel_rad, k.valid)


def tangency_angles(robot: Robot, world_R_platform, world_p_platform, jacobians: bool = True):
    """Tangency angles psi_i (eq. 2), (N, n), the valid mask, and (with ``jacobians``) (N, n, 6)."""
    k = cable_kinematics(robot, world_R_platform, world_p_platform, jacobians)
    return (k.tangency_rad, k.valid, k.d_tangency) if jacobians else (k.tangency_rad, k.valid)


def exit_points(robot: Robot, world_R_platform, world_p_platform, jacobians: bool = True):
    """Cable exit points b_i (N, n, 3), the valid mask, and (with ``jacobians``) (N, n, 3, 6)."""
    k = cable_kinematics(robot, world_R_platform, world_p_platform, False, point_jacobians=jacobians)
    return (k.exit_point_m, k.valid, k.d_exit_point) if jacobians else (k.exit_point_m, k.valid)


def cable_lengths(robot: Robot, world_R_platform, world_p_platform, jacobians: bool = True):
    """Cable lengths l_i (eq. 3), (N, n), the valid mask, and (with ``jacobians``) (N, n, 6)."""
    k = cable_kinematics(robot, world_R_platform, world_p_platform, jacobians)
    return (k.length_m, k.valid, k.d_length) if jacobians else (k.length_m, k.valid)
