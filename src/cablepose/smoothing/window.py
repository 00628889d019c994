"""Sliding-window (fixed-lag) smoothing with the WNOA prior, on three engines.

Streaming: :class:`SlidingWindow` takes one sample at a time and returns the current (filtered)
estimate of that sample's pose. Offline: :func:`run_window` feeds a whole log and reports, for
every row, the estimate of its pose just before it leaves the window (fixed-lag smoothed);
rows still in the window at the end take the final estimate.

State of sample k: pose T_k (key ``pose_key(k)``) and body twist varpi_k (``twist_key(k)``),
linked to the previous sample by GTSAM's ``WnoaMotionFactorPose3`` (white noise on
acceleration, :mod:`cablepose.smoothing.motion`), with q fixed per interval when the sample
enters. Samples older than the newest time minus ``lag_s`` leave the window (marginalized).

Engines (``engine=``):

- ``"chain"`` (default when numba is importable): :class:`cablepose.smoothing.window_chain.ChainFixedLag`,
  an incremental fixed-lag smoother on the compiled chain kernels. The window's block-tridiagonal
  Gauss-Newton system is kept factorized forward in time; a new sample refactorizes only the
  tail from the first changed state, the back-substitution gives every state's step, and a
  state whose pose moved more than ``relinearize_tol`` from its linearization point is
  relinearized (its measurement and motion factors linearized again, robust weights included;
  at most ``max_iterations`` relinearize-and-solve cycles per update). States that leave
  leave their exact Schur complement as a dense Gaussian prior on the oldest state. Marginals:
  the chain's backward recursion. GTSAM's factors are re-implemented term for term
  (:mod:`cablepose.smoothing.chain_kernels`, tested equal to GTSAM's linearization). User
  factors on one sample or two consecutive ones are linearized by GTSAM and join the chain.
- ``"gtsam"`` (default without numba): :class:`cablepose.smoothing.window_graph.GtsamFixedLag`,
  the same fixed-lag smoother (:class:`cablepose.smoothing.window_chain.FixedLagSchedule`: the
  same linearization points, relinearization rule, cycles, wildfire rule and marginalization
  time) on GTSAM's factors, linearization and elimination, with GTSAM's partial elimination for
  the marginal (kept as ``LinearContainerFactor`` s) and ``gtsam.Marginals``. It equals the
  chain engine to round-off (tests: poses 5e-16, std 7e-11 relative) and takes user factors on
  any samples in the window.
- ``"isam2"``: ``gtsam.IncrementalFixedLagSmoother``, a different incremental algorithm (its
  own relinearization schedule; it agrees with the others to ~1e-4 m). The measurements of a
  sample are linearized by the shared vectorized model
  (:func:`cablepose.smoothing.graph.linearize_measurements`, eq. 6) at the WNOA prediction
  T_k-1 Exp(dt varpi_k-1) and enter iSAM2 as a whitened ``JacobianFactor`` inside a
  ``LinearContainerFactor``: no Python callback runs inside GTSAM (a callback there receives a
  copy of the whole window's Values). When the updated estimate moves more than
  ``relinearize_tol`` from that point, the factor is linearized again at the estimate and
  swapped in. ``relinearize_threshold``, ``relinearize_skip`` and ``refresh_every`` are its
  options. Known fault: with the swivel and length sensors only (``sensors="sl"``) and a given q it
  restarts on every sample (GTSAM: "Indeterminate linear system", then "key already exists");
  the other engines do not.

All engines judge a sample's status at its WNOA prediction with the same rules.

Noise level: unless the prior gives q, the window starts with a deliberately loose q
(:data:`START_PSD`, a fast swing's level: it smooths little rather than lags) and re-estimates
q every ``psd_update_s`` from batch DK of the last ``psd_history_s`` of samples
(:func:`cablepose.smoothing.psd.estimate_wnoa_psd`, type-II maximum likelihood). It
re-estimates at once when the measurements stop fitting the prediction (the mean whitened
innovation over the last ``alarm_samples`` exceeds ``alarm_chi2`` per channel): motion that
changes character (quasi-static, then a swing) is followed within a fraction of a second.

Statuses: ``smoothed`` (the sample's own measurements determine the pose: >= 6 residuals and
a whitened Jacobian with condition number below the limit), ``prior_only`` (measured, but
not enough to determine the pose; the pose leans on the prior, the std says how much),
``bridged`` (no usable measurement), ``rejected`` (late or out-of-order). Late samples are
rejected before they reach the smoother (a factor on a marginalized key would raise). If the
smoother raises (e.g. an indeterminate linear system: a pivot of the chain's Cholesky below
``MIN_PIVOT``), it restarts from the last good state and the run goes on.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, fields

import gtsam
import numpy as np

from cablepose.models.measurements import PoseModelCache, sensor_mask
from cablepose.models.robot import Robot
from cablepose.models.rotations import pose_from_xyz_rpy, rotation_from_rpy, rpy_from_rotation, xyz_rpy_from_pose
from cablepose.smoothing import chain_kernels as ck
from cablepose.smoothing.graph import linearize_measurements, unit_noise
from cablepose.smoothing.motion import MotionPrior, between_factor, pose_key, twist_key, wnoa_factor
from cablepose.smoothing.params import WindowParams
from cablepose.smoothing.statuses import (
    own_pose_variance,
    prior_growth,
    requalify_rows,
    self_determined,
    within_reach,
)
from cablepose.smoothing.smoother import SmoothResult, measurement_residuals
from cablepose.smoothing.window_chain import ChainFixedLag, condition_numbers
from cablepose.smoothing.window_graph import GtsamFixedLag
from cablepose.solvers.dk import solve_sample
from cablepose.solvers.kernels import available as chain_available
from cablepose.solvers.kernels import geometry_cached
from cablepose.solvers.params import resolve_params
from cablepose.solvers.robust import LOSSES, as_loss
from cablepose.solvers.termination import PAPER_INITIAL_GUESS, Status, Termination, paper_setting

__all__ = ["WindowUpdate", "SlidingWindow", "run_window", "WindowParams", "START_PSD", "ENGINES"]

#: Engines of the window: ``chain`` (compiled fixed-lag Gauss-Newton on the chain kernels,
#: :mod:`cablepose.smoothing.window_chain`; the default when numba is importable), ``gtsam`` (the
#: same fixed-lag smoother on GTSAM's factors and elimination, :mod:`cablepose.smoothing.window_graph`)
#: and ``isam2`` (``gtsam.IncrementalFixedLagSmoother``).
ENGINES = ("chain", "gtsam", "isam2")

_NAN6 = np.full(6, np.nan)
#: WNOA PSD before the first estimate from the data: q_rot 10 rad^2/s^3, q_trans 1 m^2/s^3 (the
#: level of a free swing of the prototype; on slow motion it costs accuracy, never a lag).
START_PSD = np.array([10.0, 10.0, 10.0, 1.0, 1.0, 1.0])
#: Numerical floor of the WNOA factors: q dt^3 >= STIFF_LIMIT. Stiffer links make iSAM2's
#: elimination report an indeterminate system (measured: it fails at q dt^3 = 3e-12 with the
#: sli measurement blocks, works at 1e-11); at 100 Hz the floor is q >= 3e-5.
STIFF_LIMIT = 3e-11


@dataclass(frozen=True, eq=False)
class WindowUpdate:
    t: float
    key: int | None  # sample index (None when the sample was rejected)
    xyz_rpy: np.ndarray  # the current estimate of this sample's pose (NaN when rejected)
    status: Status
    message: str = ""


class SlidingWindow:
    """Fixed-lag smoother over the last ``lag_s`` seconds, fed one sample at a time.

    ``prior``: :class:`MotionPrior` (WNOA with q from the data by default; ``random_walk``
    supported). ``loss``: ``none``, ``huber``, ``cauchy`` (per channel, GTSAM's formulas).
    ``max_condition``: whitened-Jacobian condition number above which a sample's own
    measurements do not determine its pose (default: ``init_termination``'s limit).
    ``engine``: ``"chain"`` (default when numba is importable), ``"gtsam"`` or ``"isam2"`` (module
    docstring).
    ``relinearize_tol``: the pose step (m, rad) beyond which a state is relinearized (both
    engines). ``max_iterations``: relinearize-and-solve cycles per update (chain engine).
    ``relinearize_threshold``, ``relinearize_skip``, ``refresh_every``: iSAM2 engine only.
    ``first_key``: the first sample's key (the user factors' keys: row k of the log is sample k)."""

    def __init__(
        self,
        robot: Robot,
        lag_s: float = 1.0,
        *,
        prior: MotionPrior = MotionPrior(),
        sensors: str | None = None,
        initial=PAPER_INITIAL_GUESS,
        init_termination: Termination | None = None,
        loss="none",
        relinearize_threshold: float = 0.01,
        relinearize_skip: int = 10,
        relinearize_tol: float = 1e-3,
        anchor_sigma: float = 1.0,
        twist_sigma: float = 10.0,
        psd_update_s: float = 5.0,
        psd_history_s: float = 10.0,
        alarm_chi2: float = 4.0,
        alarm_samples: int = 10,
        max_condition: float | None = None,
        min_psd: float = 1e-10,
        refresh_every: int = 50,
        damping_sigma: float | None = 0.1,
        engine: str | None = None,
        max_iterations: int = 2,
        motion_gate: bool = True,
        user_factors=None,
        first_key: int = 0,
    ):
        if engine is None:
            engine = "chain" if chain_available() else "gtsam"
        if engine not in ENGINES:
            raise ValueError(f"engine: expected one of {ENGINES}, got {engine!r}")
        if engine == "chain" and not chain_available():
            raise ValueError("engine='chain' needs numba (pip install 'numba>=0.59'); use engine='gtsam'")
        self.engine = engine
        self._schedule = engine in ("chain", "gtsam")  # the fixed-lag schedule of window_chain
        # the user's factors (cablepose.smoothing.user_factors.UserFactors, keys = sample keys),
        # added with the newest sample they touch (skipped when one of their samples already left):
        # chain engine, factors on one sample or two consecutive ones; gtsam and iSAM2, any
        self.user_factors = user_factors if user_factors is not None and len(user_factors) else None
        if self.user_factors is not None and engine == "chain" and not self.user_factors.chain:
            raise ValueError("the chain window takes user factors on one sample or two consecutive ones; "
                             "use engine='gtsam'")
        self._user_skipped = 0
        self.max_iterations = int(max_iterations)
        # chain engine, WNOA: the motion prior's own chi-square gate (p = 1e-6, 12 dof) on each new
        # interval (an abrupt change of motion: a jump, a knock); the keys after loosened intervals
        self.motion_gate = bool(motion_gate)
        self.breaks: set = set()
        if not lag_s > 0:
            raise ValueError(f"lag_s: must be > 0, got {lag_s}")
        for name, v in (("psd_update_s", psd_update_s), ("psd_history_s", psd_history_s), ("alarm_chi2", alarm_chi2),
                        ("relinearize_tol", relinearize_tol), ("anchor_sigma", anchor_sigma),
                        ("twist_sigma", twist_sigma)):
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"{name}: must be a finite number > 0, got {v}")
        self.robot = robot
        self.lag_s = float(lag_s)
        self.prior = prior
        self.loss = as_loss(loss)
        self.mask = None if sensors is None else sensor_mask(robot, sensors)
        self.init_termination = init_termination or paper_setting("B-3sigma", robot)
        self.max_condition = self.init_termination.max_condition if max_condition is None else float(max_condition)
        self.anchor_sigma = anchor_sigma
        self.twist_sigma = twist_sigma
        self.relinearize_tol = relinearize_tol
        self.psd_update_s, self.psd_history_s = float(psd_update_s), float(psd_history_s)
        self.alarm_chi2, self.alarm_samples = float(alarm_chi2), int(alarm_samples)
        self.min_psd = float(min_psd)
        self.refresh_every = int(refresh_every)
        self.damping_sigma = None if damping_sigma is None else float(damping_sigma)
        self.adapt = prior.model == "wnoa" and not prior.has_psd
        self.q = prior.q if (prior.model == "wnoa" and prior.has_psd) else START_PSD.copy()
        self.psd_history: list[tuple[float, np.ndarray, str]] = []  # (t, q, reason) of each change
        self._params = gtsam.ISAM2Params()
        self._params.setRelinearizeThreshold(relinearize_threshold)
        self._params.relinearizeSkip = relinearize_skip
        self._cache = PoseModelCache(robot, size=64)
        self._guess = pose_from_xyz_rpy(np.asarray(initial, dtype=float))
        self._next_key = int(first_key)  # sample keys from here (a segment of a log: its first row's index)
        self._last_t: float | None = None
        self.restarts = 0
        self._buf: deque = deque()  # (t, z, xyz_rpy estimate, key) of recent samples, for q
        self._innov: deque = deque(maxlen=self.alarm_samples)
        self._last_psd_t: float | None = None
        self.reset()

    # -- state -----------------------------------------------------------------------------
    def reset(self, initial=None) -> None:
        """Start afresh (keeps the time of the last accepted sample, so order is still enforced)."""
        if initial is not None:
            if isinstance(initial, gtsam.Pose3):
                self._guess = initial
            elif np.shape(initial) == (4, 4):  # a pose matrix (the chain engine's last estimate)
                self._guess = gtsam.Pose3(np.asarray(initial, dtype=float))
            else:
                self._guess = pose_from_xyz_rpy(np.asarray(initial, float))
        old = getattr(self, "_smoother", None)
        if self._schedule and old is not None:
            self._user_skipped += old.user_skipped
        if self.engine == "chain":
            self._smoother = ChainFixedLag(self.lag_s, self.wnoa, self.robot.channel_std, self.robot.angle_channels,
                                           geometry_cached(self.robot), LOSSES.index(self.loss.name),
                                           self.loss.tuning, relinearize_tol=self.relinearize_tol,
                                           max_iterations=self.max_iterations,
                                           motion_gate_d2=_motion_gate_d2() if (self.motion_gate and self.wnoa)
                                           else None)
        elif self.engine == "gtsam":
            self._smoother = GtsamFixedLag(self.lag_s, self.wnoa, self.robot, self.loss,
                                           relinearize_tol=self.relinearize_tol, max_iterations=self.max_iterations,
                                           motion_gate_d2=_motion_gate_d2() if (self.motion_gate and self.wnoa)
                                           else None)
        else:
            self._smoother = gtsam.IncrementalFixedLagSmoother(self.lag_s, self._params)
        if self._schedule:
            self._smoother.set_user_factors(self.user_factors)
        self._meas: dict[int, tuple] = {}  # sample -> (factor index, linearization pose, z)
        self._prev: tuple[int, float, gtsam.Pose3, np.ndarray] | None = None  # key, t, pose, twist

    @property
    def user_skipped(self) -> int:
        """User factors left out: a sample they touch had left the window when they could join."""
        return self._user_skipped + (self._smoother.user_skipped if self._schedule else 0)

    @property
    def wnoa(self) -> bool:
        return self.prior.model == "wnoa"

    def estimate(self, key: int) -> np.ndarray:
        """Current estimate [x, y, z, roll, pitch, yaw] of sample ``key`` (still in the window)."""
        if self._schedule:
            R, p = self._smoother.pose(key)
            return np.concatenate([p, rpy_from_rotation(R)])
        return xyz_rpy_from_pose(self._smoother.calculateEstimatePose3(pose_key(key)))

    def twist(self, key: int) -> np.ndarray:
        """Current estimate of sample ``key``'s body twist [omega, v] (WNOA; NaN otherwise)."""
        if not self.wnoa:
            return _NAN6.copy()
        if self._schedule:
            return self._smoother.twist(key)
        return np.asarray(self._smoother.calculateEstimateVector(twist_key(key)), dtype=float).reshape(6)

    def state(self, key: int) -> tuple[np.ndarray, np.ndarray]:
        """(:meth:`estimate`, :meth:`twist`) of sample ``key``: on the fixed-lag schedule's engines
        one retraction of its row gives both (the same values as the two calls, at half the cost:
        the offline window asks for both of every row as it leaves)."""
        if not (self._schedule and self.wnoa):
            return self.estimate(key), self.twist(key)
        eng = self._smoother
        R, p, W = eng.estimates([eng.row(key)])
        return np.concatenate([p[0], rpy_from_rotation(R[0])]), W[0]

    def covariance(self, key: int) -> np.ndarray:
        """Marginal covariance (6, 6) of sample ``key``'s pose (tangent [omega, v]): GTSAM's
        Bayes-tree marginal (iSAM2 engine; costs a pass from the root to the key's clique) or the
        chain's backward recursion over the last factorization (chain engine)."""
        if self._schedule:
            return self._smoother.covariance(key)[:6, :6].copy()
        return np.array(self._smoother.marginalCovariance(pose_key(key)))

    def window_covariances(self, keys) -> dict[int, np.ndarray]:
        """Marginal pose covariances (6, 6) of the samples ``keys`` that are in the window, at once: the window's factors linearized at the estimate, eliminated in chain
        order, and the chain's block-tridiagonal recursion
        (:func:`cablepose.smoothing.marginals.block_tridiagonal_covariances`); equal to
        :meth:`covariance` key by key, at the cost of one elimination for the whole window."""
        from cablepose.smoothing.marginals import block_tridiagonal_covariances

        want = {int(k) for k in keys}
        if self._schedule:
            eng = self._smoother
            if not want or not eng.n:
                return {}
            cov = eng.marginals()
            return {k: cov[i, :6, :6].copy() for i, k in enumerate(eng.keys()) if k in want}
        stamps = self._smoother.timestamps()
        keys = sorted({int(k) // 2 for k in stamps.keys()})  # samples still in the smoother
        if not want or not keys:
            return {}
        est = self._smoother.calculateEstimate()
        gfg = self._smoother.getFactors().linearize(est)
        state = np.array([[pose_key(k), twist_key(k)] if self.wnoa else [pose_key(k)] for k in keys])
        # sparse whitened Jacobian (columns in key order = chain order, 1-based triplets), H = A'A
        from scipy.sparse import coo_matrix

        ijs = gfg.sparseJacobian_()
        s = state.shape[1] * 6
        n = len(keys)
        cols = ijs[1].astype(np.int64) - 1
        keep = cols < n * s  # the last column is the right-hand side
        A = coo_matrix((ijs[2][keep], (ijs[0][keep].astype(np.int64) - 1, cols[keep]))).tocsr()
        H = (A.T @ A).tocoo()  # block tridiagonal in chain order
        br, bc = H.row // s, H.col // s
        D = np.zeros((n, s, s))
        B = np.zeros((max(n - 1, 0), s, s))
        on = br == bc
        D[br[on], H.row[on] % s, H.col[on] % s] = H.data[on]
        up = bc == br + 1
        B[br[up], H.row[up] % s, H.col[up] % s] = H.data[up]
        if np.any(np.abs(bc - br) > 1):
            raise ValueError("the window's information matrix is not block tridiagonal in chain order")
        cov = block_tridiagonal_covariances(D, B, overwrite=True)
        return {k: cov[i, :6, :6] for i, k in enumerate(keys) if k in want}

    # -- samples ---------------------------------------------------------------------------
    def add(self, t: float, measurement) -> WindowUpdate:
        """Add the sample taken at ``t`` (s) with ``measurement`` (m,) in channel order (NaN = missing)."""
        return self.add_block([t], np.asarray(measurement, dtype=float)[None])[0]

    def add_block(self, t, measurements) -> list[WindowUpdate]:
        """Add consecutive samples at once (one iSAM2 update and one vectorized model call for
        all of them): the same factors as adding them one by one, linearized at the WNOA
        prediction from the last estimate before the block. Returns one update per sample."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        Zin = np.atleast_2d(np.asarray(measurements, dtype=float))
        if Zin.shape != (t.size, self.robot.n_channels):
            raise ValueError(f"measurement: expected {self.robot.n_channels} values in channel order per sample, "
                             f"got {Zin.shape}")
        out: list[WindowUpdate | None] = [None] * t.size
        acc, zs, msgs = [], [], []
        last = self._last_t
        for i, ti in enumerate(t):
            ti = float(ti)
            if not np.isfinite(ti):
                out[i] = WindowUpdate(ti, None, _NAN6.copy(), Status.REJECTED, "time is not finite")
                continue
            if last is not None and ti <= last:
                out[i] = WindowUpdate(ti, None, _NAN6.copy(), Status.REJECTED,
                                      f"out of order: t = {ti!r} s is not after the last sample's {last!r} s")
                continue
            z = Zin[i].copy()
            if self.mask is not None:
                z[~self.mask] = np.nan
            msg = ""
            if np.isinf(z).any():
                msg = "infinite reading(s) dropped"
                z[np.isinf(z)] = np.nan
            acc.append(i)
            zs.append(z)
            msgs.append(msg)
            last = ti
        if acc:
            ts = [float(t[i]) for i in acc]
            if len(acc) == 1:
                ups = [self._add_one(ts[0], zs[0], msgs[0])]
            else:
                try:
                    ups = self._add_block(ts, np.array(zs), msgs)
                except Exception:  # the smoother raised: go sample by sample, restarting where needed
                    ups = [self._add_one(ti, z, m) for ti, z, m in zip(ts, zs, msgs)]
            for i, u, z in zip(acc, ups, zs):
                out[i] = u
                if u.key is not None:
                    self._last_t = u.t
                    if self.adapt:
                        self._adapt_psd(u.t, z, u.xyz_rpy, u.key)
        return out

    def _measurement_factors(self, ks, poses, Z) -> list:
        """[(factor or None, status, message, unused)] for samples ``ks`` with
        measurements Z (K, m), linearized at ``poses`` (Pose3 list) in one vectorized call."""
        out = [None] * len(ks)
        has = np.isfinite(Z).any(axis=1)
        for i in np.flatnonzero(~has):
            out[i] = (None, Status.BRIDGED, "no measurement: pose from the motion prior", np.nan)
        rows = np.flatnonzero(has)
        if rows.size == 0:
            return out
        M = np.array([poses[i].matrix() for i in rows])
        lin = linearize_measurements(self.robot, M, Z[rows], loss=self.loss)
        n_used = lin.used.sum(axis=1)
        # condition number of each whitened Jacobian from the eigenvalues of A^T A (batched)
        ev = np.linalg.eigvalsh(np.einsum("kci,kcj->kij", lin.A, lin.A))
        with np.errstate(divide="ignore", invalid="ignore"):
            cond = np.where(ev[:, 0] > 0, np.sqrt(ev[:, -1] / ev[:, 0]), np.inf)
        for j, i in enumerate(rows):
            if not lin.valid[j]:
                out[i] = (None, Status.BRIDGED, "measurement dropped: the model is invalid at the predicted pose", np.nan)
                continue
            used = lin.used[j]
            n = int(n_used[j])
            lv = gtsam.Values()
            lv.insert(pose_key(ks[i]), poses[i])
            jf = gtsam.JacobianFactor(pose_key(ks[i]), lin.A[j][used], lin.b[j][used], unit_noise(n))
            factor = gtsam.LinearContainerFactor(jf, lv)
            if n < 6:
                out[i] = (factor, Status.PRIOR_ONLY, f"prior_only: {n} residual(s) cannot determine the pose", np.nan)
            elif cond[j] > self.max_condition:
                out[i] = (factor, Status.PRIOR_ONLY, f"prior_only: rank deficient (condition {cond[j]:.3g})", np.nan)
            else:
                out[i] = (factor, Status.SMOOTHED, "", np.nan)
        return out

    def _swap(self, items) -> None:
        """Replace the measurement factors of ``items`` [(k, pose)] by ones linearized at ``pose``."""
        if not items:
            return
        ks = [k for k, _ in items]
        made = self._measurement_factors(ks, [p for _, p in items], np.array([self._meas[k][2] for k in ks]))
        g = gtsam.NonlinearFactorGraph()
        added = []
        for (k, pose), (f, *_rest) in zip(items, made):
            if f is not None:
                g.add(f)
                added.append((k, pose))
        remove = [self._meas[k][0] for k in ks]
        self._smoother.update(g, gtsam.Values(), {}, remove)
        new_idx = list(self._smoother.getISAM2Result().getNewFactorsIndices())
        for k in ks:
            self._meas[k] = (None, None, self._meas[k][2])
        for (k, pose), idx in zip(added, new_idx):
            self._meas[k] = (idx, pose, self._meas[k][2])
        for k in ks:
            if self._meas[k][0] is None:
                del self._meas[k]

    def refresh(self) -> int:
        """Linearize again every measurement factor in the window whose pose estimate has moved
        more than ``relinearize_tol`` from its linearization point (the fixed-lag smoother
        relinearizes its own factors; these are linear). Returns how many were swapped (the chain
        engine linearizes every factor at every iteration: always 0)."""
        if self._schedule:
            return 0
        est = self._smoother.calculateEstimate()
        items = []
        for k in list(self._meas):
            if not est.exists(pose_key(k)):
                del self._meas[k]
                continue
            T = est.atPose3(pose_key(k))
            if np.abs(gtsam.Pose3.Logmap(self._meas[k][1].between(T))).max() > self.relinearize_tol:
                items.append((k, T))
        self._swap(items)
        return len(items)

    def _add_one(self, t: float, z: np.ndarray, msg: str) -> WindowUpdate:
        try:
            return self._add_block([t], z[None], [msg])[0]
        except Exception as exc:  # restart from the last good state
            self.restarts += 1
            last = self._prev[2] if self._prev is not None else self._guess
            self.reset(last)
            try:
                return self._add_block([t], z[None], [f"smoother restarted after a fault ({type(exc).__name__}: {exc})"])[0]
            except Exception as exc2:
                self.reset(last)
                return WindowUpdate(t, None, _NAN6.copy(), Status.SOLVER_ERROR, f"{type(exc2).__name__}: {exc2}")

    def _add_block(self, ts, Z: np.ndarray, msgs) -> list[WindowUpdate]:
        if self._schedule:
            return self._add_block_chain(ts, Z, msgs)
        K = len(ts)
        k0 = self._next_key
        ks = list(range(k0, k0 + K))
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        stamps = {}
        guesses, twists = [], []
        base = self._prev  # predictions start from the last estimate before the block
        for j, (k, t) in enumerate(zip(ks, ts)):
            if self._prev is None and j == 0:
                guess, twist = self._guess, np.zeros(6)
                if np.isfinite(Z[0]).sum() >= 6:
                    res = solve_sample(self.robot, Z[0], guess, self.init_termination, cache=self._cache,
                                       covariance=False)
                    if res.ok:
                        guess = res.world_T_platform
                graph.add(gtsam.PriorFactorPose3(pose_key(k), guess,
                                                 gtsam.noiseModel.Isotropic.Sigma(6, self.anchor_sigma)))
                if self.wnoa:
                    graph.add(gtsam.PriorFactorVector(twist_key(k), twist,
                                                      gtsam.noiseModel.Isotropic.Sigma(6, self.twist_sigma)))
                base = (k, t, guess, twist)
            else:
                _bk, bt, bpose, btwist = base
                pk, pt = (ks[j - 1], ts[j - 1]) if j else (self._prev[0], self._prev[1])
                dt = max(t - pt, self.prior.min_dt_s)
                if self.wnoa:
                    guess, twist = bpose.compose(gtsam.Pose3.Expmap((t - bt) * btwist)), btwist.copy()
                    graph.add(wnoa_factor(pk, k, pt, pt + dt, np.maximum(self.q, STIFF_LIMIT / dt**3)))
                else:
                    guess, twist = bpose, np.zeros(6)
                    graph.add(between_factor(pose_key(pk), pose_key(k), dt, self.prior))
            guesses.append(guess)
            twists.append(twist)
            values.insert(pose_key(k), guess)
            stamps[pose_key(k)] = t
            if self.wnoa:
                values.insert(twist_key(k), twist)
                stamps[twist_key(k)] = t
        made = self._measurement_factors(ks, guesses, Z)
        if self.user_factors is not None:
            self._add_user_factors(graph, ks)
        slot = {}
        for k, (factor, status, _note, _chi2) in zip(ks, made):
            if factor is not None:
                slot[k] = graph.size()
                graph.add(factor)
            if self.wnoa and status is Status.PRIOR_ONLY and self.damping_sigma is not None:
                # the measurements leave a direction free: a weak zero-twist prior keeps the pose
                # from running away along it at the prior's speed (the row is flagged prior_only)
                graph.add(gtsam.PriorFactorVector(twist_key(k), np.zeros(6),
                                                  gtsam.noiseModel.Isotropic.Sigma(6, self.damping_sigma)))
        self._smoother.update(graph, values, stamps)
        idx = list(self._smoother.getISAM2Result().getNewFactorsIndices())
        for j, k in enumerate(ks):
            if k in slot:
                self._meas[k] = (idx[slot[k]], guesses[j], Z[j])
        poses = [gtsam.Pose3(self._smoother.calculateEstimatePose3(pose_key(k))) for k in ks]
        moved = [(k, poses[j]) for j, k in enumerate(ks)
                 if k in slot and np.abs(gtsam.Pose3.Logmap(guesses[j].between(poses[j]))).max() > self.relinearize_tol]
        if moved:  # the prediction was off: linearize at the estimate
            self._swap(moved)
            poses = [gtsam.Pose3(self._smoother.calculateEstimatePose3(pose_key(k))) for k in ks]
        self._next_key += K
        if self.refresh_every and (k0 // self.refresh_every) != ((k0 + K) // self.refresh_every):
            self.refresh()
        last = ks[-1]
        twist = (np.asarray(self._smoother.calculateEstimateVector(twist_key(last)), float).reshape(6)
                 if self.wnoa else np.zeros(6))
        self._prev = (last, ts[-1], poses[-1], twist)
        # fit of the measurements at the estimates (the innovation alarm's input): a prior too
        # stiff for the motion leaves large residuals
        fit = linearize_measurements(self.robot, np.array([p.matrix() for p in poses]), Z, loss="none",
                                     jacobians=False)
        n_used = fit.used.sum(axis=1)
        chi2s = (np.where(fit.used, np.nan_to_num(fit.u), 0.0) ** 2).sum(axis=1) / np.maximum(n_used, 1)
        chi2s = np.where(n_used > 0, chi2s, np.nan)
        out = []
        for j, k in enumerate(ks):
            _f, status, note, _chi2 = made[j]
            self._innov.append(float(chi2s[j]) if made[j][0] is not None else np.nan)
            message = "; ".join(m for m in (msgs[j], note) if m)
            out.append(WindowUpdate(ts[j], k, xyz_rpy_from_pose(poses[j]), status, message))
        return out

    def _add_user_factors(self, graph, ks) -> None:
        """iSAM2 engine: the user factors whose newest sample is in ``ks``, when all their samples
        are still in the smoother (or new)."""
        new = set(ks)
        have = {int(k) // 2 for k in self._smoother.timestamps().keys()} | new
        for i, e in enumerate(self.user_factors.entries):
            if self.user_factors.last_state(i) in new:
                if all(st in have for st in e.states):
                    graph.add(e.factor)
                else:
                    self._user_skipped += 1

    def _add_block_chain(self, ts, Z: np.ndarray, msgs) -> list[WindowUpdate]:
        """:meth:`_add_block` on the chain engine: the same factors (statuses judged at the WNOA
        prediction, weak start priors, damping of prior_only twists, q fixed per interval when
        it enters), Gauss-Newton over the window relinearizing every factor."""
        K = len(ts)
        k0 = self._next_key
        eng = self._smoother
        R = np.empty((K, 3, 3))
        p = np.empty((K, 3))
        W = np.zeros((K, 6))
        first = self._prev is None
        if first:
            guess = self._guess
            if np.isfinite(Z[0]).sum() >= 6:
                res = solve_sample(self.robot, Z[0], guess, self.init_termination, cache=self._cache,
                                   covariance=False)
                if res.ok:
                    guess = res.world_T_platform
            M = guess.matrix()
            R[0], p[0] = M[:3, :3], M[:3, 3]
            bt, bR, bp, bW = ts[0], R[0], p[0], np.zeros(6)
        else:
            _bk, bt, M, bW = self._prev  # the chain engine keeps the pose as a matrix
            bR, bp = M[:3, :3], M[:3, 3]
        j0 = 1 if first else 0
        if K > j0:  # predictions from the last estimate before the block
            n = K - j0
            dts = np.array(ts[j0:]) - bt
            if self.wnoa:
                Rb = np.repeat(bR[None], n, axis=0)
                pb = np.repeat(bp[None], n, axis=0)
                Wb = np.repeat(bW[None], n, axis=0)
                R[j0:], p[j0:] = _predict(self.engine, Rb, pb, Wb, dts)
                W[j0:] = bW
            else:
                R[j0:], p[j0:] = bR, bp
        made = self._measurement_status(R, p, Z)
        damp_info = 0.0 if self.damping_sigma is None else 1.0 / self.damping_sigma**2
        new = []
        prev_t = ts[0] if first else self._prev[1]
        for j, t in enumerate(ts):
            status, _note, keep = made[j]
            z = Z[j] if keep else np.full(Z.shape[1], np.nan)
            damp = damp_info if (self.wnoa and status is Status.PRIOR_ONLY) else 0.0
            if first and j == 0:
                continue
            dt = max(t - prev_t, self.prior.min_dt_s)
            if self.wnoa:
                link = 1.0 / np.maximum(self.q, STIFF_LIMIT / dt**3)
            else:
                link = 1.0 / self.prior.between_sigmas(dt) ** 2
            new.append((k0 + j, t, R[j], p[j], W[j], z, damp, link, dt))
            prev_t = t
        if first:
            eng.start(k0, ts[0], R[0], p[0], W[0], Z[0] if made[0][2] else np.full(Z.shape[1], np.nan),
                      self.anchor_sigma, self.twist_sigma if self.wnoa else 1.0,
                      damp_info if (self.wnoa and made[0][0] is Status.PRIOR_ONLY) else 0.0)
        try:
            eng.update(new)
        except Exception:
            if first:
                self.reset()
            raise
        self.breaks.update(eng.last_breaks)
        self._next_key += K
        Re, pe, We = eng.estimates([eng.row(k0 + j) for j in range(K)])
        Mlast = np.eye(4)
        Mlast[:3, :3], Mlast[:3, 3] = Re[-1], pe[-1]
        self._prev = (k0 + K - 1, ts[-1], Mlast, We[-1].copy())
        # fit of the measurements at the estimates (the innovation alarm's input)
        u = self._fit(Re, pe, Z)
        n_used = np.isfinite(u).sum(axis=1)
        chi2s = np.where(n_used > 0, np.nansum(u**2, axis=1) / np.maximum(n_used, 1), np.nan)
        X = np.concatenate([pe, rpy_from_rotation(Re)], axis=1)
        out = []
        for j in range(K):
            status, note, keep = made[j]
            self._innov.append(float(chi2s[j]) if keep else np.nan)
            message = "; ".join(m for m in (msgs[j], note) if m)
            out.append(WindowUpdate(ts[j], k0 + j, X[j], status, message))
        return out

    def _measurement_status(self, R, p, Z) -> list:
        """[(status, message, measurements kept)] of samples with measurements Z (K, m) at
        poses (R, p): the rules of :meth:`_measurement_factors` (>= 6 residuals and a whitened
        Jacobian with condition number below the limit), from the compiled model."""
        K, m = Z.shape
        out = [(Status.BRIDGED, "no measurement: pose from the motion prior", False)] * K
        rows = np.flatnonzero(np.isfinite(Z).any(axis=1)).astype(np.int64)
        if rows.size == 0:
            return out
        n = rows.size
        if self.engine == "gtsam":  # the shared vectorized model (no numba)
            M = np.zeros((n, 4, 4))
            M[:, :3, :3], M[:, :3, 3], M[:, 3, 3] = R[rows], p[rows], 1.0
            lin = linearize_measurements(self.robot, M, Z[rows], loss=self.loss)
            n_used, valid = lin.used.sum(axis=1), lin.valid
            ev = np.linalg.eigvalsh(np.einsum("kci,kcj->kij", lin.A, lin.A))
            with np.errstate(divide="ignore", invalid="ignore"):
                cond = np.where(ev[:, 0] > 0, np.sqrt(ev[:, -1] / ev[:, 0]), np.inf)
        else:
            D = np.zeros((K, 6, 6))
            g = np.zeros((K, 6))
            u = np.empty((n, m))
            w = np.empty((n, m))
            valid = np.empty(n, dtype=np.bool_)
            cost = np.empty(n)
            ck.measurement_assemble(np.ascontiguousarray(R), np.ascontiguousarray(p), rows,
                                    np.ascontiguousarray(Z[rows]), self._sig_rows(n), self._smoother.is_angle,
                                    self._smoother.loss_code, self.loss.tuning, *self._smoother.geometry, D, g, True,
                                    u, w, valid, cost)
            n_used = np.isfinite(u).sum(axis=1)
            cond = condition_numbers(D, rows)
        for j, i in enumerate(rows):
            nu = int(n_used[j])
            if not valid[j]:
                out[i] = (Status.BRIDGED, "measurement dropped: the model is invalid at the predicted pose", False)
            elif nu < 6:
                out[i] = (Status.PRIOR_ONLY, f"prior_only: {nu} residual(s) cannot determine the pose", True)
            elif cond[j] > self.max_condition:
                out[i] = (Status.PRIOR_ONLY, f"prior_only: rank deficient (condition {cond[j]:.3g})", True)
            else:
                out[i] = (Status.SMOOTHED, "", True)
        return out

    def _sig_rows(self, n: int) -> np.ndarray:
        """(n, m) channel sigmas (a cached contiguous block)."""
        buf = getattr(self, "_sig_buf", None)
        if buf is None or buf.shape[0] < n:
            buf = self._sig_buf = np.ascontiguousarray(np.tile(self.robot.channel_std, (max(n, 64), 1)))
        return buf[:n]

    def _fit(self, R, p, Z) -> np.ndarray:
        """Whitened residuals u (K, m) of measurements Z at poses (R, p), no loss (NaN unused)."""
        K, m = Z.shape
        u = np.full((K, m), np.nan)
        rows = np.flatnonzero(np.isfinite(Z).any(axis=1)).astype(np.int64)
        if rows.size == 0:
            return u
        n = rows.size
        if self.engine == "gtsam":
            M = np.zeros((n, 4, 4))
            M[:, :3, :3], M[:, :3, 3], M[:, 3, 3] = R[rows], p[rows], 1.0
            fit = linearize_measurements(self.robot, M, Z[rows], loss="none", jacobians=False)
            u[np.ix_(rows, fit.channels)] = fit.u
            return u
        uu = np.empty((n, m))
        w = np.empty((n, m))
        valid = np.empty(n, dtype=np.bool_)
        cost = np.empty(n)
        ck.measurement_assemble(np.ascontiguousarray(R), np.ascontiguousarray(p), rows, np.ascontiguousarray(Z[rows]),
                                self._sig_rows(n), self._smoother.is_angle, 0, 1.0, *self._smoother.geometry, np.zeros((1, 1, 1)),
                                np.zeros((1, 1)), False, uu, w, valid, cost)
        u[rows] = uu
        return u

    # -- the noise level from the data -----------------------------------------------------
    def _adapt_psd(self, t: float, z: np.ndarray, xyz_rpy: np.ndarray, key: int | None = None) -> None:
        self._buf.append((t, z, xyz_rpy, key))
        while self._buf and self._buf[0][0] < t - self.psd_history_s:
            self._buf.popleft()
        if self._last_psd_t is None:
            self._last_psd_t = t
        inn = np.array([c for c in self._innov if np.isfinite(c)])
        alarm = inn.size == self.alarm_samples and inn.mean() > self.alarm_chi2
        due = t - self._last_psd_t >= (self.psd_update_s if self.psd_history else min(self.psd_update_s, 2.0))
        if not (due or alarm) or len(self._buf) < 50:
            return
        self._update_psd(t, alarm)

    def _update_psd(self, t: float, alarm: bool) -> None:
        if alarm:  # the motion changed: judge it by the recent samples only
            recent = [b for b in self._buf if b[0] >= t - 1.0]
            rows = recent if len(recent) >= 50 else list(self._buf)[-50:]
        else:
            rows = list(self._buf)
        tt = np.array([b[0] for b in rows])
        Z = np.array([b[1] for b in rows])
        X0 = np.array([b[2] for b in rows])
        after = np.array([b[3] in self.breaks for b in rows], dtype=bool) if self.breaks else None
        self._last_psd_t = t
        q = psd_from_evidence(self.robot, tt, Z, X0, after, self.min_psd, self.q, alarm)
        if q is None:  # too few solved samples: keep q
            return
        if alarm:
            self._innov.clear()
        self.q = q
        self.psd_history.append((t, q.copy(), "innovation alarm" if alarm else "periodic"))

    def flush(self, iterations: int = 3) -> None:
        """Let iSAM2 relinearize the window a few more times (no new factors); the chain engine runs
        up to ``iterations`` more Gauss-Newton iterations over the window."""
        if self._schedule:
            if self._smoother.n:
                self._smoother.optimize(iterations)
            return
        for _ in range(iterations):
            self._smoother.update()


def psd_from_evidence(robot: Robot, tt, Z, X0, after, min_psd: float, q_now, alarm: bool) -> np.ndarray | None:
    """The window's q update (:meth:`SlidingWindow._update_psd`) from its evidence rows: times tt
    (K,), readings Z (K, m), the window's estimates X0 (K, 6); ``after`` (K,) bool marks the rows
    after an interval the motion gate loosened (None: none). Returns the new q (6,), or None
    when too few rows solve (q is kept)."""
    from cablepose.smoothing.psd import converged_dk, estimate_wnoa_psd

    if after is not None:
        # an interval the motion gate loosened (a jump, a knock) is not motion the prior should
        # learn: the evidence restarts its chain there, as at a gap (psd: a time gap longer
        # than max_gap_s); without this, one 25 cm jump raised q for the next 10 s and made
        # those rows 1.8x worse than a window restarted at the jump
        tt = tt + np.cumsum(after) * (2.0 * _PSD_MAX_GAP_S)
    try:
        # DK to convergence from the window's poses: early-stopped rows have correlated errors that inflate q.
        # The start is rounded to 1 nm / 1 nrad (far below DK's own tolerance): the search for q is discrete
        # (grid, golden section), and a round-off difference of the poses (1e-16, e.g. between the engines)
        # moved q by up to 7e-4 relative
        X, C = converged_dk(robot, Z, np.round(X0, 9))
        # Gaussian evidence: the Student-t reweighting (robust) would cost ~0.4 ms per sample here
        # (jumps: the motion gate's loosened intervals above restart the chains; no step test here)
        est = estimate_wnoa_psd(tt, X, C, segments="single", chain_samples=min(64, tt.size), robust=None,
                                max_gap_s=_PSD_MAX_GAP_S, jump_chi2=None)
    except ValueError:  # too few solved samples
        return None
    q = np.maximum(est.q, min_psd)
    if alarm:
        q = np.maximum(q, q_now)  # an alarm never stiffens the prior
    return q


def _predict(engine: str, R, p, W, dts) -> tuple[np.ndarray, np.ndarray]:
    """Poses (R, p) at T Exp(dt W) from (R, p, W) (K, ...) after dts (K,): the compiled retraction,
    or GTSAM's on the gtsam engine."""
    if engine == "chain":
        Rn, pn, _ = ck.retract(R, p, W, dts[:, None] * W, 1.0)
        return Rn, pn
    Rn, pn = np.empty_like(R), np.empty_like(p)
    for i in range(R.shape[0]):
        M = np.eye(4)
        M[:3, :3], M[:3, 3] = R[i], p[i]
        T = gtsam.Pose3(M).retract(dts[i] * W[i])
        Rn[i], pn[i] = T.rotation().matrix(), T.translation()
    return Rn, pn


_PSD_MAX_GAP_S = 0.25  # the q estimate's chains restart across longer gaps (estimate_wnoa_psd's default)


def _motion_gate_d2() -> float:
    from scipy.stats import chi2

    return float(chi2.isf(1e-6, 12))


def screen_channels(robot: Robot, t, Z, sensors: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Per-sample fault screening of a log before the window sees it: batch DK with its fault
    detectors (range, frozen, slip) and residual gate (:mod:`cablepose.solvers.faults`) over the
    whole log; the channels it rejects are set missing. Returns (Z copy, flags (N,) of the
    rejected channels). An offline replay only: the frozen and slip detectors look at the
    whole log."""
    from cablepose.smoothing.statuses import channel_mask_from_flags
    from cablepose.solvers.batch import solve_batch

    term = paper_setting("B-3sigma", robot).with_options(min_iterations=1)
    Zs = Z if sensors is None else np.where(sensor_mask(robot, sensors)[None, :], Z, np.nan)
    pre = solve_batch(robot, Zs, term, sensors=sensors, covariance=False, t=t)
    bad = channel_mask_from_flags(robot.channel_names, pre.flags) & np.isfinite(Zs)
    names = np.array(robot.channel_names)
    flags = np.array([";".join(f"dropped:{c}" for c in names[b]) for b in bad], dtype=object)
    return np.where(bad, np.nan, Z), flags


def run_window(
    robot: Robot,
    t,
    measurements,
    lag_s: float | None = None,
    *,
    params: WindowParams | None = None,
    initial=PAPER_INITIAL_GUESS,
    progress: bool = False,
    extra_factors=None,
    **options,
) -> SmoothResult:
    """Offline sliding window over a log: every row gets its fixed-lag smoothed estimate, its
    twist and (with ``covariance``) the marginal covariance of its pose when it leaves the
    window (computed for the whole window at once, at most ``marginal_every`` samples before
    the row leaves: a slightly conservative std). Samples enter ``block`` at a time
    (:meth:`SlidingWindow.add_block`: one iSAM2 update and one model call per block).
    ``screen``: reject faulty channels first (:func:`screen_channels`). ``max_std``: the std
    limits of a ``smoothed`` row (:mod:`cablepose.smoothing.statuses`). ``systematic`` (with
    ``covariance``): add the errors that do not average out, measured from the residuals, to the
    std of every row its readings determine, as the smoother does
    (:func:`cablepose.smoothing.systematic.add_systematic`).
    ``params``: :class:`~cablepose.smoothing.params.WindowParams` (default: its defaults);
    ``lag_s`` and keyword ``options`` of its field names replace single fields; its
    :data:`~cablepose.smoothing.params.WINDOW_OPTIONS` go to :class:`SlidingWindow` (``loss``,
    ``init_termination``, ``psd_update_s``, ``engine`` ...). ``extra_factors``: the user's own GTSAM factors on the
    pose / twist keys of the rows (:mod:`cablepose.smoothing.user_factors`, docs/graph.md; the
    rows' times must be finite and increasing, so that row k is sample k): the chain engine takes
    factors on one sample or two consecutive ones (linearized by GTSAM at their states'
    linearization points); a factor on samples further apart makes the window run on the gtsam
    engine, and ``stop_reason`` says so. At a long time gap the window restarts as without user
    factors (they keep the log's keys); a factor spanning the gap is skipped and counted. ``SmoothResult.engine`` names what ran."""
    if lag_s is not None:
        options = dict(options, lag_s=lag_s)
    p = resolve_params(WindowParams, params, options, "run_window")
    lag_s, prior, sensors, covariance, marginal_every = p.lag_s, p.prior, p.sensors, p.covariance, p.marginal_every
    block, max_std, screen, systematic = p.block, p.max_std, p.screen, p.systematic
    window_options = p.window_options()
    t = np.asarray(t, dtype=float)
    Z = np.asarray(measurements, dtype=float)
    if Z.ndim != 2 or Z.shape[1] != robot.n_channels or t.shape != (Z.shape[0],):
        raise ValueError(f"measurements: expected (N, {robot.n_channels}) with t (N,), got {Z.shape} and {t.shape}")
    N = Z.shape[0]
    user, engine_note = None, ""
    if extra_factors is not None:
        from cablepose.errors import OptionError
        from cablepose.smoothing.user_factors import UserFactors

        user = UserFactors(extra_factors, N, prior.model == "wnoa")
        if not len(user):
            user = None
        elif N > 1 and not (np.all(np.isfinite(t)) and np.all(np.diff(t) > 0)):
            raise OptionError("extra_factors: the window places user factors by row, which needs finite, strictly "
                              "increasing sample times")
        elif not user.chain and window_options.get("engine") in (None, "chain"):
            window_options["engine"] = "gtsam"
            engine_note = ("engine: GTSAM elimination (a user factor couples samples further apart than consecutive "
                           "ones: the compiled window takes factors on one sample or two consecutive ones)")
    screened = None
    if screen and N:
        Z, screened = screen_channels(robot, t, Z, sensors)
    kw = dict(prior=prior, sensors=sensors, initial=initial, progress=progress, covariance=covariance,
              marginal_every=marginal_every, block=block, max_std=max_std, systematic=systematic, **window_options)
    cuts = gap_cuts(t, lag_s)
    if cuts.size:  # a fresh window (motion prior, learned q) on each side of every long gap
        # the sensors' systematic errors (offsets, AHRS latency and bias) do not change over a pause: they are
        # measured once from all the rows (one 2 s segment alone measured an AHRS latency of 25 ms where the whole
        # log shows 14 ms, and the std it adds left fast-swinging rows poorly determined)
        bounds = np.r_[0, cuts, N]
        # user factors keep the log's keys (row k is sample k in every segment); one spanning a gap is skipped
        segs = [_run_segment(robot, t[a:b], Z[a:b], lag_s, None if screened is None else screened[a:b], finish=False,
                             user=user, first_key=int(a), **kw) for a, b in zip(bounds[:-1], bounds[1:])]
        part = _Part.concat([sg[0] for sg in segs])
        X, status, flags, message, cov, sys_note = _finish(robot, t, part, covariance, systematic, max_std)
        wins = [sg[3] for sg in segs]
        skipped = sum(w.user_skipped for w in wins) if user is not None else 0
        note = (f"sliding window, lag {lag_s:g} s, {sum(w.restarts for w in wins)} restart(s){segs[-1][2]}"
                + (f"; {sys_note}" if sys_note else "")
                + f"; restarted after {cuts.size} time gap(s) of >= {gap_seconds(lag_s):g} s (the motion prior and "
                  f"its q learned anew on each side)" + (f"; {engine_note}" if engine_note else "")
                + (f"; {skipped} user factor(s) skipped: a sample they touch had left the window or is across a "
                   f"gap" if skipped else ""))
        return SmoothResult(X, status, np.zeros(N, dtype=int), cov, part.r, part.cost, message, note,
                            twist=part.V if wins[0].wnoa else None, flags=flags, prior=segs[-1][1],
                            psd=[h for w in wins for h in w.psd_history],
                            engine=wins[0].engine + (f" + {user.describe()} (GTSAM-linearized)" if user is not None
                                                     else ""))
    return _run_segment(robot, t, Z, lag_s, screened, user=user, engine_note=engine_note, **kw)


def gap_seconds(lag_s: float) -> float:
    """A time step at least this long between consecutive rows is a gap the window restarts at:
    the longer of the window's lag and the smoother's long-gap limit (psd.MIN_GAP_S)."""
    from cablepose.smoothing.psd import MIN_GAP_S

    return max(float(lag_s), MIN_GAP_S)


def gap_cuts(t, lag_s: float) -> np.ndarray:
    """Rows that start a new segment after a time gap (:func:`gap_seconds`); NaN times are no gap."""
    t = np.asarray(t, dtype=float)
    if t.size < 2:
        return np.zeros(0, dtype=int)
    fin = np.flatnonzero(np.isfinite(t))
    if fin.size < 2:
        return np.zeros(0, dtype=int)
    with np.errstate(invalid="ignore"):
        big = np.diff(t[fin]) >= gap_seconds(lag_s)
    return fin[1:][big]


def _run_segment(robot: Robot, t, Z, lag_s: float, screened, *, prior, sensors, initial, progress, covariance,
                 marginal_every, block, max_std, systematic, user=None, engine_note: str = "",
                 finish: bool = True, first_key: int = 0, **window_options):
    """:func:`run_window` on rows without a long time gap, screened already. ``finish`` False:
    the solve only (:class:`_Part`), before the systematic errors and the final statuses."""
    N = Z.shape[0]
    win = SlidingWindow(robot, lag_s, prior=prior, sensors=sensors, initial=initial, user_factors=user,
                        first_key=first_key, **window_options)
    X = np.full((N, 6), np.nan)
    V = np.full((N, 6), np.nan)
    cov = np.full((N, 6, 6), np.nan)
    status = np.empty(N, dtype=object)
    message = np.full(N, "", dtype=object)
    row_of_key: dict[int, int] = {}
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=N, desc="window", unit="sample", mininterval=0.5)
    block = max(1, int(block))
    pending: deque[tuple[int, float]] = deque()  # keys not yet finalized
    restarts_seen = 0
    cov_cache: dict[int, np.ndarray] = {}
    since = [0]

    def finalize(k):
        i = row_of_key[k]
        try:
            X[i], V[i] = win.state(k)
        except (RuntimeError, IndexError):  # already marginalized: keep its last estimate, no std
            message[i] = "; ".join(m for m in (message[i], "no marginal: left the window early") if m)
            return
        if covariance:
            if k not in cov_cache:  # one elimination gives the marginals of the whole window
                cov_cache.clear()
                try:
                    cov_cache.update(win.window_covariances([kk for kk, _ in pending] + [k]))
                except (RuntimeError, ValueError, np.linalg.LinAlgError):
                    cov_cache[k] = win.covariance(k)
                since[0] = 0
            cov[i] = cov_cache.pop(k)

    a = 0
    while a < N:
        e = a + 1  # a block spans less than half the lag (its own update must not marginalize it)
        while e < min(N, a + block) and not (np.isfinite(t[a]) and np.isfinite(t[e]) and t[e] - t[a] >= 0.5 * lag_s):
            e += 1
        tb = t[a:e]
        t_new = np.max(tb[np.isfinite(tb)]) if np.isfinite(tb).any() else -np.inf
        while pending and pending[0][1] < t_new - lag_s + 1e-6:  # this block's update marginalizes them
            finalize(pending.popleft()[0])
        ups = win.add_block(tb, Z[a:e])
        if win.restarts != restarts_seen:  # keys of the previous smoother keep their last estimates
            pending.clear()
            cov_cache.clear()
            restarts_seen = win.restarts
        for i, up in zip(range(a, a + len(ups)), ups):
            status[i], message[i] = up.status, up.message
            if up.key is None:
                continue
            row_of_key[up.key] = i
            X[i] = up.xyz_rpy
            pending.append((up.key, up.t))
            since[0] += 1
            if since[0] >= marginal_every:  # marginals at most marginal_every samples before a row leaves
                cov_cache.clear()
        if bar is not None:
            bar.update(len(ups))
        a = e
    if bar is not None:
        bar.close()
    win.flush()
    cov_cache.clear()
    for k, _ in pending:
        finalize(k)
    Zm = Z if win.mask is None else np.where(win.mask, Z, np.nan)
    r, cost = measurement_residuals(robot, X, Zm)
    flags = np.array(["prior_only" if s is Status.PRIOR_ONLY else "" for s in status], dtype=object)
    for k in win.breaks:  # the motion prior was loosened between these rows (an abrupt change of motion)
        i = row_of_key.get(k)
        for j in ((i - 1, i) if i is not None else ()):
            if 0 <= j < N and "motion_break" not in flags[j]:
                flags[j] = f"{flags[j]};motion_break" if flags[j] else "motion_break"
    qdesc = ""
    if win.wnoa:
        src = "given" if not win.adapt else f"from the data, {len(win.psd_history)} update(s)"
        qdesc = f", WNOA q_rot {win.q[:3].mean():.3g} rad^2/s^3, q_trans {win.q[3:].mean():.3g} m^2/s^3 at the end ({src})"
    used_prior = prior.with_psd(win.q) if win.wnoa else prior
    if screened is not None:
        flags = np.array([";".join(x for x in (a, b) if x) for a, b in zip(screened, flags)], dtype=object)
    own_var = own_pose_variance(robot, X, Zm)
    part = _Part(X, V, cov, status, message, flags, r, cost, Zm, own_var,
                 within_reach(t, own_var, *prior_growth(used_prior), max_std=max_std))
    if not finish:
        return part, used_prior, qdesc, win
    X, status, flags, message, cov, sys_note = _finish(robot, t, part, covariance, systematic, max_std)
    if user is not None and win.user_skipped:
        engine_note = "; ".join(x for x in (engine_note, f"{win.user_skipped} user factor(s) skipped: a sample they "
                                                        "touch had left the window") if x)
    engine = win.engine + (f" + {user.describe()} (GTSAM-linearized)" if user is not None else "")
    return SmoothResult(X, status, np.zeros(N, dtype=int), cov, r, cost, message,
                        f"sliding window, lag {lag_s:g} s, {win.restarts} restart(s){qdesc}"
                        + (f"; {sys_note}" if sys_note else "") + (f"; {engine_note}" if engine_note else ""),
                        twist=V if win.wnoa else None, flags=flags, prior=used_prior, psd=win.psd_history,
                        engine=engine)


@dataclass(frozen=True, eq=False)
class _Part:
    """A segment's solve before its systematic errors and final statuses (:func:`_finish`)."""

    X: np.ndarray
    V: np.ndarray
    cov: np.ndarray
    status: np.ndarray
    message: np.ndarray
    flags: np.ndarray
    r: np.ndarray
    cost: np.ndarray
    Zm: np.ndarray
    own_var: np.ndarray
    reach: np.ndarray

    @staticmethod
    def concat(parts: list) -> "_Part":
        return _Part(*(np.concatenate([getattr(p, f.name) for p in parts]) for f in fields(_Part)))


def _finish(robot: Robot, t, part: _Part, covariance: bool, systematic: bool, max_std):
    """The systematic errors (measured from the residuals of all the rows given) added to the std
    of the rows their readings determine, and the final statuses: (X, status, flags, message,
    covariance, note)."""
    X, cov, r, Zm = part.X, part.cov, part.r, part.Zm
    N = X.shape[0]
    sys_note = ""
    if covariance and systematic and N:
        from cablepose.smoothing.systematic import add_systematic

        fin = np.isfinite(X).all(axis=1)
        M = np.tile(np.eye(4), (N, 1, 1))
        M[fin, :3, :3] = rotation_from_rpy(X[fin, 3:])
        M[fin, :3, 3] = X[fin, :3]
        cov, sys_note = add_systematic(robot, t, M, np.where(fin[:, None], Zm, np.nan), r, cov,
                                       self_determined(part.own_var, max_std) & fin)
    status, flags, message, X = requalify_rows(part.status, cov, part.flags, part.message, True,
                                               max_std if covariance else (np.inf, np.inf), robot, X, r, part.reach)
    return X, status, flags, message, cov, sys_note
