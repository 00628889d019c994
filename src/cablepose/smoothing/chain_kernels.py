"""Compiled (numba) kernels of the chain solver (:mod:`cablepose.smoothing.chain`).

SE(3) in GTSAM's conventions (GTSAM_NOTES): tangent [omega, v] in the body frame, ``Pose3.retract(xi)
= T Exp(xi)`` with the full exponential map, ``Logmap`` with its exact derivative (the inverse
right Jacobian of SE(3), Barfoot and Furgale 2014, eqs. 102-103; GTSAM's
``Pose3::LogmapDerivative``).

The motion-prior kernels reproduce GTSAM's C++ factors term for term:
- ``WnoaMotionFactorPose3`` (``gtsam/nonlinear/WNOAMotionFactor.h``): error
  e = [xi - dt w_k ; J_r^-1(xi) w_k+1 - w_k], xi = Log(T_k^-1 T_k+1), covariance
  Q(dt) = [[dt^3/3, dt^2/2], [dt^2/2, dt]] (x) diag(q) and GTSAM's Jacobians, including its
  second-order approximation of d(J_r^-1(xi) w_k+1)/dxi = -ad(w_k+1)/2 - (ad(ad(xi) w_k+1) +
  ad(xi) ad(w_k+1))/12;
- ``BetweenFactorPose3`` with an identity measurement (the random walk): e = Log(T_k^-1 T_k+1);
- ``PriorFactorPose3``: e = Log(T_prior^-1 T).

Each assembles into the block-tridiagonal Gauss-Newton system of a chain of states (pose, and
twist with WNOA): diagonal blocks D (N, s, s), upper blocks U (N-1, s, s) (U_k = H_{k,k+1}) and
right-hand side g (N, s), so that H delta = g is the Gauss-Newton step (g = -J^T Q^-1 e).
The block Cholesky H = L L^T (L block lower bidiagonal: diagonal blocks L_k, sub-diagonal blocks
M_k) and the marginal covariances (the diagonal blocks of H^-1, by the backward recursion
Sigma_k = P_k + G_k Sigma_k+1 G_k^T, P_k = (L_k L_k^T)^-1, G_k = L_k^-T M_k^T) are loops over
the chain: O(N s^3) time, no recursion depth, no length limit.
"""

from __future__ import annotations

import numpy as np

# the one numba check (the chain solver needs numba; without it the smoothers use GTSAM's elimination)
from cablepose.solvers.kernels import available, numba

__all__ = ["available"]


if numba is not None:
    _jit = numba.njit(cache=True, nogil=True, error_model="numpy")
    _jit_inline = numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")

    @_jit_inline
    def skew_into(w, out):
        """out (3, 3) = [w]x, the skew-symmetric matrix of w (shared by the dynamics kernels)."""
        out[0, 0] = 0.0
        out[0, 1] = -w[2]
        out[0, 2] = w[1]
        out[1, 0] = w[2]
        out[1, 1] = 0.0
        out[1, 2] = -w[0]
        out[2, 0] = -w[1]
        out[2, 1] = w[0]
        out[2, 2] = 0.0

    @_jit
    def so3_exp(w):
        """Rotation matrix Exp(w) (Rodrigues)."""
        th2 = w[0] * w[0] + w[1] * w[1] + w[2] * w[2]
        th = np.sqrt(th2)
        W = np.empty((3, 3))
        skew_into(w, W)
        if th < 1e-2:  # series: the closed forms lose digits to cancellation below this
            a = 1.0 - th2 / 6.0 + th2 * th2 / 120.0
            b = 0.5 - th2 / 24.0 + th2 * th2 / 720.0
        else:
            a = np.sin(th) / th
            b = (1.0 - np.cos(th)) / th2
        R = np.eye(3) + a * W + b * (W @ W)
        return R

    @_jit
    def so3_log(R):
        """w = Log(R), angle in [0, pi] (the axis from the symmetric part near pi)."""
        tr = R[0, 0] + R[1, 1] + R[2, 2]
        w = np.empty(3)
        d0, d1, d2 = R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]
        # atan2 of (sin, cos): accurate at every angle (arccos loses half the digits near 0)
        th = np.arctan2(0.5 * np.sqrt(d0 * d0 + d1 * d1 + d2 * d2), 0.5 * (tr - 1.0))
        if th < 1e-2:
            s = 0.5 + th * th / 12.0 + 7.0 * th**4 / 720.0
            w[0], w[1], w[2] = s * d0, s * d1, s * d2
        elif th < np.pi - 1e-3:
            s = th / (2.0 * np.sin(th))
            w[0], w[1], w[2] = s * d0, s * d1, s * d2
        else:  # near pi: axis from the symmetric part (R + R^T)/2 - cos I = (1 - cos) n n^T
            c = 0.5 * (tr - 1.0)
            S00, S11, S22 = R[0, 0] - c, R[1, 1] - c, R[2, 2] - c
            if S00 >= S11 and S00 >= S22:
                v0, v1, v2 = S00, 0.5 * (R[1, 0] + R[0, 1]), 0.5 * (R[2, 0] + R[0, 2])
            elif S11 >= S22:
                v0, v1, v2 = 0.5 * (R[0, 1] + R[1, 0]), S11, 0.5 * (R[2, 1] + R[1, 2])
            else:
                v0, v1, v2 = 0.5 * (R[0, 2] + R[2, 0]), 0.5 * (R[1, 2] + R[2, 1]), S22
            nv = np.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
            v0, v1, v2 = v0 / nv, v1 / nv, v2 / nv
            if v0 * d0 + v1 * d1 + v2 * d2 < 0:
                v0, v1, v2 = -v0, -v1, -v2
            w[0], w[1], w[2] = th * v0, th * v1, th * v2
        return w

    @_jit
    def _so3_jrinv(w):
        """Inverse right Jacobian of SO(3): I + W/2 + (1/th^2 - (1 + cos th)/(2 th sin th)) W^2."""
        th2 = w[0] * w[0] + w[1] * w[1] + w[2] * w[2]
        th = np.sqrt(th2)
        W = np.empty((3, 3))
        skew_into(w, W)
        if th < 1e-2:
            c = 1.0 / 12.0 + th2 / 720.0 + th2 * th2 / 30240.0
        else:
            c = 1.0 / th2 - (1.0 + np.cos(th)) / (2.0 * th * np.sin(th))
        return np.eye(3) + 0.5 * W + c * (W @ W)

    @_jit
    def _se3_q(w, v):
        """Barfoot-Furgale's Q(xi) (eq. 102) of the SE(3) exponential map's Jacobian."""
        th2 = w[0] * w[0] + w[1] * w[1] + w[2] * w[2]
        th = np.sqrt(th2)
        W = np.empty((3, 3))
        V = np.empty((3, 3))
        skew_into(w, W)
        skew_into(v, V)
        WV = W @ V
        VW = V @ W
        WVW = WV @ W
        if th < 1e-2:  # series of the three coefficients below (cancellation otherwise)
            t4 = th2 * th2
            a = 1.0 / 6.0 - th2 / 120.0 + t4 / 5040.0
            b = -1.0 / 24.0 + th2 / 720.0 - t4 / 40320.0
            c = -1.0 / 120.0 + th2 / 2520.0 - t4 / 120960.0
        else:
            th3 = th2 * th
            s, co = np.sin(th), np.cos(th)
            a = (th - s) / th3
            b = (1.0 - 0.5 * th2 - co) / (th2 * th2)
            c = 0.5 * (b - 3.0 * (th - s - th3 / 6.0) / (th3 * th2))
        return 0.5 * V + a * (WV + VW + WVW) - b * (W @ WV + VW @ W - 3.0 * WVW) - c * (WVW @ W + W @ WVW)

    @_jit
    def se3_jrinv(xi):
        """The derivative of Log at xi (6, 6): [[J, 0], [-J Q(-xi) J, J]], J the SO(3) inverse right
        Jacobian at omega (GTSAM's ``Pose3::LogmapDerivative``)."""
        w = xi[:3].copy()
        v = xi[3:].copy()
        J = _so3_jrinv(w)
        Q = _se3_q(-w, -v)
        out = np.zeros((6, 6))
        out[:3, :3] = J
        out[3:, 3:] = J
        out[3:, :3] = -(J @ Q @ J)
        return out

    @_jit
    def se3_log(R, p):
        """[omega, v] = Log(T) for T = (R, p): omega = Log(R), v = V(omega)^-1 p."""
        w = so3_log(R)
        th2 = w[0] * w[0] + w[1] * w[1] + w[2] * w[2]
        th = np.sqrt(th2)
        W = np.empty((3, 3))
        skew_into(w, W)
        if th < 1e-2:
            c = 1.0 / 12.0 + th2 / 720.0 + th2 * th2 / 30240.0
        else:
            c = (1.0 - th * np.sin(th) / (2.0 * (1.0 - np.cos(th)))) / th2
        Vinv = np.eye(3) - 0.5 * W + c * (W @ W)
        out = np.empty(6)
        out[:3] = w
        out[3:] = Vinv @ p
        return out

    @_jit
    def se3_exp(xi):
        """(R, p) = Exp([omega, v]): R = Exp(omega), p = V(omega) v."""
        w = xi[:3].copy()
        R = so3_exp(w)
        th2 = w[0] * w[0] + w[1] * w[1] + w[2] * w[2]
        th = np.sqrt(th2)
        W = np.empty((3, 3))
        skew_into(w, W)
        if th < 1e-2:
            b = 0.5 - th2 / 24.0 + th2 * th2 / 720.0
            c = 1.0 / 6.0 - th2 / 120.0 + th2 * th2 / 5040.0
        else:
            b = (1.0 - np.cos(th)) / th2
            c = (th - np.sin(th)) / (th2 * th)
        Vm = np.eye(3) + b * W + c * (W @ W)
        return R, Vm @ xi[3:]

    @_jit
    def _adjoint(R, p):
        """Ad(T) (6, 6) for the tangent [omega, v]: [[R, 0], [skew(p) R, R]]."""
        A = np.zeros((6, 6))
        P = np.empty((3, 3))
        skew_into(p, P)
        A[:3, :3] = R
        A[3:, 3:] = R
        A[3:, :3] = P @ R
        return A

    @_jit
    def _ad(x):
        """ad(x) (6, 6) for x = [omega, v]: [[skew(omega), 0], [skew(v), skew(omega)]]."""
        A = np.zeros((6, 6))
        W = np.empty((3, 3))
        V = np.empty((3, 3))
        skew_into(x[:3], W)
        skew_into(x[3:], V)
        A[:3, :3] = W
        A[3:, 3:] = W
        A[3:, :3] = V
        return A

    @_jit
    def between_log(R0, p0, R1, p1, jac):
        """xi = Log(T0^-1 T1) and, with ``jac``, dxi/dT0 = -J Ad(T1^-1 T0), dxi/dT1 = J (J the Logmap
        derivative) and J itself."""
        Rb = R0.T @ R1
        pb = R0.T @ (p1 - p0)
        xi = se3_log(Rb, pb)
        if not jac:
            z = np.zeros((6, 6))
            return xi, z, z, z
        J = se3_jrinv(xi)
        RbT = Rb.T.copy()
        Adinv = _adjoint(RbT, -(RbT @ pb))
        return xi, -(J @ Adinv), J.copy(), J

    # ---- allocation-free building blocks of the hot loops (scratch passed in) ------------------

    @_jit_inline
    def _mm3(A, B, out):
        for i in range(3):
            for j in range(3):
                out[i, j] = A[i, 0] * B[0, j] + A[i, 1] * B[1, j] + A[i, 2] * B[2, j]

    @_jit_inline
    def _cross(a, b, out):
        out[0] = a[1] * b[2] - a[2] * b[1]
        out[1] = a[2] * b[0] - a[0] * b[2]
        out[2] = a[0] * b[1] - a[1] * b[0]

    @_jit_inline
    def _half_cot_coef(th2, th):
        """(1 - (th/2) cot(th/2)) / th^2: the W^2 coefficient of J_r^-1 and of V^-1."""
        if th < 1e-2:
            return 1.0 / 12.0 + th2 / 720.0 + th2 * th2 / 30240.0
        return (1.0 - th * np.sin(th) / (2.0 * (1.0 - np.cos(th)))) / th2

    @_jit_inline
    def _between_into(R0, p0, R1, p1, Rb, pb):
        """Rb = R0^T R1, pb = R0^T (p1 - p0): the relative pose T0^-1 T1."""
        d0, d1, d2 = p1[0] - p0[0], p1[1] - p0[1], p1[2] - p0[2]
        for i in range(3):
            pb[i] = R0[0, i] * d0 + R0[1, i] * d1 + R0[2, i] * d2
            for j in range(3):
                Rb[i, j] = R0[0, i] * R1[0, j] + R0[1, i] * R1[1, j] + R0[2, i] * R1[2, j]

    @_jit_inline
    def _log_into(Rb, pb, xi, tmp):
        """xi = Log(Rb, pb) (as :func:`se3_log`, without allocating); returns theta^2."""
        tr = Rb[0, 0] + Rb[1, 1] + Rb[2, 2]
        d0, d1, d2 = Rb[2, 1] - Rb[1, 2], Rb[0, 2] - Rb[2, 0], Rb[1, 0] - Rb[0, 1]
        th = np.arctan2(0.5 * np.sqrt(d0 * d0 + d1 * d1 + d2 * d2), 0.5 * (tr - 1.0))
        if th < np.pi - 1e-3:
            sc = 0.5 + th * th / 12.0 + 7.0 * th**4 / 720.0 if th < 1e-2 else th / (2.0 * np.sin(th))
            xi[0], xi[1], xi[2] = sc * d0, sc * d1, sc * d2
        else:
            w = so3_log(Rb)  # rare: allocates
            xi[0], xi[1], xi[2] = w[0], w[1], w[2]
        th2 = xi[0] * xi[0] + xi[1] * xi[1] + xi[2] * xi[2]
        c = _half_cot_coef(th2, np.sqrt(th2))
        # V^-1 p = p - w x p / 2 + c w x (w x p)
        _cross(xi[:3], pb, tmp)
        for i in range(3):
            xi[3 + i] = pb[i] - 0.5 * tmp[i]
        _cross(xi[:3], tmp, tmp[3:])
        for i in range(3):
            xi[3 + i] += c * tmp[3 + i]
        return th2

    @_jit_inline
    def _skew_scaled(w, sgn, out):
        out[0, 0] = 0.0
        out[0, 1] = -sgn * w[2]
        out[0, 2] = sgn * w[1]
        out[1, 0] = sgn * w[2]
        out[1, 1] = 0.0
        out[1, 2] = -sgn * w[0]
        out[2, 0] = -sgn * w[1]
        out[2, 1] = sgn * w[0]
        out[2, 2] = 0.0

    @_jit_inline
    def _jr_into(xi, th2, J3, K3, S):
        """J_r^-1(xi) = [[J3, 0], [K3, J3]] (as :func:`se3_jrinv`); S (8, 3, 3) scratch."""
        th = np.sqrt(th2)
        W, V = S[0], S[1]
        _skew_scaled(xi[:3], 1.0, W)
        c = _half_cot_coef(th2, th)
        _mm3(W, W, S[2])
        for i in range(3):
            for j in range(3):
                J3[i, j] = (1.0 if i == j else 0.0) + 0.5 * W[i, j] + c * S[2, i, j]
        # Q(-xi): Barfoot-Furgale eq. 102 with omega, v negated
        _skew_scaled(xi[:3], -1.0, W)
        _skew_scaled(xi[3:], -1.0, V)
        WV, VW, WVW, A, B = S[2], S[3], S[4], S[5], S[6]
        _mm3(W, V, WV)
        _mm3(V, W, VW)
        _mm3(WV, W, WVW)
        if th < 1e-2:
            t4 = th2 * th2
            a = 1.0 / 6.0 - th2 / 120.0 + t4 / 5040.0
            b = -1.0 / 24.0 + th2 / 720.0 - t4 / 40320.0
            cc = -1.0 / 120.0 + th2 / 2520.0 - t4 / 120960.0
        else:
            th3 = th2 * th
            sn, co = np.sin(th), np.cos(th)
            a = (th - sn) / th3
            b = (1.0 - 0.5 * th2 - co) / (th2 * th2)
            cc = 0.5 * (b - 3.0 * (th - sn - th3 / 6.0) / (th3 * th2))
        _mm3(W, WV, A)  # W W V
        _mm3(VW, W, B)  # V W W
        Q = S[7]
        for i in range(3):
            for j in range(3):
                Q[i, j] = 0.5 * V[i, j] + a * (WV[i, j] + VW[i, j] + WVW[i, j]) - b * (A[i, j] + B[i, j]
                                                                                     - 3.0 * WVW[i, j])
        _mm3(WVW, W, A)
        _mm3(W, WVW, B)
        for i in range(3):
            for j in range(3):
                Q[i, j] -= cc * (A[i, j] + B[i, j])
        _mm3(J3, Q, A)
        _mm3(A, J3, B)
        for i in range(3):
            for j in range(3):
                K3[i, j] = -B[i, j]

    @_jit_inline
    def _se3mul(X1, Y1, X2, Y2, X, Y, tmp):
        """[[X, 0], [Y, X]] = [[X1, 0], [Y1, X1]] [[X2, 0], [Y2, X2]]."""
        _mm3(X1, X2, X)
        _mm3(Y1, X2, Y)
        _mm3(X1, Y2, tmp)
        for i in range(3):
            for j in range(3):
                Y[i, j] += tmp[i, j]

    @_jit_inline
    def _put_se3(X, Y, M, r0, c0, scale):
        """M[r0:r0+6, c0:c0+6] = scale [[X, 0], [Y, X]]."""
        for i in range(3):
            for j in range(3):
                M[r0 + i, c0 + j] = scale * X[i, j]
                M[r0 + i, c0 + 3 + j] = 0.0
                M[r0 + 3 + i, c0 + j] = scale * Y[i, j]
                M[r0 + 3 + i, c0 + 3 + j] = scale * X[i, j]

    @_jit_inline
    def _pose_jacobians(Rb, pb, J3, K3, X0, Y0, S):
        """dxi/dT0 = -J_r^-1 Ad(T1^-1 T0) = [[X0, 0], [Y0, X0]] (GTSAM's Between then Logmap)."""
        A, B, q = S[0], S[1], S[2, 0]
        for i in range(3):
            for j in range(3):
                A[i, j] = Rb[j, i]
        for i in range(3):  # q = -Rb^T pb
            q[i] = -(Rb[0, i] * pb[0] + Rb[1, i] * pb[1] + Rb[2, i] * pb[2])
        _skew_scaled(q, 1.0, S[3])
        _mm3(S[3], A, B)
        _se3mul(J3, K3, A, B, X0, Y0, S[4])
        for i in range(3):
            for j in range(3):
                X0[i, j] = -X0[i, j]
                Y0[i, j] = -Y0[i, j]

    @_jit
    def wnoa_assemble(R, p, W, dt, qinv, D, U, g, jac):
        """Add the WNOA factors between consecutive states (k, k+1) to the block system (s = 12:
        pose then twist) and return their cost 1/2 sum e^T Q^-1 e. ``dt`` (N-1,), ``qinv`` (N-1, 6)
        the inverse PSD per interval. With ``jac`` False only the cost is computed. (The Gaussian
        case of :func:`wnoa_assemble_robust`.)"""
        d2 = np.empty(max(R.shape[0] - 1, 0))
        return wnoa_assemble_robust(R, p, W, dt, qinv, 0.0, D, U, g, jac, d2)

    @_jit_inline
    def _robust_weight(d2, nu):
        """(cost, IRLS weight) of a WNOA factor with squared whitened error d2: Gaussian up to
        d2 = 12 (the mean of chi2_12), the Student-t tail (``nu`` dof) beyond; ``nu`` = 0: Gaussian.
        The weight never exceeds 1, so a factor that fits is never tightened."""
        if nu > 0 and d2 > 12.0:
            return 6.0 + 0.5 * (nu + 12.0) * np.log((nu + d2) / (nu + 12.0)), (nu + 12.0) / (nu + d2)
        return 0.5 * d2, 1.0

    @_jit_inline
    def _wnoa_factor(R0, p0, R1, p1, w0, w1, h, qk, jac, Rb, pb, xi, tmp, J3, K3, X0, Y0, Xg, Yg, Xa, Ya, S, Jw,
                     ew, e, u, H, Jt, gl):
        """One WNOA factor between (R0, p0, w0) and (R1, p1, w1), dt ``h``, inverse PSD ``qk`` (6,):
        returns its squared whitened error d2 and, with ``jac``, its information H (24, 24) and
        gl = -Jw^T ew (24,) (unweighted) over [pose0, twist0, pose1, twist1]; the rest are scratch.
        The factor of :func:`wnoa_assemble_robust`."""
        _between_into(R0, p0, R1, p1, Rb, pb)
        th2 = _log_into(Rb, pb, xi, tmp)
        _jr_into(xi, th2, J3, K3, S)
        for i in range(3):  # J_r^-1 w1 = [J3 om1, K3 om1 + J3 v1]
            a0 = J3[i, 0] * w1[0] + J3[i, 1] * w1[1] + J3[i, 2] * w1[2]
            a1 = K3[i, 0] * w1[0] + K3[i, 1] * w1[1] + K3[i, 2] * w1[2] + J3[i, 0] * w1[3] + J3[i, 1] * w1[4] \
                + J3[i, 2] * w1[5]
            e[6 + i] = a0 - w0[i]
            e[9 + i] = a1 - w0[3 + i]
        for i in range(6):
            e[i] = xi[i] - h * w0[i]
        c11f = np.sqrt(3.0 / (h * h * h))
        c21f = -3.0 / (h * np.sqrt(h))
        c22f = 2.0 / np.sqrt(h)
        d2 = 0.0
        for i in range(6):
            sq = np.sqrt(qk[i])
            ew[i] = sq * c11f * e[i]
            ew[6 + i] = sq * (c22f * e[6 + i] + c21f * e[i])
            d2 += ew[i] * ew[i] + ew[6 + i] * ew[6 + i]
        if not jac:
            return d2
        _pose_jacobians(Rb, pb, J3, K3, X0, Y0, S)
        # d(J_r^-1 w1)/dxi ~ -ad(w1)/2 - (ad(ad(xi) w1) + ad(xi) ad(w1))/12 = [[Xg, 0], [Yg, Xg]]
        _cross(xi[:3], w1[:3], u)
        _cross(xi[3:], w1[:3], u[3:])
        _cross(xi[:3], w1[3:], tmp)
        for i in range(3):
            u[3 + i] += tmp[i]
        Wx, Vx, W1, V1 = S[0], S[1], S[2], S[3]
        _skew_scaled(xi[:3], 1.0, Wx)
        _skew_scaled(xi[3:], 1.0, Vx)
        _skew_scaled(w1[:3], 1.0, W1)
        _skew_scaled(w1[3:], 1.0, V1)
        _mm3(Wx, W1, S[4])
        _mm3(Vx, W1, S[5])
        _mm3(Wx, V1, S[6])
        _skew_scaled(u[:3], 1.0, S[7])
        for i in range(3):
            for j in range(3):
                Xg[i, j] = -0.5 * W1[i, j] - (S[7, i, j] + S[4, i, j]) / 12.0
        _skew_scaled(u[3:], 1.0, S[7])
        for i in range(3):
            for j in range(3):
                Yg[i, j] = -0.5 * V1[i, j] - (S[7, i, j] + S[5, i, j] + S[6, i, j]) / 12.0
        # raw Jacobian rows: top [d0, -h I, d1, 0]; bottom [G d0, -I, G d1, J_r^-1]
        _put_se3(X0, Y0, Jw, 0, 0, 1.0)
        _put_se3(J3, K3, Jw, 0, 12, 1.0)
        _se3mul(Xg, Yg, X0, Y0, Xa, Ya, S[0])
        _put_se3(Xa, Ya, Jw, 6, 0, 1.0)
        _se3mul(Xg, Yg, J3, K3, Xa, Ya, S[0])
        _put_se3(Xa, Ya, Jw, 6, 12, 1.0)
        _put_se3(J3, K3, Jw, 6, 18, 1.0)
        for i in range(6):  # whiten: bottom = c22 bottom + c21 top, then top *= c11
            sq = np.sqrt(qk[i])
            c11, c21, c22 = sq * c11f, sq * c21f, sq * c22f
            for c in range(6):
                Jw[6 + i, c] = c22 * Jw[6 + i, c] + c21 * Jw[i, c]
                Jw[6 + i, 12 + c] = c22 * Jw[6 + i, 12 + c] + c21 * Jw[i, 12 + c]
                Jw[6 + i, 18 + c] = c22 * Jw[6 + i, 18 + c]
                Jw[i, c] *= c11
                Jw[i, 12 + c] *= c11
                Jw[i, 6 + c] = 0.0
                Jw[6 + i, 6 + c] = 0.0
            Jw[i, 6 + i] = -c11 * h
            Jw[6 + i, 6 + i] = -c21 * h - c22
        # H = Jw^T Jw and gl = -Jw^T ew over the nonzero rows of each column group: pose columns
        # (0-5, 12-17) use all 12 rows, twist_k columns (6-11) rows i and 6+i, twist_k+1 columns
        # (18-23) the bottom rows 6-11. Jt = Jw^T so that the sums over rows are contiguous.
        for r in range(12):
            for c in range(24):
                Jt[c, r] = Jw[r, c]
        for ia in range(12):
            a = ia if ia < 6 else ia + 6
            ja = Jt[a]
            ga = 0.0
            for r in range(12):
                ga += ja[r] * ew[r]
            gl[a] = -ga
            for ib in range(ia, 12):
                b_ = ib if ib < 6 else ib + 6
                jb = Jt[b_]
                acc = 0.0
                for r in range(12):
                    acc += ja[r] * jb[r]
                H[a, b_] = acc
                H[b_, a] = acc
            for i2 in range(6):
                b_ = 6 + i2
                acc = ja[i2] * Jt[b_, i2] + ja[6 + i2] * Jt[b_, 6 + i2]
                H[a, b_] = acc
                H[b_, a] = acc
                b_ = 18 + i2
                jb = Jt[b_]
                acc = 0.0
                for r in range(6, 12):
                    acc += ja[r] * jb[r]
                H[a, b_] = acc
                H[b_, a] = acc
        for i2 in range(6):
            a = 6 + i2
            ta, tb = Jt[a, i2], Jt[a, 6 + i2]
            gl[a] = -(ta * ew[i2] + tb * ew[6 + i2])
            a2 = 18 + i2
            ja = Jt[a2]
            ga = 0.0
            for r in range(6, 12):
                ga += ja[r] * ew[r]
            gl[a2] = -ga
            for j2 in range(6):
                H[a, 6 + j2] = (ta * ta + tb * tb) if i2 == j2 else 0.0
                acc = tb * Jt[18 + j2, 6 + i2]  # the top rows of the twist_k+1 columns are 0
                H[a, 18 + j2] = acc
                H[18 + j2, a] = acc
            for j2 in range(i2, 6):
                b_ = 18 + j2
                jb = Jt[b_]
                acc = 0.0
                for r in range(6, 12):
                    acc += ja[r] * jb[r]
                H[a2, b_] = acc
                H[b_, a2] = acc
        return d2

    @_jit
    def wnoa_assemble_robust(R, p, W, dt, qinv, nu, D, U, g, jac, d2_out):
        """As :func:`wnoa_assemble` with a robust loss on each factor's squared whitened error
        d2 = e^T Q^-1 e when ``nu`` > 0: Gaussian (d2 / 2) up to d2 = 12, beyond it the Student-t
        tail with ``nu`` degrees of freedom (dimension 12): cost 6 + (nu + 12)/2 log((nu + d2) /
        (nu + 12)) and IRLS weight (nu + 12)/(nu + d2) < 1 on the factor's H and g (GTSAM's
        ``noiseModel.Robust`` reweighting of the whitened system); ``nu`` = 0: Gaussian.
        ``d2_out`` (N-1,) receives d2.

        Per axis i the information of (e_i, e_6+i) is [[12/h^3, -6/h^2], [-6/h^2, 4/h]] / q_i =
        C^T C with C = [[sqrt(3/h^3), 0], [-3/h^1.5, 2/sqrt(h)]] / sqrt(q_i): the whitened
        Jacobian C J keeps the twist columns sparse, and H = (C J)^T (C J)."""
        N = R.shape[0]
        cost = 0.0
        Rb = np.empty((3, 3))
        pb = np.empty(3)
        xi = np.empty(6)
        tmp = np.empty(6)
        J3 = np.empty((3, 3))
        K3 = np.empty((3, 3))
        X0 = np.empty((3, 3))
        Y0 = np.empty((3, 3))
        Xg = np.empty((3, 3))
        Yg = np.empty((3, 3))
        Xa = np.empty((3, 3))
        Ya = np.empty((3, 3))
        S = np.empty((8, 3, 3))
        Jw = np.zeros((12, 24))
        ew = np.empty(12)
        e = np.empty(12)
        u = np.empty(6)
        H = np.empty((24, 24))
        Jt = np.empty((24, 12))
        gl = np.empty(24)
        for k in range(N - 1):
            d2 = _wnoa_factor(R[k], p[k], R[k + 1], p[k + 1], W[k], W[k + 1], dt[k], qinv[k], jac, Rb, pb, xi, tmp,
                              J3, K3, X0, Y0, Xg, Yg, Xa, Ya, S, Jw, ew, e, u, H, Jt, gl)
            d2_out[k] = d2
            c_, rw = _robust_weight(d2, nu)
            cost += c_
            if not jac:
                continue
            Dk, Dk1, Uk, gk, gk1 = D[k], D[k + 1], U[k], g[k], g[k + 1]
            for a in range(12):
                gk[a] += rw * gl[a]
                gk1[a] += rw * gl[12 + a]
                Ha, Hb = H[a], H[12 + a]
                Da, Db, Ua = Dk[a], Dk1[a], Uk[a]
                for b_ in range(12):
                    Da[b_] += rw * Ha[b_]
                    Db[b_] += rw * Hb[12 + b_]
                    Ua[b_] += rw * Ha[12 + b_]
        return cost

    @_jit
    def between_assemble(R, p, info, D, U, g, jac):
        """Add zero-mean between factors e = Log(T_k^-1 T_k+1) with diagonal information ``info``
        (N-1, 6) (pose-only states, s = 6); return their cost."""
        N = R.shape[0]
        cost = 0.0
        Rb = np.empty((3, 3))
        pb = np.empty(3)
        xi = np.empty(6)
        tmp = np.empty(6)
        J3 = np.empty((3, 3))
        K3 = np.empty((3, 3))
        X0 = np.empty((3, 3))
        Y0 = np.empty((3, 3))
        S = np.empty((8, 3, 3))
        Jw = np.zeros((6, 12))
        for k in range(N - 1):
            _between_into(R[k], p[k], R[k + 1], p[k + 1], Rb, pb)
            th2 = _log_into(Rb, pb, xi, tmp)
            for i in range(6):
                cost += 0.5 * info[k, i] * xi[i] * xi[i]
            if not jac:
                continue
            _jr_into(xi, th2, J3, K3, S)
            _pose_jacobians(Rb, pb, J3, K3, X0, Y0, S)
            _put_se3(X0, Y0, Jw, 0, 0, 1.0)
            _put_se3(J3, K3, Jw, 0, 6, 1.0)
            for i in range(6):
                sq = np.sqrt(info[k, i])
                tmp[i] = sq * xi[i]
                for c in range(12):
                    Jw[i, c] *= sq
            for a in range(12):
                ga = 0.0
                for r in range(6):
                    ga += Jw[r, a] * tmp[r]
                if a < 6:
                    g[k, a] -= ga
                else:
                    g[k + 1, a - 6] -= ga
                for b_ in range(12):
                    acc = 0.0
                    for r in range(6):
                        acc += Jw[r, a] * Jw[r, b_]
                    if a < 6 and b_ < 6:
                        D[k, a, b_] += acc
                    elif a >= 6 and b_ >= 6:
                        D[k + 1, a - 6, b_ - 6] += acc
                    elif a < 6:
                        U[k, a, b_ - 6] += acc
        return cost

    @_jit
    def pose_prior_assemble(rows, Rp, pp, info, R, p, D, g, jac):
        """Add prior factors e = Log(T_prior^-1 T) on the poses of ``rows`` (isotropic
        information ``info`` (len(rows),)); return their cost."""
        cost = 0.0
        for j in range(rows.shape[0]):
            k = rows[j]
            xi, _, d1, _ = between_log(Rp[j], pp[j], R[k], p[k], jac)
            cost += 0.5 * info[j] * (xi @ xi)
            if not jac:
                continue
            It = d1.T * info[j]
            D[k, :6, :6] += It @ d1
            g[k, :6] -= It @ xi
        return cost

    @_jit
    def retract(R, p, W, delta, alpha):
        """States moved by alpha * delta: T Exp(alpha delta_pose) (GTSAM's Pose3 retract) and
        twist + alpha delta_twist (when ``delta`` has 12 columns)."""
        N = R.shape[0]
        R2 = np.empty_like(R)
        p2 = np.empty_like(p)
        W2 = W.copy()
        E = np.empty((3, 3))
        Wm = np.empty((3, 3))
        W2m = np.empty((3, 3))
        w = np.empty(3)
        v = np.empty(3)
        t = np.empty(3)
        for k in range(N):
            for i in range(3):
                w[i] = alpha * delta[k, i]
                v[i] = alpha * delta[k, 3 + i]
            th2 = w[0] * w[0] + w[1] * w[1] + w[2] * w[2]
            th = np.sqrt(th2)
            if th < 1e-2:
                a = 1.0 - th2 / 6.0 + th2 * th2 / 120.0
                b = 0.5 - th2 / 24.0 + th2 * th2 / 720.0
                c = 1.0 / 6.0 - th2 / 120.0 + th2 * th2 / 5040.0
            else:
                a = np.sin(th) / th
                b = (1.0 - np.cos(th)) / th2
                c = (th - np.sin(th)) / (th2 * th)
            _skew_scaled(w, 1.0, Wm)
            _mm3(Wm, Wm, W2m)
            for i in range(3):
                for j in range(3):
                    E[i, j] = (1.0 if i == j else 0.0) + a * Wm[i, j] + b * W2m[i, j]
            for i in range(3):  # t = V v, V = I + b W + c W^2
                t[i] = v[i]
                for j in range(3):
                    t[i] += (b * Wm[i, j] + c * W2m[i, j]) * v[j]
            for i in range(3):
                p2[k, i] = p[k, i] + R[k, i, 0] * t[0] + R[k, i, 1] * t[1] + R[k, i, 2] * t[2]
                for j in range(3):
                    R2[k, i, j] = R[k, i, 0] * E[0, j] + R[k, i, 1] * E[1, j] + R[k, i, 2] * E[2, j]
        if delta.shape[1] == 12:
            for k in range(N):
                for i in range(6):
                    W2[k, i] = W[k, i] + alpha * delta[k, 6 + i]
        return R2, p2, W2

    from cablepose.solvers.kernels import model as _measurement_model

    @_jit
    def measurement_assemble(R, p, rows, Z, sig, is_angle, loss_code, k_thr, geo_A, geo_D, geo_X, geo_Y, geo_Z,
                             geo_r, D, g, jac, u_out, w_out, valid_out, cost_out):
        """The measurement factors of the samples ``rows`` at their poses (R, p)[rows]: the model
        of :mod:`cablepose.solvers.kernels` (eqs. 1-3, attitude), r = h - z with angles wrapped to
        (-pi, pi], u = r / sigma, the robust weight w(u) and loss rho(u) (``loss_code`` 0 none, 1
        Huber, 2 Cauchy, threshold ``k_thr``, GTSAM's formulas), and with ``jac`` A = sqrt(w) J /
        sigma, b = -sqrt(w) u added as A^T A to D[k, :6, :6] and A^T b to g[k, :6].

        Same as :func:`cablepose.smoothing.graph.linearize_measurements` plus the normal
        equations. Outputs per row j: u_out, w_out (K, m) (NaN / 0 where unused), valid_out (the
        model is valid on every used channel; otherwise the row adds nothing) and cost_out (sum
        of rho, inf where not valid)."""
        K, m = rows.shape[0], Z.shape[1]
        h = np.empty(m)
        J = np.empty((m, 6))
        vld = np.empty(m, dtype=np.bool_)
        Ab = np.empty((m, 6))
        bb = np.empty(m)
        for j in range(K):
            k = rows[j]
            kd = k if jac else 0  # without Jacobians D, g may be placeholders
            ok, cost = _meas_row(R[k], p[k], Z[j], sig[j], is_angle, loss_code, k_thr, geo_A, geo_D, geo_X, geo_Y,
                                 geo_Z, geo_r, D[kd], g[kd], jac, u_out[j], w_out[j], h, J, vld, Ab, bb)
            valid_out[j] = ok
            cost_out[j] = cost

    @_jit_inline
    def _meas_row(Rk, pk, Zj, sigj, is_angle, loss_code, k_thr, geo_A, geo_D, geo_X, geo_Y, geo_Z, geo_r, Dk, gk, jac,
                  uj, wj, h, J, vld, Ab, bb):
        """One sample's measurement factors (the body of :func:`measurement_assemble`): fills the
        row's u, w, adds A^T A to Dk[:6, :6] and A^T b to gk[:6] with ``jac``; returns (valid,
        cost). h, J, vld, Ab, bb are scratch."""
        m = Zj.shape[0]
        twopi = 2.0 * np.pi
        _measurement_model(Rk, pk, geo_A, geo_D, geo_X, geo_Y, geo_Z, geo_r, h, J, vld)
        ok = True
        for c in range(m):
            if np.isfinite(Zj[c]) and not vld[c]:
                ok = False
        cost = 0.0
        nu = 0
        for c in range(m):
            z = Zj[c]
            if not (ok and np.isfinite(z)):
                uj[c] = np.nan
                wj[c] = 0.0
                continue
            r = h[c] - z
            if is_angle[c]:
                r = np.pi - ((np.pi - r) % twopi)
            sgm = sigj[c]
            u = r / sgm
            a = np.abs(u)
            if loss_code == 1:
                w = 1.0 if a <= k_thr else k_thr / a
                rho = 0.5 * u * u if a <= k_thr else k_thr * a - 0.5 * k_thr * k_thr
            elif loss_code == 2:
                w = 1.0 / (1.0 + (u / k_thr) ** 2)
                rho = 0.5 * k_thr * k_thr * np.log1p((u / k_thr) ** 2)
            else:
                w = 1.0
                rho = 0.5 * u * u
            uj[c] = u
            wj[c] = w
            cost += rho
            if jac:
                sw = np.sqrt(w)
                sc = sw / sgm
                for i in range(6):
                    Ab[nu, i] = sc * J[c, i]
                bb[nu] = -sw * u
                nu += 1
        if jac and nu:
            for a_ in range(6):
                acc_g = 0.0
                for r_ in range(nu):
                    acc_g += Ab[r_, a_] * bb[r_]
                gk[a_] += acc_g
                for b_ in range(a_, 6):
                    acc = 0.0
                    for r_ in range(nu):
                        acc += Ab[r_, a_] * Ab[r_, b_]
                    Dk[a_, b_] += acc
                    if b_ != a_:
                        Dk[b_, a_] += acc
        return ok, (cost if ok else np.inf)

    @_jit_inline
    def _chol(A, s, diag0):
        """In-place lower Cholesky of the (s, s) SPD block A; returns the smallest pivot ratio
        (pivot / ``diag0``, the diagonal of H before any elimination), <= 0 when A is not
        positive definite."""
        worst = np.inf
        for j in range(s):
            d0 = diag0[j]
            acc = A[j, j]
            for k in range(j):
                acc -= A[j, k] * A[j, k]
            ratio = acc / d0 if d0 > 0 else -1.0
            if ratio < worst:
                worst = ratio
            if not (acc > 0):
                return -1.0
            ljj = np.sqrt(acc)
            A[j, j] = ljj
            for i in range(j + 1, s):
                acc = A[i, j]
                for k in range(j):
                    acc -= A[i, k] * A[j, k]
                A[i, j] = acc / ljj
            for i in range(j):
                A[i, j] = 0.0
        return worst

    @_jit
    def block_cholesky(D, U, min_pivot):
        """In place: D_k <- L_k, U_k <- M_k^T (M_k = U_k^T L_k^-T, stored transposed so that row
        operations stay contiguous). Returns (-1, worst pivot ratio) on success, or (k, ratio) of
        the first block whose pivot ratio is below ``min_pivot`` (indeterminate system)."""
        N, s = D.shape[0], D.shape[1]
        worst = np.inf
        diag0 = np.empty(s)
        T = np.empty((s, s))
        for k in range(N):
            for i in range(s):
                diag0[i] = D[k, i, i]
            if k > 0:
                Mt = U[k - 1]  # (s, s): rows = columns of M_{k-1}
                # D_k -= M_{k-1} M_{k-1}^T = Mt^T Mt: every entry's sum over a in the order a = 0, 1,
                # ... from 0 (the rows of Mt outermost: contiguous inner loops over the columns)
                for i in range(s):
                    for j in range(s):
                        T[i, j] = 0.0
                for a in range(s):
                    Ma = Mt[a]
                    for i in range(s):
                        mai = Ma[i]
                        Ti = T[i]
                        for j in range(s):  # the whole square: T[j, i] is T[i, j] to the bit
                            Ti[j] += mai * Ma[j]
                Dk = D[k]
                for i in range(s):
                    Di, Ti = Dk[i], T[i]
                    for j in range(s):
                        Di[j] -= Ti[j]
            ratio = _chol(D[k], s, diag0)
            if ratio < worst:
                worst = ratio
            if not (ratio > min_pivot):
                return k, ratio
            if k < N - 1:
                # M_k^T = L_k^-1 U_k: solve L_k X = U_k (forward substitution, every entry's
                # subtractions in the order a = 0, 1, ...; the columns innermost: contiguous)
                Uk = U[k]
                Lk = D[k]
                for i in range(s):
                    Ui = Uk[i]
                    for a in range(i):
                        lia = Lk[i, a]
                        Ua = Uk[a]
                        for c in range(s):
                            Ui[c] -= lia * Ua[c]
                    lii = Lk[i, i]
                    for c in range(s):
                        Ui[c] = Ui[c] / lii
        return -1, worst

    @_jit
    def block_solve(L, Mt, g):
        """x with L L^T x = g for the block Cholesky factors of :func:`block_cholesky`."""
        N, s = L.shape[0], L.shape[1]
        y = g.copy()
        for k in range(N):
            if k > 0:  # y_k -= M_{k-1} y_{k-1} = Mt_{k-1}^T y_{k-1}
                for i in range(s):
                    acc = 0.0
                    for a in range(s):
                        acc += Mt[k - 1, a, i] * y[k - 1, a]
                    y[k, i] -= acc
            for i in range(s):
                acc = y[k, i]
                for a in range(i):
                    acc -= L[k, i, a] * y[k, a]
                y[k, i] = acc / L[k, i, i]
        x = y
        for k in range(N - 1, -1, -1):
            if k < N - 1:  # x_k = L_k^-T (y_k - M_k^T x_k+1), M_k^T = Mt_k
                for i in range(s):
                    acc = 0.0
                    for a in range(s):
                        acc += Mt[k, i, a] * x[k + 1, a]
                    x[k, i] -= acc
            for i in range(s - 1, -1, -1):
                acc = x[k, i]
                for a in range(i + 1, s):
                    acc -= L[k, a, i] * x[k, a]
                x[k, i] = acc / L[k, i, i]
        return x

    @_jit
    def block_forward_multi(L, Mt, B):
        """Y (N, s, K) with L Y = B (N, s, K): the forward half of :func:`block_solve` on K
        right-hand sides in one pass over the factors (each column's operations in its order)."""
        N, s, K = B.shape[0], B.shape[1], B.shape[2]
        y = B.copy()
        for k in range(N):
            if k > 0:
                for i in range(s):
                    for c in range(K):
                        acc = 0.0
                        for a in range(s):
                            acc += Mt[k - 1, a, i] * y[k - 1, a, c]
                        y[k, i, c] -= acc
            for i in range(s):
                for c in range(K):
                    acc = y[k, i, c]
                    for a in range(i):
                        acc -= L[k, i, a] * y[k, a, c]
                    y[k, i, c] = acc / L[k, i, i]
        return y

    @_jit
    def block_backward(L, Mt, y):
        """x (N, s) with L^T x = y: the backward half of :func:`block_solve` (its operations)."""
        N, s = L.shape[0], L.shape[1]
        x = y.copy()
        for k in range(N - 1, -1, -1):
            if k < N - 1:
                for i in range(s):
                    acc = 0.0
                    for a in range(s):
                        acc += Mt[k, i, a] * x[k + 1, a]
                    x[k, i] -= acc
            for i in range(s - 1, -1, -1):
                acc = x[k, i]
                for a in range(i + 1, s):
                    acc -= L[k, a, i] * x[k, a]
                x[k, i] = acc / L[k, i, i]
        return x

    @_jit
    def block_marginals(L, Mt):
        """Diagonal blocks (N, s, s) of H^-1 from the block Cholesky factors: Sigma_N-1 = P_N-1,
        Sigma_k = P_k + G_k Sigma_k+1 G_k^T with P_k = L_k^-T L_k^-1 and G_k = -L_k^-T M_k^T."""
        out = np.empty(L.shape)
        block_marginals_into(L, Mt, out)
        return out

    @_jit
    def block_marginals_into(L, Mt, out):
        """:func:`block_marginals` written to ``out`` (N, s, s), which may be ``L`` itself (the
        factor is then consumed: L_k is read before Sigma_k replaces it)."""
        N, s = L.shape[0], L.shape[1]
        Linv = np.empty((s, s))
        for k in range(N - 1, -1, -1):
            # Linv = L_k^-1 (lower)
            for c in range(s):
                for i in range(s):
                    acc = 1.0 if i == c else 0.0
                    for a in range(i):
                        acc -= L[k, i, a] * Linv[a, c]
                    Linv[i, c] = acc / L[k, i, i] if i >= c else 0.0
            P = Linv.T @ Linv
            if k == N - 1:
                out[k] = P
            else:
                G = -(Linv.T @ Mt[k])
                out[k] = P + G @ out[k + 1] @ G.T
            for i in range(s):  # symmetrize
                for j in range(i):
                    m = 0.5 * (out[k, i, j] + out[k, j, i])
                    out[k, i, j] = m
                    out[k, j, i] = m

    from cablepose.solvers.kernels import statics_model_into as _statics_model_into
    from cablepose.solvers.kernels import statics_scratch as _statics_scratch
    from cablepose.solvers.kernels import chol_solve

    @_jit
    def statics_assemble(R, p, A, D_, X, Y, Zx, rad, rG, Sst, mg, floor, s_pen, on, jac, D, g, valid_out):
        """The statics rows (:func:`cablepose.solvers.kernels.statics_model`, unit noise; each row's
        whitening Sst (N, 6) and penalty std s_pen (N,)) of the poses (R, p) where ``on`` (N,):
        returns their cost 1/2 |e|^2 summed over the poses whose rows are valid (``valid_out``
        (N,); True where not ``on``), and with ``jac`` adds J^T J into the pose block D[k, :6, :6]
        and -J^T e into g[k, :6] (:meth:`cablepose.smoothing.physics.StaticsTerms.add_to_chain`);
        without ``jac`` the Jacobians are not evaluated (D, g untouched)."""
        N, n = R.shape[0], A.shape[0]
        e = np.empty(6 + n)
        Js = np.empty((6 + n, 6))
        tau = np.empty(n)
        G = np.empty((n, n))
        Wt, dWt, M, da, C, x, Yk, sw, u6 = _statics_scratch(n)
        cost = 0.0
        for k in range(N):
            valid_out[k] = True
            if not on[k]:
                continue
            ok = _statics_model_into(R[k], p[k], A, D_, X, Y, Zx, rad, rG, Sst[k], mg, floor, s_pen[k], e, Js, tau,
                                     G, jac, Wt, dWt, M, da, C, x, Yk, sw, u6)
            valid_out[k] = ok
            if not ok:
                continue
            for r in range(6 + n):
                cost += 0.5 * (e[r] * e[r])
            if not jac:
                continue
            Dk, gk = D[k], g[k]
            for i in range(6):
                acc = 0.0
                for r in range(6 + n):
                    acc += Js[r, i] * e[r]
                gk[i] -= acc
                for j in range(6):
                    acc = 0.0
                    for r in range(6 + n):
                        acc += Js[r, i] * Js[r, j]
                    Dk[i, j] += acc
        return cost

    @_jit
    def statics_assemble_com(R, p, A, D_, X, Y, Zx, rad, rG, Sst, mg, floor, s_pen, on, axes, D, g, Cg, Hg, gg,
                             valid_out):
        """:func:`statics_assemble` with ``jac`` and a shared centre-of-mass offset: its estimated
        platform-frame components ``axes`` (G,) are global columns. The rows' derivative w.r.t. r_G
        enters only through the moment of the gravity wrench, s_w[3:5] = S (-(R r_G)_y, (R r_G)_x):
        de / d r_G_j = (I - Wt G^-1 Wt^T) ds_w / d r_G_j on the equilibrium rows and (m |g| / s_pen)
        (G^-1 Wt^T ds_w)_a on an active penalty row (its tension m |g| x_a, x = -G^-1 Wt^T s_w).
        Adds J^T Jc into the coupling blocks Cg[k, :6, :G], Jc^T Jc into Hg (G, G) and -Jc^T e into
        gg (G,); returns the cost (:meth:`cablepose.smoothing.physics.StaticsTerms.add_to_chain`)."""
        N, n, G = R.shape[0], A.shape[0], axes.shape[0]
        e = np.empty(6 + n)
        Js = np.empty((6 + n, 6))
        Jc = np.empty((6 + n, G))
        tau = np.empty(n)
        Gm = np.empty((n, n))
        y = np.empty(n)
        ds = np.zeros(6)
        Wt, dWt, M, da, C, x, Yk, sw, u6 = _statics_scratch(n)
        cost = 0.0
        for k in range(N):
            valid_out[k] = True
            if not on[k]:
                continue
            ok = _statics_model_into(R[k], p[k], A, D_, X, Y, Zx, rad, rG, Sst[k], mg, floor, s_pen[k], e, Js, tau,
                                     Gm, True, Wt, dWt, M, da, C, x, Yk, sw, u6)
            valid_out[k] = ok
            if not ok:
                continue
            for r in range(6 + n):
                cost += 0.5 * (e[r] * e[r])
            Dk, gk = D[k], g[k]
            for i in range(6):
                acc = 0.0
                for r in range(6 + n):
                    acc += Js[r, i] * e[r]
                gk[i] -= acc
                for j in range(6):
                    acc = 0.0
                    for r in range(6 + n):
                        acc += Js[r, i] * Js[r, j]
                    Dk[i, j] += acc
            # the offset's columns (Wt, C, x: the whitened wrench matrix, G's Cholesky factor and the
            # tensions per unit weight left in the scratch by the call above)
            for c in range(G):
                jx = axes[c]
                ds[3] = -R[k, 1, jx] * Sst[k, 3]
                ds[4] = R[k, 0, jx] * Sst[k, 4]
                for a in range(n):
                    y[a] = Wt[3, a] * ds[3] + Wt[4, a] * ds[4]
                chol_solve(C, y)
                for rr in range(6):
                    acc = ds[rr]
                    for a in range(n):
                        acc -= Wt[rr, a] * y[a]
                    Jc[rr, c] = acc
                for a in range(n):
                    Jc[6 + a, c] = (mg / s_pen[k]) * y[a] if floor - mg * x[a] > 0.0 else 0.0
            for i in range(6):
                for c in range(G):
                    acc = 0.0
                    for r in range(6 + n):
                        acc += Js[r, i] * Jc[r, c]
                    Cg[k, i, c] += acc
            for c in range(G):
                acc = 0.0
                for r in range(6 + n):
                    acc += Jc[r, c] * e[r]
                gg[c] -= acc
                for c2 in range(G):
                    acc = 0.0
                    for r in range(6 + n):
                        acc += Jc[r, c] * Jc[r, c2]
                    Hg[c, c2] += acc
        return cost
