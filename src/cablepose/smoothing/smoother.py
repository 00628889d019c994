"""Whole-trajectory smoothing: one factor graph over every sample.

Each sample with measurements gets one :class:`~cablepose.factors.PoseMeasurementFactor`
(all its available channels); consecutive poses are linked by the motion prior
(:mod:`cablepose.smoothing.motion`). Samples without usable measurements are bridged by the prior.
Gauss-Newton is driven from Python (GTSAM's optimizers copy the whole Values for every Python
callback, see GTSAM_NOTES): ``graph.linearize`` / ``optimize`` / ``retract``, with step
halving when the error does not decrease. Before each linearization the model is evaluated
for every pose at once (vectorized) into the factors' shared cache, so each callback is a
lookup. Started from batch DK.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import gtsam
import numpy as np

from cablepose.factors import InvalidGeometryError, sample_factor

from cablepose.solvers.dk import measurement_matrix_mask
from cablepose.models.measurements import PoseModelCache, predict, residuals
from cablepose.smoothing.motion import MotionPrior, motion_factors
from cablepose.models.robot import Robot
from cablepose.models.rotations import pose_from_xyz_rpy, rotation_from_rpy, rpy_from_rotation, wrap_angle
from cablepose.solvers.termination import PAPER_INITIAL_GUESS, Status, Termination, paper_setting

__all__ = ["SmoothResult", "smooth_trajectory", "measurement_factors", "measurement_residuals", "pose_matrices",
           "interpolate_failed"]


@dataclass(frozen=True, eq=False)
class SmoothResult:
    xyz_rpy: np.ndarray  # (N, 6)
    status: np.ndarray  # (N,) Status: SMOOTHED where the sample had measurements, BRIDGED otherwise
    iterations: np.ndarray  # (N,) Gauss-Newton iterations of the whole solve
    covariance: np.ndarray  # (N, 6, 6) marginal covariances (tangent [omega, v]); NaN unless requested
    residuals: np.ndarray  # (N, m) at the estimate, NaN where not measured
    cost: np.ndarray  # (N,) measurement part of the error per sample
    message: np.ndarray  # (N,)
    stop_reason: str
    error_history: list = field(default_factory=list)

    @property
    def ok(self) -> np.ndarray:
        return np.array([s.ok for s in self.status], dtype=bool)


def measurement_factors(robot: Robot, Z: np.ndarray, cache: PoseModelCache, key0: int = 0):
    """One PoseMeasurementFactor per row with finite measurements. Returns (graph, has (N,),
    messages (N,)); infinite readings are dropped and said so."""
    graph = gtsam.NonlinearFactorGraph()
    N = Z.shape[0]
    finite = np.isfinite(Z)
    has = finite.any(axis=1)
    msg = np.full(N, "", dtype=object)
    for i in np.flatnonzero(np.isinf(Z).any(axis=1)):
        msg[i] = "infinite reading(s) dropped: " + ", ".join(np.array(robot.channel_names)[np.isinf(Z[i])])
    for i in np.flatnonzero(has):
        graph.add(sample_factor(key0 + int(i), robot, Z[i], cache))
    return graph, has, msg


def pose_matrices(values: gtsam.Values) -> np.ndarray:
    """(N, 4, 4) matrices of all Pose3 in ``values`` in key order (as Pose3.matrix() gives them)."""
    E = gtsam.utilities.extractPose3(values)
    M = np.zeros((E.shape[0], 4, 4))
    M[:, :3, :3] = E[:, :9].reshape(-1, 3, 3)
    M[:, :3, 3] = E[:, 9:]
    M[:, 3, 3] = 1.0
    return M


def measurement_residuals(robot: Robot, xyz_rpy: np.ndarray, Z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Residuals r = h - z (N, m) at estimated poses (NaN where not measured or not solved) and
    each row's measurement cost 1/2 r^T Q^-1 r (eq. 7)."""
    X = np.asarray(xyz_rpy, dtype=float)
    Zf = np.where(np.isfinite(Z), Z, np.nan)
    r = np.full(Zf.shape, np.nan)
    ok = np.isfinite(X).all(axis=1)
    if ok.any():
        h = predict(robot, rotation_from_rpy(X[ok, 3:]), X[ok, :3], jacobians=False).h
        r[ok] = residuals(robot, h, Zf[ok])
    rw = np.where(np.isfinite(r), r / robot.channel_std, 0.0)
    return r, 0.5 * (rw * rw).sum(axis=1)


def interpolate_failed(X: np.ndarray, good: np.ndarray, fallback=PAPER_INITIAL_GUESS) -> np.ndarray:
    """Fill rows that are not ``good`` by linear interpolation over the good rows (yaw unwrapped)."""
    X = np.array(X, dtype=float)
    if good.all():
        return X
    if not good.any():
        return np.tile(np.asarray(fallback, dtype=float), (X.shape[0], 1))
    rows = np.arange(X.shape[0])
    G = X[good].copy()
    G[:, 3:] = np.unwrap(G[:, 3:], axis=0)
    out = np.stack([np.interp(rows, rows[good], G[:, j]) for j in range(6)], axis=1)
    out[:, 3:] = wrap_angle(out[:, 3:])
    return out


def smooth_trajectory(
    robot: Robot,
    t,
    measurements,
    *,
    prior: MotionPrior = MotionPrior(),
    initial=None,
    sensors: str | None = None,
    init_termination: Termination | None = None,
    max_iterations: int = 20,
    rel_tol: float = 1e-6,
    step_tol: float = 1e-8,
    marginals: bool = False,
    progress: bool = False,
) -> SmoothResult:
    """Smooth the whole trajectory. ``initial``: (N, 6) starting poses, or None for batch DK
    (``init_termination``, default Algorithm 2 (3 sigma)) with failed rows interpolated."""
    from cablepose.solvers.batch import solve_batch

    t = np.asarray(t, dtype=float)
    Z = measurement_matrix_mask(robot, measurements, sensors)
    N, m = Z.shape
    if t.shape != (N,):
        raise ValueError(f"t: expected {N} sample times, got shape {t.shape}")
    if N > 1 and not np.all(np.diff(t) > 0):
        raise ValueError("t: sample times must be strictly increasing")
    if initial is None:
        term = init_termination or paper_setting("B-3sigma", robot)
        dk = solve_batch(robot, np.where(np.isinf(Z), np.nan, Z), term, covariance=False)
        X0 = interpolate_failed(dk.xyz_rpy, dk.ok)
    else:
        X0 = np.asarray(initial, dtype=float)
        if X0.shape != (N, 6):
            raise ValueError(f"initial: expected ({N}, 6), got {X0.shape}")
    cache = PoseModelCache(robot, size=None)
    Zs = np.where(np.isinf(Z), np.nan, Z)
    # a sample whose model is invalid at its starting pose cannot enter the graph: bridge it
    start_valid = predict(robot, rotation_from_rpy(X0[:, 3:]), X0[:, :3], jacobians=False).valid
    bad_start = (~start_valid & np.isfinite(Zs)).any(axis=1)
    Zg = Z.copy()
    Zg[bad_start] = np.nan
    graph, has, message = measurement_factors(robot, Zg, cache)
    for i in np.flatnonzero(bad_start):
        message[i] = "measurement dropped: the model is invalid at the starting pose"
    graph.push_back(motion_factors(t, prior))
    # a very weak prior on the first pose fixes the gauge if no sample measures enough
    graph.add(gtsam.PriorFactorPose3(0, pose_from_xyz_rpy(X0[0]), gtsam.noiseModel.Isotropic.Sigma(6, 10.0)))
    values = gtsam.Values()
    for k in range(N):
        values.insert(k, pose_from_xyz_rpy(X0[k]))
    ordering = gtsam.Ordering()
    for k in range(N):
        ordering.push_back(k)  # a chain: the natural order has no fill-in beyond the band

    def error_at(vals: gtsam.Values) -> float:
        cache.clear()
        cache.prefill(pose_matrices(vals))
        try:
            return float(graph.error(vals))
        except (InvalidGeometryError, RuntimeError):
            return float("inf")

    err = error_at(values)
    history = [err]
    it = 0
    stop = "iteration limit"
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=max_iterations, desc="smooth", unit="iter")
    try:
        if not np.isfinite(err):
            stop = "invalid geometry at the initial poses"
        while np.isfinite(err) and it < max_iterations:
            gfg = graph.linearize(values)
            delta = gfg.optimize(ordering)
            alpha, accepted = 1.0, False
            for _ in range(10):
                step = delta if alpha == 1.0 else delta.scale(alpha)
                cand = values.retract(step)
                new_err = error_at(cand)
                if new_err <= err:
                    accepted = True
                    break
                alpha *= 0.5
            if not accepted:
                error_at(values)  # restore the cache for the current values
                stop = "no error decrease along the step"
                break
            it += 1
            rel = (err - new_err) / max(err, 1e-300)
            max_step = float(np.abs(delta.vector()).max()) * alpha if delta.size() else 0.0
            values, err = cand, new_err
            history.append(err)
            if bar is not None:
                bar.update(1)
                bar.set_postfix(error=f"{err:.6g}")
            if rel < rel_tol or max_step < step_tol:
                stop = "converged"
                break
    finally:
        if bar is not None:
            bar.close()

    M = pose_matrices(values)
    X = np.concatenate([M[:, :3, 3], rpy_from_rotation(M[:, :3, :3])], axis=1)
    r, cost = measurement_residuals(robot, X, Zs)
    cov = np.full((N, 6, 6), np.nan)
    if marginals:
        marg = gtsam.Marginals(graph, values)
        for k in range(N):
            cov[k] = marg.marginalCovariance(k)
    status = np.array([Status.SMOOTHED if h else Status.BRIDGED for h in has], dtype=object)
    for i in np.flatnonzero(~has):
        message[i] = message[i] or "no measurement: pose from the motion prior"
    return SmoothResult(X, status, np.full(N, it), cov, r, cost, message, stop, history)
