"""GTSAM factors with calibration keys (issue 9): one sample's readings on its Pose3, the shared
calibration vector, and optionally the sample's body twist (for the time offsets).

A thin :class:`gtsam.CustomFactor` wrapper over the package's numpy model
:func:`cablepose.models.calibration.calibrated_model` (paper eq. 4 extended with offsets,
winch scales, the AHRS mounting rotation and stream latencies; residual eq. 6). The error is
r = h(T, c) - z for the factor's channels, angles wrapped to (-pi, pi], so the offsets enter
with +I here (with -I in the error z - h of the issue's wording).

Keys, in this order:

- ``pose_key``: Pose3, tangent [omega, v] (T -> T Exp(xi), GTSAM's retract).
- ``calibration_key``: a plain gtsam Vector holding the entries ``active`` of the full
  calibration vector c (layout :mod:`cablepose.calibration.params`, P = 3n + 5); the other
  entries are taken from ``fixed_value`` (default 0). Build ``active`` from group names with
  :func:`calibration_indices`.
- ``twist_key`` (optional): the sample's body twist varpi = [omega, v] (a 6-vector value, the
  smoother's WNOA velocity state). The time offsets then enter through the rate of the
  measurement, dh/dt = J_pose(T, c) varpi (the body twist moves T as T Exp(t varpi)):
  z_s = sigma(T) - d_s dsigma/dt + o_s, z_i = g - d_i dg/dt (first order in d, the model's
  eqs. in :mod:`cablepose.calibration.model`). Without a twist key the rates can be given as
  data (``rates``, e.g. from :func:`cablepose.calibration.model.stream_rates` along a pose
  estimate, as the arrowhead solver does); with neither, the time offsets do not enter.

**Chart of the calibration Jacobian.** GTSAM retracts a Vector value by addition, c -> c + delta,
also for the three AHRS mounting entries b (the rotation vector of R_imu = Exp(b)). The
package's own solver instead updates R_imu -> R_imu Exp(delta) (its
:func:`~cablepose.calibration.model.retract_calibration`), and the model's J_cal is in that
tangent. The factor hands GTSAM the Jacobian in GTSAM's additive chart:
dh/db = J_cal,imu J_r(b), with J_r the right Jacobian of SO(3)
(Exp(b + delta) = Exp(b) Exp(J_r(b) delta + O(delta^2)); :func:`mounting_chart_jacobian`). A
covariance of b from GTSAM (``gtsam.Marginals``) is therefore in the additive chart; in the
solver's tangent it is J_r Sigma_b J_r^T (:func:`covariance_to_solver_tangent`).

**Second-order terms of the rates.** With a twist key the rate depends on the pose (and on the
mounting rotation), so the Jacobians w.r.t. the pose and b gain -d d(J_pose varpi)/dx. The
factor includes them, so its Jacobians are the exact derivatives of its error (checked against
central differences through ``gtsam.Values.retract``): they are computed as central differences
(step 1e-5) of the model's analytic pose Jacobian, one vectorized model call over the 12
perturbed poses, and 6 calls for b (only where d_i != 0 and the factor has attitude channels).
The Jacobian w.r.t. the twist, -d J_pose, and w.r.t. the delays, -dh/dt, are analytic. With
given ``rates`` the rates are data and none of this applies (the solver's approximation).

**Caveat (measured): time offsets through free twists.** In a graph whose poses and twists are
all free (one factor per sample with a twist key, WNOA motion prior, no correction), the joint
MAP of the delays is biased upward: a larger delay lets each sample's twist absorb AHRS and
swivel noise. On 1 s of a simulated 8-deg swing at 100 Hz with true delays 10 / 5 ms, the
profile cost kept falling up to d_i = 65 ms and the LM estimate was 65 / 32 ms (reported std
11.5 / 5.9 ms). This is the errors-in-variables effect that
:mod:`cablepose.calibration.solver` corrects (its ``_eiv_correction``); the factor does not.
The static groups (offsets, mounting, scales) are unaffected.

Follows the CustomFactor contract (GTSAM_NOTES): the callback uses ``this``, assigns a fresh 2-D
(m x dim) array per key to ``H`` and returns a 1-D array.
"""

from __future__ import annotations

import functools
import os
from dataclasses import dataclass

import gtsam
import numpy as np

from cablepose.models.calibration import calibrated_model, static_model
from cablepose.models.calibration_groups import group_slices, parse_groups
from cablepose.models.lie import retract
from cablepose.models.robot import Robot
from cablepose.models.rotations import skew, wrap_angle

from .measurement_factors import InvalidGeometryError, robot_noise_model

__all__ = [
    "CalibratedMeasurementFactor",
    "calibration_sample_factor",
    "calibration_prior_factor",
    "calibration_indices",
    "full_calibration",
    "mounting_chart_jacobian",
    "covariance_to_solver_tangent",
]

#: Validate the shape and finiteness of every error and Jacobian (slow; for debugging).
DEBUG = os.environ.get("CABLEPOSE_DEBUG_FACTORS", "") not in ("", "0")

#: Step of the central differences of the analytic Jacobian (second-order rate terms).
_RATE_STEP = 1e-5


def calibration_indices(n_cables: int, groups) -> np.ndarray:
    """Indices into the full calibration vector of the groups (names or a comma-separated string,
    aliases as in :func:`cablepose.models.calibration_groups.parse_groups`), in vector order."""
    sl = group_slices(n_cables)
    names = parse_groups(groups)
    if not names:
        raise ValueError(f"calibration groups: none given ({groups!r})")
    return np.concatenate([np.arange(sl[g].start, sl[g].stop) for g in names])


def full_calibration(n_cables: int, vector, active=None, fixed_value=None) -> np.ndarray:
    """The full calibration vector (P,) from a key's vector of the ``active`` entries, the others
    from ``fixed_value`` (default 0)."""
    P = 3 * n_cables + 5
    c = np.zeros(P) if fixed_value is None else np.array(fixed_value, dtype=float)
    if c.shape != (P,):
        raise ValueError(f"fixed_value: expected {P} entries, got {c.shape}")
    idx = np.arange(P) if active is None else np.asarray(active, dtype=np.intp)
    c[idx] = np.asarray(vector, dtype=float)
    return c


def mounting_chart_jacobian(b) -> np.ndarray:
    """J_r(b) (3, 3): the right Jacobian of SO(3), Exp(b + delta) = Exp(b) Exp(J_r(b) delta) to
    first order. Maps a step of the stored rotation vector (GTSAM's additive chart) to the
    solver's tangent R_imu -> R_imu Exp(delta)."""
    b = np.asarray(b, dtype=float)
    th = float(np.linalg.norm(b))
    W = skew(b)
    if th < 1e-4:
        B, C = 0.5 - th**2 / 24.0, 1.0 / 6.0 - th**2 / 120.0
    else:
        B, C = (1.0 - np.cos(th)) / th**2, (th - np.sin(th)) / th**3
    return np.eye(3) - B * W + C * (W @ W)


def covariance_to_solver_tangent(n_cables: int, cal_value, cov, active=None) -> np.ndarray:
    """A covariance of the calibration key (GTSAM's additive chart, entries ``active``) expressed
    in the tangent of :func:`cablepose.calibration.model.retract_calibration` (what
    :func:`cablepose.calibration.calibrate` reports): the mounting entries are mapped by J_r(b)."""
    P = 3 * n_cables + 5
    idx = np.arange(P) if active is None else np.asarray(active, dtype=np.intp)
    cov = np.asarray(cov, dtype=float)
    if cov.shape != (idx.size, idx.size):
        raise ValueError(f"cov: expected ({idx.size}, {idx.size}), got {cov.shape}")
    sl = group_slices(n_cables)["imu"]
    A = np.eye(P)
    A[sl, sl] = mounting_chart_jacobian(np.asarray(cal_value, dtype=float)[sl])
    A = A[np.ix_(idx, idx)]
    return A @ cov @ A.T


@dataclass(frozen=True, eq=False)
class _Spec:
    robot: Robot
    index: np.ndarray  # channel indices into h
    measurement: np.ndarray  # z for those channels
    is_angle: np.ndarray
    active: np.ndarray  # entries of c held by the calibration key
    fixed: np.ndarray  # the full vector's other entries
    rates: np.ndarray | None  # (1, m) given stream rates (no twist key)
    has_twist: bool
    swivel_rows: np.ndarray  # positions (in index) of swivel channels
    attitude_rows: np.ndarray  # positions (in index) of attitude channels
    debug: bool


def _error(spec: _Spec, this: gtsam.CustomFactor, values: gtsam.Values, H) -> np.ndarray:
    keys = this.keys()
    robot = spec.robot
    n = robot.n_cables
    sl = group_slices(n)
    T = values.atPose3(keys[0])
    M = T.matrix()
    R, p = M[None, :3, :3], M[None, :3, 3]
    c = spec.fixed.copy()
    c[spec.active] = values.atVector(keys[1])
    d_s, d_i = float(c[sl["swivel_delay"]][0]), float(c[sl["imu_delay"]][0])
    idx = spec.index
    jac = H is not None

    rates, twist, Jp_batch = spec.rates, None, None
    if spec.has_twist:
        twist = values.atVector(keys[2])
        # second-order terms only where a delay multiplies a rate of this factor's channels
        second = jac and ((d_s != 0.0 and spec.swivel_rows.size) or (d_i != 0.0 and spec.attitude_rows.size))
        if second:  # the pose and its 12 perturbations T Exp(+-eps e_j) in one vectorized call
            xi = np.concatenate([np.zeros((1, 6)), _RATE_STEP * np.eye(6), -_RATE_STEP * np.eye(6)])
            Rb, pb = retract(np.repeat(R, 13, 0), np.repeat(p, 13, 0), xi)
        else:
            Rb, pb = R, p
        Jp_batch = static_model(robot, Rb, pb, c, jacobians=True)[2]
        rates = (Jp_batch[0] @ twist)[None]  # dh/dt = J_pose varpi

    h, valid, Jp, Jc = calibrated_model(robot, R, p, c, rates, jacobians=jac)
    if not valid[0, idx].all():
        bad = idx[~valid[0, idx]][0]
        raise InvalidGeometryError(f"model invalid at pose {p[0]} for channel {robot.channel_names[bad]}")
    e = h[0, idx] - spec.measurement
    e[spec.is_angle] = wrap_angle(e[spec.is_angle])
    if not jac:
        if spec.debug:
            _check([], e)
        return e

    Hp = Jp[0, idx]  # fancy indexing: fresh arrays
    Jfull = Jc[0, idx]  # (m, P) in the solver's tangent
    imu = sl["imu"]
    Jfull[:, imu] = Jfull[:, imu] @ mounting_chart_jacobian(c[imu])  # GTSAM's additive chart
    delay = np.zeros(idx.size)
    delay[spec.swivel_rows] = d_s
    delay[spec.attitude_rows] = d_i
    Ht = None
    if spec.has_twist:
        Ht = -delay[:, None] * Jp[0, idx]
        if Jp_batch.shape[0] == 13:  # d(J_pose varpi)/dxi_j by central differences of J_pose
            dr = (Jp_batch[1:7, idx] - Jp_batch[7:13, idx]) @ twist / (2.0 * _RATE_STEP)  # (6, m)
            Hp -= delay[:, None] * dr.T
        if d_i != 0.0 and spec.attitude_rows.size:
            # the attitude rate also depends on R_imu = Exp(b): central differences in b
            rows = idx[spec.attitude_rows]
            for j in range(imu.start, imu.stop):
                cp, cm = c.copy(), c.copy()
                cp[j] += _RATE_STEP
                cm[j] -= _RATE_STEP
                Jpp = static_model(robot, R, p, cp, jacobians=True)[2][0, rows]
                Jpm = static_model(robot, R, p, cm, jacobians=True)[2][0, rows]
                Jfull[spec.attitude_rows, j] -= d_i * ((Jpp - Jpm) @ twist) / (2.0 * _RATE_STEP)
    H[0] = Hp
    H[1] = np.ascontiguousarray(Jfull[:, spec.active])
    if Ht is not None:
        H[2] = Ht
    if spec.debug:
        _check([H[i] for i in range(len(keys))], e, [6, spec.active.size, 6][: len(keys)])
    return e


def _check(Js, e, widths=()) -> None:
    if e.ndim != 1 or not np.all(np.isfinite(e)):
        raise FloatingPointError(f"factor error must be a finite 1-D array, got {e!r}")
    for J, w in zip(Js, widths):
        if J.shape != (e.size, w) or not np.all(np.isfinite(J)):
            raise FloatingPointError(f"factor Jacobian must be a finite ({e.size}, {w}) array, got shape {J.shape}")


class CalibratedMeasurementFactor(gtsam.CustomFactor):
    """Channels of one sample on its pose, the shared calibration vector, and optionally its twist.

    ``channels`` index the robot's channel order (l_1..l_n, sigma_1..sigma_n, roll, pitch, yaw);
    ``measurement`` and ``std`` follow them (m, rad). ``active``: the entries of the full
    calibration vector held by ``calibration_key`` (default: all 3n + 5), ``fixed_value``: the
    full vector's other entries (default 0). ``twist_key``: the sample's body twist (time offsets
    through dh/dt = J_pose varpi); or ``rates`` (m,) in channel order (only the swivel and
    attitude entries are used) as data. See the module docstring for the charts.
    """

    def __init__(self, pose_key: int, calibration_key: int, robot: Robot, channels, measurement, std=None, *,
                 active=None, fixed_value=None, twist_key: int | None = None, rates=None,
                 noise_model: gtsam.noiseModel.Base | None = None, debug: bool | None = None):
        n = robot.n_cables
        P = 3 * n + 5
        index = np.atleast_1d(np.asarray(channels, dtype=np.intp))
        z = np.atleast_1d(np.asarray(measurement, dtype=float)).copy()
        m = index.size
        if m == 0 or z.shape != (m,):
            raise ValueError(f"channels and measurement must have the same non-zero length, got {m}, {z.shape}")
        if np.any(index < 0) or np.any(index >= robot.n_channels) or np.unique(index).size != m:
            raise ValueError(f"channels: distinct indices in 0..{robot.n_channels - 1} expected, got {index}")
        if not np.all(np.isfinite(z)):
            raise ValueError(f"measurement must be finite, got {z}")
        std = robot.channel_std[index] if std is None else np.atleast_1d(np.asarray(std, dtype=float)).copy()
        if std.shape != (m,) or not np.all(std > 0):
            raise ValueError(f"std: expected {m} positive numbers, got {std}")
        act = np.arange(P) if active is None else np.atleast_1d(np.asarray(active, dtype=np.intp))
        if act.size == 0 or np.any(act < 0) or np.any(act >= P) or np.unique(act).size != act.size:
            raise ValueError(f"active: distinct indices in 0..{P - 1} expected, got {act}")
        fixed = np.zeros(P) if fixed_value is None else np.array(fixed_value, dtype=float)
        if fixed.shape != (P,) or not np.all(np.isfinite(fixed)):
            raise ValueError(f"fixed_value: expected {P} finite numbers, got shape {fixed.shape}")
        if twist_key is not None and rates is not None:
            raise ValueError("give either twist_key (rates from the twist) or rates (as data), not both")
        rate_row = None
        if rates is not None:
            rate_row = np.asarray(rates, dtype=float).reshape(-1).copy()
            if rate_row.shape != (robot.n_channels,):
                raise ValueError(f"rates: expected {robot.n_channels} entries in channel order, got {rate_row.shape}")
            rate_row = np.nan_to_num(rate_row[None])  # unused (length) entries may be NaN
        sw = np.flatnonzero((index >= n) & (index < 2 * n))
        att = np.flatnonzero(index >= 2 * n)
        self.robot = robot
        self.channels = index
        self.measurement = z
        self.std = std
        self.active = act
        self.fixed_value = fixed
        spec = _Spec(robot, index, z, robot.angle_channels[index], act, fixed, rate_row, twist_key is not None,
                     sw, att, DEBUG if debug is None else debug)
        if noise_model is None:
            noise_model = gtsam.noiseModel.Diagonal.Sigmas(std)
        keys = [pose_key, calibration_key] + ([] if twist_key is None else [twist_key])
        super().__init__(noise_model, keys, functools.partial(_error, spec))

    @property
    def channel_names(self) -> tuple[str, ...]:
        return tuple(self.robot.channel_names[i] for i in self.channels)

    def calibration(self, values: gtsam.Values) -> np.ndarray:
        """The full calibration vector (P,) this factor sees at ``values``."""
        return full_calibration(self.robot.n_cables, values.atVector(self.keys()[1]), self.active, self.fixed_value)

    def residuals(self, values: gtsam.Values) -> np.ndarray:
        """r = h(T, c) - z in measurement units (m, rad)."""
        return self.unwhitenedError(values)


def calibration_sample_factor(pose_key: int, calibration_key: int, robot: Robot, z, *, active=None,
                              fixed_value=None, twist_key: int | None = None,
                              rates=None) -> CalibratedMeasurementFactor | None:
    """One factor with every finite channel of a sample's measurement vector ``z`` (m,), weighted by
    the robot's standard deviations (shared noise models); None if no channel is finite."""
    z = np.asarray(z, dtype=float)
    ch = np.flatnonzero(np.isfinite(z))
    if ch.size == 0:
        return None
    return CalibratedMeasurementFactor(pose_key, calibration_key, robot, ch, z[ch], robot.channel_std[ch],
                                       active=active, fixed_value=fixed_value, twist_key=twist_key, rates=rates,
                                       noise_model=robot_noise_model(robot, tuple(int(c) for c in ch)))


def calibration_prior_factor(calibration_key: int, prior, active=None) -> gtsam.PriorFactorVector:
    """The calibration prior (value and std of the ``active`` entries of ``prior``, a
    :class:`cablepose.calibration.params.Calibration`: its ``prior_value`` and ``prior_std``) as
    a C++ PriorFactorVector.

    The same prior as :func:`cablepose.calibration.calibrate` applies (on the stored vector,
    mounting entries included)."""
    idx = np.arange(prior.prior_value.size) if active is None else np.asarray(active, dtype=np.intp)
    return gtsam.PriorFactorVector(calibration_key, np.asarray(prior.prior_value[idx], dtype=float),
                                   gtsam.noiseModel.Diagonal.Sigmas(np.asarray(prior.prior_std[idx], dtype=float)))
