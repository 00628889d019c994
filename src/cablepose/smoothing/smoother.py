"""Whole-trajectory smoothing: one factor graph over every sample (paper eqs. 6-12 plus a
motion prior).

State per sample: its pose, and with the default WNOA prior its body twist
(:mod:`cablepose.smoothing.motion`). Measurements are linearized for every sample in one
vectorized model call and enter GTSAM as whitened ``JacobianFactor``s; the motion prior is
C++ factors (:mod:`cablepose.smoothing.graph`). Gauss-Newton is driven from Python with step
halving and a stated stopping rule. Started from batch DK (failed rows interpolated).

After convergence each channel's whitened residual is tested against a chi-square gate; a
channel outside it is dropped and the trajectory re-solved (``dropped:<channel>`` in
``flags`` and ``message``), so one bad reading cannot move its neighbours. A sample whose
remaining measurements cannot determine its pose on their own (fewer than 6 residuals, or a
whitened Jacobian with a condition number above the termination's ``max_condition``, the rule
of :mod:`cablepose.solvers.batch`) is ``prior_only``; one with no usable measurement
``bridged``. Their pose comes from the motion prior and their std from the marginals
(:mod:`cablepose.smoothing.marginals`), which have no length limit.

The WNOA power spectral density q is the prior's if set, else chosen from the log by
:func:`cablepose.smoothing.psd.estimate_wnoa_psd` (type-II maximum likelihood over batch DK);
the value used is in ``SmoothResult.prior`` / ``psd``.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field

import gtsam
import numpy as np
from scipy.special import chdtri  # chi2.isf(p, dof) = chdtri(dof, p); scipy.stats' import costs ~0.5 s

from cablepose.models.measurements import predict, residuals
from cablepose.models.robot import STICTION_DEFAULTS, Robot
from cablepose.models.rotations import pose_from_xyz_rpy, rotation_from_rpy, rpy_from_rotation, wrap_angle
from cablepose.models.statics import (gravity_wrench, statics_motion_sigmas, statics_rows_worth, statics_sigmas,
                                      wrench_matrix)
from cablepose.smoothing.graph import (
    add_measurement_factors,
    gauss_newton,
    linearize_measurements,
    pose_matrices,
    reference_graph,
)
from cablepose.smoothing.chain import ChainProblem, ChainValues
from cablepose.smoothing.marginals import bayes_net_chain_covariances
from cablepose.smoothing.physics import COM_KEY, DynamicsTerms, PhysicsTerms, StaticsTerms, statics_correlation_scale
from cablepose.smoothing.tension_terms import TensionTerms
from cablepose.smoothing.user_factors import UserFactors
from cablepose.smoothing.psd import MIN_GAP_S, loosen_long_gaps, peak_speeds
from cablepose.smoothing.params import DEFAULT_GATE_PROBABILITY, SmootherParams
from cablepose.smoothing.motion import MotionPrior, initial_twists, motion_factors, pose_key, twist_key
from cablepose.smoothing.statuses import (
    inconsistent_whitened,
    own_information,
    prior_growth,
    reach_covariance,
    requalify_rows,
    self_determined,
    within_reach,
)
from cablepose.solvers.dk import measured_tensions, add_flag, apply_slack, measurement_matrix_mask
from cablepose.solvers.faults import own_residuals
from cablepose.solvers.kernels import available as chain_available
from cablepose.solvers.params import resolve_params
from cablepose.solvers.robust import RobustLoss, as_loss
from cablepose.solvers.termination import PAPER_INITIAL_GUESS, Status, paper_setting
from cablepose.results import TableMethods

__all__ = ["SmoothResult", "SmootherParams", "smooth_trajectory", "measurement_residuals", "pose_matrices", "interpolate_failed",
           "observable_samples", "TWIST_COLUMNS", "DEFAULT_GATE_PROBABILITY"]

#: ``motion_loss`` of :func:`smooth_trajectory` (default Student-t degrees of freedom: ``DEFAULT_MOTION_DOF``).
MOTION_LOSSES = ("student", "none")
#: relative cost decrease that ends a solve with the dynamics factor (``dynamics``): its
#: Newton-Euler rows leave a slow valley (a cost decrease of 1e-5 relative per iteration on the
#: swing, far below the chi-square's own spread) that rel_tol 1e-6 would follow to the limit
PHYSICS_REL_TOL = 1e-5
#: solves of ``max_iterations`` each a physics solve may take (measured: the statics rows on a
#: 300-sample quasi-static sl log converge in 20-40 iterations, the tilt 6.8 -> 1.9 deg)
PHYSICS_ATTEMPTS = 3
#: a solve with the dynamics factor whose Gauss-Newton step no halving makes acceptable has
#: converged when the linear model predicts a cost decrease of at most this (two units of
#: chi-square over the whole log): the residuals are then too curved for the full step
PHYSICS_DECREMENT_TOL = 1.0
#: ... or at most this fraction of the cost's statistical spread sqrt(2 cost) (measured: the
#: statics rows on the quasi-static sli log stop at a predicted decrease of 8.7 on a cost of
#: 10,286, whose spread is 143, while the full step raises the cost to 71,823)
PHYSICS_DECREMENT_SPREAD = 0.1
#: the solve without the physics that gives the dynamics solve its start ends at an accepted step
#: that lowered the cost by at most this fraction of sqrt(2 cost) (one std of the chi-square): the
#: dynamics rows then move the cost by far more (on the 49 s swing, sl: from 17,057 to 49,773 at
#: the start of the dynamics solve), so a start converged below the data's spread buys nothing;
#: measured on that swing (seed 4): sl 15 -> 10 iterations in all, the errors 0.452 / 1.390 ->
#: 0.450 / 1.382 cm / deg, li and sli unchanged to 0.001 (experiments/physics_speed.py). Raised
#: to 3: on a 12 s swing at 1 kHz (AHRS 100 Hz, seed 1) the start's 4th step lowered the cost by
#: 2.4 sqrt(2 cost) and its 5th by nothing, the pose error the same to 0.0002 cm; with 3, sl takes
#: 11 instead of 12 iterations in all, errors equal to 0.0001 mm; li and sli, the 100 Hz swing and
#: seed 3 unchanged
DYNAMICS_START_SPREAD = 3.0
#: (also: an accepted step of a physics solve that lowered the cost by at most this fraction of
#: sqrt(2 cost) ends it: measured on 15 s of the swing, sl, the solve then stops after 6-7 of the
#: 12 iterations rel_tol needs, with the same errors to 0.01 mm / 0.01 deg)
#: a solve with the dynamics factor also ends (converged) at an accepted step that lowered the
#: cost by at most this many sqrt(2 cost) (one std of the chi-square) while its linear model
#: predicted at most DYNAMICS_STOP_PREDICTED of them. After the first step the Newton-Euler
#: solve only shrinks the negative-tension penalty rows, whose active set changes at every step
#: (on a 12 s swing at 1 kHz, li: 9,553 -> 9,982 -> 10,309 active rows, the penalty 808 -> 496
#: -> 245 of a cost of 25,000 whose spread is 224, the rest of the cost flat to 1), each step
#: gaining about half of what its model predicted; the poses move by 0.02 mm rms per step and
#: the error by 0.003 mm over the 5 steps 0.1 sqrt(2 cost) waited for
#: (experiments/physics_speed.py --profile / --errors). Only where the log measures both the
#: lengths and the attitude (li, sli: every pose direction determined by its own readings):
#: without the attitude (sl) the same penalty steps pull the tilt along the readings' flat valley,
#: 0.02-0.05 mm of mean error per step for 9 steps (12 s swing at 1 kHz, seed 3: 2.60 -> 2.49
#: mm), so sl kept PHYSICS_DECREMENT_SPREAD (stopping at 1 sqrt(2 cost) cost it 1.4% there).
#: With the centre-of-mass offset estimated for sl too, its 0.1 rule took 11-14 iterations in
#: all (2.1-2.3x the plain smoother's time at 1 kHz, 5 iterations plain); this rule takes 9 and
#: costs sl 0-0.5% of its mean position error on the swings at 100 Hz (seeds 1, 4) and 1 kHz
#: (seeds 1, 4), 2.2% at 1 kHz seed 3, 1.3% on a 30 s driven log and 18% on the first 3,000 rows
#: of a 120 s one (sl 0.40x -> 0.47x the error without the dynamics); the quasi-static log the same
#: (experiments/physics_speed.py --errors, physics_factors.py --dynamics)
DYNAMICS_STOP_SPREAD = 1.0
DYNAMICS_STOP_PREDICTED = 2.0
#: the estimated centre-of-mass offset against its prior N(0, file std): the probability of the
#: chi-square (as many dof as components estimated) beyond which the offset is reported as taking
#: up model error (p = 0.01: 9.21 for x and y, 11.345 for all three)
COM_PRIOR_P = 0.01
#: the dynamics solve (centre-of-mass offset estimated) widens the swivel readings of cables whose
#: least-squares tension at the start solve's pose is below the robot file's
#: ``stiction_tension_n`` (default 30 N) by its ``stiction_std_scale`` (30x) where their residuals
#: are not white (lag-1 autocorrelation above ``stiction_autocorrelation``, 0.5, on at least
#: ``stiction_min_pairs``, 50, pairs; ``[dynamics]`` keys, :data:`cablepose.models.robot.STICTION_DEFAULTS`):
#: pulley friction holds a low-tension swivel (SPEC section 10: its residuals 2-4x larger below 30
#: N; the simulator's play of +-1 deg), one error correlated over the whole stretch that the
#: white-noise readings would pass to the offset (and the tilt with it).
#: The statics rows (``statics``, default ``auto`` on the sets with swivels) get the same rule, on
#: the rows whose statics rows are kept: they tie the tilt to the position, so a held swivel's
#: tilt error became a position error (fault matrix log, eq. 18 path at 20 Hz, sli realistic:
#: 0.0629 cm without the statics rows, 0.0631 with them, 0.0277 with them and the held swivels
#: widened; without stiction in the simulation 0.0276 / 0.0265 cm). The channel gate still judges
#: a widened reading by the file's std.
#: a converged dynamics solve that moved the centre-of-mass offset by more than this (squared,
#: in its posterior covariance) is followed by one more solve from there: the loose stop
#: (DYNAMICS_STOP_SPREAD) ended the first while the poses still followed the offset
DYNAMICS_OFFSET_RESOLVE_CHI2 = 9.21
#: ``implementation`` of :func:`smooth_trajectory`.
IMPLEMENTATIONS = ("vectorized", "gtsam", "reference")
#: Column names of ``SmoothResult.twist``: body-frame angular (rad/s) and linear (m/s) velocity.
TWIST_COLUMNS = ("wx", "wy", "wz", "vx", "vy", "vz")
#: WNOA q when the log cannot tell (fewer than 3 samples solved by DK): loose (1 rad^2/s^3,
#: 1 m^2/s^3, i.e. accelerations of order 1 m/s^2 are not penalized), so the reported std stays wide.
FALLBACK_PSD = np.ones(6)
#: Std (m, rad) of the weak pose priors on the first sample and on samples that cannot determine
#: their pose from their own measurements (gauge and determinacy only).
WEAK_PRIOR_SIGMA = 10.0


@dataclass(frozen=True, eq=False)
class SmoothResult(TableMethods):
    xyz_rpy: np.ndarray  # (N, 6)
    status: np.ndarray  # (N,) Status: SMOOTHED, PRIOR_ONLY, BRIDGED
    iterations: np.ndarray  # (N,) Gauss-Newton iterations of the whole solve
    covariance: np.ndarray  # (N, 6, 6) marginal pose covariances (tangent [omega, v]); NaN unless requested
    residuals: np.ndarray  # (N, m) at the estimate, NaN where not measured
    cost: np.ndarray  # (N,) measurement part of the error per sample (robust loss)
    message: np.ndarray  # (N,)
    stop_reason: str
    error_history: list = field(default_factory=list)
    twist: np.ndarray | None = None  # (N, 6) body twist [wx, wy, wz (rad/s), vx, vy, vz (m/s)]
    twist_covariance: np.ndarray | None = None  # (N, 6, 6); NaN unless requested (WNOA only)
    flags: np.ndarray | None = None  # (N,) ';'-separated tokens: dropped:<channel>, prior_only
    dropped: np.ndarray | None = None  # (N, m) bool: channels rejected by the gate
    prior: MotionPrior | None = None  # the prior used (WNOA: with the whole-log q)
    psd: object | None = None  # the PsdEstimate when q was chosen from the data
    timings: dict = field(default_factory=dict)  # seconds: initial (DK, q), solve, marginals, total
    engine: str = ""  # what solved it: "compiled" (chain solver) or "gtsam", and the user factors
    #: the physics' estimated variables (``dynamics`` with ``dynamics_com``): ``com_offset_m``
    #: (3,) and ``com_offset_std_m`` (3,), platform frame, from the dynamics solve
    physics: dict = field(default_factory=dict)

    @property
    def ok(self) -> np.ndarray:
        return np.array([s.ok for s in self.status], dtype=bool)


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


def observable_samples(robot: Robot, world_T_platform: np.ndarray, Z: np.ndarray, max_condition: float
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Can each sample's own measurements determine its pose? The rule of batch DK: at least
    6 residuals and a whitened Jacobian with condition number <= ``max_condition`` (sqrt of
    that of J^T Q^-1 J). Returns (observable (N,), condition (N,); inf with < 6 residuals)."""
    from cablepose.smoothing.chain import measurement_information

    N = Z.shape[0]
    n_used = np.isfinite(Z).sum(axis=1)
    cond = np.full(N, np.inf)
    cand = np.flatnonzero(n_used >= 6)
    if cand.size:
        info, valid = measurement_information(robot, np.asarray(world_T_platform)[cand], Z[cand])
        ev = np.linalg.eigvalsh(info)
        with np.errstate(divide="ignore", invalid="ignore"):
            c = np.where(ev[:, 0] > 0, np.sqrt(ev[:, -1] / ev[:, 0]), np.inf)
        cond[cand] = np.where(valid, c, np.inf)
    return cond <= max_condition, cond


def _dk(traj):
    """The parts of a batch-DK result the smoother uses (poses and ok: the psd's DK is
    :func:`cablepose.smoothing.psd.converged_dk`, with its own covariances), as writable copies."""
    from types import SimpleNamespace

    return SimpleNamespace(xyz_rpy=np.array(traj.xyz_rpy), ok=np.array(traj.ok, dtype=bool))


def _fault_mask(robot, t, Zs, xyz_rpy) -> tuple[np.ndarray, dict, np.ndarray]:
    """(N, m) readings rejected by :func:`cablepose.solvers.faults.detect_channel_faults`
    (range, frozen, slip) given least-squares poses of the rows, the per-kind masks and the
    channels' gate scales (:func:`cablepose.solvers.faults.gate_scale`)."""
    from cablepose.solvers.faults import detect_channel_faults

    rep = detect_channel_faults(robot, t, Zs, xyz_rpy=np.asarray(xyz_rpy, dtype=float))  # NaN rows: unsolved
    fin = np.isfinite(Zs)
    return (rep.mask & fin, {"range": rep.range & fin, "frozen": rep.frozen & fin, "slip": rep.slip & fin},
            rep.gate_scale)


def _choose_psd(robot, t, Zs, dk, prior: MotionPrior):
    """The WNOA q per interval (N-1, 6) and the PsdEstimate (None when the prior sets q, or
    when batch DK solves too few samples to estimate it: then :data:`FALLBACK_PSD`)."""
    if prior.model != "wnoa":
        return None, None
    if prior.has_psd:
        return np.broadcast_to(prior.q, (max(t.size - 1, 0), 6)), None
    from cablepose.smoothing.psd import INCOMPLETE_COV_SCALE, converged_dk, estimate_wnoa_psd

    try:  # DK to convergence first: early-stopped rows have correlated errors that inflate q
        est = estimate_wnoa_psd(t, *converged_dk(robot, Zs, dk.xyz_rpy, incomplete_scale=INCOMPLETE_COV_SCALE))
    except ValueError:  # too few DK solutions to tell: a loose prior (wide std, honest)
        return np.broadcast_to(FALLBACK_PSD, (max(t.size - 1, 0), 6)), None
    return np.ascontiguousarray(est.q_intervals(t)), est


def _failed_result(robot, t, Zs, message, reason, history, prior, psd_est, timings, tic) -> SmoothResult:
    """Every row SOLVER_ERROR with a NaN pose: the linear system could not be solved."""
    N, m = Zs.shape
    msg = np.array([f"{mm}; smoother: {reason}" if mm else f"smoother: {reason}" for mm in message], dtype=object)
    nan6, nan66 = np.full((N, 6), np.nan), np.full((N, 6, 6), np.nan)
    timings["total"] = time.perf_counter() - tic
    return SmoothResult(nan6, np.full(N, Status.SOLVER_ERROR, dtype=object), np.zeros(N, dtype=int), nan66,
                        np.full((N, m), np.nan), np.full(N, np.nan), msg, reason, history, nan6.copy(), nan66.copy(),
                        np.full(N, "", dtype=object), np.zeros((N, m), dtype=bool), prior, psd_est, timings)


class _Problem:
    """The smoother's graph on GTSAM: the motion prior (GTSAM's C++ factors, built once), the
    measurement matrix (replaced when the gate drops channels), the user's factors, the loss and
    the key layout.

    The WNOA factors are GTSAM's ``WnoaMotionFactorPose3`` with its exact covariance: GTSAM builds
    that factor's noise model with a "smart" ``Gaussian::Covariance`` that turns diagonal when
    the pose-twist terms q dt^2 / 2 fall below 1e-9 (quasi-static logs; tests/test_chain.py), so
    each factor is built with a reference q_ref (where the check keeps the full matrix),
    linearized by GTSAM and given the diagonal row scale sqrt(q / q_ref): Q(dt) is
    [[dt^3/3, dt^2/2], [dt^2/2, dt]] (x) diag(q), and its Cholesky factor is that of the q_ref
    factor times that scale (a Kronecker product). The linear system is then the compiled chain's,
    term for term."""

    def __init__(self, robot, t, Zg, prior, q_int, X0, loss: RobustLoss, reference: bool, weak_rows=(), extra=None,
                 physics=None):
        self.robot, self.loss, self.use_reference = robot, loss, reference
        #: physics factors (``cablepose.smoothing.physics``) as GTSAM factors reading the noise
        #: ``terms`` holds through a solve (as the compiled chain's blocks)
        self.physics_terms = physics
        self.physics = None if physics is None else physics.factors(held=True)
        self.wnoa = prior.model == "wnoa"
        N = t.size
        self.N = N
        self.motion = gtsam.NonlinearFactorGraph()  # priors (and the random walk): linearized in bulk
        self.wnoa_factors = []  # (factor with q_ref, row sigmas (12,)) per interval
        if N > 1 and self.wnoa:
            self._build_wnoa(np.asarray(t, dtype=float), prior, q_int)
        elif N > 1:
            self.motion.push_back(motion_factors(t, prior))
        # weak priors fix the gauge where nothing measures enough
        self.motion.add(gtsam.PriorFactorPose3(pose_key(0), pose_from_xyz_rpy(X0[0]),
                                               gtsam.noiseModel.Isotropic.Sigma(6, WEAK_PRIOR_SIGMA)))
        if self.wnoa:
            self.motion.add(gtsam.PriorFactorVector(twist_key(0), np.zeros(6), gtsam.noiseModel.Isotropic.Sigma(6, WEAK_PRIOR_SIGMA)))
        # samples whose own measurements cannot determine the pose: the same weak prior at their
        # starting pose keeps the linear system determinate (their std stays of its size)
        weak = gtsam.noiseModel.Isotropic.Sigma(6, WEAK_PRIOR_SIGMA)
        for i in weak_rows:
            if i:
                self.motion.add(gtsam.PriorFactorPose3(pose_key(int(i)), pose_from_xyz_rpy(X0[i]), weak))
        self.extra = extra if extra is not None and len(extra) else None
        #: (N, m) multiplier of each reading's std (None: the robot file's std), as the chain's
        #: ``ChainProblem.std_scale`` (the physics solve's low-tension swivels)
        self.std_scale = None
        k = np.arange(N)
        self.state_keys = np.stack([pose_key(k), twist_key(k)], axis=1) if self.wnoa else pose_key(k)[:, None]
        # chain order (sequential elimination, the chain's Bayes net); a user factor between states
        # further apart: GTSAM's COLAMD and multifrontal elimination (no ordering)
        self.ordering = None
        #: the statics rows' shared centre-of-mass offset (its Vector key, eliminated last)
        self.n_global = 0 if physics is None else int(getattr(physics, "n_global", 0))
        self.global_covariance = None
        if self.extra is None or self.extra.chain:
            self.ordering = gtsam.Ordering()
            for key in self.state_keys.ravel():
                self.ordering.push_back(int(key))
            self.state_ordering = self.ordering
            if self.n_global:
                self.state_ordering = gtsam.Ordering(self.ordering)
                self.ordering.push_back(COM_KEY)
        self.set_measurements(Zg)

    def keep_global_covariance(self, bayes_net) -> None:
        """The offset's covariance from a Bayes net eliminated in ``ordering`` (the offset last:
        its conditional is its marginal), as the chain's Schur complement keeps it."""
        if self.n_global and bayes_net is not None:
            R = np.asarray(bayes_net.at(bayes_net.size() - 1).R())
            self.global_covariance = np.linalg.inv(R.T @ R)

    def _build_wnoa(self, t, prior, q_int) -> None:
        dt = np.maximum(np.diff(t), prior.min_dt_s)
        tt = t[0] + np.concatenate([[0.0], np.cumsum(dt)])
        Q = np.broadcast_to(np.asarray(prior.q if q_int is None else q_int, dtype=float), (dt.size, 6))
        if not np.all(np.isfinite(Q) & (Q > 0)):
            raise ValueError("q: expected finite values > 0")
        states = [gtsam.StateData(pose_key(k), twist_key(k), float(tt[k])) for k in range(t.size)]
        for k in range(dt.size):
            # q_ref dt^2 / 2 >= 5e-9: GTSAM keeps the full covariance of the q_ref factor
            q_ref = max(1.0, 1e-8 / dt[k] ** 2)
            f = gtsam.WnoaMotionFactorPose3(states[k], states[k + 1], np.full(6, q_ref))
            qk = np.ascontiguousarray(Q[k], dtype=float)
            self.wnoa_factors.append((f, np.sqrt(np.concatenate([qk, qk]) / q_ref)))

    def set_measurements(self, Zg) -> None:
        self.Zg = Zg
        self._last = None
        self.rows = np.flatnonzero(np.isfinite(Zg).any(axis=1))
        self.reference = None
        if self.use_reference:
            self.reference = reference_graph(self.robot, Zg[self.rows], pose_key(self.rows), self.loss)

    def poses(self, values) -> np.ndarray:
        return pose_matrices(values)  # keys 2k sort in sample order; twists are not Pose3

    def twists(self, values) -> np.ndarray:
        return np.array([values.atVector(twist_key(k)) for k in range(self.N)]).reshape(self.N, 6)

    def _states(self, values):
        M = self.poses(values)
        return M[:, :3, :3], M[:, :3, 3], self.twists(values) if self.wnoa else np.zeros((self.N, 6))

    def linearize_meas(self, values, jacobians=True):
        hit = self._last
        if hit is not None and hit[0] is values and hit[2] is self.Zg and (hit[1].A is not None or not jacobians):
            return hit[1]
        M = self.poses(values)
        std = None if self.std_scale is None else self.robot.channel_std * self.std_scale[self.rows]
        lin = linearize_measurements(self.robot, M[self.rows], self.Zg[self.rows], loss=self.loss,
                                     rows=self.rows, jacobians=jacobians, std=std)
        self._last = (values, lin, self.Zg)  # the next linearization is usually at these values
        return lin

    def motion_d2(self, values) -> np.ndarray:
        """e^T Q^-1 e of each WNOA factor at ``values`` (N-1,)."""
        return np.array([float(np.sum((f.whitenedError(values) / sig) ** 2)) for f, sig in self.wnoa_factors])

    def linearize(self, values) -> gtsam.GaussianFactorGraph:
        gfg = self.motion.linearize(values)
        for f, sig in self.wnoa_factors:
            lf = f.linearize(values)
            lf.setModel(False, sig)
            gfg.add(lf)
        if self.extra is not None:
            gfg.push_back(self.extra.graph.linearize(values))
        if self.physics is not None:
            self.physics_terms.hold(*self._states(values))
            gfg.push_back(self.physics.linearize(values))
        if self.reference is not None:
            gfg.push_back(self.reference.linearize(values))
        else:
            add_measurement_factors(gfg, self.linearize_meas(values), pose_key(self.rows))
        return gfg

    def cost(self, values) -> float:
        c = float(self.motion.error(values)) + 0.5 * float(self.motion_d2(values).sum())
        if self.extra is not None:
            c += self.extra.error(values)
        if self.physics is not None:
            try:
                c += float(self.physics.error(values))
            except (ValueError, RuntimeError):  # InvalidGeometryError is a ValueError
                return float("inf")
        if self.reference is not None:
            try:
                return c + float(self.reference.error(values))
            except (ValueError, RuntimeError):  # InvalidGeometryError is a ValueError
                return float("inf")
        # with Jacobians: an accepted step is linearized next at the same values (cached)
        return c + self.linearize_meas(values, jacobians=True).total_cost

    def marginals(self, values, bayes_net=None) -> np.ndarray:
        """(N, s, s) marginal covariances of every state (s = 12 with twists), from ``bayes_net``
        (the last Gauss-Newton linearization) or from a new linearization at ``values``."""
        if self.ordering is None:  # not a chain: GTSAM's own marginals (short logs: stack, GTSAM_NOTES)
            mg = gtsam.Marginals(self.linearize(values), values)
            keys = self.state_keys
            s = 6 * keys.shape[1]
            out = np.empty((self.N, s, s))
            for k in range(self.N):
                kv = gtsam.KeyVector([int(x) for x in keys[k]])
                out[k] = mg.jointMarginalCovariance(kv).fullMatrix()
            return out
        order = self.ordering if self.physics is not None else self.state_ordering
        bn = self.linearize(values).eliminateSequential(order) if bayes_net is None else bayes_net
        return bayes_net_chain_covariances(bn, self.state_keys)


def _join(a: str, b: str) -> str:
    return f"{a}; {b}" if a else b


def _low_tension_swivels(robot: Robot, M: np.ndarray, Zg: np.ndarray) -> np.ndarray:
    """(N, m) bool: the swivel readings of cables whose least-squares tension (unweighted, the
    robot file's mass) at the poses ``M`` (N, 4, 4) is below the file's ``stiction_tension_n``."""
    out = np.zeros(Zg.shape, dtype=bool)
    n = robot.n_cables
    if not np.isfinite(Zg[:, n:2 * n]).any():  # no swivel readings (li)
        return out
    R, p = M[:, :3, :3], M[:, :3, 3]
    W, _ = wrench_matrix(robot, R, p)
    wg = gravity_wrench(robot, R)
    with np.errstate(invalid="ignore"):
        G = W.transpose(0, 2, 1) @ W
        ok = np.isfinite(G).all(axis=(1, 2)) & (np.abs(np.linalg.det(np.where(np.isfinite(G), G, 0.0))) > 0)
        tau = np.full((M.shape[0], n), np.inf)
        tau[ok] = np.linalg.solve(G[ok], -np.einsum("nji,nj->ni", W[ok], wg[ok])[..., None])[..., 0]
        out[:, n:2 * n] = (tau < robot.stiction_tension_n) & np.isfinite(Zg[:, n:2 * n])
    return out


def _globals(values) -> np.ndarray:
    """The global variables' values (the centre-of-mass offset) of either engine's values."""
    if isinstance(values, gtsam.Values):
        return np.array(values.atVector(COM_KEY), dtype=float)
    return np.array(values.c, dtype=float)


def _offset_moved(dc: np.ndarray, cov) -> bool:
    """Whether a solve moved the centre-of-mass offset by more than DYNAMICS_OFFSET_RESOLVE_CHI2
    in its posterior covariance ``cov``."""
    if cov is None or dc.size != np.shape(cov)[0]:
        return False
    try:
        d2 = float(dc @ np.linalg.solve(cov, dc))
    except np.linalg.LinAlgError:
        return False
    return d2 > DYNAMICS_OFFSET_RESOLVE_CHI2


def _held_swivels(robot: Robot, M: np.ndarray, Zg: np.ndarray, rows: np.ndarray, u: np.ndarray) -> np.ndarray:
    """(N, m) bool: the low-tension swivel readings (:func:`_low_tension_swivels`) of the cables
    whose whitened residuals ``u`` (len(rows), m) at the start solve's poses are not white over
    their low-tension stretches: lag-1 autocorrelation above the file's ``stiction_autocorrelation``
    on at least its ``stiction_min_pairs`` consecutive pairs (a swivel held by friction)."""
    low = _low_tension_swivels(robot, M, Zg)
    out = np.zeros_like(low)
    n = robot.n_cables
    for c in range(n, 2 * n):
        if not low[:, c].any():
            continue
        v = np.full(Zg.shape[0], np.nan)
        v[rows] = u[:, c]
        v[~low[:, c]] = np.nan
        a, b = v[:-1], v[1:]
        ok = np.isfinite(a) & np.isfinite(b)
        if ok.sum() < robot.stiction_min_pairs:
            continue
        den = float(np.sum(a[ok] ** 2))
        if den > 0 and float(np.sum(a[ok] * b[ok])) / den > robot.stiction_autocorrelation:
            out[:, c] = low[:, c]
    return out


def _make_problem(use_chain, robot, t, Zg, prior, q_int, X0, loss, implementation, weak_rows, motion_dof=0.0,
                  extra=None, physics=None):
    """The chain solver's problem, or the GTSAM graph (``gtsam`` / ``reference``)."""
    if not use_chain:
        return _Problem(robot, t, Zg, prior, q_int, X0, loss, implementation == "reference", weak_rows, extra,
                        physics)
    rows = np.unique(np.concatenate([[0], np.asarray(weak_rows, dtype=np.int64)]))
    Mp = np.zeros((rows.size, 4, 4))
    Mp[:, :3, :3] = rotation_from_rpy(X0[rows, 3:])
    Mp[:, :3, 3] = X0[rows, :3]
    Mp[:, 3, 3] = 1.0
    return ChainProblem(robot, t, Zg, prior, q_int, loss, (rows, Mp, WEAK_PRIOR_SIGMA), WEAK_PRIOR_SIGMA,
                        motion_dof=motion_dof, extra=extra, physics=physics)


def _motion_d2(prob, values) -> np.ndarray:
    """Each WNOA factor's whitened squared error at ``values`` (either engine)."""
    if isinstance(prob, ChainProblem):
        prob._prior_terms(values, None, None, None, False)
        return prob.motion_d2
    return prob.motion_d2(values)


def _confirmed_by_own_row(robot, Zg, M, out, limit, lin, base=None) -> np.ndarray:
    """(N, m) the readings beyond the smoother's gate (``out``) that are a fault of their own: the
    reading's normalized residual against its own row's other readings alone
    (:func:`cablepose.solvers.faults.own_normalized_residuals`) is beyond the same ``limit`` (m,);
    or, where the row cannot judge it (the fit passes through the reading, e.g. the AHRS yaw; 6
    readings or fewer; or a row too little redundant to see it: even if the whole smoother
    residual u were the reading's fault, it would move the row's w by only |u| sqrt(1 - h_cc),
    not beyond ``limit``), its whitened residual jumps against the residuals of the same
    channel's previous and next readings by more than ``limit`` x sqrt(1 + 1 / neighbours) (a
    spike; a slowly varying disagreement is no spike). Every reading the row rejects is dropped,
    so the drops are those of the row test alone plus the spikes a row cannot see.

    The redundancy test matters for sl (8 readings, 2 redundant): a 2 deg swivel spike, 8.4 std
    off the smoothed pose and its neighbours, has 1 - h = 0.08 in its row, so w is 2.2 std, and
    keeping it cost 0.1-0.5% of the sl smoother's mean errors on every regime.

    The smoothed pose averages the neighbouring rows' readings, which makes it more precise than
    one row only when their errors are white. Time-correlated errors do not average out: with a
    10 Hz AHRS and 1 kHz encoders, the 100 swivel readings between two AHRS readings, held by
    stiction at low tension, set the smoothed roll 5-6 deg off with a 0.25 deg std, and the correct
    AHRS roll reading then looked 20 std wrong (0.21% of a healthy driven 1 kHz log's rows dropped
    it). Against its own row's readings (the cables see the roll to about 2 deg) it is 2.8 std,
    and from one AHRS reading to the next its residual changes slowly.

    ``limit`` is the gate widened per channel for heavy tails (swivel stiction,
    :func:`cablepose.solvers.faults.gate_scale`); ``base`` (scalar or (m,)) is the gate without
    the widening, the std the smoother's final consistency check
    (:func:`cablepose.smoothing.statuses.inconsistent_whitened`, flag ``inconsistent``) whitens
    by. The two must agree: a reading beyond ``limit`` in the smoother whose own row puts it
    beyond ``base`` but not beyond ``limit`` (a 2 deg sigma3 spike: 6.9 std off the smoothed pose,
    6.2-6.5 std in its row against a widened 6.6) would be kept, and its row then refused by the
    consistency check. So such a reading is dropped too when its row, with it, fails that check
    and it is a spike, beyond ``base`` in its own row and against its channel's neighbours (the
    jump above, at ``base``): the row is then solved without it (``dropped:<ch>``), as before the
    widening. The gate's candidates include, in a row that check would refuse, the readings
    beyond ``base`` (the smoother's caller). A healthy reading that disagrees slowly (driven logs:
    a swivel held by stiction, the AHRS roll above) is kept as it was, and its row refused
    (``inconsistent``) as before."""
    rows = np.flatnonzero(out.any(axis=1))
    X = np.concatenate([M[rows, :3, 3], rpy_from_rotation(M[rows, :3, :3])], axis=1)
    w, q = own_residuals(robot, Zg[rows], X)
    N, m = out.shape
    U = np.full((N, m), np.nan)
    U[lin.rows[:, None], lin.channels[None, :]] = np.where(lin.used, lin.u, np.nan)
    with np.errstate(invalid="ignore"):
        judged = np.isfinite(w) & (np.abs(U[rows]) * np.sqrt(q) > limit[None, :])
    rejects = np.zeros(out.shape, dtype=bool)
    with np.errstate(invalid="ignore"):
        rejects[rows] = w > limit[None, :]  # the row's own verdict (NaN: none) stands whatever its power
    keep = out.copy()
    keep[rows] &= ~judged | rejects[rows]
    unjudged = np.zeros(out.shape, dtype=bool)
    unjudged[rows] = out[rows] & ~judged
    if unjudged.any():
        jump, lone = _neighbour_jumps(U, unjudged, limit)
        keep[unjudged] = rejects[unjudged] | jump[unjudged] | lone[unjudged]  # a lone reading: the smoother decides
    if base is not None:
        # the final consistency check's verdict on keeping it (see above): beyond the unwidened
        # gate in its own row and against its channel's neighbours, in a row refused with it
        b = np.broadcast_to(np.asarray(base, dtype=float), (m,))
        spike = np.zeros(out.shape, dtype=bool)
        with np.errstate(invalid="ignore"):
            spike[rows] = out[rows] & ~keep[rows] & inconsistent_whitened(U[rows])[:, None] & (w > b[None, :])
        if spike.any():
            keep |= spike & _neighbour_jumps(U, spike, b)[0]
    return keep


def _neighbour_jumps(U, cells, limit) -> tuple[np.ndarray, np.ndarray]:
    """(jump, lone), each (N, m), at the readings ``cells`` (N, m) of the whitened residuals ``U``
    (N, m; NaN: unused): ``jump`` where the reading's residual differs from the mean of the same
    channel's previous and next used residuals by more than ``limit`` (m,) x sqrt(1 + 1 /
    neighbours) (a spike; a slowly varying disagreement is none), ``lone`` where it has no
    neighbour to compare with."""
    jump = np.zeros(U.shape, dtype=bool)
    lone = np.zeros(U.shape, dtype=bool)
    for c in np.flatnonzero(cells.any(axis=0)):
        have = np.flatnonzero(np.isfinite(U[:, c]))
        at = np.searchsorted(have, np.flatnonzero(cells[:, c]))
        prev = np.where(at > 0, U[have[np.maximum(at - 1, 0)], c], np.nan)
        nxt = np.where(at + 1 < have.size, U[have[np.minimum(at + 1, have.size - 1)], c], np.nan)
        nb = np.isfinite(prev).astype(int) + np.isfinite(nxt).astype(int)
        ref = np.where(nb > 0, (np.nan_to_num(prev) + np.nan_to_num(nxt)) / np.maximum(nb, 1), np.nan)
        i = have[at]
        with np.errstate(invalid="ignore"):
            jump[i, c] = np.abs(U[i, c] - ref) > limit[c] * np.sqrt(1.0 + 1.0 / np.maximum(nb, 1))
        lone[i, c] = nb == 0
    return jump, lone


def smooth_trajectory(
    robot: Robot,
    t,
    measurements,
    *,
    params: SmootherParams | None = None,
    initial=None,
    progress: bool = False,
    extra_factors=None,
    tensions=None,
    **options,
) -> SmoothResult:
    """Smooth the whole trajectory.

    ``params``: :class:`~cablepose.smoothing.params.SmootherParams` (default: its defaults);
    keyword ``options`` of its field names replace single fields (``marginals=True``).
    ``prior``: :class:`MotionPrior` (default WNOA with q from the data). ``initial``: (N, 6)
    starting poses, or None for batch DK (``init_termination``, default Algorithm 2 (3 sigma))
    with failed rows interpolated. ``loss``: ``none``, ``huber``, ``cauchy`` (per channel, as
    GTSAM's ``noiseModel.Robust``) or a :class:`~cablepose.solvers.robust.RobustLoss`.
    ``gate_probability``: chi-square gate of each channel's whitened residual after
    convergence (None: no gate); at most ``max_gate_rounds`` drop-and-re-solve rounds (and as many
    re-solves with the motion prior loosened, which do not count against them); when more
    than ``max_gate_fraction`` of the readings are beyond the gate nothing is dropped (the
    prior or the noise model is at fault, not the channels) and ``stop_reason`` says so.
    ``implementation``: ``vectorized`` (the compiled chain solver of
    :mod:`cablepose.smoothing.chain`; ``gtsam`` without numba), ``gtsam`` (the same factors as
    ``JacobianFactor``s, eliminated by GTSAM) or ``reference`` (CustomFactors; slow).
    ``motion_loss``: ``none`` (default: Gaussian WNOA factors) or ``student`` (Gaussian up to
    the mean whitened error, a Student-t tail with ``motion_dof`` degrees of freedom beyond: an
    abrupt change of motion, e.g. a 25 cm jump, is not smeared over its neighbours). Use
    ``student`` together with a robust measurement ``loss`` (``huber``): with Gaussian
    measurements a spiked channel then pulls its row's pose instead of being rejected
    (measured: 6 of the row's 11 channels dropped, against 2 with ``huber``). Only the compiled
    chain solver has it: ``gtsam`` and ``reference`` use ``none`` (GTSAM's
    ``WnoaMotionFactorPose3`` cannot be wrapped in a robust noise model from Python) and say so
    in ``stop_reason``.
    ``motion_gate``: the motion prior's own chi-square gate (WNOA, Gaussian motion loss): a
    factor beyond it is loosened until it fits and the log re-solved (flag ``motion_break``).
    Measured on the 73,891-sample eq. 18 log (20 Hz, sli): mean position error 0.46 mm with it,
    1.18 mm without (Gaussian errors; 0.68 against 1.31 mm with realistic errors).
    ``systematic``: add to the covariance of every row its readings determine the effect of
    the errors that do not average out (bias, drift, stiction), measured from the residuals
    (:mod:`cablepose.smoothing.systematic`); False: the marginal covariance alone.
    ``marginals``: marginal covariances from the last Gauss-Newton iteration's Bayes net (its
    linearization point is the final estimate or one converged step before it), or, with
    ``marginals_relinearize``, from a new linearization at the final estimate (exact, one more
    linearization and elimination).
    ``extra_factors``: the user's own GTSAM factors on the pose and twist keys
    (:mod:`cablepose.smoothing.user_factors`; docs/graph.md): linearized by GTSAM at every
    iteration and added to the compiled chain system when each touches one state or two
    consecutive ones; otherwise the whole solve runs on GTSAM (``implementation="gtsam"``, its own
    elimination) and ``stop_reason`` says so. ``SmoothResult.engine`` names what ran.
    ``dynamics``: Newton-Euler between consecutive states with the tensions eliminated
    (:mod:`cablepose.smoothing.physics`, :mod:`cablepose.models.dynamics`; WNOA prior and an
    underactuated robot only): vectorized blocks in the compiled chain, GTSAM
    ``DynamicsFactor`` objects on the GTSAM path. ``statics``: the static equilibrium of every
    pose (:func:`cablepose.models.statics.statics_residual`; quasi-static logs only, an
    underactuated robot), vectorized the same way. ``tensions`` (N, n) N, measured (the log's
    tau columns; issue 21): slack cables flagged, and dropped where the slack is sustained
    (:func:`cablepose.solvers.dk.apply_slack`, as :func:`cablepose.solvers.dk.solve_trajectory`); with the parameter
    ``tensions``, the measured tensions' wrench balance joins every pose, each row's 6 rows under a
    Cauchy loss at the 99.9% chi-square quantile (:mod:`cablepose.smoothing.tension_terms`; flag
    ``tensions_conflict`` where the final solution is beyond it).
    """
    from cablepose.solvers.batch import solve_batch

    p = resolve_params(SmootherParams, params, options, "smooth_trajectory")
    prior, sensors, init_termination, loss = p.prior, p.sensors, p.init_termination, p.loss
    gate_probability, max_gate_rounds, max_gate_fraction = p.gate_probability, p.max_gate_rounds, p.max_gate_fraction
    max_iterations, rel_tol, step_tol = p.max_iterations, p.rel_tol, p.step_tol
    marginals, marginals_relinearize, implementation = p.marginals, p.marginals_relinearize, p.implementation
    max_std, motion_loss, motion_dof = p.max_std, p.motion_loss, p.motion_dof
    systematic, motion_gate = p.systematic, p.motion_gate
    dynamics, statics = p.dynamics, p.statics
    tic = time.perf_counter()
    timings = {}
    if implementation not in IMPLEMENTATIONS:
        raise ValueError(f"implementation: expected one of {IMPLEMENTATIONS}, got {implementation!r}")
    use_chain = implementation == "vectorized" and chain_available()
    engine_note = ""
    if implementation == "vectorized" and not use_chain:
        implementation = "gtsam"
        engine_note = "engine: GTSAM (numba is not importable: no compiled chain solver)"
    if motion_loss not in MOTION_LOSSES:
        raise ValueError(f"motion_loss: expected one of {MOTION_LOSSES}, got {motion_loss!r}")
    if motion_loss == "student" and not (np.isfinite(motion_dof) and motion_dof > 0):
        raise ValueError(f"motion_dof: expected Student-t degrees of freedom > 0, got {motion_dof}")
    motion_note = ""
    if motion_loss == "student" and (not use_chain or prior.model != "wnoa"):
        if prior.model == "wnoa":
            motion_note = f"motion loss: Gaussian (the {implementation} path has no robust WNOA factor)"
        motion_dof = 0.0
    elif motion_loss == "none":
        motion_dof = 0.0
    L = as_loss(loss)
    t = np.asarray(t, dtype=float)
    Z = measurement_matrix_mask(robot, measurements, sensors)
    N, m = Z.shape
    # the dynamics' centre-of-mass offset is estimated for every sensor set, in x and y (COM_AXES):
    # a constant error of the file's centre of mass counted as white noise per interval is a
    # confident wrong answer (quasi-static sl, Table 3 Gaussian errors, a file off by 5 mm: 10x
    # worse than without the dynamics with it fixed, 1.04x estimated). Without a measured tilt (sl,
    # si) a horizontal offset is a tilt of the equilibrium: the readings' tilt decides it, their
    # systematic errors included (docs/physics.md)
    dynamics_com = p.dynamics_com and dynamics
    if not (p.dynamics_com_axes and set(p.dynamics_com_axes) <= set("xyz")):
        raise ValueError(f"dynamics_com_axes: expected platform axes among 'xyz', got {p.dynamics_com_axes!r}")
    com_axes = tuple("xyz".index(a) for a in sorted(set(p.dynamics_com_axes)))
    if N == 0:
        raise ValueError("measurements: the log has no rows")
    extra = UserFactors(extra_factors, N, prior.model == "wnoa") if extra_factors is not None else None
    if extra is not None and not len(extra):
        extra = None
    if extra is not None and use_chain and not extra.chain:
        use_chain, implementation = False, "gtsam"
        engine_note = _join(engine_note, "engine: GTSAM elimination (a user factor couples samples that are not "
                                         "consecutive: the compiled chain solver cannot take it)")
        if motion_dof > 0:
            motion_note, motion_dof = "motion loss: Gaussian (the gtsam path has no robust WNOA factor)", 0.0
    if t.shape != (N,):
        raise ValueError(f"t: expected {N} sample times, got shape {t.shape}")
    if not np.all(np.isfinite(t)):
        raise ValueError(f"t: sample time of row {int(np.flatnonzero(~np.isfinite(t))[0])} is not finite")
    if N > 1 and not np.all(np.diff(t) > 0):
        raise ValueError(f"t: sample times must be strictly increasing (row {int(np.flatnonzero(np.diff(t) <= 0)[0]) + 1})")
    if gate_probability is not None and not 0 < gate_probability < 1:
        raise ValueError(f"gate_probability: expected a probability in (0, 1) or None, got {gate_probability}")
    term = init_termination or paper_setting("B-3sigma", robot)
    Zs = np.where(np.isinf(Z), np.nan, Z)
    T_meas, T_std = measured_tensions(robot, t, tensions, N)
    Zs, slack_flags = apply_slack(robot, Zs, tensions, t)
    if p.tensions and T_meas is None:
        raise ValueError("smooth_trajectory: tensions=True needs the measured tensions (tensions=...)")
    tension_terms = TensionTerms(robot, T_meas, T_std) if p.tensions else None
    message = np.full(N, "", dtype=object)
    for i in np.flatnonzero(np.isinf(Z).any(axis=1)):
        message[i] = "infinite reading(s) dropped: " + ", ".join(np.array(robot.channel_names)[np.isinf(Z[i])])
    need_psd = prior.model == "wnoa" and not prior.has_psd
    dk = None
    if initial is not None:
        X_init = np.asarray(initial, dtype=float)
        if X_init.shape != (N, 6):
            raise ValueError(f"initial: expected ({N}, 6), got {X_init.shape}")
    if initial is None or need_psd:
        # no covariances: the std limits of ``term`` are applied without them, and the psd
        # solves its own converged DK (psd.converged_dk) with covariances
        dk = _dk(solve_batch(robot, Zs, term, covariance=False, faults=None))
    # channels the fault detectors (cablepose.solvers.faults: range, frozen, slip) reject are missing
    fault_note = ""
    try:
        fault_mask, fault_kinds, gate_scale = _fault_mask(robot, t, Zs, dk.xyz_rpy if dk is not None else X_init)
    except Exception as exc:  # a detector's failure must not stop the run: said in stop_reason
        fault_mask, fault_kinds, gate_scale = np.zeros(Zs.shape, dtype=bool), {}, np.ones(Zs.shape[1])
        fault_note = f"fault detection failed ({type(exc).__name__}: {exc}); no channel was rejected by it"
    Zs_faults = np.where(fault_mask, np.nan, Zs)
    if fault_mask.any() and dk is not None:  # DK again on the rows that lost a channel
        rows = np.flatnonzero(fault_mask.any(axis=1))
        start = np.where(np.isfinite(dk.xyz_rpy[rows]).all(axis=1, keepdims=True), dk.xyz_rpy[rows], np.nan)
        start = np.where(np.isfinite(start), start, interpolate_failed(dk.xyz_rpy, dk.ok)[rows])
        sub = solve_batch(robot, Zs_faults[rows], term, start, covariance=False, faults=None)
        dk.xyz_rpy[rows], dk.ok[rows] = sub.xyz_rpy, sub.ok
    X0 = interpolate_failed(dk.xyz_rpy, dk.ok) if initial is None else X_init
    q_int, psd_est = _choose_psd(robot, t, Zs_faults, dk, prior)
    timings["initial"] = time.perf_counter() - tic
    used_prior = prior
    psd_note = ""
    if prior.model == "wnoa":
        if psd_est is not None:
            q_whole = psd_est.q
        elif prior.has_psd:
            q_whole = prior.q
        else:
            q_whole = FALLBACK_PSD
            psd_note = (f"WNOA q could not be estimated (batch DK solved {int(dk.ok.sum())} samples): "
                        f"loose default q = {FALLBACK_PSD[0]:g}")
        used_prior = prior.with_psd(q_whole)
    if fault_mask.any():
        names_all = np.array(robot.channel_names)
        for i in np.flatnonzero(fault_mask.any(axis=1)):
            note = f"dropped {', '.join(names_all[fault_mask[i]])} (fault detection)"
            message[i] = f"{message[i]}; {note}" if message[i] else note
    # a sample whose model is invalid at its starting pose cannot enter the graph
    R0 = rotation_from_rpy(X0[:, 3:])  # once: the validity test and the starting values
    start_valid = predict(robot, R0, X0[:, :3], jacobians=False).valid
    bad_start = (~start_valid & np.isfinite(Zs_faults)).any(axis=1)
    Zg = Zs_faults.copy()
    Zg[bad_start] = np.nan
    for i in np.flatnonzero(bad_start):
        message[i] = "measurement dropped: the model is invalid at the starting pose"

    M0 = np.zeros((N, 4, 4))
    M0[:, :3, :3] = R0
    M0[:, :3, 3] = X0[:, :3]
    M0[:, 3, 3] = 1.0
    V0 = initial_twists(M0, t, prior.min_dt_s) if prior.model == "wnoa" else None
    if use_chain:
        values = ChainValues.from_matrices(M0, V0)
    else:
        values = gtsam.Values()
        for k in range(N):
            values.insert(pose_key(k), gtsam.Pose3(M0[k]))
        if V0 is not None:
            for k in range(N):
                values.insert(twist_key(k), V0[k])

    dropped = np.zeros((N, m), dtype=bool)
    gate = None if gate_probability is None else float(np.sqrt(chdtri(1, gate_probability)))
    history: list = []
    total_it = 0
    stops = []
    observable0 = own_information(robot, M0, Zg, term.max_condition, variance=False)[0]  # = observable_samples'
    weak_rows = np.flatnonzero(np.isfinite(Zg).any(axis=1) & ~observable0)
    if prior.model == "wnoa" and not prior.has_psd:
        # the q learned from the log is not trusted across long gaps (psd.loosen_long_gaps)
        determined0 = np.isfinite(Zg).any(axis=1) & observable0
        speeds = peak_speeds(t, X0, np.flatnonzero(determined0))
        q_int, long_gaps = loosen_long_gaps(t, q_int, determined0, speeds)
        if long_gaps:
            total = sum(g[2] for g in long_gaps)
            psd_note = _join(psd_note, f"WNOA q raised to the kinematic level (peak speeds {speeds[1]:.3g} m/s, "
                                       f"{speeds[0]:.3g} rad/s) over {len(long_gaps)} gap(s) of >= {MIN_GAP_S:g} s "
                                       f"({total:.3g} s in all)")
    physics, physics_note = None, ""
    widened_swivels: list = []  # the swivels held by stiction, widened in the dynamics solve
    # the dynamics solve's statistical stop (DYNAMICS_STOP_SPREAD): lengths and attitude measured
    # every sensor set (sl too since the centre-of-mass offset is estimated for it: DYNAMICS_STOP_SPREAD)
    loose_stop = dynamics
    if dynamics or statics or tension_terms is not None:
        if dynamics and prior.model != "wnoa":
            raise ValueError("dynamics: the Newton-Euler factor needs the WNOA prior's twist states")
        # the centre-of-mass offset as one estimated variable: the compiled chain only (its
        # Schur-complement solve); the GTSAM path keeps the file's centre of mass, its std in the noise
        dyn_terms = DynamicsTerms(robot, t, prior.min_dt_s, estimate_com=dynamics_com and use_chain,
                                  com_axes=com_axes) if dynamics else None
        share = dyn_terms is not None and dyn_terms.n_global > 0  # the statics rows share the offset
        # without the dynamics the statics rows estimate the offset themselves (x and y, the file's
        # std its prior): a constant error of the file's centre of mass counted as white noise per
        # row does not average out over the log (quasi-static sl, Table 3 Gaussian errors, a file off
        # by 1 std: 0.38 cm against 0.061 without the statics rows, the std covering 2% of the rows)
        # Not without lengths (si): the statics rows alone set the position along the platform's
        # x there (``statics_only``), an offset of the same direction is then free to wander
        # (quasi-static realistic si with the right file: 13.7 mm, 13.8 cm against 0.84 counted white)
        own = (statics and not dynamics and p.statics_com and robot.center_of_mass_std_m > 0
               and bool(com_axes) and bool(np.isfinite(Zg[:, :robot.n_cables]).any()))
        share = share or own
        # their noise without the estimated components' share; a pinned z moves the equilibrium's
        # moment by dz (R e_z) x (-e_z), at most dz sin(tilt): the largest tilt of the start's poses
        pinned_z = share and 2 not in com_axes
        tilt = float(np.arccos(np.clip(np.nanmin(R0[:, 2, 2]), -1.0, 1.0))) if pinned_z else 0.0
        srobot = dataclasses.replace(robot, center_of_mass_std_m=robot.center_of_mass_std_m * np.sin(min(tilt, 0.5 * np.pi))
                                     ) if share else robot
        cuts = [b for _, b in psd_est.jumps_s] if psd_est is not None else ()  # no motion fit across a jump
        ssig = (statics_motion_sigmas(srobot, t, Zg, cuts_s=cuts) if p.statics_motion else
                np.tile(statics_sigmas(srobot), (N, 1)) if share or (dynamics and statics) else None)
        if dynamics and statics:  # the equilibrium's model error shares the Newton-Euler rows' correlation time
            ssig = ssig * statics_correlation_scale(t)[:, None]
        physics = PhysicsTerms([dyn_terms, StaticsTerms(robot, N, ssig, share_com=share,
                                                        com_axes=(dyn_terms.com_axes if dyn_terms is not None
                                                                  else com_axes) if share else (),
                                                        own_prior=own)
                                if statics else None, tension_terms])
    prob = _make_problem(use_chain, robot, t, Zg, prior, q_int, X0, L, implementation, weak_rows, motion_dof, extra,
                         physics)
    motion_scale = np.ones(max(N - 1, 0))
    broken = np.zeros(max(N - 1, 0), dtype=bool)  # intervals the motion gate loosened
    for t0, t1 in psd_est.jumps_s if psd_est is not None else ():  # and the q estimate's jumps (loose q)
        broken[(t[:-1] >= t0) & (t[1:] <= t1)] = True
    motion_gate_d2 = (None if gate_probability is None or prior.model != "wnoa" or motion_dof > 0 or not motion_gate
                      else float(chdtri(12, gate_probability)))
    if physics is not None:
        # the twists of the starting values are finite differences of per-sample poses: their
        # accelerations are noise, far from any Newton-Euler balance. The smoother without the
        # physics first, then with it from there.
        plain = _make_problem(use_chain, robot, t, Zg, prior, q_int, X0, L, implementation, weak_rows, motion_dof,
                              extra)
        values, rep = gauss_newton(values, plain.linearize, plain.cost, plain.ordering,
                                   solve=plain.solve if use_chain else None, max_iterations=max_iterations,
                                   rel_tol=rel_tol, step_tol=step_tol, progress=progress, desc="smooth (no physics)",
                                   spread_tol=DYNAMICS_START_SPREAD if dynamics else 0.0)
        rep.bayes_net = None
        del plain
        plain_values = values
        if tension_terms is not None:  # the platform's motion as the tension rows' model error
            tension_terms.set_motion(t, values)
        if physics.n_global:  # the global variables start at their prior mean
            if use_chain:
                values = values.with_globals(np.zeros(physics.n_global))
            else:
                values.insert(COM_KEY, np.zeros(physics.n_global))
        if (use_chain and physics.n_global) or statics:
            held_sw = (_held_swivels(robot, prob.poses(plain_values), Zg, prob.rows,
                                     prob.linearize_meas(plain_values).u) if robot.stiction_std_scale > 1.0
                       else np.zeros(Zg.shape, dtype=bool))
            if not dynamics and ssig is not None:
                # the statics rows alone: only where they are kept (a moving row's statics rows
                # are too wide to stand in for the swivel's tilt information)
                held_sw &= statics_rows_worth(robot, ssig)[:, None]
            widened_swivels = [robot.channel_names[c] for c in np.flatnonzero(held_sw.any(axis=0))]
            if held_sw.any():
                prob.std_scale = np.where(held_sw, robot.stiction_std_scale, 1.0)
                prob.set_measurements(Zg)
                physics_note = _join(physics_note, f"{int(held_sw.sum())} low-tension swivel reading(s) with "
                                                   f"correlated residuals widened {robot.stiction_std_scale:g}x "
                                                   f"in the {'dynamics' if dynamics else 'statics'} solve (stiction)")
        if rep.failed:
            return _failed_result(robot, t, Zs, message, rep.stop_reason, rep.error_history, used_prior, psd_est,
                                  timings, tic)
        total_it += rep.iterations
    # the motion prior's loosening and the channel gate have a budget of max_gate_rounds re-solves
    # each: on a log with a jump the loosening alone used all 3 rounds, the channel gate never ran
    # and a reading beyond it stayed (fault matrix jump_25cm: a sigma3 spike the split-log runs
    # drop had its row refused ``inconsistent``)
    gate_rounds = loosened = 0
    for rnd in range(2 * max_gate_rounds + 1):
        if rnd:
            prob.set_measurements(Zg)
        # with the physics: up to PHYSICS_ATTEMPTS solves, each from the last one's values with the
        # noise evaluated again at its start (measured: a solve stopped at the iteration limit is
        # often converged by the next, e.g. sl on the swing)
        for _attempt in range(1 if physics is None else PHYSICS_ATTEMPTS):
            if physics is not None:
                physics.refresh()  # the physics noise at this solve's start, held through it
            c_start = _globals(values) if physics is not None and physics.n_global else None
            values, rep = gauss_newton(values, prob.linearize, prob.cost, prob.ordering,
                                       solve=prob.solve if use_chain else None, max_iterations=max_iterations,
                                       rel_tol=rel_tol if physics is None else max(rel_tol, PHYSICS_REL_TOL),
                                       decrement_tol=0.0 if physics is None else PHYSICS_DECREMENT_TOL,
                                       decrement_spread=0.0 if physics is None else PHYSICS_DECREMENT_SPREAD,
                                       spread_tol=(0.0 if physics is None else DYNAMICS_STOP_SPREAD if loose_stop
                                                   else PHYSICS_DECREMENT_SPREAD),
                                       spread_predicted=DYNAMICS_STOP_PREDICTED if physics is not None and loose_stop
                                       else 0.0,
                                       step_tol=step_tol, progress=progress,
                                       desc="smooth" if rnd == 0 else f"smooth (re-solve {rnd})")
            history.extend(rep.error_history)
            total_it += rep.iterations
            if not use_chain and c_start is not None:
                prob.keep_global_covariance(rep.bayes_net)
            if (rep.converged and c_start is not None and _attempt + 1 < PHYSICS_ATTEMPTS
                    and _offset_moved(_globals(values) - c_start, getattr(prob, "global_covariance", None))):
                continue  # the offset moved far from where this solve started: one more from there
            if rep.converged or rep.failed:
                break
        stops.append(rep.stop_reason)
        if physics is not None and not rep.converged and not rep.failed:
            # the physics solve did not converge: no unconverged answer from it; the smoother
            # without the physics, from its own converged solution, and said so
            physics_note = (f"physics factor(s) not converged ({rep.stop_reason}): the solution without them is "
                            "kept")
            physics = None
            prob = _make_problem(use_chain, robot, t, Zg, prior, q_int * motion_scale[:, None], X0, L,
                                 implementation, weak_rows, motion_dof, extra)
            values, rep = gauss_newton(plain_values, prob.linearize, prob.cost, prob.ordering,
                                       solve=prob.solve if use_chain else None, max_iterations=max_iterations,
                                       rel_tol=rel_tol, step_tol=step_tol, progress=progress,
                                       desc="smooth (without the physics)")
            history.extend(rep.error_history)
            total_it += rep.iterations
            stops[-1] = rep.stop_reason
        if rep.failed:
            return _failed_result(robot, t, Zs, message, rep.stop_reason, history, used_prior, psd_est, timings, tic)
        if gate is None or gate_rounds == max_gate_rounds:
            break
        if motion_gate_d2 is not None and prob.wnoa and N > 1 and loosened < max_gate_rounds:
            # the motion prior's own gate: a WNOA factor whose whitened error is beyond the
            # chi-square(12) gate is an abrupt change of motion (a jump, a push) the prior cannot
            # follow; its q is scaled until it fits (d2 -> 12) and the log re-solved before any
            # channel is judged, so the rows around it keep their readings
            d2 = _motion_d2(prob, values)
            bad = d2 > motion_gate_d2
            if bad.any() and bad.mean() <= max_gate_fraction:
                motion_scale[bad] *= d2[bad] / 12.0
                broken |= bad
                rep.bayes_net = None
                scale = getattr(prob, "std_scale", None)
                prob = _make_problem(use_chain, robot, t, Zg, prior, q_int * motion_scale[:, None], X0, L,
                                     implementation, weak_rows, motion_dof, extra, physics)
                if scale is not None:  # the physics solve's widened readings stay widened
                    prob.std_scale = scale
                stops.append(f"motion prior loosened at {int(bad.sum())} interval(s) beyond its gate")
                loosened += 1
                continue
        lin = prob.linearize_meas(values, jacobians=False)
        if getattr(prob, "std_scale", None) is not None:
            # the gate judges every reading against the robot file's std, as the final consistency
            # check does: a reading widened in the physics solve (stiction) is as much a spike
            lin = dataclasses.replace(lin, u=lin.u * prob.std_scale[lin.rows][:, lin.channels])
        out = np.zeros((N, m), dtype=bool)
        au = np.abs(np.nan_to_num(lin.u))
        # beyond the gate scaled as the DK gate; or, in a row the final consistency check would
        # refuse as it stands (statuses.inconsistent_whitened), beyond the gate unscaled (that
        # check's std): the confirmation decides whether the row is solved without it
        refused = inconsistent_whitened(np.where(lin.used, lin.u, np.nan))
        out[lin.rows[:, None], lin.channels[None, :]] = lin.used & (
            (au > gate * gate_scale[lin.channels][None, :]) | (refused[:, None] & (au > gate)))
        if out.any():
            out &= _confirmed_by_own_row(robot, Zg, prob.poses(values), out, gate * gate_scale, lin, gate)
        if not out.any():
            break
        frac = out.sum() / max(int(lin.used.sum()), 1)
        if frac > max_gate_fraction:
            # so many channels beyond the gate: the model (e.g. a too stiff prior) is wrong, not the channels
            stops.append(f"gate not applied: {100 * frac:.2g}% of the channel readings are beyond it "
                         f"(more than {100 * max_gate_fraction:g}%): the motion prior or the noise model does not fit")
            break
        dropped |= out
        Zg = np.where(out, np.nan, Zg)
        gate_rounds += 1
        rep.bayes_net = None  # re-solving: free this solve's linear system first
    stop_reason = stops[0] if len(stops) == 1 else "; ".join(
        [stops[0]] + [s if s.startswith(("gate", "motion prior")) else f"re-solve {i} after the gate: {s}"
                      for i, s in enumerate(stops[1:], 1)])

    timings["solve"] = time.perf_counter() - tic - timings["initial"]
    M = prob.poses(values)
    X = np.concatenate([M[:, :3, 3], rpy_from_rotation(M[:, :3, :3])], axis=1)
    if prior.model == "wnoa":
        twist = prob.twists(values)
    else:
        twist = initial_twists(M, t, prior.min_dt_s)
    r, _ = measurement_residuals(robot, X, Zs)
    final = prob.linearize_meas(values, jacobians=False)
    cost = np.zeros(N)
    cost[final.rows] = final.cost
    cov = np.full((N, 6, 6), np.nan)
    tcov = np.full((N, 6, 6), np.nan)
    if marginals:
        t_m = time.perf_counter()
        # the last iteration's Bayes net: linearized at the final values or one converged step before
        reuse = rep.converged and implementation != "reference" and not marginals_relinearize and physics is None
        held = getattr(prob, "physics", None)
        if physics is not None:
            # the covariance leaves the physics rows out: their model errors (centre of mass, the
            # unmodelled forces) are correlated over many samples, not white, and counted as white
            # they made the std too small (swing, sl: 66% of the rows within 3 std, 99% without
            # them); the std is then the one without physics, which the smaller errors make
            # conservative
            prob.physics = None
        S = prob.marginals(values, rep.bayes_net if reuse else None)
        prob.physics = held
        rep.bayes_net = None
        cov = S[:, :6, :6].copy()
        if prob.wnoa:
            tcov = S[:, 6:, 6:].copy()
        del S
        timings["marginals"] = time.perf_counter() - t_m

    has = np.isfinite(Zg).any(axis=1)
    # one pass over the rows' own information at the final poses: observable_samples' rule (cond
    # exact where not observable) and own_pose_variance (Zg is prob.Zg: the gate loop ends on it)
    observable, cond, own_var = own_information(robot, M, Zg, term.max_condition)
    status = np.empty(N, dtype=object)
    status[:] = Status.SMOOTHED
    prior_only = has & ~observable
    status[prior_only] = Status.PRIOR_ONLY
    status[~has] = Status.BRIDGED
    names = np.array(robot.channel_names)
    flags = np.full(N, "", dtype=object)
    converged = rep.converged
    at_break = np.zeros(N, dtype=bool)
    at_break[:-1] |= broken
    at_break[1:] |= broken
    for i in range(N) if not converged else np.flatnonzero(dropped.any(axis=1) | prior_only | fault_mask.any(axis=1)
                                                            | at_break):
        tok = [f"{kind}:{c}" for kind, mk in fault_kinds.items() for c in names[mk[i]]]
        tok += [f"dropped:{c}" for c in names[dropped[i]]]
        if at_break[i]:
            tok.append("motion_break")
        if prior_only[i]:
            tok.append("prior_only")
        if not converged:
            tok.append("not_converged")
        flags[i] = ";".join(tok)
    for i, toks in slack_flags.items():
        for tok in toks.split(";"):
            flags[i] = add_flag(flags[i], tok)
    if tension_terms is not None and physics is not None:
        for i in np.flatnonzero(tension_terms.conflict):
            flags[i] = add_flag(flags[i], "tensions_conflict")
    if not converged:
        note = f"the smoother did not converge ({rep.stop_reason}): poses and std may be off"
        message = np.array([f"{mm}; {note}" if mm else note for mm in message], dtype=object)
    for i in np.flatnonzero(dropped.any(axis=1)):
        note = "channel(s) rejected by the residual gate: " + ", ".join(names[dropped[i]])
        message[i] = f"{message[i]}; {note}" if message[i] else note
    n_used = np.isfinite(Zg).sum(axis=1)
    for i in np.flatnonzero(prior_only):
        why = (f"{int(n_used[i])} residuals, need at least 6" if n_used[i] < 6 else
               f"whitened Jacobian condition number {cond[i]:.3g} > {term.max_condition:g}")
        note = f"own measurements cannot determine the pose ({why}): pose from the motion prior"
        message[i] = f"{message[i]}; {note}" if message[i] else note
    for i in np.flatnonzero(~has):
        message[i] = message[i] or "no measurement: pose from the motion prior"
    physics_out = {}
    if physics is not None and physics.n_global and getattr(prob, "global_covariance", None) is not None:
        # the centre-of-mass offset, one variable of the whole log (its std: the dynamics solve's
        # last linearization; at the prior's where the log cannot tell it), the std scaled by the
        # dynamics rows' a-posteriori variance factor where they fit worse than their declared
        # noise (an unmodelled force then moves the offset more than the declared noise says)
        dyn = next((t_ for t_ in physics.terms if isinstance(t_, DynamicsTerms)), None)
        if dyn is None:  # the statics rows' own offset (no dynamics factor)
            dyn = next(t_ for t_ in physics.terms if isinstance(t_, StaticsTerms))
            vf = float("nan")
        else:
            vf = dyn.variance_factor(values)
        axes = list(dyn.com_axes)
        est = _globals(values)
        com = np.zeros(3)  # the components not estimated stay at the file's: offset 0, the prior's std
        com[axes] = est
        com_std = np.full(3, float(robot.center_of_mass_std_m))
        est_std = np.sqrt(np.diag(prob.global_covariance)) * np.sqrt(max(1.0, vf if np.isfinite(vf) else 1.0))
        com_std[axes] = np.minimum(est_std, robot.center_of_mass_std_m)  # never beyond the prior's
        # an offset beyond its prior (chi-square, one dof per estimated component, p = 0.01) is
        # the dynamics model's missing force taken up by the offset, not a centre of mass: said
        # so, never reported as measured
        prior_chi2 = float(np.sum((est / robot.center_of_mass_std_m) ** 2)) if robot.center_of_mass_std_m > 0 \
            else (0.0 if not np.any(est) else float("inf"))
        limit = float(chdtri(len(axes), COM_PRIOR_P))
        beyond = not prior_chi2 <= limit
        physics_out = {"com_offset_m": com.tolist(), "com_offset_std_m": com_std.tolist(),
                       "com_offset_axes": "".join("xyz"[a] for a in axes),
                       "com_prior_std_m": float(robot.center_of_mass_std_m), "dynamics_variance_factor": vf,
                       "com_offset_prior_chi2": prior_chi2,
                       "com_offset_role": "absorbs_model_error" if beyond else "within_prior",
                       "stiction_widened_swivels": ",".join(widened_swivels),
                       # the robot file's stiction rule (its [dynamics] stiction_* keys) that ran
                       "stiction_rule": {k: getattr(robot, k) for k in STICTION_DEFAULTS}}
        physics_note = _join(physics_note, "centre-of-mass offset estimated: [" + ", ".join(
            f"{1e3 * com[a]:.2f} +- {1e3 * com_std[a]:.2f}" if a in axes else "file's"
            for a in range(3))
            + f"] mm (platform frame x, y, z; prior std {1e3 * robot.center_of_mass_std_m:.3g} mm)"
            + (f"; beyond its prior (chi-square {prior_chi2:.3g} > {limit:.3g}): it takes up"
               " forces the dynamics model lacks, not a centre-of-mass measurement" if beyond else ""))
    for note in (psd_note, fault_note, motion_note, engine_note, physics_note):
        if note:
            stop_reason = f"{stop_reason}; {note}"
    r_used = np.where(np.isfinite(prob.Zg), r, np.nan)  # the gated readings are a subset of Zs's
    reach = within_reach(t, own_var, *prior_growth(used_prior), max_std=max_std)
    if marginals:
        if systematic:
            # errors that do not average out (bias, drift, stiction), measured from the residuals
            from cablepose.smoothing.systematic import add_systematic

            cov, note = add_systematic(robot, t, M, prob.Zg, r_used, cov, self_determined(own_var, max_std))
            if note:
                stop_reason = _join(stop_reason, note)
        # rows their own readings do not determine: the kinematic reach widens their std
        cov = reach_covariance(t, cov, self_determined(own_var, max_std), twist)
    status, flags, message, X = requalify_rows(status, cov, flags, message, converged, max_std, robot, X, r_used,
                                               reach)
    timings["total"] = time.perf_counter() - tic
    engine = ("compiled" if use_chain else "gtsam") + (f" + {extra.describe()} (GTSAM-linearized)" if extra else "")
    return SmoothResult(X, status, np.full(N, total_it), cov, r, cost, message, stop_reason, history,
                        twist, tcov, flags, dropped, used_prior, psd_est, timings, engine, physics_out)
