"""Compiled (numba) kernels of the direct-kinematics hot paths, equal to the numpy reference.

* :func:`pose_model` - h(zeta), its Jacobian w.r.t. the Pose3 tangent [omega, v] and the
  valid mask at one pose: cable lengths (eq. 3), swivel angles (eq. 1) through the tangency
  angles (eq. 2), and roll/pitch/yaw. The formulas of
  :func:`cablepose.models.kinematics.cable_kinematics` and
  :func:`cablepose.models.measurements.predict` (the reference; tests hold them equal to
  1e-12), with two trigonometric shortcuts that are exact identities: r (1 + cos psi) and
  r sin psi from q = tan(psi / 2), and the cos/sin/tan of roll and pitch from R's entries.
* :func:`sample_gauss_newton` - the whole Gauss-Newton of one sample of the per-sample path
  (:func:`cablepose.solvers.dk.solve_sample`, grouping ``"jacobian"``, no robust loss): the same
  checks in the same order (validity, the exact condition number s_max / s_min of the whitened
  Jacobian, ITCs by :func:`cablepose.solvers.termination.stop_code`), the step as the least-squares
  solution from that one SVD (the problem GTSAM's QR solves for one ``JacobianFactor``), GTSAM's
  retract, and the covariance (J^T Q^-1 J)^-1 at the stop.
* :func:`gauss_newton_rows` - the whole batch Gauss-Newton of
  :func:`cablepose.solvers.batch._solve_rows` (eq. 12 on the tangent with GTSAM's retract,
  :func:`cablepose.models.lie.retract`; the ITC rule of
  :func:`cablepose.solvers.termination.stop_codes`; the inverse of J^T Q^-1 J from its Cholesky
  factor (:func:`gram_inverse`); the cheap 1-norm rank bracket with exact eigenvalues (Jacobi)
  only where needed; the reported condition number of a stopped row from the
  tridiagonal eigenvalues (:func:`tridiagonal_condition`, 3x cheaper than Jacobi) where the bracket
  proves it small, else Jacobi; the covariance (J^T Q^-1 J)^-1 and the std limits), one row at a
  time without temporaries. Unweighted least squares only (no robust loss: the numpy path
  serves those).

Import this module lazily (it imports numba: ``cablepose --help`` must not pay for it); the
functions are compiled once per machine (``cache=True``). :func:`available` says whether
numba can be imported.
"""

from __future__ import annotations

import weakref

import numpy as np

from cablepose.models.calibration import CompiledPrediction
from cablepose.models import statics as _statics_model
from cablepose.models.measurements import PoseModelCache
from cablepose.models.robot import Robot

__all__ = ["available", "resolve", "geometry_cached", "pose_model", "gauss_newton_rows", "allocate_rows", "sample_gauss_newton",
           "sample_gauss_newton_args", "sample_gn_run", "SAMPLE_CODES", "KERNELS",
           "sample_gauss_newton_statics_gated", "statics_gated_args", "sample_gn_statics_gated", "NO_SIGMAS",
           "statics_residual_rows"]

KERNELS = ("numba", "numpy")


def available() -> bool:
    """True when numba can be imported (the compiled kernels can run)."""
    return numba is not None


def resolve(kernel: str | None) -> str:
    """``None`` -> ``"numba"`` when numba is importable, else ``"numpy"``; validates the name."""
    if kernel is None:
        return "numba" if available() else "numpy"
    if kernel not in KERNELS:
        raise ValueError(f"kernel: expected one of {KERNELS} or None, got {kernel!r}")
    if kernel == "numba" and not available():
        raise ValueError("kernel='numba' needs the numba package (pip install 'numba>=0.59'); use kernel='numpy'")
    return kernel


def _geometry(robot: Robot):
    ax = np.asarray(robot.pulley_axes_world, dtype=float)
    c = np.ascontiguousarray
    return (c(robot.attachments_m, dtype=float), c(robot.entry_points_m, dtype=float), c(ax[:, 0]), c(ax[:, 1]),
            c(ax[:, 2]), c(robot.radii_m, dtype=float))


try:
    import numba
except ImportError:  # the numpy path serves everything
    numba = None


#: ``gauss_newton_rows`` takes the condition number of a stopped row from the tridiagonal
#: eigenvalues (:func:`tridiagonal_condition`) where the 1-norm bracket proves cond(J^T Q^-1 J)
#: <= this (their error, a few eps cond(H) relative, then stays below 1e-9), else from Jacobi.
FAST_COND = 1e6


def _compiled():
    if numba is None:
        raise ValueError("kernel='numba' needs the numba package (pip install 'numba>=0.59'); use kernel='numpy'")
    return model_one, rows


if numba is not None:

    @numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
    def model(R, p, A, D, X, Y, Zx, rad, h, J, valid):
        """h (m,), J (m, 6) and valid (m,) at the pose (R, p): eqs. 1-3 and the attitude."""
        n = A.shape[0]
        pi = np.pi
        for i in range(n):
            a0 = p[0] + R[0, 0] * A[i, 0] + R[0, 1] * A[i, 1] + R[0, 2] * A[i, 2]
            a1 = p[1] + R[1, 0] * A[i, 0] + R[1, 1] * A[i, 1] + R[1, 2] * A[i, 2]
            a2 = p[2] + R[2, 0] * A[i, 0] + R[2, 1] * A[i, 1] + R[2, 2] * A[i, 2]
            h0, h1, h2 = a0 - D[i, 0], a1 - D[i, 1], a2 - D[i, 2]
            rx = h0 * X[i, 0] + h1 * X[i, 1] + h2 * X[i, 2]
            ry = h0 * Y[i, 0] + h1 * Y[i, 1] + h2 * Y[i, 2]
            rz = h0 * Zx[i, 0] + h1 * Zx[i, 1] + h2 * Zx[i, 2]
            r = rad[i]
            sigma = np.arctan2(ry, rx)
            ru = np.hypot(rx, ry)
            cs, sn = rx / ru, ry / ru
            t = rz / ru
            disc = t * t + 1.0 - 2.0 * r / ru
            ok = (ru > 0) and (disc > 0) and np.isfinite(disc)
            S = np.sqrt(disc) if ok else np.nan
            q = t + S
            psi = 2.0 * np.arctan(q)
            u0 = cs * X[i, 0] + sn * Y[i, 0]
            u1 = cs * X[i, 1] + sn * Y[i, 1]
            u2 = cs * X[i, 2] + sn * Y[i, 2]
            # psi = 2 atan(q): r (1 + cos psi) = 2 r / (1 + q^2), r sin psi = 2 r q / (1 + q^2)
            # (no cos/sin: equal to rounding)
            k_u = 2.0 * r / (1.0 + q * q)
            k_z = k_u * q
            b0 = D[i, 0] + k_u * u0 + k_z * Zx[i, 0]
            b1 = D[i, 1] + k_u * u1 + k_z * Zx[i, 1]
            b2 = D[i, 2] + k_u * u2 + k_z * Zx[i, 2]
            e0, e1, e2 = a0 - b0, a1 - b1, a2 - b2
            L = np.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
            h[i] = r * (pi - psi) + L
            h[n + i] = sigma if ok else np.nan
            valid[i] = ok
            valid[n + i] = ok
            ru2 = ru * ru
            # gradients w.r.t. a_i of l_i (the wrapped-arc term cancels) and sigma_i; the Jacobian
            # rows are g^T da/dxi = [a' x g_b, g_b] with g_b = R^T g
            for k in range(2):
                if k == 0:
                    g0, g1, g2 = e0 / L, e1 / L, e2 / L
                else:
                    g0 = (rx * Y[i, 0] - ry * X[i, 0]) / ru2
                    g1 = (rx * Y[i, 1] - ry * X[i, 1]) / ru2
                    g2 = (rx * Y[i, 2] - ry * X[i, 2]) / ru2
                gb0 = g0 * R[0, 0] + g1 * R[1, 0] + g2 * R[2, 0]
                gb1 = g0 * R[0, 1] + g1 * R[1, 1] + g2 * R[2, 1]
                gb2 = g0 * R[0, 2] + g1 * R[1, 2] + g2 * R[2, 2]
                row = i + k * n
                J[row, 0] = A[i, 1] * gb2 - A[i, 2] * gb1
                J[row, 1] = A[i, 2] * gb0 - A[i, 0] * gb2
                J[row, 2] = A[i, 0] * gb1 - A[i, 1] * gb0
                J[row, 3] = gb0
                J[row, 4] = gb1
                J[row, 5] = gb2
        # attitude (rotations.rpy_from_rotation, rpy_jacobian)
        c = np.hypot(R[2, 1], R[2, 2])
        roll = np.arctan2(R[2, 1], R[2, 2])
        pitch = np.arctan2(-R[2, 0], c)
        yaw = np.arctan2(R[1, 0], R[0, 0])
        o = 2 * n
        h[o], h[o + 1], h[o + 2] = roll, pitch, yaw
        # cos, sin and tan of roll and pitch from R itself (no trigonometric calls; equal to
        # rounding): cos(pitch) = c / |R[2]|, tan(pitch) = -R20 / c, (cos, sin)(roll) = (R22, R21) / c
        nrm = np.hypot(R[2, 0], c)
        ok = c / nrm > 1e-9
        valid[o] = ok
        valid[o + 1] = ok
        valid[o + 2] = ok
        if c > 0.0:
            cr, sr = R[2, 2] / c, R[2, 1] / c
        else:
            cr, sr = 1.0, 0.0
        tp = -R[2, 0] / c
        inv_cp = nrm / c
        for j in range(6):
            J[o, j] = 0.0
            J[o + 1, j] = 0.0
            J[o + 2, j] = 0.0
        J[o, 0] = 1.0
        J[o, 1] = sr * tp
        J[o, 2] = cr * tp
        J[o + 1, 1] = cr
        J[o + 1, 2] = -sr
        J[o + 2, 1] = sr * inv_cp
        J[o + 2, 2] = cr * inv_cp

    @numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
    def statics_model(R, p, A, D, X, Y, Zx, rad, rG, Sst, mg, floor, s_pen, e, Js, tau):
        """The statics residual of :func:`cablepose.models.statics.statics_residual` at (R, p):
        e (6 + n,), Js (6 + n, 6), tau (n,) (N); returns False where the cable model is invalid
        or Wt^T Wt is not positive definite (e, Js NaN)."""
        G = np.empty((A.shape[0], A.shape[0]))
        return statics_model_gram(R, p, A, D, X, Y, Zx, rad, rG, Sst, mg, floor, s_pen, e, Js, tau, G)

    @numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
    def statics_model_gram(R, p, A, D, X, Y, Zx, rad, rG, Sst, mg, floor, s_pen, e, Js, tau, G):
        """:func:`statics_model`, and G (n, n) = Wt^T Wt, the whitened wrench matrix's Gram matrix,
        written where the cable model is valid."""
        Wt, dWt, M, da, C, x, Yk, sw, u6 = statics_scratch(A.shape[0])
        return statics_model_into(R, p, A, D, X, Y, Zx, rad, rG, Sst, mg, floor, s_pen, e, Js, tau, G, True,
                                  Wt, dWt, M, da, C, x, Yk, sw, u6)

    @numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
    def statics_scratch(n):
        """The work arrays of :func:`statics_model_into` for n cables (allocated once per pass of
        many poses)."""
        return (np.empty((6, n)), np.empty((6, n, 6)), np.empty((3, 3)), np.empty((3, 6)), np.empty((n, n)),
                np.empty(n), np.empty(n), np.empty(6), np.empty((6, 6)))

    @numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
    def statics_model_into(R, p, A, D, X, Y, Zx, rad, rG, Sst, mg, floor, s_pen, e, Js, tau, G, jac,
                           Wt, dWt, M, da, C, x, Yk, sw, u6):
        """:func:`statics_model_gram` on the work arrays of :func:`statics_scratch`; without
        ``jac`` only e and tau (Js untouched; the same operations for them, so the same values)."""
        n = A.shape[0]
        for i in range(n):
            a0 = p[0] + R[0, 0] * A[i, 0] + R[0, 1] * A[i, 1] + R[0, 2] * A[i, 2]
            a1 = p[1] + R[1, 0] * A[i, 0] + R[1, 1] * A[i, 1] + R[1, 2] * A[i, 2]
            a2 = p[2] + R[2, 0] * A[i, 0] + R[2, 1] * A[i, 1] + R[2, 2] * A[i, 2]
            h0, h1, h2 = a0 - D[i, 0], a1 - D[i, 1], a2 - D[i, 2]
            rx = h0 * X[i, 0] + h1 * X[i, 1] + h2 * X[i, 2]
            ry = h0 * Y[i, 0] + h1 * Y[i, 1] + h2 * Y[i, 2]
            rz = h0 * Zx[i, 0] + h1 * Zx[i, 1] + h2 * Zx[i, 2]
            r = rad[i]
            ru = np.hypot(rx, ry)
            cs, sn = rx / ru, ry / ru
            t = rz / ru
            disc = t * t + 1.0 - 2.0 * r / ru
            if not ((ru > 0) and (disc > 0) and np.isfinite(disc)):
                e[:] = np.nan
                Js[:, :] = np.nan
                tau[:] = np.nan
                return False
            Sq = np.sqrt(disc)
            q = t + Sq
            k_u = 2.0 * r / (1.0 + q * q)
            k_z = k_u * q
            u = (cs * X[i, 0] + sn * Y[i, 0], cs * X[i, 1] + sn * Y[i, 1], cs * X[i, 2] + sn * Y[i, 2])
            w = (cs * Y[i, 0] - sn * X[i, 0], cs * Y[i, 1] - sn * X[i, 1], cs * Y[i, 2] - sn * X[i, 2])
            v0 = D[i, 0] + k_u * u[0] + k_z * Zx[i, 0] - a0
            v1 = D[i, 1] + k_u * u[1] + k_z * Zx[i, 1] - a1
            v2 = D[i, 2] + k_u * u[2] + k_z * Zx[i, 2] - a2
            L = np.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
            t0, t1, t2 = v0 / L, v1 / L, v2 / L
            Ra0, Ra1, Ra2 = a0 - p[0], a1 - p[1], a2 - p[2]
            Wt[0, i], Wt[1, i], Wt[2, i] = t0, t1, t2
            Wt[3, i] = Ra1 * t2 - Ra2 * t1
            Wt[4, i] = Ra2 * t0 - Ra0 * t2
            Wt[5, i] = Ra0 * t1 - Ra1 * t0
            if not jac:
                continue
            # db/da = k_u w dsigma/da^T + (dk_u/dq u + dk_z/dq z) dq/da^T; M = db/da - I
            ru2 = ru * ru
            dk_u = -4.0 * r * q / ((1.0 + q * q) * (1.0 + q * q))
            dk_z = k_u + q * dk_u
            for c in range(3):
                gs = (rx * Y[i, c] - ry * X[i, c]) / ru2
                dtc = Zx[i, c] / ru - (rz / ru2) * u[c]
                dq = dtc + (t * dtc + (r / ru2) * u[c]) / Sq
                for b in range(3):
                    M[b, c] = k_u * w[b] * gs + (dk_u * u[b] + dk_z * Zx[i, b]) * dq - (1.0 if b == c else 0.0)
            # da/dxi = [R (e_k x a'), R e_k] (= [-R [a']x, R])
            for k in range(3):
                ex0 = (0.0 if k == 0 else (A[i, 2] if k == 1 else -A[i, 1]))
                ex1 = (-A[i, 2] if k == 0 else (0.0 if k == 1 else A[i, 0]))
                ex2 = (A[i, 1] if k == 0 else (-A[i, 0] if k == 1 else 0.0))
                for b in range(3):
                    da[b, k] = R[b, 0] * ex0 + R[b, 1] * ex1 + R[b, 2] * ex2
                    da[b, 3 + k] = R[b, k]
            for k in range(6):
                dv0 = M[0, 0] * da[0, k] + M[0, 1] * da[1, k] + M[0, 2] * da[2, k]
                dv1 = M[1, 0] * da[0, k] + M[1, 1] * da[1, k] + M[1, 2] * da[2, k]
                dv2 = M[2, 0] * da[0, k] + M[2, 1] * da[1, k] + M[2, 2] * da[2, k]
                tdv = t0 * dv0 + t1 * dv1 + t2 * dv2
                dt0, dt1, dt2 = (dv0 - t0 * tdv) / L, (dv1 - t1 * tdv) / L, (dv2 - t2 * tdv) / L
                if k < 3:
                    dr0, dr1, dr2 = da[0, k], da[1, k], da[2, k]
                else:
                    dr0, dr1, dr2 = 0.0, 0.0, 0.0
                dWt[0, i, k] = dt0
                dWt[1, i, k] = dt1
                dWt[2, i, k] = dt2
                dWt[3, i, k] = dr1 * t2 - dr2 * t1 + Ra1 * dt2 - Ra2 * dt1
                dWt[4, i, k] = dr2 * t0 - dr0 * t2 + Ra2 * dt0 - Ra0 * dt2
                dWt[5, i, k] = dr0 * t1 - dr1 * t0 + Ra0 * dt1 - Ra1 * dt0
        for rr in range(6):
            for i in range(n):
                Wt[rr, i] *= Sst[rr]
                if jac:
                    for k in range(6):
                        dWt[rr, i, k] *= Sst[rr]
        # s_w = S [-e_z; (R r_G) x (-e_z)] and its Jacobian (rotation columns only)
        g0 = R[0, 0] * rG[0] + R[0, 1] * rG[1] + R[0, 2] * rG[2]
        g1 = R[1, 0] * rG[0] + R[1, 1] * rG[1] + R[1, 2] * rG[2]
        for rr in range(6):
            sw[rr] = 0.0
        sw[2] = -Sst[2]
        sw[3] = -g1 * Sst[3]
        sw[4] = g0 * Sst[4]
        for rr in range(6):
            for k in range(6):
                u6[rr, k] = 0.0
        for k in range(3 if jac else 0):
            ex0 = (0.0 if k == 0 else (rG[2] if k == 1 else -rG[1]))
            ex1 = (-rG[2] if k == 0 else (0.0 if k == 1 else rG[0]))
            ex2 = (rG[1] if k == 0 else (-rG[0] if k == 1 else 0.0))
            d0 = R[0, 0] * ex0 + R[0, 1] * ex1 + R[0, 2] * ex2
            d1 = R[1, 0] * ex0 + R[1, 1] * ex1 + R[1, 2] * ex2
            u6[3, k] = -d1 * Sst[3]
            u6[4, k] = d0 * Sst[4]
        # G = Wt^T Wt, Cholesky G = C C^T
        for a in range(n):
            for b in range(a, n):
                acc = 0.0
                for rr in range(6):
                    acc += Wt[rr, a] * Wt[rr, b]
                G[a, b] = acc
                G[b, a] = acc
        gmax = 0.0
        for a in range(n):
            gmax = max(gmax, G[a, a])
        if not chol_factor(G, C, 1e-12 * gmax):
            e[:] = np.nan
            Js[:, :] = np.nan
            tau[:] = np.nan
            return False
        # x = -G^-1 Wt^T s_w
        for a in range(n):
            acc = 0.0
            for rr in range(6):
                acc += Wt[rr, a] * sw[rr]
            x[a] = -acc
        chol_solve(C, x)
        for rr in range(6):
            acc = sw[rr]
            for a in range(n):
                acc += Wt[rr, a] * x[a]
            e[rr] = acc
        # u = ds_w + dWt x; Y = G^-1 (Wt^T u + dWt^T e); de = u - Wt Y; dx = -Y
        for rr in range(6 if jac else 0):
            for k in range(6):
                acc = u6[rr, k]
                for a in range(n):
                    acc += dWt[rr, a, k] * x[a]
                u6[rr, k] = acc
        for k in range(6 if jac else 0):
            for a in range(n):
                acc = 0.0
                for rr in range(6):
                    acc += Wt[rr, a] * u6[rr, k] + dWt[rr, a, k] * e[rr]
                Yk[a] = acc
            chol_solve(C, Yk)
            for rr in range(6):
                acc = u6[rr, k]
                for a in range(n):
                    acc -= Wt[rr, a] * Yk[a]
                Js[rr, k] = acc
            for a in range(n):
                ti = mg * x[a]
                if floor - ti > 0.0:
                    Js[6 + a, k] = (mg / s_pen) * Yk[a]
                else:
                    Js[6 + a, k] = 0.0
        for a in range(n):
            ti = mg * x[a]
            tau[a] = ti
            e[6 + a] = (floor - ti) / s_pen if floor - ti > 0.0 else 0.0
        return True

    @numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
    def chol_factor(G, C, floor):
        """The Cholesky factor of the symmetric G (n, n) into C: lower triangular, C C^T = G, its
        upper triangle zero. False at the first pivot not above ``floor`` (C then incomplete)."""
        n = G.shape[0]
        for a in range(n):
            for b in range(n):
                C[a, b] = 0.0
        for a in range(n):
            acc = G[a, a]
            for b in range(a):
                acc -= C[a, b] * C[a, b]
            if not (acc > floor):
                return False
            C[a, a] = np.sqrt(acc)
            for c in range(a + 1, n):
                acc2 = G[c, a]
                for b in range(a):
                    acc2 -= C[c, b] * C[a, b]
                C[c, a] = acc2 / C[a, a]
        return True

    @numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
    def chol_solve(C, b):
        """b <- (C C^T)^-1 b in place (C lower triangular)."""
        n = C.shape[0]
        for a in range(n):
            acc = b[a]
            for c in range(a):
                acc -= C[a, c] * b[c]
            b[a] = acc / C[a, a]
        for a in range(n - 1, -1, -1):
            acc = b[a]
            for c in range(a + 1, n):
                acc -= C[c, a] * b[c]
            b[a] = acc / C[a, a]

    @numba.njit(cache=True, nogil=True, error_model="numpy")
    def second_derivative_rows(t, z, half, stride, scale):
        """The compiled twin of ``models.statics._local_second_derivative`` (the same local
        quadratic fits, ``scale`` its ``_fit_scale``): every row's moments summed in one pass and
        the 3 x 3 normal equations' last row of the inverse by cofactors; (d2 (N,), s (N,))."""
        N = t.shape[0]
        K = (2 * half) // stride + 1
        d2 = np.empty(N)
        s = np.empty(N)
        sc2 = scale * scale
        for i in range(N):
            zi = z[i] if np.isfinite(z[i]) else 0.0
            m0 = m1 = m2 = m3 = m4 = 0.0
            b0 = b1 = b2 = 0.0
            cnt = 0
            for q in range(K):
                j = i - half + q * stride
                if j < 0 or j >= N or not np.isfinite(z[j]):
                    continue
                tau = (t[j] - t[i]) / scale
                dz = z[j] - zi
                t2 = tau * tau
                m0 += 1.0
                m1 += tau
                m2 += t2
                m3 += t2 * tau
                m4 += t2 * t2
                b0 += dz
                b1 += dz * tau
                b2 += dz * t2
                cnt += 1
            c00 = m2 * m4 - m3 * m3
            c01 = m2 * m3 - m1 * m4
            c02 = m1 * m3 - m2 * m2
            det = m0 * c00 + m1 * c01 + m2 * c02
            if cnt >= 4 and np.abs(det) > 1e-12 * max(m0, 1.0) ** 3:
                i20 = c02 / det
                i21 = (m1 * m2 - m0 * m3) / det
                i22 = (m0 * m2 - m1 * m1) / det
                d2[i] = 2.0 * (i20 * b0 + i21 * b1 + i22 * b2) / sc2
                s[i] = 2.0 * np.sqrt(max(i22, 0.0)) / sc2
            else:
                d2[i] = np.nan
                s[i] = np.inf
        return d2, s

    @numba.njit(cache=True, nogil=True, error_model="numpy")
    def statics_one(R, p, A, D, X, Y, Zx, rad, rG, Sst, mg, floor, s_pen):
        n = A.shape[0]
        e = np.empty(6 + n)
        Js = np.empty((6 + n, 6))
        tau = np.empty(n)
        ok = statics_model(R, p, A, D, X, Y, Zx, rad, rG, Sst, mg, floor, s_pen, e, Js, tau)
        return ok, e, Js, tau

    @numba.njit(cache=True, nogil=True, error_model="numpy")
    def model_one(R, p, A, D, X, Y, Zx, rad):
        m = 2 * A.shape[0] + 3
        h = np.empty(m)
        J = np.empty((m, 6))
        valid = np.empty(m, dtype=np.bool_)
        model(R, p, A, D, X, Y, Zx, rad, h, J, valid)
        return h, J, valid

    @numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
    def retract_candidate(R, p, dxi, Wm, W2, dR, dp, pnew, R2):
        """GTSAM's retract T Exp(dxi) (lie.retract) of (R, p) into (R2, pnew), not committed;
        returns (every entry finite, |pnew|^2). Wm, W2, dR, dp: workspace (3, 3) x 3 and (3,)."""
        w0, w1, w2 = dxi[0], dxi[1], dxi[2]
        theta = np.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
        if theta < 1e-4:
            cA = 1.0 - theta ** 2 / 6.0
            cB = 0.5 - theta ** 2 / 24.0
            cC = 1.0 / 6.0 - theta ** 2 / 120.0
        else:
            t2 = theta * theta
            cA = np.sin(theta) / theta
            cB = (1.0 - np.cos(theta)) / t2
            cC = (theta - np.sin(theta)) / (t2 * theta)
        # W = [w]x, W2 = W @ W, dR = I + A W + B W2, V = I + B W + C W2
        Wm[0, 0], Wm[0, 1], Wm[0, 2] = 0.0, -w2, w1
        Wm[1, 0], Wm[1, 1], Wm[1, 2] = w2, 0.0, -w0
        Wm[2, 0], Wm[2, 1], Wm[2, 2] = -w1, w0, 0.0
        for a in range(3):
            for b in range(3):
                W2[a, b] = Wm[a, 0] * Wm[0, b] + Wm[a, 1] * Wm[1, b] + Wm[a, 2] * Wm[2, b]
        for a in range(3):
            acc = 0.0
            for b in range(3):
                eye = 1.0 if a == b else 0.0
                dR[a, b] = eye + cA * Wm[a, b] + cB * W2[a, b]
                acc += (eye + cB * Wm[a, b] + cC * W2[a, b]) * dxi[3 + b]
            dp[a] = acc
        finite = True
        pn = 0.0
        for a in range(3):
            pa = p[a] + (R[a, 0] * dp[0] + R[a, 1] * dp[1] + R[a, 2] * dp[2])
            pnew[a] = pa
            for b in range(3):
                R2[a, b] = R[a, 0] * dR[0, b] + R[a, 1] * dR[1, b] + R[a, 2] * dR[2, b]
                if not np.isfinite(R2[a, b]):
                    finite = False
            if not np.isfinite(pa):
                finite = False
            pn += pa * pa
        return finite, pn

    @numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
    def inverse(H, Hi, W):
        """H^-1 by Gauss-Jordan with partial pivoting (workspace W (6, 12)); NaN when singular."""
        for i in range(6):
            for j in range(6):
                W[i, j] = H[i, j]
                W[i, 6 + j] = 1.0 if i == j else 0.0
        for c in range(6):
            piv = c
            best = np.abs(W[c, c])
            for i in range(c + 1, 6):
                if np.abs(W[i, c]) > best:
                    best = np.abs(W[i, c])
                    piv = i
            if not best > 0.0:
                Hi[:, :] = np.nan
                return False
            if piv != c:
                for j in range(12):
                    W[c, j], W[piv, j] = W[piv, j], W[c, j]
            d = W[c, c]
            for j in range(12):
                W[c, j] /= d
            for i in range(6):
                if i != c:
                    fct = W[i, c]
                    if fct != 0.0:
                        for j in range(12):
                            W[i, j] -= fct * W[c, j]
        for i in range(6):
            for j in range(6):
                Hi[i, j] = W[i, 6 + j]
        return True

    @numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
    def gram_inverse(H, Hi, W):
        """H^-1 of the symmetric positive definite H (6, 6) by its Cholesky factor H = L L^T:
        Hi = L^-T L^-1 (workspace W (6, 12): L and L^-1). About a third of the work of the pivoted
        :func:`inverse`; equal to rounding where H is positive definite. False and Hi NaN where a
        pivot is not positive (H singular or indefinite to working precision, or not finite)."""
        for j in range(6):  # L in W[:, :6] (lower triangle)
            acc = H[j, j]
            for k in range(j):
                acc -= W[j, k] * W[j, k]
            if not acc > 0.0 or not np.isfinite(acc):
                Hi[:, :] = np.nan
                return False
            djj = np.sqrt(acc)
            W[j, j] = djj
            for i in range(j + 1, 6):
                acc = H[i, j]
                for k in range(j):
                    acc -= W[i, k] * W[j, k]
                W[i, j] = acc / djj
        for j in range(6):  # M = L^-1 in W[:, 6:] (lower triangle), column by column
            W[j, 6 + j] = 1.0 / W[j, j]
            for i in range(j + 1, 6):
                acc = 0.0
                for k in range(j, i):
                    acc -= W[i, k] * W[k, 6 + j]
                W[i, 6 + j] = acc / W[i, i]
        for a in range(6):  # Hi = M^T M
            for b in range(a, 6):
                acc = 0.0
                for k in range(b, 6):
                    acc += W[k, 6 + a] * W[k, 6 + b]
                Hi[a, b] = acc
                Hi[b, a] = acc
        return True

    @numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
    def exact_condition(H, E):
        """sqrt(lambda_max / lambda_min) of the symmetric H by cyclic Jacobi rotations (workspace
        E (6, 6)); a rotation is skipped once |e_pq| <= eps sqrt(|e_pp e_qq|), which keeps the small
        eigenvalues accurate relative to themselves. inf when lambda_min <= 0 or H is not finite."""
        for i in range(6):
            for j in range(6):
                if not np.isfinite(H[i, j]):
                    return np.inf
                E[i, j] = H[i, j]
        eps = 2.220446049250313e-16
        for _sweep in range(60):
            rotated = False
            for p in range(5):
                for q in range(p + 1, 6):
                    apq = E[p, q]
                    app, aqq = E[p, p], E[q, q]
                    if np.abs(apq) <= eps * np.sqrt(np.abs(app * aqq)):
                        E[p, q] = 0.0
                        E[q, p] = 0.0
                        continue
                    rotated = True
                    theta = (aqq - app) / (2.0 * apq)
                    if np.abs(theta) > 1e150:
                        t = 0.5 / theta
                    else:
                        t = (1.0 if theta >= 0 else -1.0) / (np.abs(theta) + np.sqrt(theta * theta + 1.0))
                    c = 1.0 / np.sqrt(t * t + 1.0)
                    sn = t * c
                    for k in range(6):
                        if k != p and k != q:
                            akp, akq = E[k, p], E[k, q]
                            E[k, p] = c * akp - sn * akq
                            E[p, k] = E[k, p]
                            E[k, q] = sn * akp + c * akq
                            E[q, k] = E[k, q]
                    E[p, p] = app - t * apq
                    E[q, q] = aqq + t * apq
                    E[p, q] = 0.0
                    E[q, p] = 0.0
            if not rotated:
                break
        lo = E[0, 0]
        hi = E[0, 0]
        for i in range(1, 6):
            lo = min(lo, E[i, i])
            hi = max(hi, E[i, i])
        return np.sqrt(hi / lo) if lo > 0 else np.inf

    @numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
    def tridiagonalize(H, E, d, e):
        """Householder reduction of the symmetric H (6, 6) to a tridiagonal matrix with the same
        eigenvalues: diagonal d (6,), off-diagonal e[1:] (e[i] couples rows i - 1 and i; e[0] = 0).
        Workspace E (6, 6). Backward stable (the eigenvalues move by a few eps ||H||)."""
        n = 6
        for i in range(n):
            for j in range(n):
                E[i, j] = H[i, j]
        for i in range(n - 1, 0, -1):
            l = i - 1
            h = 0.0
            if l > 0:
                scale = 0.0
                for k in range(l + 1):
                    scale += np.abs(E[i, k])
                if scale == 0.0:
                    e[i] = E[i, l]
                else:
                    for k in range(l + 1):
                        E[i, k] /= scale
                        h += E[i, k] * E[i, k]
                    f = E[i, l]
                    g = -np.sqrt(h) if f >= 0.0 else np.sqrt(h)
                    e[i] = scale * g
                    h -= f * g
                    E[i, l] = f - g
                    f = 0.0
                    for j in range(l + 1):
                        g = 0.0
                        for k in range(j + 1):
                            g += E[j, k] * E[i, k]
                        for k in range(j + 1, l + 1):
                            g += E[k, j] * E[i, k]
                        e[j] = g / h
                        f += e[j] * E[i, j]
                    hh = f / (h + h)
                    for j in range(l + 1):
                        f = E[i, j]
                        g = e[j] - hh * f
                        e[j] = g
                        for k in range(j + 1):
                            E[j, k] -= f * e[k] + g * E[i, k]
            else:
                e[i] = E[i, l]
        for i in range(n):
            d[i] = E[i, i]
        e[0] = 0.0

    @numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
    def _extreme_eigenvalue(d, e, x, sign):
        """The largest (sign +1, x above every eigenvalue) or smallest (sign -1, x below every
        eigenvalue) eigenvalue of the tridiagonal (d, e) by Newton's method on its characteristic
        polynomial (three-term recurrence): from outside the spectrum of a polynomial with real
        roots Newton moves monotonically to the extreme root; the iteration stops when a step no
        longer moves towards it. NaN when 200 steps do not suffice."""
        eps = 2.220446049250313e-16
        for _ in range(200):
            p0, p1 = 1.0, d[0] - x
            q0, q1 = 0.0, -1.0
            for i in range(1, 6):
                e2 = e[i] * e[i]
                p2 = (d[i] - x) * p1 - e2 * p0
                q2 = (d[i] - x) * q1 - p1 - e2 * q0
                p0, p1, q0, q1 = p1, p2, q1, q2
            if p1 == 0.0:
                return x
            xn = x - p1 / q1
            if not (sign * (x - xn) > 0.0):  # no progress towards the root: x is it to round-off
                return x
            if sign * (x - xn) <= 2.0 * eps * np.abs(xn):
                return xn
            x = xn
        return np.nan

    @numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
    def tridiagonal_condition(H, E, d, e):
        """sqrt(lambda_max / lambda_min) of the symmetric H (6, 6): Householder tridiagonalization
        (:func:`tridiagonalize`) and the two extreme eigenvalues of the tridiagonal by Newton's
        method from its Gershgorin bounds (:func:`_extreme_eigenvalue`). Each eigenvalue is within a
        few eps ||H|| of the exact one, as LAPACK's; the caller uses this only where cond(H) is
        known to be small (so that is round-off of lambda_min too), else the Jacobi
        :func:`exact_condition`. Workspace E (6, 6), d (6,), e (6,). NaN when Newton does not
        converge (the caller falls back to Jacobi); inf when lambda_min <= 0. For Gram matrices
        J^T J only (Newton starts from 0 below the spectrum)."""
        tridiagonalize(H, E, d, e)
        lo = np.inf
        hi = -np.inf
        fro = 0.0
        for i in range(6):
            r = np.abs(e[i]) + (np.abs(e[i + 1]) if i < 5 else 0.0)
            lo = min(lo, d[i] - r)
            hi = max(hi, d[i] + r)
            fro += d[i] * d[i] + 2.0 * e[i] * e[i]
        # closer starts: ||H||_F >= lambda_max; H = Jw^T Jw is a Gram matrix, positive definite
        # where the caller uses this (cond(H) <= 1e6 proven), so 0 <= lambda_min
        hi = min(hi, 1.0000001 * np.sqrt(fro))
        lo = max(lo, 0.0)
        scale = max(np.abs(lo), np.abs(hi))
        if not (scale > 0.0 and np.isfinite(scale)):
            return np.nan
        for i in range(6):  # scaled to |entries| <= 1: the recurrence neither overflows nor underflows
            d[i] /= scale
            e[i] /= scale
        top = _extreme_eigenvalue(d, e, hi / scale, 1.0)
        bottom = _extreme_eigenvalue(d, e, lo / scale, -1.0)
        if not (np.isfinite(top) and np.isfinite(bottom)):
            return np.nan
        return np.sqrt(top / bottom) if bottom > 0 else np.inf

    @numba.njit(cache=True, nogil=True, error_model="numpy")
    def rows(Z, X0, inv_std, is_angle, tol, use_tol, residual_norm_tol, max_iterations, min_iterations, step_tol,
             grad_tol, max_condition, max_position_m, max_pos_std, max_rot_std, covariance,
             A, D, X, Y, Zx, rad, code_out, iterations, cost, grad_norm, step_norm, condition, res_out, cov_out, X_out,
             diagnostics, lsq_out, lev_out, pcode_out, jw_out):
        N, m = Z.shape
        pi = np.pi
        h = np.empty(m)
        J = np.empty((m, 6))
        valid = np.empty(m, dtype=np.bool_)
        r = np.empty(m)
        rw = np.empty(m)
        Jw = np.empty((m, 6))
        H = np.empty((6, 6))
        Hi = np.empty((6, 6))
        grad = np.empty(6)
        dxi = np.empty(6)
        R = np.empty((3, 3))
        R2 = np.empty((3, 3))
        dR = np.empty((3, 3))
        p = np.empty(3)
        pnew = np.empty(3)
        dp = np.empty(3)
        Wm = np.empty((3, 3))
        W2 = np.empty((3, 3))
        GJ = np.empty((6, 12))
        EJ = np.empty((6, 6))
        ev_d = np.empty(6)
        ev_e = np.empty(6)
        fast_cond = FAST_COND
        est = np.nan
        nan = np.nan
        for s in range(N):
            # every output of the row is written here first (the caller allocates with np.empty)
            iterations[s] = 0
            cost[s] = nan
            grad_norm[s] = nan
            condition[s] = nan
            for j in range(m):
                res_out[s, j] = nan
            for a in range(6):
                X_out[s, a] = nan
                for b in range(6):
                    cov_out[s, a, b] = nan
            if diagnostics:
                pcode_out[s] = 0
                for j in range(m):
                    lsq_out[s, j] = nan
                    lev_out[s, j] = nan
                    for a in range(6):
                        jw_out[s, j, a] = 0.0
            n_used = 0
            inf_row = False
            for j in range(m):
                if np.isfinite(Z[s, j]):
                    n_used += 1
                elif np.isinf(Z[s, j]):
                    inf_row = True
            step_norm[s] = np.inf
            if inf_row:
                code_out[s] = 8
                continue
            if n_used < 6:
                code_out[s] = 9
                continue
            # rotation_from_rpy
            cr, sr = np.cos(X0[s, 3]), np.sin(X0[s, 3])
            cp, sp = np.cos(X0[s, 4]), np.sin(X0[s, 4])
            cy, sy = np.cos(X0[s, 5]), np.sin(X0[s, 5])
            R[0, 0] = cy * cp
            R[0, 1] = cy * sp * sr - sy * cr
            R[0, 2] = cy * sp * cr + sy * sr
            R[1, 0] = sy * cp
            R[1, 1] = sy * sp * sr + cy * cr
            R[1, 2] = sy * sp * cr - cy * sr
            R[2, 0] = -sp
            R[2, 1] = cp * sr
            R[2, 2] = cp * cr
            p[0], p[1], p[2] = X0[s, 0], X0[s, 1], X0[s, 2]
            k = 0
            while True:
                model(R, p, A, D, X, Y, Zx, rad, h, J, valid)
                bad_geo = False
                c = 0.0
                rnorm2 = 0.0
                inside = True
                for j in range(m):
                    z = Z[s, j]
                    if np.isfinite(z):
                        e = h[j] - z
                        if is_angle[j]:
                            e = pi - np.mod(pi - e, 2.0 * pi)
                        r[j] = e
                        if not valid[j]:
                            bad_geo = True
                        w = e * inv_std[j]
                        rw[j] = w
                        c += w * w
                        rnorm2 += e * e
                        if use_tol and not (np.abs(e) <= tol[j]):
                            inside = False
                        ok = valid[j]
                        for q in range(6):
                            Jw[j, q] = J[j, q] * inv_std[j] if ok else 0.0
                    else:
                        r[j] = np.nan
                        rw[j] = 0.0
                        for q in range(6):
                            Jw[j, q] = 0.0
                c = 0.5 * c
                gn2 = 0.0
                for a in range(6):
                    acc = 0.0
                    for j in range(m):
                        acc += Jw[j, a] * rw[j]
                    grad[a] = acc
                    gn2 += acc * acc
                gn = np.sqrt(gn2)
                # rank: 1-norm bracket of cond(H), exact eigenvalues only where it straddles the limit
                rank_bad = False
                cond = np.nan
                est = np.nan
                if not bad_geo:
                    for a in range(6):
                        for b in range(a, 6):
                            acc = 0.0
                            for j in range(m):
                                acc += Jw[j, a] * Jw[j, b]
                            H[a, b] = acc
                            H[b, a] = acc
                    gram_inverse(H, Hi, GJ)
                    n1 = 0.0
                    n2 = 0.0
                    for b in range(6):
                        s1 = 0.0
                        s2 = 0.0
                        for a in range(6):
                            s1 += np.abs(H[a, b])
                            s2 += np.abs(Hi[a, b])
                        n1 = max(n1, s1)
                        n2 = s2 if s2 > n2 or np.isnan(s2) else n2
                    est = n1 * n2
                    if not np.isfinite(est) or np.sqrt(est / 6.0) > max_condition:
                        rank_bad = True
                    elif not (np.sqrt(6.0 * est) <= max_condition):
                        cond = exact_condition(H, EJ)
                        rank_bad = not (cond <= max_condition)
                # ITCs (termination.stop_codes)
                if not use_tol:
                    inside = np.sqrt(rnorm2) <= residual_norm_tol
                code = 0
                if k >= max_iterations:
                    code = 5
                if step_norm[s] <= step_tol:
                    code = 4
                if gn <= grad_tol:
                    code = 3
                if inside:
                    code = 1 if use_tol else 2
                if min_iterations > 0 and k < min_iterations:
                    code = 5 if k >= max_iterations else 0
                if rank_bad:
                    code = 6
                if bad_geo:
                    code = 7
                done = code > 0
                if done and not bad_geo and np.isnan(cond):
                    # cond(H) <= 6 est <= FAST_COND: the tridiagonal eigenvalues are exact to round-off
                    if np.isfinite(est) and 6.0 * est <= fast_cond:
                        cond = tridiagonal_condition(H, EJ, ev_d, ev_e)
                    if np.isnan(cond):
                        cond = exact_condition(H, EJ)
                for j in range(m):
                    res_out[s, j] = r[j]
                cost[s] = np.nan if bad_geo else c
                grad_norm[s] = np.nan if bad_geo else gn
                condition[s] = np.nan if bad_geo else cond
                iterations[s] = k
                if done:
                    code_out[s] = code
                    if code <= 4:
                        X_out[s, 0], X_out[s, 1], X_out[s, 2] = p[0], p[1], p[2]
                        X_out[s, 3] = np.arctan2(R[2, 1], R[2, 2])
                        X_out[s, 4] = np.arctan2(-R[2, 0], np.hypot(R[2, 1], R[2, 2]))
                        X_out[s, 5] = np.arctan2(R[1, 0], R[0, 0])
                        dw = 0.5 * (Hi[0, 0] + Hi[0, 0]) + 0.5 * (Hi[1, 1] + Hi[1, 1]) + 0.5 * (Hi[2, 2] + Hi[2, 2])
                        dv = 0.5 * (Hi[3, 3] + Hi[3, 3]) + 0.5 * (Hi[4, 4] + Hi[4, 4]) + 0.5 * (Hi[5, 5] + Hi[5, 5])
                        vague = not ((np.sqrt(dv) <= max_pos_std) and (np.sqrt(dw) <= max_rot_std))
                        if vague:
                            code_out[s] = 11
                        if vague or covariance:
                            for a in range(6):
                                for b in range(6):
                                    cov_out[s, a, b] = 0.5 * (Hi[a, b] + Hi[b, a])
                        if diagnostics:
                            # least-squares diagnostics at the solution (see gauss_newton_rows): the
                            # step d = H^-1 g is the one not taken, h_kk = Jw_k H^-1 Jw_k^T
                            pcode_out[s] = 0 if 6.0 * est < 1e12 else (1 if est / 6.0 >= 1e12 else 2)
                            for a in range(6):
                                acc = 0.0
                                for b in range(6):
                                    acc += Hi[a, b] * grad[b]
                                dxi[a] = acc
                            for j in range(m):
                                if not np.isfinite(Z[s, j]):
                                    continue
                                for a in range(6):
                                    jw_out[s, j, a] = Jw[j, a]
                                lev = 0.0
                                proj = 0.0
                                for a in range(6):
                                    t = 0.0
                                    for b in range(6):
                                        t += Hi[a, b] * Jw[j, b]
                                    lev += Jw[j, a] * t
                                    proj += Jw[j, a] * dxi[a]
                                lev_out[s, j] = lev
                                lsq_out[s, j] = rw[j] - proj
                    break
                # Gauss-Newton step, GTSAM's retract (lie.se3_exp), divergence check
                for a in range(6):
                    acc = 0.0
                    for b in range(6):
                        acc += Hi[a, b] * grad[b]
                    dxi[a] = -acc
                finite, pn = retract_candidate(R, p, dxi, Wm, W2, dR, dp, pnew, R2)
                for a in range(3):
                    p[a] = pnew[a]
                    for b in range(3):
                        R[a, b] = R2[a, b]
                k += 1
                step_norm[s] = np.sqrt(dxi[0] ** 2 + dxi[1] ** 2 + dxi[2] ** 2 + dxi[3] ** 2 + dxi[4] ** 2 + dxi[5] ** 2)
                if not (finite and np.sqrt(pn) <= max_position_m):
                    code_out[s] = 10
                    iterations[s] = k
                    break


    @numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
    def _halve(Rprev, pprev, dxi_prev, Wm, W2, dR, dp, pnew, R2, R, p):
        """Halve the last step: dxi_prev /= 2, (R, p) = (Rprev, pprev) Exp(dxi_prev); returns |dxi|."""
        sq = 0.0
        for a in range(6):
            dxi_prev[a] *= 0.5
            sq += dxi_prev[a] * dxi_prev[a]
        retract_candidate(Rprev, pprev, dxi_prev, Wm, W2, dR, dp, pnew, R2)
        for a in range(3):
            p[a] = pnew[a]
            for b in range(3):
                R[a, b] = R2[a, b]
        return np.sqrt(sq)

    @numba.njit(cache=True, nogil=True, error_model="numpy")
    def _cond_upper_bound(QA):
        """||U||_F ||U^-1||_F >= s_max / s_min of the upper triangle U of QA[:6, :6] (the whitened
        Jacobian's R factor): U^-1 by back substitution; inf or NaN where U is singular or not finite."""
        fu = 0.0
        fi = 0.0
        x = np.empty(6)
        for c in range(6):
            for a in range(c + 1):
                fu += QA[a, c] * QA[a, c]
            x[c] = 1.0 / QA[c, c]
            fi += x[c] * x[c]
            for i in range(c - 1, -1, -1):
                acc = 0.0
                for j in range(i + 1, c + 1):
                    acc += QA[i, j] * x[j]
                x[i] = -acc / QA[i, i]
                fi += x[i] * x[i]
        return np.sqrt(fu) * np.sqrt(fi)

    @numba.njit(cache=True, nogil=True, error_model="numpy")
    def sample_gn(z, std, is_angle, tol, use_tol, residual_norm_tol, max_iterations, min_iterations, step_tol,
                  grad_tol, max_condition, max_position_m, R0, p0, A, D, X, Y, Zx, rad, use_statics, rG, Sst, mg,
                  floor, s_pen, st_tol, cond_bound=False):
        """One sample's Gauss-Newton exactly as the per-sample loop of ``dk.solve_sample``
        (grouping "jacobian", no robust loss): returns (code, k, r, cost, grad_norm, step_norm,
        condition, covariance, R, p); codes as :data:`SAMPLE_CODES`. ``use_statics``: the statics rows
        (:func:`statics_model`, unit noise) join the whitened system (cost, gradient, rank, step and
        covariance); ITC 5 also needs every statics row within ``st_tol`` (unit noise), and a step
        that raises the cost (or leaves the model's domain) is halved from the previous iterate
        (at most 30 times per step): the statics rows make the problem too curved for plain
        Gauss-Newton from some starts. ``cond_bound``: the rank check decides from an upper bound of
        the condition number where it can (:func:`_cond_upper_bound`; the same decisions, and the
        returned condition is then that bound: for callers that only need the decision, the serve
        kernel)."""
        code, k, r, cost, grad_norm, step, cond, cov, R, p, _ = _sample_gn(
            z, std, is_angle, tol, use_tol, residual_norm_tol, max_iterations, min_iterations, step_tol, grad_tol,
            max_condition, max_position_m, R0, p0, A, D, X, Y, Zx, rad, use_statics, rG, Sst, mg, floor, s_pen,
            st_tol, cond_bound)
        return code, k, r, cost, grad_norm, step, cond, cov, R, p

    @numba.njit(cache=True, nogil=True, error_model="numpy")
    def _sample_gn(z, std, is_angle, tol, use_tol, residual_norm_tol, max_iterations, min_iterations, step_tol,
                   grad_tol, max_condition, max_position_m, R0, p0, A, D, X, Y, Zx, rad, use_statics, rG, Sst, mg,
                   floor, s_pen, st_tol, cond_bound=False):
        """:func:`sample_gn`'s 10 values and, with ``use_statics`` and a pose (codes 1-4), the statics
        rows' chi-square e^T e at the returned iterate (the rows its last step was tested with: the
        same call of :func:`statics_model` at the same pose, so the value a second evaluation there
        would give); NaN otherwise."""
        m = z.shape[0]
        pi = np.pi
        w = 0
        for j in range(m):
            if np.isfinite(z[j]):
                w += 1
        idx = np.empty(w, dtype=np.int64)
        q = 0
        for j in range(m):
            if np.isfinite(z[j]):
                idx[q] = j
                q += 1
        h = np.empty(m)
        J = np.empty((m, 6))
        valid = np.empty(m, dtype=np.bool_)
        r = np.empty(m)
        ns = 6 + A.shape[0] if use_statics else 0
        wt = w + ns
        wcov = w + 6 if use_statics else w  # the covariance leaves out the one-sided tension penalty
        rw = np.empty(wt)
        Jw = np.empty((wt, 6))
        es = np.empty(6 + A.shape[0])
        Jss = np.empty((6 + A.shape[0], 6))
        taus = np.empty(A.shape[0])
        cov = np.full((6, 6), np.nan)
        QA = np.empty((wt, 7))
        B = np.empty((6, 6))
        H = np.empty((6, 6))
        GJ = np.empty((6, 12))
        dxi = np.empty(6)
        dR = np.empty((3, 3))
        dp = np.empty(3)
        Wm = np.empty((3, 3))
        W2 = np.empty((3, 3))
        R = R0.copy()
        p = p0.copy()
        R2 = np.empty((3, 3))
        pnew = np.empty(3)
        Rprev = R0.copy()
        pprev = p0.copy()
        dxi_prev = np.zeros(6)
        prev_cost = np.inf
        n_half = 0
        k = 0
        step = np.inf
        while True:
            model(R, p, A, D, X, Y, Zx, rad, h, J, valid)
            geo_ok = True
            for j in range(m):  # residuals (eq. 6), angles wrapped to (-pi, pi] (rotations.wrap_angle)
                e = h[j] - z[j]
                if is_angle[j]:
                    e = pi - np.mod(pi - e, 2.0 * pi)
                r[j] = e
            for q in range(w):
                if not valid[idx[q]]:
                    geo_ok = False
            if not geo_ok and use_statics and k > 0 and n_half < 30:
                n_half += 1
                step = _halve(Rprev, pprev, dxi_prev, Wm, W2, dR, dp, pnew, R2, R, p)
                continue
            if not geo_ok:
                return 7, k, r, np.nan, np.nan, step, np.nan, cov, R, p, np.nan
            finite = True
            for q in range(w):
                j = idx[q]
                rw[q] = r[j] / std[j]
                for b in range(6):
                    Jw[q, b] = J[j, b] / std[j]
                    if not np.isfinite(Jw[q, b]):
                        finite = False
            if use_statics:
                if not statics_model(R, p, A, D, X, Y, Zx, rad, rG, Sst, mg, floor, s_pen, es, Jss, taus):
                    if k > 0 and n_half < 30:
                        n_half += 1
                        step = _halve(Rprev, pprev, dxi_prev, Wm, W2, dR, dp, pnew, R2, R, p)
                        continue
                    return 7, k, r, np.nan, np.nan, step, np.nan, cov, R, p, np.nan
                for q in range(ns):
                    rw[w + q] = es[q]
                    for b in range(6):
                        Jw[w + q, b] = Jss[q, b]
            cost = 0.0
            for q in range(wt):
                cost += rw[q] * rw[q]
            cost = 0.5 * cost
            if use_statics:
                if k > 0 and cost > prev_cost and n_half < 30:
                    n_half += 1
                    step = _halve(Rprev, pprev, dxi_prev, Wm, W2, dR, dp, pnew, R2, R, p)
                    continue
                n_half = 0
                prev_cost = cost
            gn2 = 0.0
            for a in range(6):
                acc = 0.0
                for q in range(wt):
                    acc += Jw[q, a] * rw[q]
                gn2 += acc * acc
            grad_norm = np.sqrt(gn2)
            if not finite:
                return 6, k, r, cost, grad_norm, step, np.nan, cov, R, p, np.nan
            # Householder QR of [Jw | rw] (GTSAM eliminates one JacobianFactor the same way):
            # Rt (6, 6) upper triangular, d = (Q^T rw)[:6]
            for q in range(wt):
                for b in range(6):
                    QA[q, b] = Jw[q, b]
                QA[q, 6] = rw[q]
            for c in range(6):
                nrm = 0.0
                for q in range(c, wt):
                    nrm += QA[q, c] * QA[q, c]
                nrm = np.sqrt(nrm)
                if nrm > 0.0:
                    alpha = -nrm if QA[c, c] >= 0.0 else nrm
                    vv = nrm * nrm - QA[c, c] * alpha  # v^T v / 2 with v = x - alpha e_1
                    QA[c, c] -= alpha
                    for b in range(c + 1, 7):
                        acc = 0.0
                        for q in range(c, wt):
                            acc += QA[q, c] * QA[q, b]
                        f = acc / vv
                        for q in range(c, wt):
                            QA[q, b] -= f * QA[q, c]
                    QA[c, c] = alpha
                for q in range(c + 1, wt):
                    QA[q, c] = 0.0
            # rank check (uncertainty.condition_number): s_max / s_min of the whitened Jacobian,
            # the singular values of Rt by one-sided Jacobi rotations
            # (cond_bound: first the upper bound ||Rt||_F ||Rt^-1||_F, the SVD only where it exceeds half the
            # limit: the same decision, from a few dozen flops instead of the rotations; cond is then the bound)
            cond = _cond_upper_bound(QA) if cond_bound else np.inf
            if not (cond <= 0.5 * max_condition):
                for a in range(6):
                    for b in range(6):
                        B[a, b] = QA[a, b] if b >= a else 0.0
                for _sweep in range(60):
                    rotated = False
                    for a in range(5):
                        for b in range(a + 1, 6):
                            al = 0.0
                            be = 0.0
                            ga = 0.0
                            for q in range(6):
                                al += B[q, a] * B[q, a]
                                be += B[q, b] * B[q, b]
                                ga += B[q, a] * B[q, b]
                            if np.abs(ga) <= 2.220446049250313e-16 * np.sqrt(al * be):
                                continue
                            rotated = True
                            zeta = (be - al) / (2.0 * ga)
                            t = (1.0 if zeta >= 0 else -1.0) / (np.abs(zeta) + np.sqrt(1.0 + zeta * zeta))
                            cs = 1.0 / np.sqrt(1.0 + t * t)
                            sn = cs * t
                            for q in range(6):
                                x0 = B[q, a]
                                B[q, a] = cs * x0 - sn * B[q, b]
                                B[q, b] = sn * x0 + cs * B[q, b]
                    if not rotated:
                        break
                smax = 0.0
                smin = np.inf
                for b in range(6):
                    acc = 0.0
                    for q in range(6):
                        acc += B[q, b] * B[q, b]
                    sv = np.sqrt(acc)
                    smax = max(smax, sv)
                    smin = min(smin, sv)
                if not (np.isfinite(smax) and np.isfinite(smin)):
                    cond = np.nan
                else:
                    cond = smax / smin if smin > 0 else np.inf
            if not cond <= max_condition:
                return 6, k, r, cost, grad_norm, step, cond, cov, R, p, np.nan
            # ITCs (termination.stop_code)
            code = 5 if k >= max_iterations else 0
            if k >= min_iterations:
                if use_tol:
                    inside = True
                    for q in range(w):
                        j = idx[q]
                        if not (np.abs(r[j]) <= tol[j]):
                            inside = False
                    for q in range(ns):
                        if not (np.abs(rw[w + q]) <= st_tol):
                            inside = False
                    rcode = 1
                else:
                    rn = 0.0
                    for q in range(w):
                        rn += r[idx[q]] * r[idx[q]]
                    inside = np.sqrt(rn) <= residual_norm_tol
                    rcode = 2
                if inside:
                    code = rcode
                elif grad_norm <= grad_tol:
                    code = 3
                elif step <= step_tol:
                    code = 4
            if code > 0:
                if code != 5:  # covariance (uncertainty.whitened_covariance): (Jw^T Jw)^-1
                    for a in range(6):
                        for b in range(a, 6):
                            acc = 0.0
                            for q in range(wcov):
                                acc += Jw[q, a] * Jw[q, b]
                            H[a, b] = acc
                            H[b, a] = acc
                    inverse(H, cov, GJ)
                chi2 = np.nan
                if use_statics and code <= 4:
                    chi2 = 0.0
                    for q in range(ns):
                        chi2 += es[q] * es[q]
                return code, k, r, cost, grad_norm, step, cond, cov, R, p, chi2
            # the Gauss-Newton step: Rt dxi = -d by back substitution (GTSAM's GaussianConditional)
            for a in range(5, -1, -1):
                acc = -QA[a, 6]
                for b in range(a + 1, 6):
                    acc -= QA[a, b] * dxi[b]
                dxi[a] = acc / QA[a, a]
            sq = 0.0
            for a in range(6):
                sq += dxi[a] * dxi[a]
            if not np.isfinite(sq):
                return 12, k, r, cost, grad_norm, step, cond, cov, R, p, np.nan
            # GTSAM's retract T Exp(dxi) (lie.retract)
            if use_statics:
                for a in range(3):
                    pprev[a] = p[a]
                    for b in range(3):
                        Rprev[a, b] = R[a, b]
                for a in range(6):
                    dxi_prev[a] = dxi[a]
            ok, pn = retract_candidate(R, p, dxi, Wm, W2, dR, dp, pnew, R2)
            k += 1
            step = np.sqrt(sq)
            if not (ok and np.sqrt(pn) <= max_position_m):
                return 10, k, r, cost, grad_norm, step, cond, cov, R2, pnew, np.nan
            for a in range(3):
                p[a] = pnew[a]
                for b in range(3):
                    R[a, b] = R2[a, b]


if numba is not None:

    @numba.njit(cache=True, nogil=True, error_model="numpy")
    def sample_gn_chi2(z, std, is_angle, tol, use_tol, residual_norm_tol, max_iterations, min_iterations, step_tol,
                       grad_tol, max_condition, max_position_m, R0, p0, A, D, X, Y, Zx, rad, on, rG, Sst, mg, floor,
                       s_pen, st_tol):
        """:func:`sample_gn` with the statics rows (``on``: True, a runtime flag: a literal would
        compile :func:`_sample_gn` once more), and the statics rows' chi-square e^T e at the pose it
        returns (codes 1-4; NaN otherwise): :func:`statics_model` there, from the solve's own last
        evaluation (:func:`_sample_gn`)."""
        return _sample_gn(z, std, is_angle, tol, use_tol, residual_norm_tol, max_iterations, min_iterations,
                          step_tol, grad_tol, max_condition, max_position_m, R0, p0, A, D, X, Y, Zx, rad, on, rG,
                          Sst, mg, floor, s_pen, st_tol)

    @numba.njit(cache=True, nogil=True, error_model="numpy")
    def sample_gn_statics_gated(z, std, is_angle, tol, use_tol, residual_norm_tol, max_iterations, min_iterations,
                                step_tol, grad_tol, max_condition, max_position_m, R0, p0, A, D, X, Y, Zx, rad, on,
                                rG, use_sig, sig, Sst0, mg, floor, s_pen0, st_tol, gate):
        """The statics solve of ``dk.solve_sample`` with its conflict gate in one call: the solve
        with the statics rows (their std per unit weight ``sig`` (6,) when finite, as
        :func:`statics_constants_with`: S = 1 / sig, penalty std sig[0] m |g|; else the robot's
        ``Sst0``, ``s_pen0``); where it has a pose (codes 1-4) and the statics rows' chi-square
        there exceeds ``gate``, the solve without them from that pose. Returns the 10 values of
        the solve that counts, the statics chi-square (NaN without a pose), whether the second
        solve ran, and the statics solve's iterations (the plain solve's start is its pose when
        they are > 0, else the caller's start). ``on``: True (a runtime flag, as :func:`sample_gn_chi2`'s)."""
        Sst = Sst0
        s_pen = s_pen0
        if use_sig:
            Sst = np.empty(6)
            for q in range(6):
                Sst[q] = 1.0 / sig[q]
            s_pen = sig[0] * mg
        code, k, r, cost, grad_norm, step, cond, cov, R, p, chi2 = _sample_gn(
            z, std, is_angle, tol, use_tol, residual_norm_tol, max_iterations, min_iterations, step_tol, grad_tol,
            max_condition, max_position_m, R0, p0, A, D, X, Y, Zx, rad, on, rG, Sst, mg, floor, s_pen, st_tol)
        if code <= 4 and chi2 > gate:
            c2, k2, r2, cost2, g2, step2, cond2, cov2, R2, p2, _ = _sample_gn(
                z, std, is_angle, tol, use_tol, residual_norm_tol, max_iterations, min_iterations, step_tol,
                grad_tol, max_condition, max_position_m, R, p, A, D, X, Y, Zx, rad, not on, rG, Sst, mg, floor,
                s_pen, st_tol)
            return c2, k2, r2, cost2, g2, step2, cond2, cov2, R2, p2, chi2, True, k
        return code, k, r, cost, grad_norm, step, cond, cov, R, p, chi2, False, k


def pose_model(robot: Robot, world_R_platform: np.ndarray, world_p_platform: np.ndarray):
    """(h (m,), J (m, 6), valid (m,)) at one pose, compiled; equal to
    ``predict(robot, R[None], p[None])`` (h, J[0], valid[0]) (eqs. 1-3, attitude)."""
    model_one, _ = _compiled()
    return model_one(np.ascontiguousarray(world_R_platform, dtype=float),
                     np.ascontiguousarray(world_p_platform, dtype=float), *_geometry_cached(robot))


if numba is not None:

    @numba.njit(cache=True, nogil=True, error_model="numpy")
    def model_rows(R, p, A, D, X, Y, Zx, rad, h, J, valid):
        """:func:`model` at every pose of R (N, 3, 3), p (N, 3) into h (N, m), J (N, m, 6),
        valid (N, m)."""
        for k in range(R.shape[0]):
            model(R[k], p[k], A, D, X, Y, Zx, rad, h[k], J[k], valid[k])


if numba is not None:

    @numba.njit(cache=True, nogil=True, error_model="numpy")
    def _inverse_rows(H, Hi):
        W = np.empty((6, 12))
        for k in range(H.shape[0]):
            inverse(H[k], Hi[k], W)


def inverse_rows(H: np.ndarray) -> np.ndarray:
    """(N, 6, 6) inverses of (N, 6, 6) matrices by the pivoted Gauss-Jordan :func:`inverse`
    (``np.linalg.inv`` compiled, equal to rounding; NaN where a matrix is singular)."""
    _compiled()
    H = np.ascontiguousarray(H, dtype=float)
    out = np.empty_like(H)
    _inverse_rows(H, out)
    return out


def pose_model_rows(robot: Robot, world_R_platform: np.ndarray, world_p_platform: np.ndarray,
                    jacobians: bool = True):
    """``predict(robot, R, p, jacobians)`` compiled (a :class:`~cablepose.models.measurements.
    Prediction`, equal to rounding: eqs. 1-3 and the attitude at N poses)."""
    from cablepose.models.measurements import Prediction

    _compiled()
    R = np.asarray(world_R_platform, dtype=float)
    p = np.asarray(world_p_platform, dtype=float)
    if R.ndim == 2:
        R, p = R[None], p.reshape(1, 3)
    N, m = R.shape[0], robot.n_channels
    h = np.empty((N, m))
    J = np.empty((N, m, 6))
    valid = np.empty((N, m), dtype=np.bool_)
    model_rows(np.ascontiguousarray(R), np.ascontiguousarray(p), *_geometry_cached(robot), h, J, valid)
    return Prediction(h, J if jacobians else None, valid)


_GEO_CACHE: "weakref.WeakKeyDictionary[Robot, tuple]" = weakref.WeakKeyDictionary()


def geometry_cached(robot: Robot):
    """The robot's geometry arrays as the compiled kernels take them, computed once per robot
    (weakly cached): the one robot-geometry cache of the compiled kernels (DK, batch, chain
    smoother, window)."""
    geo = _GEO_CACHE.get(robot)
    if geo is None:
        geo = _GEO_CACHE[robot] = _geometry(robot)
    return geo


_geometry_cached = geometry_cached  # the former private name


def gauss_newton_rows(robot: Robot, Z: np.ndarray, termination, X0: np.ndarray, covariance: bool,
                      diagnostics: bool = False, out: dict | None = None) -> dict:
    """The Gauss-Newton of :func:`cablepose.solvers.batch._solve_rows` (no robust loss) on rows
    Z (N, m) from guesses X0 (N, 6). Returns the per-row arrays: ``code`` (index into
    ``batch._STATUSES``), ``iterations``, ``cost``, ``grad_norm``, ``step_norm``, ``condition``,
    ``residuals``, ``covariance``, ``xyz_rpy``.

    ``diagnostics``: also the least-squares diagnostics of every row with a pose, from the
    whitened Jacobian Jw and (Jw^T Jw)^-1 the solve stopped with (no second model evaluation):
    ``lsq`` (N, m) the whitened residuals one Gauss-Newton step on, rw - Jw (Jw^T Jw)^-1 Jw^T rw,
    ``leverage`` (N, m) the hat matrix's diagonal h_kk (both NaN where a reading is unused or the
    row has no pose) and ``projection_code`` (N,) the 1-norm verdict on cond(Jw^T Jw) < 1e12 of
    :func:`cablepose.solvers.leverage.projection_rows` (0 below for sure, 1 above, 2 undecided),
    ``jacobian`` (N, m, 6) the whitened Jacobian Jw itself (rows of unused readings and of rows
    without a pose zero).
    These are what :func:`cablepose.solvers.faults._residual_projection` (q = 1 - h) and
    :func:`cablepose.solvers.honest.variance_factors` compute at the solutions (equal to rounding).

    ``out``: the arrays to write into (e.g. row slices of :func:`allocate_rows`' arrays, one per
    thread), returned; the kernel writes every entry of every row, so they may be uninitialised."""
    _, rows = _compiled()
    Z = np.ascontiguousarray(Z, dtype=float)
    X0 = np.ascontiguousarray(X0, dtype=float)
    N, m = Z.shape
    if out is None:
        out = allocate_rows(N, m, diagnostics)
    is_angle = np.zeros(m, dtype=np.bool_)
    is_angle[robot.angle_channels] = True
    tol = termination.residual_tol
    use_tol = tol is not None
    tol = np.ascontiguousarray(tol if use_tol else np.zeros(m), dtype=float)
    rnt = termination.residual_norm_tol
    rows(Z, X0, 1.0 / np.asarray(robot.channel_std, dtype=float), is_angle, tol, use_tol,
         float(rnt) if rnt is not None else 0.0, int(termination.max_iterations), int(termination.min_iterations),
         float(termination.step_tol), float(termination.grad_tol), float(termination.max_condition),
         float(termination.max_position_m), float(termination.max_position_std_m),
         float(termination.max_rotation_std_rad), bool(covariance), *_geometry_cached(robot),
         out["code"], out["iterations"], out["cost"], out["grad_norm"], out["step_norm"], out["condition"],
         out["residuals"], out["covariance"], out["xyz_rpy"], bool(diagnostics), *_diagnostic_arrays(out, m, diagnostics))
    return out


def allocate_rows(N: int, m: int, diagnostics: bool) -> dict:
    """Uninitialised output arrays of :func:`gauss_newton_rows` for N rows of m channels (the
    kernel writes every entry)."""
    out = dict(code=np.empty(N, dtype=np.int8), iterations=np.empty(N, dtype=np.int64), cost=np.empty(N),
               grad_norm=np.empty(N), step_norm=np.empty(N), condition=np.empty(N), residuals=np.empty((N, m)),
               covariance=np.empty((N, 6, 6)), xyz_rpy=np.empty((N, 6)))
    if diagnostics:
        out.update(lsq=np.empty((N, m)), leverage=np.empty((N, m)), projection_code=np.empty(N, dtype=np.int8),
                   jacobian=np.empty((N, m, 6)))
    return out


def _diagnostic_arrays(out: dict, m: int, diagnostics: bool):
    if not diagnostics:  # unused (not written) placeholders of the right types
        return np.empty((0, m)), np.empty((0, m)), np.empty(0, dtype=np.int8), np.empty((0, m, 6))
    return out["lsq"], out["leverage"], out["projection_code"], out["jacobian"]


#: Codes of :func:`sample_gauss_newton`: 1-5 as :data:`cablepose.solvers.termination.STATUS_BY_CODE`
#: (5 = iteration limit), 6 rank deficient, 7 invalid geometry, 10 diverged, 12 the step is not
#: finite (the linear system is indeterminate).
SAMPLE_CODES = {6: "rank_deficient", 7: "invalid_geometry", 10: "diverged", 12: "indeterminate"}

_PREPARED: dict = {}


def _prepared(robot: Robot, termination):
    """The per-(robot, termination) constant arguments of ``sample_gn``, built once (keyed by
    identity: both are frozen, compared by identity)."""
    key = (id(robot), id(termination))
    hit = _PREPARED.get(key)
    if hit is not None and hit[0] is robot and hit[1] is termination:
        return hit[2]
    m = robot.n_channels
    is_angle = np.zeros(m, dtype=np.bool_)
    is_angle[robot.angle_channels] = True
    tol = termination.residual_tol
    use_tol = tol is not None
    rnt = termination.residual_norm_tol
    args = (np.ascontiguousarray(robot.channel_std, dtype=float), is_angle,
            np.ascontiguousarray(tol if use_tol else np.zeros(m), dtype=float), use_tol,
            float(rnt) if rnt is not None else 0.0, int(termination.max_iterations), int(termination.min_iterations),
            float(termination.step_tol), float(termination.grad_tol), float(termination.max_condition),
            float(termination.max_position_m))
    if len(_PREPARED) > 32:
        _PREPARED.clear()
    _PREPARED[key] = (robot, termination, args)
    return args


def sample_gauss_newton(robot: Robot, z: np.ndarray, termination, world_R_platform: np.ndarray,
                        world_p_platform: np.ndarray):
    """One sample's Gauss-Newton (eq. 12 iterated, ITCs 1-5) from the pose (R, p) on the
    measurement z (m,) (NaN = unused; no +-inf, at least 6 finite: the caller checks). Returns
    (code, iterations, r (m,), cost, grad_norm, step_norm, condition, covariance (6, 6), R, p):
    the iterate the solve stopped at (for code 10 the runaway iterate); codes in
    :data:`SAMPLE_CODES`."""
    _compiled()
    return sample_gn(z, *_prepared(robot, termination), world_R_platform, world_p_platform,
                     *_geometry_cached(robot), False, *_NO_STATICS, 0.0)


if numba is not None:

    @numba.njit(cache=True, nogil=True, error_model="numpy")
    def sample_gn_run(Z, go, forced, st, use_sig, sig, i0, i1, R0, p0, warm_poorly, use_gate, gstd, gate,
                      max_pos_std, max_rot_std, std, is_angle, tol, use_tol, residual_norm_tol, max_iterations,
                      min_iterations, step_tol, grad_tol, max_condition, max_position_m, A, D, X, Y, Zx, rad,
                      plain_on, rG0, Sst_ns, mg_ns, floor_ns, spen_ns, sttol_ns, st_on, rG, Sst0, mg, floor, s_pen0,
                      st_tol, st_gate, code_o, k_o, r_o, cost_o, grad_o, step_o, cond_o, cov_o, R_o, p_o, conf_o):
        """Rows i0..i1-1 of Z solved in turn, each from the last one's pose, by :func:`sample_gn`
        (``st[i]`` False: as :func:`sample_gauss_newton`) or :func:`sample_gn_statics_gated`
        (True, the row's statics std ``sig[i]`` where ``use_sig``), as ``dk.solve_trajectory``'s
        per-row loop solves them (``dk._CompiledRows.run``). Row i - i0's results go to the
        outputs. Returns the first row not solved here: a row with ``go`` False or ``forced``, a
        row whose solve has no pose (codes above 4), whose largest whitened residual
        |r| / ``gstd`` is beyond ``gate`` (``use_gate``), or whose covariance diagonal is negative
        (the caller solves those with its own rules). A solution is the next row's start when it
        is within the std limits (``max_pos_std``, ``max_rot_std``: ``ok``), or when
        ``warm_poorly`` also beyond them (``poorly_determined``)."""
        R = R0.copy()
        p = p0.copy()
        m = Z.shape[1]
        for i in range(i0, i1):
            if not go[i] or forced[i]:
                return i
            if st[i]:
                code, k, r, cost, grad_norm, step, cond, cov, Rn, pn, _chi2, conflict, _k_st = \
                    sample_gn_statics_gated(Z[i], std, is_angle, tol, use_tol, residual_norm_tol, max_iterations,
                                            min_iterations, step_tol, grad_tol, max_condition, max_position_m, R, p,
                                            A, D, X, Y, Zx, rad, st_on, rG, use_sig, sig[i if use_sig else 0], Sst0,
                                            mg, floor, s_pen0, st_tol, st_gate)
            else:
                code, k, r, cost, grad_norm, step, cond, cov, Rn, pn = \
                    sample_gn(Z[i], std, is_angle, tol, use_tol, residual_norm_tol, max_iterations, min_iterations,
                              step_tol, grad_tol, max_condition, max_position_m, R, p, A, D, X, Y, Zx, rad,
                              plain_on, rG0, Sst_ns, mg_ns, floor_ns, spen_ns, sttol_ns)
                conflict = False
            if code > 4:
                return i
            if use_gate:
                worst = -1.0
                for j in range(m):
                    e = abs(r[j]) / gstd[j]
                    if e > worst:  # NaN (unused) never wins, as np.fmax.reduce
                        worst = e
                if worst > gate:
                    return i
            dpos = cov[3, 3] + cov[4, 4] + cov[5, 5]
            drot = cov[0, 0] + cov[1, 1] + cov[2, 2]
            if dpos < 0.0 or drot < 0.0:
                return i
            q = i - i0
            code_o[q] = code
            k_o[q] = k
            for j in range(m):
                r_o[q, j] = r[j]
            cost_o[q] = cost
            grad_o[q] = grad_norm
            step_o[q] = step
            cond_o[q] = cond
            for a in range(6):
                for b in range(6):
                    cov_o[q, a, b] = cov[a, b]
            for a in range(3):
                p_o[q, a] = pn[a]
                for b in range(3):
                    R_o[q, a, b] = Rn[a, b]
            conf_o[q] = conflict
            if warm_poorly or (np.sqrt(dpos) <= max_pos_std and np.sqrt(drot) <= max_rot_std):
                for a in range(3):
                    p[a] = pn[a]
                    for b in range(3):
                        R[a, b] = Rn[a, b]
        return i1


def sample_gauss_newton_args(robot: Robot, termination) -> tuple:
    """(kernel, head, tail): :func:`sample_gauss_newton` as ``kernel(z, *head, R, p, *tail)``, the
    constant arguments before and after the start pose built once (a per-row loop calls the
    kernel without the wrapper's look-ups: ``dk.solve_trajectory``)."""
    _compiled()
    return sample_gn, _prepared(robot, termination), (*_geometry_cached(robot), False, *_NO_STATICS, 0.0)


def _no_statics() -> tuple:
    """Unused placeholders of the statics arguments, of the types :func:`statics_constants` gives
    (r_G read-only, as the robot's): the plain and the statics solves share one compiled
    specialization of :func:`_sample_gn`."""
    rG = np.zeros(3)
    rG.setflags(write=False)
    return rG, np.ones(6), 1.0, 0.0, 1.0


_NO_STATICS = _no_statics()


def sample_gauss_newton_statics_chi2(robot: Robot, z: np.ndarray, termination, world_R_platform: np.ndarray,
                                     world_p_platform: np.ndarray, statics: tuple, statics_tol: float):
    """:func:`sample_gauss_newton` with the statics rows (``statics``: :func:`statics_constants`,
    or :func:`statics_constants_with` a row's sigmas; ``statics_tol``: ITC 5's threshold on them,
    unit noise) and, where it stopped with a pose (codes 0-4), the chi-square of the statics rows
    there (equilibrium and tension penalty, unit noise; inf where they are undefined, NaN without
    a pose): ``dk.statics_conflict`` at the solution, from the same compiled call. Returns the 10 values of :func:`sample_gauss_newton` and the chi-square."""
    _compiled()
    return sample_gn_chi2(z, *_prepared(robot, termination), world_R_platform, world_p_platform,
                          *_geometry_cached(robot), True, *statics, float(statics_tol))


#: the ``sig`` argument of :func:`sample_gn_statics_gated` for a row without its own statics std
NO_SIGMAS = np.full(6, np.nan)  # writable, as a row's own sigmas (one compiled specialization)


def statics_gated_args(robot: Robot, termination, statics_tol: float, gate: float, constants=None) -> tuple:
    """(head, mid, tail): the constant arguments of :func:`sample_gn_statics_gated` before the start
    pose (R, p), between it and the row's (use_sig, sig), and after those, for ``robot``
    (``constants``: its :func:`statics_constants`), ``termination``, ITC 5's ``statics_tol`` and the
    conflict ``gate``; built once per run (:func:`sample_gauss_newton_statics_gated`)."""
    rG, Sst0, mg, floor, s_pen0 = statics_constants(robot) if constants is None else constants
    return (_prepared(robot, termination), (*geometry_cached(robot), True, rG),
            (Sst0, float(mg), float(floor), float(s_pen0), float(statics_tol), float(gate)))


def sample_gauss_newton_statics_gated(robot: Robot, z: np.ndarray, termination, world_R_platform: np.ndarray,
                                      world_p_platform: np.ndarray, sigmas, statics_tol: float, gate: float,
                                      args: tuple | None = None):
    """The statics solve of one sample and its conflict gate in one compiled call
    (:func:`sample_gn_statics_gated`): the 10 values of :func:`sample_gauss_newton` of the solve
    that counts (with the statics rows, or, where their chi-square at that solution exceeds
    ``gate``, without them from there), the statics chi-square (NaN without a pose), whether the
    solve without them ran, and the statics solve's iterations. ``sigmas`` (6,): the row's
    statics std per unit weight (None: the robot's). ``args``: :func:`statics_gated_args` of these
    (robot, termination, statics_tol, gate) when the caller holds them."""
    _compiled()
    head, mid, tail = statics_gated_args(robot, termination, statics_tol, gate) if args is None else args
    use = sigmas is not None
    sig = np.ascontiguousarray(sigmas, dtype=float) if use else NO_SIGMAS
    return sample_gn_statics_gated(z, *head, world_R_platform, world_p_platform, *mid, use, sig, *tail)


def statics_constants(robot: Robot, tension_floor_n: float = 0.0, penalty_std_n: float | None = None):
    """(r_G, S, m |g|, floor, s_tau): the constant arguments of the compiled statics rows
    (:func:`cablepose.models.statics.statics_residual`)."""
    from cablepose.models.statics import GRAVITY_MPS2, statics_sigmas

    s_pen = robot.statics_force_std_n if penalty_std_n is None else float(penalty_std_n)
    return (np.ascontiguousarray(robot.center_of_mass_m, dtype=float), 1.0 / statics_sigmas(robot),
            float(robot.mass_kg * np.linalg.norm(GRAVITY_MPS2)), float(tension_floor_n), float(s_pen))


def statics_constants_with(constants: tuple, sigmas) -> tuple:
    """:func:`statics_constants` with the equilibrium rows' std per unit weight ``sigmas`` (6,)
    (a row's :func:`cablepose.models.statics.statics_motion_sigmas`) and the penalty's std its
    force std times m |g|, as :func:`cablepose.models.statics.statics_residual` with ``sigmas``."""
    if sigmas is None:
        return constants
    sig = np.asarray(sigmas, dtype=float)
    rG, _, mg, floor, _ = constants
    return (rG, np.ascontiguousarray(1.0 / sig), mg, floor, float(sig[0] * mg))


def statics_model_one(robot: Robot, world_R_platform: np.ndarray, world_p_platform: np.ndarray, constants=None):
    """(ok, e (6 + n,), J (6 + n, 6), tau (n,)) at one pose, compiled; equal to
    :func:`cablepose.models.statics.statics_residual` (the reference). ``constants``: the
    robot's :func:`statics_constants` when the caller holds them (per-sample loops)."""
    _compiled()
    return statics_one(np.ascontiguousarray(world_R_platform, dtype=float),
                       np.ascontiguousarray(world_p_platform, dtype=float), *_geometry_cached(robot),
                       *(statics_constants(robot) if constants is None else constants))


if numba is not None:

    @numba.njit(cache=True, nogil=True, error_model="numpy")
    def _statics_rows(R, p, A, D, X, Y, Zx, rad, rG, Sst, mg, floor, s_pen, e, Js, tau, valid):
        """:func:`statics_model` at every pose of R (N, 3, 3), p (N, 3) with each row's whitening
        Sst (N, 6) and penalty std s_pen (N,) into e (N, 6 + n), Js (N, 6 + n, 6), tau (N, n)."""
        for k in range(R.shape[0]):
            valid[k] = statics_model(R[k], p[k], A, D, X, Y, Zx, rad, rG, Sst[k], mg, floor, s_pen[k], e[k], Js[k],
                                     tau[k])


def statics_residual_rows(robot: Robot, world_R_platform, world_p_platform, jacobians: bool = True,
                          tension_floor_n: float = 0.0, sigmas=None):
    """:func:`cablepose.models.statics.statics_residual` (the reference) compiled: one pass per pose
    of :func:`statics_model`, equal to rounding (a :class:`~cablepose.models.statics.StaticsResidual`;
    ``sigmas`` (6,) or (N, 6) std per unit weight, None: the robot's). Its validity test is the
    kernel's: the cable model valid and Wt^T Wt's Cholesky pivots above 1e-12 of its largest
    diagonal (the reference: cond(Wt^T Wt) < 1e12 by SVD)."""
    from cablepose.models.statics import GRAVITY_MPS2, StaticsResidual, statics_sigmas

    _compiled()
    R = np.ascontiguousarray(np.asarray(world_R_platform, dtype=float).reshape(-1, 3, 3))
    p = np.ascontiguousarray(np.asarray(world_p_platform, dtype=float).reshape(-1, 3))
    N, n = R.shape[0], robot.n_cables
    mg = robot.mass_kg * float(np.linalg.norm(GRAVITY_MPS2))
    if sigmas is None:
        Sst = np.ascontiguousarray(np.broadcast_to(1.0 / statics_sigmas(robot), (N, 6)))
        s_pen = np.full(N, float(robot.statics_force_std_n))
    else:
        sig = np.broadcast_to(np.asarray(sigmas, dtype=float), (N, 6))
        Sst = np.ascontiguousarray(1.0 / sig)
        s_pen = np.ascontiguousarray(sig[:, 0] * mg)
    e = np.empty((N, 6 + n))
    Js = np.empty((N, 6 + n, 6))
    tau = np.empty((N, n))
    valid = np.empty(N, dtype=np.bool_)
    _statics_rows(R, p, *geometry_cached(robot), np.ascontiguousarray(robot.center_of_mass_m, dtype=float), Sst,
                  float(mg), float(tension_floor_n), s_pen, e, Js, tau, valid)
    return StaticsResidual(e, Js if jacobians else None, tau, valid)


if numba is not None:  # the models layer's single-pose cache evaluates with the compiled model from now on
    PoseModelCache.compiled_model = staticmethod(pose_model)
    # and the calibration model's batches (cablepose.models.calibration.static_model)
    CompiledPrediction.rows = staticmethod(pose_model_rows)
    # and the statics rows' motion fits (cablepose.models.statics.statics_motion_sigmas)
    _statics_model.compiled_second_derivative = second_derivative_rows
