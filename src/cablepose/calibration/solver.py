"""Self-calibration: one Gauss-Newton over every per-sample pose and the shared calibration vector.

State: the poses T_1..T_N (6 each, Pose3 tangent [omega, v], GTSAM's retract) and the active
entries of the calibration vector c (:mod:`cablepose.calibration.params`). The normal equations
have arrowhead structure, per-sample 6x6 blocks H_pp,k, per-sample couplings H_pc,k and one
shared block H_cc; the poses are eliminated by the Schur complement

    S = H_cc + P^-1 - sum_k H_pc,k^T H_pp,k^-1 H_pc,k,

solved for the calibration step, and the pose steps are back-substituted, all vectorized in
numpy over the samples with the package's measurement model (paper eqs. 4-6, 12). S is also
the information matrix of c with the poses marginalized: the reported std is sqrt(diag(S^-1)).

Robust loss: Huber on the whitened residual of every channel (IRLS weights, k = 3 by default,
so clean Gaussian data is weighted 1 for 99.7 % of the residuals).

Observability (:data:`cablepose.calibration.params.OBSERVABILITY_LIMIT`): every requested
parameter is solved jointly with the others (a poorly determined one is marginalized, free with
its prior, so that it neither biases the others nor inflates their std beyond the Cramer-Rao
bound); at the joint solution a parameter whose marginal std exceeds the limit is unobservable
and returned with its prior value, prior std and ``estimated = False``. Only a time offset whose
stream rates are mostly noise is held at its prior during the solve (its errors-in-variables
correction is unreliable); the others' std then includes the effect of holding it.

Time offsets: every iteration reads the delayed streams at t + d0, d0 the current delay
estimate (:func:`cablepose.calibration.model.shift_delayed_streams`, the interpolation of
``apply_calibration``), and linearizes only the remaining delay d - d0 through stream rates from
central differences of the model along the current pose estimates
(:func:`cablepose.calibration.model.stream_rates`), held fixed within the iteration. The fixed
point (d - d0 = 0) is the exact delayed model's: the stencil's attenuation of fast motion (7 %
at 5 Hz over +-80 ms) no longer biases the delay (it did by +1.5 std on a 4-5 Hz swing); it only
scales the step and makes the reported std conservative by about the attenuation. A time offset
whose information the stencil does not resolve is marginalized (free with its prior, so that
holding it does not bias the others) and reported unobservable (:data:`STENCIL_RATIO_LIMIT`:
its std must not fall by more than a quarter when the stencil is halved; information that
grows as the stencil narrows is rate noise or motion faster than the stencil). The motion prior of a smoother is not used: poses are free per sample, so the bound
computed here (:func:`calibration_crb`) is the bound of this estimator with free poses.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cablepose.calibration.model import (
    apply_calibration,
    calibrated_model,
    retract_calibration,
    shift_delayed_streams,
    static_model,
    stream_rates,
)
from cablepose.calibration.params import (
    DEFAULT_GROUPS,
    OBSERVABILITY_LIMIT,
    Calibration,
    default_prior,
    group_slices,
    groups_for_sensors,
    parameter_groups,
    parameter_names,
    parse_groups,
)
from cablepose.models.lie import retract
from cablepose.models.measurements import sensor_mask
from cablepose.models.robot import Robot
from cablepose.models.rotations import rotation_from_rpy, rpy_from_rotation, wrap_angle

__all__ = ["CalibrationResult", "calibrate", "calibration_crb", "normal_equations",
           "reading_rates", "whitened_residuals", "solve_calibration", "initial_poses"]

_CHUNK = 4096
#: the poses (nuisance parameters) stop at steps below POSE_TOL_FACTOR x tol of their conditional
#: std, the calibration at tol of its own
POSE_TOL_FACTOR = 10.0


@dataclass(frozen=True, eq=False)
class CalibrationResult:
    """Outcome of :func:`calibrate`: the calibration and the poses solved with it."""

    calibration: Calibration
    xyz_rpy: np.ndarray  # (N, 6) poses of the joint solve (every free parameter at its estimate), NaN unused
    used: np.ndarray  # (N,) bool: samples in the solve
    covariance: np.ndarray  # (P, P) marginal covariance of the requested parameters (zero elsewhere)
    iterations: int
    stop_reason: str
    cost: float
    rounds: int
    #: (P,) the solve's values of every requested parameter, also where not ``estimated`` (the
    #: held-out check of :func:`cablepose.calibration.self_calibrate` scores them)
    solved_value: np.ndarray | None = None


def _huber(e: np.ndarray, k: float | None):
    """(cost 0.5 rho(e), IRLS weight) of whitened residuals; k None = plain least squares."""
    if k is None:
        return 0.5 * e * e, np.ones_like(e)
    a = np.abs(e)
    small = a <= k
    cost = np.where(small, 0.5 * e * e, k * a - 0.5 * k * k)
    w = np.where(small, 1.0, k / np.where(small, 1.0, a))
    return cost, w


def reading_rates(robot, t, R, p, c, use, halfwidth_s, hs=None):
    if hs is None:
        hs = static_model(robot, R, p, c, jacobians=False)[0]
        hs[~use] = np.nan
    return stream_rates(t, hs, robot.angle_channels, halfwidth_s)


def whitened_residuals(robot, t, Z, R, p, c, use, rates, jacobians, noise=None):
    """Whitened residuals e (N, m) (0 where unused), data mask, and Jacobians (whitened), with
    the stream rates held at ``rates``. ``noise`` (N, m): each value's noise std over its
    channel's (the interpolated readings of a re-timed stream,
    :func:`cablepose.calibration.model.shift_delayed_streams`), None = 1."""
    ang = robot.angle_channels
    std = robot.channel_std if noise is None else robot.channel_std * noise
    h, valid, Jp, Jc, hs = calibrated_model(robot, R, p, c, rates, jacobians=jacobians, with_static=True)
    r = h - Z
    r[:, ang] = wrap_angle(r[:, ang])
    mask = valid & np.isfinite(Z) & np.isfinite(r) & use[:, None]
    # time offsets only need rates on the delayed streams (lengths are the reference)
    e = np.where(mask, r / std, 0.0)
    if jacobians:
        # whitened, every channel with a finite model (the rates use the unmasked model)
        Jp /= std[..., None]
        Jp[~np.isfinite(Jp)] = 0.0  # nan and +-inf (np.nan_to_num: 3 passes more)
        Jc /= std[..., None]
        Jc *= mask[..., None]
        Jc[~np.isfinite(Jc)] = 0.0
    hs[~use] = np.nan
    return e, mask, Jp, Jc, hs


def normal_equations(Jp, Jc, e, w, active):
    """Blocks of the weighted normal equations (whitened inputs, weights w (N, m)):
    H_pp (N, 6, 6), H_pc (N, 6, A), g_p (N, 6), H_cc (A, A), g_c (A), the weights used and
    H_pp^-1 (N, 6, 6).

    A sample whose pose block is rank deficient in this iteration (e.g. only the lengths left
    where the rates of the delayed streams are missing) is left out (all its weights 0): its
    pose cannot be eliminated, and it must not carry information about the calibration alone.
    """
    N = e.shape[0]
    A = len(active)
    Hpp = np.empty((N, 6, 6))
    for s in range(0, N, _CHUNK):
        b = slice(s, min(N, s + _CHUNK))
        Jw = Jp[b] * w[b, :, None]  # w is 0 where a channel has no data
        Hpp[b] = Jw.transpose(0, 2, 1) @ Jp[b]
    Hinv = _pose_inverse(Hpp)
    # condition-number proxy: kappa <= tr(H) tr(H^-1) <= 6 kappa (cheaper than eigenvalues)
    proxy = np.trace(Hpp, axis1=1, axis2=2) * np.trace(Hinv, axis1=1, axis2=2)
    deficient = ~(proxy <= 1e11) & np.any(w > 0, axis=1)
    if deficient.any():
        w = w.copy()
        w[deficient] = 0.0
        Hpp[deficient] = 0.0
        Hinv[deficient] = 0.0
    Hpc = np.empty((N, 6, A))
    gp = np.empty((N, 6))
    Hcc = np.zeros((A, A))
    gc = np.zeros(A)
    for s in range(0, N, _CHUNK):
        b = slice(s, min(N, s + _CHUNK))
        Jw = Jp[b] * w[b, :, None]
        Bc = Jc[b][:, :, active]
        Hpc[b] = Jw.transpose(0, 2, 1) @ Bc
        gp[b] = np.einsum("nmi,nm->ni", Jw, e[b])
        Bw = Bc * w[b, :, None]
        Hcc += np.einsum("nmi,nmj->ij", Bw, Bc)
        gc += np.einsum("nmi,nm->i", Bw, e[b])
    return Hpp, Hpc, gp, Hcc, gc, w, Hinv


def _pose_inverse(Hpp: np.ndarray) -> np.ndarray:
    """H_pp,k^-1 per sample; samples without data (zero blocks) get 0."""
    tr = np.trace(Hpp, axis1=1, axis2=2)
    has = tr > 0
    reg = np.where(has[:, None, None], 1e-12 * tr[:, None, None], 1.0) * np.eye(6)
    Hinv = np.linalg.inv(Hpp + reg)
    Hinv[~has] = 0.0
    return Hinv


def _reduce(Hinv, Hpc, gp, Hcc, gc):
    """Eliminate the poses: data part of the Schur complement S, of its right-hand side b, and
    the per-sample terms X = H_pp^-1 [g_p, H_pc] for the back-substitution."""
    X = Hinv @ np.concatenate([gp[:, :, None], Hpc], axis=2)  # (N, 6, 1 + A)
    S = Hcc - np.einsum("nia,nib->ab", Hpc, X[:, :, 1:])
    b = gc - np.einsum("nia,ni->a", Hpc, X[:, :, 0])
    return 0.5 * (S + S.T), b, X


def _back_substitute(S, b, X):
    dc = -np.linalg.solve(S, b) if S.size else np.zeros(0)
    dp = -(X[:, :, 0] + np.einsum("nia,a->ni", X[:, :, 1:], dc))
    return dc, dp


#: A time offset is observable only where the noise of its rates accounts for at most this
#: fraction of its apparent information (rate signal-to-noise >= 1): beyond it the
#: errors-in-variables correction would dominate the estimate.
EIV_RATIO_LIMIT = 0.5


#: A time offset is resolved by the rate stencil only where halving the stencil's width leaves
#: its marginal std at least this fraction of the full-width std. Information from motion the
#: stencil resolves does not depend on the width (a 5 Hz swing at +-80 ms: about 0.86);
#: information from rate noise, whose variance grows as 1/width^2, halves the std (issue 9:
#: the pumped swing with locked winches, 0.53: its common delay against the lengths is seen
#: only through the fast cable-stretch motion, which the stencil does not resolve, and the
#: estimate was 4 std wrong with a std of half the Cramer-Rao bound).
STENCIL_RATIO_LIMIT = 0.75


def _stencil_ratio(robot, t, Z, R, p, c, use, halfwidth_s, idx, prior, loss_k, S_full) -> np.ndarray:
    """Per requested parameter: marginal std with the rate stencil at half width over the std
    with the full width (S_full), at the same state; 1 outside the time offsets, and where the
    log is too coarse for a narrower stencil (one sample each side already)."""
    out = np.ones(len(idx))
    dt = float(np.median(np.diff(t)))
    m = max(1, int(round(halfwidth_s / (2.0 * dt))))
    if m < 2:
        return out
    grp = parameter_groups(robot.n_cables)[idx]
    d = np.flatnonzero(np.isin(grp, ("imu_delay", "swivel_delay")))
    if d.size == 0:
        return out
    S_half = _information(robot, t, Z, R, p, c, use, halfwidth_s / 2.0, idx, prior, loss_k)[0]
    var_full = np.diag(_safe_inverse(S_full))[d]
    var_half = np.diag(_safe_inverse(S_half))[d]
    out[d] = np.sqrt(np.clip(var_half, 0.0, None) / np.where(var_full > 0, var_full, np.inf))
    return out


def _clamp_eiv(K: np.ndarray, S: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The errors-in-variables correction K limited, and each time offset's noise ratio.

    ratio_a = K_aa / C_aa, C = the offsets' information with the other parameters
    marginalized (S: information including the prior). K is scaled down (one factor) so that
    it removes at most :data:`EIV_RATIO_LIMIT` of C in any direction: S - K then stays
    positive definite (where it is scaled, the offsets are reported unobservable anyway).
    Returns (K limited, ratio (A,), 0 outside the time offsets).
    """
    ratio = np.zeros(K.shape[0])
    d = np.flatnonzero(np.any(K != 0, axis=0))
    if d.size == 0:
        return np.zeros_like(K), ratio
    o = np.setdiff1d(np.arange(K.shape[0]), d)
    C = S[np.ix_(d, d)]
    if o.size:
        C = C - S[np.ix_(d, o)] @ np.linalg.solve(S[np.ix_(o, o)], S[np.ix_(o, d)])
    C = 0.5 * (C + C.T)
    w, V = np.linalg.eigh(C)
    if not np.all(w > 0):
        ratio[d] = np.inf
        return np.zeros_like(K), ratio
    ratio[d] = np.diag(K)[d] / np.diag(C)
    Ci = V @ np.diag(w ** -0.5) @ V.T
    lam_max = float(np.max(np.linalg.eigvalsh(Ci @ K[np.ix_(d, d)] @ Ci)))
    lam = 1.0 if lam_max <= EIV_RATIO_LIMIT else EIV_RATIO_LIMIT / lam_max
    return lam * K, ratio


def _stencil(t: np.ndarray, halfwidth_s: float):
    """Indices (N, 4) and coefficients (N, 4) of :func:`stream_rates`' stencil per sample."""
    N = t.size
    dt = float(np.median(np.diff(t)))
    m = max(1, int(round(halfwidth_s / (2.0 * dt)))) if dt > 0 else 1
    idx = np.arange(N)
    hi1, lo1 = np.minimum(idx + m, N - 1), np.maximum(idx - m, 0)
    hi2, lo2 = np.minimum(idx + 2 * m, N - 1), np.maximum(idx - 2 * m, 0)
    a1 = 1.0 / (t[hi1] - t[lo1])
    a2 = 1.0 / (t[hi2] - t[lo2])
    inner = (idx >= 2 * m) & (idx <= N - 1 - 2 * m)
    ind = np.stack([hi1, lo1, hi2, lo2], axis=1)
    coef = np.where(inner[:, None], np.stack([4 * a1 / 3, -4 * a1 / 3, -a2 / 3, a2 / 3], axis=1),
                    np.stack([a1, -a1, 0 * a1, 0 * a1], axis=1))
    return ind, coef


def _eiv_correction(robot, t, Jp, w, Hinv, idx, halfwidth_s):
    """Errors-in-variables correction K (A, A) of the time-offset block.

    The rates come from the estimated poses of the neighbours, whose noise (covariance
    H_pp^-1 per sample) inflates the time offsets' information x^T M x by tr(M Cov(x)) in
    expectation and biases the offsets towards zero. The corrected cost is the Gauss-Newton
    cost minus 1/2 d^T K d, with K_ab = sum_k tr(M_k[a, b] Cov(x_k)[b, a]) over the channels of
    delays a and b, M_k = W - W A (A^T W A)^-1 A^T W (corrected least squares).
    """
    n = robot.n_cables
    sl = {2 * n + 3: slice(2 * n, 2 * n + 3), 2 * n + 4: slice(n, 2 * n)}  # imu_delay, swivel_delay channels
    pos = [(k, int(j)) for k, j in enumerate(idx) if int(j) in sl]
    A = len(idx)
    K = np.zeros((A, A))
    if not pos:
        return K
    N = Hinv.shape[0]
    chans = np.concatenate([np.arange(sl[j].start, sl[j].stop) for _, j in pos])
    ind, coef = _stencil(t, halfwidth_s)
    for s in range(0, N, _CHUNK):
        b = slice(s, min(N, s + _CHUNK))
        # Cov of the whitened rates of sample k: sum_j c_j^2 J_j Hinv_j J_j^T (delayed channels)
        cov = np.zeros((b.stop - b.start, chans.size, chans.size))
        for q in range(4):
            j = ind[b, q]
            Jj = Jp[j][:, chans]
            cov += (coef[b, q] ** 2)[:, None, None] * (Jj @ Hinv[j] @ Jj.transpose(0, 2, 1))
        Wb = w[b]
        Jw = Jp[b] * Wb[:, :, None]
        Hi = Hinv[b]
        M = -(Jw @ Hi @ Jw.transpose(0, 2, 1))
        M[:, np.arange(M.shape[1]), np.arange(M.shape[1])] += Wb
        Mc = M[:, chans][:, :, chans]
        off = 0
        offsets = {}
        for k, j in pos:
            size = sl[j].stop - sl[j].start
            offsets[k] = slice(off, off + size)
            off += size
        for ka, _ in pos:
            for kb, _ in pos:
                K[ka, kb] += np.einsum("nij,nji->", Mc[:, offsets[ka], offsets[kb]], cov[:, offsets[kb], offsets[ka]])
    return 0.5 * (K + K.T)


def _information(robot, t, Z, R, p, c, use, halfwidth_s, idx, prior, loss_k, eiv=True):
    """Information S (poses eliminated, prior and errors-in-variables correction included)
    of the parameters ``idx`` at the current state, the gradient b of the cost w.r.t. them,
    and the time offsets' rate-noise ratios. -S^-1 b is the joint Gauss-Newton step."""
    rates = reading_rates(robot, t, R, p, c, use, halfwidth_s)
    Zs, shift, F = shift_delayed_streams(robot, t, Z, c, noise=True)
    e, mask, Jp, Jc, _ = whitened_residuals(robot, t, Zs, R, p, c - shift, use, rates, True, F)
    w = _huber(e, loss_k)[1] * mask
    Hpp, Hpc, gp, Hcc, gc, w, Hinv = normal_equations(Jp, Jc, e, w, idx)
    S, b, _ = _reduce(Hinv, Hpc, gp, Hcc, gc)
    S = S + np.diag(1.0 / prior.prior_std[idx] ** 2)
    b = b + (c[idx] - prior.prior_value[idx]) / prior.prior_std[idx] ** 2
    ratio = np.zeros(len(idx))
    if eiv:
        K, ratio = _clamp_eiv(_eiv_correction(robot, t, Jp, w, Hinv, idx, halfwidth_s), S)
        S = S - K
        b = b - K @ (c - shift)[idx]
    return S, b, ratio


def _total_cost(e, mask, c, prior, idx, loss_k, K=None, shift=None):
    data = float(_huber(e, loss_k)[0][mask].sum())
    dz = (c[idx] - prior.prior_value[idx]) / prior.prior_std[idx]
    out = data + 0.5 * float(dz @ dz)
    if K is not None:
        u = (c if shift is None else c - shift)[idx]
        out -= 0.5 * float(u @ K @ u)
    return out


def solve_calibration(robot, t, Z, R, p, c, use, idx, prior, halfwidth_s, loss_k, max_iterations, tol, method="gn"):
    """Gauss-Newton with a backtracking line search on the robust cost (``method="gn"``), or
    Levenberg-Marquardt (``"lm"``: a trust-region solve; each rejected step multiplies the
    damping lambda by 10, each accepted one divides it by 10; the damping lambda diag(H) acts
    on every pose block and on the calibration block before the poses are eliminated).

    The stream rates are recomputed from the current poses at the start of every iteration
    and held fixed within it (the Jacobian and the line search's cost use the same rates);
    the iteration stops when the steps are below ``tol`` (calibration, relative to its
    conditional std) and 1e-6 (poses, m and rad). Returns the new state.
    """
    n = robot.n_cables
    stop = f"iteration limit ({max_iterations})"
    cost = np.nan
    it = 0
    pinfo = np.diag(1.0 / prior.prior_std[idx] ** 2)
    hs = None
    lam = 1e-4
    for it in range(1, max_iterations + 1):  # noqa: B007 - the count is returned
        rates = reading_rates(robot, t, R, p, c, use, halfwidth_s, hs)
        # exact delayed model: the delayed streams read at t + (current delay), only the
        # remaining delay c - shift linearized through the rates (see the module docstring)
        Zs, shift, F = shift_delayed_streams(robot, t, Z, c, noise=True)
        e, mask, Jp, Jc, _ = whitened_residuals(robot, t, Zs, R, p, c - shift, use, rates, True, F)
        w = _huber(e, loss_k)[1] * mask
        Hpp, Hpc, gp, Hcc, gc, w, Hinv = normal_equations(Jp, Jc, e, w, idx)
        S, b, X = _reduce(Hinv, Hpc, gp, Hcc, gc)
        K = _clamp_eiv(_eiv_correction(robot, t, Jp, w, Hinv, idx, halfwidth_s), S + pinfo)[0]
        del Jp, Jc
        cost = _total_cost(e, mask, c, prior, idx, loss_k, K, shift)
        pgrad = (c[idx] - prior.prior_value[idx]) / prior.prior_std[idx] ** 2 - K @ (c - shift)[idx]
        S = S + pinfo - K
        dc, dp = _back_substitute(S, b + pgrad, X)
        dp[~use] = 0.0
        step = 1.0
        accepted = False
        for _ in range(12 if method == "gn" else 16):
            if method == "lm":
                step = 1.0
                dc, dp = _damped_step(Hpp, Hpc, gp, Hcc, gc, pinfo - K, pgrad, lam)
                dp[~use] = 0.0
            delta = np.zeros(c.size)
            delta[idx] = step * dc
            c_new = retract_calibration(c, n, delta)
            R_new, p_new = retract(R, p, step * dp)
            e_new, mask_new, _, _, hs_new = whitened_residuals(robot, t, Zs, R_new, p_new, c_new - shift, use, rates,
                                                               False, F)
            cost_new = _total_cost(e_new, mask_new, c_new, prior, idx, loss_k, K, shift)
            if cost_new <= cost * (1.0 + 1e-12) + 1e-300:
                accepted = True
                lam = max(lam / 10.0, 1e-12)
                break
            step *= 0.5
            lam *= 10.0
        if not accepted:
            stop = ("converged: no decrease of the cost along the Gauss-Newton step (at the minimum)" if method == "gn"
                    else "converged: no decrease of the cost within the smallest trust region (at the minimum)")
            break
        small_c = np.max(np.abs(step * dc) * np.sqrt(np.clip(np.diag(S), 0.0, None)), initial=0.0)
        # pose steps against each pose's conditional std (H_pp^-1, the same rule as the calibration's)
        pstd = np.sqrt(np.clip(np.diagonal(Hinv, axis1=1, axis2=2), 1e-300, None))
        small_p = np.max(np.where(use[:, None], np.abs(step * dp) / pstd, 0.0), initial=0.0)
        c, R, p, cost, hs = c_new, R_new, p_new, cost_new, hs_new
        if small_c < tol and small_p < POSE_TOL_FACTOR * tol:
            stop = (f"converged: calibration steps below {tol:g} of their std, pose steps below "
                    f"{POSE_TOL_FACTOR * tol:g} of theirs")
            break
    return c, R, p, cost, it, stop


def _damped_step(Hpp, Hpc, gp, Hcc, gc, extra, pgrad, lam):
    """Levenberg-Marquardt step (dc, dp) of the arrowhead normal equations with damping
    lam diag(H) on every pose block and on the calibration block (``extra``: prior information
    minus the errors-in-variables correction, added after the poses are eliminated)."""
    dpp = np.einsum("nii->ni", Hpp)
    Hd = Hpp.copy()
    Hd[:, np.arange(6), np.arange(6)] += lam * dpp
    Hinv = _pose_inverse(Hd)
    Hcc_d = Hcc + lam * np.diag(np.diag(Hcc))
    S, b, X = _reduce(Hinv, Hpc, gp, Hcc_d, gc)
    S = S + extra + lam * np.diag(np.clip(np.diag(extra), 0.0, None))
    return _back_substitute(S, b + pgrad, X)


def initial_poses(robot, t, Z, sensors, c0, halfwidth_s, loss_k):
    """Per-sample starting poses with the prior calibration ``c0`` (no time offsets).

    With lengths and the IMU: the IMU attitude with a least-squares position from the
    lengths, refined by this module's Gauss-Newton over the poses alone (no sequential
    dependency, so one bad sample cannot spoil the next). Otherwise batch DK (decimated warm
    starts). Returns (xyz_rpy (N, 6), ok (N,)).
    """
    n = robot.n_cables
    if "i" in sensors and "l" in sensors:
        try:
            from cablepose.solvers.guess import guess_from_imu_and_lengths
        except ImportError:  # older layout
            from cablepose.solvers.batch import guess_from_imu_and_lengths
        c_static = np.asarray(c0, dtype=float).copy()
        sl = group_slices(n)
        c_static[sl["imu_delay"]] = c_static[sl["swivel_delay"]] = 0.0
        Zc = apply_calibration(robot, t, Z, Calibration(n, c_static, np.ones_like(c_static),
                                                        np.zeros(c_static.size, bool), c_static, np.ones_like(c_static)))
        X0, ok = guess_from_imu_and_lengths(robot, Zc)
        ok = ok & np.isfinite(X0).all(axis=1)
        X0 = np.where(ok[:, None], X0, 0.0)
        R, p = rotation_from_rpy(X0[:, 3:]), X0[:, :3].copy()
        pr = default_prior(robot)
        # plain least squares here: quadratic convergence; the robust loss acts in the main solve
        _, R, p, _, _, _ = solve_calibration(robot, t, Z, R, p, c_static, ok, np.zeros(0, dtype=int), pr, halfwidth_s, None,
                                  6, 1e-3)
        X = np.column_stack([p, rpy_from_rotation(R)])
        return X, ok & np.isfinite(X).all(axis=1)
    from cablepose.solvers.batch import solve_batch
    from cablepose.solvers.termination import set_b

    cal = Calibration(n, np.asarray(c0, float), np.ones(3 * n + 5), np.zeros(3 * n + 5, bool), np.asarray(c0, float),
                      np.ones(3 * n + 5))
    traj = solve_batch(robot, apply_calibration(robot, t, Z, cal), set_b(robot, 3.0), sensors=sensors,
                       covariance=False)
    return traj.xyz_rpy, traj.ok


def calibrate(
    robot: Robot,
    t,
    measurements,
    *,
    sensors: str = "sli",
    groups=DEFAULT_GROUPS,
    prior: Calibration | None = None,
    initial_xyz_rpy=None,
    loss: str = "huber",
    huber_k: float = 3.0,
    rate_halfwidth_s: float = 0.08,
    max_iterations: int = 100,
    tol: float = 1e-3,
    limits: dict | None = None,
    initial_value=None,
    method: str = "gn",
) -> CalibrationResult:
    """Estimate the calibration of ``groups`` (see :mod:`cablepose.calibration.params`) and every
    sample's pose from a log: times ``t`` (N,), measurements (N, 2n+3) in channel order.

    ``prior``: prior values and std (default :func:`cablepose.calibration.params.default_prior`);
    the parameters outside ``groups`` stay at the prior value. ``initial_xyz_rpy`` (N, 6): pose
    guesses (default: batch DK on the prior-corrected log; samples that DK cannot solve, or
    with fewer than 7 measurements, are left out of the solve and get NaN poses).
    ``loss``: ``huber`` (default) or ``none``. ``limits``: observability limits (default
    :data:`~cablepose.calibration.params.OBSERVABILITY_LIMIT`). ``initial_value`` (P,): the
    starting point of the solve (default the prior value), e.g. a staged global estimate
    (:func:`cablepose.calibration.self_calibrate`); the prior stays the prior.

    A solve that stops at its iteration limit is not converged: nothing is reported
    ``estimated`` (every parameter at its prior, ``info["converged"]`` False).
    """
    n = robot.n_cables
    t = np.asarray(t, dtype=float)
    Z0 = np.array(measurements, dtype=float)
    if Z0.ndim != 2 or Z0.shape != (t.size, robot.n_channels):
        raise ValueError(f"measurements: expected shape ({t.size}, {robot.n_channels}) in channel order, got {Z0.shape}")
    if t.size < 2 or not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
        raise ValueError("t: need at least 2 finite, strictly increasing times")
    if loss not in ("huber", "none"):
        raise ValueError(f"loss: expected 'huber' or 'none', got {loss!r}")
    if not (huber_k > 0 and np.isfinite(huber_k)):
        raise ValueError(f"huber_k: must be a positive number, got {huber_k}")
    if not (rate_halfwidth_s > 0 and np.isfinite(rate_halfwidth_s)):
        raise ValueError(f"rate_halfwidth_s: must be a positive number, got {rate_halfwidth_s}")
    loss_k = huber_k if loss == "huber" else None
    limits = dict(OBSERVABILITY_LIMIT if limits is None else limits)
    Z = Z0.copy()
    Z[:, ~sensor_mask(robot, sensors)] = np.nan
    prior = default_prior(robot) if prior is None else prior
    if prior.n_cables != n:
        raise ValueError(f"prior: made for {prior.n_cables} cables, the robot has {n}")
    requested = groups_for_sensors(parse_groups(groups), sensors)
    grp = parameter_groups(n)
    asked = np.isin(grp, requested)
    # the parameters are solved as offsets from the prior value, from the prior value or a given start
    start = prior.prior_value.copy()
    if initial_value is not None:
        start = np.asarray(initial_value, dtype=float).copy()
        if start.shape != prior.prior_value.shape or not np.all(np.isfinite(start)):
            raise ValueError(f"initial_value: expected {prior.prior_value.size} finite numbers")
        start[~np.isin(parameter_groups(n), requested)] = prior.prior_value[~np.isin(parameter_groups(n), requested)]
    c = start.copy()

    if initial_xyz_rpy is None:
        X0, ok = initial_poses(robot, t, Z, sensors, prior.prior_value, rate_halfwidth_s, loss_k)
    else:
        X0 = np.asarray(initial_xyz_rpy, dtype=float)
        if X0.shape != (t.size, 6):
            raise ValueError(f"initial_xyz_rpy: expected ({t.size}, 6), got {X0.shape}")
        ok = np.isfinite(X0).all(axis=1)
    use = ok & (np.isfinite(Z).sum(axis=1) >= 7)
    if use.sum() < 2:
        raise ValueError(f"calibrate: only {int(use.sum())} samples could be solved with the prior calibration; "
                         "nothing to calibrate from")
    X0 = np.where(use[:, None], X0, 0.0)
    R, p = rotation_from_rpy(X0[:, 3:]), X0[:, :3].copy()
    R[~use], p[~use] = np.eye(3), np.array([0.0, 0.0, 0.5])

    # Rounds. (1) Solve the static parameters, the time offsets held at the prior (a start
    # where the poses, and so the stream rates, are right). (2) At that solution the joint
    # information of every requested parameter gives each time offset's rate-noise ratio and
    # its stencil ratio (std with the rate stencil at half width over the full width's); a
    # time offset whose rates are mostly noise (ratio above EIV_RATIO_LIMIT) is held at its
    # prior from then on (set H): its errors-in-variables correction is clamped, so a free
    # estimate of it would be biased and would bias the others. A time offset whose
    # information the stencil does not resolve (stencil ratio below STENCIL_RATIO_LIMIT; set
    # U) stays free, marginalized like any poorly determined parameter, and is reported
    # unobservable: its own estimate is not trusted, but holding it at its prior biased the
    # others more (issue 9, driven regime: the AHRS delay held at 0 against a true 10 ms put
    # the swivel delay's std at 1.58x the bound with mean z +0.68; marginalized, 1.02x and
    # +0.02 over 10 runs; on the pumped swing the mounting's rms z is 0.7-1.0 either way).
    # (3) Every other requested
    # parameter is solved jointly. A parameter that the data determine poorly is marginalized
    # (free, with its prior), never held at its prior value: holding it would bias the others
    # by their correlation times its prior error, and their std would have to carry that bias
    # (issue 9: on the quasi-static raster, holding the AHRS mounting at zero doubled the
    # offsets' std over the Cramer-Rao bound). Marginalized, the others' std is the bound's.
    # (4) At the joint solution the marginal std of every parameter decides: estimated where
    # std <= limit (and not in H or U); otherwise unobservable, returned at its prior value and std.
    # Where H is not empty the estimated parameters' covariance also carries the effect of
    # holding H at its prior (:func:`_held_covariance`).
    delay = np.isin(grp, ("imu_delay", "swivel_delay"))
    free = asked & ~delay
    held = asked & delay
    unresolved = np.zeros_like(asked)
    total_it, stop, cost, rounds = 0, "no parameter to estimate", 0.0, 0
    all_idx = np.flatnonzero(asked)
    limit = np.array([min(limits["ratio"] * prior.prior_std[j], limits[grp[j]]) for j in all_idx])
    cov_all = np.zeros((all_idx.size, all_idx.size))
    ratio = np.zeros(all_idx.size)
    stencil = np.ones(all_idx.size)
    S_all = b_all = None
    for rounds in range(1, int(delay.sum()) + 3):  # noqa: B007 - the count is returned
        idx = np.flatnonzero(free)
        c_fix = c.copy()
        c_fix[~free] = start[~free]
        c, R, p, cost, it, stop = solve_calibration(robot, t, Z, R, p, c_fix, use, idx, prior, rate_halfwidth_s, loss_k,
                                         max_iterations, tol, method)
        total_it += it
        if not all_idx.size:
            break
        S_all, b_all, ratio = _information(robot, t, Z, R, p, c, use, rate_halfwidth_s, all_idx, prior, loss_k)
        stencil = _stencil_ratio(robot, t, Z, R, p, c, use, rate_halfwidth_s, all_idx, prior, loss_k, S_all)
        noisy_rates = np.zeros(c.size, dtype=bool)
        noisy_rates[all_idx] = delay[all_idx] & ~(ratio <= EIV_RATIO_LIMIT)
        unresolved_now = np.zeros(c.size, dtype=bool)
        unresolved_now[all_idx] = delay[all_idx] & ~(stencil >= STENCIL_RATIO_LIMIT)
        unresolved = unresolved | (asked & unresolved_now)  # U only grows
        if rounds == 1:
            held = asked & noisy_rates
        else:
            held = held | (asked & noisy_rates)  # H only grows: the rounds end
        new_free = asked & ~held
        if np.array_equal(new_free, free):  # the last solve had exactly this free set
            break
        free = new_free
    estimated = np.zeros_like(asked)
    if all_idx.size:
        cov_joint = _safe_inverse(S_all)
        fr = free[all_idx]
        if fr.all():
            cov_all = cov_joint
        else:
            u_hat = c[all_idx] - cov_joint @ b_all
            cov_all = _held_covariance(S_all, fr, prior.prior_std[all_idx], u_hat - prior.prior_value[all_idx],
                                       cov_joint)
        var = np.diag(cov_all)
        std = np.where(var > 0, np.sqrt(np.abs(var)), np.inf)
        converged = not stop.startswith("iteration limit")
        estimated[all_idx] = fr & (std <= limit) & ~unresolved[all_idx] & converged
        # the returned value of an unobservable parameter is its prior, which the data did not
        # move: prior variance, no correlation with the estimated ones
        U = ~estimated[all_idx]
        cov_all = cov_all.copy()
        cov_all[U, :] = 0.0
        cov_all[:, U] = 0.0
        cov_all[U, U] = prior.prior_std[all_idx[U]] ** 2
    else:
        std = np.zeros(0)
    value = prior.prior_value.copy()
    value[estimated] = c[estimated]
    std_out = prior.prior_std.copy()
    cov_full = np.zeros((c.size, c.size))
    if all_idx.size:
        keep = estimated[all_idx]
        cov_full[np.ix_(all_idx, all_idx)] = cov_all
        std_out[all_idx[keep]] = np.sqrt(np.clip(np.diag(cov_all), 0.0, None))[keep]
    names = parameter_names(n)
    X = np.full((t.size, 6), np.nan)
    X[use, :3] = p[use]
    X[use, 3:] = rpy_from_rotation(R[use])
    info = {"groups": list(requested), "sensors": sensors, "samples_used": int(use.sum()),
            "samples_total": int(t.size), "iterations": int(total_it), "stop_reason": stop, "rounds": int(rounds),
            "converged": not stop.startswith("iteration limit"),
            "loss": loss if loss_k is None else f"huber(k={huber_k:g})", "rate_halfwidth_s": rate_halfwidth_s,
            "observability_limit": {k: float(v) for k, v in limits.items()}, "source": "calibrate",
            "rate_noise_ratio": {grp[j]: float(r) for j, r in zip(all_idx, ratio) if grp[j].endswith("_delay")},
            "rate_noise_ratio_limit": EIV_RATIO_LIMIT,
            # marginal std with the rate stencil at half width over the full width's: below the
            # limit the information is rate noise or motion faster than the stencil resolves
            "rate_stencil_ratio": {grp[j]: float(r) for j, r in zip(all_idx, stencil) if grp[j].endswith("_delay")},
            "rate_stencil_ratio_limit": STENCIL_RATIO_LIMIT,
            # every requested parameter's marginal std at the joint solution (SI), beside the
            # limit it was compared with: how far an unobservable one is from being estimated
            "marginal_std": {names[j]: float(s_) for j, s_ in zip(all_idx, std)},
            "limit": {names[j]: float(lim) for j, lim in zip(all_idx, limit)},
            "held_at_prior": [names[j] for j in np.flatnonzero(held)],
            # time offsets the stencil does not resolve: solved free (marginalized), reported unobservable
            "stencil_unresolved": [names[j] for j in np.flatnonzero(unresolved & ~held)]}
    cal = Calibration(n, value, std_out, estimated, prior.prior_value.copy(), prior.prior_std.copy(), info)
    solved = prior.prior_value.copy()
    solved[asked] = c[asked]
    return CalibrationResult(cal, X, use, cov_full, total_it, stop, cost, rounds, solved)


def _held_covariance(S: np.ndarray, est: np.ndarray, prior_std: np.ndarray, u_err: np.ndarray,
                     cov_joint: np.ndarray) -> np.ndarray:
    """Covariance of the estimated parameters E when the others, U, are held at their prior.

    S: information of every requested parameter (poses eliminated, priors included). The
    estimate of E errs by its noise (S_EE^-1) and by G (u_true - u0), G = S_EE^-1 S_EU; the
    data's estimate of u_true - u0 is ``u_err`` (the joint estimate minus the prior) with
    covariance ``cov_joint``[U, U], so cov_E = S_EE^-1 + G (u_err u_err^T + cov_U) G^T.
    Entries of U get their prior variance; cross terms are zero.
    """
    out = np.zeros_like(S)
    E, U = np.flatnonzero(est), np.flatnonzero(~est)
    out[U, U] = prior_std[U] ** 2
    if E.size == 0:
        return out
    See = _safe_inverse(S[np.ix_(E, E)])
    if U.size:
        G = See @ S[np.ix_(E, U)]
        M = np.outer(u_err[U], u_err[U]) + cov_joint[np.ix_(U, U)]
        See = See + G @ M @ G.T
    out[np.ix_(E, E)] = See
    return out


def _safe_inverse(S: np.ndarray) -> np.ndarray:
    if S.size == 0:
        return S
    try:
        L = np.linalg.cholesky(S)
    except np.linalg.LinAlgError:
        return np.linalg.pinv(S)
    Li = np.linalg.inv(L)
    return Li.T @ Li


def bound_output(cov: np.ndarray, idx: np.ndarray, n: int, return_covariance: bool):
    """A bound's covariance ``cov`` of the active parameters ``idx`` as the calibration vector's
    std (3n+5,) (NaN where not active), and with ``return_covariance`` also the full (3n+5, 3n+5)
    covariance (zeros outside the active block)."""
    out = np.full(3 * n + 5, np.nan)
    out[idx] = np.sqrt(np.diag(cov))
    if not return_covariance:
        return out
    full = np.zeros((3 * n + 5, 3 * n + 5))
    full[np.ix_(idx, idx)] = 0.5 * (cov + cov.T)
    return out, full


def noise_free_readings(robot: Robot, t, X, calibration_value, sensors: str):
    """The readings of ``sensors`` that poses X (N, 6; NaN rows unused) give under the calibrated
    model (no noise; the other channels NaN), for information and bound computations. Returns
    (use (N,), R (N, 3, 3), p (N, 3), Z (N, 2n+3))."""
    X = np.asarray(X, dtype=float)
    use = np.isfinite(X).all(axis=1)
    Xs = np.where(use[:, None], X, 0.0)
    R, p = rotation_from_rpy(Xs[:, 3:]), Xs[:, :3]
    h = calibrated_model(robot, R, p, calibration_value, None, jacobians=False)[0]
    Z = np.where(sensor_mask(robot, sensors)[None, :], h, np.nan)
    return use, R, p, Z


def calibration_crb(robot: Robot, t, truth_xyz_rpy, calibration_value, *, sensors: str = "sli",
                    groups=DEFAULT_GROUPS, prior: Calibration | None = None,
                    rate_halfwidth_s: float = 0.08, return_covariance: bool = False):
    """Cramer-Rao bound (std, full vector; NaN outside the requested groups) of the calibration
    with free per-sample poses: sqrt(diag(S^-1)) at the true poses and calibration, the robot
    file's channel std and the prior, Gaussian noise (no robust weights). Rates are taken
    from the true poses with the estimator's stencil.

    ``return_covariance``: also return the bound's covariance S^-1 (P, P) in the solver's
    tangent (:func:`~cablepose.calibration.model.retract_calibration`), zero outside the
    requested groups: ``(std, covariance)``."""
    n = robot.n_cables
    t = np.asarray(t, dtype=float)
    X = np.asarray(truth_xyz_rpy, dtype=float)
    prior = default_prior(robot) if prior is None else prior
    requested = groups_for_sensors(parse_groups(groups), sensors)
    idx = np.flatnonzero(np.isin(parameter_groups(n), requested))
    # residual values do not enter the information; only the masks and Jacobians do
    use, R, p, Z = noise_free_readings(robot, t, X, calibration_value, sensors)
    S = _information(robot, t, Z, R, p, np.asarray(calibration_value, float), use, rate_halfwidth_s, idx,
                     prior, None, eiv=False)[0]
    cov = _safe_inverse(S)
    return bound_output(cov, idx, n, return_covariance)
