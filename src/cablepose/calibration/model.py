"""Measurement model with calibration parameters, its Jacobians, and the two maps that use it
outside the solver: correcting a measurement matrix and simulating a miscalibrated one.

Model of sample k (paper eq. 4 extended; measured = model + effect, so in the residual
r = h(T, c) - z the offsets enter with +I, i.e. with -I in the error z - h):

    z_l,k = (1 + e_l) l(T_k) + o_l
    z_s,k = sigma(T(t_k - d_s)) + o_s       ~ sigma(T_k) - d_s dsigma/dt|_k + o_s
    z_i,k = rpy(R(t_k - d_i) R_imu)         ~ g_k - d_i dg/dt|_k,   g_k = rpy(R_k R_imu)

Here the time offsets enter to first order through the rate of the measurement. The rates
dh/dt are taken from the model along the current pose estimates of the whole log (central
differences of h over +-``halfwidth_s``, wrapped for angles; see :func:`stream_rates`); the
solver holds them fixed within an iteration (their dependence on the neighbouring poses is
second order in d and is not part of the Jacobian).

The solver does not use this first-order model for the whole delay: the stencil's rate is
attenuated on fast motion (about 7 % at 5 Hz over +-80 ms, more at the 12 Hz cable-stretch
modes), which biased the delays by +1.5 std on a 4-5 Hz swing (issue 9; tests). It reads the
delayed streams at t + d0, d0 the current delay estimate (:func:`shift_delayed_streams`, the
interpolation of :func:`apply_calibration`), and linearizes only the remaining delay d - d0,
which is zero at convergence: the fixed point is the exact delayed model's, whatever the
rates' attenuation (it only scales the Gauss-Newton step and, to first order, makes the
reported std conservative by the attenuation).

Jacobians are w.r.t. the pose tangent [omega, v] (T -> T Exp(xi), GTSAM's retract) and w.r.t.
the calibration tangent: additive for every entry except the mounting rotation, which is
updated on SO(3) as R_imu -> R_imu Exp(delta) (:func:`retract_calibration`).
"""

from __future__ import annotations

import numpy as np

from cablepose.calibration.params import Calibration, group_slices
from cablepose.models.lie import so3_exp
from cablepose.models.measurements import predict
from cablepose.models.robot import Robot
from cablepose.models.rotations import rotation_from_rpy, rpy_from_rotation, rpy_jacobian, wrap_angle

__all__ = [
    "so3_log",
    "retract_calibration",
    "static_model",
    "stream_rates",
    "calibrated_model",
    "apply_calibration",
    "shift_delayed_streams",
    "miscalibrated_measurements",
]


def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation vectors of rotations (..., 3, 3) (angles below pi)."""
    R = np.asarray(R, dtype=float)
    w = 0.5 * np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    s = np.linalg.norm(w, axis=-1)
    c = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    theta = np.arctan2(s, c)
    f = np.where(s < 1e-12, 1.0, theta / np.where(s < 1e-12, 1.0, s))
    return w * f[..., None]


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
    pred = predict(robot, R, p, jacobians=jacobians)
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


def stream_rates(t: np.ndarray, h: np.ndarray, angle_mask: np.ndarray, halfwidth_s: float = 0.08) -> np.ndarray:
    """dh/dt (N, m) along a trajectory of model values h (N, m).

    Richardson-extrapolated central differences (fourth order, the five-point stencil on a
    uniform grid): D1 over +-m samples, D2 over +-2m samples, rate = (4 D1 - D2) / 3, with
    2m samples spanning ``halfwidth_s`` (at least m = 1). The sample itself is not in the
    stencil, so the rate's noise is independent of the sample's own reading. Near the ends,
    where the outer stencil does not fit, the plain central (or one-sided) difference over
    +-m. Angle differences are wrapped; NaN where a neighbour is NaN.
    """
    t = np.asarray(t, dtype=float)
    N = t.size
    if N < 2:
        return np.full_like(h, np.nan)
    dt = float(np.median(np.diff(t)))
    m = max(1, int(round(halfwidth_s / (2.0 * dt)))) if dt > 0 else 1
    idx = np.arange(N)

    def diff(k):
        hi, lo = np.minimum(idx + k, N - 1), np.maximum(idx - k, 0)
        d = h[hi] - h[lo]
        d[:, angle_mask] = wrap_angle(d[:, angle_mask])
        return d / (t[hi] - t[lo])[:, None]

    d1, d2 = diff(m), diff(2 * m)
    inner = (idx >= 2 * m) & (idx <= N - 1 - 2 * m)
    return np.where(inner[:, None], (4.0 * d1 - d2) / 3.0, d1)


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


#: Longest gap (s) between two readings of one stream that a re-timed reading is interpolated
#: across; beyond it the reading keeps its own value (its time error is then at most half a row).
MAX_INTERP_GAP_S = 0.5


def _shift_stream(t: np.ndarray, Z: np.ndarray, delay_s: float, angles: bool, noise: bool = False):
    """Re-time one stream's columns Z (N, k) by its latency ``delay_s``, on its own readings.

    A reading logged on row i was taken at t_i - delay_s. It moves L rows back, L the delay in
    whole rows (round(delay_s / median row spacing), the same for every reading, so that no two
    readings land on one row), and its value is interpolated between the same column's own
    neighbouring readings to the reading time of its new row, t_{i-L} + delay_s (at most half a
    row from the reading itself; never across a gap over :data:`MAX_INTERP_GAP_S`, where the
    reading keeps its value). Rows without a reading stay NaN, so a sparse stream (an AHRS at
    100 Hz in a 1 kHz log, bursty arrival) keeps every reading whose time is inside the log,
    and a NaN never spreads to the rows around it. Where the stream reports every row this is
    the linear interpolation of the stream at t + delay_s. NaN where the reading time of the new
    row is outside the stream's first and last reading.

    ``noise=True``: also return the noise factor F (N, k) of every value, its noise std over a
    reading's: sqrt((1 - w)^2 + w^2) for a value interpolated at weight w between two readings
    (independent noise), 1 elsewhere. An interpolated value is less noisy than a reading (half
    the variance half-way between readings), so a cost that whitens it with a reading's std
    falls where the delay puts the rows between readings: on a sparse stream (an AHRS at 100 Hz
    on its own rows) that pulled a 10 ms latency to 9.2 ms. The solver whitens with F.
    """
    Z = np.asarray(Z, dtype=float)
    F = np.ones_like(Z)
    if delay_s == 0.0 or Z.shape[0] == 0:
        return (Z.copy(), F) if noise else Z.copy()
    t = np.asarray(t, dtype=float)
    N = t.size
    out = np.full_like(Z, np.nan)
    if N == 1:
        return (out, F) if noise else out
    L = int(np.round(delay_s / float(np.median(np.diff(t)))))
    for c in range(Z.shape[1]):
        idx = np.flatnonzero(np.isfinite(Z[:, c]))
        idx = idx[(idx - L >= 0) & (idx - L < N)]
        if idx.size == 0:
            continue
        allidx = np.flatnonzero(np.isfinite(Z[:, c]))
        ts = t[allidx]
        zs = np.unwrap(Z[allidx, c]) if angles else Z[allidx, c]
        j = idx - L
        q = t[j] + delay_s  # reading time of the new row
        pos = np.searchsorted(allidx, idx)  # each reading's place among the column's readings
        b = np.clip(np.searchsorted(ts, q), 1, max(1, ts.size - 1))
        a = b - 1
        if ts.size >= 2:
            span = ts[b] - ts[a]
            w = (q - ts[a]) / np.where(span > 0, span, 1.0)
            val = zs[a] + w * (zs[b] - zs[a])
            interp = (span > 0) & (span <= MAX_INTERP_GAP_S)
            val = np.where(interp, val, zs[pos])
            wc = np.clip(w, 0.0, 1.0)
            fac = np.where(interp, np.sqrt((1.0 - wc) ** 2 + wc ** 2), 1.0)
        else:
            val = zs[pos]
            fac = np.ones(idx.size)
        inside = (q >= ts[0] - 1e-12) & (q <= ts[-1] + 1e-12)
        if angles:
            val = wrap_angle(val)
        out[j[inside], c] = val[inside]
        F[j[inside], c] = fac[inside]
    return (out, F) if noise else out


def shift_delayed_streams(robot: Robot, t, Z, cal_value, noise: bool = False):
    """The delayed streams of a measurement matrix read at t + d (a new array), and the shift.

    The swivel columns are re-timed by d_s and the attitude columns by d_i on each stream's
    own readings (:func:`_shift_stream`: every reading moves to the row nearest its reading
    time, its value interpolated between the same stream's neighbouring readings; rows without
    a reading stay NaN, a NaN never spreads); the lengths, the time reference, are copied. Returns
    (Z shifted (N, m), the shift as a full calibration vector: the two delays of ``cal_value``,
    zero elsewhere). The solver's exact delayed model (:mod:`cablepose.calibration.solver`)
    reads the log this way at the current delay estimate and linearizes only the remaining
    delay c - shift; :func:`apply_calibration` uses the same shift. ``noise=True``: also the
    noise factor (N, m) of every value (:func:`_shift_stream`; 1 on the lengths and wherever
    no interpolation happened), which the solver whitens with.
    """
    n = robot.n_cables
    sl = group_slices(n)
    c = np.asarray(cal_value, dtype=float)
    t = np.asarray(t, dtype=float)
    Z = np.asarray(Z, dtype=float)
    shift = np.zeros_like(c)
    shift[sl["imu_delay"]] = c[sl["imu_delay"]]
    shift[sl["swivel_delay"]] = c[sl["swivel_delay"]]
    out = Z.copy()
    F = np.ones_like(Z)
    out[:, n:2 * n], F[:, n:2 * n] = _shift_stream(t, Z[:, n:2 * n], float(c[sl["swivel_delay"]][0]), True, True)
    out[:, 2 * n:], F[:, 2 * n:] = _shift_stream(t, Z[:, 2 * n:], float(c[sl["imu_delay"]][0]), True, True)
    return (out, shift, F) if noise else (out, shift)


def apply_calibration(robot: Robot, t, Z, calibration: Calibration) -> np.ndarray:
    """Correct a measurement matrix (N, m) so that it follows the nominal model (a new array).

    Streams are first re-timed by their delays on their own readings (:func:`_shift_stream`:
    each AHRS / swivel reading moves to the row of its reading time t - d; a sparse stream
    keeps every reading that falls inside the log, and no NaN spreads), then the static
    effects are undone: lengths (z - o) / (1 + e),
    swivels z - o, attitude rpy(R(z) R_imu^T). Every estimation mode can then run unchanged.
    """
    n = robot.n_cables
    if calibration.n_cables != n:
        raise ValueError(f"calibration: made for {calibration.n_cables} cables, the robot has {n}")
    t = np.asarray(t, dtype=float)
    Z = np.asarray(Z, dtype=float)
    if Z.ndim != 2 or Z.shape != (t.size, robot.n_channels):
        raise ValueError(f"measurements: expected shape ({t.size}, {robot.n_channels}), got {Z.shape}")
    sl = group_slices(n)
    c = calibration.value
    out = shift_delayed_streams(robot, t, Z, c)[0]
    out[:, :n] = (out[:, :n] - c[sl["lengths"]]) / (1.0 + c[sl["scale"]])
    out[:, n:2 * n] = wrap_angle(out[:, n:2 * n] - c[sl["swivels"]])
    rpy = out[:, 2 * n:]
    ok = np.isfinite(rpy).all(axis=1)
    R_imu = imu_rotation(c, n)
    fixed = np.full_like(rpy, np.nan)
    fixed[ok] = rpy_from_rotation(rotation_from_rpy(rpy[ok]) @ R_imu.T)
    # a row with only some attitude channels present keeps them uncorrected only if R_imu = I
    partial = ~ok & np.isfinite(rpy).any(axis=1)
    if partial.any() and np.any(c[sl["imu"]] != 0):
        fixed[partial] = np.nan
    elif partial.any():
        fixed[partial] = rpy[partial]
    out[:, 2 * n:] = fixed
    return out


def _interp_poses(t: np.ndarray, xyz_rpy: np.ndarray, tq: np.ndarray) -> np.ndarray:
    out = np.empty((tq.size, 6))
    for k in range(3):
        out[:, k] = np.interp(tq, t, xyz_rpy[:, k])
    for k in range(3, 6):
        out[:, k] = wrap_angle(np.interp(tq, t, np.unwrap(xyz_rpy[:, k])))
    out[(tq < t[0]) | (tq > t[-1])] = np.nan
    return out


def miscalibrated_measurements(robot: Robot, t, truth_xyz_rpy, calibration_value) -> np.ndarray:
    """Noise-free readings of a miscalibrated robot (the simulated truth of every parameter).

    The exact (not linearized) forward model: each stream samples the true pose at t - d
    (poses interpolated linearly, angles unwrapped), then the offsets, winch scales and the
    mounting rotation are applied. Rows whose delayed time is before the log's start are NaN.
    """
    n = robot.n_cables
    sl = group_slices(n)
    c = np.asarray(calibration_value, dtype=float)
    t = np.asarray(t, dtype=float)
    X = np.asarray(truth_xyz_rpy, dtype=float)
    Z = np.empty((t.size, 2 * n + 3))
    zero = c.copy()
    zero[sl["imu_delay"]] = zero[sl["swivel_delay"]] = 0.0
    for part, delay in ((slice(0, n), 0.0), (slice(n, 2 * n), float(c[sl["swivel_delay"]][0])),
                        (slice(2 * n, 2 * n + 3), float(c[sl["imu_delay"]][0]))):
        Xd = X if delay == 0.0 else _interp_poses(t, X, t - delay)
        ok = np.isfinite(Xd).all(axis=1)
        h = np.full((t.size, 2 * n + 3), np.nan)
        if ok.any():
            h[ok] = static_model(robot, rotation_from_rpy(Xd[ok, 3:]), Xd[ok, :3], zero, jacobians=False)[0]
        Z[:, part] = h[:, part]
    return Z
