"""Statics of a UACDPR as a measurement model: the equilibrium residual at a pose (issue 21).

Equilibrium (SPEC section 6): W(zeta) tau + w_g(zeta) = 0 with the wrench matrix W (6 x n),
columns [t_i; (R a'_i) x t_i], t_i = (b_i - a_i) / ||b_i - a_i|| (moments about P), and the
gravity wrench w_g = [m g; (R r_G) x m g].

Divided by the weight m |g|, the equilibrium reads W x + w_hat = 0 with x = tau / (m |g|) and
w_hat = [-e_z; (R r_G) x (-e_z)]: the mass drops out exactly, so the equilibrium pose does not
depend on the mass (its uncertainty enters only measured tensions). With n < 6 cables, the
unknown non-negative tensions are eliminated by weighted least squares: with S = diag(1 / s)
the whitening of the wrench's model error (:func:`statics_sigmas`), Wt = S W and s_w = S w_hat,

    x* = -(Wt^T Wt)^-1 Wt^T s_w,     e = s_w + Wt x* = (I - Pi) s_w,      Pi = Wt (Wt^T Wt)^-1 Wt^T,

the part of the gravity wrench the cable directions cannot balance, projected on the null
space of Wt^T (6 - n independent equations). ||e||^2 is the profile of the Gaussian wrench
error's negative log-likelihood over the tensions, so e is a unit-noise residual. A smooth
penalty keeps the least-squares tensions non-negative: for every cable,
p_i = max(0, tau_floor - tau_i) / s_tau (its square is continuously differentiable).

Jacobians are with respect to the Pose3 tangent [omega, v] (body frame, rotation first) of
T -> T Exp(xi), like :mod:`cablepose.models.kinematics`. With u = ds_w + dWt x*,
    de = (I - Pi) u - Wt (Wt^T Wt)^-1 dWt^T e,     dx* = -(Wt^T Wt)^-1 (dWt^T e + Wt^T u).
Everything is vectorized over a leading sample axis N.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cablepose.models.kinematics import cable_kinematics
from cablepose.models.robot import Robot
from cablepose.models.rotations import skew

__all__ = [
    "GRAVITY_MPS2",
    "cable_unit_vectors",
    "wrench_matrix",
    "wrench_geometry",
    "wrench_matrix_jacobian",
    "gravity_wrench",
    "tensions_at",
    "statics_sigmas",
    "StaticsResidual",
    "statics_residual",
    "statics_rows",
    "slack_cables",
]

GRAVITY_MPS2 = np.array([0.0, 0.0, -9.81])
_E_Z = np.array([0.0, 0.0, 1.0])


def _rp(xyz_rpy):
    from cablepose.models.rotations import rotation_from_rpy

    X = np.atleast_2d(np.asarray(xyz_rpy, dtype=float))
    return rotation_from_rpy(X[:, 3:]), X[:, :3]


def cable_unit_vectors(robot: Robot, world_R_platform, world_p_platform) -> tuple[np.ndarray, np.ndarray]:
    """t_i = (b_i - a_i)/||b_i - a_i|| (N, n, 3) and the validity mask (N, n)."""
    kin = cable_kinematics(robot, world_R_platform, world_p_platform, jacobians=False)
    v = kin.exit_point_m - kin.attachment_m
    return v / np.linalg.norm(v, axis=-1, keepdims=True), kin.valid


def wrench_matrix(robot: Robot, world_R_platform, world_p_platform) -> tuple[np.ndarray, np.ndarray]:
    """W (N, 6, n): columns [t_i; (R a'_i) x t_i] (moments about the platform origin P)."""
    R = np.asarray(world_R_platform, dtype=float).reshape(-1, 3, 3)
    t, valid = cable_unit_vectors(robot, R, np.asarray(world_p_platform, dtype=float).reshape(-1, 3))
    Ra = np.einsum("nij,cj->nci", R, robot.attachments_m)
    W = np.concatenate([t, np.cross(Ra, t)], axis=-1).transpose(0, 2, 1)
    return W, valid.all(axis=1)


def gravity_wrench(robot: Robot, world_R_platform) -> np.ndarray:
    """w_g (N, 6) = [m g; (R r_G) x m g]."""
    R = np.asarray(world_R_platform, dtype=float).reshape(-1, 3, 3)
    mg = robot.mass_kg * GRAVITY_MPS2
    rG = R @ robot.center_of_mass_m
    return np.concatenate([np.broadcast_to(mg, rG.shape), np.cross(rG, mg)], axis=-1)


def tensions_at(robot: Robot, xyz_rpy) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares tensions (unweighted) at given poses and the equilibrium residual they leave."""
    R, p = _rp(xyz_rpy)
    W, _ = wrench_matrix(robot, R, p)
    wg = gravity_wrench(robot, R)
    WtW = W.transpose(0, 2, 1) @ W
    tau = np.linalg.solve(WtW, -np.einsum("nji,nj->ni", W, wg)[..., None])[..., 0]
    return tau, np.einsum("nij,nj->ni", W, tau) + wg


def statics_sigmas(robot: Robot) -> np.ndarray:
    """(6,) std of the equilibrium per unit weight: force (unitless, 3) and moment about P (m, 3).

    Force: the declared model error ``statics_force_std_n`` / (m |g|). Moment: the declared
    ``statics_moment_std_nm`` / (m |g|), combined in x and y with the centre of mass's isotropic
    std ``center_of_mass_std_m`` (an offset dc moves the weight's moment by (R dc) x (-e_z),
    whose covariance is std^2 diag(1, 1, 0) for any rotation R). The mass std does not enter:
    the mass drops out of the normalized equilibrium.
    """
    mg = robot.mass_kg * float(np.linalg.norm(GRAVITY_MPS2))
    f = robot.statics_force_std_n / mg
    mz = robot.statics_moment_std_nm / mg
    mxy = float(np.hypot(mz, robot.center_of_mass_std_m))
    return np.array([f, f, f, mxy, mxy, mz])


@dataclass(frozen=True, eq=False)
class StaticsResidual:
    """The statics residual of N poses: ``residual`` (N, 6 + n) unit-noise rows (6 projected
    equilibrium rows, then one negative-tension penalty per cable), ``jacobian`` (N, 6 + n, 6)
    w.r.t. [omega, v] (None unless asked), ``tensions_n`` (N, n) the weighted least-squares
    tensions, ``valid`` (N,) the cable model is valid and Wt^T Wt is invertible."""

    residual: np.ndarray
    jacobian: np.ndarray | None
    tensions_n: np.ndarray
    valid: np.ndarray



def wrench_geometry(kin, world_p_platform: np.ndarray):
    """The cable wrench matrix at a pose (SPEC sec. 6, eq. of the static equilibrium W tau + w_g = 0):
    ``(t, L, Ra, W)`` with the unit vectors t (N, n, 3) from the attachment to the exit point, the
    straight-line lengths L (N, n), the attachments relative to the platform origin Ra = R a'_i
    (N, n, 3) and W (N, 6, n) = [t_i; Ra_i x t_i] per cable. ``kin``: :func:`cable_kinematics`."""
    v = kin.exit_point_m - kin.attachment_m  # (N, n, 3)
    L = np.linalg.norm(v, axis=-1)
    t = v / L[..., None]
    Ra = kin.attachment_m - np.asarray(world_p_platform, dtype=float)[:, None, :]  # R a'_i
    W = np.concatenate([t, np.cross(Ra, t)], axis=-1).transpose(0, 2, 1)  # (N, 6, n)
    return t, L, Ra, W


def wrench_matrix_jacobian(kin, t: np.ndarray, L: np.ndarray, Ra: np.ndarray) -> np.ndarray:
    """d W / d(pose tangent) of :func:`wrench_geometry` (``kin`` with ``point_jacobians``): (N, n, 6, 6),
    indexed cable, wrench row, tangent (rotation first, as ``Pose3.retract``)."""
    dv = kin.d_exit_point - kin.d_attachment  # (N, n, 3, 6)
    dt = (dv - t[..., None] * np.einsum("nci,ncik->nck", t, dv)[:, :, None, :]) / L[..., None, None]
    dRa = kin.d_attachment.copy()
    dRa[..., 3:] = 0.0  # d(R a')/dv = 0
    dm = np.cross(dRa, t[..., None], axis=2) + np.cross(Ra[..., None], dt, axis=2)  # (N, n, 3, 6)
    return np.concatenate([dt, dm], axis=2)

def statics_residual(robot: Robot, world_R_platform, world_p_platform, jacobians: bool = True,
                     tension_floor_n: float = 0.0, penalty_std_n: float | None = None) -> StaticsResidual:
    """Equilibrium residual e = (I - Pi) S w_hat and negative-tension penalty at N poses (module
    docstring; SPEC section 6). ``penalty_std_n``: the tension deficit counted as one std
    (default the robot's ``statics_force_std_n``). Invalid poses carry NaN rows."""
    R = np.asarray(world_R_platform, dtype=float).reshape(-1, 3, 3)
    p = np.asarray(world_p_platform, dtype=float).reshape(-1, 3)
    N, n = R.shape[0], robot.n_cables
    if n >= 6:
        raise ValueError(f"statics: a robot with {n} >= 6 cables balances any wrench; the statics rows add no "
                         "equation (they are for underactuated robots)")
    mg = robot.mass_kg * float(np.linalg.norm(GRAVITY_MPS2))
    s_pen = robot.statics_force_std_n if penalty_std_n is None else float(penalty_std_n)
    S = 1.0 / statics_sigmas(robot)
    kin = cable_kinematics(robot, R, p, jacobians=False, point_jacobians=jacobians)
    with np.errstate(invalid="ignore", divide="ignore"):
        t, L, Ra, W = wrench_geometry(kin, p)
        rG = R @ robot.center_of_mass_m  # (N, 3)
        w_hat = np.concatenate([np.broadcast_to(-_E_Z, rG.shape), np.cross(rG, -_E_Z)], axis=-1)
        Wt = S[None, :, None] * W
        sw = S * w_hat
        G = Wt.transpose(0, 2, 1) @ Wt  # (N, n, n)
        ok = kin.valid.all(axis=1) & np.isfinite(G).all(axis=(1, 2))
        ok[ok] &= np.linalg.cond(G[ok]) < 1e12
        Gs = np.where(ok[:, None, None], G, np.eye(n))
        x = -np.linalg.solve(Gs, np.einsum("nrj,nr->nj", Wt, sw)[..., None])[..., 0]
        e = sw + np.einsum("nrj,nj->nr", Wt, x)
        tau = mg * x
        deficit = tension_floor_n - tau
        active = deficit > 0
        res = np.concatenate([e, np.where(active, deficit / s_pen, 0.0)], axis=1)
        res[~ok] = np.nan
        tau[~ok] = np.nan
        if not jacobians:
            return StaticsResidual(res, None, tau, ok)
        dW = wrench_matrix_jacobian(kin, t, L, Ra).transpose(0, 2, 1, 3)  # (N, 6, n, 6)
        dWt = S[None, :, None, None] * dW
        drG = np.zeros((N, 3, 6))
        drG[..., :3] = -R @ skew(robot.center_of_mass_m)  # d(R r_G)/domega = -R [r_G]x
        dsw = np.zeros((N, 6, 6))
        dsw[:, 3:] = S[3:, None] * np.cross(drG, -_E_Z[None, :, None], axis=1)
        u = dsw + np.einsum("nrjk,nj->nrk", dWt, x)  # (N, 6, 6)
        Wtu = np.einsum("nrj,nrk->njk", Wt, u)  # (N, n, 6)
        dWte = np.einsum("nrjk,nr->njk", dWt, e)  # (N, n, 6)
        Ginv_Wtu = np.linalg.solve(Gs, Wtu)
        Ginv_dWte = np.linalg.solve(Gs, dWte)
        de = u - np.einsum("nrj,njk->nrk", Wt, Ginv_Wtu + Ginv_dWte)
        dx = -(Ginv_dWte + Ginv_Wtu)
        Jp = np.where(active[..., None], -(mg / s_pen) * dx, 0.0)
        J = np.concatenate([de, Jp], axis=1)
        J[~ok] = np.nan
    return StaticsResidual(res, J, tau, ok)


def statics_rows(robot: Robot) -> int:
    """Rows of :func:`statics_residual`: 6 equilibrium rows and one penalty row per cable."""
    return 6 + robot.n_cables


def slack_cables(robot: Robot, tensions_n, threshold_n: float | None = None) -> np.ndarray:
    """(N, n) bool: cables whose measured tension is below ``threshold_n`` (default the robot
    file's ``slack_tension_n``): a slack cable is not a straight line, so its length and swivel
    readings are not the model's (issue 21). NaN tensions (not measured) are not slack."""
    T = np.atleast_2d(np.asarray(tensions_n, dtype=float))
    if T.shape[1] != robot.n_cables:
        raise ValueError(f"tensions: expected {robot.n_cables} columns (one per cable), got shape {T.shape}")
    thr = robot.slack_tension_n if threshold_n is None else float(threshold_n)
    with np.errstate(invalid="ignore"):
        return T < thr
