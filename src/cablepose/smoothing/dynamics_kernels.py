"""Compiled (numba) twin of the dynamics factor's chain blocks (issue 21).

:func:`dynamics_assemble` evaluates :func:`cablepose.models.dynamics.dynamics_residual_chain`
(the Newton-Euler rows between consecutive WNOA states, tensions eliminated, module docstring
of :mod:`cablepose.models.dynamics`) on every interval of a chain in one compiled loop and adds
its Gauss-Newton blocks to the chain system (D, U, g) of
:class:`cablepose.smoothing.chain.ChainProblem`, as
:meth:`cablepose.smoothing.physics.DynamicsTerms.add_to_chain` does with the numpy model. Each
pose's cable geometry (wrench matrix W and its derivative w.r.t. the pose tangent, from eqs. 1-3
as :mod:`cablepose.models.kinematics`) is computed once per pose, not once per interval end.
The numpy model stays the reference: ``tests/test_physics_dynamics.py`` checks that the two give
the same residuals, Jacobian blocks, noise and tensions.

Layout of the robot's parameters (:func:`dynamics_parameters`): a float vector
[m, |g|, r_G (3), I_G (9, row-major), force std N, moment std N m, centre-of-mass std m,
inertia std kg m^2, mass std kg, the centre-of-mass std the tension-deficit std counts m].
"""

from __future__ import annotations

import numpy as np

from cablepose.models.robot import Robot
from cablepose.models.statics import GRAVITY_MPS2
from cablepose.solvers.kernels import available, geometry_cached, numba

__all__ = ["available", "dynamics_parameters", "dynamics_assemble", "kernel_geometry"]

#: an interval whose n x n Gram matrix has a Frobenius condition number at least this is
#: invalid (as in :func:`cablepose.models.dynamics.dynamics_residual`)
MAX_CONDITION = 1e12


def dynamics_parameters(robot: Robot) -> np.ndarray:
    """The robot's inertial parameters and declared model errors as the kernel reads them: mass,
    |g|, r_G (2:5), inertia (5:14), force, moment, centre-of-mass, inertia and mass std (14:19),
    the penalty's centre-of-mass std (19), the pinned offset components' std (20:23, the
    ``com_pinned_std_m`` of :func:`cablepose.models.dynamics.dynamics_residual`; 0 here)."""
    return np.concatenate([[robot.mass_kg, float(np.linalg.norm(GRAVITY_MPS2))],
                           np.asarray(robot.center_of_mass_m, dtype=float),
                           np.asarray(robot.inertia_kg_m2, dtype=float).ravel(),
                           [robot.statics_force_std_n, robot.statics_moment_std_nm, robot.center_of_mass_std_m,
                            robot.inertia_std_kg_m2, robot.mass_std_kg, robot.center_of_mass_std_m],
                           np.zeros(3)]).astype(float)


def kernel_geometry(robot: Robot):
    """(attachments, entry points, pulley x, y, z axes, radii) as the compiled kernels take them."""
    return geometry_cached(robot)


if numba is not None:
    from cablepose.smoothing.chain_kernels import skew_into  # the one compiled skew-matrix writer

    _jit = numba.njit(cache=True, nogil=True, error_model="numpy")
    _jit_inline = numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")

    @_jit_inline
    def _cross(a, b, out):
        out[0] = a[1] * b[2] - a[2] * b[1]
        out[1] = a[2] * b[0] - a[0] * b[2]
        out[2] = a[0] * b[1] - a[1] * b[0]

    @_jit
    def _pose_geometry(R, p, A, Dp, X, Y, Zx, rad, jac, Wp, dWp, valid):
        """Wrench matrix W (6, n) of pose k into Wp[k] and, with ``jac``, its derivative
        (6, n, 6) w.r.t. [omega, v] into dWp[k]; valid[k]: every cable's model valid."""
        N = R.shape[0]
        n = A.shape[0]
        a = np.empty(3)
        Ra = np.empty(3)
        rho = np.empty(3)
        u = np.empty(3)
        b = np.empty(3)
        v = np.empty(3)
        t = np.empty(3)
        m = np.empty(3)
        G1 = np.empty(3)
        G2 = np.empty(3)
        es = np.empty(3)
        ep = np.empty(3)
        dvda = np.empty((3, 3))
        dadx = np.empty((3, 6))
        dv = np.empty((3, 6))
        dtv = np.empty((3, 6))
        c1 = np.empty(3)
        c2 = np.empty(3)
        col = np.empty(3)
        for k in range(N):
            ok = True
            for i in range(n):
                for r in range(3):
                    Ra[r] = R[k, r, 0] * A[i, 0] + R[k, r, 1] * A[i, 1] + R[k, r, 2] * A[i, 2]
                    a[r] = p[k, r] + Ra[r]
                    rho[r] = a[r] - Dp[i, r]
                rx = rho[0] * X[i, 0] + rho[1] * X[i, 1] + rho[2] * X[i, 2]
                ry = rho[0] * Y[i, 0] + rho[1] * Y[i, 1] + rho[2] * Y[i, 2]
                rz = rho[0] * Zx[i, 0] + rho[1] * Zx[i, 1] + rho[2] * Zx[i, 2]
                r_i = rad[i]
                ru = np.hypot(rx, ry)
                cs = rx / ru
                sn = ry / ru
                tt = rz / ru
                disc = tt * tt + 1.0 - 2.0 * r_i / ru
                if not (ru > 0 and disc > 0 and np.isfinite(disc)):
                    ok = False
                    for r in range(6):
                        Wp[k, r, i] = np.nan
                    continue
                S = np.sqrt(disc)
                q = tt + S
                # psi = 2 atan(q) (eq. 2): cos psi = (1 - q^2) / (1 + q^2), sin psi = 2 q / (1 + q^2)
                q2 = 1.0 + q * q
                cpsi = (2.0 - q2) / q2
                spsi = 2.0 * q / q2
                ku = r_i * (1.0 + cpsi)
                for r in range(3):
                    u[r] = cs * X[i, r] + sn * Y[i, r]
                    b[r] = Dp[i, r] + ku * u[r] + r_i * spsi * Zx[i, r]
                    v[r] = b[r] - a[r]
                L = np.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
                for r in range(3):
                    t[r] = v[r] / L
                _cross(Ra, t, m)
                for r in range(3):
                    Wp[k, r, i] = t[r]
                    Wp[k, 3 + r, i] = m[r]
                if not jac:
                    continue
                ru2 = ru * ru
                g2c = 2.0 / (1.0 + q * q)
                for r in range(3):
                    G1[r] = (rx * Y[i, r] - ry * X[i, r]) / ru2  # d sigma / d a
                    dt_r = Zx[i, r] / ru - (rz / ru2) * u[r]
                    G2[r] = g2c * (dt_r + (tt * dt_r + (r_i / ru2) * u[r]) / S)  # d psi / d a
                    es[r] = ku * (cs * Y[i, r] - sn * X[i, r])  # d b / d sigma
                    ep[r] = r_i * (cpsi * Zx[i, r] - spsi * u[r])  # d b / d psi
                for r in range(3):
                    for c in range(3):
                        dvda[r, c] = es[r] * G1[c] + ep[r] * G2[c] - (1.0 if r == c else 0.0)
                # d a / d xi = [-R [a']x, R]
                for r in range(3):
                    dadx[r, 0] = R[k, r, 2] * A[i, 1] - R[k, r, 1] * A[i, 2]
                    dadx[r, 1] = R[k, r, 0] * A[i, 2] - R[k, r, 2] * A[i, 0]
                    dadx[r, 2] = R[k, r, 1] * A[i, 0] - R[k, r, 0] * A[i, 1]
                    for c in range(3):
                        dadx[r, 3 + c] = R[k, r, c]
                for r in range(3):
                    for c in range(6):
                        s_ = 0.0
                        for j in range(3):
                            s_ += dvda[r, j] * dadx[j, c]
                        dv[r, c] = s_
                for c in range(6):
                    tv = t[0] * dv[0, c] + t[1] * dv[1, c] + t[2] * dv[2, c]
                    for r in range(3):
                        dtv[r, c] = (dv[r, c] - t[r] * tv) / L
                for c in range(6):
                    for r in range(3):
                        dWp[k, r, i, c] = dtv[r, c]
                        col[r] = dtv[r, c]
                    _cross(Ra, col, c2)
                    if c < 3:
                        for r in range(3):
                            col[r] = dadx[r, c]
                        _cross(col, t, c1)
                    else:
                        c1[0] = 0.0
                        c1[1] = 0.0
                        c1[2] = 0.0
                    for r in range(3):
                        dWp[k, 3 + r, i, c] = c1[r] + c2[r]
            valid[k] = ok

    @_jit_inline
    def _invert(G, Gi, n):
        """Gi = G^-1 (n x n) by Gauss-Jordan with partial pivoting; False when a pivot is 0."""
        Aw = np.empty((n, 2 * n))
        for r in range(n):
            for c in range(n):
                Aw[r, c] = G[r, c]
                Aw[r, n + c] = 1.0 if r == c else 0.0
        for c in range(n):
            piv = c
            best = abs(Aw[c, c])
            for r in range(c + 1, n):
                if abs(Aw[r, c]) > best:
                    best = abs(Aw[r, c])
                    piv = r
            if not (best > 0.0):
                return False
            if piv != c:
                for j in range(2 * n):
                    tmp = Aw[c, j]
                    Aw[c, j] = Aw[piv, j]
                    Aw[piv, j] = tmp
            d = Aw[c, c]
            for j in range(2 * n):
                Aw[c, j] /= d
            for r in range(n):
                if r != c:
                    f = Aw[r, c]
                    if f != 0.0:
                        for j in range(2 * n):
                            Aw[r, j] -= f * Aw[c, j]
        for r in range(n):
            for c in range(n):
                Gi[r, c] = Aw[r, n + c]
        return True

    @_jit_inline
    def _project(uu, Wt, n, ncol, rhs):
        """rhs = Wt^T uu (n x ncol): a change uu (6 x ncol) of S w_hat seen by the tensions."""
        for i in range(n):
            for c in range(ncol):
                s_ = 0.0
                for r in range(6):
                    s_ += Wt[r, i] * uu[r, c]
                rhs[i, c] = s_

    @_jit_inline
    def _com_dwh(R, k, al, om, f0, f1, RrG0, RrG1, gn, Kc, m1, sk_a, sk_r, sk_f, out):
        """d w_hat / d dr_G (6 x 3) of interval k into out (models.dynamics._com_dwh): K =
        [alpha]x + [omega]x [omega]x, d f_j = -R_j K / |g|, d m_j = [R_j r_G]x d f_j - [f_j]x R_j,
        the two poses averaged; Kc, m1, sk_a, sk_r, sk_f 3 x 3 scratch."""
        skew_into(al, sk_a)
        skew_into(om, sk_r)
        for r in range(3):
            for c in range(3):
                s_ = sk_a[r, c]
                for j in range(3):
                    s_ += sk_r[r, j] * sk_r[j, c]
                Kc[r, c] = s_
        for r in range(6):
            for c in range(3):
                out[r, c] = 0.0
        for side in range(2):
            kk = k + side
            skew_into(RrG0 if side == 0 else RrG1, sk_r)
            skew_into(f0 if side == 0 else f1, sk_f)
            for r in range(3):
                for c in range(3):
                    s_ = 0.0
                    for j in range(3):
                        s_ += R[kk, r, j] * Kc[j, c]
                    m1[r, c] = -s_ / gn  # d f_j
            for r in range(3):
                for c in range(3):
                    s_ = 0.0
                    for j in range(3):
                        s_ += sk_r[r, j] * m1[j, c] - sk_f[r, j] * R[kk, j, c]
                    out[r, c] += 0.5 * m1[r, c]
                    out[3 + r, c] += 0.5 * s_

    @_jit_inline
    def _eliminate(uu, rhs, Wt, Gi, active, spen, mg, n, ncol, Gr, Jt, off):
        """The tensions eliminated from a change uu (6 x ncol) of S w_hat: Gr = G^-1 rhs (the
        least-squares tensions' change, up to sign and m |g|), into Jt's columns off..off+ncol the
        projected rows uu - Wt Gr and the active penalty rows (m |g| / s_pen) Gr."""
        for i in range(n):
            for c in range(ncol):
                s_ = 0.0
                for j in range(n):
                    s_ += Gi[i, j] * rhs[j, c]
                Gr[i, c] = s_
        for r in range(6):
            for c in range(ncol):
                s_ = uu[r, c]
                for i in range(n):
                    s_ -= Wt[r, i] * Gr[i, c]
                Jt[r, off + c] = s_
        for i in range(n):
            for c in range(ncol):
                Jt[6 + i, off + c] = (mg / spen[i]) * Gr[i, c] if active[i] else 0.0

    @_jit
    def dynamics_assemble(R, p, Wtw, dt, A, Dp, X, Y, Zx, rad, prm, correlation_s, tension_floor_n, held, use_held,
                          jac, damping, D, U, g, res, tau_out, sig_out, pen_out, valid_out, store_J, J_out,
                          com_jac, Cb, Hcc, gcc, Jc_out):
        """The dynamics rows of the N - 1 intervals of a chain of N states (R (N, 3, 3), p (N, 3),
        body twists Wtw (N, 6), dt (N - 1,)): residuals into res (M, 6 + n) (NaN on an invalid
        interval), least-squares tensions into tau_out (M, n), the noise used into sig_out (M, 6)
        and pen_out (M, n), valid_out (M,). ``held`` (M, 6 + n) with ``use_held``: the noise and
        tension-deficit std to use (else evaluated, with ``correlation_s``). With ``jac``: the
        Gauss-Newton blocks J^T J into D (N, 12, 12) (plus ``damping`` times their diagonal) and
        U (N - 1, 12, 12), -J^T r into g (N, 12); with ``store_J`` also the Jacobians into J_out
        (M, 6 + n, 24): [pose k, twist k, pose k+1, twist k+1]. With ``jac`` and ``com_jac``: the
        rows' derivative w.r.t. the centre-of-mass offset (r_G in ``prm`` is the file's plus the
        offset) enters as the coupling blocks J_k^T J_c into Cb (N, 12, 3), J_c^T J_c into Hcc
        (3, 3) and -J_c^T r into gcc (3,) (with ``store_J`` J_c into Jc_out (M, 6 + n, 3)).
        Returns 0.5 sum of the squared rows of the valid intervals."""
        N = R.shape[0]
        M = N - 1
        n = A.shape[0]
        nr = 6 + n
        if M < 1:
            return 0.0
        Wp = np.empty((N, 6, n))
        dWp = np.empty((N if jac else 1, 6, n, 6))
        pv = np.empty(N, dtype=np.bool_)
        _pose_geometry(R, p, A, Dp, X, Y, Zx, rad, jac, Wp, dWp, pv)
        mass = prm[0]
        gn = prm[1]
        mg = mass * gn
        rG = prm[2:5]
        Iner = prm[5:14].reshape((3, 3))
        f_std, m_std, c_std, i_std, ms_std = prm[14], prm[15], prm[16], prm[17], prm[18]
        om = np.empty(3)
        vv = np.empty(3)
        al = np.empty(3)
        aG = np.empty(3)
        tq = np.empty(3)
        tmp = np.empty(3)
        tmp2 = np.empty(3)
        Iom = np.empty(3)
        f0 = np.empty(3)
        f1 = np.empty(3)
        RrG0 = np.empty(3)
        RrG1 = np.empty(3)
        wh = np.empty(6)
        sig = np.empty(6)
        Sv = np.empty(6)
        spen = np.empty(n)
        Wt = np.empty((6, n))
        Gm = np.empty((n, n))
        Gi = np.empty((n, n))
        x = np.empty(n)
        e = np.empty(6)
        r_ = np.empty(nr)
        active = np.empty(n, dtype=np.bool_)
        JcT = np.empty((24, nr))
        rc = np.empty(nr)
        Jt = np.empty((nr, 24))
        dwh = np.empty((6, 6))
        uu = np.empty((6, 6))
        rhs = np.empty((n, 6))
        Gr = np.empty((n, 6))
        sk_a = np.empty((3, 3))
        sk_f = np.empty((3, 3))
        sk_r = np.empty((3, 3))
        sk_q = np.empty((3, 3))
        sk_rG = np.empty((3, 3))
        sk_v = np.empty((3, 3))
        sk_om = np.empty((3, 3))
        sk_omrG = np.empty((3, 3))
        sk_Iom = np.empty((3, 3))
        sk_r0 = np.empty((3, 3))
        sk_r1 = np.empty((3, 3))
        m1 = np.empty((3, 3))
        daG = np.empty((3, 6))
        dtq = np.empty((3, 6))
        df0 = np.empty((3, 6))
        df1 = np.empty((3, 6))
        Kc = np.empty((3, 3))
        sigp = np.empty(6)
        sigb = np.empty(6)
        pinned = prm[20] > 0 or prm[21] > 0 or prm[22] > 0
        Gp = np.empty((n, n))
        Gpi = np.empty((n, n))
        acc = 0.0
        fm2 = 0.0
        scale = 1.0
        uc = np.empty((6, 3))
        Jcm = np.empty((nr, 3))
        JcC = np.empty((3, nr))
        skew_into(rG, sk_rG)
        total = 0.0
        for k in range(M):
            w0 = Wtw[k]
            w1 = Wtw[k + 1]
            dtk = dt[k]
            for r in range(3):
                om[r] = 0.5 * (w0[r] + w1[r])
                vv[r] = 0.5 * (w0[3 + r] + w1[3 + r])
                al[r] = (w1[r] - w0[r]) / dtk
            _cross(om, vv, tmp)
            for r in range(3):
                aG[r] = (w1[3 + r] - w0[3 + r]) / dtk + tmp[r]
            _cross(al, rG, tmp)
            for r in range(3):
                aG[r] += tmp[r]
            _cross(om, rG, tmp)
            _cross(om, tmp, tmp2)
            for r in range(3):
                aG[r] += tmp2[r]
            for r in range(3):
                Iom[r] = Iner[r, 0] * om[0] + Iner[r, 1] * om[1] + Iner[r, 2] * om[2]
            _cross(om, Iom, tmp)
            for r in range(3):
                tq[r] = Iner[r, 0] * al[0] + Iner[r, 1] * al[1] + Iner[r, 2] * al[2] + tmp[r]
            # specific force, R r_G and w_hat at both poses (module docstring of models.dynamics)
            for r in range(3):
                s0 = 0.0
                s1 = 0.0
                q0 = 0.0
                q1 = 0.0
                for c in range(3):
                    s0 += R[k, r, c] * aG[c]
                    s1 += R[k + 1, r, c] * aG[c]
                    q0 += R[k, r, c] * rG[c]
                    q1 += R[k + 1, r, c] * rG[c]
                eg = -1.0 if r == 2 else 0.0
                f0[r] = eg - s0 / gn
                f1[r] = eg - s1 / gn
                RrG0[r] = q0
                RrG1[r] = q1
            _cross(RrG0, f0, tmp)
            _cross(RrG1, f1, tmp2)
            for r in range(3):
                Rt0 = R[k, r, 0] * tq[0] + R[k, r, 1] * tq[1] + R[k, r, 2] * tq[2]
                Rt1 = R[k + 1, r, 0] * tq[0] + R[k + 1, r, 1] * tq[1] + R[k + 1, r, 2] * tq[2]
                wh[r] = 0.5 * (f0[r] + f1[r])
                wh[3 + r] = 0.5 * ((tmp[r] - Rt0 / mg) + (tmp2[r] - Rt1 / mg))
            # the noise (models.dynamics.dynamics_sigmas), held or evaluated
            if use_held:
                for r in range(6):
                    sig[r] = held[k, r]
                for i in range(n):
                    spen[i] = held[k, 6 + i]
            else:
                om2 = om[0] * om[0] + om[1] * om[1] + om[2] * om[2]
                acc = np.sqrt(al[0] * al[0] + al[1] * al[1] + al[2] * al[2]) + om2
                fs = np.hypot(f_std / mg, c_std * acc / gn)
                ntq = np.sqrt(tq[0] * tq[0] + tq[1] * tq[1] + tq[2] * tq[2])
                sI = np.hypot(i_std * acc, ntq * ms_std / mass) / mg
                fm2 = 0.0
                for r in range(3):
                    fm = 0.5 * (f0[r] + f1[r])
                    fm2 += fm * fm
                scale = 1.0
                if correlation_s > 0:
                    scale = np.sqrt(max(1.0, correlation_s / dtk))
                for r in range(3):
                    fm = 0.5 * (f0[r] + f1[r])
                    sigb[r] = fs
                    sigb[3 + r] = np.sqrt((m_std / mg) ** 2 + c_std * c_std * max(fm2 - fm * fm, 0.0) + sI * sI)
                if pinned:
                    # the offset's components not estimated: their exact linear effect on each row
                    _com_dwh(R, k, al, om, f0, f1, RrG0, RrG1, gn, Kc, m1, sk_a, sk_r, sk_f, uc)
                    for r in range(6):
                        v2 = sigb[r] * sigb[r]
                        for c in range(3):
                            v2 += (prm[20 + c] * uc[r, c]) ** 2
                        sig[r] = np.sqrt(v2) * scale
                else:
                    for r in range(6):
                        sig[r] = sigb[r] * scale
            ok = pv[k] and pv[k + 1]
            for r in range(6):
                Sv[r] = 1.0 / sig[r]
                for i in range(n):
                    Wt[r, i] = Sv[r] * 0.5 * (Wp[k, r, i] + Wp[k + 1, r, i])
                if not np.isfinite(Sv[r] * wh[r]):
                    ok = False
            if ok:
                _project(Wt, Wt, n, n, Gm)  # G = Wt^T Wt
                for i in range(n):
                    for j in range(n):
                        if not np.isfinite(Gm[i, j]):
                            ok = False
            if ok:
                ok = _invert(Gm, Gi, n)
            if ok:
                nG = 0.0
                nGi = 0.0
                for i in range(n):
                    for j in range(n):
                        nG += Gm[i, j] * Gm[i, j]
                        nGi += Gi[i, j] * Gi[i, j]
                cond = np.sqrt(nG * nGi)
                ok = np.isfinite(cond) and cond < MAX_CONDITION
            valid_out[k] = ok
            if not ok:
                for r in range(nr):
                    res[k, r] = np.nan
                for i in range(n):
                    tau_out[k, i] = np.nan
                    # as the numpy model (its G replaced by the identity): m |g| max(1, sigma_f)
                    pen_out[k, i] = spen[i] if use_held else mg * max(1.0, sig[0])
                for r in range(6):
                    sig_out[k, r] = sig[r]
                if store_J:
                    for r in range(nr):
                        for c in range(24):
                            J_out[k, r, c] = np.nan
                    if com_jac:
                        for r in range(nr):
                            for c in range(3):
                                Jc_out[k, r, c] = np.nan
                continue
            if not use_held:
                if prm[19] != c_std:
                    # the tension-deficit std with the penalty's centre-of-mass std (models.dynamics)
                    fs = np.hypot(f_std / mg, prm[19] * acc / gn) * scale
                    for r in range(6):
                        sigp[r] = fs if r < 3 else np.sqrt(
                            sigb[r] ** 2 + prm[19] ** 2 * max(fm2 - (0.5 * (f0[r - 3] + f1[r - 3])) ** 2, 0.0)
                        ) * scale
                    for i in range(n):
                        for j in range(n):
                            s_ = 0.0
                            for r in range(6):
                                wr = 0.5 * (Wp[k, r, i] + Wp[k + 1, r, i]) / sigp[r]
                                wc = 0.5 * (Wp[k, r, j] + Wp[k + 1, r, j]) / sigp[r]
                                s_ += wr * wc
                            Gp[i, j] = s_
                    if _invert(Gp, Gpi, n):
                        for i in range(n):
                            spen[i] = mg * max(np.sqrt(max(Gpi[i, i], 0.0)), sigp[0])
                    else:
                        for i in range(n):
                            spen[i] = mg * max(np.sqrt(max(Gi[i, i], 0.0)), sig[0])
                else:
                    for i in range(n):
                        spen[i] = mg * max(np.sqrt(max(Gi[i, i], 0.0)), sig[0])
            # least-squares tensions and the projected residual
            for i in range(n):
                s_ = 0.0
                for r in range(6):
                    s_ += Wt[r, i] * Sv[r] * wh[r]
                tmp_i = s_
                rhs[i, 0] = tmp_i
            for i in range(n):
                s_ = 0.0
                for j in range(n):
                    s_ += Gi[i, j] * rhs[j, 0]
                x[i] = -s_
            for r in range(6):
                s_ = Sv[r] * wh[r]
                for i in range(n):
                    s_ += Wt[r, i] * x[i]
                e[r] = s_
                r_[r] = s_
            for i in range(n):
                tau_out[k, i] = mg * x[i]
                d_ = tension_floor_n - mg * x[i]
                active[i] = d_ > 0
                r_[6 + i] = d_ / spen[i] if active[i] else 0.0
            c_k = 0.0
            for r in range(nr):
                res[k, r] = r_[r]
                c_k += r_[r] * r_[r]
            total += 0.5 * c_k
            for r in range(6):
                sig_out[k, r] = sig[r]
            for i in range(n):
                pen_out[k, i] = spen[i]
            if not jac:
                continue
            # --- Jacobians w.r.t. the two poses (columns 0-5 and 12-17) -----------------------
            for side in range(2):
                kk = k + side
                off = 12 * side
                fj = f0 if side == 0 else f1
                Rr = RrG0 if side == 0 else RrG1
                # dwh: rows 0-2 d f / d omega = R [aG]x / |g|; rows 3-5 [f]x R [rG]x + [RrG]x df + R [tq]x / mg
                skew_into(aG, sk_a)
                skew_into(fj, sk_f)
                skew_into(Rr, sk_r)
                skew_into(tq, sk_q)
                for r in range(6):
                    for c in range(6):
                        dwh[r, c] = 0.0
                for r in range(3):
                    for c in range(3):
                        s_ = 0.0
                        for j in range(3):
                            s_ += R[kk, r, j] * sk_a[j, c]
                        dwh[r, c] = s_ / gn
                for r in range(3):
                    for c in range(3):
                        s_ = 0.0
                        for j in range(3):
                            s_ += R[kk, r, j] * sk_rG[j, c]
                        m1[r, c] = s_
                for r in range(3):
                    for c in range(3):
                        s_ = 0.0
                        for j in range(3):
                            s_ += sk_f[r, j] * m1[j, c] + sk_r[r, j] * dwh[j, c] + R[kk, r, j] * sk_q[j, c] / mg
                        dwh[3 + r, c] = s_
                # u = S (dwh / 2) + sum_i x_i dWt[:, i, :],  dWt = S dW / 2
                for r in range(6):
                    for c in range(6):
                        s_ = 0.0
                        for i in range(n):
                            s_ += x[i] * dWp[kk, r, i, c]
                        uu[r, c] = Sv[r] * 0.5 * (dwh[r, c] + s_)
                # rhs = Wt^T u + dWt^T e
                for i in range(n):
                    for c in range(6):
                        s_ = 0.0
                        for r in range(6):
                            s_ += Wt[r, i] * uu[r, c] + 0.5 * Sv[r] * dWp[kk, r, i, c] * e[r]
                        rhs[i, c] = s_
                _eliminate(uu, rhs, Wt, Gi, active, spen, mg, n, 6, Gr, Jt, off)
            # --- Jacobians w.r.t. the two twists (columns 6-11 and 18-23) ---------------------
            _cross(om, rG, tmp)
            skew_into(vv, sk_v)
            skew_into(om, sk_om)
            skew_into(tmp, sk_omrG)
            skew_into(Iom, sk_Iom)
            skew_into(RrG0, sk_r0)
            skew_into(RrG1, sk_r1)
            for r in range(3):
                for c in range(3):
                    s_ = 0.0
                    for j in range(3):
                        s_ += sk_om[r, j] * sk_rG[j, c]
                    m1[r, c] = s_  # [om]x [rG]x
            for side in range(2):
                off = 6 + 12 * side
                cc = (1.0 if side == 1 else -1.0) / dtk
                for r in range(3):
                    for c in range(3):
                        daG[r, c] = -0.5 * sk_v[r, c] - cc * sk_rG[r, c] + 0.5 * (-sk_omrG[r, c] - m1[r, c])
                        daG[r, 3 + c] = (cc if r == c else 0.0) + 0.5 * sk_om[r, c]
                        s_ = 0.0
                        for j in range(3):
                            s_ += sk_om[r, j] * Iner[j, c]
                        dtq[r, c] = cc * Iner[r, c] + 0.5 * (-sk_Iom[r, c] + s_)
                        dtq[r, 3 + c] = 0.0
                for r in range(3):
                    for c in range(6):
                        s0 = 0.0
                        s1 = 0.0
                        for j in range(3):
                            s0 += R[k, r, j] * daG[j, c]
                            s1 += R[k + 1, r, j] * daG[j, c]
                        df0[r, c] = -s0 / gn
                        df1[r, c] = -s1 / gn
                for r in range(3):
                    for c in range(6):
                        dwh[r, c] = 0.5 * (df0[r, c] + df1[r, c])
                        s_ = 0.0
                        for j in range(3):
                            s_ += (sk_r0[r, j] * df0[j, c] + sk_r1[r, j] * df1[j, c]
                                   - (R[k, r, j] + R[k + 1, r, j]) * dtq[j, c] / mg)
                        dwh[3 + r, c] = 0.5 * s_
                for r in range(6):
                    for c in range(6):
                        uu[r, c] = Sv[r] * dwh[r, c]
                _project(uu, Wt, n, 6, rhs)
                _eliminate(uu, rhs, Wt, Gi, active, spen, mg, n, 6, Gr, Jt, off)
            if com_jac:
                # --- Jacobian w.r.t. the centre-of-mass offset (models.dynamics docstring)
                _com_dwh(R, k, al, om, f0, f1, RrG0, RrG1, gn, Kc, m1, sk_a, sk_r, sk_f, uc)
                for r in range(6):
                    for c in range(3):
                        uc[r, c] *= Sv[r]
                _project(uc, Wt, n, 3, rhs)
                _eliminate(uc, rhs, Wt, Gi, active, spen, mg, n, 3, Gr, Jcm, 0)
                if store_J:
                    for r in range(nr):
                        for c in range(3):
                            Jc_out[k, r, c] = Jcm[r, c]
            if store_J:
                for r in range(nr):
                    for c in range(24):
                        J_out[k, r, c] = Jt[r, c]
            # --- the Gauss-Newton blocks (the rows in use: 6 projected, the active penalties,
            # copied column-major so that the sums below run over contiguous memory) ---------
            nu = 0
            for r in range(nr):
                if r < 6 or active[r - 6]:
                    for c in range(24):
                        JcT[c, nu] = Jt[r, c]
                    if com_jac:
                        for c in range(3):
                            JcC[c, nu] = Jcm[r, c]
                    rc[nu] = r_[r]
                    nu += 1
            if com_jac:
                for a_ in range(3):
                    for b_ in range(3):
                        s_ = 0.0
                        for q_ in range(nu):
                            s_ += JcC[a_, q_] * JcC[b_, q_]
                        Hcc[a_, b_] += s_
                    s_ = 0.0
                    for q_ in range(nu):
                        s_ += JcC[a_, q_] * rc[q_]
                    gcc[a_] -= s_
                for a_ in range(12):
                    for b_ in range(3):
                        sa = 0.0
                        sb = 0.0
                        for q_ in range(nu):
                            sa += JcT[a_, q_] * JcC[b_, q_]
                            sb += JcT[12 + a_, q_] * JcC[b_, q_]
                        Cb[k, a_, b_] += sa
                        Cb[k + 1, a_, b_] += sb
            for a_ in range(12):
                for b_ in range(a_, 12):
                    saa = 0.0
                    sbb = 0.0
                    for q_ in range(nu):
                        saa += JcT[a_, q_] * JcT[b_, q_]
                        sbb += JcT[12 + a_, q_] * JcT[12 + b_, q_]
                    if a_ == b_:
                        if damping != 0.0:
                            saa *= 1.0 + damping
                            sbb *= 1.0 + damping
                        D[k, a_, a_] += saa
                        D[k + 1, a_, a_] += sbb
                    else:
                        D[k, a_, b_] += saa
                        D[k, b_, a_] += saa
                        D[k + 1, a_, b_] += sbb
                        D[k + 1, b_, a_] += sbb
                for b_ in range(12):
                    sab = 0.0
                    for q_ in range(nu):
                        sab += JcT[a_, q_] * JcT[12 + b_, q_]
                    U[k, a_, b_] += sab
                sa = 0.0
                sb = 0.0
                for q_ in range(nu):
                    sa += JcT[a_, q_] * rc[q_]
                    sb += JcT[12 + a_, q_] * rc[q_]
                g[k, a_] -= sa
                g[k + 1, a_] -= sb
        return total
else:  # pragma: no cover - numba is optional: DynamicsTerms then runs the numpy model
    dynamics_assemble = None
