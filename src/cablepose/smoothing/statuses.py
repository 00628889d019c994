"""The smoothers' last word on each row. A row with a pose that fails the physical
plausibility check of DK (:mod:`cablepose.solvers.plausibility`: an attachment point above its
pulley exit, i.e. the mirror branch, or the platform outside the workspace box) is
``implausible`` with a NaN pose. A ``smoothed`` row is a solution only when the
smoother converged and the row's own marginal std is inside the accuracy limits that per-sample
DK applies (``Termination.max_position_std_m`` / ``max_rotation_std_rad``: 3 std inside
5 cm / 5 deg by default). Otherwise the row keeps its pose and std but becomes
``poorly_determined`` with a flag and a message that say why (issue 7: no confident wrong
answer)."""

from __future__ import annotations

import numpy as np

from cablepose.solvers.termination import ACCURACY_POSITION_M, ACCURACY_ROTATION_RAD, STD_BOUND_K, Status
from cablepose.solvers.termination import std_within_limits

__all__ = ["DEFAULT_MAX_STD", "CONSISTENCY_PROBABILITY", "requalify_rows", "inconsistent_rows", "inconsistent_whitened",
           "channel_mask_from_flags", "own_pose_variance", "own_information", "prior_growth", "within_reach",
           "self_determined", "reach_covariance"]

#: (position m, rotation rad): the default std limits of a ``smoothed`` row, the same as DK's.
DEFAULT_MAX_STD = (ACCURACY_POSITION_M / STD_BOUND_K, ACCURACY_ROTATION_RAD / STD_BOUND_K)


def _append(text: str, note: str, sep: str) -> str:
    return f"{text}{sep}{note}" if text else note


def channel_mask_from_flags(channel_names, flags, kinds=("dropped", "range", "frozen", "slip")) -> np.ndarray:
    """(N, m) bool: the channels that ``flags`` tokens ``kind:channel`` name, for ``kinds``."""
    names = list(channel_names)
    col = {c: j for j, c in enumerate(names)}
    mask = np.zeros((len(flags), len(names)), dtype=bool)
    for i, f in enumerate(flags):
        if not f:
            continue
        for tok in str(f).split(";"):
            kind, _, ch = tok.partition(":")
            if kind in kinds and ch in col:
                mask[i, col[ch]] = True
    return mask


#: A smoothed row whose own whitened residuals exceed the chi-square quantile 1 - this (with
#: as many degrees of freedom as it has readings) disagrees with its pose: not a solution.
CONSISTENCY_PROBABILITY = 1e-6


def inconsistent_rows(robot, residuals: np.ndarray, probability: float = CONSISTENCY_PROBABILITY) -> np.ndarray:
    """(N,) True where a row's residuals r (N, m; NaN where not measured) are beyond the
    chi-square gate: sum (r_i / sigma_i)^2 > chi2.ppf(1 - probability, m_row), sigmas from the
    robot file (eq. 7's weights)."""
    r = np.asarray(residuals, dtype=float)
    return inconsistent_whitened(r / np.asarray(robot.channel_std)[None, :], probability)


def inconsistent_whitened(u: np.ndarray, probability: float = CONSISTENCY_PROBABILITY) -> np.ndarray:
    """(N,) the rule of :func:`inconsistent_rows` on whitened residuals u = r / sigma (N, m;
    NaN where not measured): sum u_i^2 > chi2.ppf(1 - probability, m_row). The smoother's gate
    (its own-row confirmation) asks the same question of a row before it keeps a reading, so a
    reading it keeps is not the one that has its row refused here."""
    from scipy.special import gammaincinv  # chi2.ppf(p, dof) = 2 gammaincinv(dof / 2, p), without scipy.stats' import

    w = np.asarray(u, dtype=float)
    fin = np.isfinite(w)
    dof = fin.sum(axis=1)
    stat = np.where(fin, w * w, 0.0).sum(axis=1)
    limit = 2.0 * gammaincinv(np.maximum(dof, 1) / 2.0, 1.0 - probability)
    return (dof > 0) & (stat > limit)


#: For SPD H with eigenvalues l_1 <= ... <= l_6, T = tr(H) tr(H^-1) lies in [l_6 / l_1, 36 l_6 / l_1]:
#: a row with T at most this fraction of a squared condition limit is inside that limit for
#: certain (the factor leaves room for the round-off of H^-1 and of an eigen solver, relative
#: eps l_6 / l_1 <= 1e-4 there); the other rows get the exact eigen/singular values.
_TRACE_BOUND_MARGIN = 0.25
#: The rank rule of :func:`own_pose_variance`: smallest singular value > this times the largest.
_RANK_RTOL = 1e-12


def _batched_inverse(H: np.ndarray, chunk: int = 256) -> tuple[np.ndarray, np.ndarray]:
    """(K, 6, 6) inverses of the stack H (the same per matrix as one ``np.linalg.inv`` call) and
    (K,) True where LU found the matrix exactly singular (its inverse NaN): such a matrix makes
    ``np.linalg.inv`` raise for the whole stack, so then the stack is inverted in chunks."""
    try:
        return np.linalg.inv(H), np.zeros(H.shape[0], dtype=bool)
    except np.linalg.LinAlgError:
        pass
    out = np.full_like(H, np.nan)
    singular = np.zeros(H.shape[0], dtype=bool)
    for a in range(0, H.shape[0], chunk):
        try:
            out[a:a + chunk] = np.linalg.inv(H[a:a + chunk])
            continue
        except np.linalg.LinAlgError:
            pass
        for k in range(a, min(a + chunk, H.shape[0])):
            try:
                out[k] = np.linalg.inv(H[k])
            except np.linalg.LinAlgError:
                singular[k] = True
    return out, singular


def own_information(robot, world_T_platform: np.ndarray, Z: np.ndarray, max_condition: float,
                    variance: bool = True):
    """One pass over each row's own measurement information H = J^T Q^-1 J (eq. 12's inverse
    covariance) at its pose ``world_T_platform`` (N, 4, 4), for the rows with at least 6
    readings in ``Z`` (N, m). Returns (observable (N,), condition (N,), variance (N, 2) or None):

    - observable: the rule of batch DK (:func:`cablepose.smoothing.smoother.observable_samples`):
      at least 6 residuals, the model valid on them and a whitened Jacobian with condition number
      sqrt(l_max / l_min) of H at most ``max_condition``;
    - condition: that condition number (eigvalsh of H), exact on the rows that are not observable;
      on the observable rows an upper bound (sqrt of tr(H) tr(H^-1));
    - variance: :func:`own_pose_variance` at these poses (traces of the blocks of H^-1; inf
      where rank deficient).

    The same results as those two functions, cheaper: H once, and one batched inverse whose
    traces bound the condition number (``_TRACE_BOUND_MARGIN``), so the eigen and singular value
    decompositions run only on the rows the bound does not decide."""
    from cablepose.smoothing.chain import measurement_information

    M = np.asarray(world_T_platform, dtype=float).reshape(-1, 4, 4)
    Z = np.asarray(Z, dtype=float)
    N = Z.shape[0]
    n_used = np.isfinite(Z).sum(axis=1)
    observable = np.zeros(N, dtype=bool)
    cond = np.full(N, np.inf)
    var = np.full((N, 2), np.inf) if variance else None
    rows = np.flatnonzero((n_used >= 6) & np.isfinite(M).all(axis=(1, 2)))
    if rows.size == 0:
        return observable, cond, var
    H, valid = measurement_information(robot, M[rows], Z[rows])
    Hi, singular = _batched_inverse(H)
    with np.errstate(invalid="ignore", over="ignore"):
        T = np.trace(H, axis1=1, axis2=2) * np.trace(Hi, axis1=1, axis2=2)
    limit = min(float(max_condition) ** 2, 1.0 / _RANK_RTOL) * _TRACE_BOUND_MARGIN
    sure = valid & ~singular & np.isfinite(T) & (T > 0) & (T <= limit)
    c = np.sqrt(np.where(sure, T, np.inf))
    ex = np.flatnonzero(~sure)
    if ex.size:  # exactly as observable_samples
        ev = np.linalg.eigvalsh(H[ex])
        with np.errstate(divide="ignore", invalid="ignore"):
            ce = np.where(ev[:, 0] > 0, np.sqrt(ev[:, -1] / ev[:, 0]), np.inf)
        c[ex] = np.where(valid[ex], ce, np.inf)
    observable[rows] = sure | (c <= max_condition)
    cond[rows] = c
    if variance:
        full = sure.copy()
        if ex.size:  # exactly as own_pose_variance (every row here has >= 6 readings)
            s = np.linalg.svd(H[ex], compute_uv=False)
            full[ex] = s[:, -1] > _RANK_RTOL * np.maximum(s[:, 0], 1e-300)
        if full.any():
            cov = Hi[full]
            if singular[full].any():  # as own_pose_variance: LinAlgError on a singular "full" row
                cov[singular[full]] = np.linalg.inv(H[full][singular[full]])
            d = np.diagonal(cov, axis1=1, axis2=2)
            var[rows[full], 0] = d[:, :3].sum(axis=1)
            var[rows[full], 1] = d[:, 3:].sum(axis=1)
    return observable, cond, var


def own_pose_variance(robot, xyz_rpy: np.ndarray, Z: np.ndarray) -> np.ndarray:
    """(N, 2) variances (rotation rad^2, translation m^2; traces of the blocks of
    (J^T Q^-1 J)^-1, eq. 12's covariance) of each row's pose from its OWN readings alone, at
    ``xyz_rpy``; inf where those readings cannot determine the pose (rank deficient: smallest
    singular value <= 1e-12 times the largest; fewer than 6 readings; no pose). Computed by
    :func:`own_information`."""
    from cablepose.models.rotations import rotation_from_rpy

    X = np.asarray(xyz_rpy, dtype=float)
    Z = np.asarray(Z, dtype=float)
    N = X.shape[0]
    out = np.full((N, 2), np.inf)
    rows = np.flatnonzero(np.isfinite(X).all(axis=1) & (np.isfinite(Z).sum(axis=1) >= 6))
    if rows.size == 0:
        return out
    M = np.zeros((rows.size, 4, 4))
    M[:, :3, :3] = rotation_from_rpy(X[rows, 3:])
    M[:, :3, 3] = X[rows, :3]
    M[:, 3, 3] = 1.0
    out[rows] = own_information(robot, M, Z[rows], np.inf)[2]
    return out


def prior_growth(prior) -> tuple[np.ndarray, float]:
    """(rotation, translation) variance growth rates and the power of the time step of a
    :class:`~cablepose.smoothing.motion.MotionPrior`: WNOA q dt^3 / 3 (summed over each group's
    axes), random walk sigma_1s^2 dt per axis."""
    if prior.model == "wnoa":
        q = np.asarray(prior.q, dtype=float)
        return np.array([q[:3].sum(), q[3:].sum()]) / 3.0, 3.0
    return np.array([3.0 * prior.rw_rot ** 2, 3.0 * prior.rw_trans ** 2]), 1.0


def within_reach(t, own_variance: np.ndarray, growth, power: float = 3.0, max_std=DEFAULT_MAX_STD) -> np.ndarray:
    """(N,) True where a row is within the motion prior's reach of a row its own readings
    determine: some row k has own std inside ``max_std`` and
    own_var_k + growth * |t - t_k|^power (the motion prior's pose variance growth over the gap,
    :func:`prior_growth`) inside ``max_std``^2 too. A smoother must not report as
    solved a pose that only the averaging of many rows, none of which determines it, makes
    look precise: with time-correlated sensor errors that precision is false."""
    t = np.asarray(t, dtype=float)
    V = np.asarray(own_variance, dtype=float)
    lim = np.array([max_std[1] ** 2, max_std[0] ** 2])  # (rot, trans) variance limits
    qg = np.asarray(growth, dtype=float).reshape(2)
    good = (V <= lim).all(axis=1) & np.isfinite(t)
    ok = good.copy()
    if not good.any():
        return ok
    idx = np.flatnonzero(good)
    pos = np.searchsorted(t[idx], t)
    for side in (pos - 1, pos):
        k = np.clip(side, 0, idx.size - 1)
        j = idx[k]
        dt = np.abs(t - t[j])
        var = V[j] + qg[None, :] * dt[:, None] ** power
        ok |= (var <= lim).all(axis=1) & np.isfinite(dt)
    return ok & np.isfinite(t)


def self_determined(own_variance: np.ndarray, max_std=DEFAULT_MAX_STD) -> np.ndarray:
    """(N,) True where a row's own readings determine its pose inside ``max_std`` (the rows
    :func:`within_reach` measures from)."""
    V = np.asarray(own_variance, dtype=float)
    lim = np.array([max_std[1] ** 2, max_std[0] ** 2])
    return (V <= lim).all(axis=1)


def reach_covariance(t, covariance: np.ndarray, anchor: np.ndarray, twist: np.ndarray | None,
                     k: float = STD_BOUND_K, min_gap_s: float = 1.0) -> np.ndarray:
    """Covariances (N, 6, 6) of the rows that their own readings do not determine (``anchor``
    False: gaps, prior-only rows), widened by the kinematic reach of the nearest determined row:
    a platform that moves at most v_max (m/s) and w_max (rad/s) can be up to v_max tau and
    w_max tau away from where it was tau seconds earlier or later, whatever the motion prior
    assumed (e.g. a corner inside a 50 s gap, against a constant-velocity prior learned on the
    straight segments), and the bridged estimate itself moves away from that row at up to the
    same speeds: their difference is up to 2 v_max tau. So (2 v_max tau / k)^2 is added to each
    translation variance and (2 w_max tau / k)^2 to each rotation variance (k = 3: the reach is
    the 3-std bound), with tau
    the time to the nearest determined row and v_max, w_max the largest body speeds of the
    smoothed twist (N, 6) on the determined rows. Only the rows of long gaps (runs of rows not
    determined lasting ``min_gap_s`` or more between the determined rows around them, as in
    :func:`cablepose.smoothing.psd.loosen_long_gaps`) are widened: across a short gap the
    motion prior is the model. Inputs are not modified; without twist or without a determined
    row the covariances are returned unchanged."""
    cov = np.array(covariance, dtype=float).reshape(-1, 6, 6)
    t = np.asarray(t, dtype=float)
    anchor = np.asarray(anchor, dtype=bool)
    if twist is None or not anchor.any() or anchor.all():
        return cov
    tw = np.asarray(twist, dtype=float)
    ok = anchor & np.isfinite(tw).all(axis=1)
    if not ok.any():
        return cov
    w_max = float(np.linalg.norm(tw[ok, :3], axis=1).max())
    v_max = float(np.linalg.norm(tw[ok, 3:], axis=1).max())
    idx = np.flatnonzero(anchor)
    pos = np.searchsorted(t[idx], t)
    lo = idx[np.clip(pos - 1, 0, idx.size - 1)]
    hi = idx[np.clip(pos, 0, idx.size - 1)]
    tau = np.minimum(np.abs(t - t[lo]), np.abs(t - t[hi]))
    # the gap's duration: between the determined rows around it (or the log's ends)
    before = np.where(t[lo] <= t, t[lo], t[0])
    after = np.where(t[hi] >= t, t[hi], t[-1])
    span = after - before
    rows = np.flatnonzero(~anchor & np.isfinite(cov).all(axis=(1, 2)) & (span >= min_gap_s))
    add_rot = (2.0 * w_max * tau[rows] / k) ** 2
    add_trans = (2.0 * v_max * tau[rows] / k) ** 2
    for j in range(3):
        cov[rows, j, j] += add_rot
        cov[rows, 3 + j, 3 + j] += add_trans
    return cov


def requalify_rows(status: np.ndarray, covariance: np.ndarray, flags: np.ndarray, message: np.ndarray,
                   converged: bool = True, max_std=DEFAULT_MAX_STD, robot=None, xyz_rpy=None, residuals=None,
                   reach=None):
    """New (status, flags, message, xyz_rpy) arrays: rows with a pose that ``robot``'s
    plausibility check rejects become ``implausible`` with a NaN pose (flag ``implausible``);
    ``smoothed`` rows whose marginal std exceeds ``max_std`` = (m, rad), or all of them when the
    smoother did not converge, become ``poorly_determined`` (flags ``poorly_determined`` /
    ``not_converged``); with ``residuals`` (N, m) at the estimate, ``smoothed`` rows whose own
    readings disagree with the pose (:func:`inconsistent_rows`: e.g. the rows a motion prior
    smears across a sudden jump) become ``poorly_determined`` too (flag ``inconsistent``); with
    ``reach`` (N,) bool (:func:`within_reach`), so do ``smoothed`` rows out of the motion prior's
    reach of any row their own sensors determine (flag ``not_self_determined``). The
    inputs are not modified; ``xyz_rpy`` is returned as given (a copy) when ``robot`` is None."""
    status = np.array(status, dtype=object)
    flags = np.array(flags, dtype=object)
    message = np.array(message, dtype=object)
    X = None if xyz_rpy is None else np.array(xyz_rpy, dtype=float)
    if robot is not None and X is not None:
        from cablepose.solvers.plausibility import describe, plausibility_codes

        codes = plausibility_codes(robot, X)
        for i in np.flatnonzero((codes != 0) & np.array([s.has_pose for s in status], dtype=bool)):
            status[i] = Status.IMPLAUSIBLE
            flags[i] = _append(flags[i], "implausible", ";")
            message[i] = _append(message[i], "implausible pose: " + describe(codes[i]), "; ")
            X[i] = np.nan
    smoothed = np.array([s is Status.SMOOTHED for s in status], dtype=bool)
    if robot is not None and residuals is not None:
        for i in np.flatnonzero(smoothed & inconsistent_rows(robot, residuals)):
            status[i] = Status.POORLY_DETERMINED
            flags[i] = _append(flags[i], "inconsistent", ";")
            message[i] = _append(message[i], "the row's readings disagree with its smoothed pose "
                                             "(chi-square gate on its whitened residuals)", "; ")
        smoothed = np.array([s is Status.SMOOTHED for s in status], dtype=bool)
    if reach is not None:
        for i in np.flatnonzero(smoothed & ~np.asarray(reach, dtype=bool)):
            status[i] = Status.POORLY_DETERMINED
            flags[i] = _append(flags[i], "not_self_determined", ";")
            message[i] = _append(message[i], "no row within the motion prior's reach is determined by its own "
                                             f"readings to {100 * max_std[0]:.3g} cm / "
                                             f"{np.rad2deg(max_std[1]):.3g} deg std", "; ")
        smoothed = np.array([s is Status.SMOOTHED for s in status], dtype=bool)
    wide = smoothed & ~std_within_limits(covariance, *max_std)
    cov = np.asarray(covariance, dtype=float).reshape(-1, 6, 6)
    d = np.diagonal(cov, axis1=1, axis2=2)
    for i in np.flatnonzero(wide):
        status[i] = Status.POORLY_DETERMINED
        flags[i] = _append(flags[i], "poorly_determined", ";")
        message[i] = _append(message[i], f"poorly determined: position std {100 * np.sqrt(d[i, 3:].sum()):.3g} cm, "
                                         f"rotation std {np.rad2deg(np.sqrt(d[i, :3].sum())):.3g} deg", "; ")
    if not converged:
        for i in np.flatnonzero(smoothed & ~wide):
            status[i] = Status.POORLY_DETERMINED
            if "not_converged" not in flags[i]:
                flags[i] = _append(flags[i], "not_converged", ";")
    return status, flags, message, X
