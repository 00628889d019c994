"""Per-sample direct kinematics by Gauss-Newton on GTSAM factors (paper section 3).

Each sample's graph holds the factors of whatever measurements it has; GTSAM's
``GaussNewtonOptimizer`` is stepped with ``iterate()`` and stopped by the ITCs of
:mod:`cablepose.solvers.termination` (Algorithms 1 and 2). Degenerate samples (too few residuals,
rank-deficient Jacobian, invalid geometry, non-finite measurements, divergence, iteration
limit) come back as results with a status and a NaN pose, never as exceptions.
"""

from __future__ import annotations

import functools
import gc
import math
from dataclasses import dataclass, replace

import gtsam
import numpy as np

from cablepose.factors import (
    ATTITUDE_ANGLES,
    AttitudeFactor,
    CableLengthFactor,
    InvalidGeometryError,
    PoseMeasurementFactor,
    StaticsFactor,
    SwivelAngleFactor,
    robot_noise_model,
    sample_factor,
)

from cablepose.errors import OptionError
from cablepose.models.measurements import PoseModelCache, predict, residuals, sensor_mask
from cablepose.models.robot import Robot
from cablepose.models.rotations import pose_from_xyz_rpy, xyz_rpy_from_pose
from cablepose.models.statics import (
    statics_motion_sigmas,
    statics_residual,
    statics_rows_worth,
    statics_sigmas,
)
from cablepose.models.tension_balance import inertial_wrench_cov_from_poses, tension_balance, tension_stream
from cablepose.solvers.guess import guess_from_imu_and_lengths
from cablepose.solvers.plausibility import describe, plausibility_codes
from cablepose.solvers.slack import SUSTAINED_S, detect_slack
from cablepose.solvers.faults import (
    INCONSISTENT,
    FaultSettings,
    chi2_isf,
    detect_channel_faults,
    gate_candidates,
    gate_decide,
    range_mask,
    whitened_cost,
)
from cablepose.solvers.params import DKParams, resolve_params
from cablepose.solvers.robust import RobustLoss, as_loss, robust_noise_model
from cablepose.solvers.termination import (
    PAPER_INITIAL_GUESS,
    STATUS_BY_CODE,
    Status,
    Termination,
    set_b,
    stop_code,
)
from cablepose.solvers.uncertainty import condition_number, whitened_covariance
from cablepose.results import TableMethods

__all__ = ["DKResult", "DKTrajectory", "solve_sample", "solve_trajectory", "sample_graph", "measurement_matrix_mask",
           "add_flag"]

_NAN6 = np.full(6, np.nan)
GROUPINGS = ("jacobian", "sample", "sensor", "channel")


@functools.lru_cache(maxsize=64)
def _unit(dim: int):
    return gtsam.noiseModel.Unit.Create(dim)


@dataclass(frozen=True, eq=False)
class DKResult(TableMethods):
    """One sample's solution. ``residuals`` are in measurement units (m, rad), NaN where unused."""

    status: Status
    iterations: int
    world_T_platform: gtsam.Pose3 | None
    xyz_rpy: np.ndarray  # [x, y, z, roll, pitch, yaw]; NaN unless ok
    residuals: np.ndarray  # (m,) at the last iterate
    cost: float  # f = 1/2 r^T Q^-1 r (eq. 7); with a robust loss sum_i rho(r_i / sigma_i)
    grad_norm: float  # ||J^T Q^-1 r|| (eq. 10); with a robust loss ||J^T W r||
    step_norm: float  # ||dzeta|| of the last step (inf before any step)
    covariance: np.ndarray  # (6, 6) (J^T Q^-1 J)^-1 in the tangent [omega, v]; NaN unless ok
    condition: float  # condition number of the whitened Jacobian at the last iterate
    used: np.ndarray  # (m,) bool: channels in the problem
    message: str = ""
    flags: str = ""  # ";"-separated tokens (e.g. "reseeded", "dropped:l1"), "" when clean

    @property
    def ok(self) -> bool:
        return self.status.ok


def sample_graph(
    robot: Robot,
    z: np.ndarray,
    key: int,
    cache: PoseModelCache,
    term: Termination | None = None,
    grouping: str = "sample",
    loss: RobustLoss | None = None,
    statics: bool = False,
    statics_sigma=None,
) -> gtsam.NonlinearFactorGraph:
    """Factor graph of one sample from whatever measurements it has (NaN = missing).

    ``grouping="channel"``: a CableLengthFactor per length, a SwivelAngleFactor per swivel
    angle and one AttitudeFactor for the available attitude angles. ``grouping="sensor"``:
    one factor per sensor type (all lengths, all swivel angles, the attitude).
    ``grouping="sample"`` (default): one PoseMeasurementFactor with every available channel.
    All give the same Gauss-Newton steps; fewer factors mean fewer Python callbacks per
    iteration (sample: 2, channel: 18 for sensor set sli).

    With an active robust ``loss`` every channel (each attitude angle too) is its own factor with
    GTSAM's ``noiseModel.Robust`` (the robust weight is per factor, so one bad channel does not
    down-weight the others); ``grouping`` is then ignored.

    ``statics``: add the sample's :class:`~cablepose.factors.StaticsFactor` (issue 21), with the
    equilibrium rows' std per unit weight ``statics_sigma`` (6,) (None: the robot's).
    """
    graph = _sample_graph(robot, z, key, cache, term, grouping, loss)
    if statics:
        graph.add(StaticsFactor(key, robot, sigmas=statics_sigma))
    return graph


def _sample_graph(robot, z, key, cache, term, grouping, loss) -> gtsam.NonlinearFactorGraph:
    n = robot.n_cables
    thr = None if term is None else term.residual_tol
    std = robot.channel_std
    graph = gtsam.NonlinearFactorGraph()
    avail = np.isfinite(z)
    if loss is not None and loss.active:
        for c in np.flatnonzero(avail):
            c = int(c)
            graph.add(PoseMeasurementFactor(key, robot, [c], z[c : c + 1], std[c : c + 1],
                                            None if thr is None else thr[c : c + 1], cache,
                                            noise_model=robust_noise_model(loss, float(std[c]))))
        return graph
    if grouping == "channel":
        for i in np.flatnonzero(avail[:n]):
            graph.add(CableLengthFactor(key, robot, int(i), z[i], std[i], None if thr is None else thr[i], cache))
        for i in np.flatnonzero(avail[n : 2 * n]):
            c = n + i
            graph.add(SwivelAngleFactor(key, robot, int(i), z[c], std[c], None if thr is None else thr[c], cache))
    elif grouping == "sample":
        f = sample_factor(key, robot, z, cache, thr)
        if f is not None:
            graph.add(f)
        return graph
    elif grouping == "sensor":
        for sl in (slice(0, n), slice(n, 2 * n)):
            ch = tuple(int(c) for c in np.flatnonzero(avail[sl]) + sl.start)
            if ch:
                idx = list(ch)
                graph.add(PoseMeasurementFactor(key, robot, idx, z[idx], std[idx], None if thr is None else thr[idx],
                                                cache, noise_model=robot_noise_model(robot, ch)))
    else:
        raise ValueError(f"grouping: expected 'sample', 'sensor' or 'channel', got {grouping!r}")
    att = [a for a in range(3) if avail[2 * n + a]]
    if att:
        ch = [2 * n + a for a in att]
        graph.add(
            AttitudeFactor(
                key, robot, z[ch], [ATTITUDE_ANGLES[a] for a in att], std[ch],
                None if thr is None else thr[ch], cache,
            )
        )
    return graph


def _as_pose(initial) -> gtsam.Pose3:
    if isinstance(initial, gtsam.Pose3):
        return gtsam.Pose3(initial)
    v = np.asarray(initial, dtype=float)
    if v.shape != (6,):
        raise ValueError(f"initial guess: expected a gtsam.Pose3 or [x, y, z, roll, pitch, yaw], got shape {v.shape}")
    return pose_from_xyz_rpy(v)


def _failed(status, k, r, cost, grad, step, cond, used, message="") -> DKResult:
    return DKResult(status, k, None, _NAN6.copy(), r, cost, grad, step, np.full((6, 6), np.nan), cond, used, message)


def _poorly_message(cov: np.ndarray, status: Status) -> str:
    d = np.diag(cov)
    return (f"converged ({status.value}) but poorly determined: position std {100 * np.sqrt(d[3:].sum()):.3g} cm, "
            f"rotation std {np.rad2deg(np.sqrt(d[:3].sum())):.3g} deg")


_NO_LOSS = as_loss("none")
_SENSOR_MASKS: dict = {}
ENGINES = ("numba", "gtsam")


def _sensor_mask(robot: Robot, sensors: str) -> np.ndarray:
    """:func:`sensor_mask`, kept per (robot, sensors) (the per-sample path asks for it every row)."""
    key = (id(robot), sensors)
    hit = _SENSOR_MASKS.get(key)
    if hit is not None and hit[0] is robot:
        return hit[1]
    mask = sensor_mask(robot, sensors)
    mask.setflags(write=False)
    if len(_SENSOR_MASKS) > 64:
        _SENSOR_MASKS.clear()
    _SENSOR_MASKS[key] = (robot, mask)
    return mask


@functools.lru_cache(maxsize=None)
def _engine_default() -> str:
    from cablepose.solvers.kernels import available

    return "numba" if available() else "gtsam"


def _engine(engine: str | None) -> str:
    if engine is None:
        return _engine_default()
    if engine == "numba" and _NUMBA_RESOLVED:  # checked once (solve_sample asks every row)
        return engine
    if engine not in ENGINES:
        raise ValueError(f"engine: expected one of {ENGINES} or None, got {engine!r}")
    if engine == "numba":
        _resolve_numba()
    return engine


_NUMBA_RESOLVED = False


def _resolve_numba() -> None:
    global _NUMBA_RESOLVED
    from cablepose.solvers.kernels import resolve

    resolve("numba")  # says how to get numba when it is missing
    _NUMBA_RESOLVED = True


_sample_gauss_newton = None  # kernels.sample_gauss_newton, imported at the first compiled solve


def _solve_compiled(robot: Robot, z: np.ndarray, initial, termination: Termination, used: np.ndarray,
                    covariance: bool, statics: bool = False, statics_sigma=None) -> DKResult:
    """The ``engine="numba"`` path of :func:`solve_sample` (checks on z already done)."""
    global _sample_gauss_newton
    if _sample_gauss_newton is None:
        from cablepose.solvers.kernels import sample_gauss_newton as _sample_gauss_newton
    if statics:
        return _solve_compiled_statics(robot, z, initial, termination, used, covariance, statics_sigma)[0]
    pose = _as_pose(initial)
    M = pose.matrix()
    out = _sample_gauss_newton(robot, z, termination, np.ascontiguousarray(M[:3, :3]), np.ascontiguousarray(M[:3, 3]))
    return _compiled_result(pose, out, used, termination, covariance)


def _solve_compiled_statics(robot: Robot, z: np.ndarray, initial, termination: Termination, used: np.ndarray,
                            covariance: bool, statics_sigma=None) -> tuple[DKResult, float]:
    """:func:`_solve_compiled` with the statics rows, and their chi-square at the solution
    (:func:`statics_conflict` there, from the same compiled call; NaN without a pose)."""
    from cablepose.solvers.kernels import sample_gauss_newton_statics_chi2, statics_constants_with

    constants, st_tol, _ = _statics_args(robot, termination)
    pose = _as_pose(initial)
    M = pose.matrix()
    *out, chi2 = sample_gauss_newton_statics_chi2(
        robot, z, termination, np.ascontiguousarray(M[:3, :3]), np.ascontiguousarray(M[:3, 3]),
        statics_constants_with(constants, statics_sigma), st_tol)
    return _compiled_result(pose, out, used, termination, covariance), float(chi2)


def _solve_compiled_statics_gated(robot: Robot, z: np.ndarray, initial, termination: Termination, used: np.ndarray,
                                  covariance: bool, statics_sigma=None) -> DKResult:
    """The compiled statics path of :func:`solve_sample` in one kernel call
    (:func:`~cablepose.solvers.kernels.sample_gauss_newton_statics_gated`): the solve with the
    statics rows, their conflict gate at its solution (chi-square above :func:`_statics_gate`: the
    solve without them from there, flagged ``statics_conflict``) and :func:`_statics_only`. The
    same answers as :func:`_solve_compiled_statics`, :func:`statics_conflict` and
    :func:`_solve_compiled` called in turn (tested equal)."""
    run = _gated_run(robot, termination)
    pose = _as_pose(initial)
    M = pose.matrix()
    use = statics_sigma is not None
    *out, _chi2, conflict, k_st = run[0](z, *run[1], np.ascontiguousarray(M[:3, :3]), np.ascontiguousarray(M[:3, 3]),
                                         *run[2], use, np.ascontiguousarray(statics_sigma, dtype=float) if use
                                         else run[4], *run[3])
    if conflict:  # the readings disagree with the equilibrium (a moving platform, a wrong mass model): without statics
        R, p = out[8], out[9]
        start = gtsam.Pose3(gtsam.Rot3(R), p) if k_st else pose  # the statics solution the plain solve started from
        plain = _compiled_result(start, out, used, termination, covariance)
        msg = "statics rows dropped: the readings disagree with the static equilibrium"
        return replace(plain, flags=add_flag(plain.flags, "statics_conflict"),
                       message=f"{plain.message}; {msg}" if plain.message else msg)
    return _statics_only(robot, z, _compiled_result(pose, out, used, termination, covariance), termination, used)


_GATED_RUNS: dict = {}


def _gated_run(robot: Robot, termination: Termination) -> tuple:
    """(kernel, head, mid, tail, NaN sigmas) of :func:`_solve_compiled_statics_gated` for ``robot`` and
    ``termination``, built once per pair (keyed by identity: both are frozen)."""
    key = (id(robot), id(termination))
    hit = _GATED_RUNS.get(key)
    if hit is not None and hit[0] is robot and hit[1] is termination:
        return hit[2]
    from cablepose.solvers.kernels import NO_SIGMAS, sample_gn_statics_gated, statics_constants, statics_gated_args

    constants, st_tol, gate = _statics_args(robot, termination)
    head, mid, tail = statics_gated_args(robot, termination, st_tol, gate,
                                         constants=_statics_constants_cached(robot, statics_constants))
    val = (sample_gn_statics_gated, head, mid, tail, NO_SIGMAS)
    if len(_GATED_RUNS) > 32:
        _GATED_RUNS.clear()
    _GATED_RUNS[key] = (robot, termination, val)
    return val


_STATICS_ARGS: dict = {}


def _statics_args(robot: Robot, termination: Termination) -> tuple:
    """(the compiled statics rows' constants, :func:`statics_tol`, :func:`_statics_gate`) of
    ``robot`` and ``termination``, built once per pair (keyed by identity: both are frozen)."""
    key = (id(robot), id(termination))
    hit = _STATICS_ARGS.get(key)
    if hit is not None and hit[0] is robot and hit[1] is termination:
        return hit[2]
    from cablepose.solvers.kernels import statics_constants

    val = (_statics_constants_cached(robot, statics_constants), statics_tol(robot, termination), _statics_gate(robot))
    if len(_STATICS_ARGS) > 32:
        _STATICS_ARGS.clear()
    _STATICS_ARGS[key] = (robot, termination, val)
    return val


def _compiled_result(pose, out, used: np.ndarray, termination: Termination, covariance: bool) -> DKResult:
    """The DKResult of a compiled sample solve's 10 values (:func:`~cablepose.solvers.kernels.sample_gauss_newton`)
    started from ``pose``."""
    code, k, r, cost, grad_norm, step, cond, cov, R, p = out
    if code <= 4:
        status = STATUS_BY_CODE[code]
        pose = gtsam.Pose3(gtsam.Rot3(R), p) if k else pose
        return _accepted(status, k, pose, r, cost, grad_norm, step, cov, cond, used, termination, covariance)
    if code == 5:
        return _failed(Status.MAX_ITERATIONS, k, r, cost, grad_norm, step, cond, used, "iteration limit reached")
    if code == 6:
        return _failed(Status.RANK_DEFICIENT, k, r, cost, grad_norm, step, cond, used,
                       f"whitened Jacobian condition number {cond:.3g} > {termination.max_condition:g}")
    if code == 7:
        return _failed(Status.INVALID_GEOMETRY, k, r, cost, grad_norm, step, cond, used,
                       "an attachment point is inside a pulley circle or pitch is +-90 deg")
    if code == 10:
        return _failed(Status.DIVERGED, k, r, cost, grad_norm, step, cond, used,
                       f"position {p} left the {termination.max_position_m:g} m bound")
    return _failed(Status.RANK_DEFICIENT, k, r, cost, grad_norm, step, cond, used,
                   f"indeterminate linear system (condition number {cond:.3g})")


def _compiled_result_from(initial, out, used: np.ndarray, termination: Termination, covariance: bool) -> DKResult:
    """:func:`_compiled_result` of a solve started from ``initial`` (a gtsam.Pose3 or a 6-vector),
    the start pose built only where the result needs it (no iteration: the pose is the start)."""
    code, k = out[0], out[1]
    if code <= 4:
        R, p = out[8], out[9]
        pose = gtsam.Pose3(gtsam.Rot3(R), p) if k else _as_pose(initial)
        return _accepted(STATUS_BY_CODE[code], k, pose, out[2], out[3], out[4], out[5], out[7], out[6], used,
                         termination, covariance)
    return _compiled_result(None, out, used, termination, covariance)


def _start_arrays(initial) -> tuple[np.ndarray, np.ndarray]:
    """(R (3, 3), p (3,)) C-contiguous of a start pose (gtsam.Pose3 or [x, y, z, roll, pitch, yaw]),
    the values :func:`_as_pose`'s pose gives the compiled kernels."""
    M = (initial if isinstance(initial, gtsam.Pose3) else _as_pose(initial)).matrix()
    return np.ascontiguousarray(M[:3, :3]), np.ascontiguousarray(M[:3, 3])


class _CompiledRows:
    """The compiled per-row solve of :func:`solve_trajectory`: row ``i`` of ``Z`` solved as
    ``solve_sample(robot, Z[i], initial, termination, covariance=covariance, engine="numba",
    statics=..., statics_sigma=...)`` solves it (grouping ``"jacobian"``, no robust loss, no
    tension rows), with the per-row checks (infinite readings, too few residuals, the statics
    rows' statics-only test) taken for all rows at once and the kernels' constant arguments built
    once: the same results (``tests/test_dk_fast_rows.py`` holds them equal to solve_sample's,
    field by field), without solve_sample's per-call argument handling."""

    def __init__(self, robot: Robot, Z: np.ndarray, termination: Termination, covariance: bool,
                 statics: bool, statics_sigma: np.ndarray | None, warm_poorly: bool = True):
        from cablepose.solvers.kernels import sample_gauss_newton_args

        global _sample_gauss_newton
        if _sample_gauss_newton is None:
            from cablepose.solvers.kernels import sample_gauss_newton as _sample_gauss_newton
        Z = np.array(Z, dtype=float, order="C")  # a writable C copy: one compiled specialization (values unchanged)
        self.robot, self.Z, self.termination, self.covariance = robot, Z, termination, covariance
        m, n = robot.n_channels, robot.n_cables
        self.m = m
        self.warm_poorly = warm_poorly  # a poorly determined row's pose starts the next row (plausibility on)
        self.used = np.isfinite(Z)
        self.n_used = self.used.sum(axis=1)
        self.has_inf = np.isinf(Z).any(axis=1)
        n_len, n_other = self.used[:, :n].sum(axis=1), self.used[:, n:].sum(axis=1)
        # _statics_only returns its input unchanged on rows with lengths and other readings
        self.maybe_statics_only = ~((n_len + n_other >= 6) & (n_len > 0) & (n_other > 0))
        self.need_statics = 6 - statics_dof(robot)
        thr = termination.residual_tol
        self.thr_bad = thr is not None and thr.shape != (m,)
        self.plain = sample_gauss_newton_args(robot, termination)
        self.gated = None
        self.sigmas = None
        if statics:
            kern, head, mid, tail, no_sig = _gated_run(robot, termination)
            self.gated = (kern, tuple(head), tuple(mid), tuple(tail), no_sig)
            if statics_sigma is not None:
                self.sigmas = np.array(statics_sigma, dtype=float, order="C")

    def prepare_runs(self, st_row: np.ndarray, rows_t: list, plausibility, gate, gate_std) -> None:
        """Set up :meth:`run` for :func:`solve_trajectory`'s loop: ``go`` (N,) the rows a run may
        solve (no infinite reading, enough residuals, not exactly six with the plausibility check
        on, no statics-only test, no tension rows), the statics rows per row, the gate."""
        from cablepose.solvers.kernels import NO_SIGMAS, sample_gn_run, statics_constants

        robot, term = self.robot, self.termination
        N, m = self.Z.shape
        # every array argument a writable C-contiguous copy: one compiled specialization for every
        # pass (a read-only robot array would compile the kernel once more)
        st = np.array(st_row, dtype=np.bool_, order="C")
        need = np.where(st, self.need_statics, 6)
        go = ~((self.n_used < m) & self.has_inf) & (self.n_used >= need) & ~(st & self.maybe_statics_only)
        if plausibility is not None:
            go &= self.n_used != 6
        go &= np.fromiter((r is None for r in rows_t), dtype=bool, count=N)
        if self.thr_bad:
            go[:] = False
        self.go, self.st = np.ascontiguousarray(go), st
        kern, head, tail = self.plain
        constants, st_tol, st_gate = _statics_args(robot, term)
        rG, Sst0, mg, floor, s_pen0 = _statics_constants_cached(robot, statics_constants)
        use_sig = self.sigmas is not None
        sig = self.sigmas if use_sig else NO_SIGMAS[None]
        use_gate = gate is not None
        gstd = np.array(robot.channel_std if gate_std is None else gate_std, dtype=float, order="C")
        # head: (std, is_angle, tol, use_tol, rnt, max_it, min_it, step_tol, grad_tol, max_cond, max_pos);
        # tail: (A, D, X, Y, Zx, rad, False, rG0, Sst, mg, floor, s_pen, st_tol) of the plain solve
        self.run_args = (sample_gn_run, (st, use_sig, sig), (
            bool(self.warm_poorly), use_gate, gstd, float(gate) if use_gate else 0.0,
            float(term.max_position_std_m), float(term.max_rotation_std_rad), *head, *tail[:6],
            tail[6], *tail[7:], True, rG, Sst0, float(mg), float(floor), float(s_pen0), float(st_tol),
            float(st_gate)))

    def run(self, i0: int, i1: int, initial, forced: np.ndarray, results: list) -> int:
        """Rows ``i0``.. (at most to ``i1``) solved in one compiled call
        (:func:`~cablepose.solvers.kernels.sample_gn_run`), the first from ``initial``, each next
        one from the last one's solution, their :class:`DKResult` into ``results``, as the per-row
        loop of :func:`solve_trajectory` would give them; returns the first row not solved (the
        loop's own rules take it: a failure, the gate, a re-seed, a row :meth:`prepare_runs` left
        out)."""
        kern, (st, use_sig, sig), rest = self.run_args
        L = i1 - i0
        m = self.m
        code, k = np.empty(L, dtype=np.int64), np.empty(L, dtype=np.int64)
        r, cost, grad = np.empty((L, m)), np.empty(L), np.empty(L)
        step, cond, cov = np.empty(L), np.empty(L), np.empty((L, 6, 6))
        R, p, conf = np.empty((L, 3, 3)), np.empty((L, 3)), np.empty(L, dtype=np.bool_)
        R0, p0 = _start_arrays(initial)
        j = kern(self.Z, self.go, forced, st, use_sig, sig, i0, i1, R0, p0, *rest,
                 code, k, r, cost, grad, step, cond, cov, R, p, conf)
        term, covariance, used = self.termination, self.covariance, self.used
        msg = "statics rows dropped: the readings disagree with the static equilibrium"
        codes, ks, costs, grads, steps, conds = (a[: j - i0].tolist() for a in (code, k, cost, grad, step, cond))
        for q in range(j - i0):
            res = _accepted(STATUS_BY_CODE[codes[q]], ks[q], gtsam.Pose3(gtsam.Rot3(R[q]), p[q]), r[q], costs[q],
                            grads[q], steps[q], cov[q], conds[q], used[i0 + q], term, covariance)
            if conf[q]:
                res = replace(res, flags=add_flag(res.flags, "statics_conflict"),
                              message=f"{res.message}; {msg}" if res.message else msg)
            results[i0 + q] = res
        return j

    def solve(self, i: int, initial, statics: bool) -> DKResult:
        """Row ``i`` from ``initial`` (gtsam.Pose3 or 6-vector), with the statics rows when ``statics``."""
        z, used, n_used, m = self.Z[i], self.used[i], int(self.n_used[i]), self.m
        if n_used < m and self.has_inf[i]:
            bad = self.robot.channel_names[int(np.flatnonzero(np.isinf(z))[0])]
            return _failed(Status.NONFINITE_MEASUREMENT, 0, np.full(m, np.nan), np.nan, np.nan, np.inf, np.nan, used,
                           f"{bad} is infinite")
        need = self.need_statics if statics else 6
        if n_used < need:
            return _failed(Status.TOO_FEW_MEASUREMENTS, 0, np.full(m, np.nan), np.nan, np.nan, np.inf, np.nan, used,
                           f"{n_used} residuals, need at least {need}")
        if self.thr_bad:
            thr = self.termination.residual_tol
            raise ValueError(f"termination {self.termination.name}: residual_tol has {thr.size} entries, the robot "
                             f"has {m} channels")
        R0, p0 = _start_arrays(initial)
        term, cov = self.termination, self.covariance
        if not statics:
            kern, head, tail = self.plain
            return _compiled_result_from(initial, kern(z, *head, R0, p0, *tail), used, term, cov)
        kern, head, mid, tail, no_sig = self.gated
        sig = no_sig if self.sigmas is None else self.sigmas[i]
        *out, _chi2, conflict, k_st = kern(z, *head, R0, p0, *mid, self.sigmas is not None, sig, *tail)
        if conflict:  # as _solve_compiled_statics_gated
            start = gtsam.Pose3(gtsam.Rot3(out[8]), out[9]) if k_st else initial
            plain = _compiled_result_from(start, out, used, term, cov)
            msg = "statics rows dropped: the readings disagree with the static equilibrium"
            return replace(plain, flags=add_flag(plain.flags, "statics_conflict"),
                           message=f"{plain.message}; {msg}" if plain.message else msg)
        res = _compiled_result_from(initial, out, used, term, cov)
        return _statics_only(self.robot, z, res, term, used) if self.maybe_statics_only[i] else res


_STATICS_CONSTANTS: dict = {}


def _statics_constants_cached(robot: Robot, build):
    hit = _STATICS_CONSTANTS.get(id(robot))
    if hit is not None and hit[0] is robot:
        return hit[1]
    if len(_STATICS_CONSTANTS) > 16:
        _STATICS_CONSTANTS.clear()
    val = build(robot)
    _STATICS_CONSTANTS[id(robot)] = (robot, val)
    return val


def statics_tol(robot: Robot, termination: Termination) -> float:
    """ITC 5's threshold on the unit-noise statics rows: the largest k of the termination's
    per-channel thresholds k_i sigma_i (3 with the default set B); inf without ITC 5."""
    if termination.residual_tol is None:
        return np.inf
    return float(np.max(termination.residual_tol / robot.channel_std))


def _stop_code(termination, k, step, grad_norm, r, used, statics_rows, st_tol) -> int:
    """:func:`stop_code`, with ITC 5 also requiring the statics rows within ``st_tol``."""
    code = stop_code(termination, k, step, grad_norm, r, used)
    if code != 1 or statics_rows is None or (np.abs(statics_rows) <= st_tol).all():
        return code
    if grad_norm <= termination.grad_tol:
        return 3
    if step <= termination.step_tol:
        return 4
    return 5 if k >= termination.max_iterations else 0


def check_statics(robot: Robot) -> None:
    """OptionError unless the statics rows add equations (an underactuated robot, n < 6 cables)."""
    if robot.n_cables >= 6:
        raise OptionError(f"--statics: the robot has {robot.n_cables} cables; statics adds no equation to a robot "
                          "with 6 or more cables (it is for underactuated robots)")


def statics_dof(robot: Robot) -> int:
    """Independent equations the statics rows add (6 - n for n < 6 cables, else 0)."""
    return max(0, 6 - robot.n_cables)


def _accepted(status, k, pose, r, cost, grad_norm, step, cov, cond, used, termination, covariance) -> DKResult:
    """The result of a solve that stopped on an ITC: ``poorly_determined`` when the 3-std bound of
    its covariance leaves the termination's accuracy limits, else ``status`` (covariance NaN
    unless requested)."""
    d = cov.diagonal()
    if not (math.sqrt(d[3] + d[4] + d[5]) <= termination.max_position_std_m
            and math.sqrt(d[0] + d[1] + d[2]) <= termination.max_rotation_std_rad):
        return DKResult(Status.POORLY_DETERMINED, k, pose, xyz_rpy_from_pose(pose), r, cost, grad_norm, step,
                        cov, cond, used, _poorly_message(cov, status))
    if not covariance:
        cov = np.full((6, 6), np.nan)
    return DKResult(status, k, pose, xyz_rpy_from_pose(pose), r, cost, grad_norm, step, cov, cond, used)


def solve_sample(
    robot: Robot,
    measurement,
    initial,
    termination: Termination,
    *,
    sensors: str | None = None,
    cache: PoseModelCache | None = None,
    covariance: bool = True,
    grouping: str = "jacobian",
    loss="none",
    engine: str | None = None,
    statics: bool = False,
    tension_rows: tuple | None = None,
    statics_sigma=None,
) -> DKResult:
    """Direct kinematics of one sample (eq. 12 iterated, stopped by ITCs 1-5).

    ``measurement``: (m,) in channel order (l_1..l_n, sigma_1..sigma_n, roll, pitch, yaw),
    m and rad, NaN where missing. ``sensors`` (e.g. ``"li"``) drops the other channels.
    ``initial``: gtsam.Pose3 or [x, y, z, roll, pitch, yaw]. ``grouping``: ``"jacobian"``
    (default): each Gauss-Newton step is GTSAM's solve of one ``JacobianFactor`` built from the
    shared vectorized model (no Python callback); ``"sample"``, ``"sensor"``, ``"channel"``: the
    CustomFactor graph of :func:`sample_graph` stepped by ``GaussNewtonOptimizer`` (the reference
    path, equal to 1e-12). With an active loss the per-channel robust CustomFactors are used.
    ``loss``: robust loss per channel (:func:`~cablepose.solvers.robust.as_loss`: ``"none"``,
    ``"huber"``, ``"cauchy"`` or a RobustLoss with its k); cost, gradient, condition number and
    covariance are then those of the reweighted problem (IRLS weights at the iterate).

    ``engine`` (grouping ``"jacobian"`` without a robust loss): ``"numba"`` runs the whole
    Gauss-Newton of the sample in one compiled call
    (:func:`~cablepose.solvers.kernels.sample_gauss_newton`: the same checks in the same order,
    the exact condition number from the SVD of the whitened Jacobian, the step as the
    least-squares solution from that SVD, i.e. the problem GTSAM's QR solves, GTSAM's retract);
    ``"gtsam"``: each step is GTSAM's solve of one ``JacobianFactor`` (the reference; tested equal:
    the same statuses and iterations, poses to 1e-12); None (default): numba when importable.
    The other groupings and robust losses always step GTSAM's optimizer. The two engines differ
    by rounding only (1e-15 per step), which is invisible where Gauss-Newton converges; on a
    sample that does not converge (e.g. sensors sl with a dead length and no fault detection,
    100 iterations bouncing around a cost of 1e5) any two implementations, GTSAM's own groupings
    included, end at different iterates.

    ``statics`` (issue 21): the sample is also in static equilibrium (quasi-static motion): the
    statics rows of :func:`cablepose.models.statics.statics_residual` (unit noise, 6 - n
    independent equations plus the negative-tension penalty) join every path: the compiled
    kernel, the JacobianFactor step and, as a :class:`~cablepose.factors.StaticsFactor`, the
    CustomFactor graphs. They count in the cost, gradient, rank test, step and covariance; the
    ITCs test the measurement residuals only. A sample then needs 6 - (6 - n) measurements.
    ``statics_sigma`` (6,): the equilibrium rows' std per unit weight at this sample (None: the
    robot's :func:`~cablepose.models.statics.statics_sigmas`; :func:`solve_trajectory` with
    ``statics_motion`` passes :func:`~cablepose.models.statics.statics_motion_sigmas`' row, which
    counts the inertial wrench of the motion the neighbouring readings show).

    ``tension_rows`` (issue 21): (tensions (n,) N, their std (n,) N) measured at the sample: the
    6 unit-noise rows of the wrench balance W tau + w_g = 0
    (:func:`cablepose.models.tension_balance.tension_balance`) join the GTSAM JacobianFactor
    path (the compiled kernel has no tension rows: the sample runs on the GTSAM path). They count
    in the cost, step, rank test and covariance. A solution whose tension rows' chi-square
    exceeds the 1 - TENSION_GATE_P quantile (6 dof) is solved again without them and flagged
    ``tensions_conflict`` (a moving platform, a wrong mass model, a bad load cell).
    """
    plain_grouping, plain_engine = grouping, engine
    if tension_rows is not None:
        tau_s, std_s = (np.asarray(a, dtype=float) for a in tension_rows[:2])
        if not np.isfinite(tau_s).all():
            tension_rows = None
        else:
            tension_rows = (tau_s, std_s, *tuple(tension_rows)[2:3])
            grouping, engine = "jacobian", "gtsam"
    loss = _NO_LOSS if loss is None or (isinstance(loss, str) and loss == "none") else as_loss(loss)
    if statics:
        check_statics(robot)
    if grouping not in GROUPINGS:
        raise ValueError(f"grouping: expected one of {GROUPINGS}, got {grouping!r}")
    m = robot.n_channels
    z = np.array(measurement, dtype=float)  # a copy: inputs are never modified
    if z.shape != (m,):
        raise ValueError(f"measurement: expected {m} values in channel order {robot.channel_names}, got shape {z.shape}")
    if sensors is not None:
        z[~_sensor_mask(robot, sensors)] = np.nan
    used = np.isfinite(z)
    n_used = int(np.count_nonzero(used))
    if n_used < m and np.isinf(z).any():
        bad = robot.channel_names[int(np.flatnonzero(np.isinf(z))[0])]
        return _failed(Status.NONFINITE_MEASUREMENT, 0, np.full(m, np.nan), np.nan, np.nan, np.inf, np.nan, used,
                       f"{bad} is infinite")
    # the statics rows add 6 - n equations, the tension rows 6 (counted as the statics': their
    # moments about the cable directions are what the readings miss; the rank test guards the rest)
    need = 6 - (statics_dof(robot) if statics or tension_rows is not None else 0)
    if n_used < need:
        return _failed(Status.TOO_FEW_MEASUREMENTS, 0, np.full(m, np.nan), np.nan, np.nan, np.inf, np.nan, used,
                       f"{n_used} residuals, need at least {need}")
    thr = termination.residual_tol
    if thr is not None and thr.shape != (m,):
        raise ValueError(f"termination {termination.name}: residual_tol has {thr.size} entries, the robot has {m} channels")
    compiled = grouping == "jacobian" and not loss.active and _engine(engine) == "numba"
    if tension_rows is not None and loss.active:
        tension_rows = None  # the robust per-channel graphs have no tension rows
    if tension_rows is not None:
        # the readings' own solution first: the tension solve starts from it. With
        # TENSION_INNOVATION_TEST, the tension rows there against their noise plus the solution's
        # uncertainty mapped through them (r^T (I + J P J^T)^-1 r) decide before the solve; off:
        # measured on the quasi-static realistic log, it refused the rows whose tilt the AHRS bias
        # had moved, where the tensions help most (the gate after the solve is kept)
        plain = solve_sample(robot, z, initial, termination, cache=cache, covariance=True, grouping=plain_grouping,
                             loss=loss, engine=plain_engine, statics=statics, statics_sigma=statics_sigma)
        if plain.status.has_pose:
            if TENSION_INNOVATION_TEST and tension_innovation(robot, plain, tension_rows) > TENSION_GATE:
                msg = "tension rows dropped: the measured tensions' equilibrium contradicts the readings"
                return replace(plain, covariance=plain.covariance if covariance else np.full((6, 6), np.nan),
                               flags=add_flag(plain.flags, "tensions_conflict"),
                               message=f"{plain.message}; {msg}" if plain.message else msg)
            initial = plain.world_T_platform
        res = _solve_python(robot, z, initial, termination, used, cache, covariance, grouping, loss, statics,
                            tension_rows, statics_sigma)
        if res.status.has_pose and tension_conflict(robot, res.world_T_platform, tension_rows) > TENSION_GATE:
            plain = solve_sample(robot, z, res.world_T_platform, termination, cache=cache, covariance=covariance,
                                 grouping="jacobian", loss=loss, engine=None, statics=statics,
                                 statics_sigma=statics_sigma)
            msg = "tension rows dropped: the readings disagree with the measured tensions' equilibrium"
            return replace(plain, flags=add_flag(plain.flags, "tensions_conflict"),
                           message=f"{plain.message}; {msg}" if plain.message else msg)
        return res
    if compiled:
        if statics:  # the solve and its conflict gate in one kernel call
            return _solve_compiled_statics_gated(robot, z, initial, termination, used, covariance, statics_sigma)
        return _solve_compiled(robot, z, initial, termination, used, covariance)
    res = _solve_python(robot, z, initial, termination, used, cache, covariance, grouping, loss, statics,
                        statics_sigma=statics_sigma)
    if not statics:
        return res
    if res.status.has_pose and statics_conflict(robot, res.world_T_platform, statics_sigma) > _statics_gate(robot):
        # the readings disagree with the equilibrium (a moving platform, a wrong mass model): without statics
        plain = _solve_python(robot, z, res.world_T_platform, termination, used, cache, covariance, grouping, loss,
                              False)
        msg = "statics rows dropped: the readings disagree with the static equilibrium"
        return replace(plain, flags=add_flag(plain.flags, "statics_conflict"),
                       message=f"{plain.message}; {msg}" if plain.message else msg)
    return _statics_only(robot, z, res, termination, used)


#: False-alarm probability of the statics conflict gate (chi-square of the statics rows at the solution).
STATICS_GATE_P = 1e-3
#: False-alarm probability of the tension conflict gate, and its chi-square threshold (6 dof):
#: scipy.stats.chi2.isf(1e-3, 6)
TENSION_GATE_P = 1e-3
#: the innovation test before the tension rows join a sample (:func:`tension_innovation`); off
#: (measured: docs/physics.md, "Moving platforms")
TENSION_INNOVATION_TEST = False
TENSION_GATE = 22.45774448


@functools.lru_cache(maxsize=8)
def _gate_value(dof: int) -> float:
    return float(chi2_isf(dof, STATICS_GATE_P))  # chi2.isf(p, dof), without importing scipy where it can


def _statics_gate(robot: Robot) -> float:
    return _gate_value(max(1, statics_dof(robot)))


def statics_conflict(robot: Robot, pose: gtsam.Pose3, sigmas=None) -> float:
    """Chi-square of the statics rows (equilibrium and tension penalty, unit noise) at a pose: above
    :func:`_statics_gate` (the 1 - STATICS_GATE_P quantile for 6 - n dof) the readings' solution is
    not a static equilibrium within the declared model error (``sigmas``: the rows' std per unit
    weight, as :func:`solve_sample`'s ``statics_sigma``)."""
    M = pose.matrix()
    from cablepose.solvers.kernels import available, statics_constants, statics_constants_with, statics_model_one

    if available():
        ok, e, _, _ = statics_model_one(robot, M[:3, :3], M[:3, 3],
                                        statics_constants_with(_statics_constants_cached(robot, statics_constants),
                                                               sigmas))
    else:
        st = statics_residual(robot, M[None, :3, :3], M[None, :3, 3], jacobians=False, sigmas=sigmas)
        ok, e = bool(st.valid[0]), st.residual[0]
    return float(e @ e) if ok else np.inf


def _extra(tension_rows: tuple):
    """The optional third entry of ``tension_rows``: a (6, 6) model covariance to add, as (1, 6, 6)."""
    return None if len(tension_rows) < 3 or tension_rows[2] is None else np.asarray(tension_rows[2])[None]


def tension_innovation(robot: Robot, plain: DKResult, tension_rows: tuple) -> float:
    """r^T (I + J P J^T)^-1 r of the tension rows (unit noise r, Jacobian J) at a solution of the
    readings alone with covariance P (tangent [omega, v]); inf where undefined."""
    M = plain.world_T_platform.matrix()
    tb = tension_balance(robot, M[None, :3, :3], M[None, :3, 3], tension_rows[0][None], tension_rows[1],
                         extra_cov=_extra(tension_rows))
    P = np.asarray(plain.covariance, dtype=float)
    if not tb.valid[0] or not np.isfinite(P).all():
        return np.inf
    r, J = tb.residual[0], tb.jacobian[0]
    S = np.eye(r.size) + J @ P @ J.T
    return float(r @ np.linalg.solve(S, r))


def tension_conflict(robot: Robot, pose: gtsam.Pose3, tension_rows: tuple) -> float:
    """Chi-square of the tension rows (unit noise, 6 dof) at a pose (inf where undefined)."""
    M = pose.matrix()
    tb = tension_balance(robot, M[None, :3, :3], M[None, :3, 3], tension_rows[0][None], tension_rows[1],
                         jacobians=False, extra_cov=_extra(tension_rows))
    return float(tb.residual[0] @ tb.residual[0]) if tb.valid[0] else np.inf


def _statics_only(robot: Robot, z: np.ndarray, res: DKResult, termination: Termination,
                  used: np.ndarray | None = None) -> DKResult:
    """A statics solution whose readings alone cannot determine the pose (fewer than 6, or a
    whitened Jacobian beyond ``max_condition``: e.g. sensors si) rests on the statics model in
    some direction, where its linearized std proved optimistic (quasi-static realistic log, sensors
    si: of 35 rows solved so, a third inside 3 std and 15 beyond 5 cm): ``poorly_determined``
    (pose kept), flag ``statics_only``."""
    if not res.status.ok:
        return res
    used = np.isfinite(z) if used is None else used
    n = robot.n_cables
    n_len = int(np.count_nonzero(used[:n]))
    n_other = int(np.count_nonzero(used[n:]))
    if n_len + n_other >= 6 and n_len and n_other:
        return res  # lengths and other readings: not statics-only on the workspace (models.observability)
    J = _measurement_jacobian(robot, res.world_T_platform)[used] / robot.channel_std[used][:, None]
    cond = condition_number(J) if used.sum() >= 6 else np.inf
    if cond <= termination.max_condition:
        return res
    return replace(res, status=Status.POORLY_DETERMINED, flags=add_flag(res.flags, "statics_only"),
                   message=f"solvable only through the statics model (readings alone: condition number {cond:.3g}); "
                           "pose kept, not a solution")


def _measurement_jacobian(robot: Robot, pose: gtsam.Pose3) -> np.ndarray:
    M = pose.matrix()
    from cablepose.solvers.kernels import available, pose_model

    if available():
        return pose_model(robot, M[:3, :3], M[:3, 3])[1]
    return predict(robot, M[None, :3, :3], M[None, :3, 3]).J[0]


def _solve_python(robot, z, initial, termination, used, cache, covariance, grouping, loss, statics,
                  tension_rows=None, statics_sigma=None) -> DKResult:
    """The GTSAM paths of :func:`solve_sample` (checks on z already done)."""
    cache = cache if cache is not None else PoseModelCache(robot)
    std_used = robot.channel_std[used]
    pose = _as_pose(initial)
    key = 0
    k = 0
    step = np.inf
    optimizer = None
    backtrack = statics and grouping == "jacobian"  # as the compiled kernel: halve cost-raising steps
    prev_cost, prev_pose, last_dxi, n_half = np.inf, pose, np.zeros(6), 0
    while True:
        h, J, valid = cache.evaluate(pose)
        r = residuals(robot, h, z)
        if backtrack and k > 0 and n_half < 30 and not valid[used].all():
            n_half += 1
            last_dxi = 0.5 * last_dxi
            pose = prev_pose.retract(last_dxi)
            step = float(np.linalg.norm(last_dxi))
            continue
        if not valid[used].all():
            return _failed(Status.INVALID_GEOMETRY, k, r, np.nan, np.nan, step, np.nan, used,
                           "an attachment point is inside a pulley circle or pitch is +-90 deg")
        rw = r[used] / std_used
        Jw = J[used] / std_used[:, None]
        if loss.active:  # IRLS: the whitened system scaled by sqrt(w), as GTSAM's Robust model
            sw = np.sqrt(loss.weight(rw))
            cost = float(loss.rho(rw).sum())
            rw = rw * sw
            Jw = Jw * sw[:, None]
        else:
            cost = 0.5 * float(rw @ rw)
        if tension_rows is not None:
            M = pose.matrix()
            tb = tension_balance(robot, M[None, :3, :3], M[None, :3, 3], tension_rows[0][None], tension_rows[1],
                         extra_cov=_extra(tension_rows))
            if not tb.valid[0]:
                return _failed(Status.INVALID_GEOMETRY, k, r, np.nan, np.nan, step, np.nan, used,
                               "tension balance undefined at the pose (invalid cable model)")
            rw = np.concatenate([rw, tb.residual[0]])
            Jw = np.concatenate([Jw, tb.jacobian[0]])
            cost += 0.5 * float(tb.residual[0] @ tb.residual[0])
        if statics:
            M = pose.matrix()
            st = statics_residual(robot, M[None, :3, :3], M[None, :3, 3], sigmas=statics_sigma)
            if backtrack and k > 0 and n_half < 30 and not st.valid[0]:
                n_half += 1
                last_dxi = 0.5 * last_dxi
                pose = prev_pose.retract(last_dxi)
                step = float(np.linalg.norm(last_dxi))
                continue
            if not st.valid[0]:
                return _failed(Status.INVALID_GEOMETRY, k, r, np.nan, np.nan, step, np.nan, used,
                               "statics undefined at the pose (invalid cable model or degenerate directions)")
            st_rows = st.residual[0]
            rw = np.concatenate([rw, st.residual[0]])
            Jw = np.concatenate([Jw, st.jacobian[0]])
            cost += 0.5 * float(st.residual[0] @ st.residual[0])
            if backtrack:
                if k > 0 and cost > prev_cost and n_half < 30:
                    n_half += 1
                    last_dxi = 0.5 * last_dxi
                    pose = prev_pose.retract(last_dxi)
                    step = float(np.linalg.norm(last_dxi))
                    continue
                n_half, prev_cost = 0, cost
        grad = Jw.T @ rw
        grad_norm = float(np.sqrt(grad @ grad))
        cond = condition_number(Jw)
        if not cond <= termination.max_condition:
            return _failed(Status.RANK_DEFICIENT, k, r, cost, grad_norm, step, cond, used,
                           f"whitened Jacobian condition number {cond:.3g} > {termination.max_condition:g}")
        code = _stop_code(termination, k, step, grad_norm, r, used, st_rows if statics else None,
                          statics_tol(robot, termination) if statics else np.inf)
        if code:
            status = STATUS_BY_CODE[code]
            if not status.ok:
                return _failed(status, k, r, cost, grad_norm, step, cond, used, "iteration limit reached")
            # the one-sided negative-tension penalty rows add no information to the covariance
            cov = whitened_covariance(Jw[: Jw.shape[0] - robot.n_cables] if statics else Jw)
            return _accepted(status, k, pose, r, cost, grad_norm, step, cov, cond, used, termination, covariance)
        try:
            if grouping == "jacobian" and not loss.active:
                # the shared model's Jacobian as one GTSAM linear factor: the same Gauss-Newton
                # step as GaussNewtonOptimizer on the CustomFactors, without Python callbacks
                lin = gtsam.GaussianFactorGraph()
                lin.add(gtsam.JacobianFactor(key, Jw, -rw, _unit(rw.size)))
                last_dxi = lin.optimize().at(key)
                prev_pose = pose
                new_pose = pose.retract(last_dxi)
            elif optimizer is None:
                values = gtsam.Values()
                values.insert(key, pose)
                params = gtsam.GaussNewtonParams()
                params.setMaxIterations(termination.max_iterations + 1)
                graph = sample_graph(robot, z, key, cache, termination, grouping, loss, statics, statics_sigma)
                optimizer = gtsam.GaussNewtonOptimizer(graph, values, params)
                optimizer.iterate()
                new_pose = gtsam.Pose3(optimizer.values().atPose3(key))
            else:
                optimizer.iterate()
                new_pose = gtsam.Pose3(optimizer.values().atPose3(key))
        except InvalidGeometryError as exc:  # a factor met an invalid pose inside the step
            return _failed(Status.INVALID_GEOMETRY, k, r, cost, grad_norm, step, cond, used, str(exc))
        except Exception as exc:  # GTSAM raised: report, never crash
            text = " ".join(str(exc).split())
            if "Indeterminate linear system" in text:  # GTSAM's own rank test, stricter near the limit
                return _failed(Status.RANK_DEFICIENT, k, r, cost, grad_norm, step, cond, used,
                               f"GTSAM: indeterminate linear system (condition number {cond:.3g})")
            return _failed(Status.SOLVER_ERROR, k, r, cost, grad_norm, step, cond, used, f"{type(exc).__name__}: {text}")
        k += 1
        step = float(np.linalg.norm(pose.localCoordinates(new_pose)))
        p_new = new_pose.translation()
        if not (np.all(np.isfinite(new_pose.matrix())) and np.linalg.norm(p_new) <= termination.max_position_m):
            return _failed(Status.DIVERGED, k, r, cost, grad_norm, step, cond, used,
                           f"position {p_new} left the {termination.max_position_m:g} m bound")
        pose = new_pose


def measurement_matrix_mask(robot: Robot, Z: np.ndarray, sensors: str | None) -> np.ndarray:
    """A copy of the measurement matrix (N, m) with channels outside ``sensors`` set to NaN."""
    Z = np.array(Z, dtype=float)
    if Z.ndim != 2 or Z.shape[1] != robot.n_channels:
        raise ValueError(f"measurements: expected shape (N, {robot.n_channels}) in channel order, got {Z.shape}")
    if sensors is not None:
        Z[:, ~sensor_mask(robot, sensors)] = np.nan
    return Z


@dataclass(frozen=True, eq=False)
class DKTrajectory(TableMethods):
    """Per-sample results of a trajectory, stacked (N leading)."""

    xyz_rpy: np.ndarray  # (N, 6), NaN where the sample failed
    status: np.ndarray  # (N,) object array of Status
    iterations: np.ndarray  # (N,)
    cost: np.ndarray
    grad_norm: np.ndarray
    step_norm: np.ndarray
    condition: np.ndarray
    covariance: np.ndarray  # (N, 6, 6) tangent [omega, v]
    residuals: np.ndarray  # (N, m)
    message: np.ndarray  # (N,) object: why a sample failed ("" when it did not)
    flags: np.ndarray | None = None  # (N,) object: ";"-separated tokens, "" when clean (None: all "")

    def __post_init__(self):
        if self.flags is None:
            object.__setattr__(self, "flags", np.full(len(self.status), "", dtype=object))

    @property
    def ok(self) -> np.ndarray:
        return np.array([s.ok for s in self.status], dtype=bool)

    @classmethod
    def from_results(cls, results: list[DKResult]) -> "DKTrajectory":
        return cls(
            xyz_rpy=np.array([r.xyz_rpy for r in results]).reshape(-1, 6),
            status=np.array([r.status for r in results], dtype=object),
            iterations=np.array([r.iterations for r in results], dtype=int),
            cost=np.array([r.cost for r in results]),
            grad_norm=np.array([r.grad_norm for r in results]),
            step_norm=np.array([r.step_norm for r in results]),
            condition=np.array([r.condition for r in results]),
            covariance=np.array([r.covariance for r in results]).reshape(-1, 6, 6),
            residuals=np.array([r.residuals for r in results]).reshape(len(results), -1),
            message=np.array([r.message for r in results], dtype=object),
            flags=np.array([r.flags for r in results], dtype=object),
        )


def _implausible(res: DKResult, code: int, message: str) -> DKResult:
    return DKResult(Status.IMPLAUSIBLE, res.iterations, None, _NAN6.copy(), res.residuals, res.cost, res.grad_norm,
                    res.step_norm, np.full((6, 6), np.nan), res.condition, res.used, message,
                    add_flag(res.flags, "implausible"))


def add_flag(flags: str, token: str) -> str:
    """Append a token to a ";"-separated flags string (no duplicates)."""
    if not flags:
        return token
    return flags if token in flags.split(";") else f"{flags};{token}"


#: Rows per plausibility check in :func:`solve_trajectory` (one vectorized call per block).
PLAUSIBILITY_BLOCK = 256

#: The fault gate's re-solves of a row with statics rows start from the row's own start (its warm
#: start, the pose the first solve started from), not from the solution the suspect reading pulled:
#: set B stops a re-solve at the first iterate whose residuals are inside their thresholds (ITC 5),
#: and from a pulled pose the statics rows' gradient is still 1e3-5e3 there (issue 19's fault
#: matrix, spikes_sigma2 row 218: the pulled pose 1.52 cm off, the re-solve one step later 0.89
#: cm with cost 6.3, its converged minimum 0.36 cm with cost 2.0; from the row's start 0.44 cm with
#: cost 3.3, the same solve as a row whose reading is missing). Rows without statics rows keep the
#: solution as the start: their re-solves land at the minimum in one step (0.36 cm there), and the
#: vectorized batch gate and serve's compiled gate, which start there too, stay equal to them.
GATE_FROM_ROW_START = True

#: :func:`solve_trajectory` solves the compiled rows (engine numba, grouping ``"jacobian"``, no
#: robust loss, no tension rows) through :class:`_CompiledRows` (the per-row checks for all rows at
#: once, the kernels' arguments built once); False: each through :func:`solve_sample` (the
#: reference; the same results, tested equal)
FAST_ROWS = True


def solve_trajectory(
    robot: Robot,
    measurements,
    termination: Termination,
    initial=PAPER_INITIAL_GUESS,
    *,
    params: DKParams | None = None,
    progress: bool = False,
    t=None,
    fault_poses: np.ndarray | None = None,
    tensions=None,
    **options,
) -> DKTrajectory:
    """DK of every row of ``measurements`` (N, m), each warm-started from the last good solution
    (the first from ``initial``, default the paper's zeta_0). Failed samples get a NaN pose and
    their status; the run goes on. Rows out = rows in.

    Re-seeding (trust issue item 1): a sample is started from a guess that does not depend on
    the previous sample (:func:`~cablepose.solvers.guess.guess_from_imu_and_lengths`: the IMU
    attitude, missing angles from the last solution, and a least-squares position from the
    lengths; ``initial`` where that is unavailable) after a failed sample, and when its
    warm-started solution is physically implausible. A sample with exactly 6 residuals (the
    exactly determined case, where the mirror branch fits as well) is checked at once and
    re-seeded when implausible; it is not re-seeded blindly because, measured on the IMU yaw
    dropouts of the ``realistic`` log with sensors li, the independent guess then lands on
    yaw branches 100-170 deg off (4 lengths + roll + pitch barely observe yaw there), while the
    warm start keeps the branch the platform is on. Other rows are checked
    (:func:`~cablepose.solvers.plausibility.plausibility_codes`) in blocks of
    :data:`PLAUSIBILITY_BLOCK` rows (rows after a re-solved one are re-solved too). A re-seeded
    solution that is still implausible gets ``Status.IMPLAUSIBLE`` and a NaN pose; a row solved
    plausibly only after re-seeding carries the flag ``reseeded``. ``plausibility=None``
    switches the check off (the paper's plain warm start). ``loss``: see :func:`solve_sample`.

    ``faults`` (:class:`~cablepose.solvers.faults.FaultSettings`; None: off): readings the
    log-wide detectors call bad (range, frozen, slip; ``t`` (N,) s sets the slip window, default
    100 Hz) are treated as missing, and after each solve the channel with the largest whitened
    residual beyond ``faults.gate`` is dropped and the sample re-solved, while more than 6
    residuals remain and the result stays a solution. Affected rows name the dropped channels in
    ``message`` and carry flags ``range:<ch>``, ``frozen:<ch>``, ``slip:<ch>``, ``dropped:<ch>``
    (``suspect:<ch>`` where dropping it left no solution, so the row keeps it). The detectors
    need least-squares poses of the rows: ``fault_poses`` (N, 6) when the caller has them (e.g.
    batch DK), else a plain DK pass (B, 3 sigma, no loss) over the rows without range faults.

    ``engine``: see :func:`solve_sample` (None: the compiled whole-sample Gauss-Newton when numba
    is importable). ``statics``: the statics rows in every sample (see :func:`solve_sample`).
    ``tensions`` (params): the measured tensions' wrench-balance rows in every sample whose n
    tensions are finite (``tension_rows`` of :func:`solve_sample`), from ``tensions`` (argument)
    through :func:`~cablepose.models.tension_balance.tension_stream` (the robot file's
    ``[tensions]`` offsets, delay and filter; ``t`` needed for the last two).

    ``tensions`` (N, n) N, measured (NaN = not measured): slack cables by
    :func:`cablepose.solvers.slack.detect_slack` (:func:`apply_slack`): rows flagged
    ``slack:cable<i>``; a sustained confident slack drops the cable's length and swivel, flags
    ``slack:l<i>;slack:sigma<i>``.

    ``params``: :class:`~cablepose.solvers.params.DKParams` (``sensors``, ``covariance``,
    ``grouping``, ``plausibility``, ``loss``, ``faults``, ``engine``, ``statics``; default: its
    defaults); keyword ``options`` of those names replace single fields (``sensors="li"``).
    """
    p = resolve_params(DKParams, params, options, "solve_trajectory")
    sensors, covariance, grouping, plausibility = p.sensors, p.covariance, p.grouping, p.plausibility
    faults, statics = p.faults, p.statics
    loss = as_loss(p.loss)
    engine = _engine(p.engine)
    if statics:
        check_statics(robot)
    Z = measurement_matrix_mask(robot, measurements, sensors)
    N = Z.shape[0]
    T_meas, T_std = measured_tensions(robot, t, tensions, N)
    Z, slack_flags = apply_slack(robot, Z, tensions, t)
    if p.tensions and T_meas is None:
        raise ValueError("solve_trajectory: tensions=True needs the measured tensions (tensions=...)")
    report = None
    if faults is not None and N:
        tt = 0.01 * np.arange(N) if t is None else np.asarray(t, dtype=float)
        if fault_poses is None:  # least-squares poses for the detectors (they do not solve)
            Zr = np.where(range_mask(robot, Z) | np.isinf(Z), np.nan, Z)
            fault_poses = solve_trajectory(robot, Zr, set_b(robot, 3.0), initial, covariance=False, loss="none",
                                           plausibility=plausibility, faults=None, engine=engine).xyz_rpy
        report = detect_channel_faults(robot, tt, Z, settings=faults, xyz_rpy=fault_poses)
        Z = report.apply(Z)
    # statics_motion: each row's statics noise counts the inertial wrench of the motion its
    # neighbours' readings show (after the fault detectors: bad readings are missing); a row whose
    # neighbours show nothing usable, or whose statics std is everywhere above MOTION_SKIP_RATIO
    # times the declared one (a swing), gets no statics rows
    ssig = statics_motion_sigmas(robot, 0.01 * np.arange(N) if t is None else t, Z) if statics and p.statics_motion \
        else None
    st_row = np.full(N, bool(statics)) if ssig is None else statics_rows_worth(robot, ssig)
    rows_t = [None] * N
    if p.tensions:
        # the left-out Newton-Euler wrench as the rows' model error, from the readings' own poses
        # (the fault detectors' plain pass; without fault detection: none)
        motion = (np.zeros((N, 6, 6)) if fault_poses is None else
                  inertial_wrench_cov_from_poses(robot, 0.01 * np.arange(N) if t is None else t, fault_poses))
        rows_t = [(T_meas[i], T_std, motion[i]) if np.isfinite(T_meas[i]).all() else None for i in range(N)]
    gate = None if faults is None else faults.gate
    gate_std = None if report is None else report.gate_std(robot)
    cache = PoseModelCache(robot)
    first = _as_pose(initial)
    first_vec = xyz_rpy_from_pose(first)
    n_used = np.isfinite(Z).sum(axis=1)
    seeds, seed_ok = guess_from_imu_and_lengths(robot, Z)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=N, desc="dk", unit="sample", mininterval=0.5)
    results: list[DKResult | None] = [None] * N
    forced = np.zeros(N, dtype=bool)  # re-seed this row (its warm-started solution was implausible)
    reseeded = np.zeros(N, dtype=bool)  # this row's current result was solved from a re-seed guess
    final = np.zeros(N, dtype=bool)  # verdict on this row is final (already marked implausible)

    def seed_for(i: int, last: DKResult | None):
        if seed_ok[i]:
            return seeds[i]
        fb = first_vec[3:] if last is None or not last.ok else last.xyz_rpy[3:]
        g, ok = guess_from_imu_and_lengths(robot, Z[i : i + 1], fallback_rpy=fb)
        return g[0] if ok[0] else first_vec

    fast = (_CompiledRows(robot, Z, termination, covariance, bool(statics), ssig, plausibility is not None)
            if FAST_ROWS and N and engine == "numba" and grouping == "jacobian" and not loss.active else None)
    if fast is not None:
        fast.prepare_runs(st_row, rows_t, plausibility, gate, gate_std)

    def solve_row(i: int, guess, st_i: bool, sig_i) -> DKResult:
        if fast is not None and rows_t[i] is None:
            return fast.solve(i, guess, st_i)
        return solve_sample(robot, Z[i], guess, termination, cache=cache, covariance=covariance, grouping=grouping,
                            loss=loss, engine=engine, statics=st_i, tension_rows=rows_t[i], statics_sigma=sig_i)

    gstd = robot.channel_std if gate_std is None else gate_std
    gc_was_enabled = gc.isenabled()
    gc.disable()  # no collector pauses inside the loop (nothing here makes reference cycles)
    try:
        i = 0
        block_start = 0
        done_max = 0
        last_good = first
        while i < N:
            last = results[i - 1] if i > 0 else None
            if i == 0:
                reseed = forced[0]
                guess = first
            elif last.ok:
                reseed = forced[i]
                guess = last.world_T_platform
            elif last.status is Status.POORLY_DETERMINED:  # not a failure: warm start from its pose
                # (with sensors sl every row may be poorly determined; the last ok pose could be far behind)
                reseed = forced[i]
                guess = last.world_T_platform
            else:
                reseed = True
                guess = last_good
            if plausibility is None:  # the plain warm start: from the last good solution
                reseed = False
                guess = last_good
            if reseed:
                guess = seed_for(i, last)
            ran = False
            if fast is not None and not reseed:  # a run of rows in one compiled call, up to the next block check
                # (without the check, blocks of as many rows: the progress bar moves)
                j = fast.run(i, min(N, (i if plausibility is None else block_start) + PLAUSIBILITY_BLOCK), guess,
                             forced, results)
                if j > i:
                    reseeded[i:j] = False
                    for q in range(j - 1, i - 1, -1):
                        if results[q].ok:
                            last_good = results[q].world_T_platform
                            break
                    i, ran = j, True
            if not ran:
                st_i, sig_i = bool(st_row[i]), None if ssig is None else ssig[i]
                res = solve_row(i, guess, st_i, sig_i)
                if plausibility is not None and not reseed and n_used[i] == 6 and res.status.has_pose:
                    # exactly determined: the mirror branch fits as well; check now, re-seed if needed
                    code = int(plausibility_codes(robot, res.xyz_rpy[None], check=plausibility)[0])
                    if code:
                        reseed = True
                        forced[i] = True
                        guess = seed_for(i, last)
                        res = solve_row(i, guess, st_i, sig_i)
                if gate is not None and res.status.has_pose:
                    if np.fmax.reduce(np.abs(res.residuals) / gstd) > gate:  # _gated's own first test: else res
                        res = _gated(robot, Z[i], res, termination, gate, std=gate_std, margin=faults.gate_margin,
                                     start=guess if st_i and GATE_FROM_ROW_START else None,
                                     cache=cache, covariance=covariance,
                                     grouping=grouping, loss=loss, engine=engine, statics=st_i,
                                     tension_rows=rows_t[i], statics_sigma=sig_i)
                    if rows_t[i] is not None and res.flags and "inconsistent" in res.flags.split(";"):
                        # the readings and the tension rows disagree in a way no single channel
                        # explains (e.g. an AHRS yaw bias the tensions see): the row without them
                        res = _without_tensions(robot, Z[i], guess, termination, gate, gate_std, faults, cache,
                                                covariance, grouping, loss, engine, st_i, sig_i)
                    if st_i and res.flags and "inconsistent" in res.flags.split(";"):
                        # the readings and the statics rows disagree in a way no single channel
                        # explains (e.g. an AHRS yaw bias against the equilibrium's tilt): the row
                        # without them, when that is consistent
                        res = _without_statics(robot, Z[i], guess, termination, gate, gate_std, faults, cache,
                                               covariance, grouping, loss, engine, rows_t[i], res)
                if forced[i] and res.status.has_pose:
                    res = _with_flag(res, "reseeded")
                results[i] = res
                reseeded[i] = reseed
                if res.ok:
                    last_good = res.world_T_platform
                i += 1
            if bar is not None and i > done_max:
                bar.update(i - done_max)
                done_max = i
            if plausibility is None or (i - block_start < PLAUSIBILITY_BLOCK and i < N):
                continue
            rows = np.arange(block_start, i)
            cand = np.array([results[j].status.has_pose and not final[j] for j in rows], dtype=bool)
            block_start = i
            if not cand.any():
                continue
            X = np.array([results[j].xyz_rpy for j in rows[cand]])
            codes = plausibility_codes(robot, X, check=plausibility)
            bad = np.flatnonzero(codes)
            if not bad.size:
                continue
            j = int(rows[cand][bad[0]])
            code = int(codes[bad[0]])
            if reseeded[j]:  # already started independently of the previous sample: give up on it
                results[j] = _implausible(results[j], code, f"implausible solution: {describe(code)}")
                final[j] = True
                i = j + 1
            else:
                forced[j] = True
                i = j
            block_start = i
            last_good = next((results[q].world_T_platform for q in range(i - 1, -1, -1) if results[q].ok), first)
    finally:
        if gc_was_enabled:
            gc.enable()
        if bar is not None:
            bar.close()
    traj = DKTrajectory.from_results(results)
    if report is not None:
        _merge_report(traj, report)
    merge_flags(traj, slack_flags)
    if statics:
        attach_statics_sigma(traj, ssig, st_row)
    return traj


#: the attribute of a DK / batch trajectory solved with statics rows: (N, 6) the std per unit
#: weight each row's statics rows had (inf: none), for the honest std (:func:`statics_sigma_of`)
_STATICS_SIGMA_ATTR = "_statics_sigma"


def attach_statics_sigma(traj: DKTrajectory, sigmas, rows=None) -> DKTrajectory:
    """Record on ``traj`` the statics rows' std per unit weight it was solved with (``sigmas``
    (N, 6), None: the robot's everywhere; ``rows`` (N,) bool: the rows that had statics rows)."""
    object.__setattr__(traj, _STATICS_SIGMA_ATTR, (sigmas, rows))
    return traj


def statics_sigma_of(traj, robot: Robot) -> np.ndarray | None:
    """(N, 6) the statics rows' std per unit weight each row of ``traj`` was solved with (inf
    where it had none), or None when ``traj`` carries no record (:func:`attach_statics_sigma`)."""
    rec = getattr(traj, _STATICS_SIGMA_ATTR, None)
    if rec is None:
        return None
    sig, rows = rec
    N = len(traj.status)
    out = np.broadcast_to(statics_sigmas(robot), (N, 6)).copy() if sig is None else np.array(sig, dtype=float)
    if rows is not None:
        out[~np.asarray(rows, dtype=bool)] = np.inf
    return out


def _without_tensions(robot, z, guess, termination, gate, gate_std, faults, cache, covariance, grouping, loss,
                      engine, statics, statics_sigma=None) -> DKResult:
    """The sample solved and gated without its tension rows, flagged ``tensions_conflict``."""
    res = solve_sample(robot, z, guess, termination, cache=cache, covariance=covariance, grouping=grouping,
                       loss=loss, engine=engine, statics=statics, statics_sigma=statics_sigma)
    if res.status.has_pose:
        res = _gated(robot, z, res, termination, gate, std=gate_std, margin=faults.gate_margin,
                     start=guess if statics and GATE_FROM_ROW_START else None, cache=cache,
                     covariance=covariance, grouping=grouping, loss=loss, engine=engine, statics=statics,
                     statics_sigma=statics_sigma)
    msg = "tension rows dropped: with them the readings were inconsistent"
    return replace(res, flags=add_flag(res.flags, "tensions_conflict"),
                   message=f"{res.message}; {msg}" if res.message else msg)


def _without_statics(robot, z, guess, termination, gate, gate_std, faults, cache, covariance, grouping, loss,
                     engine, tension_rows, res: DKResult) -> DKResult:
    """The sample solved and gated without its statics rows, flagged ``statics_conflict``, when
    that is consistent (else ``res``, the inconsistent solution with them)."""
    alt = solve_sample(robot, z, guess, termination, cache=cache, covariance=covariance, grouping=grouping,
                       loss=loss, engine=engine, statics=False, tension_rows=tension_rows)
    if alt.status.has_pose:
        alt = _gated(robot, z, alt, termination, gate, std=gate_std, margin=faults.gate_margin, cache=cache,
                     covariance=covariance, grouping=grouping, loss=loss, engine=engine, statics=False,
                     tension_rows=tension_rows)
    if not alt.status.has_pose or "inconsistent" in alt.flags.split(";"):
        return res
    msg = "statics rows dropped: with them the readings were inconsistent"
    return replace(alt, flags=add_flag(alt.flags, "statics_conflict"),
                   message=f"{alt.message}; {msg}" if alt.message else msg)


def measured_tensions(robot: Robot, t, tensions, N: int):
    """(tensions at the rows (N, n) or None, their std (n,)): the raw readings through
    :func:`~cablepose.models.tension_balance.tension_stream` (offsets, delay, filter)."""
    if tensions is None:
        return None, None
    T = np.asarray(tensions, dtype=float)
    if T.shape != (N, robot.n_cables):
        raise ValueError(f"tensions: expected shape ({N}, {robot.n_cables}), got {T.shape}")
    tt = 0.01 * np.arange(N) if t is None else np.asarray(t, dtype=float)
    return tension_stream(robot, tt, T)


def apply_slack(robot: Robot, Z: np.ndarray, tensions, t=None, sustained_s: float = SUSTAINED_S) -> tuple[np.ndarray, dict]:
    """(Z with the length and swivel of confidently slack cables set to NaN, {row: flags})
    (issue 21; :func:`cablepose.solvers.slack.detect_slack` on the RAW load-cell readings
    ``tensions`` (N, n) at the row times ``t``, None: 100 Hz): rows with a suspected slack cable
    are flagged ``slack:cable<i>``, and where the slack is confident and lasts
    ``sustained_s`` the readings are dropped, flags ``slack:l<i>;slack:sigma<i>``. Z itself when
    ``tensions`` is None or nothing is dropped (never modified in place)."""
    if tensions is None:
        return Z, {}
    T = np.asarray(tensions, dtype=float)
    if T.shape != (Z.shape[0], robot.n_cables):
        raise ValueError(f"tensions: expected shape ({Z.shape[0]}, {robot.n_cables}), got {T.shape}")
    det = detect_slack(robot, t, T, sustained_s=sustained_s)
    flags: dict = {}
    for i, c in zip(*np.nonzero(det.suspected | det.drop)):
        flags[int(i)] = add_flag(flags.get(int(i), ""), f"slack:cable{c + 1}")
    if not det.drop.any():
        return Z, flags
    n = robot.n_cables
    Z = np.array(Z, dtype=float)
    rows, cables = np.nonzero(det.drop)
    had = np.isfinite(Z[rows, cables]) | np.isfinite(Z[rows, n + cables])
    Z[rows, cables] = np.nan
    Z[rows, n + cables] = np.nan
    for i, c in zip(rows[had], cables[had]):
        flags[int(i)] = add_flag(add_flag(flags.get(int(i), ""), f"slack:l{c + 1}"), f"slack:sigma{c + 1}")
    return Z, flags


def merge_flags(traj: DKTrajectory, flags: dict) -> None:
    """Add {row: ";"-separated tokens} to a trajectory's flags (in place: the runner's own arrays)."""
    for i, toks in flags.items():
        for tok in toks.split(";"):
            traj.flags[i] = add_flag(traj.flags[i], tok)


def _merge_report(traj: DKTrajectory, report) -> None:
    """Add the fault report's flags and dropped-channel messages to a trajectory (in place:
    the arrays are the runner's own)."""
    for i in np.flatnonzero(report.mask.any(axis=1)):
        for tok in report.flags[i].split(";"):
            traj.flags[i] = add_flag(traj.flags[i], tok)
        extra = report.message(i)
        traj.message[i] = extra if not traj.message[i] else f"{traj.message[i]}; {extra}"


def gate_removal(robot: Robot, z: np.ndarray, res: DKResult, margin: float, solve,
                 candidates: np.ndarray | None = None, start=None) -> tuple[int, int, tuple | None]:
    """One step of the per-sample gate: re-solve ``z`` without each of
    :func:`~cablepose.solvers.faults.gate_candidates` (``candidates``: already computed, (1, K)),
    each by ``solve(z_without, start_pose) -> DKResult`` from ``start`` (None: ``res``'s pose), and
    decide by :func:`~cablepose.solvers.faults.gate_decide`. Returns (choice, best, picked):
    ``choice`` the channel to drop, -1 (keep the row whole) or ``INCONSISTENT``; ``best`` the
    channel whose removal fits best (-1: none); ``picked`` (readings, result) of the chosen
    removal, or None."""
    cand = gate_candidates(robot, z[None], res.xyz_rpy[None]) if candidates is None else candidates
    start = res.world_T_platform if start is None else start
    costs = np.full(cand.shape, np.inf)
    tried: list = []
    for k, j in enumerate(cand[0]):
        if j < 0:
            tried.append(None)
            continue
        z2 = z.copy()
        z2[j] = np.nan
        new = solve(z2, start)
        tried.append((z2, new))
        if new.status.has_pose:
            costs[0, k] = whitened_cost(new.residuals, robot.channel_std)[0]
    poses = np.array([[t[1].xyz_rpy if t is not None else np.full(6, np.nan) for t in tried]])
    choice, pick, best = gate_decide(cand, costs, np.array([int(np.isfinite(z).sum())]), margin, poses,
                                     whitened_cost(res.residuals, robot.channel_std))
    return int(choice[0]), int(best[0]), (tried[int(pick[0])] if pick[0] >= 0 else None)


def _gated(robot: Robot, z: np.ndarray, res: DKResult, termination: Termination, gate: float, std=None,
           margin: float = FaultSettings.gate_margin, start=None, **kw) -> DKResult:
    """Per-sample fault gate (the scalar twin of :func:`cablepose.solvers.batch._gate_rows`):
    while the largest |r / std| is beyond ``gate``, re-solve without each of
    :func:`~cablepose.solvers.faults.gate_candidates` and keep the removal that leaves the lowest
    whitened cost (:func:`~cablepose.solvers.faults.gate_decide`); a sample no single removal
    explains is not solved (``poorly_determined``, flags ``inconsistent`` and ``suspect:<ch>``).
    ``std``: what the residuals are divided by for the detection, default the robot's.

    ``start``: the pose every re-solve starts from; None: ``res``'s, the solution the suspect
    reading pulled (batch's vectorized gate and serve's compiled one do the same: tested equal).
    :func:`solve_trajectory` passes the row's own start (its warm start) where the row has
    statics rows (:data:`GATE_FROM_ROW_START`)."""
    std = robot.channel_std if std is None else std
    names = robot.channel_names
    dropped = []
    z = np.array(z, dtype=float)
    while True:
        e = np.abs(res.residuals) / std  # the detection of faults.gate_order (NaN = unused)
        if not np.fmax.reduce(e) > gate:  # no finite reading beyond the gate: the row stays whole
            break
        fin = np.isfinite(e)
        if fin.sum() <= 6:
            break
        worst = int(np.argmax(np.where(fin, e, -1.0)))
        if not e[worst] > gate:
            break
        choice, best, picked = gate_removal(robot, z, res, margin,
                                            lambda z2, s0: solve_sample(robot, z2, s0, termination, **kw),
                                            start=start)
        if choice == -1:  # no removal distinguishable, and the row as a whole within its noise
            break
        if choice == INCONSISTENT:
            res = _inconsistent(res, f"readings inconsistent: {names[worst]} beyond the fault gate "
                                     f"(whitened residual {e[worst]:.3g} > {gate:g}) and no single channel "
                                     f"explains it ({int(fin.sum())} residuals)", best, names)
            break
        dropped.append(names[choice])
        z, res = picked
    if dropped:
        flags = res.flags
        for nm in dropped:
            flags = add_flag(flags, f"dropped:{nm}")
        msg = f"dropped {', '.join(dropped)} (whitened residual > {gate:g})"
        res = replace(res, flags=flags, message=f"{res.message}; {msg}" if res.message else msg)
    return res


def _inconsistent(res: DKResult, message: str, best: int = -1, names=()) -> DKResult:
    """``res`` not solved: its readings disagree and no single channel explains it (pose and std
    kept, status ``poorly_determined``, flags ``inconsistent`` and ``suspect:<best>``, the channel
    whose removal fits best, when there is one)."""
    flags = add_flag(res.flags, "inconsistent")
    if best >= 0:
        flags = add_flag(flags, f"suspect:{names[best]}")
    return replace(res, status=Status.POORLY_DETERMINED, flags=flags,
                   message=f"{res.message}; {message}" if res.message else message)


def _with_flag(res: DKResult, token: str) -> DKResult:
    return replace(res, flags=add_flag(res.flags, token))
