"""The calibration vector of an n-cable robot and the measurement model with calibration
parameters (paper eq. 4 extended with offsets, delays and winch scales), below the factors so
that :mod:`cablepose.factors.calibration_factors` wraps it like every other model.

Layout of the full vector c (P = 3n + 5 entries, :func:`~cablepose.models.calibration_groups.group_slices`): length offsets (n, m),
swivel offsets (n, rad), the AHRS mounting rotation vector (3, rad), the AHRS delay (s), the
swivel delay (s), the winch scale errors (n). The model, its Jacobians w.r.t. the pose tangent
[omega, v] and the calibration tangent (additive except R_imu -> R_imu Exp(delta)), and the
first-order delay terms are described in :mod:`cablepose.calibration.model` (which adds the
stream rates, re-timing and the maps of a whole log); :mod:`cablepose.calibration.params` holds
the :class:`~cablepose.calibration.params.Calibration` type and the priors.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from cablepose.models.calibration_groups import group_slices
from cablepose.models.lie import so3_exp, so3_log
from cablepose.models.measurements import predict
from cablepose.models.robot import Robot
from cablepose.models.rotations import rpy_from_rotation, rpy_jacobian, wrap_angle

__all__ = ["imu_rotation", "retract_calibration", "static_model",
           "calibrated_model", "CompiledPrediction"]


class CompiledPrediction:
    """The compiled twin of :func:`~cablepose.models.measurements.predict` that
    :func:`static_model` evaluates with (equal to rounding, :func:`cablepose.solvers.kernels.
    pose_model_rows`), registered by the kernels layer when :mod:`cablepose.solvers.kernels`
    is imported and numba is importable (as ``PoseModelCache.compiled_model``), so that this
    module imports nothing above the models layer. The self-calibration evaluates a few
    thousand poses per iteration; the numpy model was a quarter of its time. None: numpy."""

    #: ``(robot, R (N, 3, 3), p (N, 3), jacobians) -> Prediction``; None: :func:`predict`
    rows: Callable | None = None

def imu_rotation(cal_value: np.ndarray, n: int) -> np.ndarray:
    """R_imu = Exp(b) from a full calibration vector."""
    return so3_exp(np.asarray(cal_value)[group_slices(n)["imu"]][None])[0]


def retract_calibration(cal_value: np.ndarray, n: int, delta: np.ndarray) -> np.ndarray:
    """c (+) delta: additive, except R_imu -> R_imu Exp(delta_imu) (stored as its rotation vector)."""
    out = np.asarray(cal_value, dtype=float) + delta
    sl = group_slices(n)["imu"]
    R = so3_exp(np.asarray(cal_value)[sl][None])[0] @ so3_exp(np.asarray(delta)[sl][None])[0]
    out[sl] = so3_log(R)
    return out


def static_model(robot: Robot, R: np.ndarray, p: np.ndarray, cal_value: np.ndarray, jacobians: bool = True):
    """Model values without the time offsets: lengths (1+e) l + o, swivels sigma + o, attitude
    rpy(R R_imu). Returns (h (N, m), valid (N, m), J_pose (N, m, 6) or None, R_imu, the nominal
    lengths l(T) (N, n))."""
    n = robot.n_cables
    sl = group_slices(n)
    c = np.asarray(cal_value, dtype=float)
    R_imu = imu_rotation(c, n)
    compiled = CompiledPrediction.rows
    pred = predict(robot, R, p, jacobians=jacobians) if compiled is None else compiled(robot, R, p, jacobians)
    h = pred.h
    base = h[:, :n].copy()
    scale = 1.0 + c[sl["scale"]]
    h[:, :n] = h[:, :n] * scale + c[sl["lengths"]]
    h[:, n:2 * n] = wrap_angle(h[:, n:2 * n] + c[sl["swivels"]])
    g = rpy_from_rotation(np.asarray(R) @ R_imu)
    h[:, 2 * n:] = g
    valid = pred.valid.copy()
    valid[:, 2 * n:] = (np.abs(np.cos(g[:, 1])) > 1e-9)[:, None]
    J = None
    if jacobians:
        J = pred.J
        J[:, :n] *= scale[None, :, None]
        Jg = rpy_jacobian(g)
        J[:, 2 * n:, :3] = Jg @ R_imu.T
        J[:, 2 * n:, 3:] = 0.0
    return h, valid, J, R_imu, base


def calibrated_model(robot: Robot, R, p, cal_value, rates=None, jacobians: bool = True, with_static: bool = False):
    """Full model h(T_k, c) (N, m) with Jacobians w.r.t. the pose (N, m, 6) and the full
    calibration tangent (N, m, P), given the stream rates (N, m) of :func:`stream_rates`
    (None: no time-offset terms and zero delay Jacobians).

    Returns (h, valid, J_pose, J_cal); the J are None without ``jacobians``. With
    ``with_static`` also the model values without the time-offset terms (what the rates of
    the next iteration are computed from).
    """
    n = robot.n_cables
    sl = group_slices(n)
    c = np.asarray(cal_value, dtype=float)
    h, valid, Jp, R_imu, base = static_model(robot, R, p, c, jacobians)
    h_static = h.copy() if with_static else None
    d_i, d_s = float(c[sl["imu_delay"]][0]), float(c[sl["swivel_delay"]][0])
    if rates is not None:
        h[:, n:2 * n] -= d_s * rates[:, n:2 * n]
        h[:, 2 * n:] -= d_i * rates[:, 2 * n:]
        h[:, n:] = wrap_angle(h[:, n:])
        valid = valid & np.isfinite(h)
    if not jacobians:
        return (h, valid, None, None, h_static) if with_static else (h, valid, None, None)
    N = h.shape[0]
    P = 3 * n + 5
    Jc = np.zeros((N, 2 * n + 3, P))
    cab = np.arange(n)
    Jc[:, cab, sl["lengths"].start + cab] = 1.0
    Jc[:, n + cab, sl["swivels"].start + cab] = 1.0
    Jc[:, 2 * n:, sl["imu"]] = rpy_jacobian(rpy_from_rotation(np.asarray(R) @ R_imu))
    Jc[:, cab, sl["scale"].start + cab] = base
    if rates is not None:
        Jc[:, n:2 * n, sl["swivel_delay"].start] = -rates[:, n:2 * n]
        Jc[:, 2 * n:, sl["imu_delay"].start] = -rates[:, 2 * n:]
    return (h, valid, Jp, Jc, h_static) if with_static else (h, valid, Jp, Jc)
