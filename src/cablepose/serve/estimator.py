"""The estimator behind ``cablepose serve``: one sample in, one pose out, causally.

:class:`StreamEstimator` ``.step(t, z, ...)`` runs, per sample, what ``estimate --mode dk`` runs
per row, with the same functions (:func:`cablepose.solvers.dk.solve_sample`, the plausibility
check and its re-seeding, the per-sample fault gate, the range rule) in the same order, so a
recorded log replayed through it gives the same poses as ``solve_trajectory`` on it. What
``estimate`` decides from the whole log is replaced by its causal twin (docs/serve.md):

- the frozen and slip detectors are not run (they judge whole runs and 0.5 s windows on both
  sides of a step: :mod:`cablepose.serve.causal_faults`); the range rule and the per-sample gate
  are, so a stuck or slipped reading is dropped once the motion takes it beyond the gate;
- the plausibility check runs on every row at once (offline: in blocks of 256 rows, re-solving
  from the first implausible one; the outcome is the same);
- honest std: the variance factors are a running robust estimate over the last
  ``factor_rows`` redundant rows (one in ``factor_stride``), refreshed every ``factor_every``
  of them (offline: the whole log);
  until ``MIN_ROWS`` such rows were seen the std is the robot file's and the reply says
  ``warming_up``.

Latency compensation: each reading is used at the time it describes, ``t - delay`` of its
stream (``delays_s``: lengths, swivels, attitude; from the calibration file or declared), or
the time of the packet that brought it when it is held (``hold_s``). Readings are moved to the
solve time t_ref (the freshest stream's time) by the motion model
(:class:`~cablepose.serve.motion.PoseHistory`); the solved pose is then predicted forward to the
requested control instant (or the packet's t), and the horizon reported. The covariance grows
with the prediction's variance.

Bounded work: each step has a deadline (``budget_s`` after receipt). The Gauss-Newton iteration
limit is cut to what the remaining time allows (from a running per-iteration cost); when the
cut stops a solve its last iterate is returned with status ``budget_exceeded``; gate re-solves and
re-seeds are skipped (flag ``budget``) when no time is left.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace

import gtsam
import numpy as np

from cablepose.models.measurements import PoseModelCache, predict, sensor_mask
from cablepose.models.robot import Robot
from cablepose.models.rotations import pose_from_xyz_rpy, rotation_from_rpy, rpy_from_rotation, xyz_rpy_from_pose
from cablepose.serve.causal_faults import CausalRange
from cablepose.serve.motion import PoseHistory
from cablepose.serve.protocol import PAYLOAD_FROM_OUT, FLAG_BITS, Reply, bits_from_mask, make_reply, with_payload
from cablepose.solvers.dk import DKResult, add_flag, apply_slack, gate_removal, solve_sample
from cablepose.solvers.faults import (
    GATE_CONSISTENCY_PROBABILITY,
    GATE_SAME_POSE,
    INCONSISTENT,
    FaultSettings,
    gate_candidates,
)
from cablepose.solvers.guess import guess_from_imu_and_lengths
from cablepose.solvers.honest import MIN_ROWS, NO_REDUNDANCY, inflated_covariance
from cablepose.solvers.leverage import covariance_rows, leverage_residual_rows
from cablepose.solvers.plausibility import PlausibilityCheck, describe, plausibility_codes
from cablepose.solvers.serve_kernel import NEED_REFERENCE_COVARIANCE, STATUS_BUDGET
from cablepose.solvers.termination import PAPER_INITIAL_GUESS, Status, Termination

__all__ = ["ServeSettings", "StreamEstimator", "MODES"]

MODES = ("dk", "window")
_NAN6 = np.full(6, np.nan)
_NAN66 = np.full((6, 6), np.nan)
_NAN27 = [math.nan] * 27  # a reply's payload without a pose


def _finite_bits(x: np.ndarray) -> int:
    """Bit mask of the finite entries (numpy twin of serve_kernel.finite_bits)."""
    return bits_from_mask(np.isfinite(x))
_MEDIAN_CHI2_1 = 0.454936423119572
_HELD, _COMPENSATED, _PREDICTED = (1 << FLAG_BITS[k] for k in ("held", "compensated", "predicted"))
_FLAG_NAMES = tuple((k, 1 << b) for k, b in FLAG_BITS.items())
_HAS_POSE = {st: st.has_pose for st in Status}
_WARM_STATUS = {st: st.ok or st is Status.POORLY_DETERMINED for st in Status}
_OK = {st: st.ok for st in Status}
_VALUE = {st: st.value for st in Status}


def _flag_bits(flags: set) -> int:
    out = 0
    for f in flags:
        out |= 1 << FLAG_BITS[f]
    return out

def _warm(last) -> bool:
    """Whether the next sample starts from ``last``'s pose (else it is re-seeded from an
    independent guess, as ``solve_trajectory`` does after a failed row): a solution, a poorly
    determined one, or a solve the time budget stopped (its last iterate: the budget says nothing
    against the pose, and a re-seed on the Python path costs 1-2 ms, the next packet's budget)."""
    st = last.status
    if _WARM_STATUS[st]:
        return True
    if type(last) is _Last:
        return last.budget
    return last.world_T_platform is not None and "budget_exceeded" in (last.flags or "").split(";")


#: longest automatic hold (s): a stream slower than 1.5 / MAX_AUTO_HOLD_S = 75 Hz is not held (measured
#: with experiments/serve_hold.py: a 10 Hz AHRS held 50 ms gave 0.4-1.1% of rows a 3-sigma-wrong pose)
MAX_AUTO_HOLD_S = 0.02
#: starting estimate of one compiled Gauss-Newton iteration (s); measured 1-3 us on the prototype
ITER_COST_S = 5e-6


@dataclass(frozen=True)
class ServeSettings:
    """Everything the serve estimator needs (the CLI's adapter builds it from the options of
    ``estimate``; see :func:`cablepose.cli.serve.serve_settings`)."""

    termination: Termination
    sensors: str | None = "sli"
    initial: np.ndarray = field(default_factory=lambda: PAPER_INITIAL_GUESS.copy())
    plausibility: PlausibilityCheck | None = PlausibilityCheck()
    faults: FaultSettings | None = FaultSettings()
    loss: str = "none"
    std_inflation: bool = True
    calibration: object | None = None  # cablepose.calibration.Calibration: static corrections (delays: delays_s)
    delays_s: tuple[float, float, float] = (0.0, 0.0, 0.0)  # lengths, swivels, attitude
    hold_s: float | None = None  # use a stream's last reading this long after its packet when one lacks it (0: no;
    # None, the default: 1.5 times the stream's mean gap between readings, learnt from the stream, if <= 20 ms)
    compensate: bool = True  # move delayed / held readings to the solve time, predict to t_control
    motion_model: str = "cv"
    history_s: float = 0.06
    max_rate: float = 20.0  # rad/s: a fitted rotation rate beyond this is not used (no compensation)
    psd: tuple[float, float] = (10.0, 1.0)  # motion-model white-noise level (rad^2/s^3, m^2/s^3)
    budget_s: float = 0.0008
    mode: str = "dk"
    lag_s: float = 0.2
    factor_rows: int = 2000  # redundant rows the running variance factors are estimated from
    factor_every: int = 100  # ... refreshed every this many of them
    factor_stride: int = 4  # one solved row in this many is sampled (the median needs no more)
    # count an undeclared AHRS latency's prior (robot file: attitude_latency_std_ms) in a held attitude's sigma. Off by
    # default: on the realistic 1 kHz swing with a 100 Hz AHRS it took solutions from 99.2% to 58.9% and the error
    # from 0.55 to 0.95 deg for 0.10% -> 0.00% confident-wrong (offline DK without hold: 0.22-0.34%)
    latency_prior: bool = False

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"mode: expected one of {MODES}, got {self.mode!r}")
        for name in ("budget_s", "history_s", "lag_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name}: must be a finite number > 0, got {v}")
        if self.hold_s is not None and not (math.isfinite(self.hold_s) and self.hold_s >= 0):
            raise ValueError(f"hold_s: must be None or a finite number >= 0, got {self.hold_s}")
        if len(self.delays_s) != 3 or not all(math.isfinite(d) and d >= 0 for d in self.delays_s):
            raise ValueError(f"delays_s: expected 3 finite delays >= 0 (lengths, swivels, attitude), got {self.delays_s}")


class _Last:
    """The last result as the next sample needs it: status, pose (R, p; None without one) and
    xyz_rpy; ``budget``: the time budget stopped its solve (R, p: its last iterate);
    ``world_T_platform`` (gtsam.Pose3) is built only when the Python path asks."""

    __slots__ = ("status", "R", "p", "xyz_rpy", "budget", "_pose")

    def __init__(self, status: Status, R, p, xyz_rpy, budget: bool = False):
        self.status, self.R, self.p, self.xyz_rpy, self.budget, self._pose = status, R, p, xyz_rpy, budget, None

    @property
    def ok(self) -> bool:
        return self.status.ok

    @property
    def world_T_platform(self):
        if self._pose is None and self.R is not None:
            self._pose = gtsam.Pose3(gtsam.Rot3(self.R), self.p)
        return self._pose


_KERNEL_STATUS = {1: Status.RESIDUALS, 2: Status.RESIDUAL_NORM, 3: Status.GRADIENT, 4: Status.STEP,
                  5: Status.MAX_ITERATIONS, 6: Status.RANK_DEFICIENT, 7: Status.INVALID_GEOMETRY, 10: Status.DIVERGED,
                  12: Status.RANK_DEFICIENT, 20: Status.POORLY_DETERMINED, 32: Status.MAX_ITERATIONS}


@dataclass(slots=True)
class _Out:
    """What one step produced, before it becomes a Reply."""

    status: str
    xyz_rpy: np.ndarray
    covariance: np.ndarray
    iterations: int = 0
    flags: set = field(default_factory=set)
    bits: int = 0  # flag bits set by the compiled step (beside the names in flags)
    used: np.ndarray | None = None
    used_bits: int = -1  # bit mask of used (-1: from used)
    dropped_bits: int = 0  # channels read but not used
    t_ref: float = math.nan
    message: str = ""


class StreamEstimator:
    """Causal per-sample estimator (module docstring). Not thread-safe: one stream per object."""

    def __init__(self, robot: Robot, settings: ServeSettings):
        self.robot = robot
        self.s = settings
        m = robot.n_channels
        self.m = m
        n = robot.n_cables
        self.term = settings.termination
        self.mask = np.ones(m, dtype=bool) if settings.sensors is None else sensor_mask(robot, settings.sensors)
        self.delay = np.empty(m)
        self.delay[:n], self.delay[n:2 * n], self.delay[2 * n:] = settings.delays_s
        self.att = np.arange(2 * n, m)
        self._off = np.flatnonzero(~self.mask)  # channels the sensor set leaves out
        # the streams (lengths, swivels, attitude) as channel ranges, each trimmed to the sensor set
        # (a stream the sensor set leaves out, or only partly in, is handled channel by channel)
        self._streams = []
        for a, b in ((0, n), (n, 2 * n), (2 * n, m)):
            keep = self.mask[a:b]
            self._streams.append((a, b) if keep.all() else (a, a) if not keep.any() else (a, b))
        self._bounds = np.array(self._streams, dtype=np.int64)
        self._live_td, self._live_held = np.empty(len(self._streams)), np.zeros(len(self._streams), dtype=np.int64)
        self._no_fault = np.zeros(m, dtype=bool)
        self._no_fault.setflags(write=False)
        self._auto_hold = settings.hold_s is None
        self._hold_on = self._auto_hold or settings.hold_s > 0
        self._timed = self._hold_on or any(d > 0 for d in settings.delays_s)
        self._std_file = np.ascontiguousarray(robot.channel_std, dtype=float)
        self._cal = None
        if settings.calibration is not None:
            from cablepose.calibration.params import group_slices

            cal = settings.calibration
            if cal.n_cables != n:
                raise ValueError(f"calibration: made for {cal.n_cables} cables, the robot has {n}")
            v = np.array(cal.value, dtype=float)
            sl = group_slices(n)
            v[sl["imu_delay"]] = 0.0  # the delays are the latency compensation's (delays_s)
            v[sl["swivel_delay"]] = 0.0
            self._cal = replace(cal, value=v)
        self._latency_prior_s = self._attitude_latency_prior(robot, settings)
        self.cache = PoseModelCache(robot)
        self.range = CausalRange(robot) if settings.faults is not None else None
        self.gate = None if settings.faults is None else settings.faults.gate
        self.history = PoseHistory(settings.history_s, settings.motion_model)
        self._kernel = self._compiled_step()
        from cablepose.solvers.kernels import available

        self._move_attitude = self._hold_streams = self._move_held = self._packet_in = self._e2_push = None
        self._finite_bits = _finite_bits
        self._att_out, self._att_var = np.empty(3), np.empty(6)
        if available():
            from cablepose.solvers.serve_kernel import finite_bits, hold_streams, move_attitude, move_held_attitude
            from cablepose.solvers.serve_kernel import rotate_rpy as _rr

            self._hold_streams, self._finite_bits = hold_streams, finite_bits
            self._move_held = move_held_attitude

            self._rotate_rpy = _rr
            self._move_attitude = move_attitude
            from cablepose.solvers.serve_kernel import e2_push, packet_in

            self._packet_in = packet_in
            self._e2_push = e2_push
        else:  # numpy twin
            def _rr(rpy, dphi, out):
                from cablepose.models.lie import so3_exp

                out[:] = rpy_from_rotation((so3_exp(dphi[None])[0] @ rotation_from_rpy(rpy[None])[0])[None])[0]

            self._rotate_rpy = _rr
        # the usual packet's lane (_lean_step): compiled step and bookkeeping, no calibration, held or delayed streams
        self.lean = (self._kernel is not None and self._packet_in is not None and self._cal is None and self._timed
                     and settings.mode == "dk")
        self._bits = np.zeros(1, dtype=np.int64)
        # the fused lane (_fused_step: one compiled call per usual packet), its parameters and result buffers
        self._lean_packet = None
        if self.lean:
            from cablepose.solvers.serve_kernel import lean_packet

            self._lean_packet = lean_packet
            self._zin = np.empty(m)
            self._spar = np.array([settings.max_rate, settings.psd[0], self._latency_prior_s, MAX_AUTO_HOLD_S,
                                   self.history.history_s, self.history.refit_s])
            self._sipar = np.array([self.range is not None, self._auto_hold, self._hold_on, settings.compensate, 1],
                                   dtype=np.int64)
            self._res_f, self._res_i = np.zeros(1), np.zeros(4, dtype=np.int64)
        self._range_lo = self.range.lo if self.range is not None else np.empty(0)
        self._range_hi = self.range.hi if self.range is not None else np.empty(0)
        self.reset()

    @staticmethod
    def _attitude_latency_prior(robot: Robot, settings: ServeSettings) -> float:
        """The std (s) of an AHRS latency the stream's timing does not know, counted (times the
        fitted attitude rate) in a held attitude reading's sigma, as the smoothers count it in
        their std (issue 18 item 6): the calibration's std of ``imu_delay`` when it estimated one,
        0 when the attitude delay is declared (``--delay-ms attitude=...``), else the robot file's
        ``attitude_latency_std_ms`` (the prototype's: 10 ms); 0 unless ``settings.latency_prior``
        (``serve --latency-prior``)."""
        if not settings.latency_prior:
            return 0.0
        cal = settings.calibration
        if cal is not None and "imu_delay_s" in list(getattr(cal, "names", ())):
            k = list(cal.names).index("imu_delay_s")
            if bool(cal.estimated[k]):
                return float(cal.std[k])
        if settings.delays_s[2] > 0:
            return 0.0
        return float(getattr(robot, "attitude_latency_std_s", 0.0))

    def _compiled_step(self):
        """The arguments of the one compiled call per sample
        (:func:`cablepose.solvers.serve_kernel.dk_step`), or None where it does not apply
        (window mode, a robust loss, no numba, a plausibility check with statics, a robot
        that is not suspended): then every sample takes the Python path."""
        from cablepose.solvers.kernels import available, geometry_cached

        plaus = self.s.plausibility
        if (self.s.mode != "dk" or self.s.loss != "none" or not available() or not self.robot.suspended
                or (plaus is not None and plaus.statics)):
            return None
        from cablepose.solvers import serve_kernel as sk
        from cablepose.solvers.leverage import RANK_COND
        from cablepose.solvers.plausibility import workspace_box

        term, m = self.term, self.m
        P, I = sk.PAR, sk.IPAR
        par = np.zeros(len(P))
        par[P["residual_norm_tol"]] = term.residual_norm_tol if term.residual_norm_tol is not None else 0.0
        par[P["step_tol"]], par[P["grad_tol"]] = term.step_tol, term.grad_tol
        par[P["max_condition"]], par[P["max_position_m"]] = term.max_condition, term.max_position_m
        par[P["max_position_std_m"]] = term.max_position_std_m
        par[P["max_rotation_std_rad"]] = term.max_rotation_std_rad
        par[P["gate"]] = self.gate if self.gate is not None else np.inf
        par[P["clearance"]] = plaus.exit_clearance_m if plaus is not None else 0.0
        par[P["rank_cond"]] = RANK_COND
        par[P["gate_margin"]] = getattr(self.s.faults, "gate_margin", FaultSettings.gate_margin)
        par[P["same_position_m"]], par[P["same_rotation_rad"]] = GATE_SAME_POSE
        ipar = np.zeros(len(I), dtype=np.int64)
        ipar[I["max_iterations"]], ipar[I["min_iterations"]] = term.max_iterations, term.min_iterations
        ipar[I["use_tol"]] = term.residual_tol is not None
        ipar[I["plausibility"]] = plaus is not None
        ipar[I["gate"]] = self.gate is not None
        ipar[I["std_inflation"]] = self.s.std_inflation
        ipar[I["min_rows"]], ipar[I["factor_every"]] = MIN_ROWS, self.s.factor_every
        ipar[I["gate_compiled"]] = 1  # a reading beyond the gate is decided in the compiled call (0: the Python path)
        from scipy.special import chdtri  # faults.gate_decide's calm threshold per degree of freedom

        self._chi2 = np.array([chdtri(max(d, 1), GATE_CONSISTENCY_PROBABILITY) for d in range(m + 1)], dtype=float)
        is_angle = np.zeros(m, dtype=np.bool_)
        is_angle[self.robot.angle_channels] = True
        box = workspace_box(self.robot) if plaus is None or plaus.box is None else plaus.box
        self._tol = np.ascontiguousarray(term.residual_tol if term.residual_tol is not None else np.zeros(m), dtype=float)
        self._out_f = np.empty(54 + m)
        self._tol_buf, self._std_buf = np.empty(m), np.empty(m)  # a packet's grown sigma and ITC 5 threshold
        self._out_i = np.zeros(len(sk.OUT_I), dtype=np.int64)
        self._ipar = ipar
        return (sk.dk_step, is_angle, par, ipar, np.ascontiguousarray(box, dtype=float),
                tuple(geometry_cached(self.robot)))

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Back to the state before the first sample (the compiled step's arrays are kept)."""
        self.iter_cost = ITER_COST_S  # running seconds per Gauss-Newton iteration (for the budget)
        self.first = pose_from_xyz_rpy(np.asarray(self.s.initial, dtype=float))
        self.first_vec = xyz_rpy_from_pose(self.first)
        self.last: DKResult | _Last | None = None
        self.rows = 0
        self.held = np.full(self.m, np.nan)
        self.held_t = np.full(self.m, -np.inf)  # the time each held reading describes
        self.held_arrival = np.full(self.m, -np.inf)  # the packet time it came with
        self._gap = np.full(self.m, np.nan)  # mean gap between a stream's readings (s; hold_s None)
        # how long (s) each channel's last reading is used: hold_s, or (hold_s None) 1.5 times the
        # stream's mean gap when that is at most MAX_AUTO_HOLD_S (a slower stream is not held: -1)
        self._limit = np.full(self.m, -1.0 if self._auto_hold else float(self.s.hold_s or 0.0))
        self.e2 = np.full((self.s.factor_rows, self.m), np.nan)
        self._e2count = np.zeros(1, dtype=np.int64)  # rows in e2 so far (shared with the compiled step)
        # each channel's finite e2 values, sorted (serve_kernel.e2_push keeps them in step with the ring)
        self._e2_sorted = np.empty((self.m, self.s.factor_rows))
        self._e2_n = np.zeros(self.m, dtype=np.int64)
        self.factors = np.ones(self.m)
        self._last_R = self._last_p = None  # the last result's pose (the compiled step's warm start)
        self._good_R, self._good_p = self._pose_arrays(self.first)
        self.history.clear()
        if self._lean_packet is not None and self._kernel is not None:  # the fused call's arguments (around R0, p0)
            h = self.history
            step, is_angle, par, ipar, box, geo = self._kernel
            self._fused_a = (self._off, self._zin, self._range_lo, self._range_hi, self._bounds, self.held,
                             self.held_t, self.held_arrival, self._gap, self._limit, self.delay, self._live_td,
                             self._live_held, self._bits, self._spar, self._sipar, self._std_file, self._std_buf,
                             self._tol, self._tol_buf, self._att_out, self._att_var, h._t, h._R, h._p, h.hist,
                             h.fit_t0, h.fit_coef, h.fit_xtx, h.fit_s2, h.fit_R0, h.fit_p0, is_angle, par, ipar, box)
            self._fused_b = (*geo, self.factors, self.e2, self._e2count, self._e2_sorted, self._e2_n, self._chi2,
                             self._out_f, self._out_i, self._res_f, self._res_i)
        if getattr(self, "window", None) is not None:
            self.window.close()
        self.window = None
        if self.s.mode == "window":
            from cablepose.serve.window_stream import StreamWindow

            self.window = StreamWindow(self.robot, self.s.lag_s, sensors=self.s.sensors, initial=self.s.initial,
                                       init_termination=self.term, loss=self.s.loss)
            self._window_cost = 0.0  # running seconds of one window update (the budget's estimate)

    @property
    def e2_rows(self) -> int:
        return int(self._e2count[0])

    def _last_good(self) -> gtsam.Pose3:
        """The last solution's pose (the first guess before one)."""
        return gtsam.Pose3(gtsam.Rot3(self._good_R), self._good_p)

    @staticmethod
    def _pose_arrays(pose: gtsam.Pose3):
        M = pose.matrix()
        return np.ascontiguousarray(M[:3, :3]), np.ascontiguousarray(M[:3, 3])

    def warm_up(self) -> None:
        """Compile and run every per-sample path before the first packet (then reset): the
        compiled step, the Python path (re-seed after a failed sample, the plausibility check of
        an exactly determined sample, the fault gate, the budget's capped solve, the honest std's
        kernels), the motion model and the prediction. Numba compiles (or loads from its cache) a
        kernel at its first call, tens of milliseconds: a packet must never pay that."""
        X0 = np.asarray(self.s.initial, dtype=float)
        n = self.robot.n_cables
        kernel = self._kernel
        rng = np.random.default_rng(0)
        steps = 160 if self.window is None else int(self.s.lag_s / 0.001) + 160  # the window full, then sliding
        for phase in range(2 if self.window is None else 1):  # 0: the compiled step (where it applies), 1: Python
            self.reset()
            self._kernel = kernel if phase == 0 else None
            for k in range(steps):
                Xk = X0 + np.r_[0.001 * np.sin(0.05 * k), 0.001 * np.cos(0.05 * k), 0.0, 0.0, 0.0, 0.002 * k]
                z = predict(self.robot, rotation_from_rpy(Xk[3:][None]), Xk[:3][None], jacobians=False).h[0]
                z = z + 1.5 * self.robot.channel_std * rng.standard_normal(z.size)  # factors > 1: inflated std
                if k == 50:
                    z[0] += 0.05  # beyond the fault gate: dropped and re-solved
                if k == 60:
                    z[:] = np.nan  # a failed sample: the next one is re-seeded
                if k == 70:
                    z[n:2 * n] = np.nan  # 4 lengths and the attitude: exactly determined, plausibility checked
                if self._hold_on and k % 10:
                    z[2 * n:] = np.nan  # a slow AHRS: its reading held
                tc = 0.001 * k + 0.01 if k % 2 else math.nan
                self.step(0.001 * k, z, t_control=tc)
            cost, self.iter_cost = self.iter_cost, 1.0  # no time for a whole solve: the capped one
            self.step(0.001 * steps, z)
            self.iter_cost = cost
            if self.window is not None:  # the window's periodic q update (its batch DK and evidence)
                self.window._update_psd(0.001 * steps, False)
        self._kernel = kernel
        self.reset()

    # ------------------------------------------------------------------ readings
    def _corrected(self, t: float, z: np.ndarray) -> np.ndarray:
        z = np.array(z, dtype=float)
        if self._off.size:
            z[self._off] = np.nan
        if self._cal is not None:
            from cablepose.calibration.model import apply_calibration

            z = apply_calibration(self.robot, np.array([t]), z[None], self._cal)[0]
        return z

    def _readings(self, t: float, z: np.ndarray, flags: set):
        """(readings at the solve time, t_ref, fault mask (m,), sigma (m,) of each reading):
        faults judged on the fresh readings, then held readings added and everything moved to
        t_ref. A held reading's sigma includes the motion model's error over its age (the fit's
        variance plus the white-noise-on-acceleration growth psd h^3 / 3); one that cannot be
        moved (no motion fit yet, or a rate beyond ``max_rate``) is not used, unless
        ``compensate`` is off (then every reading is used as it arrives, with its file sigma)."""
        std = self._std_file
        if self.range is not None and self.range.any(z):
            bad = self.range(z)
            flags.add("fault")
            zc = np.where(bad, np.nan, z)
        else:
            bad = self._no_fault
            zc = z
        if not self._timed:  # no delays, no held readings: every reading is at t
            return zc, t, bad, std
        quick = self._stream_readings(t, zc, None, flags)
        if quick is not None:
            return quick[0], quick[1], bad, quick[2]
        ok = np.isfinite(zc)
        if self._auto_hold:  # each stream's period, learnt from the gaps between its readings
            fresh = ok & np.isfinite(self.held_arrival)
            if fresh.any():
                gap = t - self.held_arrival[fresh]
                g = self._gap[fresh]
                g = np.where(np.isfinite(g), 0.9 * g + 0.1 * gap, gap)
                self._gap[fresh] = g
                self._limit[fresh] = np.where(1.5 * g <= MAX_AUTO_HOLD_S, 1.5 * g, -1.0)
        self.held[ok] = zc[ok]
        self.held_t[ok] = t - self.delay[ok]
        self.held_arrival[ok] = t
        tdesc = np.where(ok, t - self.delay, np.nan)
        live = ok.copy()
        use = None
        if self._hold_on:
            use = ~ok & self.mask & np.isfinite(self.held) & (t - self.held_arrival <= self._limit + 1e-12)
            if use.any():
                zc[use] = self.held[use]
                tdesc[use] = self.held_t[use]
                live |= use
                flags.add("held")
            else:
                use = None
        t_ref = float(np.nanmax(tdesc)) if live.any() else t
        if not self.s.compensate or not live.any():
            return zc, t_ref, bad, std
        late = live & (tdesc < t_ref - 1e-12)
        if not late.any():
            return zc, t_ref, bad, std
        fit = self.history.fit()
        if not fit.ok or fit.rate() > self.s.max_rate:
            if use is not None:  # a held reading that cannot be moved in time is not used
                zc[use] = np.nan
                flags.discard("held")
            return zc, t_ref, bad, std
        n = self.robot.n_cables
        att = late[self.att]
        ta = tdesc[self.att]
        if att.all() and ta.min() == ta.max():
            dphi = fit.displacement(float(ta[0]), t_ref)[0]
            out = np.empty(3)
            self._rotate_rpy(np.ascontiguousarray(zc[self.att]), np.ascontiguousarray(dphi), out)
            zc[self.att] = out
        cab = np.flatnonzero(late[: 2 * n])
        if cab.size:  # lengths and swivels: z + h(T(t_ref)) - h(T(t_desc)), one model call per distinct time
            times = np.unique(tdesc[cab])
            Rs, ps = zip(*(fit.pose_at(tt) for tt in np.r_[t_ref, times]))
            h = predict(self.robot, np.array(Rs), np.array(ps), jacobians=False).h
            for k, tt in enumerate(times, start=1):
                cc = cab[tdesc[cab] == tt]
                d = h[0, cc] - h[k, cc]
                zc[cc] = zc[cc] + np.where(cc >= n, np.angle(np.exp(1j * d)), d)
        flags.add("compensated")
        if use is not None:
            std = std.copy()
            q_rot, q_trans = self.s.psd
            known = {}  # the motion model's variance per age (the channels of a stream share theirs)
            for j in np.flatnonzero(use):
                td = float(tdesc[j])
                if td not in known:
                    h = t_ref - td
                    var = fit.displacement(td, t_ref)[2]
                    known[td] = (float(var[3:].max()) + q_trans * h ** 3 / 3.0,
                                 float(var[:3].max()) + q_rot * h ** 3 / 3.0)
                v = known[td][0 if j < n else 1]
                if j >= 2 * n:  # an undeclared AHRS latency: attitude rate x its prior std
                    v += (fit.rate() * self._latency_prior_s) ** 2
                std[j] = math.sqrt(std[j] ** 2 + v)
        return zc, t_ref, bad, std

    def _stream_readings(self, t: float, zc: np.ndarray, ok: np.ndarray, flags: set):
        """:meth:`_readings` stream by stream (lengths, swivels, attitude), for the usual packet in
        which each stream is wholly present or wholly absent: the same state, the same rules,
        the same result, with scalar decisions (the bookkeeping in one compiled call,
        :func:`cablepose.solvers.serve_kernel.hold_streams`, where numba is there). None for any
        other packet (the channel-by-channel rules then run)."""
        if self._hold_streams is not None:
            n_live = self._hold_streams(t, zc, self._bounds, self.held, self.held_t, self.held_arrival, self._gap,
                                        self._limit, self.delay, self._auto_hold, self._hold_on, MAX_AUTO_HOLD_S,
                                        self._live_td, self._live_held)
            if n_live < 0:
                return None
            live_t = [(a, b, td, h) for (a, b), td, h in zip(self._streams, self._live_td.tolist(),
                                                             self._live_held.tolist()) if td == td]
        else:
            live_t = self._stream_bookkeeping(t, zc, np.isfinite(zc) if ok is None else ok)
            if live_t is None:
                return None
        if not live_t:
            return zc, t, self._std_file
        if any(h for _, _, _, h in live_t):
            flags.add("held")
        return self._stream_tail(zc, live_t, max(td for _, _, td, _ in live_t), flags)

    def _stream_tail(self, zc: np.ndarray, live_t: list, t_ref: float, flags: set):
        """The rest of :meth:`_stream_readings` once the live streams (first, stop, time
        described, held) are known: the late ones moved to t_ref, held sigmas grown."""
        std = self._std_file
        late = [(a, b, td, h) for a, b, td, h in live_t if td < t_ref - 1e-12]
        if not self.s.compensate or not late:
            return zc, t_ref, std
        fit = self.history.fit()
        if not fit.ok or fit.rate() > self.s.max_rate:
            for a, b, _, h in live_t:
                if h:  # a held reading that cannot be moved in time is not used
                    zc[a:b] = np.nan
            flags.discard("held")
            return zc, t_ref, std
        n = self.robot.n_cables
        for a, b, td, h in late:
            if a >= 2 * n and self._move_held is not None and fit.degree == 1 and self._kernel is not None:
                # one compiled call: moved, and (held) its sigma and ITC 5 threshold grown
                lat_var = (fit.rate() * self._latency_prior_s) ** 2 if h else 0.0
                fresh = std is self._std_file
                if self._move_held(zc, a, b, fit.coef, fit.xtx_inv, fit.s2, td - fit.t0, t_ref - fit.t0, h,
                                   t_ref - td, self.s.psd[0], lat_var, fresh, self._std_file, self._std_buf,
                                   self._tol, self._tol_buf, self._att_out, self._att_var):
                    std = self._std_buf
                continue
            if a >= 2 * n and self._move_attitude is not None and fit.degree == 1:  # one compiled call
                out, var = self._att_out, self._att_var
                self._move_attitude(zc[a:b], fit.coef, fit.xtx_inv, fit.s2, td - fit.t0, t_ref - fit.t0, out, var)
                zc[a:b] = out
            elif a >= 2 * n:  # the attitude: rotated by the fitted rotation over (td, t_ref)
                dphi, _, var = fit.displacement(td, t_ref)
                out = np.empty(3)
                self._rotate_rpy(np.ascontiguousarray(zc[a:b]), np.ascontiguousarray(dphi), out)
                zc[a:b] = out
            else:  # lengths or swivels: z + h(T(t_ref)) - h(T(td))
                var = fit.displacement(td, t_ref)[2]
                Rs, ps = zip(fit.pose_at(t_ref), fit.pose_at(td))
                hh = predict(self.robot, np.array(Rs), np.array(ps), jacobians=False).h
                dd = hh[0, a:b] - hh[1, a:b]
                zc[a:b] = zc[a:b] + (np.angle(np.exp(1j * dd)) if a >= n else dd)
            if h:
                if std is self._std_file or std is self._std_buf:
                    std = std.copy()
                age = t_ref - td
                q_rot, q_trans = self.s.psd
                v = (float(var[3:].max()) + q_trans * age ** 3 / 3.0 if a < n
                     else float(var[:3].max()) + q_rot * age ** 3 / 3.0)
                if a >= 2 * n:  # an undeclared AHRS latency: attitude rate x its prior std
                    v += (fit.rate() * self._latency_prior_s) ** 2
                std[a:b] = np.sqrt(std[a:b] ** 2 + v)
        flags.add("compensated")
        return zc, t_ref, std

    def _stream_bookkeeping(self, t: float, zc: np.ndarray, ok: np.ndarray):
        """The numpy twin of :func:`~cablepose.solvers.serve_kernel.hold_streams` (no numba): the
        live streams as (first, stop, time described, held), or None (the channel rules decide)."""
        kinds = []
        for a, b in self._streams:  # classify first: nothing changes when the answer is None
            if a == b:
                continue
            k = np.count_nonzero(ok[a:b])
            if k == b - a:
                kinds.append((a, b, True))
            elif k:
                return None
            else:
                ha = self.held_arrival[a:b]
                if ha.min() != ha.max():  # its readings came with different packets
                    return None
                kinds.append((a, b, False))
        live_t = []  # (first, stop, time described, held)
        for a, b, present in kinds:
            if present:
                d = self.delay[a]
                if self._auto_hold and math.isfinite(self.held_arrival[a]):
                    gap = t - self.held_arrival[a]
                    g = self._gap[a]
                    g = 0.9 * g + 0.1 * gap if math.isfinite(g) else gap
                    self._gap[a:b] = g
                    self._limit[a:b] = 1.5 * g if 1.5 * g <= MAX_AUTO_HOLD_S else -1.0
                self.held[a:b] = zc[a:b]
                self.held_t[a:b] = t - d
                self.held_arrival[a:b] = t
                live_t.append((a, b, t - d, False))
            elif (self._hold_on and t - self.held_arrival[a] <= self._limit[a] + 1e-12
                  and math.isfinite(self.held[a])):
                zc[a:b] = self.held[a:b]
                live_t.append((a, b, float(self.held_t[a]), True))
        return live_t

    # ------------------------------------------------------------------ DK
    def _remaining(self, deadline: float) -> float:
        return deadline - time.perf_counter()

    def _solve(self, z, guess, deadline, flags: set) -> DKResult:
        """solve_sample, its iteration limit cut to the time left (status budget_exceeded then)."""
        term = self.term
        cap = int(self._remaining(deadline) / self.iter_cost) if math.isfinite(deadline) else term.max_iterations
        t0 = time.perf_counter()
        if cap >= term.max_iterations or self.s.loss != "none":
            res = solve_sample(self.robot, z, guess, term, cache=self.cache, covariance=True, loss=self.s.loss)
        else:
            res = self._capped(z, guess, max(cap, 1), flags)
        dt = time.perf_counter() - t0
        if res.iterations:  # clipped: one stall of the machine (or a compilation) does not starve the next solves
            self.iter_cost = 0.95 * self.iter_cost + 0.05 * min(max(dt / res.iterations, 1e-7), 10 * ITER_COST_S)
        return res

    def _capped(self, z, guess, cap: int, flags: set) -> DKResult:
        res = solve_sample(self.robot, z, guess, self.term.with_options(max_iterations=cap), cache=self.cache)
        if res.status is not Status.MAX_ITERATIONS:
            return res
        flags.add("budget")
        from cablepose.solvers.kernels import sample_gauss_newton

        zz = np.array(z, dtype=float)
        zz[~self.mask] = np.nan
        pose = guess if isinstance(guess, gtsam.Pose3) else pose_from_xyz_rpy(np.asarray(guess, dtype=float))
        M = pose.matrix()
        code, k, r, cost, g, st, cond, cov, R, p = sample_gauss_newton(
            self.robot, zz, self.term.with_options(max_iterations=cap), np.ascontiguousarray(M[:3, :3]),
            np.ascontiguousarray(M[:3, 3]))
        best = gtsam.Pose3(gtsam.Rot3(R), p)
        return DKResult(Status.MAX_ITERATIONS, k, best, xyz_rpy_from_pose(best), r, cost, g, st, cov, cond,
                        np.isfinite(zz), "budget", "budget_exceeded")

    def _seed(self, z, last: DKResult | None):
        g, ok = guess_from_imu_and_lengths(self.robot, z[None])
        if ok[0]:
            return g[0]
        fb = self.first_vec[3:] if last is None or not last.ok else last.xyz_rpy[3:]
        g, ok = guess_from_imu_and_lengths(self.robot, z[None], fallback_rpy=fb)
        return g[0] if ok[0] else self.first_vec

    def _gated(self, z, res: DKResult, deadline, flags: set) -> DKResult:
        """solvers.dk._gated with a deadline (same rule, same order): while the largest
        |r / std| is beyond the gate, re-solve without each of
        :func:`~cablepose.solvers.faults.gate_candidates` and keep the removal that leaves the
        lowest whitened cost (:func:`~cablepose.solvers.faults.gate_decide`); a sample no single
        removal explains is not solved (``inconsistent``). A gate step whose re-solves the budget
        cannot pay for is skipped (flag ``budget``). The compiled step runs its twin
        (:func:`cablepose.solvers.serve_kernel.gate_step`, with the sample's sigmas: a held
        reading's grown ones, where this uses the robot file's); this runs where it does not (no
        numba, a robust loss, the window, a sample handed back)."""
        robot = self.robot
        std = robot.channel_std
        names = robot.channel_names
        margin = getattr(self.s.faults, "gate_margin", FaultSettings.gate_margin)
        dropped = []
        z = np.array(z, dtype=float)
        while True:
            e = np.abs(res.residuals) / std
            fin = np.isfinite(e)
            if fin.sum() <= 6:
                break
            worst = int(np.argmax(np.where(fin, e, -1.0)))
            if not e[worst] > self.gate:
                break
            cand = gate_candidates(robot, z[None], res.xyz_rpy[None])
            n_try = int((cand[0] >= 0).sum())
            if self._remaining(deadline) < 2 * n_try * self.iter_cost * max(res.iterations, 3):
                flags.add("budget")
                break
            choice, best, picked = gate_removal(robot, z, res, margin,
                                                lambda z2, start: self._solve(z2, start, deadline, flags), cand)
            if choice == -1:  # no removal distinguishable, and the row as a whole within its noise
                break
            if choice == INCONSISTENT:
                fl = add_flag(res.flags, "inconsistent")
                if best >= 0:
                    fl = add_flag(fl, f"suspect:{names[best]}")
                res = replace(res, status=Status.POORLY_DETERMINED, flags=fl)
                break
            dropped.append(names[choice])
            z, res = picked
        if dropped:
            fl = res.flags
            for nm in dropped:
                fl = add_flag(fl, f"dropped:{nm}")
            res = replace(res, flags=fl)
        return res

    def _implausible(self, res: DKResult) -> bool:
        return bool(plausibility_codes(self.robot, res.xyz_rpy[None], check=self.s.plausibility)[0])

    def _dk(self, z, deadline, flags: set) -> DKResult:
        """One row of solvers.dk.solve_trajectory (plausibility checked on the row at once)."""
        plaus = self.s.plausibility
        last = self.last
        if last is None:
            reseed, guess = False, self.first
        elif _warm(last):
            reseed, guess = False, last.world_T_platform
        else:
            reseed, guess = True, self._last_good()
        if plaus is None:
            reseed, guess = False, self._last_good()
        forced = False
        n_used = int(np.isfinite(z).sum())
        for attempt in range(2):
            if reseed:
                guess = self._seed(z, last)
            res = self._solve(z, guess, deadline, flags)
            if plaus is not None and not reseed and n_used == 6 and res.status.has_pose and self._implausible(res):
                reseed = forced = True
                res = self._solve(z, self._seed(z, last), deadline, flags)
            if self.gate is not None and res.status.has_pose:
                res = self._gated(z, res, deadline, flags)
            if forced and res.status.has_pose:
                res = replace(res, flags=add_flag(res.flags, "reseeded"))
            if plaus is None or not res.status.has_pose or not self._implausible(res):
                break
            if reseed or attempt == 1:
                code = int(plausibility_codes(self.robot, res.xyz_rpy[None], check=plaus)[0])
                res = DKResult(Status.IMPLAUSIBLE, res.iterations, None, _NAN6.copy(), res.residuals, res.cost,
                               res.grad_norm, res.step_norm, _NAN66.copy(), res.condition, res.used,
                               f"implausible solution: {describe(code)}", add_flag(res.flags, "implausible"))
                break
            if self._remaining(deadline) < 3 * self.iter_cost * max(res.iterations, 3):
                flags.add("budget")  # no time to re-seed: keep it, flagged
                res = DKResult(Status.IMPLAUSIBLE, res.iterations, None, _NAN6.copy(), res.residuals, res.cost,
                               res.grad_norm, res.step_norm, _NAN66.copy(), res.condition, res.used,
                               "implausible solution (no time left to re-seed)", add_flag(res.flags, "implausible"))
                break
            reseed = forced = True
        self.last = res
        if res.ok:
            self._good_R, self._good_p = self._pose_arrays(res.world_T_platform)
        return res

    def _fast_dk(self, z, deadline, t_ref: float, std: np.ndarray, flags: set):
        """The sample in one compiled call (:mod:`cablepose.solvers.serve_kernel`): an _Out, or
        None when the sample needs the Python path (a re-seed)."""
        plaus = self.s.plausibility
        last = self.last
        if plaus is None or last is None:
            R0, p0 = self._good_R, self._good_p
        elif _warm(last):
            if isinstance(last, _Last):
                R0, p0 = last.R, last.p
            else:
                R0, p0 = self._pose_arrays(last.world_T_platform)
        else:
            return None  # re-seed from an independent guess: the Python path
        step, is_angle, par, ipar, box, geo = self._kernel
        out_f, out_i = self._out_f, self._out_i
        t0 = time.perf_counter()
        ipar[0] = min(int((deadline - t0) / self.iter_cost), 1 << 30)
        ipar[7] = self.rows % self.s.factor_stride == 0
        tol = (self._tol if std is self._std_file else self._tol_buf if std is self._std_buf  # k sigma of each reading
               else self._tol * (std / self._std_file))
        step(z, std, is_angle, tol, par, ipar, box, R0, p0, *geo, self.factors, self.e2, self._e2count,
             self._e2_sorted, self._e2_n, self._chi2, out_f, out_i)
        it = int(out_i[6])
        if it:
            dt = time.perf_counter() - t0
            self.iter_cost = 0.95 * self.iter_cost + 0.05 * min(max(dt / it, 1e-7), 10 * ITER_COST_S)
        if out_i[0]:
            return None
        code = int(out_i[1])
        status = _KERNEL_STATUS[code]
        bits = int(out_i[3])
        m = self.m
        if bits & NEED_REFERENCE_COVARIANCE:
            bits &= ~NEED_REFERENCE_COVARIANCE
            used = np.isfinite(out_f[54:54 + m])[None]
            cov = inflated_covariance(self.robot, out_f[None, :6], used, self.factors, kernel="numpy")[0]
            if np.isfinite(cov).all():
                bits |= 1 << FLAG_BITS["std_inflated"]
                out_f[18:54] = cov.reshape(-1)
                d = cov.diagonal()
                if status.ok and not (math.sqrt(d[3] + d[4] + d[5]) <= self.term.max_position_std_m
                                      and math.sqrt(d[0] + d[1] + d[2]) <= self.term.max_rotation_std_rad):
                    status = Status.POORLY_DETERMINED
        budget = code == STATUS_BUDGET
        has = status.has_pose or budget
        if has:
            buf = out_f[:54].copy()  # one copy; X, R, p and the covariance are views of it
            X, R, p, cov = buf[:6], buf[6:15].reshape(3, 3), buf[15:18], buf[18:54].reshape(6, 6)
            self.last = _Last(status, R, p, X, budget)
            if status.ok:
                self._good_R, self._good_p = R, p
            self.history.add(t_ref, R, p)
        else:
            self.last = _Last(status, None, None, _NAN6)
            X, cov = _NAN6.copy(), _NAN66.copy()
        name = "budget_exceeded" if budget else status.value
        return _Out(name, X, cov, int(out_i[2]), flags, bits, None, int(out_i[7]), 0, t_ref)

    # ------------------------------------------------------------------ honest std
    def _honest(self, res: DKResult, flags: set) -> DKResult:
        n_res = int(np.isfinite(res.residuals).sum())
        if res.status.has_pose and n_res == 6:
            res = replace(res, flags=add_flag(res.flags, NO_REDUNDANCY))
        if not self.s.std_inflation:
            return res
        if res.status.has_pose and n_res > 6 and self.rows % self.s.factor_stride == 0:
            e2, code = leverage_residual_rows(self.robot, res.xyz_rpy[None], res.residuals[None],
                                              1.0 / self.robot.channel_std)
            if not code[0] and self._e2_push is not None:  # the compiled step's own bookkeeping
                self._e2_push(e2[0], self.e2, self._e2count, self._e2_sorted, self._e2_n, self.factors, MIN_ROWS,
                              self.s.factor_every)
            elif not code[0]:
                self.e2[self.e2_rows % self.s.factor_rows] = e2[0]
                self._e2count[0] += 1
                if self.e2_rows % self.s.factor_every == 0 or self.e2_rows == MIN_ROWS:
                    self._update_factors()
        if self.e2_rows < MIN_ROWS:
            flags.add("warming_up")
        if not (res.status.has_pose and np.any(self.factors > 1.0) and np.isfinite(res.covariance).all()):
            return res
        used = np.isfinite(res.residuals)[None]
        c, code = covariance_rows(self.robot, res.xyz_rpy[None], used, 1.0 / (self.robot.channel_std * self.factors))
        cov = c[0] if not code[0] else inflated_covariance(self.robot, res.xyz_rpy[None], used, self.factors,
                                                         kernel="numpy")[0]
        if not np.isfinite(cov).all():
            return res
        flags.add("std_inflated")
        d = cov.diagonal()
        if res.ok and not (math.sqrt(d[3] + d[4] + d[5]) <= self.term.max_position_std_m
                           and math.sqrt(d[0] + d[1] + d[2]) <= self.term.max_rotation_std_rad):
            return replace(res, covariance=cov, status=Status.POORLY_DETERMINED,
                           message="converged but poorly determined with the stream's variance factors")
        return replace(res, covariance=cov)

    def _update_factors(self) -> None:
        buf = self.e2[: min(self.e2_rows, self.s.factor_rows)]
        f = np.ones(self.m)
        for j in range(self.m):
            v = buf[:, j]
            v = v[np.isfinite(v)]
            if v.size >= MIN_ROWS:
                f[j] = math.sqrt(float(np.median(v)) / _MEDIAN_CHI2_1)
        self.factors[:] = np.maximum(1.0, f)  # in place: the compiled step holds this array

    # ------------------------------------------------------------------ one step
    def step(self, t: float, z, *, t_control: float = math.nan, t_received: float | None = None,
             seq: int = 0, tensions_n=None) -> Reply:
        """Estimate the sample taken at ``t`` (s) with readings ``z`` (m,) (NaN = none) and answer
        with the pose at ``t_control`` (NaN: ``t``). ``t_received``: perf_counter() at receipt
        (the budget counts from it; default now). ``tensions_n`` (n,) N: measured cable tensions
        (not in protocol version 1; Python API only): a confidently slack cable's length and
        swivel are dropped (``solvers.dk.apply_slack`` on the one row, without the offline rule's
        0.1 s duration: one row has no history)."""
        t_recv = time.perf_counter() if t_received is None else t_received
        if self.lean and tensions_n is None and self._kernel is not None and self._hold_streams is not None:
            reply = self._lean_step(t, z, t_control, t_recv, seq)
            if reply is not None:
                return reply
        deadline = t_recv + self.s.budget_s
        flags: set = set()
        zin = self._corrected(t, z)
        if tensions_n is not None:
            slack, _ = apply_slack(self.robot, zin[None], np.asarray(tensions_n, dtype=float).reshape(1, -1),
                                   sustained_s=0.0)
            if not np.array_equal(slack[0], zin, equal_nan=True):
                flags.add("fault")
            zin = slack[0]
        read_bits = self._finite_bits(zin)
        zs, t_ref, bad, std = self._readings(t, zin, flags)
        out = None
        if self._kernel is not None:
            out = self._fast_dk(zs, deadline, t_ref, std, flags)
        if out is not None:
            pass
        elif self.window is not None:
            out = self._window_step(t_ref, zs, flags, deadline)
        else:
            res = self._dk(zs, deadline, flags)
            res = self._honest(res, flags)
            out = self._out(res, flags, t_ref)
        if out.used_bits < 0:
            out.used_bits = bits_from_mask(out.used) if out.used is not None else 0
        out.dropped_bits = read_bits & ~out.used_bits
        self.rows += 1
        return self._reply(out, t, t_control, t_recv, seq)

    def _lean_step(self, t: float, z, t_control: float, t_recv: float, seq: int) -> Reply | None:
        """:meth:`step` for the usual packet, with the same state, rules and results and less
        Python around the compiled calls: the range test, the read mask and the hold bookkeeping
        in one call (:func:`cablepose.solvers.serve_kernel.packet_in`), flags as bits, no
        intermediate objects. None (nothing changed) for a packet the general path must take: a
        length out of range, or a stream partly present. A sample the compiled step hands back
        (a re-seed, fewer than 6 readings, a gate candidate its projection cannot decide)
        finishes on the Python path here; a reading beyond the gate does not (the compiled gate,
        :func:`cablepose.solvers.serve_kernel.gate_step`)."""
        if self._lean_packet is not None:
            return self._fused_step(t, z, t_control, t_recv, seq)
        zin = np.array(z, dtype=float)
        if self._off.size:
            zin[self._off] = np.nan
        bits_in = self._bits
        n_live = self._packet_in(t, zin, self.range is not None, self._range_lo, self._range_hi, self._bounds,
                                 self.held, self.held_t, self.held_arrival, self._gap, self._limit, self.delay,
                                 self._auto_hold, self._hold_on, MAX_AUTO_HOLD_S, self._live_td, self._live_held,
                                 bits_in)
        if n_live < 0:
            return None
        return self._lean_rest(t, zin, n_live, int(bits_in[0]), t_control, t_recv, seq)

    def _lean_rest(self, t: float, zin: np.ndarray, n_live: int, read_bits: int, t_control: float, t_recv: float,
                   seq: int) -> Reply:
        """:meth:`_lean_step` after the packet's bookkeeping (:func:`~cablepose.solvers.serve_kernel.packet_in`:
        ``zin`` with its held readings, the live streams in ``_live_td`` / ``_live_held``)."""
        deadline = t_recv + self.s.budget_s
        flags = 0
        std = self._std_file
        t_ref = t
        if n_live:
            tds = self._live_td.tolist()
            hs = self._live_held.tolist()
            t_ref = -math.inf
            late = 0  # streams whose reading describes an earlier time than t_ref
            for k in range(len(tds)):
                td = tds[k]
                if td == td:
                    if td > t_ref:
                        t_ref = td
                    if hs[k]:
                        flags |= _HELD
            for k in range(len(tds)):
                td = tds[k]
                if td == td and td < t_ref - 1e-12:
                    late += 1
            if late and self.s.compensate:
                att = len(tds) - 1  # the attitude stream (last); its first channel 2n
                fit = self.history.fit()
                if not fit.ok or fit.rate() > self.s.max_rate:
                    for k in range(len(tds)):
                        if tds[k] == tds[k] and hs[k]:  # a held reading that cannot be moved in time is not used
                            a, b = self._streams[k]
                            zin[a:b] = np.nan
                    flags &= ~_HELD
                elif (late == 1 and tds[att] == tds[att] and tds[att] < t_ref - 1e-12 and fit.degree == 1
                      and self._move_held is not None):
                    a, b = self._streams[att]
                    td, h = tds[att], hs[att]
                    lat_var = (fit.rate() * self._latency_prior_s) ** 2 if h else 0.0
                    if self._move_held(zin, a, b, fit.coef, fit.xtx_inv, fit.s2, td - fit.t0, t_ref - fit.t0, h,
                                       t_ref - td, self.s.psd[0], lat_var, True, self._std_file, self._std_buf,
                                       self._tol, self._tol_buf, self._att_out, self._att_var):
                        std = self._std_buf
                    flags |= _COMPENSATED
                else:  # lengths or swivels late too: the general rules (same code as _stream_readings)
                    fs = {nm for nm, bit in _FLAG_NAMES if flags & bit}
                    live_t = [(a, b, td, h) for (a, b), td, h in zip(self._streams, tds, hs) if td == td]
                    zin, t_ref, std = self._stream_tail(zin, live_t, t_ref, fs)
                    flags = _flag_bits(fs)
        res = self._lean_dk(zin, deadline, t_ref, std)
        if res is None:  # the Python path (as step)
            return self._python_reply(zin, deadline, flags, t_ref, read_bits, t, t_control, t_recv, seq)
        name, X, cov, iterations, kbits, used_bits = res
        return self._lean_reply(name, X, cov, iterations, flags | kbits, used_bits, read_bits, t, t_control, t_ref,
                                t_recv, seq, False)

    def _python_reply(self, zin: np.ndarray, deadline: float, flags: int, t_ref: float, read_bits: int, t: float,
                      t_control: float, t_recv: float, seq: int) -> Reply:
        """The lean lanes' sample on the Python path (as :meth:`step`): the DK, honest std, the
        trust checks and the reply, with the packet's flag bits and read readings."""
        fs = {nm for nm, bit in _FLAG_NAMES if flags & bit}
        r = self._dk(zin, deadline, fs)
        r = self._honest(r, fs)
        out = self._out(r, fs, t_ref)
        if out.used_bits < 0:
            out.used_bits = bits_from_mask(out.used) if out.used is not None else 0
        out.dropped_bits = read_bits & ~out.used_bits
        self.rows += 1
        return self._reply(out, t, t_control, t_recv, seq)

    def _lean_reply(self, name: str, X, cov, iterations: int, flags: int, used_bits: int, read_bits: int, t: float,
                    t_control: float, t_ref: float, t_recv: float, seq: int, from_out: bool) -> Reply:
        """The reply of a compiled step's result (both lean lanes): the target instant (the
        packet's t or its control instant), the horizon from ``t_ref``, the prediction to the
        target and its flag. ``from_out``: without a prediction, the reply's payload is taken
        straight from the step's output buffer (the same bytes, not gathered again)."""
        self.rows += 1
        target = t if not math.isfinite(t_control) else float(t_control)
        horizon = target - t_ref
        if abs(horizon) > 1e-12:
            if self.s.compensate and all(map(math.isfinite, X.tolist())):
                X, cov = self._predict(X, cov, t_ref, target)
                flags |= _PREDICTED
        else:
            horizon = 0.0
        reply = make_reply(int(seq), name, target, float(horizon), time.perf_counter() - t_recv, iterations, flags,
                           used_bits, read_bits & ~used_bits, X, cov, self.m)
        if from_out and horizon == 0.0:  # no prediction: the payload is the step's output (X, cov: its copy)
            return with_payload(reply, _NAN27 if self._buf is None else self._buf[PAYLOAD_FROM_OUT].tolist())
        return reply

    def _fused_step(self, t: float, z, t_control: float, t_recv: float, seq: int) -> Reply | None:
        """:meth:`_lean_step` in one compiled call (:func:`cablepose.solvers.serve_kernel.lean_packet`:
        the bookkeeping, the attitude's move, the step and the pose history), the same state,
        rules and results; what it hands back continues on :meth:`_lean_rest` (lengths or
        swivels late, the numpy motion fit) or the Python path (a re-seed, a hand-back)."""
        last = self.last
        warm = True
        if self.s.plausibility is None or last is None:
            R0, p0 = self._good_R, self._good_p
        elif _warm(last):
            if type(last) is _Last:
                R0, p0 = last.R, last.p
            else:
                R0, p0 = self._pose_arrays(last.world_T_platform)
        else:  # re-seed from an independent guess: the Python path, after the readings
            R0, p0 = self._good_R, self._good_p
            warm = False
        deadline = t_recv + self.s.budget_s
        step, is_angle, par, ipar, box, geo = self._kernel
        out_i, res_i = self._out_i, self._res_i
        self._sipar[4] = warm
        t0 = time.perf_counter()
        ipar[0] = min(int((deadline - t0) / self.iter_cost), 1 << 30)
        ipar[7] = self.rows % self.s.factor_stride == 0
        self._lean_packet(t, z, *self._fused_a, R0, p0, *self._fused_b)
        code, flags, use_buf, read_bits = res_i.tolist()
        if code < 0:
            return None
        if code == 1:
            n_live = sum(td == td for td in self._live_td.tolist())
            return self._lean_rest(t, self._zin.copy(), n_live, read_bits, t_control, t_recv, seq)
        t_ref = float(self._res_f[0])
        hand_back, kcode, iterations, bits, _, _, it, used_bits = out_i.tolist()
        if it:
            dt = time.perf_counter() - t0
            self.iter_cost = 0.95 * self.iter_cost + 0.05 * min(max(dt / it, 1e-7), 10 * ITER_COST_S)
        if code == 2:  # the Python path (as _lean_rest)
            return self._python_reply(self._zin.copy(), deadline, flags, t_ref, read_bits, t, t_control, t_recv, seq)
        name, X, cov, iterations, kbits, used_bits = self._lean_result(kcode, iterations, bits, used_bits, t_ref,
                                                                       False)
        return self._lean_reply(name, X, cov, iterations, flags | kbits, used_bits, read_bits, t, t_control, t_ref,
                                t_recv, seq, True)

    def _lean_dk(self, z, deadline, t_ref: float, std: np.ndarray):
        """:meth:`_fast_dk` for :meth:`_lean_step`: (status name, xyz_rpy, covariance, iterations,
        flag bits, used bits), or None when the sample needs the Python path."""
        last = self.last
        if self.s.plausibility is None or last is None:
            R0, p0 = self._good_R, self._good_p
        elif _warm(last):
            if isinstance(last, _Last):
                R0, p0 = last.R, last.p
            else:
                R0, p0 = self._pose_arrays(last.world_T_platform)
        else:
            return None  # re-seed from an independent guess: the Python path
        step, is_angle, par, ipar, box, geo = self._kernel
        out_f, out_i = self._out_f, self._out_i
        t0 = time.perf_counter()
        ipar[0] = min(int((deadline - t0) / self.iter_cost), 1 << 30)
        ipar[7] = self.rows % self.s.factor_stride == 0
        tol = (self._tol if std is self._std_file else self._tol_buf if std is self._std_buf
               else self._tol * (std / self._std_file))
        step(z, std, is_angle, tol, par, ipar, box, R0, p0, *geo, self.factors, self.e2, self._e2count,
             self._e2_sorted, self._e2_n, self._chi2, out_f, out_i)
        hand_back, code, iterations, bits, _, _, it, used_bits = out_i.tolist()
        if it:
            dt = time.perf_counter() - t0
            self.iter_cost = 0.95 * self.iter_cost + 0.05 * min(max(dt / it, 1e-7), 10 * ITER_COST_S)
        if hand_back:
            return None
        return self._lean_result(code, iterations, bits, used_bits, t_ref, True)

    def _lean_result(self, code: int, iterations: int, bits: int, used_bits: int, t_ref: float, add: bool):
        """The compiled step's result (``_out_f``) as :meth:`_lean_dk` returns it, the state
        (``last``, the last good pose, the pose history: ``add``) updated."""
        out_f = self._out_f
        status = _KERNEL_STATUS[code]
        if bits & NEED_REFERENCE_COVARIANCE:
            bits &= ~NEED_REFERENCE_COVARIANCE
            used = np.isfinite(out_f[54:54 + self.m])[None]
            cov = inflated_covariance(self.robot, out_f[None, :6], used, self.factors, kernel="numpy")[0]
            if np.isfinite(cov).all():
                bits |= 1 << FLAG_BITS["std_inflated"]
                out_f[18:54] = cov.reshape(-1)
                d = cov.diagonal()
                if status.ok and not (math.sqrt(d[3] + d[4] + d[5]) <= self.term.max_position_std_m
                                      and math.sqrt(d[0] + d[1] + d[2]) <= self.term.max_rotation_std_rad):
                    status = Status.POORLY_DETERMINED
        budget = code == STATUS_BUDGET
        if budget or _HAS_POSE[status]:
            buf = self._buf = out_f[:54].copy()  # one copy; X, R, p and the covariance are views of it
            X, R, p, cov = buf[:6], buf[6:15].reshape(3, 3), buf[15:18], buf[18:54].reshape(6, 6)
            self.last = _Last(status, R, p, X, budget)
            if _OK[status]:
                self._good_R, self._good_p = R, p
            if add:
                self.history.add(t_ref, R, p)
        else:
            self.last = _Last(status, None, None, _NAN6)
            X, cov = _NAN6.copy(), _NAN66.copy()
            self._buf = None
        return "budget_exceeded" if budget else _VALUE[status], X, cov, iterations, bits, used_bits

    def _out(self, res: DKResult, flags: set, t_ref: float) -> _Out:
        for tok in (res.flags or "").split(";"):
            kind = tok.split(":")[0]
            if kind in ("reseeded", "dropped", "suspect", "no_redundancy", "implausible"):
                flags.add(kind)
            elif kind == "budget_exceeded":
                flags.add("budget")
        status = "budget_exceeded" if res.flags and "budget_exceeded" in res.flags.split(";") else res.status.value
        has = res.status.has_pose or status == "budget_exceeded"
        X = res.xyz_rpy if has else _NAN6.copy()
        if has and res.world_T_platform is not None:
            M = res.world_T_platform.matrix()
            self.history.add(t_ref, M[:3, :3], M[:3, 3])
        return _Out(status, X, res.covariance if has else _NAN66.copy(), int(res.iterations), flags,
                    used=np.isfinite(res.residuals), t_ref=t_ref, message=res.message)

    def _window_step(self, t_ref: float, z, flags: set, deadline: float = math.inf) -> _Out:
        """One sample into the window (:class:`cablepose.serve.window_stream.StreamWindow`, one
        compiled call). Budget: when the time left is below the running cost of an update, the
        update is the light one (one cycle, only the newest states relinearized), flag ``budget``."""
        flags.add("window")
        w = self.window
        t0 = time.perf_counter()
        w.light = deadline - t0 < self._window_cost
        if w.light:
            flags.add("budget")
        status, message, X, cov, R, p = w.serve(t_ref, z)  # views of the window's buffers (the reply copies)
        dt = time.perf_counter() - t0
        self._window_cost = dt if self._window_cost == 0.0 else 0.95 * self._window_cost + 0.05 * min(dt, 0.01)
        if status is None:
            return _Out("rejected", _NAN6.copy(), _NAN66.copy(), 0, flags, used=np.zeros(self.m, bool), t_ref=t_ref,
                        message=message)
        if status.has_pose and math.isfinite(X[0] + X[1] + X[2] + X[3] + X[4] + X[5]):
            self.history.add(t_ref, R, p)
        return _Out(status.value, X if status.has_pose else _NAN6.copy(), cov, 1, flags, used_bits=w.used_bits(z),
                    t_ref=t_ref, message=message)

    def _reply(self, out: _Out, t: float, t_control: float, t_recv: float, seq: int) -> Reply:
        target = t if not math.isfinite(t_control) else float(t_control)
        X, cov = out.xyz_rpy, out.covariance
        horizon = target - out.t_ref if math.isfinite(out.t_ref) else 0.0
        if abs(horizon) > 1e-12 and all(map(math.isfinite, X.tolist())):
            if self.s.compensate:
                X, cov = self._predict(X, cov, out.t_ref, target)
                out.flags.add("predicted")
        elif abs(horizon) <= 1e-12:
            horizon = 0.0
        flags = out.bits
        for f in out.flags:
            flags |= 1 << FLAG_BITS[f]
        return make_reply(int(seq), out.status, target, float(horizon), time.perf_counter() - t_recv, out.iterations,
                          flags, out.used_bits, out.dropped_bits, np.array(X, dtype=float), np.array(cov, dtype=float),
                          self.m)

    def _predict(self, X, cov, t_from: float, t_to: float):
        """The pose moved from t_from to t_to by the motion model; its covariance grown by the
        prediction's variance (world-frame increments turned into the body tangent)."""
        fit = self.history.fit()
        if not fit.ok or fit.rate() > self.s.max_rate:
            return X, cov
        R = rotation_from_rpy(X[3:][None])[0]
        dphi, dp, var = fit.displacement(t_from, t_to)
        from cablepose.models.lie import so3_exp

        R2 = so3_exp(dphi[None])[0] @ R
        h = abs(t_to - t_from)
        q_rot, q_trans = self.s.psd
        grow = var + np.r_[np.full(3, q_rot), np.full(3, q_trans)] * h ** 3 / 3.0
        # tangent of the new pose: body frame of R2
        Rt = R2.T
        add = np.zeros((6, 6))
        add[:3, :3] = Rt @ np.diag(grow[:3]) @ Rt.T
        add[3:, 3:] = Rt @ np.diag(grow[3:]) @ Rt.T
        cov2 = cov + add if np.isfinite(cov).all() else cov
        return np.r_[X[:3] + dp, rpy_from_rotation(R2[None])[0]], cov2
