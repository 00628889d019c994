"""Batch direct kinematics: the per-sample estimator vectorized over samples in numpy.

Same model (:func:`cablepose.models.measurements.predict`), same Gauss-Newton step (eq. 12)
dxi = -(J^T Q^-1 J)^-1 J^T Q^-1 r on the Pose3 tangent with GTSAM's retract, same ITC rule
(:func:`cablepose.solvers.termination.stop_codes`), same statuses and checks, in the same order, as
:func:`cablepose.solvers.dk.solve_sample`. Samples that stop are frozen; the others iterate on.

Every sample needs its own starting guess (:func:`initial_guesses`): a sequential warm start
on a decimated subsequence, interpolated, or the IMU attitude with a linear least-squares
position from the cable lengths.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import fields

import numpy as np

from cablepose.models.lie import retract
from cablepose.models.measurements import predict
from cablepose.models.robot import Robot
from cablepose.models.rotations import rotation_from_rpy, rpy_from_rotation, wrap_angle
from cablepose.models.statics import statics_motion_sigmas, statics_rows_worth
from cablepose.solvers.dk import (
    DKTrajectory,
    add_flag,
    measured_tensions,
    apply_slack,
    check_statics,
    measurement_matrix_mask,
    merge_flags,
    solve_trajectory,
)
from cablepose.solvers.faults import (
    INCONSISTENT,
    FaultSettings,
    detect_channel_faults,
    gate_candidates,
    gate_decide,
    gate_order,
    range_mask,
    whitened_cost,
)
from cablepose.solvers.guess import guess_from_imu_and_lengths
from cablepose.solvers.params import BatchParams, resolve_params
from cablepose.solvers.termination import status_mask
from cablepose.solvers.plausibility import describe, plausibility_codes
from cablepose.solvers.robust import RobustLoss, as_loss
from cablepose.solvers.termination import (
    PAPER_INITIAL_GUESS,
    STATUS_BY_CODE,
    Status,
    Termination,
    std_too_large,
    stop_codes,
)

__all__ = ["solve_batch", "initial_guesses", "guess_from_imu_and_lengths", "lsq_diagnostics"]

_BLOCK = 8192  # rows per block in solve_batch

# status codes: 1-5 are stop_codes' ITC codes (1-4 solutions, 5 = iteration limit)
_LAST_OK = 4
_RANK, _GEOMETRY, _NONFINITE, _TOO_FEW, _DIVERGED, _POORLY = 6, 7, 8, 9, 10, 11
_STATUSES = np.array([None] + [STATUS_BY_CODE[c] for c in range(1, 6)] + [
    Status.RANK_DEFICIENT, Status.INVALID_GEOMETRY, Status.NONFINITE_MEASUREMENT,
    Status.TOO_FEW_MEASUREMENTS, Status.DIVERGED, Status.POORLY_DETERMINED], dtype=object)


#: the compiled kernel's least-squares diagnostics carried by a DKTrajectory of this module (the
#: private attribute _DIAG_ATTR): lsq (N, m), leverage (N, m), projection_code (N,), jacobian (N, m, 6); see
#: kernels.gauss_newton_rows. They let the slip detector and honest_std skip a second (and third)
#: model evaluation at the solutions; every row operation below keeps them aligned with the rows.
_DIAG_KEYS = ("lsq", "leverage", "projection_code", "jacobian")
_DIAG_ATTR = "_lsq_diagnostics"


def _attach(traj: DKTrajectory, diag: dict | None) -> DKTrajectory:
    object.__setattr__(traj, _DIAG_ATTR, diag)
    return traj


def _diagnostics(traj) -> dict | None:
    return getattr(traj, _DIAG_ATTR, None)


def _seal(traj: DKTrajectory) -> DKTrajectory:
    """Snapshot the poses and residuals the diagnostics belong to (solve_batch's result): a
    consumer (:func:`lsq_diagnostics`) uses them only while the trajectory still holds these."""
    diag = _diagnostics(traj)
    if diag is not None:
        diag["xyz_rpy"] = np.array(traj.xyz_rpy, copy=True)
        diag["residuals"] = np.array(traj.residuals, copy=True)
    return traj


def lsq_diagnostics(traj) -> dict | None:
    """The compiled kernel's least-squares diagnostics of a :func:`solve_batch` result (``lsq``,
    ``leverage``, ``projection_code``, ``jacobian``; see :func:`cablepose.solvers.kernels.gauss_newton_rows`),
    or None when there are none (numpy kernel, robust loss, another solver) or the trajectory's
    poses or residuals were changed since (they are compared with the snapshot)."""
    diag = _diagnostics(traj)
    if diag is None or "xyz_rpy" not in diag:
        return None
    X, r = np.asarray(traj.xyz_rpy), np.asarray(traj.residuals)
    if not (X.shape == diag["xyz_rpy"].shape and r.shape == diag["residuals"].shape
            and np.array_equal(X, diag["xyz_rpy"], equal_nan=True)
            and np.array_equal(r, diag["residuals"], equal_nan=True)):
        return None
    return diag


def _projection_from_diagnostics(robot: Robot, Z: np.ndarray, traj: DKTrajectory):
    """``faults._residual_projection(robot, Z, traj.xyz_rpy)`` from the diagnostics the kernel left
    at the solutions (Z: the readings the rows were solved on), or None when there are none. As
    there: code 1 rows all NaN, code 2 rows by the numpy reference."""
    diag = _diagnostics(traj)
    if diag is None:
        return None
    from cablepose.solvers.faults import projection_numpy

    ok = np.isfinite(traj.xyz_rpy).all(axis=1)
    code = diag["projection_code"]
    rw = np.where(ok[:, None], diag["lsq"], np.nan)
    q = 1.0 - np.where(ok[:, None], diag["leverage"], np.nan)
    rw[ok & (code == 1)] = np.nan
    q[ok & (code == 1)] = np.nan
    rest = np.flatnonzero(ok & (code == 2))
    if rest.size:
        rw[rest], q[rest] = projection_numpy(robot, Z[rest], traj.xyz_rpy[rest])
    return rw, q


def initial_guesses(
    robot: Robot,
    Z: np.ndarray,
    termination: Termination,
    *,
    method: str = "decimated",
    stride: int = 50,
    first_guess=PAPER_INITIAL_GUESS,
    sensors: str | None = None,
    kernel: str | None = None,
) -> np.ndarray:
    """Starting guesses (N, 6) that do not wait for the previous sample's solution.

    ``decimated``: DK on every ``stride``-th row and the last (the key rows), interpolated
    linearly (yaw unwrapped) to every row; rows before the first or after the last good key
    take the nearest one. The keys are solved by batch DK from their IMU/length guesses when
    every key has those, else by the per-sample path warm-started key to key.
    ``imu``: see :func:`guess_from_imu_and_lengths` (rows it cannot serve fall back to
    ``decimated``).
    """
    Zm = measurement_matrix_mask(robot, Z, sensors)
    N = Zm.shape[0]
    if method not in ("decimated", "imu"):
        raise ValueError(f"initial guess method: expected 'decimated' or 'imu', got {method!r}")
    if method == "imu":
        guess, ok = guess_from_imu_and_lengths(robot, Zm)
        if ok.all():
            return guess
        rest = initial_guesses(robot, Zm, termination, method="decimated", stride=stride, first_guess=first_guess,
                               kernel=kernel)
        guess[~ok] = rest[~ok]
        return guess
    keys = np.unique(np.r_[np.arange(0, N, max(1, int(stride))), N - 1]) if N else np.arange(0)
    key_guess, key_ok = guess_from_imu_and_lengths(robot, Zm[keys])
    if key_ok.all():  # no sequential pass at all: batch DK on the keys from their IMU/length guesses
        dec = solve_batch(robot, Zm[keys], termination, key_guess, covariance=False, workers=1, faults=None,
                          kernel=kernel)
    else:  # sequential warm start along the keys
        dec = solve_trajectory(robot, Zm[keys], termination, first_guess, covariance=False, faults=None,
                               engine="gtsam" if kernel == "gtsam" else None)
    # a poorly determined key (e.g. every row with sensors sl) is still a far better start than zeta_0
    good = status_mask(dec.status) & np.isfinite(dec.xyz_rpy).all(axis=1)
    if not good.any():
        return np.tile(np.asarray(first_guess, dtype=float), (N, 1))
    kx, X = keys[good], dec.xyz_rpy[good].copy()
    X[:, 5] = np.unwrap(X[:, 5])
    rows = np.arange(N)
    out = np.stack([np.interp(rows, kx, X[:, j]) for j in range(6)], axis=1)
    out[:, 3:] = wrap_angle(out[:, 3:])
    return out


def solve_batch(
    robot: Robot,
    measurements,
    termination: Termination,
    initial=None,
    *,
    params: BatchParams | None = None,
    t=None,
    tensions=None,
    **options,
) -> DKTrajectory:
    """Direct kinematics of every row of ``measurements`` (N, m) at once.

    ``initial``: (N, 6) guesses [x, y, z, roll, pitch, yaw], or None for
    :func:`initial_guesses` with ``guess_method`` and ``guess_stride``.
    ``workers``: threads over contiguous blocks of rows (numpy's LAPACK loops and large
    array operations release the GIL); default: the number of cores, at most 4.
    Returns the same :class:`~cablepose.solvers.dk.DKTrajectory` as the per-sample runner.

    ``plausibility``: every solution is checked
    (:func:`~cablepose.solvers.plausibility.plausibility_codes`); an implausible one is solved
    again from :func:`~cablepose.solvers.guess.guess_from_imu_and_lengths` (flag ``reseeded``
    when that is plausible) and otherwise gets ``Status.IMPLAUSIBLE`` and a NaN pose. None: off.
    ``loss``: robust loss per channel (IRLS, the same weights as GTSAM's ``noiseModel.Robust`` on
    one-channel factors in :func:`~cablepose.solvers.dk.solve_sample`).
    ``faults``, ``t``: fault detection and the per-sample gate, as in
    :func:`~cablepose.solvers.dk.solve_trajectory` (only the rows the gate hits are solved again).
    ``kernel``: ``"numba"`` (the compiled Gauss-Newton of :mod:`cablepose.solvers.kernels`, for
    unweighted rows), ``"numpy"`` (the vectorized reference, equal to 1e-12), ``"gtsam"`` (each
    row on GTSAM: :func:`~cablepose.solvers.dk.solve_sample` with ``engine="gtsam"`` from the
    same guesses, also for the guesses' key rows; ``--engine gtsam``) or None: numba when it is
    importable.

    ``statics`` (issue 21): every row is then solved again with the statics rows by the
    per-sample solver (:func:`~cablepose.solvers.dk.solve_sample` with ``statics=True``, the
    compiled kernel by default), started from this batch solution (rows without one: from their
    batch guess), on the channels the batch solution used (fault flags and dropped channels
    kept). The batch kernels themselves have no statics rows. ``tensions``: slack cables' readings
    dropped and flagged, as in :func:`~cablepose.solvers.dk.solve_trajectory`.

    ``params``: :class:`~cablepose.solvers.params.BatchParams` (the settings above; default: its
    defaults); keyword ``options`` of its field names replace single fields (``sensors="li"``).
    """
    p = resolve_params(BatchParams, params, options, "solve_batch")
    sensors, covariance, guess_method, guess_stride, workers = (p.sensors, p.covariance, p.guess_method,
                                                                p.guess_stride, p.workers)
    plausibility, loss, faults, kernel, statics = p.plausibility, p.loss, p.faults, p.kernel, p.statics
    if p.tensions and tensions is None:
        raise ValueError("solve_batch: tensions=True needs the measured tensions (tensions=...)")
    if statics or p.tensions:
        if statics:
            check_statics(robot)
        return _statics_refine(robot, measurements, termination, initial, sensors=sensors, covariance=covariance,
                               statics_motion=p.statics_motion,
                               guess_method=guess_method, guess_stride=guess_stride, workers=workers,
                               plausibility=plausibility, loss=loss, faults=faults, t=t, kernel=kernel,
                               tensions=tensions, statics=statics, tension_rows=p.tensions)
    loss = as_loss(loss)
    kernel = _resolve_kernel(kernel)
    Z = measurement_matrix_mask(robot, measurements, sensors)
    N, m = Z.shape
    Z, slack_flags = apply_slack(robot, Z, tensions, t)
    report = None
    if faults is not None and N:
        tt = 0.01 * np.arange(N) if t is None else np.asarray(t, dtype=float)
        rng = range_mask(robot, Z)  # computed once, shared with the report
        Zp = np.where(rng, np.nan, Z)
        if initial is None:
            initial = initial_guesses(robot, Zp, termination, method=guess_method, stride=guess_stride, kernel=kernel)
        X0 = np.asarray(initial, dtype=float)
        ls = loss if not loss.active else RobustLoss()
        first = solve_batch(robot, Zp, termination, X0, covariance=covariance, workers=workers,
                            plausibility=plausibility, loss=ls, faults=None, kernel=kernel)
        proj = _projection_from_diagnostics(robot, Zp, first)  # no second model evaluation
        report = detect_channel_faults(robot, tt, Z, settings=faults, xyz_rpy=first.xyz_rpy, range_bad=rng,
                                       projection=proj)
        Z = report.apply(Z)
        redo = np.flatnonzero((report.mask & np.isfinite(Zp)).any(axis=1)) if not loss.active else np.arange(N)
        out = first
        if redo.size:
            start = first.xyz_rpy[redo]
            start = np.where(np.isfinite(start).all(axis=1, keepdims=True), start, X0[redo])
            again = solve_batch(robot, Z[redo], termination, start, covariance=covariance, workers=workers,
                                plausibility=plausibility, loss=loss, faults=None, kernel=kernel)
            out = _assign(first, redo, again, inplace=True)  # first is this call's own
        out = _gate_rows(robot, Z, termination, covariance, loss, out, faults.gate, kernel, std=report.gate_std(robot),
                         margin=faults.gate_margin)
        _merge_fault_report(out, report)
        merge_flags(out, slack_flags)
        return _seal(out)
    if termination.residual_tol is not None and termination.residual_tol.shape != (m,):
        raise ValueError(f"termination {termination.name}: residual_tol has {termination.residual_tol.size} entries, "
                         f"the robot has {m} channels")
    if initial is None:
        initial = initial_guesses(robot, Z, termination, method=guess_method, stride=guess_stride, kernel=kernel)
    X0 = np.asarray(initial, dtype=float)
    if X0.shape != (N, 6):
        raise ValueError(f"initial: expected ({N}, 6) guesses [x, y, z, roll, pitch, yaw], got {X0.shape}")
    workers = min(4, os.cpu_count() or 1) if workers is None else max(1, int(workers))
    if not loss.active and kernel == "numba":  # no temporaries: one pass over all rows, threads on chunks
        out = _solve_rows_compiled(robot, Z, termination, X0, covariance, workers)
    else:
        # blocks of rows keep every temporary small (reused memory, no page faults on big arrays)
        blocks = [slice(a, min(N, a + _BLOCK)) for a in range(0, N, _BLOCK)] or [slice(0, 0)]
        if workers == 1 or len(blocks) == 1:
            parts = [_solve_rows(robot, Z[b], termination, X0[b], covariance, loss, kernel) for b in blocks]
        else:
            with ThreadPoolExecutor(workers) as pool:
                parts = list(pool.map(lambda b: _solve_rows(robot, Z[b], termination, X0[b], covariance, loss, kernel),
                                      blocks))
        # (the numpy loop keeps no least-squares diagnostics: only the compiled path has them)
        out = parts[0] if len(parts) == 1 else _attach(DKTrajectory(
            *(np.concatenate([getattr(pt, f.name) for pt in parts]) for f in fields(DKTrajectory))), None)
    if plausibility is not None:
        out = _enforce_plausibility(robot, Z, termination, X0, covariance, out, plausibility, loss, kernel)
    merge_flags(out, slack_flags)
    return _seal(out)


def _statics_refine(robot: Robot, measurements, termination: Termination, initial, *, sensors, covariance,
                    statics: bool = True, tension_rows: bool = False, statics_motion: bool = False, **kw):
    """``solve_batch(..., statics=True)`` (or ``tensions=True``): the batch solution, then each
    row re-solved with the statics rows (and the measured tensions' rows) from it (see
    :func:`solve_batch`)."""
    from cablepose.solvers.dk import DKResult, attach_statics_sigma, solve_sample

    Z = measurement_matrix_mask(robot, measurements, sensors)
    N = Z.shape[0]
    # the raw readings through the robot file's [tensions] offsets, delay and filter, once; the
    # batch solution below gets the slack-dropped readings (and no tensions)
    raw = kw.pop("tensions", None)
    T, T_std = measured_tensions(robot, kw.get("t"), raw, N)
    Z, slack_flags = apply_slack(robot, Z, raw, kw.get("t"))
    if initial is None and N:
        initial = initial_guesses(robot, Z, termination, method=kw["guess_method"], stride=kw["guess_stride"],
                                  kernel=kw.get("kernel"))
    base = solve_batch(robot, Z, termination, initial, covariance=covariance, **kw)
    X0 = np.full((N, 6), np.nan) if initial is None else np.asarray(initial, dtype=float)
    has = np.isfinite(base.xyz_rpy).all(axis=1)
    used = np.isfinite(np.asarray(base.residuals, dtype=float))
    results: list[DKResult] = []
    last = np.asarray(PAPER_INITIAL_GUESS, dtype=float)
    # statics_motion: each row's statics noise from the motion its neighbours' readings show (the
    # channels the batch solution used: its fault detectors' drops are missing)
    Zu = np.where(used | ~has[:, None], Z, np.nan)
    ssig = statics_motion_sigmas(robot, 0.01 * np.arange(N) if kw.get("t") is None else kw["t"], Zu) \
        if statics and statics_motion else None
    st_row = np.full(N, bool(statics)) if ssig is None else statics_rows_worth(robot, ssig)
    for i in range(N):
        z = np.where(used[i], Z[i], np.nan) if has[i] else Z[i]
        start = base.xyz_rpy[i] if has[i] else (X0[i] if np.isfinite(X0[i]).all() else last)
        rows = (T[i], T_std) if tension_rows and np.isfinite(T[i]).all() else None
        res = solve_sample(robot, z, start, termination, covariance=covariance, statics=bool(st_row[i]),
                           engine="gtsam" if kw.get("kernel") == "gtsam" else None, tension_rows=rows,
                           statics_sigma=None if ssig is None else ssig[i])
        if res.status.has_pose:
            last = res.xyz_rpy
        results.append(res)
    out = DKTrajectory.from_results(results)
    for i in range(N):  # keep the batch's fault flags and messages
        for tok in (base.flags[i].split(";") if base.flags[i] else []):
            out.flags[i] = add_flag(out.flags[i], tok)
        if base.message[i] and not out.message[i] and out.status[i].has_pose:
            out.message[i] = base.message[i]
    merge_flags(out, slack_flags)
    if statics:
        attach_statics_sigma(out, ssig, st_row)
    return _attach(out, None)


def _resolve_kernel(kernel: str | None) -> str:
    """``"numba"``, ``"numpy"`` or ``"gtsam"``; None: numba when it is importable (see ``solve_batch``)."""
    if kernel in ("numpy", "gtsam"):
        return kernel
    from cablepose.solvers.kernels import resolve

    return resolve(kernel)


def _assign(out: DKTrajectory, rows: np.ndarray, new: DKTrajectory, mask=None, inplace: bool = False) -> DKTrajectory:
    """A copy of ``out`` with ``rows`` (or ``rows[mask]``) taken from ``new`` (aligned with rows);
    ``inplace``: ``out`` itself, changed (its arrays must be the caller's own)."""
    sel = np.ones(rows.size, dtype=bool) if mask is None else mask
    cols = {f.name: getattr(out, f.name) if inplace else np.array(getattr(out, f.name), copy=True)
            for f in fields(DKTrajectory)}
    for name in cols:
        cols[name][rows[sel]] = getattr(new, name)[sel]
    d_out, d_new = _diagnostics(out), _diagnostics(new)
    diag = None
    if d_out is not None and d_new is not None:
        diag = {k: d_out[k] if inplace else np.array(d_out[k], copy=True) for k in _DIAG_KEYS}
        for k in _DIAG_KEYS:
            diag[k][rows[sel]] = d_new[k][sel]
    return _attach(out if inplace else DKTrajectory(**cols), diag)


def _merge_fault_report(traj: DKTrajectory, report) -> None:
    """:func:`cablepose.solvers.dk._merge_report` (in place), one string per distinct pattern of
    dropped readings instead of per row: rows without flags (messages) of their own take the
    report's flags (message) as they are; the others are merged row by row, as there."""
    hit = np.flatnonzero(report.mask.any(axis=1))
    if not hit.size:
        return
    flags, message = traj.flags, traj.message
    own_f = np.fromiter(map(bool, flags[hit]), dtype=bool, count=hit.size)
    flags[hit[~own_f]] = report.flags[hit[~own_f]]  # add_flag from "": the report's tokens, each once
    for i in hit[own_f]:
        for tok in report.flags[i].split(";"):
            flags[i] = add_flag(flags[i], tok)
    patterns, inverse = np.unique(report.mask[hit], axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    extra = np.array([report.message(hit[int(np.argmax(inverse == k))]) for k in range(len(patterns))],
                     dtype=object)[inverse]
    own_m = np.fromiter(map(bool, message[hit]), dtype=bool, count=hit.size)
    message[hit[~own_m]] = extra[~own_m]
    for i, x in zip(hit[own_m], extra[own_m]):
        message[i] = f"{message[i]}; {x}"


def _take(traj: DKTrajectory, idx: np.ndarray) -> DKTrajectory:
    """The rows ``idx`` of a trajectory (copies), its kernel diagnostics with them."""
    sub = DKTrajectory(**{f.name: getattr(traj, f.name)[idx] for f in fields(DKTrajectory)})
    diag = _diagnostics(traj)
    return _attach(sub, None if diag is None else {k: diag[k][idx] for k in _DIAG_KEYS})


def _gate_rows(robot, Z, termination, covariance, loss, out: DKTrajectory, gate, kernel=None,
               std=None, margin: float = FaultSettings.gate_margin) -> DKTrajectory:
    """The per-sample fault gate, vectorized: see :func:`cablepose.solvers.dk.solve_trajectory`.
    Each row beyond the gate is solved again without each of its
    :func:`~cablepose.solvers.faults.gate_candidates` (all such rows and candidates in one call),
    and :func:`~cablepose.solvers.faults.gate_decide` keeps the removal that leaves the lowest
    whitened cost, or refuses the row (``inconsistent``).

    ``out`` is changed in place (its arrays are the caller's own). Only rows that were re-solved
    in a round are examined again in the next one (the others' residuals did not change)."""
    if gate is None:
        return out
    std = robot.channel_std if std is None else std  # the gate's std per channel (faults.gate_scale)
    names = robot.channel_names
    dropped = {}
    cand = np.flatnonzero(status_mask(out.status))  # rows whose residuals may still exceed the gate
    Zr_all = None
    for _ in range(Z.shape[1]):
        if not cand.size:
            break
        hit = cand[gate_order(out.residuals[cand], std, gate) >= 0]
        if not hit.size:
            break
        if Zr_all is None:
            Zr_all = np.array(Z, dtype=float)
        C = gate_candidates(robot, Zr_all[hit], out.xyz_rpy[hit])
        rr, kk = np.nonzero(C >= 0)
        Zs = Zr_all[hit[rr]]
        Zs[np.arange(rr.size), C[rr, kk]] = np.nan
        again = _solve_rows(robot, Zs, termination, out.xyz_rpy[hit[rr]], covariance, loss, kernel)
        costs = np.full(C.shape, np.inf)
        good = status_mask(again.status)
        costs[rr[good], kk[good]] = whitened_cost(again.residuals[good], robot.channel_std)
        poses = np.full(C.shape + (6,), np.nan)
        poses[rr, kk] = again.xyz_rpy
        choice, pick, best = gate_decide(C, costs, np.isfinite(Zr_all[hit]).sum(axis=1), margin, poses,
                                         whitened_cost(out.residuals[hit], robot.channel_std))
        bad = np.flatnonzero(choice == INCONSISTENT)
        if bad.size:
            e = np.abs(out.residuals[hit[bad]] / std)
            worst = np.nanargmax(e, axis=1)
            for k, (q, w) in enumerate(zip(hit[bad], worst)):
                out.status[q] = Status.POORLY_DETERMINED
                out.flags[q] = add_flag(out.flags[q], "inconsistent")
                if best[bad[k]] >= 0:
                    out.flags[q] = add_flag(out.flags[q], f"suspect:{names[best[bad[k]]]}")
                note = (f"readings inconsistent: {names[w]} beyond the fault gate (whitened residual "
                        f"{e[k, w]:.3g} > {gate:g}) and no single channel explains it "
                        f"({int(np.isfinite(e[k]).sum())} residuals)")
                out.message[q] = f"{out.message[q]}; {note}" if out.message[q] else note
        ok = np.flatnonzero(choice >= 0)
        if not ok.size:
            break
        pos = np.full(C.shape, -1)
        pos[rr, kk] = np.arange(rr.size)
        sel = pos[ok, pick[ok]]
        rows = hit[ok]
        for q, jq in zip(rows, choice[ok]):
            dropped.setdefault(q, []).append(names[jq])
        _assign(out, rows, _take(again, sel), inplace=True)
        Zr_all[rows] = Zs[sel]
        cand = rows
    flags, message = out.flags, out.message
    for q in sorted(dropped):
        for nm in dropped[q]:
            flags[q] = add_flag(flags[q], f"dropped:{nm}")
        msg = f"dropped {', '.join(dropped[q])} (whitened residual > {gate:g})"
        message[q] = f"{message[q]}; {msg}" if message[q] else msg
    return out


def _enforce_plausibility(robot, Z, termination, X0, covariance, out: DKTrajectory, check, loss,
                          kernel=None) -> DKTrajectory:
    has = status_mask(out.status)
    codes = np.zeros(len(has), dtype=np.int64)
    if has.any():
        codes[has] = plausibility_codes(robot, out.xyz_rpy[has], check=check)
    bad = np.flatnonzero(codes)
    if not bad.size:
        return out
    cols = {f.name: getattr(out, f.name) for f in fields(DKTrajectory)}  # in place: out is solve_batch's own
    diag = _diagnostics(out)
    seeds, seed_ok = guess_from_imu_and_lengths(robot, Z[bad], fallback_rpy=X0[bad, 3:])
    fresh = seed_ok & ~np.all(np.isclose(seeds, X0[bad]), axis=1)
    if fresh.any():
        rows = bad[fresh]
        again = _solve_rows(robot, Z[rows], termination, seeds[fresh], covariance, loss, kernel)
        has2 = status_mask(again.status)
        codes2 = np.zeros(rows.size, dtype=np.int64)
        if has2.any():
            codes2[has2] = plausibility_codes(robot, again.xyz_rpy[has2], check=check)
        take = codes2 == 0  # plausible now, or failed for another reason: keep the new verdict
        for name in cols:
            if name != "flags":
                cols[name][rows[take]] = getattr(again, name)[take]
        d_again = _diagnostics(again)
        if diag is not None and d_again is not None:
            for k in _DIAG_KEYS:
                diag[k][rows[take]] = d_again[k][take]
        else:
            diag = None
        for q in rows[take & has2]:
            cols["flags"][q] = add_flag(cols["flags"][q], "reseeded")
        codes[rows[take]] = 0
        codes[rows[~take]] = codes2[~take]
    still = np.flatnonzero(codes)
    for q in still:
        cols["status"][q] = Status.IMPLAUSIBLE
        cols["xyz_rpy"][q] = np.nan
        cols["covariance"][q] = np.nan
        cols["message"][q] = f"implausible solution: {describe(codes[q])}"
        cols["flags"][q] = add_flag(cols["flags"][q], "implausible")
    if diag is not None and still.size:  # no pose, no diagnostics
        diag["lsq"][still] = np.nan
        diag["leverage"][still] = np.nan
        diag["projection_code"][still] = 0
    return _attach(DKTrajectory(**cols), diag)


def _exact_condition(H: np.ndarray) -> np.ndarray:
    """Condition numbers of the whitened Jacobians, sqrt(lambda_max / lambda_min) of J^T Q^-1 J."""
    ev = np.linalg.eigvalsh(H)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(ev[:, 0] > 0, np.sqrt(ev[:, -1] / ev[:, 0]), np.inf)


def _inverse_and_rank(H: np.ndarray, limit: float):
    """Inverses of J^T Q^-1 J (N, 6, 6) and a cheap rank test per iterate.

    cond_1(H) = ||H||_1 ||H^-1||_1 bounds the 2-norm condition number within a factor of 6
    (n = 6) either way, so the whitened Jacobian's condition number sqrt(cond_2(H)) lies in
    [sqrt(cond_1 / 6), sqrt(6 cond_1)]: rows clearly inside or outside ``limit`` need no more;
    the exact value (eigenvalues) is computed only where the bracket straddles it. Returns
    (H^-1, condition (NaN where not computed exactly), rank_bad)."""
    N = H.shape[0]
    try:
        Hi = np.linalg.inv(H)
    except np.linalg.LinAlgError:  # an exactly singular matrix in the stack: row by row
        Hi = np.empty_like(H)
        for q in range(N):
            try:
                Hi[q] = np.linalg.inv(H[q])
            except np.linalg.LinAlgError:
                Hi[q] = np.nan
    est = np.abs(H).sum(axis=1).max(axis=1) * np.abs(Hi).sum(axis=1).max(axis=1)
    with np.errstate(invalid="ignore"):
        lo, hi = np.sqrt(est / 6.0), np.sqrt(6.0 * est)
        sure_bad = ~np.isfinite(est) | (lo > limit)
        close = ~sure_bad & ~(hi <= limit)
    cond = np.full(N, np.nan)
    rank_bad = sure_bad.copy()
    if close.any():
        cond[close] = _exact_condition(H[close])
        rank_bad[close] = ~(cond[close] <= limit)
    return Hi, cond, rank_bad


def _solve_rows(robot: Robot, Z: np.ndarray, termination: Termination, X0: np.ndarray, covariance: bool,
                loss: RobustLoss = RobustLoss(), kernel: str | None = None) -> DKTrajectory:
    if not loss.active and _resolve_kernel(kernel) == "numba":  # the compiled loop, equal to the one below
        return _solve_rows_compiled(robot, Z, termination, X0, covariance)
    if kernel == "gtsam":
        return _solve_rows_gtsam(robot, Z, termination, X0, covariance, loss)
    N, m = Z.shape
    std = robot.channel_std
    inv_std = 1.0 / std
    ang = robot.angle_channels
    used = np.isfinite(Z)
    code_out = np.zeros(N, dtype=np.int8)  # index into _STATUSES
    iterations = np.zeros(N, dtype=int)
    cost = np.full(N, np.nan)
    grad_norm = np.full(N, np.nan)
    step_norm = np.full(N, np.inf)
    condition = np.full(N, np.nan)
    res_out = np.full((N, m), np.nan)
    cov_out = np.full((N, 6, 6), np.nan)
    X_out = np.full((N, 6), np.nan)

    inf_rows = np.isinf(Z).any(axis=1)
    code_out[inf_rows] = _NONFINITE
    few = ~inf_rows & (used.sum(axis=1) < 6)
    code_out[few] = _TOO_FEW

    act = np.flatnonzero(~inf_rows & ~few)
    R = rotation_from_rpy(X0[act, 3:])
    p = X0[act, :3].copy()
    k = 0
    while act.size:
        pred = predict(robot, R, p)
        u = used[act]
        r = pred.h - Z[act]
        r[:, ang] = wrap_angle(r[:, ang])
        r[~u] = np.nan
        # 1. invalid geometry (on the channels in the problem)
        bad_geo = (~pred.valid & u).any(axis=1)
        # 2. whitened problem; unused channels get zero rows
        wmask = u * inv_std
        rw = np.where(u, r, 0.0) * inv_std
        if loss.active:  # IRLS: scale the whitened rows by sqrt(w(e)), as GTSAM's Robust model
            c = loss.rho(rw).sum(axis=1)
            sw = np.sqrt(loss.weight(rw))
            rw *= sw
            wmask = wmask * sw
        else:
            c = 0.5 * (rw * rw).sum(axis=1)
        Jw = pred.J  # ours: whiten in place
        Jw *= wmask[..., None]
        if bad_geo.any() or not u.all():
            Jw[~(u & pred.valid)] = 0.0
        grad = np.einsum("nki,nk->ni", Jw, rw)
        gn = np.sqrt((grad * grad).sum(axis=1))
        H = Jw.transpose(0, 2, 1) @ Jw
        # 3. rank: condition number of the whitened Jacobian, sqrt of that of J^T Q^-1 J
        if bad_geo.any():
            H[bad_geo] = np.eye(6)  # placeholder: these samples stop with invalid geometry
        Hi, cond, rank_bad = _inverse_and_rank(H, termination.max_condition)
        rank_bad &= ~bad_geo
        # 4. ITCs
        code = stop_codes(termination, np.full(act.size, k), step_norm[act], gn, r, u)
        code[rank_bad] = _RANK
        code[bad_geo] = _GEOMETRY
        done = code > 0
        need = done & np.isnan(cond)  # the exact condition number only where a row stops
        if need.any():
            cond[need] = _exact_condition(H[need])

        res_out[act] = r
        cost[act] = np.where(bad_geo, np.nan, c)
        grad_norm[act] = np.where(bad_geo, np.nan, gn)
        condition[act] = np.where(bad_geo, np.nan, cond)
        iterations[act] = k
        code_out[act[done]] = code[done]
        g = np.flatnonzero(done & (code <= _LAST_OK))
        if g.size:
            X_out[act[g], :3] = p[g]
            X_out[act[g], 3:] = rpy_from_rotation(R[g])
            cov_g = 0.5 * (Hi[g] + Hi[g].transpose(0, 2, 1))
            vague = std_too_large(termination, cov_g)
            if vague.any():
                code_out[act[g[vague]]] = _POORLY
                cov_out[act[g[vague]]] = cov_g[vague]
            if covariance:
                cov_out[act[g]] = cov_g
        keep = ~done
        act, R, p, Hi, grad = act[keep], R[keep], p[keep], Hi[keep], grad[keep]
        if not act.size:
            break
        # 5. Gauss-Newton step on the tangent, GTSAM's retract, divergence check
        dxi = -np.einsum("nij,nj->ni", Hi, grad)
        R, p = retract(R, p, dxi)
        k += 1
        step_norm[act] = np.sqrt((dxi * dxi).sum(axis=1))
        div = ~(np.isfinite(R).all(axis=(1, 2)) & np.isfinite(p).all(axis=1)
                & (np.linalg.norm(p, axis=1) <= termination.max_position_m))
        if div.any():
            code_out[act[div]] = _DIVERGED
            iterations[act[div]] = k
            act, R, p = act[~div], R[~div], p[~div]

    return _finish(robot, Z, termination, X_out, code_out, iterations, cost, grad_norm, step_norm, condition, cov_out,
                   res_out, None)


#: rows per thread chunk of the compiled batch path (below 2 chunks' worth: one thread)
_MIN_CHUNK = 4096


def _solve_rows_gtsam(robot: Robot, Z: np.ndarray, termination: Termination, X0: np.ndarray, covariance: bool,
                      loss: RobustLoss = RobustLoss()) -> DKTrajectory:
    """:func:`_solve_rows` by GTSAM: each row's Gauss-Newton steps are GTSAM's solves of its
    ``JacobianFactor`` (robust loss: its CustomFactor graph), from its own guess
    (:func:`cablepose.solvers.dk.solve_sample` with ``engine="gtsam"``; no warm start)."""
    from cablepose.solvers.dk import DKTrajectory as _T
    from cablepose.solvers.dk import solve_sample

    results = [solve_sample(robot, Z[i], X0[i], termination, covariance=covariance, loss=loss, engine="gtsam")
               for i in range(Z.shape[0])]
    if not results:
        return _solve_rows(robot, Z, termination, X0, covariance, loss, "numpy")
    return _attach(_T.from_results(results), None)


def _solve_rows_compiled(robot: Robot, Z: np.ndarray, termination: Termination, X0: np.ndarray, covariance: bool,
                         workers: int = 1) -> DKTrajectory:
    """:func:`_solve_rows` by the compiled kernel (no robust loss), with its least-squares
    diagnostics: the outputs are allocated once for all N rows and ``workers`` threads each fill
    a contiguous chunk of them in place (the kernel holds no GIL and no temporaries per row)."""
    from cablepose.solvers.kernels import allocate_rows, gauss_newton_rows

    N, m = Z.shape
    Z = np.ascontiguousarray(Z, dtype=float)
    X0 = np.ascontiguousarray(X0, dtype=float)
    g = allocate_rows(N, m, diagnostics=True)
    n_chunks = max(1, min(int(workers), N // _MIN_CHUNK))
    edges = np.linspace(0, N, n_chunks + 1).astype(int)
    chunks = [slice(a, b) for a, b in zip(edges[:-1], edges[1:])]

    def run(sl: slice) -> None:
        gauss_newton_rows(robot, Z[sl], termination, X0[sl], covariance, diagnostics=True,
                          out={k: v[sl] for k, v in g.items()})

    if len(chunks) == 1:
        run(chunks[0])
    else:
        # fault the fresh pages in here, once: threads first-touching the same new (transparent
        # huge page) memory at once stalled each other (73,891 rows, 2 threads, 12 runs: median
        # 1.18, worst 2.99 us/pose; pre-faulted 1.25, worst 1.63; one thread 1.78)
        for v in g.values():
            v.fill(0)
        with ThreadPoolExecutor(len(chunks)) as pool:
            list(pool.map(run, chunks))
    return _finish(robot, Z, termination, g["xyz_rpy"], g["code"], g["iterations"], g["cost"], g["grad_norm"],
                   g["step_norm"], g["condition"], g["covariance"], g["residuals"], {k: g[k] for k in _DIAG_KEYS})


def _finish(robot: Robot, Z: np.ndarray, termination: Termination, X_out, code_out, iterations, cost, grad_norm,
            step_norm, condition, cov_out, res_out, diag: dict | None) -> DKTrajectory:
    """The DKTrajectory of solved rows: statuses from the codes, a message on every unsolved row."""
    N = len(code_out)
    status = _STATUSES[code_out]
    message = np.full(N, "", dtype=object)
    for i in np.flatnonzero(code_out > _LAST_OK):
        st = status[i]
        if st is Status.NONFINITE_MEASUREMENT:
            message[i] = f"{robot.channel_names[int(np.flatnonzero(np.isinf(Z[i]))[0])]} is infinite"
        elif st is Status.TOO_FEW_MEASUREMENTS:
            message[i] = f"{int(np.isfinite(Z[i]).sum())} residuals, need at least 6"
        elif st is Status.RANK_DEFICIENT:
            message[i] = f"whitened Jacobian condition number {condition[i]:.3g} > {termination.max_condition:g}"
        elif st is Status.INVALID_GEOMETRY:
            message[i] = "an attachment point is inside a pulley circle or pitch is +-90 deg"
        elif st is Status.MAX_ITERATIONS:
            message[i] = "iteration limit reached"
        elif st is Status.DIVERGED:
            message[i] = f"position left the {termination.max_position_m:g} m bound"
        elif st is Status.POORLY_DETERMINED:
            d = np.diag(cov_out[i])
            message[i] = (f"converged but poorly determined: position std {100 * np.sqrt(d[3:].sum()):.3g} cm, "
                          f"rotation std {np.rad2deg(np.sqrt(d[:3].sum())):.3g} deg")
    return _attach(DKTrajectory(X_out, status, iterations, cost, grad_norm, step_norm, condition, cov_out, res_out,
                                message), diag)
