"""One compiled call per streamed sample: the per-packet work of ``cablepose serve`` (issue 22).

:func:`dk_step` runs, for one sample warm-started from the previous pose, what the serve
estimator's Python path (``StreamEstimator._dk`` then ``_honest``, themselves the per-row steps
of :func:`cablepose.solvers.dk.solve_trajectory`) runs, in the same order and with the same
compiled pieces:

1. the whole-sample Gauss-Newton (:func:`cablepose.solvers.kernels.sample_gn`, eq. 12 iterated,
   ITCs 1-5) and the ``poorly_determined`` rule of ``dk._accepted``;
2. the plausibility check of an exactly determined sample (6 residuals);
3. the per-sample fault gate's test (``dk._gated``): a sample with a reading beyond the gate
   (more than 6 residuals) is handed back to the Python path, which re-solves without each
   candidate channel and keeps the removal with the lowest whitened cost (rare on a healthy log);
4. the plausibility check of the result;
5. the honest std (``solvers.honest``): the no-redundancy flag, the running variance factors
   (e_j^2 / (1 - h_jj) of one row in ``stride``, a ring of ``factor_rows`` rows, the factors
   sqrt(median / median(chi2_1)) refreshed every ``factor_every`` rows or at ``MIN_ROWS``), and
   the covariance whitened by sigma f (:func:`cablepose.solvers.leverage._covariances`).

Whatever needs more than this (fewer than 6 readings or an infinite one, a re-seed from an
independent guess after an implausible solution, a covariance whose rank the 1-norm bracket cannot decide) is handed back to the
Python path (``result`` 1, nothing changed) or finished there (``flags`` bit of
:data:`NEED_REFERENCE_COVARIANCE`), so every decision is the Python path's.

The time budget enters as an iteration allowance (the budget left at entry over the running
cost of one iteration): the first solve may use at most that many iterations, a gate re-solve
what is left, and a gate step is skipped (flag ``budget``) when fewer than 2 max(k, 3) are left,
the Python path's rule with its clock replaced by the count.

Import lazily (numba).
"""

from __future__ import annotations

import numpy as np

from cablepose.solvers.kernels import numba

__all__ = ["dk_step", "rotate_rpy", "move_attitude", "fit_cv", "hold_streams", "finite_bits", "out_of_range", "move_held_attitude", "packet_in", "PAR", "IPAR", "OUT_F", "OUT_I", "STATUS_POORLY", "STATUS_BUDGET", "NEED_REFERENCE_COVARIANCE",
           "rpy_into"]

#: float parameters (index in ``par``)
PAR = {"residual_norm_tol": 0, "step_tol": 1, "grad_tol": 2, "max_condition": 3, "max_position_m": 4,
       "max_position_std_m": 5, "max_rotation_std_rad": 6, "gate": 7, "clearance": 8, "rank_cond": 9}
#: int parameters (index in ``ipar``)
IPAR = {"allowance": 0, "max_iterations": 1, "min_iterations": 2, "use_tol": 3, "plausibility": 4, "gate": 5,
        "std_inflation": 6, "sample_e2": 7, "min_rows": 8, "factor_every": 9}
#: outputs: ``out_f`` = [xyz_rpy (6), R (9), p (3), covariance (36), residuals (m)]
OUT_F = {"xyz_rpy": 0, "R": 6, "p": 15, "cov": 18, "residuals": 54}
#: ``out_i`` = [result (0 done, 1 hand back), status, iterations, flag bits, dropped bits, suspect channel (-1),
#: iterations of all the solves]
OUT_I = {"result": 0, "status": 1, "iterations": 2, "flags": 3, "dropped": 4, "suspect": 5, "total_iterations": 6}
STATUS_POORLY = 20  # status: converged but poorly determined (the kernel's codes 1-12 otherwise)
STATUS_BUDGET = 32  # status: the iteration allowance stopped the first solve (its last iterate)
NEED_REFERENCE_COVARIANCE = 1 << 30  # flag: the inflated covariance needs the numpy reference
_MEDIAN_CHI2_1 = 0.454936423119572
# reply flag bits (cablepose.serve.protocol.FLAG_BITS; tested equal)
_DROPPED, _SUSPECT, _NO_REDUNDANCY, _BUDGET, _STD_INFLATED, _WARMING_UP = 1, 3, 4, 5, 11, 13

if numba is not None:
    from cablepose.solvers.kernels import sample_gn
    from cablepose.solvers.leverage import _covariances, _leverage_residuals, _plausibility

    @numba.njit(cache=True, nogil=True, error_model="numpy")
    def rpy_into(R, out, o):
        """out[o:o+3] = roll, pitch, yaw of R (models.rotations.rpy_from_rotation)."""
        out[o] = np.arctan2(R[2, 1], R[2, 2])
        out[o + 1] = np.arctan2(-R[2, 0], np.hypot(R[2, 1], R[2, 2]))
        out[o + 2] = np.arctan2(R[1, 0], R[0, 0])

    @numba.njit(cache=True, nogil=True, error_model="numpy")
    def rotate_rpy(rpy, dphi, out):
        """out = rpy of Exp(dphi) R(rpy) (a world-frame rotation increment applied to an attitude
        reading: models.lie.so3_exp, models.rotations.rotation_from_rpy / rpy_from_rotation)."""
        cr, sr = np.cos(rpy[0]), np.sin(rpy[0])
        cp, sp = np.cos(rpy[1]), np.sin(rpy[1])
        cy, sy = np.cos(rpy[2]), np.sin(rpy[2])
        R = np.empty((3, 3))
        R[0, 0], R[0, 1], R[0, 2] = cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr
        R[1, 0], R[1, 1], R[1, 2] = sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr
        R[2, 0], R[2, 1], R[2, 2] = -sp, cp * sr, cp * cr
        th = np.sqrt(dphi[0] ** 2 + dphi[1] ** 2 + dphi[2] ** 2)
        if th < 1e-4:
            A = 1.0 - th * th / 6.0
            B = 0.5 - th * th / 24.0
        else:
            A = np.sin(th) / th
            B = (1.0 - np.cos(th)) / (th * th)
        W = np.zeros((3, 3))
        W[0, 1], W[0, 2], W[1, 2] = -dphi[2], dphi[1], -dphi[0]
        W[1, 0], W[2, 0], W[2, 1] = dphi[2], -dphi[1], dphi[0]
        E = np.eye(3) + A * W + B * (W @ W)
        rpy_into(E @ R, out, 0)

    @numba.njit(cache=True, nogil=True, error_model="numpy")
    def fit_cv(T, Rs, ps, a, b, coef, xtx_inv, s2):
        """The constant-velocity fit of serve.motion.PoseHistory.fit (degree 1) over the poses a..b-1
        relative to the newest: y_k = [Log(R_k R0^T), p_k - p0] (calibration.model.so3_log),
        least squares in tau = t_k - t0; writes coef (2, 6), (X^T X)^-1 (2, 2) and the residual
        variance s2 (6,). False (nothing written) when X^T X is singular (the numpy fit decides)."""
        K = b - a
        t0 = T[b - 1]
        s0 = float(K)
        s1 = 0.0
        s11 = 0.0
        for k in range(a, b):
            tau = T[k] - t0
            s1 += tau
            s11 += tau * tau
        det = s0 * s11 - s1 * s1
        if not (det > 1e-12 * max(1.0, s0 * s11)):
            return False
        i00, i01, i11 = s11 / det, -s1 / det, s0 / det
        Y = np.empty((K, 6))
        M = np.empty((3, 3))
        for k in range(a, b):
            q = k - a
            for i in range(3):  # M = R_k R0^T
                for j in range(3):
                    M[i, j] = Rs[k, i, 0] * Rs[b - 1, j, 0] + Rs[k, i, 1] * Rs[b - 1, j, 1] + Rs[k, i, 2] * Rs[b - 1, j, 2]
            w0 = 0.5 * (M[2, 1] - M[1, 2])
            w1 = 0.5 * (M[0, 2] - M[2, 0])
            w2 = 0.5 * (M[1, 0] - M[0, 1])
            sn = np.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
            c = (M[0, 0] + M[1, 1] + M[2, 2] - 1.0) / 2.0
            th = np.arctan2(sn, c)
            f = 1.0 if sn < 1e-12 else th / sn
            Y[q, 0], Y[q, 1], Y[q, 2] = w0 * f, w1 * f, w2 * f
            for j in range(3):
                Y[q, 3 + j] = ps[k, j] - ps[b - 1, j]
        for j in range(6):
            y0 = 0.0
            y1 = 0.0
            for k in range(a, b):
                y0 += Y[k - a, j]
                y1 += (T[k] - t0) * Y[k - a, j]
            coef[0, j] = i00 * y0 + i01 * y1
            coef[1, j] = i01 * y0 + i11 * y1
            ss = 0.0
            for k in range(a, b):
                e = Y[k - a, j] - coef[0, j] - coef[1, j] * (T[k] - t0)
                ss += e * e
            s2[j] = ss / max(1, K - 2)
        xtx_inv[0, 0], xtx_inv[0, 1], xtx_inv[1, 0], xtx_inv[1, 1] = i00, i01, i01, i11
        return True

    @numba.njit(cache=True, nogil=True, error_model="numpy")
    def move_attitude(rpy, coef, xtx_inv, s2, tau_from, tau_to, out, var):
        """An attitude reading moved from tau_from to tau_to (s from the fit's newest pose) by a
        constant-velocity motion fit (serve.motion.MotionFit with degree 1: ``coef`` (2, 6),
        ``xtx_inv`` (2, 2), ``s2`` (6,)): out = rpy of Exp(dphi) R(rpy), var (6,) the fit's
        variance of the displacement [dphi, dp] (MotionFit.displacement)."""
        g0 = 0.0
        g1 = tau_to - tau_from
        dphi = np.empty(3)
        for a in range(3):
            dphi[a] = g0 * coef[0, a] + g1 * coef[1, a]
        q = g0 * (xtx_inv[0, 0] * g0 + xtx_inv[0, 1] * g1) + g1 * (xtx_inv[1, 0] * g0 + xtx_inv[1, 1] * g1)
        for a in range(6):
            var[a] = s2[a] * q
        rotate_rpy(rpy, dphi, out)

    @numba.njit(cache=True, nogil=True, error_model="numpy")
    def hold_streams(t, zc, bounds, held, held_t, held_arrival, gap, limit, delay, auto_hold, hold_on, max_auto_hold,
                     live_td, live_held):
        """The stream-by-stream hold bookkeeping of ``StreamEstimator._stream_readings`` (one
        compiled call instead of a few dozen numpy operations per packet): ``bounds`` (k, 2) the
        streams' channel ranges (a == b: none). Each stream wholly present updates its learnt gap
        (``auto_hold``), limit and held reading; a stream wholly absent takes its held reading into
        ``zc`` while it is younger than its limit (``hold_on``). Returns -1 (nothing changed: a
        stream partly present, or absent with readings from different packets: the channel rules
        decide) or the number of live streams, live_td[k] the time stream k describes (NaN: not
        live) and live_held[k] 1 when it is a held reading."""
        k_n = bounds.shape[0]
        for k in range(k_n):  # classify first: nothing changes when the answer is -1
            a, b = bounds[k, 0], bounds[k, 1]
            if a == b:
                continue
            c = 0
            for j in range(a, b):
                if np.isfinite(zc[j]):
                    c += 1
            if 0 < c < b - a:
                return -1
            if c == 0:
                for j in range(a + 1, b):
                    if held_arrival[j] != held_arrival[a]:
                        return -1
        n_live = 0
        for k in range(k_n):
            a, b = bounds[k, 0], bounds[k, 1]
            live_td[k] = np.nan
            live_held[k] = 0
            if a == b:
                continue
            if np.isfinite(zc[a]):
                d = delay[a]
                if auto_hold and np.isfinite(held_arrival[a]):
                    gp = t - held_arrival[a]
                    g = gap[a]
                    g = 0.9 * g + 0.1 * gp if np.isfinite(g) else gp
                    lim = 1.5 * g if 1.5 * g <= max_auto_hold else -1.0
                    for j in range(a, b):
                        gap[j] = g
                        limit[j] = lim
                for j in range(a, b):
                    held[j] = zc[j]
                    held_t[j] = t - d
                    held_arrival[j] = t
                live_td[k] = t - d
                n_live += 1
            elif hold_on and t - held_arrival[a] <= limit[a] + 1e-12 and np.isfinite(held[a]):
                for j in range(a, b):
                    zc[j] = held[j]
                live_td[k] = held_t[a]
                live_held[k] = 1
                n_live += 1
        return n_live

    @numba.njit(cache=True, nogil=True, error_model="numpy")
    def packet_in(t, zc, check_range, lo, hi, bounds, held, held_t, held_arrival, gap, limit, delay, auto_hold,
                  hold_on, max_auto_hold, live_td, live_held, bits):
        """The start of a usual packet in one compiled call (``StreamEstimator._lean_step``): the
        range rule's quick test (:func:`out_of_range`, ``check_range``), the bit mask of the finite
        readings (:func:`finite_bits`, into ``bits[0]``) and the stream-by-stream hold bookkeeping
        (:func:`hold_streams`). Returns -2 (a length out of range) or -1 (a stream partly present:
        the channel rules) with nothing changed, else the number of live streams."""
        if check_range and out_of_range(zc, lo, hi):
            return -2
        bits[0] = finite_bits(zc)
        return hold_streams(t, zc, bounds, held, held_t, held_arrival, gap, limit, delay, auto_hold, hold_on,
                            max_auto_hold, live_td, live_held)

    @numba.njit(cache=True, nogil=True, error_model="numpy")
    def move_held_attitude(zc, a, b, coef, xtx_inv, s2, tau_from, tau_to, held, age, q_rot, lat_var, fresh, std_file,
                           std, tol_file, tol, out, var):
        """The attitude stream zc[a:b] moved from tau_from to tau_to (:func:`move_attitude`); a held
        one (``held``) also gets in ``std`` the variance of the fit's displacement (its largest
        rotation component) plus q_rot age^3 / 3 and ``lat_var`` (an undeclared latency's share),
        and in ``tol`` its ITC 5 threshold tol_file std / std_file (k sigma). ``fresh``: std and
        tol are first set to std_file and tol_file (the packet's first grown stream). Returns
        whether std / tol were written."""
        move_attitude(zc[a:b], coef, xtx_inv, s2, tau_from, tau_to, out, var)
        for j in range(3):
            zc[a + j] = out[j]
        if not held:
            return False
        if fresh:
            for j in range(std.shape[0]):
                std[j] = std_file[j]
                tol[j] = tol_file[j]
        v = max(var[0], max(var[1], var[2])) + q_rot * age ** 3 / 3.0 + lat_var
        for j in range(a, b):
            std[j] = np.sqrt(std[j] ** 2 + v)
            tol[j] = tol_file[j] * (std[j] / std_file[j])
        return True

    @numba.njit(cache=True, nogil=True, error_model="numpy")
    def out_of_range(z, lo, hi):
        """Whether a cable length z[j] (j < lo.size) is below lo[j] or above hi[j] (NaN: no reading,
        in range): serve.causal_faults.CausalRange.any."""
        for j in range(lo.shape[0]):
            if z[j] < lo[j] or z[j] > hi[j]:
                return True
        return False

    @numba.njit(cache=True, nogil=True, error_model="numpy")
    def finite_bits(x):
        """The bit mask of the finite entries of x (bit j = x[j] finite; protocol.bits_from_mask)."""
        bits = 0
        for j in range(x.shape[0]):
            if np.isfinite(x[j]):
                bits |= 1 << j
        return bits

    @numba.njit(cache=True, nogil=True, error_model="numpy")
    def _solve(z, std, is_angle, tol, par, ipar, max_it, R0, p0, A, D, X, Y, Zx, rad):
        return sample_gn(z, std, is_angle, tol, ipar[3] != 0, par[0], max_it, ipar[2], par[1], par[2], par[3],
                         par[4], R0, p0, A, D, X, Y, Zx, rad, False, np.zeros(3), np.ones(6), 1.0, 0.0, 1.0, 0.0)

    @numba.njit(cache=True, nogil=True, error_model="numpy")
    def _status(code, cov, par):
        """dk._accepted's status of a stopped solve (code 1-4), else the code."""
        if code > 4:
            return code
        if not (np.sqrt(cov[3, 3] + cov[4, 4] + cov[5, 5]) <= par[5]
                and np.sqrt(cov[0, 0] + cov[1, 1] + cov[2, 2]) <= par[6]):
            return STATUS_POORLY
        return code

    @numba.njit(cache=True, nogil=True, error_model="numpy")
    def _has_pose(status):
        return status <= 4 or status == STATUS_POORLY

    @numba.njit(cache=True, nogil=True, error_model="numpy")
    def _implausible(R, p, box, par, A, D, X, Y, Zx, rad):
        Xp = np.empty((1, 6))
        Xp[0, 0], Xp[0, 1], Xp[0, 2] = p[0], p[1], p[2]
        rpy_into(R, Xp[0], 3)
        code = np.zeros(1, dtype=np.int64)
        _plausibility(Xp, box[0], box[1], par[8], A, D, X, Y, Zx, rad, code)
        return code[0] != 0

    @numba.njit(cache=True, nogil=True, error_model="numpy")
    def dk_step(z, std, is_angle, tol, par, ipar, box, R0, p0, A, D, X, Y, Zx, rad, factors, e2buf, e2count,
                out_f, out_i):
        """One streamed sample (module docstring). ``z`` (m,) readings (NaN = none), ``std`` and
        ``tol`` (m,) the sigma and ITC 5 threshold of each reading, (R0, p0) the warm start;
        ``factors`` (m,), ``e2buf`` (factor_rows, m) and ``e2count`` (1,) the running variance
        factors' state (updated); results in ``out_f`` / ``out_i`` (:data:`OUT_F`, :data:`OUT_I`)."""
        m = z.shape[0]
        allow = ipar[0]
        max_iter = ipar[1]
        out_i[0] = 0
        out_i[3] = 0
        out_i[4] = 0
        out_i[5] = -1
        n_used = 0
        for j in range(m):
            if np.isfinite(z[j]):
                n_used += 1
            elif np.isinf(z[j]):
                out_i[0] = 1  # an infinite reading: solve_sample's nonfinite_measurement (the Python path)
                out_i[6] = 0
                return
        if n_used < 6:  # too few measurements: the Python path says so
            out_i[0] = 1
            out_i[6] = 0
            return
        cap = min(allow, max_iter)
        capped = cap < max_iter
        code, k, r, _, _, _, _, cov, R, p = _solve(z, std, is_angle, tol, par, ipar, max(cap, 1), R0, p0,
                                                           A, D, X, Y, Zx, rad)
        used_it = k
        if capped and code == 5:  # the allowance stopped it: its last iterate, status budget
            out_i[1] = STATUS_BUDGET
            out_i[2] = k
            out_i[6] = k
            out_i[3] |= 1 << _BUDGET
            if ipar[6] and e2count[0] < ipar[8]:
                out_i[3] |= 1 << _WARMING_UP
            _write(R, p, cov, r, out_f)
            return
        status = _status(code, cov, par)
        if ipar[4] and n_used == 6 and _has_pose(status) and _implausible(R, p, box, par, A, D, X, Y, Zx, rad):
            out_i[0] = 1  # re-seed: the Python path
            out_i[6] = used_it
            return
        if ipar[5] and _has_pose(status):  # the fault gate (dk._gated): its choice is the Python path's
            best = -1.0
            nfin = 0
            for j in range(m):
                e = np.abs(r[j]) / std[j]
                if np.isfinite(e):
                    nfin += 1
                    if e > best:
                        best = e
            if nfin > 6 and best > par[7]:
                out_i[0] = 1  # a reading beyond the gate: the candidates' re-solves run in Python
                out_i[6] = used_it
                return
        if ipar[4] and _has_pose(status) and _implausible(R, p, box, par, A, D, X, Y, Zx, rad):
            out_i[0] = 1
            out_i[6] = used_it
            return
        out_i[1] = status
        out_i[2] = k
        out_i[6] = used_it
        has = _has_pose(status)
        n_res = 0
        for j in range(m):
            if np.isfinite(r[j]):
                n_res += 1
        if has and n_res == 6:
            out_i[3] |= 1 << _NO_REDUNDANCY
        _write(R, p, cov, r, out_f)
        if not has:
            for a in range(36):
                out_f[18 + a] = np.nan
            for a in range(6):
                out_f[a] = np.nan
        if not ipar[6]:
            return
        min_rows = ipar[8]
        if has and n_res > 6 and ipar[7]:
            Xp = np.empty((1, 6))
            for a in range(6):
                Xp[0, a] = out_f[a]
            rr = np.empty((1, m))
            w = np.empty(m)
            for j in range(m):
                rr[0, j] = r[j]
                w[j] = 1.0 / std[j]
            e2 = np.full((1, m), np.nan)
            lc = np.zeros(1, dtype=np.int8)
            _leverage_residuals(Xp, rr, w, A, D, X, Y, Zx, rad, e2, lc)
            if lc[0] == 0:
                rows = e2buf.shape[0]
                slot = e2count[0] % rows
                for j in range(m):
                    e2buf[slot, j] = e2[0, j]
                e2count[0] += 1
                if e2count[0] % ipar[9] == 0 or e2count[0] == min_rows:
                    nb = min(e2count[0], rows)
                    v = np.empty(nb)
                    for j in range(m):
                        q = 0
                        for i in range(nb):
                            if np.isfinite(e2buf[i, j]):
                                v[q] = e2buf[i, j]
                                q += 1
                        f = 1.0
                        if q >= min_rows:
                            f = np.sqrt(np.median(v[:q]) / _MEDIAN_CHI2_1)
                        factors[j] = max(1.0, f)
        if e2count[0] < min_rows:
            out_i[3] |= 1 << _WARMING_UP
        inflate = False
        for j in range(m):
            if factors[j] > 1.0:
                inflate = True
        if not (has and inflate):
            return
        for a in range(36):
            if not np.isfinite(out_f[18 + a]):
                return
        Xp = np.empty((1, 6))
        for a in range(6):
            Xp[0, a] = out_f[a]
        used = np.empty((1, m), dtype=np.bool_)
        w = np.empty(m)
        for j in range(m):
            used[0, j] = np.isfinite(r[j])
            w[j] = 1.0 / (std[j] * factors[j])
        c = np.full((1, 6, 6), np.nan)
        cc = np.zeros(1, dtype=np.int8)
        _covariances(Xp, used, w, par[9], A, D, X, Y, Zx, rad, c, cc)
        if cc[0] != 0:
            out_i[3] |= NEED_REFERENCE_COVARIANCE
            return
        for a in range(6):
            for b in range(6):
                if not np.isfinite(c[0, a, b]):
                    return
        out_i[3] |= 1 << _STD_INFLATED
        for a in range(6):
            for b in range(6):
                out_f[18 + 6 * a + b] = c[0, a, b]
        if status <= 4 and not (np.sqrt(c[0, 3, 3] + c[0, 4, 4] + c[0, 5, 5]) <= par[5]
                                and np.sqrt(c[0, 0, 0] + c[0, 1, 1] + c[0, 2, 2]) <= par[6]):
            out_i[1] = STATUS_POORLY

    @numba.njit(cache=True, nogil=True, error_model="numpy")
    def _write(R, p, cov, r, out_f):
        for a in range(3):
            out_f[a] = p[a]
            out_f[15 + a] = p[a]
            for b in range(3):
                out_f[6 + 3 * a + b] = R[a, b]
        rpy_into(R, out_f, 3)
        for a in range(6):
            for b in range(6):
                out_f[18 + 6 * a + b] = cov[a, b]
        for j in range(r.shape[0]):
            out_f[54 + j] = r[j]
