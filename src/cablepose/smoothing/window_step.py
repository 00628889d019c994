"""One sample into the compiled fixed-lag window in one compiled call (``cablepose serve --mode window``).

:func:`window_step` does for one new sample what :meth:`cablepose.smoothing.window.SlidingWindow.add`
does on the chain engine with the WNOA prior (:class:`cablepose.smoothing.window_chain.ChainFixedLag`,
:meth:`~cablepose.smoothing.window_chain.FixedLagSchedule.update`), with the same kernels in the same
order, so its estimates equal the window's to round-off:

1. the WNOA prediction T_k = T_k-1 Exp(dt varpi_k-1) from the last estimate;
2. the sample's status at the prediction (the measurement model of eqs. 1-3 and the attitude,
   :func:`cablepose.smoothing.chain_kernels.measurement_assemble`, robust weights included):
   ``smoothed`` (>= 6 residuals, whitened-Jacobian condition number below the limit),
   ``prior_only`` (measured, not determined: the weak zero-twist prior is added) or ``bridged``;
3. the fixed-lag update: relinearize the states whose pose step exceeds ``relinearize_tol``,
   append the state (its measurement factor is the one of step 2: same point), refactorize the
   tail of the block Cholesky, back-substitute (wildfire), at most ``max_iterations``
   relinearize-and-solve cycles, the motion gate (an interval whose whitened WNOA error exceeds
   the chi-square limit is loosened by 12 / d2 and the window re-solved, up to 4 times), and the
   states older than the lag marginalized into the oldest state's prior (Schur complement);
4. the newest state's estimate, its filtered covariance (L_k L_k^T)^-1 and the fit of its
   measurements at the estimate (the window's innovation alarm).

The work is bounded by the window's own rules (cycles, gate rounds): one call costs O(n_changed)
with n_changed the states relinearized (the wildfire back-substitution stops where the steps
stop changing). The start (the first sample), user factors, the random-walk prior and a failed
update stay on the window's Python path.
"""

from __future__ import annotations

import numpy as np

from cablepose.smoothing import chain_kernels as ck

__all__ = ["available", "window_step", "stream_step", "evidence_push", "IST", "FOUT", "EST", "ERR_PIVOT",
           "ERR_NONFINITE", "PSD_DUE", "PSD_ALARM", "PSD_ASK"]

available = ck.available

#: integer state and outputs of :func:`window_step` (``ist``)
IST = {"a": 0, "b": 1, "exact_from": 2, "relinearized": 3, "iterations": 4, "left": 5, "error_row": 6, "status": 7,
       "n_used": 8, "broke": 9, "kept": 10, "inf": 11, "used_bits": 12, "psd": 13}
#: the q evidence's integer state (``est``, :func:`evidence_push`): the innovation ring's oldest slot and
#: count, the evidence rows' first and end row
EST = {"inn_head": 0, "inn_count": 1, "head": 2, "tail": 3}
#: float outputs (``fout``): R (9), p (3), W (6) of the newest estimate, its covariance (36), the fit's chi2 per
#: channel, the condition number at the prediction, the worst pivot ratio of a failed factorization
FOUT = {"R": 0, "p": 9, "W": 12, "cov": 18, "chi2": 54, "cond": 55, "ratio": 56}
N_FOUT = 57
ERR_PIVOT = 1  # a pivot of the block Cholesky below min_pivot ("Indeterminate linear system")
ERR_NONFINITE = 2  # the Gauss-Newton step is not finite
#: sample statuses (``ist[status]``)
SMOOTHED, PRIOR_ONLY, BRIDGED_NONE, BRIDGED_INVALID = 0, 1, 2, 3
#: the q bookkeeping's answer (``ist[psd]``, bits): an update is due, an innovation alarm, the alarm
#: test within round-off of its limit (the caller decides it with numpy's mean, as the window does)
PSD_DUE, PSD_ALARM, PSD_ASK = 1, 2, 4

def _evidence_push(t, z, x, key, push_innov, innov, inn, est, fst, Bt, BZ, BX, Bkey, history_s, due_s,
                  alarm_chi2, alarm_samples):
    """SlidingWindow._adapt_psd's bookkeeping for one accepted sample (compiled as
    :func:`evidence_push` where numba is there): its innovation into the ring ``inn`` (the window's deque of the last ``alarm_samples``), the sample (t, z, x, key)
    appended to the evidence rows (the caller keeps room for one more) and the rows older than
    ``history_s`` dropped, then the decision: PSD_DUE (``due_s`` since the last update),
    PSD_ALARM (the last ``alarm_samples`` innovations all finite, their mean above
    ``alarm_chi2``), PSD_ASK (that mean within round-off of the limit); 0 with fewer than 50
    rows. ``fst[0]``: the time of the last update (NaN: none yet). ``push_innov`` False: the
    innovation is already in the ring (the window's Python path appended it)."""
    L = inn.shape[0]
    if push_innov:
        if est[1] < L:
            inn[(est[0] + est[1]) % L] = innov
            est[1] += 1
        else:
            inn[est[0]] = innov
            est[0] = (est[0] + 1) % L
    r = est[3]
    Bt[r] = t
    for c in range(z.shape[0]):
        BZ[r, c] = z[c]
    for c in range(6):
        BX[r, c] = x[c]
    Bkey[r] = key
    est[3] = r + 1
    while est[2] < est[3] and Bt[est[2]] < t - history_s:
        est[2] += 1
    if fst[0] != fst[0]:
        fst[0] = t
    code = 0
    nf = 0
    acc = 0.0
    for i in range(est[1]):
        v = inn[(est[0] + i) % L]
        if np.isfinite(v):
            nf += 1
            acc += v
    if nf == alarm_samples:
        mean = acc / nf
        if abs(mean - alarm_chi2) <= 1e-9 * abs(alarm_chi2):
            code |= PSD_ASK
        elif mean > alarm_chi2:
            code |= PSD_ALARM
    if t - fst[0] >= due_s:
        code |= PSD_DUE
    if est[3] - est[2] < 50:
        return 0
    return code


if ck.available():
    import numba

    from cablepose.smoothing import window_chain as wc

    _jit = numba.njit(cache=True, nogil=True, error_model="numpy")

    @_jit
    def _estimates(Rl, pl, Wl, delta, rows):
        n = rows.shape[0]
        R = np.empty((n, 3, 3))
        p = np.empty((n, 3))
        W = np.empty((n, 6))
        d = np.empty((n, delta.shape[1]))
        for i in range(n):
            R[i] = Rl[rows[i]]
            p[i] = pl[rows[i]]
            W[i] = Wl[rows[i]]
            d[i] = delta[rows[i]]
        return ck.retract(R, p, W, d, 1.0)

    @_jit
    def _exact(L, Mt, y, delta, ist):
        a, b = ist[0], ist[1]
        if ist[2] > a and b > a:
            wc.back_solve(L, Mt, y, a, b, delta, b, -1.0)
            ist[2] = a

    @_jit
    def _moved(delta, a, b, tol):
        n = 0
        out = np.empty(b - a, dtype=np.int64)
        for k in range(a, b):
            mx = 0.0
            nan = False
            for i in range(6):
                v = abs(delta[k, i])
                if v != v:
                    nan = True  # numpy's max is NaN, and NaN > tol is False
                elif v > mx:
                    mx = v
            if mx > tol and not nan:
                out[n] = k
                n += 1
        return out[:n]

    @_jit
    def _lowest(a, b, relin_rows):
        """The oldest row a relinearization may touch: a, or only the newest ``relin_rows`` (> 0)."""
        return a if relin_rows <= 0 else max(a, b - relin_rows)

    @_jit
    def _lin_meas(rows, Rl, pl, Z, sigrow, is_angle, loss_code, k_thr, geo, Dm, gm, m):
        """ChainFixedLag._linearize_measurements: zero, then the rows with a reading."""
        for r in rows:
            Dm[r] = 0.0
            gm[r] = 0.0
        K = 0
        keep = np.empty(rows.shape[0], dtype=np.int64)
        for r in rows:
            for c in range(m):
                if np.isfinite(Z[r, c]):
                    keep[K] = r
                    K += 1
                    break
        if K == 0:
            return
        kr = keep[:K]
        Zr = np.empty((K, m))
        sig = np.empty((K, m))
        for i in range(K):
            Zr[i] = Z[kr[i]]
            sig[i] = sigrow
        u = np.empty((K, m))
        w = np.empty((K, m))
        valid = np.empty(K, dtype=np.bool_)
        cost = np.empty(K)
        ck.measurement_assemble(Rl, pl, kr, Zr, sig, is_angle, loss_code, k_thr, geo[0], geo[1], geo[2], geo[3],
                                geo[4], geo[5], Dm, gm, True, u, w, valid, cost)

    @_jit
    def _lin_intervals(ks, Rl, pl, Wl, dt, link, Hw, gw):
        if ks.shape[0]:
            wc.motion_intervals(Rl, pl, Wl, dt, link, ks, True, Hw, gw)

    @_jit
    def _relinearize(rows, Rl, pl, Wl, delta, Z, sigrow, is_angle, loss_code, k_thr, geo, Dm, gm, dt, link, Hw, gw,
                     L, Mt, y, ist, m):
        if rows.shape[0] and rows.min() < ist[2]:
            _exact(L, Mt, y, delta, ist)
        R, p, W = _estimates(Rl, pl, Wl, delta, rows)
        for i in range(rows.shape[0]):
            r = rows[i]
            Rl[r] = R[i]
            pl[r] = p[i]
            Wl[r] = W[i]
            delta[r] = 0.0
        ist[3] += rows.shape[0]
        _lin_meas(rows, Rl, pl, Z, sigrow, is_angle, loss_code, k_thr, geo, Dm, gm, m)
        a, b = ist[0], ist[1]
        # union(rows, rows + 1) within (a, b), sorted
        flag = np.zeros(b - a + 1, dtype=np.bool_)
        for r in rows:
            flag[r - a] = True
            flag[r + 1 - a] = True
        n = 0
        ks = np.empty(b - a + 1, dtype=np.int64)
        for i in range(b - a + 1):
            k = i + a
            if flag[i] and k > a and k < b:
                ks[n] = k
                n += 1
        _lin_intervals(ks[:n], Rl, pl, Wl, dt, link, Hw, gw)

    @_jit
    def _factor_from(j, Dm, gm, Hw, gw, damp, Wl, L, Mt, g, y, delta, Rl, pl, prR, prp, prW, Lam, eta, min_pivot,
                     wildfire, ist, fout, relin_rows):
        a, b = ist[0], ist[1]
        wc.assemble_rows(j, b, a, Dm, gm, Hw, gw, damp, Wl, L, Mt, g)
        if j == a:
            wc.linear_prior_assemble(Rl[a:a + 1], pl[a:a + 1], Wl[a:a + 1], prR, prp, prW, Lam, eta, L[a:a + 1],
                                     g[a:a + 1])
        k, ratio = wc.tail_factor(L, Mt, g, y, j, b, a, min_pivot)
        if k >= 0:
            ist[6] = k
            fout[56] = ratio
            return ERR_PIVOT
        if relin_rows > 0:
            # only the newest relin_rows states can be relinearized: the steps of the newest
            # relin_rows + 2 (and of the rows refactorized) are solved exactly, the older ones
            # when something asks for them (ist[2]: the lowest exact row; _exact)
            low = max(a, min(j, b - relin_rows - 2))
            wc.back_solve(L, Mt, y, low, b, delta, b, -1.0)
        else:
            low = wc.back_solve(L, Mt, y, a, b, delta, j, wildfire)
        ist[2] = low
        for r in range(low, b):
            for i in range(delta.shape[1]):
                if not np.isfinite(delta[r, i]):
                    return ERR_NONFINITE
        return 0

    @_jit
    def _cycles(first, iterations, tol, Rl, pl, Wl, delta, Z, sigrow, is_angle, loss_code, k_thr, geo, Dm, gm, dt,
                link, Hw, gw, damp, L, Mt, g, y, prR, prp, prW, Lam, eta, min_pivot, wildfire, ist, fout, m, relin_rows):
        a = ist[0]
        j = max(a, first)
        ist[4] = 0
        while True:
            err = _factor_from(j, Dm, gm, Hw, gw, damp, Wl, L, Mt, g, y, delta, Rl, pl, prR, prp, prW, Lam, eta,
                               min_pivot, wildfire, ist, fout, relin_rows)
            if err:
                return err
            ist[4] += 1
            if ist[4] >= iterations:
                return 0
            moved = _moved(delta, _lowest(a, ist[1], relin_rows), ist[1], tol)
            if moved.shape[0] == 0:
                return 0
            _relinearize(moved, Rl, pl, Wl, delta, Z, sigrow, is_angle, loss_code, k_thr, geo, Dm, gm, dt, link, Hw,
                         gw, L, Mt, y, ist, m)
            j = max(a, moved[0] - 1)

    @_jit
    def _assemble_one(R, p, z, sigrow, is_angle, loss_code, k_thr, geo, D, gg, with_normal):
        """One sample's measurement rows at pose (R, p) (``ck.measurement_assemble`` on a one-row
        batch): whitened residuals u (1, m) and validity (1,); the normal block into D, gg when
        ``with_normal``."""
        m = z.shape[0]
        rows0 = np.zeros(1, dtype=np.int64)
        zz = np.empty((1, m))
        zz[0] = z
        sg = np.empty((1, m))
        sg[0] = sigrow
        u = np.empty((1, m))
        w = np.empty((1, m))
        valid = np.empty(1, dtype=np.bool_)
        cost = np.empty(1)
        ck.measurement_assemble(R, p, rows0, zz, sg, is_angle, loss_code, k_thr, geo[0], geo[1], geo[2], geo[3],
                                geo[4], geo[5], D, gg, with_normal, u, w, valid, cost)
        return u, valid

    @_jit
    def window_step(t, z, q, lag_s, min_dt, stiff, max_condition, damp_info, gate_d2, relin_tol, max_iter, min_pivot,
                    wildfire, relin_rows, sigrow, is_angle, loss_code, k_thr, geo, tt, Rl, pl, Wl, delta, Z, damp, link, dtv, Dm,
                    gm, Hw, gw, L, Mt, g, y, prR, prp, prW, Lam, eta, baseR, basep, baseW, base_t, ist, fout):
        """One new sample (t, z (m,)) into the window held in the arrays (module docstring); the
        window's rows are ist[a]..ist[b]-1 and the arrays have room for one more. ``relin_rows``
        > 0: only the newest this many states may be relinearized (older ones keep their
        linearization points; their steps are still solved exactly); 0: the window's rule. ``q`` (6,)
        the WNOA PSD, ``base*`` the last estimate (the prediction's start) at ``base_t``.
        Returns 0, or an error code (the caller recovers as the window does)."""
        m = z.shape[0]
        a, b0 = ist[0], ist[1]
        ist[5] = 0
        ist[9] = 0
        # 1. prediction
        h = t - base_t
        R1 = np.empty((1, 3, 3))
        p1 = np.empty((1, 3))
        W1 = np.empty((1, 6))
        d1 = np.empty((1, 6))
        R1[0] = baseR
        p1[0] = basep
        W1[0] = baseW
        for i in range(6):
            d1[0, i] = h * baseW[i]
        Rp, pp, _ = ck.retract(R1, p1, W1, d1, 1.0)
        # 2. status at the prediction
        anyz = False
        for c in range(m):
            if np.isfinite(z[c]):
                anyz = True
                break
        D = np.zeros((1, 6, 6))
        gg = np.zeros((1, 6))
        status = BRIDGED_NONE
        n_used = 0
        fout[55] = np.nan
        if anyz:
            rows0 = np.zeros(1, dtype=np.int64)
            u, valid = _assemble_one(Rp, pp, z, sigrow, is_angle, loss_code, k_thr, geo, D, gg, True)
            for c in range(m):
                if np.isfinite(u[0, c]):
                    n_used += 1
            cond = wc.condition_numbers(D, rows0)[0]
            fout[55] = cond
            if not valid[0]:
                status = BRIDGED_INVALID
            elif n_used < 6 or cond > max_condition:
                status = PRIOR_ONLY
            else:
                status = SMOOTHED
        ist[7] = status
        ist[8] = n_used
        keep = status == SMOOTHED or status == PRIOR_ONLY
        ist[10] = keep
        dt = max(t - base_t, min_dt)
        # 3. the fixed-lag update (FixedLagSchedule.update with one new state)
        j = b0
        lo = _lowest(a, b0, relin_rows)
        if relin_rows > 0 and ist[2] > lo and b0 > a:  # the steps the test below reads: exact (_factor_from)
            wc.back_solve(L, Mt, y, lo, b0, delta, b0, -1.0)
            ist[2] = lo
        moved = _moved(delta, lo, b0, relin_tol)
        if moved.shape[0]:
            _relinearize(moved, Rl, pl, Wl, delta, Z, sigrow, is_angle, loss_code, k_thr, geo, Dm, gm, dtv, link, Hw,
                         gw, L, Mt, y, ist, m)
            j = max(a, moved[0] - 1)
        i = b0
        tt[i] = t
        Rl[i] = Rp[0]
        pl[i] = pp[0]
        Wl[i] = baseW
        delta[i] = 0.0
        for c in range(m):
            Z[i, c] = z[c] if keep else np.nan
        damp[i] = damp_info if status == PRIOR_ONLY else 0.0
        for c in range(6):
            link[i, c] = 1.0 / max(q[c], stiff / dt ** 3)
        dtv[i] = dt
        ist[1] = b0 + 1
        b = b0 + 1
        # its measurement factor: the one of step 2 (same point, same reading)
        Dm[i] = 0.0
        gm[i] = 0.0
        if keep:
            Dm[i] = D[0]
            gm[i] = gg[0]
        ks = np.empty(1, dtype=np.int64)
        ks[0] = i
        if i > a:
            _lin_intervals(ks, Rl, pl, Wl, dtv, link, Hw, gw)
        j = min(j, max(a, b0 - 1))
        if j < b:
            err = _cycles(j, max_iter, relin_tol, Rl, pl, Wl, delta, Z, sigrow, is_angle, loss_code, k_thr, geo, Dm,
                          gm, dtv, link, Hw, gw, damp, L, Mt, g, y, prR, prp, prW, Lam, eta, min_pivot, wildfire, ist,
                          fout, m, relin_rows)
            if err:
                return err
        if gate_d2 > 0 and i > a:
            z3 = np.zeros((1, 1, 1))
            z2 = np.zeros((1, 1))
            d2o = np.empty(1)
            two = np.empty(2, dtype=np.int64)
            for _ in range(4):
                two[0] = i - 1
                two[1] = i
                if i - 1 < ist[2]:
                    _exact(L, Mt, y, delta, ist)
                R2, p2, W2 = _estimates(Rl, pl, Wl, delta, two)
                ck.wnoa_assemble_robust(R2, p2, W2, dtv[i:i + 1], link[i:i + 1], 0.0, z3, z3, z2, False, d2o)
                d2 = d2o[0]
                if not d2 > gate_d2:
                    break
                for c in range(6):
                    link[i, c] *= 12.0 / d2
                ist[9] = 1
                _lin_intervals(ks, Rl, pl, Wl, dtv, link, Hw, gw)
                err = _cycles(max(a, i - 1), max(max_iter, 4), relin_tol, Rl, pl, Wl, delta, Z, sigrow, is_angle,
                              loss_code, k_thr, geo, Dm, gm, dtv, link, Hw, gw, damp, L, Mt, g, y, prR, prp, prW, Lam,
                              eta, min_pivot, wildfire, ist, fout, m, relin_rows)
                if err:
                    return err
        # 4. the newest estimate, its covariance, the fit (before the marginalization: as the window)
        last = np.empty(1, dtype=np.int64)
        last[0] = b - 1
        Re, pe, We = _estimates(Rl, pl, Wl, delta, last)
        for r in range(3):
            for c in range(3):
                fout[3 * r + c] = Re[0, r, c]
            fout[9 + r] = pe[0, r]
        for c in range(6):
            fout[12 + c] = We[0, c]
        fout[54] = np.nan
        if anyz:
            u, valid = _assemble_one(Re, pe, z, sigrow, is_angle, 0, 1.0, geo, np.zeros((1, 1, 1)), np.zeros((1, 1)),
                                     False)
            acc = 0.0
            nu = 0
            for c in range(m):
                if np.isfinite(u[0, c]):
                    acc += u[0, c] ** 2
                    nu += 1
            if nu > 0:
                fout[54] = acc / nu
        # marginalize the states older than the lag (FixedLagSchedule.marginalize)
        t_limit = tt[b - 1] - lag_s
        mm = 0
        while a + mm < b and tt[a + mm] < t_limit:
            mm += 1
        mm = min(mm, b - a - 1)
        if mm > 0:
            c0 = a + mm
            Lm, em = wc.schur_prior(Hw, gw, Mt, y, c0, 12)
            prR[:] = Rl[c0]
            prp[:] = pl[c0]
            prW[:] = Wl[c0]
            Lam[:] = Lm
            eta[:] = em
            ist[0] = c0
            ist[5] = mm
        # the newest state's covariance (the filtered one): its own Cholesky block
        C = wc.block_covariance(L[b - 1])
        for r in range(6):
            for c in range(6):
                fout[18 + 6 * r + c] = C[r, c]
        return 0

    @_jit
    def rpy_into(R, out, off):
        """Roll, pitch, yaw of R (3, 3) into out[off:off + 3]
        (:func:`cablepose.models.rotations.rpy_from_rotation`'s formulas)."""
        out[off] = np.arctan2(R[2, 1], R[2, 2])
        out[off + 1] = np.arctan2(-R[2, 0], np.hypot(R[2, 1], R[2, 2]))
        out[off + 2] = np.arctan2(R[1, 0], R[0, 0])

    evidence_push = _jit(_evidence_push)

    @_jit
    def stream_step(t, zraw, mask, z, q, lag_s, min_dt, stiff, max_condition, damp_info, gate_d2, relin_tol,
                    max_iter, min_pivot, wildfire, relin_rows, sigrow, is_angle, loss_code, k_thr, geo, tt, Rl, pl,
                    Wl, delta, Z, damp, link, dtv, Dm, gm, Hw, gw, L, Mt, g, y, prR, prp, prW, Lam, eta, baseR,
                    basep, baseW, bfs, ist, fout, X, Mlast, key, adapt, inn, est, Bt, BZ, BX, Bkey, history_s,
                    due_s, alarm_chi2, alarm_samples):
        """One packet of ``cablepose serve --mode window`` in one call: the readings ``zraw``
        masked (``mask``, the sensor set) with infinite values dropped (into ``z``; ``ist[inf]``,
        ``ist[used_bits]`` the finite readings of zraw), :func:`window_step` from the last estimate
        (``baseR``, ``basep``, ``baseW`` at ``bfs[0]``, then moved to the new one; ``Mlast`` its
        pose matrix), the new estimate as [x, y, z, roll, pitch, yaw] into ``X``, and (``adapt``)
        the q bookkeeping (:func:`evidence_push`, its answer in ``ist[psd]``, ``bfs[1]`` the last
        update's time). Returns window_step's code."""
        m = zraw.shape[0]
        inf = 0
        bits = 0
        for c in range(m):
            v = zraw[c]
            if np.isfinite(v):
                bits |= 1 << c
            if not mask[c]:
                v = np.nan
            elif np.isinf(v):
                v = np.nan
                inf = 1
            z[c] = v
        ist[11] = inf
        ist[12] = bits
        ist[13] = 0
        err = window_step(t, z, q, lag_s, min_dt, stiff, max_condition, damp_info, gate_d2, relin_tol, max_iter,
                          min_pivot, wildfire, relin_rows, sigrow, is_angle, loss_code, k_thr, geo, tt, Rl, pl, Wl,
                          delta, Z, damp, link, dtv, Dm, gm, Hw, gw, L, Mt, g, y, prR, prp, prW, Lam, eta, baseR,
                          basep, baseW, bfs[0], ist, fout)
        if err:
            return err
        for r in range(3):
            for c in range(3):
                baseR[r, c] = fout[3 * r + c]
                Mlast[r, c] = fout[3 * r + c]
            basep[r] = fout[9 + r]
            Mlast[r, 3] = fout[9 + r]
            X[r] = fout[9 + r]
        for c in range(6):
            baseW[c] = fout[12 + c]
        bfs[0] = t
        rpy_into(baseR, X, 3)
        if adapt:
            innov = fout[54] if ist[10] else np.nan
            ist[13] = evidence_push(t, z, X, key, True, innov, inn, est, bfs[1:], Bt, BZ, BX, Bkey, history_s, due_s,
                                    alarm_chi2, alarm_samples)
        return 0

else:
    evidence_push = _evidence_push  # the window's Python path without numba (its samples' q bookkeeping)
