"""Measured cable tensions as a measurement model: the wrench balance at a pose (issue 21).

With the load cells' tensions tau (the log's ``tau1..taun``), the equilibrium of SPEC section 6,

    e(zeta) = W(zeta) tau + w_g(zeta) = 0,      W columns [t_i; (R a'_i) x t_i],
                                                w_g = [m g; (R r_G) x m g],

is 6 equations in the pose alone (forces in N, moments about P in N m). It is the residual used
here, rather than one row per cable: (1) an underactuated robot's pose does not determine its
tensions (4 cables, 6 equations), so a per-cable "predicted tension" exists only through a least-
squares elimination whose rows are not independent of the statics rows; the wrench balance is the
same information without the elimination; (2) a slack cable (tension ~0) drops out of the sum by
itself, so its unknown (curved) direction does not enter; (3) the 6 rows have one covariance,
built from the declared stds below, which makes them unit-noise rows.

Noise. The tension readings (std s_i per cable, ``[tensions] std_n`` of the robot file; larger
after the filter compensation of :func:`tension_stream`) enter through W:
Sigma = W diag(s^2) W^T + Sigma_model, with the model part from the robot file: the declared
equilibrium model error (``[statics] model_force_std_n``, ``model_moment_std_nm``, isotropic), the
mass std (u = [g; (R r_G) x g], Sigma += s_m^2 u u^T) and the centre of mass's isotropic std
(a moment (R dc) x m g: (m |g| s_c)^2 diag(1, 1, 0)). The residual is r = L^-1 e with
Sigma = L L^T; L^-1 (``whitening``) is evaluated at the pose and, in the Jacobian, held constant
(pass ``whitening`` to hold it at given values: then the Jacobian is exact).

Quasi-static only: on a moving platform e = [m a_G; ...] (Newton-Euler), not 0; the solvers gate
the rows by their chi-square (6 dof) and drop them where they disagree with the readings.

Jacobians are with respect to the Pose3 tangent [omega, v] (body frame, rotation first) of
T -> T Exp(xi), like :mod:`cablepose.models.kinematics` and :mod:`cablepose.models.statics`.
Everything is vectorized over a leading sample axis N.

:func:`tension_stream` turns the raw readings into tensions at the row times: offsets removed,
the stream's delay and the first-order load-cell filter compensated (x = y + y' / (2 pi f_c)
on the delayed stream, the derivative a central difference over +-1/(8 f_c)), and the std
that compensation leaves.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cablepose.models.kinematics import cable_kinematics
from cablepose.models.robot import DEFAULT_TENSION_STD_N, Robot
from cablepose.models.rotations import rotation_from_rpy, skew
from cablepose.models.statics import GRAVITY_MPS2, wrench_geometry, wrench_matrix_jacobian

__all__ = ["TensionBalance", "tension_balance", "tension_sigmas_model", "tension_stream", "TENSION_ROWS",
           "tension_std", "inertial_wrench_cov", "inertial_wrench_cov_from_poses"]

#: rows of :func:`tension_balance` (force and moment about P)
TENSION_ROWS = 6


def _cross(a, b):
    """a x b over the last axis (broadcast), without np.cross's axis bookkeeping (which costs
    about 0.3 ms per call on the one-pose calls of per-sample DK)."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def tension_std(robot: Robot) -> np.ndarray:
    """(n,) the declared 1-sigma of one tension reading (N), ``[tensions] std_n``."""
    if robot.tension_std_n is None:
        return np.full(robot.n_cables, DEFAULT_TENSION_STD_N)
    return np.asarray(robot.tension_std_n, dtype=float)


def tension_stream(robot: Robot, t, tensions_raw_n) -> tuple[np.ndarray, np.ndarray]:
    """(tensions (N, n) N at the row times ``t``, their std (n,) N) from the raw readings.

    reading(t) = filter(tension)(t - delay) + offset + noise (``[tensions]``): the offsets are
    removed, the delay undone by reading the stream at t + delay, and a first-order filter of
    bandwidth f_c (y' = 2 pi f_c (x - y)) inverted, x = y + y' / (2 pi f_c), with y' a central
    difference over +-h, h = max(1/(8 f_c), the median sample spacing). Per cable, over its finite
    readings (NaN stays NaN; rows the shifted stream does not reach are NaN). The std: the
    reading std s times sqrt(1 + 1/(2 (2 pi f_c h)^2)) (white reading noise through the
    difference). Inputs are not modified."""
    T = np.array(tensions_raw_n, dtype=float)
    t = np.asarray(t, dtype=float)
    if T.ndim != 2 or T.shape != (t.size, robot.n_cables):
        raise ValueError(f"tensions: expected shape ({t.size}, {robot.n_cables}), got {T.shape}")
    std = tension_std(robot).copy()
    if robot.tension_offsets_n is not None:
        T = T - np.asarray(robot.tension_offsets_n, dtype=float)
    d, fc = float(robot.tension_delay_s), float(robot.tension_filter_hz)
    if (d == 0.0 and fc == 0.0) or t.size < 2:
        return T, std
    dt = float(np.median(np.diff(t)))
    h = max(1.0 / (8.0 * fc), dt) if fc > 0 else 0.0
    out = np.full_like(T, np.nan)
    for i in range(T.shape[1]):
        ok = np.isfinite(T[:, i])
        if ok.sum() < 2:
            continue
        ts, ys = t[ok], T[ok, i]

        def at(q, ts=ts, ys=ys):
            v = np.interp(q, ts, ys)
            v[(q < ts[0] - 1e-12) | (q > ts[-1] + 1e-12)] = np.nan
            return v

        x = at(t + d)
        if fc > 0:
            x = x + (at(t + d + h) - at(t + d - h)) / (2.0 * h * 2.0 * np.pi * fc)
        # a reading missing at the row stays missing (no bridging across a dropout)
        x[~ok & (d == 0.0)] = np.nan
        out[:, i] = x
    if fc > 0:
        std = std * np.sqrt(1.0 + 1.0 / (2.0 * (2.0 * np.pi * fc * h) ** 2))
    return out, std


def tension_sigmas_model(robot: Robot, world_R_platform) -> np.ndarray:
    """(N, 6, 6) the model part of the wrench balance's covariance (module docstring): the
    declared equilibrium model error, the mass std and the centre of mass's std (N, N m)."""
    R = np.asarray(world_R_platform, dtype=float).reshape(-1, 3, 3)
    N = R.shape[0]
    f, mo = robot.statics_force_std_n, robot.statics_moment_std_nm
    S = np.zeros((N, 6, 6))
    S[:, [0, 1, 2], [0, 1, 2]] = f * f
    S[:, [3, 4, 5], [3, 4, 5]] = mo * mo
    g = GRAVITY_MPS2
    rG = R @ robot.center_of_mass_m
    u = np.concatenate([np.broadcast_to(g, rG.shape), _cross(rG, g)], axis=-1)
    S += robot.mass_std_kg ** 2 * np.einsum("ni,nj->nij", u, u)
    c = robot.mass_kg * float(np.linalg.norm(g)) * robot.center_of_mass_std_m
    S[:, 3, 3] += c * c
    S[:, 4, 4] += c * c
    return S


def inertial_wrench_cov(robot: Robot, t, twist_body) -> np.ndarray:
    """(N, 6, 6) the quasi-static balance's model error on a moving platform: the Newton-Euler
    wrench it leaves out, as an isotropic std of its size, from body twists [omega, v] (N, 6) at
    times ``t`` (e.g. a smoother's WNOA states). alpha = d omega / dt, a_P = dv/dt + omega x v
    (body frame), a_G = a_P + alpha x r_G + omega x (omega x r_G); force std m |a_G|, moment
    (about P) std |r_G x m a_G + I alpha + omega x I omega| (N, N m)."""
    t = np.asarray(t, dtype=float)
    V = np.asarray(twist_body, dtype=float).reshape(-1, 6)
    N = V.shape[0]
    out = np.zeros((N, 6, 6))
    if N < 3:
        return out
    w, v = V[:, :3], V[:, 3:]
    alpha = np.gradient(w, t, axis=0)
    aP = np.gradient(v, t, axis=0) + np.cross(w, v)
    rG = np.broadcast_to(robot.center_of_mass_m, w.shape)
    aG = aP + np.cross(alpha, rG) + np.cross(w, np.cross(w, rG))
    Iw = w @ robot.inertia_kg_m2.T
    f = robot.mass_kg * np.linalg.norm(aG, axis=1)
    mo = np.linalg.norm(np.cross(rG, robot.mass_kg * aG) + alpha @ robot.inertia_kg_m2.T + np.cross(w, Iw), axis=1)
    out[:, [0, 1, 2], [0, 1, 2]] = (f * f)[:, None]
    out[:, [3, 4, 5], [3, 4, 5]] = (mo * mo)[:, None]
    return np.where(np.isfinite(out), out, 0.0)


def _local_quadratic(x: np.ndarray, half: int, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """First and second derivatives (N, k) of columns sampled every ``dt`` by a least-squares
    quadratic over +-``half`` samples (Savitzky-Golay, numpy only); NaN-free input."""
    k = np.arange(-half, half + 1, dtype=float)
    P = np.linalg.pinv(np.stack([np.ones_like(k), k, k * k], axis=1))
    d1, d2 = P[1][::-1] / dt, 2.0 * P[2][::-1] / dt ** 2
    pad = np.pad(x, ((half, half), (0, 0)), mode="edge")
    return (np.stack([np.convolve(pad[:, j], d1, mode="valid") for j in range(x.shape[1])], axis=1),
            np.stack([np.convolve(pad[:, j], d2, mode="valid") for j in range(x.shape[1])], axis=1))


def inertial_wrench_cov_from_poses(robot: Robot, t, xyz_rpy, window_s: float = 0.2) -> np.ndarray:
    """:func:`inertial_wrench_cov`'s model error from per-sample poses (N, 6) (e.g. the readings'
    own DK solutions): velocities and accelerations of a local quadratic over ``window_s``
    (angle rates from roll/pitch/yaw rates: a size, not a direction). Rows without a pose are
    interpolated; fewer than 5 poses: zeros."""
    t = np.asarray(t, dtype=float)
    X = np.array(xyz_rpy, dtype=float).reshape(-1, 6)
    N = X.shape[0]
    ok = np.isfinite(X).all(axis=1)
    if N < 5 or ok.sum() < 5:
        return np.zeros((N, 6, 6))
    for j in range(6):
        X[:, j] = np.interp(t, t[ok], X[ok, j])
    X[:, 3:] = np.unwrap(X[:, 3:], axis=0)
    dt = float(np.median(np.diff(t)))
    half = max(2, int(round(0.5 * window_s / dt)))
    if 2 * half + 1 > N:
        half = (N - 1) // 2
    v, a = _local_quadratic(X[:, :3], half, dt)
    w, _ = _local_quadratic(X[:, 3:], half, dt)
    R = rotation_from_rpy(X[:, 3:])
    a_body = np.einsum("nji,nj->ni", R, a)  # a size in the body frame (omega x v folded in below)
    V = np.concatenate([w, np.zeros_like(v)], axis=1)
    cov = inertial_wrench_cov(robot, t, V)  # the angular part (alpha, omega x I omega, omega x (omega x r_G))
    f_lin = robot.mass_kg * np.linalg.norm(a_body, axis=1)
    mo_lin = robot.mass_kg * np.linalg.norm(np.cross(robot.center_of_mass_m, a_body), axis=1)
    idx3, idx6 = [0, 1, 2], [3, 4, 5]
    cov[:, idx3, idx3] = (np.sqrt(cov[:, idx3, idx3]) + f_lin[:, None]) ** 2
    cov[:, idx6, idx6] = (np.sqrt(cov[:, idx6, idx6]) + mo_lin[:, None]) ** 2
    return np.where(np.isfinite(cov), cov, 0.0)


@dataclass(frozen=True, eq=False)
class TensionBalance:
    """The wrench balance of N poses with measured tensions: ``residual`` (N, 6) unit-noise rows
    L^-1 (W tau + w_g), ``jacobian`` (N, 6, 6) w.r.t. [omega, v] (the whitening held; None
    unless asked), ``wrench`` (N, 6) the unwhitened e (N, N m), ``whitening`` (N, 6, 6) L^-1,
    ``valid`` (N,) the cable model is valid and every tension finite (NaN rows otherwise)."""

    residual: np.ndarray
    jacobian: np.ndarray | None
    wrench: np.ndarray
    whitening: np.ndarray
    valid: np.ndarray


def tension_balance(robot: Robot, world_R_platform, world_p_platform, tensions_n, tension_std_n=None,
                    jacobians: bool = True, whitening=None, extra_cov=None) -> TensionBalance:
    """The wrench balance W tau + w_g at N poses with measured tensions ``tensions_n`` (N, n) N
    (SPEC section 6; module docstring). ``tension_std_n``: (n,) or (N, n) reading std (default
    :func:`tension_std`); ``whitening`` (N, 6, 6): hold L^-1 at these values (default: evaluated
    at the poses); ``extra_cov`` (N, 6, 6): added to the covariance (e.g.
    :func:`inertial_wrench_cov` on a moving platform)."""
    R = np.asarray(world_R_platform, dtype=float).reshape(-1, 3, 3)
    p = np.asarray(world_p_platform, dtype=float).reshape(-1, 3)
    N, n = R.shape[0], robot.n_cables
    tau = np.asarray(tensions_n, dtype=float).reshape(N, n)
    s = tension_std(robot) if tension_std_n is None else np.asarray(tension_std_n, dtype=float)
    s = np.broadcast_to(s, (N, n))
    mg = robot.mass_kg * GRAVITY_MPS2
    kin = cable_kinematics(robot, R, p, jacobians=False, point_jacobians=jacobians)
    with np.errstate(invalid="ignore", divide="ignore"):
        t, L, Ra, W = wrench_geometry(kin, p)
        rG = R @ robot.center_of_mass_m
        wg = np.concatenate([np.broadcast_to(mg, rG.shape), _cross(rG, mg)], axis=-1)
        tau0 = np.nan_to_num(tau)
        e = np.einsum("nrj,nj->nr", W, tau0) + wg
        ok = kin.valid.all(axis=1) & np.isfinite(tau).all(axis=1) & np.isfinite(e).all(axis=1)
        if whitening is None:
            Sig = np.einsum("nri,ni,nsi->nrs", np.nan_to_num(W), s * s, np.nan_to_num(W)) + tension_sigmas_model(robot, R)
            if extra_cov is not None:
                Sig = Sig + np.asarray(extra_cov, dtype=float)
            good = np.isfinite(Sig).all(axis=(1, 2))
            Sig[~good] = np.eye(6)
            Lc = np.linalg.cholesky(Sig)
            Wh = np.linalg.inv(Lc)
        else:
            Wh = np.broadcast_to(np.asarray(whitening, dtype=float), (N, 6, 6)).copy()
        r = np.einsum("nrs,ns->nr", Wh, e)
        r[~ok] = np.nan
        if not jacobians:
            return TensionBalance(r, None, np.where(ok[:, None], e, np.nan), Wh, ok)
        dW = wrench_matrix_jacobian(kin, t, L, Ra)  # (N, n, 6, 6): cable, row, tangent
        de = np.einsum("ncrk,nc->nrk", dW, tau0)
        drG = np.zeros((N, 3, 6))
        drG[..., :3] = -R @ skew(robot.center_of_mass_m)  # d(R r_G)/domega = -R [r_G]x
        de[:, 3:] += _cross(drG.transpose(0, 2, 1), mg).transpose(0, 2, 1)
        J = np.einsum("nrs,nsk->nrk", Wh, de)
        J[~ok] = np.nan
    return TensionBalance(r, J, np.where(ok[:, None], e, np.nan), Wh, ok)
