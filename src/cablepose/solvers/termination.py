"""Iteration termination conditions (ITCs 1-5, paper eqs. 13-17, SPEC section 4) and statuses.

Set A (Algorithm 1) = ITCs 1-4; set B (Algorithm 2) = ITCs 1-3 and 5. Thresholds are in
physical units: m for lengths and steps along translation, rad for angles. The step and the
gradient are taken in the Pose3 tangent [omega, v] (rad, m) the optimizer works in.

One vectorized rule, :func:`stop_codes`, decides for the per-sample GTSAM path and the batch
path alike. When several conditions hold at once the status names the most meaningful one:
ITC 5/4 (residuals) before ITC 3 (gradient) before ITC 2 (step) before ITC 1 (iterations).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from enum import Enum

import numpy as np

from cablepose.models.robot import Robot

__all__ = [
    "Status",
    "SUCCESS",
    "WITH_POSE",
    "Termination",
    "set_a",
    "set_b",
    "paper_setting",
    "PAPER_SETTINGS",
    "PAPER_INITIAL_GUESS",
    "stop_codes",
    "STATUS_BY_CODE",
    "std_too_large",
    "stop_code",
    "ACCURACY_POSITION_M",
    "ACCURACY_ROTATION_RAD",
    "STD_BOUND_K",
    "std_within_limits",
]

#: The paper's first-sample guess zeta_0 = [x, y, z (m), roll, pitch, yaw (rad)].
PAPER_INITIAL_GUESS = np.array([0.5037, -0.5520, 0.5155, -0.1790, -0.1758, 0.0089])


class Status(str, Enum):
    """Why a solve stopped. ITCs 2-5 and ``smoothed`` are solutions (``ok``). ``bridged`` and
    ``prior_only`` rows carry a pose from the smoother's motion prior (``has_pose``), with a std
    that must cover its real error, but are not solutions of their own measurements. The others
    carry a NaN pose."""

    RESIDUALS = "itc5_residuals"  # every |r_i| <= T_r,i (set B)
    RESIDUAL_NORM = "itc4_residual_norm"  # ||r|| <= T_r (set A)
    GRADIENT = "itc3_gradient"  # ||grad f|| <= T_grad
    STEP = "itc2_step"  # ||dzeta|| <= T_step
    MAX_ITERATIONS = "itc1_max_iterations"  # k >= T_k
    TOO_FEW_MEASUREMENTS = "too_few_measurements"  # fewer than 6 residuals
    RANK_DEFICIENT = "rank_deficient"  # whitened Jacobian condition number above the limit
    INVALID_GEOMETRY = "invalid_geometry"  # pose outside the model's validity
    NONFINITE_MEASUREMENT = "nonfinite_measurement"  # +-inf in a measurement
    DIVERGED = "diverged"  # non-finite or runaway pose
    SOLVER_ERROR = "solver_error"  # GTSAM raised
    IMPLAUSIBLE = "implausible"  # converged, but physically implausible (e.g. the mirror branch above the pulleys)
    # converged, but the pose's own std exceeds Termination.max_position_std_m / max_rotation_std_rad
    # (e.g. li during an IMU yaw dropout: 6 residuals, yaw barely observed); pose and std are kept
    POORLY_DETERMINED = "poorly_determined"
    SMOOTHED = "smoothed"  # smoothers: pose from the measurements and the motion prior
    PRIOR_ONLY = "prior_only"  # smoothers: own measurements cannot determine the pose; pose from the prior
    BRIDGED = "bridged"  # smoothers: no usable measurement; pose from the motion prior only
    REJECTED = "rejected"  # sliding window: late or out-of-order sample, not used

    def __str__(self) -> str:  # pragma: no cover - trivial
        return self.value

    @property
    def ok(self) -> bool:
        return self in SUCCESS

    @property
    def has_pose(self) -> bool:
        return self in WITH_POSE


SUCCESS = frozenset({Status.RESIDUALS, Status.RESIDUAL_NORM, Status.GRADIENT, Status.STEP, Status.SMOOTHED})
#: Statuses whose rows carry a (finite) pose: the solutions and the smoothers' prior-only rows.
WITH_POSE = SUCCESS | {Status.BRIDGED, Status.PRIOR_ONLY, Status.POORLY_DETERMINED}

_HAS_POSE = {st: st.has_pose for st in Status}
_OK = {st: st.ok for st in Status}


def status_mask(status, kind: str = "has_pose"):
    """(N,) bool ``Status.has_pose`` (or ``"ok"``) of an object array of statuses, by table
    look-up (no attribute call per row)."""
    table = _HAS_POSE if kind == "has_pose" else _OK
    return np.fromiter(map(table.__getitem__, status), dtype=bool, count=len(status))

#: Accuracy a solution must have with :data:`STD_BOUND_K`-sigma confidence to be ``ok``
#: (issue 7: no row with an ok status more than 5 cm / 5 deg from the truth).
ACCURACY_POSITION_M = 0.05
ACCURACY_ROTATION_RAD = float(np.deg2rad(5.0))
STD_BOUND_K = 3.0



def std_within_limits(covariance: np.ndarray, max_position_std_m: float = ACCURACY_POSITION_M / STD_BOUND_K,
                      max_rotation_std_rad: float = ACCURACY_ROTATION_RAD / STD_BOUND_K) -> np.ndarray:
    """(N,) True where a pose's own std is inside the limits: sqrt of the trace of the
    translation block <= ``max_position_std_m`` and of the rotation block <= ``max_rotation_std_rad``
    (tangent [omega, v] covariance (N, 6, 6), the rule DK applies per sample). NaN covariances
    (not computed) count as inside: the caller flags them."""
    C = np.asarray(covariance, dtype=float).reshape(-1, 6, 6)
    d = np.diagonal(C, axis1=1, axis2=2)
    pos = np.sqrt(d[:, 3:].sum(axis=1))
    rot = np.sqrt(d[:, :3].sum(axis=1))
    known = np.isfinite(pos) & np.isfinite(rot)
    return ~known | ((pos <= max_position_std_m) & (rot <= max_rotation_std_rad))


# Integer codes for the vectorized rule; 0 = keep iterating.
_CODES = [None, Status.RESIDUALS, Status.RESIDUAL_NORM, Status.GRADIENT, Status.STEP, Status.MAX_ITERATIONS]
STATUS_BY_CODE = {i: s for i, s in enumerate(_CODES) if s is not None}


@dataclass(frozen=True, eq=False)
class Termination:
    """ITC thresholds. Exactly one of ``residual_norm_tol`` (set A) and ``residual_tol`` (set B)."""

    name: str
    max_iterations: int = 100  # T_k (ITC 1)
    step_tol: float = 1e-4  # T_||dzeta|| (ITC 2)
    grad_tol: float = 1e-4  # T_||grad f|| (ITC 3)
    residual_norm_tol: float | None = None  # T_||r|| (ITC 4, set A)
    residual_tol: np.ndarray | None = field(default=None)  # T_r per channel (ITC 5, set B), m / rad
    max_condition: float = 1e6  # whitened-Jacobian condition number above which a sample is rank deficient
    max_position_m: float = 100.0  # a position farther than this from the origin is divergence
    #: ITCs 2-5 are only tested from this iteration on (ITC 1 always). 1 (default): every sample
    #: takes at least one Gauss-Newton step, so a warm-started row is never a copy of the
    #: previous solution (no sample-and-hold staircase); 0: the paper's exact Algorithms 1 and 2.
    min_iterations: int = 1
    #: A converged pose whose own std (sqrt of the trace of the tangent covariance blocks) exceeds
    #: these is ``poorly_determined``, not a solution. Defaults: :data:`STD_BOUND_K` = 3 std inside
    #: the accuracy :data:`ACCURACY_POSITION_M` = 5 cm / :data:`ACCURACY_ROTATION_RAD` = 5 deg
    #: (1.67 cm, 1.67 deg). Measured (batch DK, set B 3 sigma, 100 Hz, paper path and swing,
    #: table3 Gaussian and realistic errors): sli and li std 0.34-0.38 cm / 0.49 deg (rejects 0.0 %
    #: of clean rows, 0.2-0.3 % of realistic ones: IMU dropouts with 6 residuals, which err by
    #: up to 10 deg), sl 2.2 cm / 7-10 deg on every regime, clean data included: sl cannot
    #: determine the orientation to 5 deg, and its std says so honestly (errors 0.7-0.9 of it).
    max_position_std_m: float = ACCURACY_POSITION_M / STD_BOUND_K
    max_rotation_std_rad: float = ACCURACY_ROTATION_RAD / STD_BOUND_K

    def __post_init__(self):
        if (self.residual_norm_tol is None) == (self.residual_tol is None):
            raise ValueError("Termination: give exactly one of residual_norm_tol (set A) and residual_tol (set B)")
        if self.max_iterations < 0:
            raise ValueError(f"Termination.max_iterations: must be >= 0, got {self.max_iterations}")
        if isinstance(self.min_iterations, bool) or int(self.min_iterations) != self.min_iterations \
                or self.min_iterations < 0:
            raise ValueError(f"Termination.min_iterations: must be an integer >= 0, got {self.min_iterations}")
        for f in ("step_tol", "grad_tol", "max_condition", "max_position_m", "max_position_std_m",
                  "max_rotation_std_rad"):
            v = getattr(self, f)
            if not v >= 0:
                raise ValueError(f"Termination.{f}: must be >= 0, got {v}")
        if self.residual_tol is not None:
            thr = np.array(self.residual_tol, dtype=float)
            if thr.ndim != 1 or not np.all(thr >= 0):
                raise ValueError("Termination.residual_tol: expected a 1-D array of non-negative thresholds")
            thr.setflags(write=False)
            object.__setattr__(self, "residual_tol", thr)
        elif not self.residual_norm_tol >= 0:
            raise ValueError(f"Termination.residual_norm_tol: must be >= 0, got {self.residual_norm_tol}")

    def with_options(self, **changes) -> "Termination":
        return replace(self, **changes)


def set_a(residual_norm_tol: float = 1e-8, **kw) -> Termination:
    """Stopping set A (Algorithm 1): ITCs 1-4; paper value T_r = 1e-8 (m and rad)."""
    return Termination(name=kw.pop("name", f"A(T_r={residual_norm_tol:g})"), residual_norm_tol=residual_norm_tol, **kw)


def set_b(robot: Robot, k_sigma: float = 3.0, thresholds=None, **kw) -> Termination:
    """Stopping set B (Algorithm 2): ITCs 1-3 and 5, with per-channel thresholds.

    Default thresholds are ``k_sigma`` times the robot's channel standard deviations (the
    paper uses 1 and 3); ``thresholds`` (m, rad, in channel order) overrides them.
    """
    if thresholds is None:
        thr = k_sigma * robot.channel_std
        name = kw.pop("name", f"B({k_sigma:g}sigma)")
    else:
        thr = np.asarray(thresholds, dtype=float)
        if thr.shape != (robot.n_channels,):
            raise ValueError(f"set_b thresholds: expected {robot.n_channels} values (channel order), got {thr.shape}")
        name = kw.pop("name", "B(custom)")
    return Termination(name=name, residual_tol=thr, **kw)


PAPER_SETTINGS = ("A", "B-sigma", "B-3sigma")


def paper_setting(name: str, robot: Robot) -> Termination:
    """The paper's settings by name: ``A`` (T_r = 1e-8), ``B-sigma``, ``B-3sigma``; exactly the
    paper's Algorithms 1 and 2 (``min_iterations=0``, no std limit)."""
    exact = dict(min_iterations=0, max_position_std_m=np.inf, max_rotation_std_rad=np.inf)
    if name == "A":
        return set_a(1e-8, name="A", **exact)
    if name == "B-sigma":
        return set_b(robot, 1.0, name="B-sigma", **exact)
    if name == "B-3sigma":
        return set_b(robot, 3.0, name="B-3sigma", **exact)
    raise ValueError(f"unknown termination setting {name!r}; choose one of {PAPER_SETTINGS}")


def stop_code(term: Termination, k: int, step_norm: float, grad_norm: float, r: np.ndarray, used: np.ndarray) -> int:
    """:func:`stop_codes` for one sample (the per-sample path's fast twin; tested equal)."""
    if k >= term.max_iterations:
        code = 5
    else:
        code = 0
    if k < term.min_iterations:
        return code
    if term.residual_tol is not None:
        a = np.abs(r[used])
        if (a <= term.residual_tol[used]).all():
            return 1
    else:
        ru = r[used]
        if float(np.sqrt(ru @ ru)) <= term.residual_norm_tol:
            return 2
    if grad_norm <= term.grad_tol:
        return 3
    if step_norm <= term.step_tol:
        return 4
    return code


def std_too_large(term: Termination, covariance: np.ndarray) -> np.ndarray:
    """(N,) bool: tangent covariances (N, 6, 6) [omega, v] whose position std sqrt(tr Sigma_vv)
    or rotation std sqrt(tr Sigma_ww) exceeds the termination's limits (NaN counts as too large)."""
    cov = np.asarray(covariance, dtype=float).reshape(-1, 6, 6)
    d = np.diagonal(cov, axis1=1, axis2=2)
    with np.errstate(invalid="ignore"):
        pos = np.sqrt(d[:, 3:].sum(axis=1))
        rot = np.sqrt(d[:, :3].sum(axis=1))
        return ~((pos <= term.max_position_std_m) & (rot <= term.max_rotation_std_rad))


def stop_codes(term: Termination, k, step_norm, grad_norm, r, used) -> np.ndarray:
    """Vectorized ITC check at the current iterate of N samples.

    k, step_norm, grad_norm: (N,); r: residuals (N, m) in measurement units; used: (N, m)
    bool mask of the residuals in the problem. Returns int codes (N,): 0 = go on, else a key
    of :data:`STATUS_BY_CODE`. Before the first step, pass step_norm = inf (the paper
    initialises dzeta to pass ITC 2). ITCs 2-5 are tested only where k >= term.min_iterations.
    """
    k = np.asarray(k)
    code = np.zeros(k.shape, dtype=np.int8)
    if term.residual_tol is not None:
        inside = np.where(used, np.abs(r) <= term.residual_tol, True).all(axis=-1)
        res_code = 1
    else:
        inside = np.sqrt(np.where(used, r * r, 0.0).sum(axis=-1)) <= term.residual_norm_tol
        res_code = 2
    code[k >= term.max_iterations] = 5
    code[np.asarray(step_norm) <= term.step_tol] = 4
    code[np.asarray(grad_norm) <= term.grad_tol] = 3
    code[inside] = res_code
    if term.min_iterations > 0:
        early = np.broadcast_to(k < term.min_iterations, code.shape)
        code[early] = np.where(np.broadcast_to(k, code.shape)[early] >= term.max_iterations, 5, 0)
    return code
