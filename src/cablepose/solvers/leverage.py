"""Compiled (numba) per-row least-squares diagnostics at given poses, equal to the numpy reference.

The fault detectors and the honest std evaluate the model once more at every solution and
work with the whitened Jacobian Jw (m, 6) of each row: the hat matrix Jw (Jw^T Jw)^-1 Jw^T,
its diagonal (the leverages h_jj), the least-squares residuals one Gauss-Newton step on, and
the covariance (Jw^T Jw)^-1 (paper eq. 12). In numpy that is a stack of (N, m, 6) temporaries,
SVD-based rank or condition tests and multi-operand ``einsum`` calls (about 20 us per row in
all on the paper log); here it is one pass per row with the compiled model of
:mod:`cablepose.solvers.kernels` (eqs. 1-3 and the attitude) and no temporaries.

* :func:`projection_rows` - :func:`cablepose.solvers.faults._residual_projection`.
* :func:`leverage_residual_rows` - the per-row part of
  :func:`cablepose.solvers.honest.variance_factors` (e_j^2 / (1 - h_jj)).
* :func:`covariance_rows` - :func:`cablepose.solvers.honest.inflated_covariance`.
* :func:`statics_covariance_rows` - the same with the statics rows (issue 21; the honest std of
  a run with statics rows).
* :func:`slip_scan_rows` - the window statistics of the slip detector
  (:func:`cablepose.solvers.faults._slip_scan`; no model, one pass without (N, m) temporaries).
* :func:`pose_std_rows` - :func:`cablepose.solvers.uncertainty.pose_std_from_covariance`.
* :func:`plausibility_rows` - the geometric checks of
  :func:`cablepose.solvers.plausibility.plausibility_codes` (valid cable model, attachment points
  below their exits, workspace box; the statics check stays in numpy).

The numpy functions stay the reference (``kernel="numpy"``). Decisions that the reference
takes from an SVD (``cond(H) < 1e12``, ``matrix_rank(H) == 6``) are taken here from the
1-norm bracket cond_2(H) in [cond_1(H) / 6, 6 cond_1(H)]; a row whose bracket straddles the
limit, or whose normal matrix is singular or not finite, is handed back (``code``) and the
caller runs the numpy reference on it, so every decision is the reference's. Values agree with
the reference to rounding (about 1e-15 relative; tests hold them to 1e-12).

Import lazily (numba).
"""

from __future__ import annotations

import numpy as np

from cablepose.models.robot import Robot
from cablepose.solvers.kernels import geometry_cached, numba, resolve

__all__ = ["projection_rows", "leverage_residual_rows", "covariance_rows", "statics_covariance_rows", "plausibility_rows", "slip_scan_rows", "pose_std_rows", "resolve"]

#: reference limits (see faults._residual_projection and numpy.linalg.matrix_rank for n = 6)
COND_LIMIT = 1e12
RANK_COND = 1.0 / (6.0 * np.finfo(float).eps)

if numba is not None:
    from cablepose.solvers.kernels import chol_factor, chol_solve, inverse, model, statics_model_gram

    @numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
    def _rotation(X, s, R):
        """R = Rz(yaw) Ry(pitch) Rx(roll) of X[s, 3:] (as models.rotations.rotation_from_rpy)."""
        cr, sr = np.cos(X[s, 3]), np.sin(X[s, 3])
        cp, sp = np.cos(X[s, 4]), np.sin(X[s, 4])
        cy, sy = np.cos(X[s, 5]), np.sin(X[s, 5])
        R[0, 0] = cy * cp
        R[0, 1] = cy * sp * sr - sy * cr
        R[0, 2] = cy * sp * cr + sy * sr
        R[1, 0] = sy * cp
        R[1, 1] = sy * sp * sr + cy * cr
        R[1, 2] = sy * sp * cr - cy * sr
        R[2, 0] = -sp
        R[2, 1] = cp * sr
        R[2, 2] = cp * cr

    @numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
    def _normal(Jw, H):
        """H = Jw^T Jw; False when not finite."""
        m = Jw.shape[0]
        fin = True
        for i in range(6):
            for j in range(i, 6):
                acc = 0.0
                for k in range(m):
                    acc += Jw[k, i] * Jw[k, j]
                H[i, j] = acc
                H[j, i] = acc
                if not np.isfinite(acc):
                    fin = False
        return fin

    @numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
    def _cond1(H, Hi):
        """||H||_1 ||H^-1||_1 (columns' absolute sums)."""
        a = 0.0
        b = 0.0
        for j in range(6):
            sa = 0.0
            sb = 0.0
            for i in range(6):
                sa += np.abs(H[i, j])
                sb += np.abs(Hi[i, j])
            a = max(a, sa)
            b = max(b, sb)
        return a * b

    @numba.njit(cache=True, nogil=True, error_model="numpy")
    def _projection(X, Z, std, is_angle, A, D, Xa, Ya, Za, rad, rw_out, q_out, code):
        N, m = Z.shape
        pi = np.pi
        R = np.empty((3, 3))
        p = np.empty(3)
        h = np.empty(m)
        J = np.empty((m, 6))
        valid = np.empty(m, dtype=np.bool_)
        used = np.empty(m, dtype=np.bool_)
        rw = np.empty(m)
        Jw = np.empty((m, 6))
        H = np.empty((6, 6))
        Hi = np.empty((6, 6))
        W = np.empty((6, 12))
        g = np.empty(6)
        d = np.empty(6)
        for s in range(N):
            _rotation(X, s, R)
            p[0], p[1], p[2] = X[s, 0], X[s, 1], X[s, 2]
            model(R, p, A, D, Xa, Ya, Za, rad, h, J, valid)
            for j in range(m):
                e = h[j] - Z[s, j]
                if is_angle[j]:
                    e = pi - np.mod(pi - e, 2.0 * pi)
                used[j] = np.isfinite(e) and valid[j]
                if used[j]:
                    rw[j] = e / std[j]
                    for c in range(6):
                        Jw[j, c] = J[j, c] / std[j]
                else:
                    rw[j] = 0.0
                    for c in range(6):
                        Jw[j, c] = 0.0
            if not _normal(Jw, H) or not inverse(H, Hi, W):
                code[s] = 2
                continue
            est = _cond1(H, Hi)
            if not 6.0 * est < 1e12:
                code[s] = 1 if est / 6.0 >= 1e12 else 2
                continue
            code[s] = 0
            for i in range(6):
                acc = 0.0
                for k in range(m):
                    acc += Jw[k, i] * rw[k]
                g[i] = acc
            for i in range(6):
                acc = 0.0
                for j in range(6):
                    acc += Hi[i, j] * g[j]
                d[i] = acc
            for k in range(m):
                if not used[k]:
                    continue
                lev = 0.0
                proj = 0.0
                for i in range(6):
                    t = 0.0
                    for j in range(6):
                        t += Hi[i, j] * Jw[k, j]
                    lev += Jw[k, i] * t
                    proj += Jw[k, i] * d[i]
                q_out[s, k] = 1.0 - lev
                rw_out[s, k] = rw[k] - proj

    @numba.njit(cache=True, nogil=True, error_model="numpy")
    def _leverage_residuals(X, r, w, A, D, Xa, Ya, Za, rad, e2_out, code):
        N, m = r.shape
        R = np.empty((3, 3))
        p = np.empty(3)
        h = np.empty(m)
        J = np.empty((m, 6))
        valid = np.empty(m, dtype=np.bool_)
        ew = np.empty(m)
        Jw = np.empty((m, 6))
        H = np.empty((6, 6))
        Hi = np.empty((6, 6))
        W = np.empty((6, 12))
        g = np.empty(6)
        d = np.empty(6)
        for s in range(N):
            _rotation(X, s, R)
            p[0], p[1], p[2] = X[s, 0], X[s, 1], X[s, 2]
            model(R, p, A, D, Xa, Ya, Za, rad, h, J, valid)
            for j in range(m):
                if np.isfinite(r[s, j]):
                    ew[j] = r[s, j] * w[j]
                    for c in range(6):
                        Jw[j, c] = J[j, c] * w[j]
                else:
                    ew[j] = 0.0
                    for c in range(6):
                        Jw[j, c] = 0.0
            if not _normal(Jw, H) or not inverse(H, Hi, W):
                code[s] = 1
                continue
            code[s] = 0
            for i in range(6):
                acc = 0.0
                for k in range(m):
                    acc += Jw[k, i] * ew[k]
                g[i] = acc
            for i in range(6):
                acc = 0.0
                for j in range(6):
                    acc += Hi[i, j] * g[j]
                d[i] = acc
            for k in range(m):
                if not np.isfinite(r[s, k]):
                    continue
                lev = 0.0
                proj = 0.0
                for i in range(6):
                    t = 0.0
                    for j in range(6):
                        t += Hi[i, j] * Jw[k, j]
                    lev += Jw[k, i] * t
                    proj += Jw[k, i] * d[i]
                if lev < 0.999:
                    e = ew[k] - proj
                    e2_out[s, k] = e * e / (1.0 - lev)

    @numba.njit(cache=True, nogil=True, error_model="numpy")
    def _row_covariance(Jw, H, Hi, W, rank_cond, cov_out, code, s):
        """Row s's covariance (J^T W J)^-1, symmetrized, from its whitened Jacobian Jw; code 1
        (and no covariance) when J^T W J is singular or its condition number reaches rank_cond."""
        if not _normal(Jw, H) or not inverse(H, Hi, W) or not 6.0 * _cond1(H, Hi) < rank_cond:
            code[s] = 1
            return
        code[s] = 0
        for i in range(6):
            for j in range(6):
                cov_out[s, i, j] = 0.5 * (Hi[i, j] + Hi[j, i])

    @numba.njit(cache=True, nogil=True, error_model="numpy")
    def _covariances(X, used, w, rank_cond, A, D, Xa, Ya, Za, rad, cov_out, code):
        N, m = used.shape
        R = np.empty((3, 3))
        p = np.empty(3)
        h = np.empty(m)
        J = np.empty((m, 6))
        valid = np.empty(m, dtype=np.bool_)
        Jw = np.empty((m, 6))
        H = np.empty((6, 6))
        Hi = np.empty((6, 6))
        W = np.empty((6, 12))
        for s in range(N):
            _whitened_row(X, s, used, w, A, D, Xa, Ya, Za, rad, R, p, h, J, valid, Jw)
            _row_covariance(Jw, H, Hi, W, rank_cond, cov_out, code, s)

    @numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
    def _whitened_row(X, s, used, w, A, D, Xa, Ya, Za, rad, R, p, h, J, valid, Jw):
        """Row s's pose (R, p) from X[s], the model there (h, J, valid) and the readings' whitened
        Jacobian rows Jw[:m] = J w (zero where a reading is unused)."""
        m = used.shape[1]
        _rotation(X, s, R)
        p[0], p[1], p[2] = X[s, 0], X[s, 1], X[s, 2]
        model(R, p, A, D, Xa, Ya, Za, rad, h, J, valid)
        for j in range(m):
            for c in range(6):
                Jw[j, c] = J[j, c] * w[j] if used[s, j] else 0.0


    @numba.njit(cache=True, nogil=True, error_model="numpy")
    def _statics_covariances(X, used, w, has_st, Sst, s_pen, rank_cond, A, D, Xa, Ya, Za, rad, rG, mg, floor,
                             cov_out, code):
        """:func:`_covariances` with each row's 6 statics equilibrium rows (``has_st``; their
        whitening Sst (N, 6) and penalty std s_pen (N,)) below the readings' rows. A row whose
        statics rows the reference would not take as they are here (the cable model invalid, or
        cond(Wt^T Wt) not certainly below 1e12: its Frobenius bound) is handed back (code 1)."""
        N, m = used.shape
        n = A.shape[0]
        R = np.empty((3, 3))
        p = np.empty(3)
        h = np.empty(m)
        J = np.empty((m, 6))
        valid = np.empty(m, dtype=np.bool_)
        Jw = np.empty((m + 6, 6))
        H = np.empty((6, 6))
        Hi = np.empty((6, 6))
        W = np.empty((6, 12))
        e = np.empty(6 + n)
        Js = np.empty((6 + n, 6))
        tau = np.empty(n)
        G = np.empty((n, n))
        C = np.empty((n, n))
        for s in range(N):
            _whitened_row(X, s, used, w, A, D, Xa, Ya, Za, rad, R, p, h, J, valid, Jw)
            for q in range(6):
                for c in range(6):
                    Jw[m + q, c] = 0.0
            if has_st[s]:
                if not statics_model_gram(R, p, A, D, Xa, Ya, Za, rad, rG, Sst[s], mg, floor, s_pen[s], e, Js, tau,
                                          G) or not _gram_certain(G, C, 1e12):
                    code[s] = 1
                    continue
                fin = True
                for q in range(6):
                    for c in range(6):
                        Jw[m + q, c] = Js[q, c]
                        if not np.isfinite(Js[q, c]):
                            fin = False
                if not fin:
                    code[s] = 1
                    continue
            _row_covariance(Jw, H, Hi, W, rank_cond, cov_out, code, s)

    @numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
    def _gram_certain(G, C, limit):
        """True when cond_2(G) < limit is certain: ||G||_F ||G^-1||_F (an upper bound of it, G^-1
        from the Cholesky factor C C^T = G, workspace C) is below ``limit``."""
        n = G.shape[0]
        gf = 0.0
        for a in range(n):
            for b in range(n):
                gf += G[a, b] * G[a, b]
        if not chol_factor(G, C, 0.0):
            return False
        # G^-1 column by column (forward and back substitution of e_k), its Frobenius norm
        gi = 0.0
        y = np.empty(n)
        for k in range(n):
            for a in range(n):
                y[a] = 1.0 if a == k else 0.0
            chol_solve(C, y)
            for a in range(n):
                gi += y[a] * y[a]
        bound = np.sqrt(gf) * np.sqrt(gi)
        return np.isfinite(bound) and bound < limit

    @numba.njit(cache=True, nogil=True, error_model="numpy")
    def _plausibility(X, lo, hi, clearance, A, D, Xa, Ya, Za, rad, code):
        """Codes of plausibility.plausibility_codes (statics off): the attachment points a_i and
        exit points b_i of models.kinematics.cable_kinematics (eqs. 1-3, same order of operations)."""
        N = X.shape[0]
        n = A.shape[0]
        R = np.empty((3, 3))
        for s in range(N):
            _rotation(X, s, R)
            p0, p1, p2 = X[s, 0], X[s, 1], X[s, 2]
            have = np.isfinite(p0) and np.isfinite(p1) and np.isfinite(p2)
            for a in range(3):
                for b in range(3):
                    if not np.isfinite(R[a, b]):
                        have = False
            if not have:
                code[s] = 0
                continue
            valid = True
            above = False
            for i in range(n):
                a0 = p0 + R[0, 0] * A[i, 0] + R[0, 1] * A[i, 1] + R[0, 2] * A[i, 2]
                a1 = p1 + R[1, 0] * A[i, 0] + R[1, 1] * A[i, 1] + R[1, 2] * A[i, 2]
                a2 = p2 + R[2, 0] * A[i, 0] + R[2, 1] * A[i, 1] + R[2, 2] * A[i, 2]
                h0, h1, h2 = a0 - D[i, 0], a1 - D[i, 1], a2 - D[i, 2]
                rx = h0 * Xa[i, 0] + h1 * Xa[i, 1] + h2 * Xa[i, 2]
                ry = h0 * Ya[i, 0] + h1 * Ya[i, 1] + h2 * Ya[i, 2]
                rz = h0 * Za[i, 0] + h1 * Za[i, 1] + h2 * Za[i, 2]
                r = rad[i]
                ru = np.hypot(rx, ry)
                cs, sn = rx / ru, ry / ru
                t = rz / ru
                disc = t * t + 1.0 - 2.0 * r / ru
                if not ((ru > 0) and (disc > 0) and np.isfinite(disc)):
                    valid = False
                    continue
                psi = 2.0 * np.arctan(t + np.sqrt(disc))
                u2 = cs * Xa[i, 2] + sn * Ya[i, 2]
                b2 = D[i, 2] + r * (1.0 + np.cos(psi)) * u2 + (r * np.sin(psi)) * Za[i, 2]
                if a2 >= b2 - clearance:
                    above = True
            c = 0 if valid else 8  # INVALID
            if valid and above:
                c |= 1  # CABLE_ABOVE_EXIT
            if p0 < lo[0] or p1 < lo[1] or p2 < lo[2] or p0 > hi[0] or p1 > hi[1] or p2 > hi[2]:
                c |= 2  # OUTSIDE_WORKSPACE
            code[s] = c


    @numba.njit(cache=True, nogil=True, error_model="numpy")
    def _slip_scan(rw, q, fin, w, steady, clip, best, a_best, t_best, energy):
        """faults._slip_scan (numpy reference) in one pass: running sums of the winsorized
        residuals, q and the counts (sequential, as np.cumsum), then the window statistics of
        every candidate row with the same operations."""
        N, m = rw.shape
        cs = np.zeros((N + 1, m))
        cq = np.zeros((N + 1, m))
        cn = np.zeros((N + 1, m))
        for r in range(N):
            for j in range(m):
                if fin[r, j]:
                    v = rw[r, j]
                    v = -clip if v < -clip else (clip if v > clip else v)
                    cs[r + 1, j] = cs[r, j] + v
                    cq[r + 1, j] = cq[r, j] + q[r, j]
                    cn[r + 1, j] = cn[r, j] + 1.0
                else:
                    cs[r + 1, j] = cs[r, j] + 0.0
                    cq[r + 1, j] = cq[r, j] + 0.0
                    cn[r + 1, j] = cn[r, j]
        need = max(2, w // 2)
        K = N - 2 * w + 1
        for k in range(K):
            i = w + k
            e_sum = 0.0
            s_sum = 0.0
            s_cnt = 0
            bj = 0
            ba = -1.0
            bt = 0.0
            for j in range(m):
                nl = cn[i, j] - cn[i - w, j]
                nr = cn[i + w, j] - cn[i, j]
                ok = steady[k] and nl >= need and nr >= need
                D = 0.0
                T = 0.0
                if ok:
                    D = (cs[i + w, j] - cs[i, j]) / nr - (cs[i, j] - cs[i - w, j]) / nl
                    Q = (cq[i + w, j] - cq[i - w, j]) / (nl + nr)
                    if Q > 1e-6:
                        T = D / np.sqrt(Q * (1.0 / nl + 1.0 / nr))
                    s_sum += 1.0 / nl + 1.0 / nr
                    s_cnt += 1
                if not np.isfinite(D):
                    D = 0.0
                if not np.isfinite(T):
                    T = 0.0
                e_sum += D * D
                a = np.abs(T)
                if a > ba:
                    ba = a
                    bj = j
                    bt = T
            best[k] = bj
            a_best[k] = ba
            t_best[k] = bt
            scale = s_sum / s_cnt if s_cnt > 0 else np.nan
            energy[k] = e_sum / scale if np.isfinite(scale) else 0.0


    @numba.njit(cache=True, nogil=True, error_model="numpy")
    def _pose_std(X, C, out):
        """uncertainty.pose_std_from_covariance: sqrt of the diagonals of R S_vv R^T and E S_ww E^T."""
        N = X.shape[0]
        R = np.empty((3, 3))
        E = np.zeros((3, 3))
        for s in range(N):
            _rotation(X, s, R)
            cr, sr = np.cos(X[s, 3]), np.sin(X[s, 3])
            cp = np.cos(X[s, 4])
            tp = np.tan(X[s, 4])
            inv_cp = 1.0 / cp
            E[0, 0] = 1.0
            E[0, 1] = sr * tp
            E[0, 2] = cr * tp
            E[1, 1] = cr
            E[1, 2] = -sr
            E[2, 1] = sr * inv_cp
            E[2, 2] = cr * inv_cp
            for i in range(3):
                vp = 0.0
                va = 0.0
                for k in range(3):
                    tp_ = 0.0
                    ta = 0.0
                    for j in range(3):
                        tp_ += R[i, j] * C[s, 3 + j, 3 + k]
                        ta += E[i, j] * C[s, j, k]
                    vp += tp_ * R[i, k]
                    va += ta * E[i, k]
                if vp < 0.0:
                    vp = 0.0
                if va < 0.0:
                    va = 0.0
                out[s, i] = np.sqrt(vp)
                out[s, 3 + i] = np.sqrt(va)


    @numba.njit(cache=True, nogil=True, error_model="numpy")
    def _covariances_jw(Jw0, used, scale, rank_cond, cov_out, code):
        """_covariances from the whitened Jacobians Jw0 (N, m, 6) the solve left (whitened by the
        file's sigmas), each reading's row scaled by ``scale`` (m,) = 1 / factor: no model."""
        N, m = used.shape
        Jw = np.empty((m, 6))
        H = np.empty((6, 6))
        Hi = np.empty((6, 6))
        W = np.empty((6, 12))
        for s in range(N):
            for j in range(m):
                for c in range(6):
                    Jw[j, c] = Jw0[s, j, c] * scale[j] if used[s, j] else 0.0
            _row_covariance(Jw, H, Hi, W, rank_cond, cov_out, code, s)


def _c(a, dtype=float):
    return np.ascontiguousarray(a, dtype=dtype)


def projection_rows(robot: Robot, Z: np.ndarray, xyz_rpy: np.ndarray):
    """(rw (N, m), q (N, m), code (N,)) of finite poses ``xyz_rpy``: as the numpy
    ``faults._residual_projection`` on rows with code 0 (NaN where a reading is unused); code 1:
    the reference's condition test fails for sure (all NaN); code 2: undecided here (run the
    reference)."""
    Z = _c(Z)
    N, m = Z.shape
    rw = np.full((N, m), np.nan)
    q = np.full((N, m), np.nan)
    code = np.zeros(N, dtype=np.int8)
    is_angle = np.zeros(m, dtype=np.bool_)
    is_angle[robot.angle_channels] = True
    _projection(_c(xyz_rpy), Z, _c(robot.channel_std), is_angle, *geometry_cached(robot), rw, q, code)
    return rw, q, code


def leverage_residual_rows(robot: Robot, xyz_rpy: np.ndarray, residuals: np.ndarray, w: np.ndarray):
    """(e2 (N, m), code (N,)): e_j^2 / (1 - h_jj) of ``honest.variance_factors`` with whitening
    weights ``w`` (m,) = 1 / (sigma f) at finite poses (NaN where unused or h_jj >= 0.999); code 1
    where the normal matrix is singular or not finite (the reference decides)."""
    r = _c(residuals)
    N, m = r.shape
    e2 = np.full((N, m), np.nan)
    code = np.zeros(N, dtype=np.int8)
    _leverage_residuals(_c(xyz_rpy), r, _c(w), *geometry_cached(robot), e2, code)
    return e2, code


def covariance_rows(robot: Robot, xyz_rpy: np.ndarray, used: np.ndarray, w: np.ndarray, jacobian=None,
                    factors=None):
    """(cov (N, 6, 6), code (N,)): ``honest.inflated_covariance`` at finite poses with whitening
    weights ``w`` (m,) = 1 / (sigma f) on the ``used`` readings; code 1 where full rank is not
    certain here (the reference decides). ``jacobian`` (N, m, 6), ``factors`` (m,): the
    whitened Jacobians at these poses (batch DK's diagnostics, whitened by the file's sigmas) and
    the factors f: the covariance from them instead of the model (the same to rounding)."""
    used = _c(used, np.bool_)
    N = used.shape[0]
    cov = np.full((N, 6, 6), np.nan)
    code = np.zeros(N, dtype=np.int8)
    if jacobian is not None:
        _covariances_jw(_c(jacobian), used, _c(1.0 / np.asarray(factors, dtype=float)), float(RANK_COND), cov, code)
        return cov, code
    _covariances(_c(xyz_rpy), used, _c(w), float(RANK_COND), *geometry_cached(robot), cov, code)
    return cov, code


def statics_covariance_rows(robot: Robot, xyz_rpy: np.ndarray, used: np.ndarray, w: np.ndarray, sigmas=None):
    """(cov (N, 6, 6), code (N,)): ``honest._statics_covariance`` (the readings' whitened rows,
    weights ``w`` (m,), and the statics equilibrium rows of the rows whose ``sigmas`` (N, 6), std
    per unit weight, are finite; None: the robot's everywhere) at finite poses; code 1 where the
    reference decides (full rank or the statics rows not certain here)."""
    from cablepose.models.statics import statics_sigmas
    from cablepose.solvers.kernels import statics_constants

    used = _c(used, np.bool_)
    N = used.shape[0]
    rG, _, mg, floor, s_pen0 = statics_constants(robot)
    if sigmas is None:
        sig = np.broadcast_to(statics_sigmas(robot), (N, 6))
        pen = np.full(N, float(s_pen0))
    else:
        sig = np.asarray(sigmas, dtype=float).reshape(N, 6)
        pen = sig[:, 0] * mg
    has = np.isfinite(sig).all(axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        Sst = _c(np.where(has[:, None], 1.0 / sig, 1.0))
    pen = _c(np.where(has, pen, 1.0))
    cov = np.full((N, 6, 6), np.nan)
    code = np.zeros(N, dtype=np.int8)
    _statics_covariances(_c(xyz_rpy), used, _c(w), _c(has, np.bool_), Sst, pen, float(RANK_COND),
                         *geometry_cached(robot), rG, float(mg), float(floor), cov, code)
    return cov, code


def plausibility_rows(robot: Robot, xyz_rpy: np.ndarray, box: np.ndarray, exit_clearance_m: float) -> np.ndarray:
    """(N,) int64 codes of :func:`cablepose.solvers.plausibility.plausibility_codes` without the
    statics check, for poses ``xyz_rpy`` (N, 6) and the workspace ``box`` (2, 3)."""
    X = _c(np.atleast_2d(xyz_rpy))
    code = np.zeros(X.shape[0], dtype=np.int64)
    box = _c(box)
    _plausibility(X, box[0], box[1], float(exit_clearance_m), *geometry_cached(robot), code)
    return code


def slip_scan_rows(rw: np.ndarray, q: np.ndarray, fin: np.ndarray, w: int, steady: np.ndarray, clip: float):
    """(best, a_best, t_best, energy) of :func:`cablepose.solvers.faults._slip_scan`, compiled."""
    rw = _c(rw)
    K = rw.shape[0] - 2 * int(w) + 1
    best = np.zeros(K, dtype=np.int64)
    a_best, t_best, energy = np.zeros(K), np.zeros(K), np.zeros(K)
    _slip_scan(rw, _c(q), _c(fin, np.bool_), int(w), _c(steady, np.bool_), float(clip), best, a_best, t_best, energy)
    return best, a_best, t_best, energy


def pose_std_rows(xyz_rpy: np.ndarray, covariance: np.ndarray) -> np.ndarray:
    """(N, 6) std of :func:`cablepose.solvers.uncertainty.pose_std_from_covariance`, compiled."""
    X = _c(np.atleast_2d(xyz_rpy))
    out = np.empty((X.shape[0], 6))
    _pose_std(X, _c(np.asarray(covariance).reshape(-1, 6, 6)), out)
    return out
