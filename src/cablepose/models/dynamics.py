"""Newton-Euler of a UACDPR between two consecutive WNOA states, as a measurement model (issue 21).

The platform (mass m, centre of mass r_G and inertia I_G about it, platform frame, from the robot
file's ``[platform]``) moves under gravity and the n < 6 cable forces tau_i t_i (SPEC section 6;
the simulator's model, :mod:`cablepose.sim.dynamics`, without its small viscous damping):

    W(zeta) tau + m [g - a_G; (R r_G) x (g - a_G)] - [0; R (I_G alpha + omega x I_G omega)] = 0,

moments about the platform origin P, world frame; a_G the acceleration of the centre of mass,
alpha and omega the body angular acceleration and velocity. At rest it is the equilibrium of
:mod:`cablepose.models.statics`, which this module generalizes: divided by the weight m |g|,

    W x + w_hat = 0,   w_hat = [f; (R r_G) x f - R tau_I / (m |g|)],   f = (g - R a_G^b) / |g|,

and the unknown non-negative tensions x = tau / (m |g|) are eliminated by the same weighted
least squares: e = (I - Pi) S w_hat (6 - n independent rows, unit noise), plus one smooth
penalty row per cable on negative least-squares tensions (``statics_residual``'s, the
deficit counted in the least-squares tension's own std: :func:`dynamics_residual`).

Kinematics from the two states (pose T_k, body twist varpi_k = [omega_k, v_k], the WNOA states
of :mod:`cablepose.smoothing.motion`), at the interval's midpoint, which is where the finite
difference of the twists is second-order accurate:

    omega = (omega_k + omega_k+1) / 2,  v = (v_k + v_k+1) / 2,
    alpha = (omega_k+1 - omega_k) / dt,  a_P^b = (v_k+1 - v_k) / dt + omega x v,
    a_G^b = a_P^b + alpha x r_G + omega x (omega x r_G),   tau_I = I_G alpha + omega x I_G omega,

and the pose-dependent parts (the wrench matrix W and the rotation R in w_hat) averaged over
T_k and T_k+1. The WNOA model's mean acceleration over the interval is (J_r^-1(xi) varpi_k+1 -
varpi_k) / dt with xi = Log(T_k^-1 T_k+1) ~ dt varpi; the J_r^-1 term differs from the plain
difference by (1/2) ad(varpi_k) (varpi_k+1 - varpi_k) = O(dt |varpi|) relative to the
acceleration (0.3% on the prototype's swing at 100 Hz) and is neglected.

Noise (per unit weight, :func:`dynamics_sigmas`): the statics' declared model error
(``statics_force_std_n``, ``statics_moment_std_nm``), the centre of mass's std (it moves a_G by
alpha x dc + omega x (omega x dc) and the moment of f by (R dc) x f), and the inertia and mass
std (they scale tau_I / m). It is evaluated at the linearization point and held constant in the
Jacobians (its dependence on the state is weak: below 10% of the force std on the swing).

Jacobians w.r.t. the Pose3 tangent [omega, v] of T -> T Exp(xi) for the two poses and w.r.t. the
plain 6-vectors of the twists. Everything is vectorized over a leading interval axis M.

The centre of mass as an estimated variable: with ``com_offset_m`` = dr_G (platform frame) the
model uses r_G + dr_G, and with ``com_jacobian`` also returns d e / d dr_G (M, 6 + n, 3): a_G
moves by K dr_G with K = [alpha]x + [omega]x [omega]x, so d f_j = -R_j K dr_G / |g| and the
moment (R_j r_G) x f_j by [R_j r_G]x d f_j - [f_j]x R_j dr_G (j the two poses, averaged), then
projected like the twists' columns. A smoother that estimates dr_G once for the whole log (one
unknown shared by every interval, :class:`cablepose.smoothing.physics.DynamicsTerms`) leaves the
centre of mass's share out of the per-interval noise (``com_std_m`` = 0 in :func:`dynamics_sigmas`);
with only some components estimated (x and y, the smoother's default) the others' std enters each
row's noise through their exact linear effect (``com_pinned_std_m`` of :func:`dynamics_residual`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cablepose.models.kinematics import cable_kinematics
from cablepose.models.robot import Robot
from cablepose.models.rotations import skew
from cablepose.models.statics import GRAVITY_MPS2

__all__ = ["DynamicsResidual", "accelerations", "dynamics_sigmas", "dynamics_residual", "dynamics_residual_chain",
           "dynamics_rows"]

_G = float(np.linalg.norm(GRAVITY_MPS2))
_E_G = GRAVITY_MPS2 / _G


def _cross(a, b):
    return np.cross(a, b)


def accelerations(robot: Robot, twist0, twist1, dt_s, center_of_mass_m=None):
    """Midpoint kinematics of M intervals: (omega (M, 3), alpha (M, 3), a_G body (M, 3),
    tau_I = I alpha + omega x I omega (M, 3)) from the body twists [omega, v] at both ends;
    ``center_of_mass_m``: r_G (platform frame, default the robot file's)."""
    W0 = np.atleast_2d(np.asarray(twist0, dtype=float))
    W1 = np.atleast_2d(np.asarray(twist1, dtype=float))
    dt = np.broadcast_to(np.asarray(dt_s, dtype=float), (W0.shape[0],))[:, None]
    om = 0.5 * (W0[:, :3] + W1[:, :3])
    v = 0.5 * (W0[:, 3:] + W1[:, 3:])
    al = (W1[:, :3] - W0[:, :3]) / dt
    rG = robot.center_of_mass_m if center_of_mass_m is None else np.asarray(center_of_mass_m, dtype=float)
    aG = (W1[:, 3:] - W0[:, 3:]) / dt + _cross(om, v) + _cross(al, rG[None]) + _cross(om, _cross(om, rG[None]))
    I = robot.inertia_kg_m2
    tq = al @ I.T + _cross(om, om @ I.T)
    return om, al, aG, tq


def dynamics_sigmas(robot: Robot, omega, alpha, tau_inertial, f, com_std_m: float | None = None) -> np.ndarray:
    """(M, 6) std of the Newton-Euler rows per unit weight (force unitless, moment in m).

    Force: hypot(``statics_force_std_n`` / (m |g|), c (|alpha| + |omega|^2) / |g|) with c the
    centre of mass's isotropic std. Moment about P, axis a: sqrt((``statics_moment_std_nm`` /
    (m |g|))^2 + c^2 (|f|^2 - f_a^2) + s_I^2), with f the specific force per unit g (the
    covariance of (R dc) x f is c^2 (|f|^2 I - f f^T)) and s_I = sqrt((I_std (|alpha| +
    |omega|^2))^2 + (|tau_I| m_std / m)^2) / (m |g|) the inertial torque's. At rest this is
    :func:`cablepose.models.statics.statics_sigmas`. ``com_std_m``: c (default the robot file's
    ``center_of_mass_std_m``; 0 when the centre of mass is an estimated variable).
    """
    mg = robot.mass_kg * _G
    c = robot.center_of_mass_std_m if com_std_m is None else float(com_std_m)
    om2 = np.sum(np.asarray(omega) ** 2, axis=-1)
    acc = np.linalg.norm(alpha, axis=-1) + om2
    fs = np.hypot(robot.statics_force_std_n / mg, c * acc / _G)
    sI = np.hypot(robot.inertia_std_kg_m2 * acc,
                  np.linalg.norm(tau_inertial, axis=-1) * robot.mass_std_kg / robot.mass_kg) / mg
    f = np.asarray(f, dtype=float)
    ms = np.sqrt((robot.statics_moment_std_nm / mg) ** 2 + c**2 * np.maximum(np.sum(f * f, -1, keepdims=True) - f * f, 0)
                 + sI[:, None] ** 2)
    return np.concatenate([np.repeat(fs[:, None], 3, axis=1), ms], axis=1)


@dataclass(frozen=True, eq=False)
class DynamicsResidual:
    """Newton-Euler residual of M intervals: ``residual`` (M, 6 + n) unit-noise rows (6
    projected rows, then one negative-tension penalty per cable), ``jacobians`` (J_pose_k,
    J_twist_k, J_pose_k+1, J_twist_k+1), each (M, 6 + n, 6) (None unless asked), ``tensions_n``
    (M, n) the least-squares tensions, ``sigmas`` (M, 6) the noise used, ``penalty_std_n`` (M, n)
    the std of each cable's tension deficit used, ``valid`` (M,), ``com_jacobian`` (M, 6 + n, 3)
    the rows' derivative w.r.t. the centre-of-mass offset (None unless asked)."""

    residual: np.ndarray
    jacobians: tuple | None
    tensions_n: np.ndarray
    sigmas: np.ndarray
    valid: np.ndarray
    penalty_std_n: np.ndarray | None = None
    com_jacobian: np.ndarray | None = None


@dataclass(frozen=True, eq=False)
class _Geometry:
    """The pose-only parts of M poses: cables valid (M, n), wrench matrix W (M, 6, n) and its
    derivative w.r.t. the pose tangent (M, 6, n, 6) (None unless asked)."""

    valid: np.ndarray
    W: np.ndarray
    dW: np.ndarray | None

    def take(self, rows: slice) -> "_Geometry":
        return _Geometry(self.valid[rows], self.W[rows], None if self.dW is None else self.dW[rows])


def _geometry(robot, R, p, jac) -> _Geometry:
    kin = cable_kinematics(robot, R, p, jacobians=False, point_jacobians=jac)
    v = kin.exit_point_m - kin.attachment_m
    L = np.linalg.norm(v, axis=-1)
    t = v / L[..., None]
    Ra = kin.attachment_m - p[:, None, :]
    W = np.concatenate([t, np.cross(Ra, t)], axis=-1).transpose(0, 2, 1)
    return _Geometry(kin.valid, W, _dW(kin, t, L, Ra) if jac else None)


def _pose_parts(robot, R, aG, tq, rG):
    """Per pose and interval: the specific force f (M, 3), R r_G (M, 3) and w_hat (M, 6)."""
    mg = robot.mass_kg * _G
    f = _E_G[None] - (R @ aG[..., None])[..., 0] / _G
    RrG = R @ rG
    wh = np.concatenate([f, _cross(RrG, f) - (R @ tq[..., None])[..., 0] / mg], axis=1)
    return f, RrG, wh


def _com_dwh(R0, R1, f0, f1, RrG0, RrG1, al, om):
    """d w_hat / d dr_G (M, 6, 3) at a fixed wrench matrix: d a_G / d dr_G = K = [alpha]x +
    [omega]x [omega]x, so d f_j = -R_j K / |g| and the moment (R_j r_G) x f_j moves by
    [R_j r_G]x d f_j - [f_j]x R_j (j the two poses, averaged)."""
    K = skew(al) + skew(om) @ skew(om)
    dwh = np.zeros((R0.shape[0], 6, 3))
    for R, f, RrG in ((R0, f0, RrG0), (R1, f1, RrG1)):
        df = -R @ K / _G
        dwh[:, :3] += 0.5 * df
        dwh[:, 3:] += 0.5 * (skew(RrG) @ df - skew(f) @ R)
    return dwh


def _dW(kin, t, L, Ra):
    dv = kin.d_exit_point - kin.d_attachment
    dt = (dv - t[..., None] * (t[..., None, :] @ dv)) / L[..., None, None]
    dRa = kin.d_attachment.copy()
    dRa[..., 3:] = 0.0
    dm = np.cross(dRa, t[..., None], axis=2) + np.cross(Ra[..., None], dt, axis=2)
    return np.concatenate([dt, dm], axis=2).transpose(0, 2, 1, 3)  # (M, 6, n, 6)


def dynamics_residual_chain(robot: Robot, R, p, twist, dt_s, jacobians: bool = True, **options) -> DynamicsResidual:
    """:func:`dynamics_residual` of the N - 1 intervals between N consecutive states (R (N, 3, 3),
    p (N, 3), twist (N, 6), dt_s (N - 1,)), each pose's cable geometry (and its derivative)
    computed once instead of once per interval end; ``options`` as ``dynamics_residual``'s."""
    R = np.asarray(R, dtype=float).reshape(-1, 3, 3)
    p = np.asarray(p, dtype=float).reshape(-1, 3)
    W = np.asarray(twist, dtype=float).reshape(-1, 6)
    with np.errstate(invalid="ignore", divide="ignore"):
        g = _geometry(robot, R, p, jacobians)
    return dynamics_residual(robot, R[:-1], p[:-1], W[:-1], R[1:], p[1:], W[1:], dt_s, jacobians=jacobians,
                             _geometries=(g.take(slice(None, -1)), g.take(slice(1, None))), **options)


def dynamics_residual(robot: Robot, R0, p0, twist0, R1, p1, twist1, dt_s, jacobians: bool = True,
                      tension_floor_n: float = 0.0, penalty_std_n: float | None = None,
                      sigmas=None, correlation_s: float = 0.0, com_offset_m=None, com_jacobian: bool = False,
                      com_std_m: float | None = None, penalty_com_std_m: float | None = None,
                      com_pinned_std_m=None, _geometries=None) -> DynamicsResidual:
    """Newton-Euler residual between states k (R0, p0, twist0) and k+1 (R1, p1, twist1), dt_s
    apart (module docstring; M intervals). ``sigmas`` (M, 6): the noise to use (default
    :func:`dynamics_sigmas` at these states), or (M, 6 + n): that noise and then each cable's
    ``penalty_std_n`` (both held, e.g. through a solve). ``penalty_std_n``: the tension deficit
    counted as one std, N (a scalar or (M, n)); default the least-squares tension's own std under
    the wrench noise, m |g| sqrt(diag(G^-1)) with G the whitened wrench matrix's Gram matrix, at
    least the interval's force std m |g| sigma_f (the tension is an estimate: on the prototype's
    swing its std is 4-43x, median 20x, the force std; a deficit counted in the force std alone
    made the one-sided penalty dominate the cost by 1000x at the smoother's starting twists and
    its Gauss-Newton steps overshoot). ``correlation_s``: the model error's correlation time; an
    interval shorter than it gets the noise (when not held) times sqrt(correlation_s / dt), so
    that a log sampled faster than 1 / correlation_s gets no more information per second from
    these rows (a wrong centre of mass or an unmodelled push is one error over many short
    intervals, not independent ones). ``com_offset_m`` (3,): dr_G added to the robot file's centre
    of mass (platform frame); ``com_jacobian``: also d residual / d dr_G (``com_jacobian`` of the
    result, needs ``jacobians``); ``com_std_m``: the centre-of-mass std in the noise (default the
    file's; 0 when dr_G is estimated); ``penalty_com_std_m``: the one the default tension-deficit
    std counts (default ``com_std_m``; the smoother that estimates dr_G keeps the file's here: a
    cable at the slack boundary is where the model is least sure, and a deficit counted in the
    tighter noise let a few newtons of it on the simulator's quasi-static log, whose truth hangs
    on a cable at -2.5 to 0 N for 60% of the rows, pull the offset 5 std off).
    ``com_pinned_std_m`` (3,): with ``com_std_m`` = 0 and only some components of dr_G estimated
    (x and y, the smoother's default), the std of the others (e.g. (0, 0, c)): each row's noise
    (when not held) gets their exact linear effect, sum_a (c_a d w_hat_r / d dr_G,a)^2 (the
    columns of ``com_jacobian`` before the tensions' elimination), not the isotropic bound of
    :func:`dynamics_sigmas`. Invalid intervals carry NaN rows."""
    R0 = np.asarray(R0, dtype=float).reshape(-1, 3, 3)
    R1 = np.asarray(R1, dtype=float).reshape(-1, 3, 3)
    p0 = np.asarray(p0, dtype=float).reshape(-1, 3)
    p1 = np.asarray(p1, dtype=float).reshape(-1, 3)
    W0 = np.asarray(twist0, dtype=float).reshape(-1, 6)
    W1 = np.asarray(twist1, dtype=float).reshape(-1, 6)
    M, n = R0.shape[0], robot.n_cables
    if n >= 6:
        raise ValueError(f"dynamics: a robot with {n} >= 6 cables balances any wrench; the Newton-Euler rows add no "
                         "equation once the tensions are eliminated (they are for underactuated robots)")
    dt = np.broadcast_to(np.asarray(dt_s, dtype=float), (M,))
    mg = robot.mass_kg * _G
    rG = robot.center_of_mass_m + (0.0 if com_offset_m is None else np.asarray(com_offset_m, dtype=float).reshape(3))
    om, al, aG, tq = accelerations(robot, W0, W1, dt, rG)
    with np.errstate(invalid="ignore", divide="ignore"):
        g0, g1 = ((_geometry(robot, R0, p0, jacobians), _geometry(robot, R1, p1, jacobians)) if _geometries is None
                  else _geometries)
        f0, RrG0, wh0 = _pose_parts(robot, R0, aG, tq, rG)
        f1, RrG1, wh1 = _pose_parts(robot, R1, aG, tq, rG)
        Wm = 0.5 * (g0.W + g1.W)
        wh = 0.5 * (wh0 + wh1)
        held = None if sigmas is None else np.asarray(sigmas, dtype=float)
        if held is not None and held.shape[-1] == 6 + n:
            held = np.broadcast_to(held, (M, 6 + n))
            sig, penalty_std_n = held[:, :6], held[:, 6:]
        else:
            sig = dynamics_sigmas(robot, om, al, tq, 0.5 * (f0 + f1), com_std_m) if held is None else \
                np.broadcast_to(held, (M, 6))
            if held is None and com_pinned_std_m is not None:
                # the offset's components not estimated: their exact linear effect on each row
                pin = np.asarray(com_pinned_std_m, dtype=float).reshape(3)
                if np.any(pin > 0):
                    dc = _com_dwh(R0, R1, f0, f1, RrG0, RrG1, al, om) * pin[None, None, :]
                    sig = np.sqrt(sig * sig + np.sum(dc * dc, axis=2))
            if held is None and correlation_s > 0:
                sig = sig * np.sqrt(np.maximum(1.0, correlation_s / dt))[:, None]
        S = 1.0 / sig
        Wt = S[:, :, None] * Wm
        sw = S * wh
        G = Wt.transpose(0, 2, 1) @ Wt
        ok = g0.valid.all(axis=1) & g1.valid.all(axis=1) & np.isfinite(G).all(axis=(1, 2)) & np.isfinite(sw).all(1)
        Gs = np.where(ok[:, None, None], G, np.eye(n))
        # one inverse serves every solve with G below; an ill-conditioned G (Frobenius condition
        # number ||G|| ||G^-1|| >= 1e12, at most n times the 2-norm one) makes the interval invalid
        with np.errstate(all="ignore"):
            Ginv = np.linalg.inv(Gs)
        cond = np.sqrt(np.sum(Gs * Gs, axis=(1, 2)) * np.sum(Ginv * Ginv, axis=(1, 2)))
        ok &= np.isfinite(cond) & (cond < 1e12)
        Gs = np.where(ok[:, None, None], Gs, np.eye(n))
        Ginv = np.where(ok[:, None, None], Ginv, np.eye(n))
        if penalty_std_n is None:
            # the deficit counted in the least-squares tension's own std (N; at rest the statics')
            Gi_diag = np.diagonal(Ginv, axis1=1, axis2=2)
            sig_p = sig
            if penalty_com_std_m is not None and held is None and penalty_com_std_m != com_std_m:
                sig_p = dynamics_sigmas(robot, om, al, tq, 0.5 * (f0 + f1), penalty_com_std_m)
                if correlation_s > 0:
                    sig_p = sig_p * np.sqrt(np.maximum(1.0, correlation_s / dt))[:, None]
                Wp_ = Wm / sig_p[:, :, None]
                Gp = np.where(ok[:, None, None], Wp_.transpose(0, 2, 1) @ Wp_, np.eye(n))
                with np.errstate(all="ignore"):
                    Gi_diag = np.diagonal(np.linalg.inv(Gp), axis1=1, axis2=2)
            s_pen = mg * np.maximum(np.sqrt(np.maximum(Gi_diag, 0.0)), sig_p[:, :1])
        else:
            s_pen = np.broadcast_to(np.asarray(penalty_std_n, dtype=float), (M, n)).copy()
        WtT = Wt.transpose(0, 2, 1)
        x = -(Ginv @ (WtT @ np.where(ok[:, None], sw, 0.0)[..., None]))[..., 0]
        e = sw + (Wt @ x[..., None])[..., 0]
        tau = mg * x
        deficit = tension_floor_n - tau
        active = deficit > 0
        res = np.concatenate([e, np.where(active, deficit / s_pen, 0.0)], axis=1)
        res[~ok] = np.nan
        tau[~ok] = np.nan
        if not jacobians and not com_jacobian:
            return DynamicsResidual(res, None, tau, sig, ok, s_pen)
        I3 = np.eye(3)
        Wtn = np.where(ok[:, None, None], Wt, 0.0)
        WtnT = Wtn.transpose(0, 2, 1)

        def project(u):
            """(de, dx) for a change u of S w_hat (M, 6, 6) at a fixed wrench matrix (twists)."""
            Gi = Ginv @ (WtnT @ u)
            return u - Wtn @ Gi, -Gi

        def finish(de, dx):
            Jp = np.where(active[..., None], -(mg / s_pen)[:, :, None] * dx, 0.0)
            J = np.concatenate([de, Jp], axis=1)
            J[~ok] = np.nan
            return J

        Jposes, Jtw = [None, None], [None, None]
        if jacobians:  # the poses' and twists' columns
            Jposes = []
            e0 = np.where(ok[:, None], e, 0.0)
            for R, geo, f, RrG in ((R0, g0, f0, RrG0), (R1, g1, f1, RrG1)):
                dWt = 0.5 * S[:, :, None, None] * geo.dW
                dwh = np.zeros((M, 6, 6))
                df = R @ skew(aG) / _G  # d f / d omega_pose (M, 3, 3)
                dwh[:, :3, :3] = df
                dwh[:, 3:, :3] = (skew(f) @ R @ skew(rG)[None] + skew(RrG) @ df + R @ skew(tq) / mg)
                u = S[:, :, None] * (0.5 * dwh) + (x[:, None, None, :] @ dWt)[:, :, 0, :]
                rhs = WtnT @ u + (dWt.transpose(0, 2, 3, 1) @ e0[:, None, :, None])[..., 0]
                Gi = Ginv @ rhs
                de = u - Wtn @ Gi
                Jposes.append(finish(de, -Gi))
            # twists: d a_G^b and d tau_I w.r.t. [omega_j, v_j] (j = k: sign -1, j = k+1: +1)
            v = 0.5 * (W0[:, 3:] + W1[:, 3:])
            Iner = robot.inertia_kg_m2
            omrG = _cross(om, rG[None])
            Rsum = R0 + R1
            Jtw = []
            for sgn in (-1.0, 1.0):
                c = (sgn / dt)[:, None, None]
                daG = np.zeros((M, 3, 6))
                daG[:, :, :3] = -0.5 * skew(v) - c * skew(rG)[None] + 0.5 * (-skew(omrG) - skew(om) @ skew(rG)[None])
                daG[:, :, 3:] = c * I3 + 0.5 * skew(om)
                dtq = np.zeros((M, 3, 6))
                dtq[:, :, :3] = c * Iner[None] + 0.5 * (-skew(om @ Iner.T) + skew(om) @ Iner[None])
                dwh = np.zeros((M, 6, 6))
                df0 = -R0 @ daG / _G
                df1 = -R1 @ daG / _G
                dwh[:, :3] = 0.5 * (df0 + df1)
                dwh[:, 3:] = 0.5 * (skew(RrG0) @ df0 + skew(RrG1) @ df1 - Rsum @ dtq / mg)
                de, dx = project(S[:, :, None] * dwh)
                Jtw.append(finish(de, dx))
        Jc = None
        if com_jacobian:
            de, dx = project(S[:, :, None] * _com_dwh(R0, R1, f0, f1, RrG0, RrG1, al, om))
            Jc = finish(de, dx)
    jac = (Jposes[0], Jtw[0], Jposes[1], Jtw[1]) if jacobians else None
    return DynamicsResidual(res, jac, tau, sig, ok, s_pen, Jc)


def dynamics_rows(robot: Robot) -> int:
    """Rows of :func:`dynamics_residual`: 6 projected Newton-Euler rows and one penalty row per cable."""
    return 6 + robot.n_cables
