"""Sliding-window smoothing with ``gtsam.IncrementalFixedLagSmoother``.

Streaming: :class:`SlidingWindow` takes one sample at a time and returns the current estimate
of that sample's pose (a filtered estimate). Offline: :func:`run_window` feeds a whole log
and reports, for every row, the estimate of its pose just before it leaves the window (a
fixed-lag smoothed estimate); rows still in the window at the end take the final estimate.

Each sample adds one :class:`~cablepose.factors.PoseMeasurementFactor` (its available
channels) and the motion prior's ``BetweenFactorPose3`` to the previous pose; the first
pose after a (re)start gets a weak prior. Late or out-of-order samples are rejected with a
reason before they reach the smoother (a factor on a marginalized key would raise). If the
smoother raises, it is restarted from the last good pose and the run goes on.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import gtsam
import numpy as np

from cablepose.factors import sample_factor

from cablepose.solvers.dk import solve_sample
from cablepose.models.measurements import PoseModelCache, sensor_mask
from cablepose.smoothing.motion import MotionPrior, between_factor
from cablepose.models.robot import Robot
from cablepose.models.rotations import pose_from_xyz_rpy, xyz_rpy_from_pose
from cablepose.smoothing.smoother import SmoothResult, measurement_residuals
from cablepose.solvers.termination import PAPER_INITIAL_GUESS, Status, Termination, paper_setting

__all__ = ["WindowUpdate", "SlidingWindow", "run_window"]

_NAN6 = np.full(6, np.nan)


@dataclass(frozen=True, eq=False)
class WindowUpdate:
    t: float
    key: int | None  # None when the sample was rejected
    xyz_rpy: np.ndarray  # the current estimate of this sample's pose (NaN when rejected)
    status: Status
    message: str = ""


class SlidingWindow:
    """Fixed-lag smoother over the last ``lag_s`` seconds, fed one sample at a time."""

    def __init__(
        self,
        robot: Robot,
        lag_s: float = 1.0,
        *,
        prior: MotionPrior = MotionPrior(),
        sensors: str | None = None,
        initial=PAPER_INITIAL_GUESS,
        init_termination: Termination | None = None,
        relinearize_threshold: float = 0.01,
        relinearize_skip: int = 1,
        wildfire_threshold: float = 0.0,
        anchor_sigma: float = 1.0,
    ):
        if not lag_s > 0:
            raise ValueError(f"lag_s: must be > 0, got {lag_s}")
        self.robot = robot
        self.lag_s = float(lag_s)
        self.prior = prior
        self.mask = None if sensors is None else sensor_mask(robot, sensors)
        self.init_termination = init_termination or paper_setting("B-3sigma", robot)
        self.anchor_sigma = anchor_sigma
        self._params = gtsam.ISAM2Params()
        self._params.setRelinearizeThreshold(relinearize_threshold)
        self._params.relinearizeSkip = relinearize_skip
        gn = gtsam.ISAM2GaussNewtonParams()
        gn.setWildfireThreshold(wildfire_threshold)  # propagate every update of the linear delta
        self._params.setOptimizationParams(gn)
        self._cache = PoseModelCache(robot, size=64)
        self._guess = pose_from_xyz_rpy(np.asarray(initial, dtype=float))
        self._next_key = 0
        self._last_t: float | None = None
        self.restarts = 0
        self.reset()

    # -- state -----------------------------------------------------------------------------
    def reset(self, initial=None) -> None:
        """Start afresh (keeps the time of the last accepted sample, so order is still enforced)."""
        if initial is not None:
            self._guess = pose_from_xyz_rpy(np.asarray(initial, dtype=float)) if not isinstance(initial, gtsam.Pose3) else initial
        self._smoother = gtsam.IncrementalFixedLagSmoother(self.lag_s, self._params)
        self._prev: tuple[int, float, gtsam.Pose3] | None = None  # key, t, estimate of the newest pose

    def estimate(self, key: int) -> np.ndarray:
        """Current estimate [x, y, z, roll, pitch, yaw] of a key still in the window."""
        return xyz_rpy_from_pose(self._smoother.calculateEstimatePose3(key))

    def covariance(self, key: int) -> np.ndarray:
        """Marginal covariance (6, 6) of a key still in the window (tangent [omega, v])."""
        return np.array(self._smoother.marginalCovariance(key))

    # -- one sample ------------------------------------------------------------------------
    def add(self, t: float, measurement) -> WindowUpdate:
        """Add the sample taken at ``t`` (s) with ``measurement`` (m,) in channel order (NaN = missing)."""
        t = float(t)
        if not np.isfinite(t):
            return WindowUpdate(t, None, _NAN6.copy(), Status.REJECTED, "time is not finite")
        if self._last_t is not None and t <= self._last_t:
            return WindowUpdate(t, None, _NAN6.copy(), Status.REJECTED,
                                f"out of order: t = {t!r} s is not after the last sample's {self._last_t!r} s")
        z = np.array(measurement, dtype=float)
        if z.shape != (self.robot.n_channels,):
            raise ValueError(f"measurement: expected {self.robot.n_channels} values in channel order, got {z.shape}")
        if self.mask is not None:
            z[~self.mask] = np.nan
        msg = ""
        if np.isinf(z).any():
            msg = "infinite reading(s) dropped"
            z[np.isinf(z)] = np.nan
        try:
            update = self._add(t, z, msg)
        except Exception as exc:  # the smoother raised: restart from the last good pose
            self.restarts += 1
            last = self._prev[2] if self._prev is not None else self._guess
            self.reset(last)
            try:
                update = self._add(t, z, f"smoother restarted after a fault ({type(exc).__name__}: {exc})")
            except Exception as exc2:
                self.reset(last)
                return WindowUpdate(t, None, _NAN6.copy(), Status.SOLVER_ERROR, f"{type(exc2).__name__}: {exc2}")
        self._last_t = t
        return update

    def _add(self, t: float, z: np.ndarray, msg: str) -> WindowUpdate:
        key = self._next_key
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        ch = np.flatnonzero(np.isfinite(z))
        if self._prev is None:
            guess = self._guess
            if ch.size >= 6:
                res = solve_sample(self.robot, z, guess, self.init_termination, cache=self._cache, covariance=False)
                if res.ok:
                    guess = res.world_T_platform
            graph.add(gtsam.PriorFactorPose3(key, guess, gtsam.noiseModel.Isotropic.Sigma(6, self.anchor_sigma)))
        else:
            pk, pt, ppose = self._prev
            guess = ppose
            graph.add(between_factor(pk, key, t - pt, self.prior))
        has = ch.size > 0
        if has:
            _, _, valid = self._cache.evaluate(guess)
            if not valid[ch].all():
                has = False
                msg = msg or "measurement dropped: the model is invalid at the predicted pose"
        if has:
            graph.add(sample_factor(key, self.robot, z, self._cache))
        values.insert(key, guess)
        self._smoother.update(graph, values, {key: t})
        pose = gtsam.Pose3(self._smoother.calculateEstimatePose3(key))
        self._next_key += 1
        self._prev = (key, t, pose)
        status = Status.SMOOTHED if has else Status.BRIDGED
        if not has and not msg:
            msg = "no measurement: pose from the motion prior"
        return WindowUpdate(t, key, xyz_rpy_from_pose(pose), status, msg)

    def flush(self, iterations: int = 3) -> None:
        """Let iSAM2 relinearize the window a few more times (no new factors)."""
        for _ in range(iterations):
            self._smoother.update()


def run_window(
    robot: Robot,
    t,
    measurements,
    lag_s: float = 1.0,
    *,
    prior: MotionPrior = MotionPrior(),
    sensors: str | None = None,
    initial=PAPER_INITIAL_GUESS,
    progress: bool = False,
    covariance: bool = True,
    **window_options,
) -> SmoothResult:
    """Offline sliding window over a log: every row gets its fixed-lag smoothed estimate and
    (with ``covariance``) the smoother's marginal covariance of that pose at the same moment."""
    t = np.asarray(t, dtype=float)
    Z = np.asarray(measurements, dtype=float)
    N, m = Z.shape
    win = SlidingWindow(robot, lag_s, prior=prior, sensors=sensors, initial=initial, **window_options)
    X = np.full((N, 6), np.nan)
    cov = np.full((N, 6, 6), np.nan)
    status = np.empty(N, dtype=object)
    message = np.full(N, "", dtype=object)
    row_of_key: dict[int, int] = {}
    rows = range(N)
    if progress:
        from tqdm import tqdm

        rows = tqdm(rows, desc="window", unit="sample", mininterval=0.5)
    pending: deque[tuple[int, float]] = deque()  # keys not yet finalized
    restarts_seen = 0
    for i in rows:
        up = win.add(t[i], Z[i])
        if win.restarts != restarts_seen:  # keys of the previous smoother keep their last estimates
            pending.clear()
            restarts_seen = win.restarts
        status[i], message[i] = up.status, up.message
        if up.key is None:
            continue
        row_of_key[up.key] = i
        X[i] = up.xyz_rpy
        pending.append((up.key, up.t))
        dt_next = (t[i + 1] - t[i]) if i + 1 < N else 0.0
        while pending and pending[0][1] < t[i] + dt_next - lag_s:
            k, _ = pending.popleft()
            X[row_of_key[k]] = win.estimate(k)
            if covariance:
                cov[row_of_key[k]] = win.covariance(k)
    win.flush()
    for k, _ in pending:
        X[row_of_key[k]] = win.estimate(k)
        if covariance:
            cov[row_of_key[k]] = win.covariance(k)
    r, cost = measurement_residuals(robot, X, Z if win.mask is None else np.where(win.mask, Z, np.nan))
    return SmoothResult(X, status, np.zeros(N, dtype=int), cov, r, cost, message,
                        f"sliding window, lag {lag_s:g} s, {win.restarts} restart(s)")
