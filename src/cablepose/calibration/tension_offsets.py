"""Load-cell offsets from quasi-static rows: the wrench balance pins them (issue 21, item 3).

Two estimators. :func:`calibrate_tension_offsets` is the ``tensions`` group of the
self-calibration (``--calib-groups ...,tensions``, ``cablepose calibrate --groups ...,tensions``):
it works at per-sample poses solved from the log's own readings, with their error counted
(its docstring). :func:`estimate_tension_offsets`, below, is the earlier standalone estimator for
poses known better than the balance's noise (motion capture); it refuses noisy poses.

With the readings y_k = tau_k + o (``[tensions]`` convention: reading = tension + offset, the
stream's delay and filter compensated by :func:`cablepose.models.tension_balance.tension_stream`
with no declared offsets), the balance of SPEC section 6 at a known pose is linear in o:

    W_k (y_k - o) + w_g,k = e_k,   e_k ~ N(0, Sigma_k)   (the tension rows' covariance)

The platform's mass and centre of mass are not exact: a mass error dm adds dm [g; (R r_G) x g]
and a centre-of-mass error dc adds m (R dc) x g, the same in every row. They are solved with
the offsets as nuisance unknowns (4 more: dm and dc), so that a constant model bias is not read
as offsets; the std of o is that of the joint linear least squares, (A^T A)^-1 on the
whitened rows, scaled by the reduced chi-square when it is above 1.

Held out: the rows are split into alternating blocks of ``block_s`` seconds; the offsets fitted
on one fold must lower the whitened balance of the other fold (mean chi-square per row, both
ways) by ``HELDOUT_GAIN`` (5%) and one offset must be beyond 3 std, else they are refused
(``accepted`` False, the reason in ``note``). Measured on 537 equilibria of the eq. 18 path
(0.5 N readings, poses off by 3 mm / 0.3 deg, the estimator's mass +2% and centre of mass 5 mm
off, 3 seeds): offsets of 1.5-3 N recovered within 0.35 N (within 3 std; the held-out chi-square
per row 9.8-10.2 -> 6.1-6.6, accepted) and the mass and centre-of-mass errors found as the
nuisance corrections (-0.28 kg, -3 / -4 mm); with no offsets the held-out figure does not move
(6.08 -> 6.08) and they are refused. With the poses of per-sample DK (sli) on the simulator's
`realistic` quasi-static and driven logs (their tilt is off by about 1 deg per row) the
chi-square per row is 85-111: the offsets would absorb the tilt error (8.9 N found for 3 N), so
they are refused (``CONSISTENT_CHI2``). It needs poses better than the readings' own (motion
capture; :func:`calibrate_tension_offsets` counts their error instead). Use quasi-static rows
(a platform at rest or slow: the balance has no inertial term) and poses known better than the
tension balance's own noise (below).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from cablepose.models.robot import Robot
from cablepose.models.rotations import rotation_from_rpy
from cablepose.models.statics import GRAVITY_MPS2
from cablepose.models.tension_balance import tension_balance, tension_sigmas_model, tension_std, tension_stream

__all__ = ["TensionOffsets", "estimate_tension_offsets", "HELDOUT_GAIN", "CONSISTENT_CHI2", "TensionCalibration",
           "calibrate_tension_offsets", "robot_with_calibrated_tensions", "TENSION_PRIOR_STD_N", "MIN_GAIN_T", "PRIOR_SIGNIFICANCE"]

#: the held-out chi-square per row must fall by this share, and one offset be beyond 3 std
HELDOUT_GAIN = 0.05
#: ... and stay at most this (6 rows: 6 when the balance's noise is right), else the poses or
#: the mass model do not fit the balance and the offsets would absorb it
CONSISTENT_CHI2 = 12.0


@dataclass(frozen=True)
class TensionOffsets:
    """Estimated load-cell offsets (n,) N and their std, the nuisance mass (kg) and centre-of-mass
    (3,) m corrections, the held-out chi-square per row without / with the offsets (the two folds
    averaged), the rows used, and whether the held-out test accepts them."""

    offsets_n: np.ndarray
    std_n: np.ndarray
    mass_correction_kg: float
    com_correction_m: np.ndarray
    heldout_chi2: tuple[float, float]
    rows: int
    accepted: bool
    note: str


def _system(robot: Robot, R, p, Y, s):
    """Whitened rows of the linear problem in [o (n), dm, dc (3)]: A (K*6, n+4), b (K*6,)."""
    n = robot.n_cables
    tb = tension_balance(robot, R, p, Y, s, jacobians=False)
    ok = tb.valid
    Wh = tb.whitening[ok]
    e = tb.wrench[ok]  # W y + w_g at the model's mass
    # W from the balance's linearity in tau: W e_i = balance(tau = e_i) - balance(0)
    zero = tension_balance(robot, R[ok], p[ok], np.zeros((int(ok.sum()), n)), s, jacobians=False,
                           whitening=Wh).wrench
    W = np.stack([tension_balance(robot, R[ok], p[ok], np.eye(n)[i][None].repeat(int(ok.sum()), 0), s,
                                  jacobians=False, whitening=Wh).wrench - zero for i in range(n)], axis=2)
    g = GRAVITY_MPS2
    rG = R[ok] @ robot.center_of_mass_m
    u = np.concatenate([np.broadcast_to(g, rG.shape), np.cross(rG, g)], axis=1)  # d/dm
    # d/dc (body-frame CoM shift): moment m (R dc) x g = -m [g]x R dc
    gx = np.array([[0.0, -g[2], g[1]], [g[2], 0.0, -g[0]], [-g[1], g[0], 0.0]])
    dC = np.zeros((int(ok.sum()), 6, 3))
    dC[:, 3:] = -robot.mass_kg * gx @ R[ok]
    # e(o, dm, dc) = e - W o + u dm + dC dc = 0  ->  [W, -u, -dC] x = e
    M = np.concatenate([W, -u[:, :, None], -dC], axis=2)
    A = np.einsum("krs,ksj->krj", Wh, M).reshape(-1, n + 4)
    b = np.einsum("krs,ks->kr", Wh, e).reshape(-1)
    return A, b, ok


def _chi2(A, b, x):
    r = A @ x - b
    return float(r @ r) / max(1, b.size // 6)


def estimate_tension_offsets(robot: Robot, t, tensions_raw_n, xyz_rpy, block_s: float = 20.0) -> TensionOffsets:
    """Load-cell offsets (module docstring) from the raw readings ``tensions_raw_n`` (N, n) at
    the row times ``t`` and the rows' poses ``xyz_rpy`` (N, 6; NaN rows skipped)."""
    t = np.asarray(t, dtype=float)
    X = np.asarray(xyz_rpy, dtype=float)
    n = robot.n_cables
    bare = dataclasses.replace(robot, tension_offsets_n=None)
    Y, s = tension_stream(bare, t, np.asarray(tensions_raw_n, dtype=float))
    keep = np.isfinite(X).all(axis=1) & np.isfinite(Y).all(axis=1)
    nan = np.full(n, np.nan)
    if keep.sum() < 4:
        return TensionOffsets(nan, nan, np.nan, np.full(3, np.nan), (np.nan, np.nan), int(keep.sum()), False,
                              "fewer than 4 rows with a pose and every tension")
    R, p = rotation_from_rpy(X[keep, 3:]), X[keep, :3]
    A, b, ok = _system(bare, R, p, Y[keep], s if s is not None else tension_std(robot))
    tk = t[keep][ok]
    x, *_ = np.linalg.lstsq(A, b, rcond=None)
    dof = max(1, b.size - A.shape[1])
    red = float(((A @ x - b) ** 2).sum()) / dof
    cov = np.linalg.pinv(A.T @ A) * max(1.0, red)
    std = np.sqrt(np.diag(cov))[:n]
    fold = (np.floor((tk - tk[0]) / block_s).astype(int) % 2).repeat(6)
    chi = []
    for f in (0, 1):
        tr, te = fold == f, fold != f
        if tr.sum() < A.shape[1] * 2 or not te.any():
            continue
        xf, *_ = np.linalg.lstsq(A[tr], b[tr], rcond=None)
        x0, *_ = np.linalg.lstsq(A[tr][:, n:], b[tr], rcond=None)  # the nuisance part alone
        chi.append((_chi2(A[te][:, n:], b[te], x0), _chi2(A[te], b[te], xf)))
    if not chi:
        return TensionOffsets(x[:n], std, float(x[n]), x[n + 1:], (np.nan, np.nan), int(ok.sum()), False,
                              f"too few rows for two folds of {block_s:g} s")
    c0, c1 = (float(np.mean([c[0] for c in chi])), float(np.mean([c[1] for c in chi])))
    gain = c1 < (1.0 - HELDOUT_GAIN) * c0
    big = bool(np.any(np.abs(x[:n]) > 3.0 * std))
    consistent = c1 <= CONSISTENT_CHI2
    accepted = gain and big and consistent
    why = ("" if accepted else
           f"; refused (the balance at these poses is not consistent: chi-square per row {c1:.3g} > "
           f"{CONSISTENT_CHI2:g}, the poses or the mass model are off)" if not consistent else
           f"; refused (held-out gain below {HELDOUT_GAIN:.0%})" if not gain else "; refused (no offset beyond 3 std)")
    note = f"held out: chi-square per row {c0:.3g} -> {c1:.3g} with the offsets" + why
    return TensionOffsets(x[:n], std, float(x[n]), x[n + 1:], (c0, c1), int(ok.sum()), accepted, note)



# ----------------------------------------------------------------------------- the calibration group
#: Prior std (N) of a load-cell offset the robot file does not declare (only the chi-square
#: against the prior uses it: the estimate is not regularized towards the prior)
TENSION_PRIOR_STD_N = 10.0
#: the ``tensions`` group's significance rules: the self-calibration's (``selfcal.MIN_GAIN_T``,
#: ``selfcal.PRIOR_SIGNIFICANCE``)
MIN_GAIN_T = 2.5
PRIOR_SIGNIFICANCE = 0.01
#: the pose smoothing / derivative window (s) of the inertial wrench, and the row stride (s) the
#: balance is sampled at (about the correlation time of the smoothed poses and of the
#: load-cell filter's compensation, so that the rows count as independent)
POSE_WINDOW_S = 0.2
ROW_STRIDE_S = 0.05
#: rows farther apart than this (s) are quasi-static samples: no smoothing, no inertial wrench
QUASI_STATIC_SPACING_S = 0.05
#: the inertial wrench of the poses' local fit is removed and counted, at its own size, in the
#: row's noise (its model error: the fit of per-sample poses at 100 Hz misses the fast part of
#: the motion, the cables are elastic); and only rows whose inertial force is at most this share
#: of the weight are used. Measured on 20 s realistic logs: with every row, the swing's offsets
#: came out 5-10 N high against the mass (the mass nuisance 6-9 of its std off) even at the
#: true poses, and the driven log's 4-5 std off with per-sample DK poses: a confident wrong
#: answer. The swing then has too few such rows and is refused; quasi-static rows (the raster,
#: the driven log's stops) calibrate.
INERTIAL_MODEL_ERROR = 1.0
QUASI_STATIC_SHARE = 0.05
_NUISANCE = 10  # mass (1), centre of mass (3), a constant attitude (3) and position (3) bias


@dataclass(frozen=True, eq=False)
class TensionCalibration:
    """The ``tensions`` calibration group of a log (:func:`calibrate_tension_offsets`).

    ``offsets_n`` (n,) the estimate (reading = tension + offset), ``std_n`` its std (the
    least-squares std at the fitted noise level, with half the two folds' disagreement in
    quadrature, at least one reading's std), ``prior_n`` / ``prior_std_n`` the prior, ``applied`` whether every rule passed
    and ``reason`` the one-line why; ``heldout_gain`` (whitened cost units, both folds) and its
    ``heldout_t`` over the held-out blocks, ``prior_chi2`` / ``prior_chi2_needed``, the pose
    noise scale ``pose_noise_scale`` (kappa), ``rows`` used, ``fold_values`` (A, B), and the
    nuisance corrections ``nuisance`` (dict)."""

    offsets_n: np.ndarray
    std_n: np.ndarray
    prior_n: np.ndarray
    prior_std_n: np.ndarray
    applied: bool
    reason: str
    heldout_gain: float = float("nan")
    heldout_gain_folds: tuple = (float("nan"), float("nan"))
    heldout_t: float = float("nan")
    prior_chi2: float = float("nan")
    prior_chi2_needed: float = float("nan")
    pose_noise_scale: float = float("nan")
    rows: int = 0
    fold_values: tuple = ()
    nuisance: dict = dataclasses.field(default_factory=dict)

    def value(self) -> np.ndarray:
        """The offsets to use: the estimate when applied, else the prior."""
        return np.asarray(self.offsets_n if self.applied else self.prior_n, dtype=float)

    def line(self) -> str:
        gain = "" if not np.isfinite(self.heldout_gain) else f"held-out gain {self.heldout_gain:+.4g}; "
        return f"  {'tensions':13s} {'applied' if self.applied else 'NOT applied'}: {gain}{self.reason}"


def _local_fit(x: np.ndarray, half: int, dt: float):
    """Value, first and second derivative (N, k) of a least-squares quadratic over +-``half``
    rows, and the sum of squares of the value's and the second derivative's coefficients."""
    k = np.arange(-half, half + 1, dtype=float)
    P = np.linalg.pinv(np.stack([np.ones_like(k), k, k * k], axis=1))
    c0, c1, c2 = P[0][::-1], P[1][::-1] / dt, 2.0 * P[2][::-1] / dt ** 2
    pad = np.pad(x, ((half, half), (0, 0)), mode="edge")

    def conv(c):
        return np.stack([np.convolve(pad[:, j], c, mode="valid") for j in range(x.shape[1])], axis=1)

    return conv(c0), conv(c1), conv(c2), float(c0 @ c0), float(c2 @ c2)


def _rpy_rate_matrix(rpy: np.ndarray) -> np.ndarray:
    """(N, 3, 3) E with omega_world = E d(rpy)/dt for R = Rz(yaw) Ry(pitch) Rx(roll)."""
    p, y = rpy[:, 1], rpy[:, 2]
    E = np.zeros((rpy.shape[0], 3, 3))
    E[:, 0, 0], E[:, 0, 1] = np.cos(y) * np.cos(p), -np.sin(y)
    E[:, 1, 0], E[:, 1, 1] = np.sin(y) * np.cos(p), np.cos(y)
    E[:, 2, 0], E[:, 2, 2] = -np.sin(p), 1.0
    return E


def _pose_information_cov(robot: Robot, R, p, Z, smooth_gain: float) -> np.ndarray:
    """(N, 6, 6) the pose covariance (tangent [omega, v]) that the readings ``Z`` (NaN: not
    used) give each row with the declared white std, times ``smooth_gain`` (the local fit's
    share of the white noise it keeps)."""
    from cablepose.models.measurements import predict

    pr = predict(robot, R, p, jacobians=True)
    std = np.asarray(robot.channel_std, dtype=float)
    use = np.isfinite(Z) & pr.valid
    w = np.where(use, 1.0 / std ** 2, 0.0)
    J = np.nan_to_num(pr.J)
    info = np.einsum("nci,nc,ncj->nij", J, w, J)
    info += np.eye(6) * 1e-9 * np.trace(info, axis1=1, axis2=2)[:, None, None] + np.eye(6) * 1e-12
    return np.linalg.inv(info) * smooth_gain


def _balance_rows(robot: Robot, t, Y, s, X, Z):
    """Per row of the (smoothed) poses: the unwhitened balance e (K, 6) with the inertial
    wrench removed, its columns in [offsets (n), nuisance (_NUISANCE)] (K, 6, n + 10), the
    covariance parts (tension + model (K, 6, 6), pose + inertial (K, 6, 6)), and the rows kept."""
    n = robot.n_cables
    N = t.size
    ok = np.isfinite(X).all(axis=1) & np.isfinite(Y).all(axis=1)
    dt = float(np.median(np.diff(t))) if N > 1 else 1.0
    Xs = np.array(X, dtype=float)
    m = robot.mass_kg
    g = GRAVITY_MPS2
    moving = dt <= QUASI_STATIC_SPACING_S and N >= 5
    aP = np.zeros((N, 3))
    w_w = np.zeros((N, 3))
    al_w = np.zeros((N, 3))
    gain0, gain2 = 1.0, 0.0
    if moving:
        fin = np.isfinite(X).all(axis=1)
        for j in range(6):
            Xs[:, j] = np.interp(t, t[fin], X[fin, j])
        Xs[:, 3:] = np.unwrap(Xs[:, 3:], axis=0)
        half = max(2, int(round(0.5 * POSE_WINDOW_S / dt)))
        half = min(half, (N - 1) // 2)
        pos, _, aP, gain0, gain2 = _local_fit(Xs[:, :3], half, dt)
        ang, dang, _, _, _ = _local_fit(Xs[:, 3:], half, dt)
        Xs = np.concatenate([pos, ang], axis=1)
        w_w = np.einsum("nij,nj->ni", _rpy_rate_matrix(ang), dang)
        _, al_w, _, _, _ = _local_fit(w_w, half, dt)
    R = rotation_from_rpy(Xs[:, 3:])
    p = Xs[:, :3]
    # every row with a pose and tensions; thinned to independent rows
    stride = max(1, int(round(ROW_STRIDE_S / dt))) if moving else 1
    keep = np.zeros(N, bool)
    keep[::stride] = True
    keep &= ok
    idx = np.flatnonzero(keep)
    R, p, Yk = R[idx], p[idx], Y[idx]
    K = idx.size
    eye = np.broadcast_to(np.eye(6), (K, 6, 6))
    tb = tension_balance(robot, R, p, Yk, s, jacobians=True, whitening=eye)
    good = tb.valid
    zero = tension_balance(robot, R, p, np.zeros((K, n)), s, jacobians=False, whitening=eye).wrench
    Wm = np.stack([tension_balance(robot, R, p, np.eye(n)[i][None].repeat(K, 0), s, jacobians=False,
                                   whitening=eye).wrench - zero for i in range(n)], axis=2)  # (K, 6, n)
    rG = R @ robot.center_of_mass_m
    a_G = aP[idx] + np.cross(al_w[idx], rG) + np.cross(w_w[idx], np.cross(w_w[idx], rG))
    wb = np.einsum("kji,kj->ki", R, w_w[idx])
    ab = np.einsum("kji,kj->ki", R, al_w[idx])
    I = robot.inertia_kg_m2
    tq = np.einsum("kij,kj->ki", R, ab @ I.T + np.cross(wb, wb @ I.T))
    F = m * a_G
    inertial = np.concatenate([F, np.cross(rG, F) + tq], axis=1)
    e = tb.wrench - inertial
    # the columns: e(o, dm, dc, dphi, dp) = e0 - W o + u dm + C dc + J_phi dphi + J_p dp (= 0 at the truth)
    ga = g[None] - a_G
    u = np.concatenate([ga, np.cross(rG, ga)], axis=1)
    C = np.zeros((K, 6, 3))
    gx = np.zeros((K, 3, 3))
    gx[:, 0, 1], gx[:, 0, 2], gx[:, 1, 2] = -ga[:, 2], ga[:, 1], -ga[:, 0]
    gx = gx - gx.transpose(0, 2, 1)
    C[:, 3:] = -m * gx @ R  # m (R dc) x (g - a_G) = -m [g - a_G]x R dc
    Jt = np.nan_to_num(tb.jacobian)  # d e / d [omega, v] (body)
    Rt = R.transpose(0, 2, 1)
    Jphi = Jt[:, :, :3] @ Rt  # a world rotation dphi is the body rotation R^T dphi
    Jp = Jt[:, :, 3:] @ Rt
    M = np.concatenate([-Wm, u[:, :, None], C, Jphi, Jp], axis=2)  # e + M x = 0 at the truth
    # covariances: the tension readings and the model (tension_balance's own), the poses
    # (each row's information from its readings, through the balance's pose Jacobian) and the
    # inertial wrench's noise (the local fit's second derivative of the same pose noise)
    # the mass and centre-of-mass std are nuisance unknowns with priors (:func:`_nuisance_prior`), not
    # row noise: the same error in every row
    exact = dataclasses.replace(robot, mass_std_kg=0.0, center_of_mass_std_m=0.0)
    S_tm = (np.einsum("nri,ni,nsi->nrs", np.nan_to_num(Wm), np.broadcast_to(s * s, (K, n)), np.nan_to_num(Wm))
            + tension_sigmas_model(exact, R))
    P = _pose_information_cov(robot, R, p, Z[idx], gain0)
    S_pose = np.einsum("kri,kij,ksj->krs", Jt, P, Jt)
    if moving:
        Pa = P * (gain2 / max(gain0, 1e-300))  # the second derivative's share of the pose noise
        va = np.trace(Pa[:, 3:, 3:], axis1=1, axis2=2) / 3.0
        val = np.trace(Pa[:, :3, :3], axis1=1, axis2=2) / 3.0
        Imax = float(np.max(np.linalg.eigvalsh(I)))
        S_pose[:, [0, 1, 2], [0, 1, 2]] += (m * m * va)[:, None]
        S_pose[:, [3, 4, 5], [3, 4, 5]] += (m * m * va * float(rG[0] @ rG[0]) + Imax ** 2 * val)[:, None]
        # the inertial wrench's model error: a share of its size (the local fit of the poses
        # misses the fast part of the motion; the simulator's cables are elastic and damped)
        fI = (INERTIAL_MODEL_ERROR * np.linalg.norm(inertial[:, :3], axis=1)) ** 2
        mI = (INERTIAL_MODEL_ERROR * np.linalg.norm(inertial[:, 3:], axis=1)) ** 2
        S_tm[:, [0, 1, 2], [0, 1, 2]] += fI[:, None]
        S_tm[:, [3, 4, 5], [3, 4, 5]] += mI[:, None]
        slow = np.linalg.norm(inertial[:, :3], axis=1) <= QUASI_STATIC_SHARE * m * float(np.linalg.norm(g))
        good = good & slow
    fin = good & np.isfinite(e).all(axis=1) & np.isfinite(M).all(axis=(1, 2)) & np.isfinite(S_pose).all(axis=(1, 2))
    return e[fin], M[fin], S_tm[fin], S_pose[fin], idx[fin]


#: prior std of the poses' constant bias: attitude (rad) and position (m)
POSE_BIAS_PRIOR = (np.deg2rad(1.0), 0.005)


def _nuisance_prior(robot: Robot) -> np.ndarray:
    """(_NUISANCE,) the prior std of the nuisance unknowns: the robot file's mass and
    centre-of-mass std, and :data:`POSE_BIAS_PRIOR` (a value of 0 is held at 1e-9 of it)."""
    m = max(float(robot.mass_std_kg), 1e-9 * robot.mass_kg)
    c = max(float(robot.center_of_mass_std_m), 1e-9)
    return np.r_[m, c, c, c, np.full(3, POSE_BIAS_PRIOR[0]), np.full(3, POSE_BIAS_PRIOR[1])]


def _whiten(e, M, S):
    L = np.linalg.cholesky(S)
    Li = np.linalg.inv(L)
    return np.einsum("krs,ks->kr", Li, e), np.einsum("krs,ksj->krj", Li, M)


def _fit(b, A, prior_rows, cols=None):
    """Least squares of A x = -b over the rows (K, 6) / (K, 6, p) and the nuisance priors
    ``prior_rows`` (p,) (1/std; 0 where none); ``cols``: the free columns."""
    Af = np.concatenate([A.reshape(-1, A.shape[2]), np.diag(prior_rows)], axis=0)
    bf = np.concatenate([-b.reshape(-1), np.zeros(prior_rows.size)])
    if cols is not None:
        Af = Af[:, cols]
    x, *_ = np.linalg.lstsq(Af, bf, rcond=None)
    return x


def _row_chi2(b, A, x, cols=None):
    Af = A if cols is None else A[:, :, cols]
    r = b + np.einsum("krj,j->kr", Af, x)
    return (r * r).sum(axis=1)


def calibrate_tension_offsets(robot: Robot, t, tensions_raw_n, xyz_rpy, measurements, *, block_s=None,
                              prior_n=None, prior_std_n=None) -> TensionCalibration:
    """The ``tensions`` calibration group (issue 21): load-cell offsets from the wrench balance
    at the poses ``xyz_rpy`` (N, 6; e.g. per-sample DK on the calibrated readings; NaN rows
    skipped) of a log with the raw load-cell readings ``tensions_raw_n`` (N, n) and the
    calibrated readings ``measurements`` (N, 2n+3; NaN where a channel is not used).

    Why the standalone estimator refuses on real poses: the balance pins the tilt far better
    than per-sample DK does (0.2 deg of DK tilt error is a chi-square per row of 70-110), so
    the poses' error is counted in each row's noise here (its covariance from the row's own
    readings at their declared std, through the balance's pose Jacobian), scaled by one factor
    kappa >= 1 fitted so that the mean chi-square per row is the 6 rows' (the readings' model
    error: elastic cables, stiction). A constant attitude and position bias of the poses (an
    AHRS bias, a mounting left uncalibrated) and the mass and centre-of-mass errors are solved
    as nuisance unknowns with the offsets. On a moving platform the Newton-Euler wrench of the
    poses' local quadratic fit (``POSE_WINDOW_S``) is removed and its noise counted.

    The rules are the self-calibration's: the offsets of one fold (interleaved time blocks of
    ``block_s``, default the log's duration / 16) must lower the whitened cost of the other
    fold in both folds, by more than n in total, with t >= :data:`MIN_GAIN_T` over the held-out
    blocks, the folds must agree within 3 std, and the estimate must differ from the prior
    (``prior_n``: the robot file's ``[tensions] offsets_n``, else 0; ``prior_std_n``: default
    :data:`TENSION_PRIOR_STD_N`) beyond its std (chi-square, p = :data:`PRIOR_SIGNIFICANCE`)."""
    from scipy.special import chdtri

    n = robot.n_cables
    t = np.asarray(t, dtype=float)
    prior = (np.zeros(n) if robot.tension_offsets_n is None else np.asarray(robot.tension_offsets_n, float)) \
        if prior_n is None else np.asarray(prior_n, dtype=float)
    pstd = np.full(n, TENSION_PRIOR_STD_N) if prior_std_n is None else np.broadcast_to(
        np.asarray(prior_std_n, dtype=float), (n,)).copy()
    nan = np.full(n, np.nan)

    def refuse(reason, **kw):
        return TensionCalibration(kw.pop("x", nan), kw.pop("std", nan), prior, pstd, False, reason, **kw)

    if tensions_raw_n is None:
        return refuse("the log has no measured tensions (tau1..n)")
    bare = dataclasses.replace(robot, tension_offsets_n=None)
    Y, s = tension_stream(bare, t, np.asarray(tensions_raw_n, dtype=float))
    if s is None:
        s = tension_std(robot)
    Z = np.asarray(measurements, dtype=float)
    e, M, S_tm, S_pose, rows = _balance_rows(bare, t, Y, s, np.asarray(xyz_rpy, dtype=float), Z)
    K = rows.size
    P = n + _NUISANCE
    if K < 3 * P:
        return refuse(f"too few quasi-static rows with a pose and every tension ({K}, needs {3 * P}; a row's "
                      f"inertial force must be at most {QUASI_STATIC_SHARE:.0%} of the weight)", rows=K)
    pri = np.r_[np.zeros(n), 1.0 / _nuisance_prior(robot)]
    # kappa: the pose-noise scale at which the fitted mean chi-square per row is 6 (bisection in log kappa)
    def chi2_at(kap):
        b, A = _whiten(e, M, S_tm + kap * S_pose)
        x = _fit(b, A, pri)
        return float(_row_chi2(b, A, x).mean()) * (6 * K) / max(6 * K - P, 1), b, A, x

    lo, hi = 0.0, 6.0
    c, b, A, x = chi2_at(1.0)
    kappa = 1.0
    if c > 6.0:
        for _ in range(40):
            mid = 0.5 * (lo + hi)
            if chi2_at(10.0 ** mid)[0] > 6.0:
                lo = mid
            else:
                hi = mid
        kappa = 10.0 ** hi
        c, b, A, x = chi2_at(kappa)
    Af = A.reshape(-1, P)
    cov = np.linalg.pinv(Af.T @ Af + np.diag(pri ** 2)) * max(1.0, c / 6.0)
    std = np.sqrt(np.clip(np.diag(cov)[:n], 0.0, None))
    duration = float(t[-1] - t[0]) if t.size > 1 else 0.0
    block = float(block_s) if block_s else max(1.0, duration / 16.0)
    tk = t[rows]
    blk = np.floor((tk - t[0]) / block).astype(np.int64)
    fold = blk % 2
    nuis = list(range(n, P))
    gains, folds_x, bg = [], [], []
    for f in (0, 1):
        tr, te = fold == f, fold != f
        if tr.sum() < 2 * P or not te.any():
            return refuse(f"too few quasi-static rows ({K}) for two folds of {block:.3g} s blocks (a row's inertial "
                          f"force must be at most {QUASI_STATIC_SHARE:.0%} of the weight)", x=x[:n], std=std, rows=K,
                          pose_noise_scale=kappa)
        xf = _fit(b[tr], A[tr], pri)
        x0 = np.zeros(P)
        x0[:n] = prior
        # without: the offsets at the prior, the nuisance fitted on the same fold
        x0[nuis] = _fit(b[tr] + np.einsum("krj,j->kr", A[tr][:, :, :n], prior), A[tr], pri, nuis)
        c1 = _row_chi2(b[te], A[te], xf)
        c0 = _row_chi2(b[te], A[te], x0)
        gains.append(0.5 * float((c0 - c1).sum()))
        folds_x.append(xf[:n])
        for j in np.unique(blk[te]):
            mj = blk[te] == j
            bg.append(0.5 * float((c0[mj] - c1[mj]).sum()))
    bg_a = np.asarray(bg)
    t_gain = (float(bg_a.mean() / (bg_a.std(ddof=1) / np.sqrt(bg_a.size)))
              if bg_a.size >= 3 and bg_a.std(ddof=1) > 0 else float("nan"))
    spread = 0.5 * np.abs(folds_x[0] - folds_x[1])
    std = np.hypot(std, spread)
    zz = (x[:n] - prior) / std
    chi2 = float(zz @ zz)
    need = float(chdtri(n, PRIOR_SIGNIFICANCE))
    total = float(sum(gains))
    fold_std = std * np.sqrt(2.0)  # each fold's std: about sqrt(2) the whole log's
    why = ""
    if min(gains) <= 0 or total <= n:
        why = (f"does not lower the held-out cost enough (folds {gains[0]:+.3g}, {gains[1]:+.3g}; needs > 0 each "
               f"and > {n} in total)")
    elif not t_gain >= MIN_GAIN_T:
        why = f"the held-out gain is not significant (t = {t_gain:.3g} over {bg_a.size} held-out blocks, needs {MIN_GAIN_T:g})"
    elif np.any(np.abs(folds_x[0] - folds_x[1]) > 3.0 * np.hypot(fold_std, fold_std)):
        why = "confounded: the two folds' estimates disagree beyond 3 std (model error the offsets would absorb)"
    elif not chi2 >= need:
        why = (f"not distinguishable from its prior: chi2 {chi2:.3g} of its {n} parameters against the prior over "
               f"their std (fold disagreement included), needs {need:.3g} (p = {PRIOR_SIGNIFICANCE:g})")
    # the reported std is at least one reading's std (the self-calibration's model-error floor:
    # model error of a reading's size does not average out; on the raster the |error| was 1.25x
    # the least-squares std, 9 of 10 runs within 3 std); the significance above used the data's
    std = np.maximum(std, tension_std(robot))
    names = ["mass_kg", "com_x_m", "com_y_m", "com_z_m", "attitude_bias_x_rad", "attitude_bias_y_rad",
             "attitude_bias_z_rad", "position_bias_x_m", "position_bias_y_m", "position_bias_z_m"]
    return TensionCalibration(
        x[:n].copy(), std, prior, pstd, not why,
        why or f"lowers the held-out cost in both folds (t = {t_gain:.3g}); chi2 {chi2:.3g} against the prior",
        heldout_gain=total, heldout_gain_folds=(gains[0], gains[1]), heldout_t=t_gain, prior_chi2=chi2,
        prior_chi2_needed=need, pose_noise_scale=kappa, rows=K, fold_values=(folds_x[0].tolist(), folds_x[1].tolist()),
        nuisance={k: float(v) for k, v in zip(names, x[n:])})


def robot_with_calibrated_tensions(robot: Robot, calibration) -> Robot:
    """The robot whose load-cell offsets (``[tensions] offsets_n``) and tension-stream delay
    (``[tensions] delay_s``), the tension rows' and the slack rule's, are the calibration's
    ``tensions`` group where it was estimated (a self-calibration's info, or a calibration
    file's ``[tension_offset]`` / ``[tension_delay]``), else the robot file's."""
    info = {} if calibration is None else (getattr(calibration, "info", None) or {})
    out = robot
    to = info.get("tension_offsets")
    if to and to.get("estimated") and all(to["estimated"]):
        value = np.asarray(to["value"], dtype=float)
        if value.shape == (robot.n_cables,):
            value.setflags(write=False)
            out = dataclasses.replace(out, tension_offsets_n=value)
    td = info.get("tension_delay")
    if td and td.get("estimated") and all(td["estimated"]) and len(td["value"]) == 1:
        out = dataclasses.replace(out, tension_delay_s=float(td["value"][0]))
    return out
