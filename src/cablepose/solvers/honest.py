"""Honest pose std for DK and batch DK: a-posteriori variance factors per channel.

The covariance (J^T Q^-1 J)^-1 (paper eq. 12) is only as honest as the robot file's channel
sigmas. Sensor biases, stiction and AHRS errors that the file does not model make the real
errors larger than the sigmas say. The residuals of the whole log measure that: for a channel
j in a sample with redundancy (more residuals than the 6 unknowns), the whitened residual
e_j = r_j / sigma_j has variance (1 - h_jj) s_j^2, where h_jj is the leverage (diagonal of the
whitened hat matrix J (J^T J)^-1 J^T) and s_j^2 the channel's a-posteriori variance factor
(1 when the file's sigma is right). A robust estimate over the log,

    s_j^2 = median_i( e_ij^2 / (1 - h_ij,jj) ) / median(chi2_1),

is used to inflate the sigmas, sigma_j * max(1, s_j) -- never deflated below the file -- and the
covariance is recomputed at each solution with the inflated sigmas. A pose whose inflated std
exceeds the termination's limits is then ``poorly_determined``. Measured on the paper path and a
fast swing (100 Hz): s_j = 0.98-1.03 on every channel with table3 Gaussian errors (the file's
sigmas are right, nothing changes); 1.0-3.9 with ``realistic`` errors.

A sample with exactly 6 residuals has no redundancy: nothing checks it (its residuals are zero
whatever the errors). It carries the flag ``no_redundancy`` (see :func:`mark_no_redundancy`).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from cablepose.models.measurements import predict
from cablepose.models.robot import Robot
from cablepose.models.rotations import rotation_from_rpy
from cablepose.solvers.batch import lsq_diagnostics
from cablepose.solvers.dk import add_flag, statics_sigma_of
from cablepose.solvers.termination import Status, Termination, status_mask, std_too_large

__all__ = ["MEDIAN_CHI2_1", "MIN_ROWS", "variance_factors", "inflated_covariance", "honest_std",
           "mark_no_redundancy", "NO_REDUNDANCY", "status_mask"]

#: median of the chi-square distribution with 1 degree of freedom
MEDIAN_CHI2_1 = 0.454936423119572
#: a channel needs at least this many redundant solved rows for its factor (else 1)
MIN_ROWS = 30
#: flag of a row solved from exactly 6 residuals
NO_REDUNDANCY = "no_redundancy"


def _whitened_jacobians(robot: Robot, xyz_rpy: np.ndarray, used: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    pred = predict(robot, rotation_from_rpy(xyz_rpy[:, 3:]), xyz_rpy[:, :3])
    J = pred.J * (used / sigma)[..., None]
    J[~used] = 0.0
    return J


def _updated_factors(f: np.ndarray, e2: np.ndarray, min_rows: int) -> tuple[np.ndarray, bool]:
    """One fixed-point step of the per-channel factors: f_j sqrt(median(e2_j) / median(chi2_1))
    over the channel's finite leverage-corrected squared residuals e2 (N, m), for channels with at
    least ``min_rows`` of them; and whether the factors moved by less than 0.1%."""
    new = f.copy()
    for j in range(f.size):
        v = e2[:, j]
        v = v[np.isfinite(v)]
        if v.size >= min_rows:
            new[j] = f[j] * float(np.sqrt(np.median(v) / MEDIAN_CHI2_1))
    return new, bool(np.allclose(new, f, rtol=1e-3))


def variance_factors(robot: Robot, xyz_rpy: np.ndarray, residuals: np.ndarray, ok: np.ndarray,
                     min_rows: int = MIN_ROWS, iterations: int = 1, kernel: str | None = None,
                     diagnostics: dict | None = None) -> np.ndarray:
    """(m,) robust a-posteriori std factors s_j >= 1 of the channels (module docstring), from the
    rows with a pose (``ok``: (N,) bool) and more than 6 residuals. ``residuals`` (N, m) in channel
    units, NaN = not in the problem. A channel with fewer than ``min_rows`` such rows gets 1.

    One noisy channel pulls the fit and so shows partly in the others' residuals: a single pass
    (default) spreads part of its excess onto the channels it pulls (conservative: their std
    grows too). ``iterations`` > 1 re-weights the linearized problem at the solutions with the
    current factors and re-estimates (iterated variance-component estimation); with medians
    and the few redundant residuals of a sample that is unstable (measured: 400 clean sli rows,
    a correct channel drifts to 1.9), hence 1. Factors are clipped to 1 at the end (never
    deflated).

    ``kernel``: ``"numba"`` (:func:`cablepose.solvers.leverage.leverage_residual_rows`; the numpy
    code takes over when a normal matrix is singular), ``"numpy"`` (the reference) or None: numba
    when importable. ``diagnostics``: the compiled batch kernel's ``lsq`` and ``leverage`` (N, m) at
    these poses and residuals (:func:`cablepose.solvers.batch.lsq_diagnostics`): the first pass
    (sigmas of the file) takes e_j^2 / (1 - h_jj) from them instead of evaluating the model again."""
    X = np.asarray(xyz_rpy, dtype=float)
    r = np.asarray(residuals, dtype=float)
    used = np.isfinite(r)
    rows = np.asarray(ok, dtype=bool) & (used.sum(axis=1) > 6) & np.isfinite(X).all(axis=1)
    m = r.shape[1]
    out = np.ones(m)
    if not rows.any():
        return out
    sigma = robot.channel_std
    if kernel != "numpy":
        from cablepose.solvers import leverage

        if leverage.resolve(kernel) == "numba":
            every = bool(rows.all())
            take = (lambda a: a) if every else (lambda a: a[rows])  # noqa: E731 (no copies when every row counts)
            Xr = rr = None
            f = np.ones(m)
            for it in range(iterations):
                if it == 0 and diagnostics is not None:  # as the kernel: NaN unless used and h < 0.999
                    lev, lsq = take(diagnostics["leverage"]), take(diagnostics["lsq"])
                    with np.errstate(invalid="ignore", divide="ignore"):
                        e2 = np.where(np.isfinite(take(r)) & (lev < 0.999), lsq * lsq / (1.0 - lev), np.nan)
                    code = np.zeros(0, dtype=np.int8)
                else:
                    if Xr is None:
                        Xr, rr = take(X), take(r)
                    e2, code = leverage.leverage_residual_rows(robot, Xr, rr, 1.0 / (sigma * f))
                if code.any():  # a singular normal matrix: the reference decides (it gives up)
                    return variance_factors(robot, X, r, ok, min_rows, iterations, kernel="numpy")
                f, done = _updated_factors(f, e2, min_rows)
                if done:
                    break
            return np.maximum(1.0, f)
    u = used[rows]
    J0 = _whitened_jacobians(robot, X[rows], u, np.ones(m))  # unwhitened rows, zero where unused
    r0 = np.where(u, r[rows], 0.0)
    f = np.ones(m)
    for _ in range(iterations):
        # the residuals the solve would leave with sigmas sigma * f (one linear step from the solution)
        w = np.where(u, 1.0 / (sigma * f), 0.0)
        Jw = J0 * w[..., None]
        H = Jw.transpose(0, 2, 1) @ Jw
        try:
            Hi = np.linalg.inv(H)
        except np.linalg.LinAlgError:
            return out
        ew = r0 * w
        e = ew - np.einsum("nki,nij,nlj,nl->nk", Jw, Hi, Jw, ew)
        h = np.einsum("nki,nij,nkj->nk", Jw, Hi, Jw)
        with np.errstate(invalid="ignore", divide="ignore"):
            e2 = np.where(u & (h < 0.999), e * e / (1.0 - h), np.nan)  # a channel the fit passes through: no information
        f, done = _updated_factors(f, e2, min_rows)
        if done:
            break
    out = np.maximum(1.0, f)
    return out


def inflated_covariance(robot: Robot, xyz_rpy: np.ndarray, used: np.ndarray, factors: np.ndarray,
                        kernel: str | None = None, jacobian: np.ndarray | None = None) -> np.ndarray:
    """(N, 6, 6) tangent covariances (J^T Q^-1 J)^-1 at the poses with the channel sigmas times
    ``factors`` (NaN where a pose is not finite or the problem is singular). ``kernel``: as in
    :func:`variance_factors` (:func:`cablepose.solvers.leverage.covariance_rows`; rows whose
    full rank it cannot confirm go to the numpy code). ``jacobian`` (N, m, 6): the compiled batch
    kernel's whitened Jacobians at these poses (:func:`cablepose.solvers.batch.lsq_diagnostics`):
    the compiled pass takes them instead of evaluating the model."""
    X = np.asarray(xyz_rpy, dtype=float)
    N = X.shape[0]
    fin = np.isfinite(X).all(axis=1)
    if not fin.any():
        return np.full((N, 6, 6), np.nan)
    cov = None
    if kernel != "numpy":
        from cablepose.solvers import leverage

        if leverage.resolve(kernel) == "numba":
            idx = np.flatnonzero(fin)
            u = np.asarray(used, dtype=bool)
            every = idx.size == N
            jac = None if jacobian is None else (jacobian if every else jacobian[idx])
            c, code = leverage.covariance_rows(robot, X if every else X[idx], u if every else u[idx],
                                               1.0 / (robot.channel_std * factors), jacobian=jac, factors=factors)
            if every:  # c is (N, 6, 6), NaN where code != 0: no copy
                cov = c
            else:
                cov[idx] = c
            rest = code != 0
            if rest.any():
                cov[idx[rest]] = inflated_covariance(robot, X[idx[rest]], u[idx[rest]], factors, kernel="numpy")
            return cov
    cov = np.full((N, 6, 6), np.nan)
    J = _whitened_jacobians(robot, X[fin], np.asarray(used, dtype=bool)[fin], robot.channel_std * factors)
    H = J.transpose(0, 2, 1) @ J
    good = np.linalg.matrix_rank(H) == 6
    idx = np.flatnonzero(fin)[good]
    if idx.size:
        C = np.linalg.inv(H[good])
        cov[idx] = 0.5 * (C + C.transpose(0, 2, 1))
    return cov


def mark_no_redundancy(traj):
    """Add the flag ``no_redundancy`` to every row with a pose solved from exactly 6 residuals."""
    n_res = np.isfinite(np.asarray(traj.residuals, dtype=float)).sum(axis=1)
    rows = np.flatnonzero((n_res == 6) & status_mask(traj.status))
    if not rows.size:
        return traj
    flags = np.array(traj.flags, copy=True)
    for q in rows:
        flags[q] = add_flag(flags[q], NO_REDUNDANCY)
    return replace(traj, flags=flags)


def _statics_covariance(robot: Robot, xyz_rpy: np.ndarray, used: np.ndarray, factors: np.ndarray,
                        sigmas=None, kernel: str | None = None) -> np.ndarray:
    """:func:`inflated_covariance` with the statics rows' information added (issue 21; ``sigmas``
    (N, 6): each row's statics std per unit weight, inf where the row had no statics rows).
    ``kernel``: as :func:`inflated_covariance` (the compiled pass,
    :func:`cablepose.solvers.leverage.statics_covariance_rows`, hands the rows it cannot confirm
    to the numpy code)."""
    from cablepose.models.statics import statics_residual

    X = np.asarray(xyz_rpy, dtype=float)
    if kernel != "numpy":
        from cablepose.solvers import leverage

        if leverage.resolve(kernel) == "numba":
            fin = np.flatnonzero(np.isfinite(X).all(axis=1))
            cov = np.full((X.shape[0], 6, 6), np.nan)
            if not fin.size:
                return cov
            u = np.asarray(used, dtype=bool)[fin]
            sig = None if sigmas is None else np.asarray(sigmas, dtype=float)[fin]
            c, code = leverage.statics_covariance_rows(robot, X[fin], u, 1.0 / (robot.channel_std * factors), sig)
            cov[fin] = c
            rest = code != 0
            if rest.any():
                cov[fin[rest]] = _statics_covariance(robot, X[fin[rest]], u[rest], factors,
                                                     None if sig is None else sig[rest], kernel="numpy")
            return cov
    cov = np.full((X.shape[0], 6, 6), np.nan)
    fin = np.flatnonzero(np.isfinite(X).all(axis=1))
    if not fin.size:
        return cov
    J = _whitened_jacobians(robot, X[fin], np.asarray(used, dtype=bool)[fin], robot.channel_std * factors)
    sig = None if sigmas is None else np.asarray(sigmas, dtype=float)[fin]
    has_st = np.ones(fin.size, dtype=bool) if sig is None else np.isfinite(sig).all(axis=1)
    Js = np.zeros((fin.size, 6, 6))
    if has_st.any():  # only the rows that had statics rows
        q = np.flatnonzero(has_st)
        st = statics_residual(robot, rotation_from_rpy(X[fin[q], 3:]), X[fin[q], :3],
                              sigmas=None if sig is None else sig[q])
        Js[q] = np.where(st.valid[:, None, None], np.nan_to_num(st.jacobian[:, :6]), 0.0)
    J = np.concatenate([J, Js], axis=1)
    H = J.transpose(0, 2, 1) @ J
    good = np.linalg.matrix_rank(H) == 6
    if good.any():
        C = np.linalg.inv(H[good])
        cov[fin[good]] = 0.5 * (C + C.transpose(0, 2, 1))
    return cov


def honest_std(robot: Robot, traj, termination: Termination, factors: np.ndarray | None = None,
               statics: bool = False):
    """(trajectory, factors): ``traj`` with covariances recomputed from the log's variance
    factors (:func:`variance_factors`, or the given ``factors``; each clipped to >= 1), solutions
    whose std now exceeds the termination's limits made ``poorly_determined`` (pose and std kept,
    message says why), and rows with exactly 6 residuals flagged ``no_redundancy``.
    Rows without a covariance (``covariance=False`` runs) are left as they are. ``statics``: the
    trajectory was solved with the statics rows (issue 21), whose information the recomputed
    covariances keep (each row's statics std as the solver recorded it,
    :func:`cablepose.solvers.dk.statics_sigma_of`; the robot's when it recorded none)."""
    st_sigma = statics_sigma_of(traj, robot) if statics else None
    diag = lsq_diagnostics(traj)  # a batch DK result's own leverages: no second model evaluation
    traj = mark_no_redundancy(traj)
    res = np.asarray(traj.residuals, dtype=float)
    ok = status_mask(traj.status, "ok")
    has = status_mask(traj.status)
    if factors is None:  # poorly determined rows' residuals tell the noise as well as the solutions'
        factors = variance_factors(robot, traj.xyz_rpy, res, has, diagnostics=diag)
    factors = np.maximum(1.0, np.asarray(factors, dtype=float))
    has &= np.isfinite(np.asarray(traj.covariance)).reshape(len(has), -1).all(axis=1)
    if np.all(factors == 1.0) or not has.any():
        return traj, factors
    rows = np.flatnonzero(has)
    every = rows.size == len(has)
    jac = None if diag is None else (diag["jacobian"] if every else diag["jacobian"][rows])
    if statics:
        new = _statics_covariance(robot, traj.xyz_rpy[rows], np.isfinite(res[rows]), factors,
                                  None if st_sigma is None else st_sigma[rows])
    else:
        new = inflated_covariance(robot, traj.xyz_rpy if every else traj.xyz_rpy[rows],
                                  np.isfinite(res if every else res[rows]), factors, jacobian=jac)
    fine = np.isfinite(new).reshape(rows.size, -1).all(axis=1)
    if every and fine.all():  # every row recomputed: the new array is the result (no copy)
        cov = new
    else:
        cov = np.array(traj.covariance, copy=True)
        cov[rows[fine]] = new[fine]
    status = np.array(traj.status, copy=True)
    message = np.array(traj.message, copy=True)
    # std_too_large on the whole stack (views, no copies of (N, 6, 6) arrays), then the fine ok rows
    vague = rows[fine & ok[rows] & std_too_large(termination, new)]
    worst = ", ".join(f"{robot.channel_names[j]} x{factors[j]:.2g}" for j in np.argsort(-factors)[:3]
                      if factors[j] > 1.0)
    for q in vague:
        d = np.diag(cov[q])
        status[q] = Status.POORLY_DETERMINED
        msg = (f"converged but poorly determined: position std {100 * np.sqrt(d[3:].sum()):.3g} cm, rotation std "
               f"{np.rad2deg(np.sqrt(d[:3].sum())):.3g} deg with the log's variance factors ({worst})")
        message[q] = f"{message[q]}; {msg}" if message[q] else msg
    return replace(traj, covariance=cov, status=status, message=message), factors
