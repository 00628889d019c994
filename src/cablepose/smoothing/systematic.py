"""Systematic (time-correlated) sensor errors in the smoothers' std.

A smoother averages many rows, so its marginal std shrinks like 1/sqrt(rows) for white noise.
Errors that do not average out (an AHRS yaw bias and its drift, swivel stiction, a length
offset) shrink by nothing: on the ``realistic`` errors of the simulator 0.4% of a smoothed
log's rows had all six pose components inside 3 std (yaw: a 0.2 deg bias against a 0.01 deg
std), against 99.9% on white Gaussian errors. Here each channel's systematic level is measured
from the smoother's own residuals, and its effect on each row's pose is added to the row's
covariance:

- sigma_sys,c^2 = mean over windows of ``window_s`` of (window mean residual)^2 minus the white
  part sigma_c^2 / n (n readings per window), clipped at 0: a constant bias, a drift and a
  slowly varying error all count; white noise does not;
- a bias b on the readings moves a row's own least-squares pose by G b, G = (J^T W J)^-1 J^T W
  (eq. 12's estimator; W the robot file's weights), and a constant bias moves the smoothed pose
  the same way, so Sigma_sys = G diag(sigma_sys^2) G^T is added to the marginal covariance of
  every row its own readings determine.

What the residuals cannot show is declared: a bias on a channel that alone determines a pose
component (the AHRS yaw, and roll and pitch with li, where the cables see them poorly: leverage
0.99) is absorbed by the pose and leaves no residual. An AHRS reports a fused filter's estimate,
whose error is time-correlated (the prototype's, on a real log: a roll bias of about 0.6 deg that
changed between calm and swinging segments), so its level is taken as at least the robot file's
``attitude_bias_std_deg`` (default: the attitude std itself; [0, 0, 0] declares white AHRS
noise): sigma_sys,c = max(measured, declared). The smoothers then never claim an attitude more
accurate than one AHRS reading where only the AHRS sees it. Measured on the simulator's
``realistic`` errors (4,000 rows, sli, smoother): every pose component inside 3 std on 100% of
rows (measured term only: yaw on 1.4%, its 0.2 deg bias unseen; no term: position 68-93% per
axis); on white Gaussian errors the declared level makes the attitude std that of one reading
(0.30 / 0.16 / 0.35 deg against errors of 0.02-0.03 deg: conservative, the price of not knowing
whether the AHRS's errors are white).
"""

from __future__ import annotations

import numpy as np

__all__ = ["systematic_channel_std", "systematic_covariance", "add_systematic", "latency_std", "WINDOW_S",
           "MIN_READINGS", "LATENCY_K", "LATENCY_MAX_S", "LATENCY_PRIOR_STD_S"]

#: Window over which residuals are averaged to see what does not average out (s).
WINDOW_S = 5.0
#: Fewest readings of a channel in a window for the window to count.
MIN_READINGS = 10


def systematic_channel_std(t, residuals: np.ndarray, channel_std: np.ndarray, window_s: float = WINDOW_S,
                           min_readings: int = MIN_READINGS) -> np.ndarray:
    """(m,) systematic std of each channel from residuals r (N, m) (NaN where not measured):
    sqrt(max(0, mean_w(mean_w(r)^2 - sigma^2 / n_w))) over the windows w of ``window_s`` with at
    least ``min_readings`` readings; 0 for a channel without such a window."""
    t = np.asarray(t, dtype=float)
    r = np.asarray(residuals, dtype=float)
    sig = np.asarray(channel_std, dtype=float)
    N, m = r.shape
    out = np.zeros(m)
    if N == 0:
        return out
    cell = np.floor((t - t[0]) / window_s).astype(np.int64)
    K = int(cell.max()) + 1
    for c in range(m):
        fin = np.isfinite(r[:, c])
        if not fin.any():
            continue
        n = np.bincount(cell[fin], minlength=K).astype(float)
        s = np.bincount(cell[fin], weights=r[fin, c], minlength=K)
        use = n >= min_readings
        if not use.any():
            continue
        mean = s[use] / n[use]
        excess = mean**2 - sig[c] ** 2 / n[use]
        out[c] = np.sqrt(max(0.0, float(excess.mean())))
    return out


def systematic_covariance(robot, world_T_platform: np.ndarray, Z: np.ndarray, sys_std: np.ndarray,
                          rows: np.ndarray) -> np.ndarray:
    """(len(rows), 6, 6) covariance G diag(sys_std^2) G^T of the rows' poses (tangent [omega, v])
    from their own readings Z (NaN = not used), G = (J^T W J)^-1 J^T W; zeros where the row's
    readings do not determine its pose. ``sys_std``: (m,) one level per channel, or (N, m) one
    per row of Z and channel."""
    rows = np.asarray(rows, dtype=np.intp)
    out = np.zeros((rows.size, 6, 6))
    if rows.size == 0 or not np.any(np.asarray(sys_std) > 0):
        return out
    M = np.asarray(world_T_platform, dtype=float)[rows]
    Zr = np.asarray(Z, dtype=float)[rows]
    sig = np.asarray(robot.channel_std, dtype=float)
    sys_ = np.asarray(sys_std, dtype=float)
    if sys_.ndim == 2:  # one level per row and channel (the latency term): the rows' own
        sys_ = sys_[rows]
    info = _information(robot, M, Zr, sig)  # J^T W J, W = diag(1 / sigma^2) on the used channels
    # J^T W diag(sys^2) W J: the information with sigma^2 / sys per channel (0 where sys = 0)
    with np.errstate(divide="ignore"):
        S = _information(robot, M, Zr, np.where(sys_ > 0, sig**2 / np.where(sys_ > 0, sys_, 1.0), np.inf))
    full = np.linalg.matrix_rank(info) == 6
    if full.any():
        Hi = np.linalg.inv(info[full])
        out[full] = Hi @ S[full] @ Hi
    return 0.5 * (out + out.transpose(0, 2, 1))


def _information(robot, M, Z, sigma) -> np.ndarray:
    """sum_c J_c^T J_c / sigma_c^2 (K, 6, 6) over each row's finite readings at its pose (the
    compiled measurement kernel of the chain solver when numba is available)."""
    from cablepose.smoothing import chain_kernels as ck
    from cablepose.solvers.kernels import geometry_cached

    K, m = Z.shape
    if ck.available():
        rows = np.arange(K, dtype=np.int64)
        Zc = np.ascontiguousarray(Z)
        sg = np.ascontiguousarray(np.broadcast_to(sigma, Z.shape), dtype=float)
        info, g = np.zeros((K, 6, 6)), np.zeros((K, 6))
        u, w, ok, cost = np.empty((K, m)), np.empty((K, m)), np.empty(K, dtype=bool), np.empty(K)
        ck.measurement_assemble(np.ascontiguousarray(M[:, :3, :3]), np.ascontiguousarray(M[:, :3, 3]), rows, Zc, sg,
                                np.ascontiguousarray(robot.angle_channels, dtype=np.bool_), 0, 1.0,
                                *geometry_cached(robot), info, g, True, u, w, ok, cost)
        return info
    from cablepose.smoothing.graph import linearize_measurements

    lin = linearize_measurements(robot, M, Z, loss="none")
    sg = np.broadcast_to(np.asarray(sigma, dtype=float), Z.shape)  # per channel, or per row and channel
    A = lin.A * (np.asarray(robot.channel_std, dtype=float)[lin.channels][None, :] / sg[:, lin.channels])[..., None]
    return np.einsum("kci,kcj->kij", A, A)


#: A latency the residuals show is counted at its estimate plus this many of its std.
LATENCY_K = 2.0
#: Largest AHRS latency (s) the term assumes (the delay search's range).
LATENCY_MAX_S = 0.05
#: Std (s) of an AHRS latency that no calibration removed, used where the caller of
#: :func:`add_systematic` passes none. 0: only what the residuals show. The pipeline should pass
#: the prior std of the latency when no calibration is applied (e.g. 0.01 s for the prototype's
#: AHRS, 10-11 ms behind the encoders) and the calibration's std when one is.
LATENCY_PRIOR_STD_S = 0.0


def latency_std(robot, t, world_T_platform: np.ndarray, Z: np.ndarray, residuals: np.ndarray,
                prior_std_s: float = 0.0):
    """(N, m) systematic level of each row's AHRS readings from an AHRS latency the estimator
    does not model, and a note; (None, "") without AHRS readings or motion.

    A stream delay d is a time-correlated attitude error of (attitude rate x d): 3 deg on a
    300 deg/s swing at 10 ms. The residuals r = h - z of the AHRS channels then follow
    (1 - lev) d g_dot, lev the AHRS readings' mean leverage on the attitude (the smoother
    follows the AHRS where the cables see the attitude poorly). The latency the residuals show,
    d_hat = sum r g_dot / sum g_dot^2 (all three channels, rates g_dot from the smoothed
    attitude), with its std s, is counted as d_eff = (|d_hat| + LATENCY_K s) / (1 - lev), at
    most LATENCY_MAX_S, and each row's AHRS channel c gets the level |g_dot_c| d_eff. A
    calibrated latency leaves d_hat near 0 and the term small. ``prior_std_s``: the std of a
    latency that is not calibrated (its prior): d_eff is at least that. The residuals alone
    cannot show a latency the smoother follows (on the 100 Hz swing with a 10 ms AHRS latency
    they show 0.1 ms: the cables see the attitude poorly), so an uncalibrated log needs it.
    """
    from cablepose.models.rotations import rpy_from_rotation

    att = robot.channel_slices()["i"]
    Z = np.asarray(Z, dtype=float)
    r = np.asarray(residuals, dtype=float)[:, att]
    t = np.asarray(t, dtype=float)
    M = np.asarray(world_T_platform, dtype=float)
    N = t.size
    if N < 5 or not np.isfinite(r).any():
        return None, ""
    ok = np.isfinite(M).all(axis=(1, 2))
    g = np.full((N, 3), np.nan)
    g[ok] = rpy_from_rotation(M[ok, :3, :3])
    gd = np.full((N, 3), np.nan)
    if ok.sum() < 5:
        return None, ""
    tt = t[ok]
    gd[ok] = np.gradient(np.unwrap(g[ok], axis=0), tt, axis=0)
    use = np.isfinite(r) & np.isfinite(gd)
    den = float(np.sum(np.where(use, gd * gd, 0.0)))
    if not den > 0:
        return None, ""
    d_hat = float(np.sum(np.where(use, r * gd, 0.0))) / den
    res = np.where(use, r - d_hat * gd, np.nan)
    s2 = float(np.nanmedian(np.abs(res)) * 1.4826) ** 2
    d_std = np.sqrt(s2 / den)
    # mean leverage of the AHRS readings on the rows' poses
    rows = np.flatnonzero(np.isfinite(Z[:, att]).all(axis=1) & ok)
    lev = 0.0
    if rows.size:
        sel = rows[:: max(1, rows.size // 2000)]
        sig = np.asarray(robot.channel_std, dtype=float)
        info = _information(robot, M[sel], Z[sel], sig)
        Za = np.full_like(Z[sel], np.nan)
        Za[:, att] = Z[sel][:, att]
        info_a = _information(robot, M[sel], Za, sig)
        full = np.linalg.matrix_rank(info) == 6
        if full.any():
            lev = float(np.mean(np.trace(info_a[full] @ np.linalg.inv(info[full]), axis1=1, axis2=2)) / 3.0)
    lev = min(max(lev, 0.0), 0.95)
    if prior_std_s > 0 and LATENCY_K * d_std > prior_std_s:
        d_eff = prior_std_s  # slow motion: the residuals cannot resolve the latency, its declared std counts
    else:
        d_eff = min(max((abs(d_hat) + LATENCY_K * d_std) / (1.0 - lev), prior_std_s), LATENCY_MAX_S)
    out = np.zeros(Z.shape)
    out[:, att] = np.where(np.isfinite(gd), np.abs(gd), 0.0) * d_eff
    note = f"an AHRS latency of up to {1e3 * d_eff:.2g} ms as seen in the residuals (attitude rate x latency)"
    return out, note


def hold_sparse_streams(t, Z: np.ndarray, columns) -> np.ndarray:
    """Z with each sparse stream's columns (a stream read on fewer than 90% of the rows) filled on
    the rows between its readings by the nearest reading in time, where that reading is at most
    the stream's median reading interval away. For the systematic term only: between two AHRS
    readings the smoothed attitude follows them through the motion prior, so their systematic
    error (bias, latency) is the row's too. The input is not modified."""
    t = np.asarray(t, dtype=float)
    Z = np.asarray(Z, dtype=float)
    out = Z.copy()
    for c in columns:
        have = np.flatnonzero(np.isfinite(Z[:, c]) & np.isfinite(t))
        if have.size < 2 or have.size >= 0.9 * Z.shape[0]:
            continue
        th = t[have]
        step = float(np.median(np.diff(th)))
        if not (np.isfinite(step) and step > 0):
            continue
        right = np.clip(np.searchsorted(th, t), 0, th.size - 1)
        left = np.clip(right - 1, 0, th.size - 1)
        with np.errstate(invalid="ignore"):
            near = np.where(np.abs(th[left] - t) <= np.abs(th[right] - t), left, right)
            ok = np.isnan(Z[:, c]) & np.isfinite(t) & (np.abs(th[near] - t) <= step)
        out[ok, c] = Z[have[near[ok]], c]
    return out


def add_systematic(robot, t, world_T_platform: np.ndarray, Z: np.ndarray, residuals: np.ndarray,
                   covariance: np.ndarray, determined: np.ndarray,
                   latency_prior_std_s: float | None = None) -> tuple[np.ndarray, str]:
    """Both smoothers' last step: ``covariance`` (N, 6, 6) plus :func:`systematic_covariance` on the
    rows ``determined`` (bool (N,): their own readings determine the pose) whose covariance is
    finite, with each channel's level measured from ``residuals`` (N, m) of the readings ``Z``
    used. Returns (covariance, a note naming the largest level relative to its sigma, or "");
    the input covariance is not modified."""
    measured = systematic_channel_std(t, residuals, robot.channel_std)
    declared = np.asarray(robot.channel_bias_std, dtype=float)
    sys_std = np.maximum(measured, declared)
    rows = np.flatnonzero(np.asarray(determined, dtype=bool) & np.isfinite(covariance).all(axis=(1, 2)))
    if not (np.any(sys_std > 0) and rows.size):
        return covariance, ""
    if latency_prior_std_s is None:  # the robot's declared (or the applied calibration's) latency std
        latency_prior_std_s = max(LATENCY_PRIOR_STD_S, float(getattr(robot, "attitude_latency_std_s", 0.0)))
    prior_lat = float(latency_prior_std_s)
    lat_std, lat_note = latency_std(robot, t, world_T_platform, Z, residuals, prior_lat)
    if lat_std is not None:
        sys_std = np.sqrt(sys_std[None, :] ** 2 + lat_std ** 2)
    cov = covariance.copy()
    att_cols = np.arange(robot.n_channels)[robot.channel_slices()["i"]]
    Z_sys = hold_sparse_streams(t, Z, att_cols)  # a sparse AHRS: its error is the rows' between readings too
    Zf = np.asarray(Z, dtype=float)
    held = np.isnan(Zf[:, att_cols]).any(axis=1) & np.isfinite(Z_sys[:, att_cols]).all(axis=1)
    rows = np.flatnonzero((np.asarray(determined, dtype=bool) | held) & np.isfinite(covariance).all(axis=(1, 2)))
    cov[rows] += systematic_covariance(robot, world_T_platform, Z_sys, sys_std, rows)
    ratio = measured / np.asarray(robot.channel_std, dtype=float)
    top = int(np.argmax(ratio))
    note = (f"std includes the errors that do not average out, measured from the residuals (largest: "
            f"{robot.channel_names[top]} at {ratio[top]:.2g} of its sigma)")
    if lat_note:
        note += f", {lat_note}"
    att = robot.channel_slices()["i"]
    used_att = np.isfinite(np.asarray(Z, dtype=float)[:, att]).any(axis=0) & (declared[att] > 0)
    if used_att.any():
        note += (", and the AHRS bias level of the robot file (attitude_bias_std_deg "
                 + ", ".join(f"{nm} {np.rad2deg(v):.2g}" for nm, v, u in
                             zip(("roll", "pitch", "yaw"), declared[att], used_att) if u) + " deg)")
    return cov, note
