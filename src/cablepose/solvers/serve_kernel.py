"""One compiled call per streamed sample: the per-packet work of ``cablepose serve`` (issue 22).

:func:`dk_step` runs, for one sample warm-started from the previous pose, what the serve
estimator's Python path (``StreamEstimator._dk`` then ``_honest``, themselves the per-row steps
of :func:`cablepose.solvers.dk.solve_trajectory`) runs, in the same order and with the same
compiled pieces:

1. the whole-sample Gauss-Newton (:func:`cablepose.solvers.kernels.sample_gn`, eq. 12 iterated,
   ITCs 1-5) and the ``poorly_determined`` rule of ``dk._accepted``;
2. the plausibility check of an exactly determined sample (6 residuals);
3. the per-sample fault gate (``StreamEstimator._gated``, itself ``dk._gated`` with a deadline):
   while the largest |r / sigma| is beyond the gate, the candidates of
   :func:`cablepose.solvers.faults.gate_candidates` (the compiled leave-one-out projection of
   ``faults._residual_projection``), a re-solve without each from the sample's solution, and
   :func:`cablepose.solvers.faults.gate_decide`'s rule (:func:`gate_step`: its compiled twin,
   tested equal); with ``ipar["gate_compiled"]`` 0 such a sample is handed back to the Python
   path instead (the old lane, kept as the reference);
4. the plausibility check of the result;
5. the honest std (``solvers.honest``): the no-redundancy flag, the running variance factors
   (e_j^2 / (1 - h_jj) of one row in ``stride``, a ring of ``factor_rows`` rows, the factors
   sqrt(median / median(chi2_1)) refreshed every ``factor_every`` rows or at ``MIN_ROWS``: each
   channel's ring is also kept sorted, one shift per new row (:func:`e2_push`), so a refresh
   reads its medians in O(1) instead of selecting over the ring), and the covariance whitened by
   sigma f (:func:`cablepose.solvers.leverage._covariances`).

Whatever needs more than this (fewer than 6 readings or an infinite one, a re-seed from an
independent guess after an implausible solution, a covariance whose rank the 1-norm bracket cannot decide) is handed back to the
Python path (``result`` 1, nothing changed) or finished there (``flags`` bit of
:data:`NEED_REFERENCE_COVARIANCE`), so every decision is the Python path's.

The time budget enters as an iteration allowance (the budget left at entry over the running
cost of one iteration): the first solve may use at most that many iterations, a gate re-solve
what is left, and a gate step is skipped (flag ``budget``) when fewer than 2 max(k, 3) are left,
the Python path's rule with its clock replaced by the count.

:func:`lean_packet` wraps the usual packet around it in the same call (the packet's bookkeeping,
the held attitude's move by the motion fit, the pose history: ``StreamEstimator._fused_step``).
The solves' rank check decides from the condition number's upper bound where it suffices
(``kernels.sample_gn``'s ``cond_bound``: the same decisions, the Jacobi SVD only near the limit).

Import lazily (numba).
"""

from __future__ import annotations

import numpy as np

from cablepose.solvers.kernels import numba

__all__ = ["dk_step", "gate_step", "worst_whitened", "e2_push", "sorted_median", "rotate_rpy", "move_attitude", "fit_cv", "hold_streams", "finite_bits", "out_of_range", "move_held_attitude", "packet_in", "lean_packet", "history_add", "history_fit", "PAR", "IPAR", "OUT_F", "OUT_I", "STATUS_POORLY", "STATUS_BUDGET", "NEED_REFERENCE_COVARIANCE",
           "rpy_into"]

#: float parameters (index in ``par``)
PAR = {"residual_norm_tol": 0, "step_tol": 1, "grad_tol": 2, "max_condition": 3, "max_position_m": 4,
       "max_position_std_m": 5, "max_rotation_std_rad": 6, "gate": 7, "clearance": 8, "rank_cond": 9,
       "gate_margin": 10, "same_position_m": 11, "same_rotation_rad": 12}
#: int parameters (index in ``ipar``)
IPAR = {"allowance": 0, "max_iterations": 1, "min_iterations": 2, "use_tol": 3, "plausibility": 4, "gate": 5,
        "std_inflation": 6, "sample_e2": 7, "min_rows": 8, "factor_every": 9, "gate_compiled": 10}
#: outputs: ``out_f`` = [xyz_rpy (6), R (9), p (3), covariance (36), residuals (m)]
OUT_F = {"xyz_rpy": 0, "R": 6, "p": 15, "cov": 18, "residuals": 54}
#: ``out_i`` = [result (0 done, 1 hand back), status, iterations, flag bits, dropped bits, suspect channel (-1),
#: iterations of all the solves, used bits (bit j: residual j finite, i.e. channel j entered the solve)]
OUT_I = {"result": 0, "status": 1, "iterations": 2, "flags": 3, "dropped": 4, "suspect": 5, "total_iterations": 6,
         "used": 7}
STATUS_POORLY = 20  # status: converged but poorly determined (the kernel's codes 1-12 otherwise)
STATUS_BUDGET = 32  # status: the iteration allowance stopped the first solve (its last iterate)
NEED_REFERENCE_COVARIANCE = 1 << 30  # flag: the inflated covariance needs the numpy reference
INCONSISTENT = -2  # gate_step's choice: no single removal explains the sample (solvers.faults.INCONSISTENT)
GATE_CANDIDATES = 3  # solvers.faults.GATE_CANDIDATES (tested equal)
_MEDIAN_CHI2_1 = 0.454936423119572
# reply flag bits (cablepose.serve.protocol.FLAG_BITS; tested equal)
_DROPPED, _SUSPECT, _NO_REDUNDANCY, _BUDGET, _STD_INFLATED, _WARMING_UP = 1, 3, 4, 5, 11, 13
_COMPENSATED, _HELD = 6, 8

if numba is not None:
    from cablepose.solvers.kernels import sample_gn
    from cablepose.solvers.leverage import _covariances, _leverage_residuals, _plausibility, _projection, _rotation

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
        # the rank check from the condition number's bound where it suffices (the condition itself is not used here)
        return sample_gn(z, std, is_angle, tol, ipar[3] != 0, par[0], max_it, ipar[2], par[1], par[2], par[3],
                         par[4], R0, p0, A, D, X, Y, Zx, rad, False, np.zeros(3), np.ones(6), 1.0, 0.0, 1.0, 0.0, True)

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
    def whitened_cost(r, std):
        """sum of (r_j / std_j)^2 over the finite terms, summed as numpy sums an axis of at most 128
        (its pairwise sum: 8 partial sums, then the rest in order), so that it equals
        :func:`cablepose.solvers.faults.whitened_cost` bit for bit."""
        m = r.shape[0]
        a = np.empty(m)
        for j in range(m):
            e = r[j] / std[j]
            a[j] = e * e if np.isfinite(e) else 0.0
        if m < 8 or m > 128:
            res = 0.0
            for j in range(m):
                res += a[j]
            return res
        p0, p1, p2, p3, p4, p5, p6, p7 = a[0], a[1], a[2], a[3], a[4], a[5], a[6], a[7]
        n8 = m - m % 8
        for i in range(8, n8, 8):
            p0 += a[i]
            p1 += a[i + 1]
            p2 += a[i + 2]
            p3 += a[i + 3]
            p4 += a[i + 4]
            p5 += a[i + 5]
            p6 += a[i + 6]
            p7 += a[i + 7]
        res = ((p0 + p1) + (p2 + p3)) + ((p4 + p5) + (p6 + p7))
        for i in range(n8, m):
            res += a[i]
        return res

    @numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
    def worst_whitened(r, std):
        """(the largest |r_j / std_j|, -1 without one; the number of finite terms): the gate's
        test (``dk._gated``: the worst whitened residual beyond the gate, more than 6 of them)."""
        worst = -1.0
        nfin = 0
        for j in range(r.shape[0]):
            e = np.abs(r[j]) / std[j]
            if np.isfinite(e):
                nfin += 1
                if e > worst:
                    worst = e
        return worst, nfin

    @numba.njit(cache=True, nogil=True, error_model="numpy")
    def gate_step(z, std, is_angle, tol, par, ipar, A, D, X, Y, Zx, rad, R, p, cov, r, k, status, allow, used_it,
                  chi2):
        """The per-sample fault gate of ``StreamEstimator._gated`` on a solved sample (R, p, cov,
        r, k iterations, status), in the compiled call: while the largest |r_j / std_j| is beyond
        ``par["gate"]`` with more than 6 residuals, the candidates of
        :func:`cablepose.solvers.faults.gate_candidates` (the largest leave-one-out drops
        rw^2 / q of the compiled projection, ``leverage._projection``), a re-solve without each
        from the sample's solution (the iteration allowance left caps it; a capped solve that
        stops at the limit has no pose and sets the budget flag), and
        :func:`cablepose.solvers.faults.gate_decide` (the margin, the same-pose test, the
        chi-square calm test with ``chi2[dof]`` = chdtri(dof, GATE_CONSISTENCY_PROBABILITY)): a
        chosen channel is dropped and the loop goes on; a sample no single removal explains is
        ``poorly_determined`` with its suspect; an undistinguishable but calm one is kept whole.
        A gate step the allowance cannot pay for (fewer than 2 K max(k, 3) iterations left for K
        candidates) is skipped (flag budget). The sigma and ITC 5 threshold are the sample's
        (``std``, ``tol``: a held reading's grown ones), as the first solve's.

        Returns (hand_back, R, p, cov, r, k, status, used_it, flag bits, suspect channel): hand_back 1
        where the projection cannot decide a candidate (the Python path then runs the sample)."""
        m = z.shape[0]
        K = GATE_CANDIDATES
        zc = z.copy()
        bits = 0
        suspect = -1
        max_iter = ipar[1]
        margin = par[10]
        Xp = np.empty((1, 6))
        Zr = np.empty((1, m))
        rw = np.empty((1, m))
        q = np.empty((1, m))
        pc = np.zeros(1, dtype=np.int8)
        drop = np.empty(m)
        cand = np.empty(K, dtype=np.int64)
        costs = np.empty(K)
        poses = np.empty((K, 6))
        Rs = np.empty((K, 3, 3))
        ps = np.empty((K, 3))
        covs = np.empty((K, 6, 6))
        rs = np.empty((K, m))
        ks = np.zeros(K, dtype=np.int64)
        sts = np.zeros(K, dtype=np.int64)
        Ra = np.empty((3, 3))
        Rb = np.empty((3, 3))
        while True:
            worst, nfin = worst_whitened(r, std)
            if nfin <= 6 or not worst > par[7]:
                break
            # faults.gate_candidates at the solution
            Xp[0, 0], Xp[0, 1], Xp[0, 2] = p[0], p[1], p[2]
            rpy_into(R, Xp[0], 3)
            for j in range(m):
                Zr[0, j] = zc[j]
                rw[0, j] = np.nan
                q[0, j] = np.nan
            pc[0] = 0
            _projection(Xp, Zr, std, is_angle, A, D, X, Y, Zx, rad, rw, q, pc)
            if pc[0] == 2:  # undecided by the compiled projection: the numpy reference (the Python path)
                return 1, R, p, cov, r, k, status, used_it, bits, suspect
            for j in range(m):
                drop[j] = rw[0, j] * rw[0, j] / q[0, j] if np.isfinite(rw[0, j]) and q[0, j] > 1e-3 else -np.inf
            n_try = 0
            for c in range(K):  # the largest drops, best first (ties: the lower channel, as a stable sort)
                cand[c] = -1
                bj = -1
                bv = -np.inf
                for j in range(m):
                    if drop[j] > bv:
                        taken = False
                        for c2 in range(c):
                            if cand[c2] == j:
                                taken = True
                        if not taken:
                            bv = drop[j]
                            bj = j
                if bj >= 0:
                    cand[c] = bj
                    n_try += 1
            if allow - used_it < 2 * n_try * max(k, 3):  # no time for the re-solves: skipped, flagged
                bits |= 1 << _BUDGET
                break
            for c in range(K):
                costs[c] = np.inf
                for a in range(6):
                    poses[c, a] = np.nan
                j = cand[c]
                if j < 0:
                    continue
                z2 = zc.copy()
                z2[j] = np.nan
                cap = min(allow - used_it, max_iter)
                capped = cap < max_iter
                code2, k2, r2, _, _, _, _, cov2, R2, p2 = _solve(z2, std, is_angle, tol, par, ipar, max(cap, 1),
                                                                 R, p, A, D, X, Y, Zx, rad)
                used_it += k2
                st2 = _status(code2, cov2, par)
                if capped and code2 == 5:
                    bits |= 1 << _BUDGET
                Rs[c] = R2
                ps[c] = p2
                covs[c] = cov2
                rs[c] = r2
                ks[c] = k2
                sts[c] = st2
                if _has_pose(st2):
                    poses[c, 0], poses[c, 1], poses[c, 2] = p2[0], p2[1], p2[2]
                    rpy_into(R2, poses[c], 3)
                    costs[c] = whitened_cost(r2, std)
            # faults.gate_decide for one sample
            n_read = 0
            for j in range(m):
                if np.isfinite(zc[j]):
                    n_read += 1
            pick = 0
            for c in range(1, K):
                if costs[c] < costs[pick]:
                    pick = c
            c1 = costs[pick]
            srt = np.sort(costs)
            c2 = srt[1] if K > 1 else np.inf
            solved = np.isfinite(c1)
            if not solved:
                pick = 0
            enough = n_read >= 8
            best = cand[pick] if enough else -1
            ok = solved and enough and not (c2 - c1 < margin)
            if solved and enough and not ok:  # rivals within the margin: kept when they give the same pose
                ok = True
                _rotation(poses, pick, Rb)
                for c in range(K):
                    if not (costs[c] - c1 < margin):
                        continue
                    dp = np.sqrt((poses[c, 0] - poses[pick, 0]) ** 2 + (poses[c, 1] - poses[pick, 1]) ** 2
                                 + (poses[c, 2] - poses[pick, 2]) ** 2)
                    _rotation(poses, c, Ra)
                    tr = 0.0
                    for a in range(3):
                        for b in range(3):
                            tr += Ra[a, b] * Rb[a, b]
                    cc = min(1.0, max(-1.0, (tr - 1.0) / 2.0))
                    dr = np.arccos(cc)
                    if not (dp <= par[11] and dr <= par[12]):
                        ok = False
            choice = best if ok else INCONSISTENT
            if not ok and whitened_cost(r, std) <= chi2[max(n_read - 6, 1)]:
                choice = -1  # nothing distinguishable, and the sample within its noise: kept whole
            if choice == -1:
                break
            if choice == INCONSISTENT:
                status = STATUS_POORLY
                if best >= 0:
                    bits |= 1 << _SUSPECT
                    suspect = best
                break
            bits |= 1 << _DROPPED
            zc[choice] = np.nan
            R, p, cov, r, k, status = Rs[pick].copy(), ps[pick].copy(), covs[pick].copy(), rs[pick].copy(), \
                ks[pick], sts[pick]
        return 0, R, p, cov, r, k, status, used_it, bits, suspect

    @numba.njit(cache=True, nogil=True, error_model="numpy")
    def sorted_median(a, n):
        """The median of the sorted a[:n] (np.median's: the mean of the two middle values when n is even)."""
        h = n >> 1
        if n & 1 == 0:
            return (a[h - 1] + a[h]) / 2
        return a[h]

    @numba.njit(cache=True, nogil=True, error_model="numpy")
    def _lower(a, n, v):
        """The first i in [0, n] with a[i] >= v (a[:n] sorted)."""
        lo, hi = 0, n
        while lo < hi:
            mid = (lo + hi) >> 1
            if a[mid] < v:
                lo = mid + 1
            else:
                hi = mid
        return lo

    @numba.njit(cache=True, nogil=True, error_model="numpy")
    def sorted_replace(a, n, old, new):
        """a[:n] sorted (finite values): ``old`` (NaN: none) taken out and ``new`` (NaN: none) put
        in, keeping it sorted, with one shift of the entries between their places. Returns the new n."""
        has_old = np.isfinite(old)
        has_new = np.isfinite(new)
        if has_old and has_new:
            io = _lower(a, n, old)
            ii = _lower(a, n, new)
            if ii > io:  # new goes after old: a[io+1:ii] one to the left (loops over views from 0: a third faster)
                b = a[io:ii]
                for t in range(ii - 1 - io):
                    b[t] = b[t + 1]
                a[ii - 1] = new
            else:  # a[ii:io] one to the right
                b = a[ii:io + 1]
                for t in range(io - ii, 0, -1):
                    b[t] = b[t - 1]
                a[ii] = new
            return n
        if has_old:
            io = _lower(a, n, old)
            for i in range(io, n - 1):
                a[i] = a[i + 1]
            return n - 1
        if has_new:
            ii = _lower(a, n, new)
            for i in range(n, ii, -1):
                a[i] = a[i - 1]
            a[ii] = new
            return n + 1
        return n

    @numba.njit(cache=True, nogil=True, error_model="numpy")
    def e2_push(row, e2buf, e2count, srt, nsrt, factors, min_rows, every):
        """One sampled row ``row`` (m,) of e_j^2 / (1 - h_jj) (NaN: none) into the running variance
        factors' ring ``e2buf`` (rows, m) at slot e2count % rows, its channels' sorted copies
        ``srt`` (m, rows) / counts ``nsrt`` (m,) kept in step (:func:`sorted_replace`); every
        ``every`` rows, and at ``min_rows``, the factors max(1, sqrt(median / median(chi2_1))) of
        the channels with at least ``min_rows`` values (1 otherwise) are refreshed from the sorted
        copies: the medians of ``StreamEstimator._update_factors`` without a selection pass."""
        rows = e2buf.shape[0]
        m = e2buf.shape[1]
        slot = e2count[0] % rows
        for j in range(m):
            old = e2buf[slot, j]
            e2buf[slot, j] = row[j]
            nsrt[j] = sorted_replace(srt[j], nsrt[j], old, row[j])
        e2count[0] += 1
        if e2count[0] % every == 0 or e2count[0] == min_rows:
            for j in range(m):
                f = 1.0
                if nsrt[j] >= min_rows:
                    f = np.sqrt(sorted_median(srt[j], nsrt[j]) / _MEDIAN_CHI2_1)
                factors[j] = max(1.0, f)

    @numba.njit(cache=True, nogil=True, error_model="numpy")
    def dk_step(z, std, is_angle, tol, par, ipar, box, R0, p0, A, D, X, Y, Zx, rad, factors, e2buf, e2count, srt,
                nsrt, chi2, out_f, out_i):
        """One streamed sample (module docstring). ``z`` (m,) readings (NaN = none), ``std`` and
        ``tol`` (m,) the sigma and ITC 5 threshold of each reading, (R0, p0) the warm start;
        ``factors`` (m,), ``e2buf`` (factor_rows, m), ``e2count`` (1,), ``srt`` (m, factor_rows) and
        ``nsrt`` (m,) the running variance factors' state (updated, :func:`e2_push`); ``chi2``
        (m + 1,) the gate's calm thresholds per degree of freedom (:func:`gate_step`); results in
        ``out_f`` / ``out_i`` (:data:`OUT_F`, :data:`OUT_I`)."""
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
            out_i[7] = finite_bits(r)
            return
        status = _status(code, cov, par)
        if ipar[4] and n_used == 6 and _has_pose(status) and _implausible(R, p, box, par, A, D, X, Y, Zx, rad):
            out_i[0] = 1  # re-seed: the Python path
            out_i[6] = used_it
            return
        if ipar[5] and _has_pose(status):  # the fault gate (dk._gated): its choice is the Python path's
            best, nfin = worst_whitened(r, std)
            if nfin > 6 and best > par[7]:
                if not ipar[10]:
                    out_i[0] = 1  # the old lane: the candidates' re-solves run in Python
                    out_i[6] = used_it
                    return
                hb, R, p, cov, r, k, status, used_it, gbits, suspect = gate_step(
                    z, std, is_angle, tol, par, ipar, A, D, X, Y, Zx, rad, R, p, cov, r, k, status, allow, used_it,
                    chi2)
                if hb:
                    out_i[0] = 1
                    out_i[6] = used_it
                    return
                out_i[3] |= gbits
                out_i[5] = suspect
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
        out_i[7] = finite_bits(r)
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
                e2_push(e2[0], e2buf, e2count, srt, nsrt, factors, min_rows, ipar[9])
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

    @numba.njit(cache=True, nogil=True, error_model="numpy")
    def history_add(t, R, p, T, Rs, ps, hist, fit_t0, history_s, refit_s):
        """serve.motion.PoseHistory.add on its arrays (``hist`` = [a, b, fit state, fit version,
        min_poses, max_poses]; the same rows, the same window, the same fit invalidation)."""
        max_poses = hist[5]
        a, b = hist[0], hist[1]
        if b == T.shape[0]:  # the newest max_poses - 1 rows to the front
            k = max_poses - 1
            s = b - k
            for i in range(k):
                T[i] = T[s + i]
                for u in range(3):
                    ps[i, u] = ps[s + i, u]
                    for v in range(3):
                        Rs[i, u, v] = Rs[s + i, u, v]
            a, b = max(0, a - s), k
        T[b] = t
        for u in range(3):
            ps[b, u] = p[u]
            for v in range(3):
                Rs[b, u, v] = R[u, v]
        b += 1
        a = max(a, b - max_poses)
        while a < b and T[a] < t - history_s:
            a += 1
        hist[0], hist[1] = a, b
        if hist[2] != 0 and not (hist[2] == 1 and t - fit_t0[0] < refit_s):
            hist[2] = 0

    @numba.njit(cache=True, nogil=True, error_model="numpy")
    def history_fit(T, Rs, ps, hist, fit_t0, coef, xtx, s2, fR0, fp0):
        """serve.motion.PoseHistory.fit on its arrays: the fit state (1 fitted, 2 too few poses),
        refitted (:func:`fit_cv`) when none is kept; -1 (nothing written) where fit_cv cannot fit
        (the numpy fit, PoseHistory._refit, decides)."""
        if hist[2] != 0:
            return hist[2]
        a, b = hist[0], hist[1]
        if b - a < hist[4]:
            if b > a:
                fit_t0[0] = T[b - 1]
                for u in range(3):
                    fp0[u] = ps[b - 1, u]
                    for v in range(3):
                        fR0[u, v] = Rs[b - 1, u, v]
            else:
                fit_t0[0] = np.nan
                for u in range(3):
                    fp0[u] = 0.0
                    for v in range(3):
                        fR0[u, v] = 1.0 if u == v else 0.0
            hist[2] = 2
            hist[3] += 1
            return 2
        if not fit_cv(T, Rs, ps, a, b, coef, xtx, s2):
            return -1
        fit_t0[0] = T[b - 1]
        for u in range(3):
            fp0[u] = ps[b - 1, u]
            for v in range(3):
                fR0[u, v] = Rs[b - 1, u, v]
        hist[2] = 1
        hist[3] += 1
        return 1

    @numba.njit(cache=True, nogil=True, error_model="numpy")
    def lean_packet(t, z, off, zin, lo, hi, bounds, held, held_t, held_arrival, gap, limit, delay, live_td, live_held,
                    bits, spar, sipar, std_file, std_buf, tol_file, tol_buf, att_out, att_var, T, Rs, ps, hist, fit_t0,
                    coef, xtx, s2, fR0, fp0, is_angle, par, ipar, box, R0, p0, A, D, X, Y, Zx, rad, factors, e2buf,
                    e2count, srt, nsrt, chi2, out_f, out_i, res_f, res_i):
        """The usual packet of ``StreamEstimator._lean_step`` in one compiled call: the readings
        (z into ``zin`` with the sensor set's ``off`` channels blanked, :func:`packet_in`, the
        solve time t_ref, a late held or delayed attitude moved by the motion fit
        (:func:`history_fit`, :func:`move_held_attitude`)), the step (:func:`dk_step` from
        (R0, p0)) and the pose history (:func:`history_add` of the pose, or of the budget's last
        iterate). ``spar`` = [max_rate, q_rot, latency prior s, max auto hold s, history_s,
        refit_s], ``sipar`` = [range check, auto hold, hold on, compensate, warm start]. Writes
        ``res_f`` = [t_ref] and ``res_i`` = [code, flag bits, the grown sigma used (std_buf),
        read bits]; code -1: nothing changed (the general step); 1: the packet's bookkeeping
        done, its readings for the Python rules (:meth:`_lean_rest`: lengths or swivels late, or
        the numpy motion fit); 2: the readings done (``zin``, t_ref, flags), the step for the
        Python path (no warm start, or handed back by dk_step); 0: done (out_f, out_i as dk_step's)."""
        m = z.shape[0]
        for j in range(m):
            zin[j] = z[j]
        for q in range(off.shape[0]):
            zin[off[q]] = np.nan
        res_i[2] = 0
        n_live = packet_in(t, zin, sipar[0] != 0, lo, hi, bounds, held, held_t, held_arrival, gap, limit, delay,
                           sipar[1] != 0, sipar[2] != 0, spar[3], live_td, live_held, bits)
        if n_live < 0:
            res_i[0] = -1
            return
        res_i[3] = bits[0]
        flags = 0
        t_ref = t
        use_buf = False
        res_f[0] = t
        res_i[1] = 0
        if n_live:
            k_n = live_td.shape[0]
            t_ref = -np.inf
            late = 0
            for k in range(k_n):
                td = live_td[k]
                if td == td:
                    if td > t_ref:
                        t_ref = td
                    if live_held[k]:
                        flags |= 1 << _HELD
            for k in range(k_n):
                td = live_td[k]
                if td == td and td < t_ref - 1e-12:
                    late += 1
            res_f[0] = t_ref
            res_i[1] = flags
            if late and sipar[3]:
                att = k_n - 1
                st = history_fit(T, Rs, ps, hist, fit_t0, coef, xtx, s2, fR0, fp0)
                if st < 0:
                    res_i[0] = 1
                    return
                rate = np.inf
                if st == 1:
                    rate = np.sqrt(coef[1, 0] * coef[1, 0] + coef[1, 1] * coef[1, 1] + coef[1, 2] * coef[1, 2])
                ta = live_td[att]
                if st != 1 or rate > spar[0]:
                    for k in range(k_n):
                        if live_td[k] == live_td[k] and live_held[k]:
                            for j in range(bounds[k, 0], bounds[k, 1]):
                                zin[j] = np.nan
                    flags &= ~(1 << _HELD)
                elif late == 1 and ta == ta and ta < t_ref - 1e-12:
                    h = live_held[att] != 0
                    lat_var = (rate * spar[2]) ** 2 if h else 0.0
                    use_buf = move_held_attitude(zin, bounds[att, 0], bounds[att, 1], coef, xtx, s2, ta - fit_t0[0],
                                                 t_ref - fit_t0[0], h, t_ref - ta, spar[1], lat_var, True, std_file,
                                                 std_buf, tol_file, tol_buf, att_out, att_var)
                    flags |= 1 << _COMPENSATED
                else:
                    res_i[0] = 1
                    return
        res_i[1] = flags
        res_i[2] = use_buf
        if not sipar[4]:
            res_i[0] = 2
            out_i[6] = 0
            return
        if use_buf:
            dk_step(zin, std_buf, is_angle, tol_buf, par, ipar, box, R0, p0, A, D, X, Y, Zx, rad, factors, e2buf,
                    e2count, srt, nsrt, chi2, out_f, out_i)
        else:
            dk_step(zin, std_file, is_angle, tol_file, par, ipar, box, R0, p0, A, D, X, Y, Zx, rad, factors, e2buf,
                    e2count, srt, nsrt, chi2, out_f, out_i)
        if out_i[0]:
            res_i[0] = 2
            return
        code = out_i[1]
        if code == STATUS_BUDGET or _has_pose(code):
            Rn = np.empty((3, 3))
            pn = np.empty(3)
            for u in range(3):
                pn[u] = out_f[15 + u]
                for v in range(3):
                    Rn[u, v] = out_f[6 + 3 * u + v]
            history_add(t_ref, Rn, pn, T, Rs, ps, hist, fit_t0, spar[4], spar[5])
        res_i[0] = 0
