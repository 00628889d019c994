"""Shared graph building for the smoothers: vectorized measurement linearization, robust
losses, Gauss-Newton driven from Python (paper eqs. 6-12 over many samples).

All measurement factors of a trajectory are linearized in ONE vectorized model call
(:func:`cablepose.models.measurements.predict`) and handed to GTSAM as whitened
``gtsam.JacobianFactor(pose_key, A, b, Unit)`` factors of a ``GaussianFactorGraph``; the motion
prior stays a graph of C++ factors (:mod:`cablepose.smoothing.motion`) that GTSAM linearizes.
No Python callback runs inside GTSAM. The ``CustomFactor`` path
(:func:`reference_graph`, :mod:`cablepose.factors`) is the reference and is tested equal.

Robust losses are applied per channel exactly as GTSAM's ``noiseModel.Robust`` does for a
one-channel factor (``mEstimator`` reweighting of the whitened system, IRLS): with the
whitened residual u_i = r_i / sigma_i and the M-estimator weight w(u_i), the channel's row of
A and b is scaled by sqrt(w(u_i)), and the channel's error is the loss rho(u_i). A per-channel
robust factor means one bad channel does not down-weight the rest of its sample (a ``Robust``
model on a bundled factor would: it reweights the whole block by the norm of its error).

Building blocks for other graphs (the sliding window, self-calibration):
- :func:`linearize_measurements` returns per-sample whitened (A_pose, b) blocks and the row
  scales that whiten any extra Jacobian columns (e.g. calibration parameters),
- :func:`add_measurement_factors` adds them to a ``GaussianFactorGraph`` under any pose keys,
  with up to two extra keys per factor (``extra=[(keys, M), ...]``, M the raw dr/dparam),
- :func:`gauss_newton` is the step-controlled loop over any (linearize, cost) pair.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from typing import Callable

import gtsam
import numpy as np

from cablepose.models.measurements import predict
from cablepose.models.robot import Robot
from cablepose.models.rotations import wrap_angle
from cablepose.solvers.robust import RobustLoss, as_loss

__all__ = [
    "LinearizedMeasurements",
    "linearize_measurements",
    "add_measurement_factors",
    "pose_matrices",
    "SolveReport",
    "gauss_newton",
    "reference_graph",
    "unit_noise",
]

#: A full Gauss-Newton step whose cost change is below this (relative) is at round-off level.
ROUNDOFF = 1e-12


@functools.lru_cache(maxsize=64)
def unit_noise(dim: int) -> gtsam.noiseModel.Unit:
    """Shared unit noise model (the linear factors are whitened already)."""
    return gtsam.noiseModel.Unit.Create(int(dim))


@dataclass(frozen=True, eq=False)
class LinearizedMeasurements:
    """Whitened, robust-reweighted measurement blocks of K samples.

    Row k is sample ``rows[k]``; columns are the channels ``channels`` (the channels used by
    any sample). Unused (missing, dropped) channels of a row have zero rows in A and b.
    The linear factor of row k is 1/2 ||A_k dxi - b_k||^2 with dxi the pose tangent [omega, v],
    which equals GTSAM's linearization of per-channel factors with a ``Robust`` noise model.
    """

    rows: np.ndarray  # (K,) sample indices
    channels: np.ndarray  # (c,) channel indices
    A: np.ndarray | None  # (K, c, 6) sqrt(w) J / sigma (None without Jacobians)
    b: np.ndarray  # (K, c) -sqrt(w) u
    row_scale: np.ndarray  # (K, c) sqrt(w) / sigma (0 unused): whitens extra raw Jacobian columns
    u: np.ndarray  # (K, c) whitened residual r / sigma, NaN where unused
    weight: np.ndarray  # (K, c) IRLS weight, 0 where unused
    used: np.ndarray  # (K, c) bool
    valid: np.ndarray  # (K,) the model is valid on every used channel
    cost: np.ndarray  # (K,) sum of rho(u) over the used channels (inf where not valid)
    residuals: np.ndarray  # (K, c) r = h - z (m, rad), NaN where unused

    @property
    def total_cost(self) -> float:
        return float(self.cost.sum())


def pose_matrices(values: gtsam.Values, keys=None) -> np.ndarray:
    """(N, 4, 4) matrices of the Pose3 in ``values`` (all, in key order, or those of ``keys``);
    ``values`` may also be a :class:`cablepose.smoothing.chain.ChainValues`."""
    if hasattr(values, "matrices"):
        M = values.matrices()
        return M if keys is None else M[np.asarray(keys) // 2]
    if keys is None:
        E = gtsam.utilities.extractPose3(values)
        M = np.zeros((E.shape[0], 4, 4))
        M[:, :3, :3] = E[:, :9].reshape(-1, 3, 3)
        M[:, :3, 3] = E[:, 9:]
        M[:, 3, 3] = 1.0
        return M
    return np.array([values.atPose3(int(k)).matrix() for k in keys]).reshape(-1, 4, 4)


def linearize_measurements(
    robot: Robot,
    world_T_platform: np.ndarray,
    Z: np.ndarray,
    *,
    loss: RobustLoss | str | None = None,
    rows: np.ndarray | None = None,
    jacobians: bool = True,
    std: np.ndarray | None = None,
) -> LinearizedMeasurements:
    """Linearize the measurements of many samples in one vectorized model call (eq. 6).

    ``world_T_platform`` (K, 4, 4) poses of the samples ``rows`` (default 0..K-1); ``Z``
    (K, m) their measurements in channel order, NaN = missing or dropped (non-finite values
    are treated as missing). ``std``: (m,) or (K, m) channel standard deviations (default the
    robot's). Residuals r = h - z with angles wrapped; u = r / sigma; IRLS weights w(u) of
    ``loss``. Rows whose model is invalid on a used channel get ``valid`` False, cost inf and
    zero blocks."""
    L = as_loss(loss)
    M = np.asarray(world_T_platform, dtype=float).reshape(-1, 4, 4)
    Z = np.asarray(Z, dtype=float)
    K = M.shape[0]
    if Z.shape != (K, robot.n_channels):
        raise ValueError(f"Z: expected ({K}, {robot.n_channels}), got {Z.shape}")
    used_all = np.isfinite(Z)
    channels = np.flatnonzero(used_all.any(axis=0))
    used = used_all[:, channels]
    sig = robot.channel_std if std is None else np.asarray(std, dtype=float)
    sig = np.broadcast_to(sig, Z.shape)[:, channels]
    pred = predict(robot, M[:, :3, :3], M[:, :3, 3], jacobians=jacobians)
    h = pred.h[:, channels]
    r = h - Z[:, channels]
    ang = robot.angle_channels[channels]
    r[:, ang] = wrap_angle(r[:, ang])
    valid = np.where(used, pred.valid[:, channels], True).all(axis=1)
    ok = used & valid[:, None]
    u = np.where(ok, r / sig, np.nan)
    uz = np.where(ok, u, 0.0)
    w = np.where(ok, L.weight(uz), 0.0)
    sw = np.sqrt(w)
    cost = np.where(ok, L.rho(uz), 0.0).sum(axis=1)
    cost[~valid] = np.inf
    row_scale = sw / sig
    b = -sw * uz
    A = None
    if jacobians:
        A = pred.J[:, channels] * row_scale[..., None]
    r = np.where(ok, r, np.nan)
    rws = np.arange(K) if rows is None else np.asarray(rows, dtype=np.intp)
    return LinearizedMeasurements(rws, channels, A, b, row_scale, u, w, ok, valid, cost, r)


def add_measurement_factors(
    gfg: gtsam.GaussianFactorGraph,
    lin: LinearizedMeasurements,
    keys,
    *,
    extra=None,
    compact: bool = True,
) -> int:
    """Add one whitened ``JacobianFactor`` per row of ``lin`` (rows with a used channel and a
    valid model) on pose key ``keys[k]``. Returns the number of factors added.

    ``extra``: up to two ``(extra_keys, M)`` pairs: ``extra_keys`` an int or (K,) ints, ``M``
    (K, c, d) the raw (unwhitened) Jacobian of the residuals r w.r.t. that variable (for
    example -I columns of calibration offsets); they are whitened and reweighted here with
    ``lin.row_scale``. ``compact``: leave the zero rows of unused channels out of each factor.
    """
    keys = np.broadcast_to(np.asarray(keys, dtype=np.int64), lin.rows.shape)
    ex = []
    for ek, Mx in (extra or []):
        Mx = np.asarray(Mx, dtype=float)
        if Mx.ndim != 3 or Mx.shape[:2] != lin.b.shape:
            raise ValueError(f"extra Jacobian: expected ({lin.b.shape[0]}, {lin.b.shape[1]}, d), got {Mx.shape}")
        ex.append((np.broadcast_to(np.asarray(ek, dtype=np.int64), lin.rows.shape), Mx * lin.row_scale[..., None]))
    if len(ex) > 2:
        raise ValueError("add_measurement_factors: at most two extra keys per factor")
    A, b = lin.A, lin.b
    active = lin.valid & lin.used.any(axis=1)
    full = lin.used.all(axis=1)
    count = 0
    c = lin.channels.size
    for k in np.flatnonzero(active):
        if compact and not full[k]:
            sel = np.flatnonzero(lin.used[k])
            Ak, bk, exk = A[k, sel], b[k, sel], [(kk[k], Mx[k, sel]) for kk, Mx in ex]
            model = unit_noise(sel.size)
        else:
            Ak, bk, exk = A[k], b[k], [(kk[k], Mx[k]) for kk, Mx in ex]
            model = unit_noise(c)
        if not exk:
            gfg.add(gtsam.JacobianFactor(int(keys[k]), Ak, bk, model))
        elif len(exk) == 1:
            gfg.add(gtsam.JacobianFactor(int(keys[k]), Ak, int(exk[0][0]), exk[0][1], bk, model))
        else:
            gfg.add(gtsam.JacobianFactor(int(keys[k]), Ak, int(exk[0][0]), exk[0][1], int(exk[1][0]), exk[1][1],
                                         bk, model))
        count += 1
    return count


@dataclass
class SolveReport:
    """How a Gauss-Newton solve ended. ``stop_reason`` is one of: ``converged (relative
    decrease < rel_tol)``, ``converged (step < step_tol)``, ``converged (cost change at
    round-off level)`` (no step lowers the cost, and the full step changes it by less than
    :data:`ROUNDOFF` relative), ``iteration limit``, ``no error decrease along the step``,
    ``invalid geometry at the initial values``, ``linear solve failed: ...`` (GTSAM found the
    linear system indeterminate; ``failed`` is then True)."""

    iterations: int = 0
    stop_reason: str = ""
    converged: bool = False
    error_history: list = field(default_factory=list)
    #: the Gaussian Bayes net of the last linearization (sequential elimination in ``ordering``;
    #: None without an ordering): at the final values, or one converged step before them
    bayes_net: object = None

    @property
    def failed(self) -> bool:
        return self.stop_reason.startswith("linear solve failed")


def gauss_newton(
    values: gtsam.Values,
    linearize: Callable[[gtsam.Values], gtsam.GaussianFactorGraph],
    cost: Callable[[gtsam.Values], float],
    ordering: gtsam.Ordering | None = None,
    *,
    solve: Callable | None = None,
    max_iterations: int = 20,
    rel_tol: float = 1e-6,
    step_tol: float = 1e-8,
    max_halvings: int = 10,
    progress: bool = False,
    desc: str = "smooth",
    decrement_tol: float = 0.0,
    decrement_spread: float = 0.0,
    spread_tol: float = 0.0,
    spread_predicted: float = 0.0,
) -> tuple[gtsam.Values, SolveReport]:
    """Gauss-Newton with step halving, driven from Python (GTSAM's optimizers would copy the
    Values for every Python callback, see GTSAM_NOTES).

    Each iteration: ``gfg = linearize(values)``, ``delta`` from its sequential elimination in
    ``ordering`` (GTSAM's COLAMD and multifrontal elimination when ``ordering`` is None), then the
    largest of 1, 1/2, 1/4, ... (``max_halvings`` halvings) whose ``cost(values.retract(a
    delta))`` does not exceed the current cost is accepted. Stopping rule, checked after each
    accepted step: the relative cost decrease is below ``rel_tol``, or the largest step
    component (rad, m, rad/s, m/s) is below ``step_tol``; otherwise ``max_iterations``.
    A step that no halving makes acceptable stops the solve at the current values (converged
    if the full step changed the cost only at round-off level). ``cost``
    returns inf where the model is invalid. Robust losses: ``linearize`` recomputes the IRLS
    weights at each iterate, as GTSAM does.

    ``solve``: another linear solver, ``solve(linear_system) -> (delta, factorization)`` with
    ``delta`` an (N, s) array and ``values.retract(delta, alpha)`` (e.g.
    :class:`cablepose.smoothing.chain.ChainProblem` and ``ChainValues``); it raises
    ``RuntimeError`` on an indeterminate system. ``SolveReport.bayes_net`` then holds its
    factorization.

    ``decrement_tol`` > 0: a step that no halving makes acceptable while the linear model's
    predicted decrease (g^T delta / 2, the Newton decrement) is at most this is convergence
    (the cost cannot drop by a statistically meaningful amount; where the residuals are strongly
    curved the Gauss-Newton step is then too long to be accepted, e.g. the dynamics factor).

    ``spread_tol`` > 0: an accepted step that lowered the cost by at most ``spread_tol`` times
    the cost's statistical spread sqrt(2 cost) also ends the solve (converged): further
    decreases are below what the data can tell apart (e.g. 0.1: a tenth of the chi-square's std).
    ``spread_predicted`` > 0 (with ``decrement_tol`` > 0): only if that step's linear model also
    predicted a decrease of at most ``spread_predicted`` sqrt(2 cost) (a small decrease from a
    step the model expected to gain much, e.g. one-sided penalty rows switching on and off, is
    not convergence).
    """
    err = float(cost(values))
    rep = SolveReport(error_history=[err])
    if not np.isfinite(err):
        rep.stop_reason = "invalid geometry at the initial values"
        return values, rep
    rep.stop_reason = "iteration limit"
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=max_iterations, desc=desc, unit="iter")
    try:
        while rep.iterations < max_iterations:
            rep.bayes_net = None  # free the previous linear system before building the next one
            gfg = linearize(values)
            g_rhs = (gfg.rhs() if hasattr(gfg, "rhs") else gfg.g).copy() if decrement_tol > 0 and solve is not None \
                else None
            predicted = None
            try:
                if solve is not None:
                    delta, rep.bayes_net = solve(gfg)
                    del gfg
                    if g_rhs is not None:
                        predicted = 0.5 * float(np.sum(g_rhs * delta))
                # sequential elimination in the given (chain) order is faster than multifrontal here
                elif ordering is not None:
                    rep.bayes_net = gfg.eliminateSequential(ordering)
                    delta = rep.bayes_net.optimize()
                    if decrement_tol > 0:
                        predicted = float(gfg.error(delta.scale(0.0)) - gfg.error(delta))
                    del gfg  # the Bayes net holds what is needed: keep one linear system in memory
                else:
                    delta = gfg.optimize()
                    if decrement_tol > 0:
                        predicted = float(gfg.error(delta.scale(0.0)) - gfg.error(delta))
                    del gfg
            except RuntimeError as exc:  # GTSAM: "Indeterminate linear system"
                first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
                rep.stop_reason = f"linear solve failed: {first}"
                break
            alpha, accepted, full_err = 1.0, False, None
            for _ in range(max_halvings + 1):
                if solve is not None:
                    cand = values.retract(delta, alpha)
                else:
                    cand = values.retract(delta if alpha == 1.0 else delta.scale(alpha))
                new_err = float(cost(cand))
                full_err = new_err if full_err is None else full_err
                if new_err <= err:
                    accepted = True
                    break
                alpha *= 0.5
            if not accepted:
                if abs(full_err - err) <= ROUNDOFF * max(abs(err), 1.0):
                    rep.stop_reason, rep.converged = "converged (cost change at round-off level)", True
                elif predicted is not None and predicted <= max(decrement_tol,
                                                                decrement_spread * math.sqrt(2.0 * max(err, 0.0))):
                    tol = max(decrement_tol, decrement_spread * math.sqrt(2.0 * max(err, 0.0)))
                    rep.stop_reason, rep.converged = f"converged (predicted decrease {predicted:.3g} <= {tol:.3g})", True
                else:
                    rep.stop_reason = "no error decrease along the step"
                break
            rep.iterations += 1
            rel = (err - new_err) / max(err, 1e-300)
            dv = delta if solve is not None else delta.vector()
            max_step = float(np.abs(dv).max()) * alpha if dv.size else 0.0
            values, err = cand, new_err
            rep.error_history.append(err)
            if bar is not None:
                bar.update(1)
                bar.set_postfix(error=f"{err:.6g}")
            if rel < rel_tol:
                rep.stop_reason, rep.converged = "converged (relative decrease < rel_tol)", True
                break
            if (spread_tol > 0 and rep.error_history[-2] - err <= spread_tol * math.sqrt(2.0 * max(err, 0.0))
                    and (spread_predicted <= 0 or predicted is None
                         or predicted <= spread_predicted * math.sqrt(2.0 * max(rep.error_history[-2], 0.0)))):
                rep.stop_reason, rep.converged = (f"converged (decrease {rep.error_history[-2] - err:.3g} <= "
                                                  f"{spread_tol:g} sqrt(2 cost))"), True
                break
            if max_step < step_tol:
                rep.stop_reason, rep.converged = "converged (step < step_tol)", True
                break
    finally:
        if bar is not None:
            bar.close()
    return values, rep


def reference_graph(robot: Robot, Z: np.ndarray, keys, loss: RobustLoss | str | None = None
                    ) -> gtsam.NonlinearFactorGraph:
    """The reference path: one ``PoseMeasurementFactor`` (Python callback) per finite channel
    of every row of ``Z`` on pose key ``keys[k]``, with the robust loss as GTSAM's
    ``noiseModel.Robust``. Slow; for tests."""
    from cablepose.factors import PoseMeasurementFactor
    from cablepose.models.measurements import PoseModelCache

    L = as_loss(loss)
    cache = PoseModelCache(robot, size=8)
    g = gtsam.NonlinearFactorGraph()
    std = robot.channel_std
    for k, key in enumerate(np.asarray(keys)):
        for c in np.flatnonzero(np.isfinite(Z[k])):
            nm = L.noise_model(gtsam.noiseModel.Diagonal.Sigmas(std[[c]]))
            g.add(PoseMeasurementFactor(int(key), robot, [c], [Z[k, c]], [std[c]], cache=cache, noise_model=nm))
    return g
