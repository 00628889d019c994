"""Statics of a UACDPR as a measurement model: the equilibrium residual at a pose (issue 21).

Equilibrium (SPEC section 6): W(zeta) tau + w_g(zeta) = 0 with the wrench matrix W (6 x n),
columns [t_i; (R a'_i) x t_i], t_i = (b_i - a_i) / ||b_i - a_i|| (moments about P), and the
gravity wrench w_g = [m g; (R r_G) x m g].

Divided by the weight m |g|, the equilibrium reads W x + w_hat = 0 with x = tau / (m |g|) and
w_hat = [-e_z; (R r_G) x (-e_z)]: the mass drops out exactly, so the equilibrium pose does not
depend on the mass (its uncertainty enters only measured tensions). With n < 6 cables, the
unknown non-negative tensions are eliminated by weighted least squares: with S = diag(1 / s)
the whitening of the wrench's model error (:func:`statics_sigmas`), Wt = S W and s_w = S w_hat,

    x* = -(Wt^T Wt)^-1 Wt^T s_w,     e = s_w + Wt x* = (I - Pi) s_w,      Pi = Wt (Wt^T Wt)^-1 Wt^T,

the part of the gravity wrench the cable directions cannot balance, projected on the null
space of Wt^T (6 - n independent equations). ||e||^2 is the profile of the Gaussian wrench
error's negative log-likelihood over the tensions, so e is a unit-noise residual. A smooth
penalty keeps the least-squares tensions non-negative: for every cable,
p_i = max(0, tau_floor - tau_i) / s_tau (its square is continuously differentiable).

Jacobians are with respect to the Pose3 tangent [omega, v] (body frame, rotation first) of
T -> T Exp(xi), like :mod:`cablepose.models.kinematics`. With u = ds_w + dWt x*,
    de = (I - Pi) u - Wt (Wt^T Wt)^-1 dWt^T e,     dx* = -(Wt^T Wt)^-1 (dWt^T e + Wt^T u).
Everything is vectorized over a leading sample axis N.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from cablepose.models.kinematics import cable_kinematics
from cablepose.models.robot import Robot
from cablepose.models.rotations import skew

__all__ = [
    "GRAVITY_MPS2",
    "cable_unit_vectors",
    "wrench_matrix",
    "wrench_geometry",
    "wrench_matrix_jacobian",
    "gravity_wrench",
    "tensions_at",
    "statics_sigmas",
    "channel_accelerations",
    "statics_motion_sigmas",
    "statics_rows_worth",
    "motion_segments",
    "reading_spikes",
    "MOTION_SCALES_S",
    "MOTION_K",
    "MOTION_STEP_S",
    "StaticsResidual",
    "statics_residual",
    "statics_rows",
    "slack_cables",
]

GRAVITY_MPS2 = np.array([0.0, 0.0, -9.81])
_E_Z = np.array([0.0, 0.0, 1.0])


def _rp(xyz_rpy):
    from cablepose.models.rotations import rotation_from_rpy

    X = np.atleast_2d(np.asarray(xyz_rpy, dtype=float))
    return rotation_from_rpy(X[:, 3:]), X[:, :3]


def cable_unit_vectors(robot: Robot, world_R_platform, world_p_platform) -> tuple[np.ndarray, np.ndarray]:
    """t_i = (b_i - a_i)/||b_i - a_i|| (N, n, 3) and the validity mask (N, n)."""
    kin = cable_kinematics(robot, world_R_platform, world_p_platform, jacobians=False)
    v = kin.exit_point_m - kin.attachment_m
    return v / np.linalg.norm(v, axis=-1, keepdims=True), kin.valid


def wrench_matrix(robot: Robot, world_R_platform, world_p_platform) -> tuple[np.ndarray, np.ndarray]:
    """W (N, 6, n): columns [t_i; (R a'_i) x t_i] (moments about the platform origin P)."""
    R = np.asarray(world_R_platform, dtype=float).reshape(-1, 3, 3)
    t, valid = cable_unit_vectors(robot, R, np.asarray(world_p_platform, dtype=float).reshape(-1, 3))
    Ra = np.einsum("nij,cj->nci", R, robot.attachments_m)
    W = np.concatenate([t, np.cross(Ra, t)], axis=-1).transpose(0, 2, 1)
    return W, valid.all(axis=1)


def gravity_wrench(robot: Robot, world_R_platform) -> np.ndarray:
    """w_g (N, 6) = [m g; (R r_G) x m g]."""
    R = np.asarray(world_R_platform, dtype=float).reshape(-1, 3, 3)
    mg = robot.mass_kg * GRAVITY_MPS2
    rG = R @ robot.center_of_mass_m
    return np.concatenate([np.broadcast_to(mg, rG.shape), np.cross(rG, mg)], axis=-1)


def tensions_at(robot: Robot, xyz_rpy) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares tensions (unweighted) at given poses and the equilibrium residual they leave."""
    R, p = _rp(xyz_rpy)
    W, _ = wrench_matrix(robot, R, p)
    wg = gravity_wrench(robot, R)
    WtW = W.transpose(0, 2, 1) @ W
    tau = np.linalg.solve(WtW, -np.einsum("nji,nj->ni", W, wg)[..., None])[..., 0]
    return tau, np.einsum("nij,nj->ni", W, tau) + wg


def statics_sigmas(robot: Robot) -> np.ndarray:
    """(6,) std of the equilibrium per unit weight: force (unitless, 3) and moment about P (m, 3).

    Force: the declared model error ``statics_force_std_n`` / (m |g|). Moment: the declared
    ``statics_moment_std_nm`` / (m |g|), combined in x and y with the centre of mass's isotropic
    std ``center_of_mass_std_m`` (an offset dc moves the weight's moment by (R dc) x (-e_z),
    whose covariance is std^2 diag(1, 1, 0) for any rotation R). The mass std does not enter:
    the mass drops out of the normalized equilibrium.
    """
    mg = robot.mass_kg * float(np.linalg.norm(GRAVITY_MPS2))
    f = robot.statics_force_std_n / mg
    mz = robot.statics_moment_std_nm / mg
    mxy = float(np.hypot(mz, robot.center_of_mass_std_m))
    return np.array([f, f, f, mxy, mxy, mz])


#: Half-widths (s) of the local quadratic fits that estimate each channel's second derivative
#: (:func:`channel_accelerations`): short for a swing's snaps, long for a driven log's slow
#: accelerations, where the short fits' noise would hide them. On a log whose step is coarser, a
#: scale's half-width is at least 2 steps.
MOTION_SCALES_S = (0.1, 0.3, 1.0)
#: A fitted second derivative counts as motion when it exceeds MOTION_K times its own noise std
#: (per scale of MOTION_SCALES_S). A row's motion bound is the largest over about 50 fits of the
#: 0.1 s scale with independent noise (8-11 channels, 5 per channel in the 1.2 s of its envelope
#: and fit), whose std is 10x the 0.3 s fits' (it goes as the half-width^-2.5): at 3 std noise
#: alone marked 36-47% of the rows of quasi-static 100 Hz logs as moving at 1.5-9 m/s^2 (40-230x
#: the declared force std), at 4 std none (6e-5 per fit). The longer scales keep 3 std: their
#: noise is too small to make a row's statics std 10x the declared one, and they carry a driven
#: log's slow accelerations.
MOTION_K = (4.0, 3.0, 3.0)
#: Points per side of one fit at most (a longer window is subsampled evenly).
_MOTION_POINTS = 12
#: The motion fits' time step (s): a channel read faster is fitted on the means of its readings
#: over bins of about this width (an integer number of its steps; 10 readings at 1 kHz), so the
#: same motion gives the same fits, the same noise and the same number of tests per second at
#: any rate from 1 / MOTION_STEP_S up (:func:`_binned`)
MOTION_STEP_S = 0.01
#: A channel's readings farther apart than this many of its median steps (and than the shortest
#: fit half-width) are a gap in it (a NaN run, a dead or rejected stretch, a logger gap): its fits
#: never reach across one (a quadratic through readings seconds apart on both sides shows nothing
#: of the motion in between), and rows inside it take no value from the readings at its edges
MOTION_GAP_STEPS = 5.0
#: A reading farther than this many of its channel's std from what its neighbours say (the median
#: of its 5 nearest readings, and the cubic through its 4 neighbours: :func:`reading_spikes`) is
#: an isolated spike, left out of the fits: a 10 cm length spike read as a 400 m/s^2 acceleration
#: took the statics rows from 3 s of rows around it. White noise gets this far from the cubic
#: (1.4 std of noise) with a probability below 1e-12.
MOTION_OUTLIER_K = 10.0
#: Half-width (s) of the motion envelope: a row's motion bound is the largest of the rows within
#: it (an oscillation's acceleration passes through zero twice a period; its rows are not static)
MOTION_ENVELOPE_S = 0.5


#: Per-sample solvers (dk, batch) leave out the statics rows of a row whose every std is more than
#: this many times the declared one (a swinging stretch): they would add at most 1/100 of the
#: declared rows' information, and cost a statics solve (:func:`statics_rows_worth`)
MOTION_SKIP_RATIO = 10.0


def statics_rows_worth(robot: Robot, sigmas) -> np.ndarray:
    """(N,) bool: the rows of ``sigmas`` (N, 6) (:func:`statics_motion_sigmas`) whose statics rows
    a per-sample solver keeps: finite, and some std within MOTION_SKIP_RATIO of the declared one."""
    sig = np.asarray(sigmas, dtype=float).reshape(-1, 6)
    with np.errstate(invalid="ignore"):
        return np.isfinite(sig).all(axis=1) & (np.min(sig / statics_sigmas(robot), axis=1) <= MOTION_SKIP_RATIO)


def _running_max(a: np.ndarray, half: int) -> np.ndarray:
    """max of a[i - half .. i + half] (clipped at the ends) for every i; O(N log half)."""
    if half <= 0 or a.size < 2:
        return a.copy()
    L = 2 * half + 1
    pad = np.concatenate([np.full(half, a[0]), a, np.full(half, a[-1])])
    m, span = pad, 1
    while 2 * span <= L:
        m = np.maximum(m[:-span], m[span:])
        span *= 2
    return np.maximum(m[: a.size], m[L - span: L - span + a.size])


def _fit_offsets(N: int, half: int, stride: int):
    """The rows of every row's fit (:func:`_local_second_derivative`): (idx (N, K) clipped to the
    log, inside (N, K)) for the offsets -half, -half + stride, ... <= half."""
    offs = np.arange(-half, half + 1, stride)
    idx = np.arange(N)[:, None] + offs[None, :]
    inside = (idx >= 0) & (idx < N)
    return np.clip(idx, 0, N - 1), inside


def _fit_scale(t: np.ndarray, half: int, stride: int) -> float:
    """The time unit of the fits (:func:`_local_second_derivative`): the median span of a row's
    window (clipped at the ends), at least 1e-9 s; 1 for a single row."""
    N = t.shape[0]
    if N <= 1:
        return 1.0
    last = -half + ((2 * half) // stride) * stride  # the largest offset
    lo = t[np.clip(np.arange(N) - half, 0, N - 1)]
    hi = t[np.clip(np.arange(N) + last, 0, N - 1)]
    return max(float(np.median(np.abs(hi - lo))), 1e-9)


def _local_second_derivative(t: np.ndarray, z: np.ndarray, half: int, stride: int):
    """(d2, s) (N,): the second derivative of z at every row from a least-squares quadratic over
    rows i - half .. i + half (every ``stride``-th; finite ones), and its std per unit reading
    noise (inf where fewer than 4 finite points or no spread). The numpy reference of the
    compiled twin (:data:`compiled_second_derivative`)."""
    N = t.shape[0]
    idx, inside = _fit_offsets(N, half, stride)
    scale = _fit_scale(t, half, stride)
    tau = (t[idx] - t[:, None]) / scale
    zz = z[idx]
    w = inside & np.isfinite(zz)
    tau = np.where(w, tau, 0.0)
    zz = np.where(w, zz - np.where(np.isfinite(z), z, 0.0)[:, None], 0.0)
    wf = w.astype(float)
    mom = [np.sum(wf * tau**k, axis=1) for k in range(5)]
    M = np.stack([np.stack(mom[0:3], -1), np.stack(mom[1:4], -1), np.stack(mom[2:5], -1)], -2)  # (N, 3, 3)
    b = np.stack([np.sum(zz * tau**k, axis=1) for k in range(3)], -1)
    ok = (w.sum(axis=1) >= 4) & (np.abs(np.linalg.det(M)) > 1e-12 * np.maximum(mom[0], 1.0) ** 3)
    Ms = np.where(ok[:, None, None], M, np.eye(3))
    Minv = np.linalg.inv(Ms)
    c = np.einsum("nij,nj->ni", Minv, b)
    d2 = np.where(ok, 2.0 * c[:, 2] / scale**2, np.nan)
    s = np.where(ok, 2.0 * np.sqrt(np.maximum(Minv[:, 2, 2], 0.0)) / scale**2, np.inf)
    return d2, s


#: ``(t (N,), z (N,), half, stride, scale) -> (d2 (N,), s (N,))``: the compiled twin of
#: :func:`_local_second_derivative` (``scale``: :func:`_fit_scale`; the same fits, summed in
#: another order and the 3 x 3 system solved by cofactors: equal to rounding), registered by
#: :mod:`cablepose.solvers.kernels` when numba is importable; None: the numpy reference
compiled_second_derivative: Callable | None = None


def _binned(t: np.ndarray, z: np.ndarray, step_s: float = MOTION_STEP_S):
    """A channel's finite readings (t, z increasing in t) as the means over time bins of b of its
    median steps dt, b = round(step_s / dt) (identity when b < 2): (tb, zb, which (M,) the bin of
    every reading). Bin k holds the readings of [t0 + (k b - 1/2) dt, t0 + ((k + 1) b - 1/2) dt);
    a gap leaves its bins empty (none is made). The motion fits read a bin's mean with the
    channel's reading std (not divided by the square root of its count: a reading's error is not
    all white, and a log's rate must not make its motion look better resolved than the same
    motion read at 1 / step_s)."""
    M = t.shape[0]
    dt = float(np.median(np.diff(t))) if M > 1 else 0.0
    b = int(round(step_s / dt)) if dt > 0 else 1  # 10 at 1 kHz, 1 (no bins) at 100 Hz and slower
    if b < 2:
        return t, z, np.arange(M)
    k = np.floor((t - t[0] + 0.5 * dt) / (b * dt)).astype(np.int64)  # edges half a step off the readings
    starts = np.flatnonzero(np.r_[True, k[1:] != k[:-1]])
    counts = np.diff(np.r_[starts, M])
    which = np.repeat(np.arange(starts.size), counts)
    return np.add.reduceat(t, starts) / counts, np.add.reduceat(z, starts) / counts, which


def _second_derivative(t: np.ndarray, z: np.ndarray, half: int, stride: int, kernel: str | None):
    if kernel not in (None, "numba", "numpy"):
        raise ValueError(f"kernel: expected 'numba', 'numpy' or None, got {kernel!r}")
    if kernel == "numba" and compiled_second_derivative is None:
        raise ValueError("kernel='numba' needs the numba package (pip install 'numba>=0.59') and the compiled "
                         "kernels (import cablepose.solvers.kernels); use kernel='numpy'")
    if kernel != "numpy" and compiled_second_derivative is not None:
        tc = np.ascontiguousarray(t, dtype=float)
        return compiled_second_derivative(tc, np.ascontiguousarray(z, dtype=float), int(half), int(stride),
                                          _fit_scale(tc, half, stride))
    return _local_second_derivative(t, z, half, stride)


def channel_accelerations(robot: Robot, t, Z, scales_s=MOTION_SCALES_S, k=MOTION_K,
                          kernel: str | None = None, cuts_s=()):
    """Each channel's significant second derivative at every row, from its neighbours' readings.

    For each channel of ``Z`` (N, m; NaN = not used), on its own finite readings (a sparse AHRS
    in a faster log: its own samples; read faster than 1 / MOTION_STEP_S: the means of its readings
    over bins of about MOTION_STEP_S, :func:`_binned`, so the fits, their noise and the number of
    tests per second do not depend on the rate), and each half-width of ``scales_s`` (at least 2
    of the channel's steps), a least-squares quadratic in time around the reading gives the
    second derivative d2 and its std s from the channel's reading std (``robot.channel_std``).
    The channel's acceleration there is the largest |d2| over the scales that exceeds k s (``k``:
    one value or one per scale; the motion the readings show), and at least the smallest s (the
    motion they cannot rule out); rows between readings take the nearer reading's (bin's) value.
    The fits never reach across a gap in the channel's readings (:data:`MOTION_GAP_STEPS`); rows
    inside one take the larger of its two edges' values (the channel shows nothing there: no less
    motion than at its edges is assumed), and isolated spikes (:func:`reading_spikes`) are left
    out of the fits (and of the bins). Angles (swivels, attitude) are unwrapped first. Returns
    (N, m), in the channel's unit / s^2 (NaN for a channel with fewer than 4 readings or bins).
    ``kernel``: ``"numba"`` fits with the compiled twin, ``"numpy"`` with the numpy reference
    (equal to rounding); None: the compiled one when registered. ``cuts_s``: times no fit reaches
    across (a jump, :func:`statics_motion_sigmas`)."""
    return _channel_accelerations(robot, t, Z, scales_s, k, kernel, cuts_s)[0]


def _channel_accelerations(robot: Robot, t, Z, scales_s, k, kernel: str | None, cuts_s=()):
    """:func:`channel_accelerations`, (N, m) bool the readings it took for spikes, and (N, m) bool
    the rows inside a gap of the channel's readings (or before its first, after its last one by
    more than half a gap)."""
    t = np.asarray(t, dtype=float)
    Z = np.asarray(Z, dtype=float)
    N, m = Z.shape
    out = np.full((N, m), np.nan)
    spikes = np.zeros((N, m), dtype=bool)
    in_gap = np.zeros((N, m), dtype=bool)
    std = robot.channel_std
    n = robot.n_cables
    for j in range(m):
        rows = np.flatnonzero(np.isfinite(Z[:, j]))
        if rows.size < 4:
            continue
        tj, z = t[rows], Z[rows, j]
        if j >= n:  # angles: unwrap
            z = np.unwrap(z)
        dt = float(np.median(np.diff(tj)))
        if not dt > 0:
            continue
        gap = max(MOTION_GAP_STEPS * dt, float(np.min(scales_s)))
        segs = motion_segments(tj, gap, cuts_s)
        keep = ~reading_spikes(z, segs, MOTION_OUTLIER_K * std[j], tj)
        if not keep.all():  # the spikes are missing readings (a lone spike is no gap)
            spikes[rows[~keep], j] = True
            rows, tj, z = rows[keep], tj[keep], z[keep]
        tb, zb, which = _binned(tj, z)  # the readings' 10 ms bin means (a faster channel), else themselves
        if tb.size < 4:
            continue
        segs = motion_segments(tb, gap, cuts_s)
        gap_edges = motion_segments(tb, gap)[1:-1]  # the stretches' edges at a gap (not at a cut)
        dtb = float(np.median(np.diff(tb)))
        best = np.zeros(tb.size)
        floor = np.full(tb.size, np.inf)
        ks = np.broadcast_to(np.asarray(k, dtype=float), (len(scales_s),))
        for h, kh in zip(scales_s, ks):
            half = max(2, int(round(h / dtb)))
            stride = max(1, half // _MOTION_POINTS)
            d2, sd = _segment_second_derivative(tb, zb, segs, half, stride, kernel, gap_edges)
            sd = sd * std[j]
            sig = np.isfinite(d2) & (np.abs(d2) > kh * sd)
            best = np.where(sig, np.maximum(best, np.abs(np.nan_to_num(d2))), best)
            floor = np.minimum(floor, sd)
        val = np.maximum(best, np.where(np.isfinite(floor), floor, np.nan))[which]
        if rows.size == N:
            out[:, j] = val
        elif rows.size > 1:  # the nearer reading's value; inside a gap, the larger of its edges'
            pos = np.clip(np.searchsorted(tj, t), 1, rows.size - 1)
            near = np.where(np.abs(t - tj[pos - 1]) <= np.abs(tj[pos] - t), pos - 1, pos)
            inside = np.abs(t - tj[near]) > 0.5 * gap
            between = inside & (t > tj[0]) & (t < tj[-1])
            out[:, j] = np.where(between, np.fmax(val[pos - 1], val[pos]), val[near])
            in_gap[:, j] = inside
    return out, spikes, in_gap


def motion_segments(t, gap_s: float, cuts_s=()) -> np.ndarray:
    """(K + 1,) the bounds of the stretches of one channel's reading times ``t`` (increasing)
    between spacings longer than ``gap_s`` and at the times ``cuts_s`` (a stretch starts at the
    first reading at or after each): stretch k is ``t[b[k]:b[k + 1]]``."""
    t = np.asarray(t, dtype=float)
    inner = np.flatnonzero(np.diff(t) > gap_s) + 1
    if len(cuts_s):
        inner = np.union1d(inner, np.searchsorted(t, np.asarray(cuts_s, dtype=float)))
        inner = inner[(inner > 0) & (inner < t.size)]
    return np.concatenate([[0], inner, [t.size]]).astype(int)


def reading_spikes(z, bounds, limit, t=None) -> np.ndarray:
    """(K,) bool: the isolated spikes among one channel's finite readings ``z`` (at times ``t``,
    default evenly spaced), stretch by stretch (``bounds``, :func:`motion_segments`): a reading
    farther than ``limit`` both from the median of itself and its 2 neighbours each side (a step,
    a ramp, a second spike next to it move that median with the readings) and from the cubic
    through those 4 neighbours at its time (a smooth turn: a 35 deg, 1 Hz swing sampled at 20 Hz
    moves the median by 3.4 deg, the cubic by 0.1 deg). A stretch's 2 readings at either end
    (no neighbours on one side) are not judged."""
    z = np.asarray(z, dtype=float)
    t = np.arange(z.size, dtype=float) if t is None else np.asarray(t, dtype=float)
    out = np.zeros(z.size, dtype=bool)
    for a, b in zip(bounds[:-1], bounds[1:]):
        if b - a < 5:
            continue
        zz, tt = z[a:b], t[a:b]
        med = np.median(np.lib.stride_tricks.sliding_window_view(zz, 5), axis=1)  # rows 2 .. K - 3
        i = np.arange(2, b - a - 2)
        far = np.abs(zz[i] - med) > limit
        if not far.any():
            continue
        i = i[far]
        nb = np.stack([i - 2, i - 1, i + 1, i + 2])  # (4, K'): the neighbours
        fit = np.zeros(i.size)
        for k in range(4):  # Lagrange's cubic through the 4 neighbours, at t_i
            wk = np.ones(i.size)
            for q in range(4):
                if q != k:
                    wk *= (tt[i] - tt[nb[q]]) / (tt[nb[k]] - tt[nb[q]])
            fit += wk * zz[nb[k]]
        out[a + i[np.abs(zz[i] - fit) > limit]] = True
    return out


def _segment_second_derivative(t, z, bounds, half: int, stride: int, kernel: str | None, full_at=()):
    """:func:`_second_derivative` on each stretch of ``bounds`` (:func:`motion_segments`) alone:
    no fit reaches across a gap (NaN d2 and inf std on a stretch of fewer than 4 readings).
    Next to a stretch edge in ``full_at`` (a gap in the channel's readings, not the log's ends
    nor a cut) the rows whose window the edge truncates take the fit of the nearest row with a
    whole window inside the stretch (the same quadratic over a window of the same length moved
    off the edge; its second derivative is one coefficient, its std that of the whole window):
    a truncated window's fewer readings raised its std, so rows next to a short NaN run got
    another statics std than on the log without the run (fault matrix nan_runs dk: 177 rows
    the run did not touch)."""
    if bounds.size == 2:
        return _second_derivative(t, z, half, stride, kernel)
    d2 = np.full(t.size, np.nan)
    s = np.full(t.size, np.inf)
    last = -half + ((2 * half) // stride) * stride  # the window's largest offset
    full = set(int(e) for e in full_at)
    for a, b in zip(bounds[:-1], bounds[1:]):
        if b - a >= 4:
            d2[a:b], s[a:b] = _second_derivative(t[a:b], z[a:b], half, stride, kernel)
            first_full, last_full = a + half, b - 1 - last
            if first_full <= last_full:
                if a in full:
                    d2[a:first_full], s[a:first_full] = d2[first_full], s[first_full]
                if b in full:
                    d2[last_full + 1:b], s[last_full + 1:b] = d2[last_full], s[last_full]
    return d2, s


def statics_motion_sigmas(robot: Robot, t, Z, scales_s=MOTION_SCALES_S, k=MOTION_K,
                          kernel: str | None = None, cuts_s=()) -> np.ndarray:
    """(N, 6) std per unit weight of the statics rows at every row of a log (issue 21): the
    declared model error (:func:`statics_sigmas`) plus the platform's inertial wrench that a
    static equilibrium leaves out, from the motion the row's neighbours show
    (:func:`channel_accelerations` of the used channels of ``Z``).

    Newton-Euler (SPEC section 6) adds m a_G to the force and r_G x m a_G + I alpha (about P) to
    the moment; per unit weight a force std |a| / |g| and a moment std (|r_G| |a| + I_max / m
    |alpha|) / |g|. The linear acceleration |a| is bounded by the channels' second derivatives:
    a length's is the acceleration along its cable, a swivel angle's times the cable length the
    sideways acceleration of its attachment point, and the attitude's angular acceleration times
    the cable length (a swing on locked cables, which their lengths do not show); the angular
    acceleration |alpha| by the attitude angles' (rad/s^2), or without attitude channels by |a|
    over the smallest attachment radius. Each term enters in quadrature with the declared level (its largest channel: a bound,
    not an estimate), after the envelope: the largest bound within +-``MOTION_ENVELOPE_S`` (a
    swing's acceleration passes through zero twice a period; those rows are not static). Rows
    with no usable channel (fewer than 4 finite readings in every window, or inside a gap of every
    channel's readings: a logger gap, where nothing shows the motion) get an infinite std (no
    statics there). ``kernel``: as :func:`channel_accelerations`. ``cuts_s``: times (s) where
    the platform jumped (e.g. ``PsdEstimate.jumps_s``' second times): no fit reaches across one,
    as across a gap (the log cut in two there)."""
    Z = np.asarray(Z, dtype=float)
    N = Z.shape[0]
    n = robot.n_cables
    base = statics_sigmas(robot)
    acc, spikes, in_gap = _channel_accelerations(robot, t, Z, scales_s, k, kernel, cuts_s)
    g = float(np.linalg.norm(GRAVITY_MPS2))
    with np.errstate(invalid="ignore"):
        lengths = acc[:, :n]
        # a swivel's lever: the cable length (its reading, else the median of the lengths read;
        # a spike is no reading)
        L = np.where(spikes[:, :n], np.nan, Z[:, :n])
        Lmed = np.nanmedian(np.where(np.isfinite(L), L, np.nan)) if np.isfinite(L).any() else 1.0
        lever = np.where(np.isfinite(L), L, Lmed if np.isfinite(Lmed) else 1.0)
        swivels = acc[:, n:2 * n] * lever
        lin_ch = np.concatenate([lengths, swivels], axis=1)
        has_lin = np.isfinite(lin_ch).any(axis=1)
        a_lin = np.where(has_lin, np.nanmax(np.where(np.isfinite(lin_ch), lin_ch, -np.inf), axis=1), np.nan)
        att = acc[:, 2 * n:]
        has_att = np.isfinite(att).any(axis=1)
        alpha = np.where(has_att, np.nanmax(np.where(np.isfinite(att), att, -np.inf), axis=1), np.nan)
    r_att = float(np.min(np.linalg.norm(robot.attachments_m, axis=1)))
    alpha = np.where(has_att, alpha, np.where(has_lin, a_lin / max(r_att, 1e-3), np.nan))
    # a hanging platform swings on its cables: a tilt acceleration alpha moves it by about alpha
    # times the cable length, which locked cables' lengths do not show (sets without swivels)
    Lc = float(Lmed) if np.isfinite(Lmed) else float(np.max(np.linalg.norm(robot.attachments_m, axis=1)))
    a_lin = np.fmax(np.where(has_lin, a_lin, np.nan), np.where(has_att, alpha * Lc, np.nan))
    a_lin = np.where(np.isfinite(a_lin), a_lin, 0.0)
    # the envelope over +-MOTION_ENVELOPE_S
    t = np.asarray(t, dtype=float)
    dt = float(np.median(np.diff(t))) if t.size > 1 else 0.0
    half = int(round(MOTION_ENVELOPE_S / dt)) if dt > 0 else 0
    a_lin = _running_max(a_lin, half)
    alpha = np.where(np.isfinite(alpha), _running_max(np.nan_to_num(alpha), half), alpha)
    # a row inside a gap of every channel it has a value of (a logger gap): nothing shows the motion
    usable = (has_lin | has_att) & (np.isfinite(acc) & ~in_gap).any(axis=1)
    rG = float(np.linalg.norm(robot.center_of_mass_m))
    i_over_m = float(np.max(np.linalg.eigvalsh(robot.inertia_kg_m2))) / robot.mass_kg
    f_in = a_lin / g
    m_in = (rG * a_lin + i_over_m * np.nan_to_num(alpha)) / g
    out = np.empty((N, 6))
    out[:, :3] = np.hypot(base[:3], f_in[:, None])
    out[:, 3:] = np.hypot(base[3:], m_in[:, None])
    out[~usable] = np.inf
    return out


@dataclass(frozen=True, eq=False)
class StaticsResidual:
    """The statics residual of N poses: ``residual`` (N, 6 + n) unit-noise rows (6 projected
    equilibrium rows, then one negative-tension penalty per cable), ``jacobian`` (N, 6 + n, 6)
    w.r.t. [omega, v] (None unless asked), ``tensions_n`` (N, n) the weighted least-squares
    tensions, ``valid`` (N,) the cable model is valid and Wt^T Wt is invertible."""

    residual: np.ndarray
    jacobian: np.ndarray | None
    tensions_n: np.ndarray
    valid: np.ndarray
    #: (N, 6 + n, 3) w.r.t. the centre of mass r_G in the platform frame (``com_jacobian=True``)
    com_jacobian: np.ndarray | None = None



def wrench_geometry(kin, world_p_platform: np.ndarray):
    """The cable wrench matrix at a pose (SPEC sec. 6, eq. of the static equilibrium W tau + w_g = 0):
    ``(t, L, Ra, W)`` with the unit vectors t (N, n, 3) from the attachment to the exit point, the
    straight-line lengths L (N, n), the attachments relative to the platform origin Ra = R a'_i
    (N, n, 3) and W (N, 6, n) = [t_i; Ra_i x t_i] per cable. ``kin``: :func:`cable_kinematics`."""
    v = kin.exit_point_m - kin.attachment_m  # (N, n, 3)
    L = np.linalg.norm(v, axis=-1)
    t = v / L[..., None]
    Ra = kin.attachment_m - np.asarray(world_p_platform, dtype=float)[:, None, :]  # R a'_i
    W = np.concatenate([t, np.cross(Ra, t)], axis=-1).transpose(0, 2, 1)  # (N, 6, n)
    return t, L, Ra, W


def wrench_matrix_jacobian(kin, t: np.ndarray, L: np.ndarray, Ra: np.ndarray) -> np.ndarray:
    """d W / d(pose tangent) of :func:`wrench_geometry` (``kin`` with ``point_jacobians``): (N, n, 6, 6),
    indexed cable, wrench row, tangent (rotation first, as ``Pose3.retract``)."""
    dv = kin.d_exit_point - kin.d_attachment  # (N, n, 3, 6)
    dt = (dv - t[..., None] * np.einsum("nci,ncik->nck", t, dv)[:, :, None, :]) / L[..., None, None]
    dRa = kin.d_attachment.copy()
    dRa[..., 3:] = 0.0  # d(R a')/dv = 0
    dm = np.cross(dRa, t[..., None], axis=2) + np.cross(Ra[..., None], dt, axis=2)  # (N, n, 3, 6)
    return np.concatenate([dt, dm], axis=2)

def statics_residual(robot: Robot, world_R_platform, world_p_platform, jacobians: bool = True,
                     tension_floor_n: float = 0.0, penalty_std_n: float | None = None,
                     sigmas=None, com_jacobian: bool = False) -> StaticsResidual:
    """Equilibrium residual e = (I - Pi) S w_hat and negative-tension penalty at N poses (module
    docstring; SPEC section 6). ``penalty_std_n``: the tension deficit counted as one std
    (default the force std: the robot's ``statics_force_std_n``, or ``sigmas``' force entry
    times m |g|). ``sigmas``: (6,) or (N, 6) std per unit weight of the 6 equilibrium rows
    (default :func:`statics_sigmas`; e.g. :func:`statics_motion_sigmas`' per-row values).
    ``com_jacobian``: also d residual / d r_G (platform frame; r_G enters only the moment of the
    gravity wrench, ds_w / d r_G = S [0; R_j x (-e_z)]: the equilibrium rows (I - Pi) ds_w, an
    active penalty row (m |g| / s_pen) (G^-1 Wt^T ds_w)_a). Invalid poses carry NaN rows."""
    R = np.asarray(world_R_platform, dtype=float).reshape(-1, 3, 3)
    p = np.asarray(world_p_platform, dtype=float).reshape(-1, 3)
    N, n = R.shape[0], robot.n_cables
    if n >= 6:
        raise ValueError(f"statics: a robot with {n} >= 6 cables balances any wrench; the statics rows add no "
                         "equation (they are for underactuated robots)")
    mg = robot.mass_kg * float(np.linalg.norm(GRAVITY_MPS2))
    if sigmas is None:
        S = np.broadcast_to(1.0 / statics_sigmas(robot), (N, 6))
        s_pen = np.full(N, robot.statics_force_std_n if penalty_std_n is None else float(penalty_std_n))
    else:
        sig = np.broadcast_to(np.asarray(sigmas, dtype=float), (N, 6))
        S = 1.0 / sig
        s_pen = sig[:, 0] * mg if penalty_std_n is None else np.full(N, float(penalty_std_n))
    kin = cable_kinematics(robot, R, p, jacobians=False, point_jacobians=jacobians)
    with np.errstate(invalid="ignore", divide="ignore"):
        t, L, Ra, W = wrench_geometry(kin, p)
        rG = R @ robot.center_of_mass_m  # (N, 3)
        w_hat = np.concatenate([np.broadcast_to(-_E_Z, rG.shape), np.cross(rG, -_E_Z)], axis=-1)
        Wt = S[:, :, None] * W
        sw = S * w_hat
        G = Wt.transpose(0, 2, 1) @ Wt  # (N, n, n)
        ok = kin.valid.all(axis=1) & np.isfinite(G).all(axis=(1, 2))
        ok[ok] &= np.linalg.cond(G[ok]) < 1e12
        Gs = np.where(ok[:, None, None], G, np.eye(n))
        x = -np.linalg.solve(Gs, np.einsum("nrj,nr->nj", Wt, sw)[..., None])[..., 0]
        e = sw + np.einsum("nrj,nj->nr", Wt, x)
        tau = mg * x
        deficit = tension_floor_n - tau
        active = deficit > 0
        res = np.concatenate([e, np.where(active, deficit / s_pen[:, None], 0.0)], axis=1)
        res[~ok] = np.nan
        tau[~ok] = np.nan
        Jc = None
        if com_jacobian:
            dswc = np.zeros((N, 6, 3))
            dswc[:, 3:] = S[:, 3:, None] * np.cross(R, -_E_Z[None, :, None], axis=1)  # column j: R e_j x (-e_z)
            y = np.linalg.solve(Gs, np.einsum("nrj,nrk->njk", Wt, dswc))  # (N, n, 3)
            Jc = np.concatenate([dswc - np.einsum("nrj,njk->nrk", Wt, y),
                                 np.where(active[..., None], (mg / s_pen)[:, None, None] * y, 0.0)], axis=1)
            Jc[~ok] = np.nan
        if not jacobians:
            return StaticsResidual(res, None, tau, ok, Jc)
        dW = wrench_matrix_jacobian(kin, t, L, Ra).transpose(0, 2, 1, 3)  # (N, 6, n, 6)
        dWt = S[:, :, None, None] * dW
        drG = np.zeros((N, 3, 6))
        drG[..., :3] = -R @ skew(robot.center_of_mass_m)  # d(R r_G)/domega = -R [r_G]x
        dsw = np.zeros((N, 6, 6))
        dsw[:, 3:] = S[:, 3:, None] * np.cross(drG, -_E_Z[None, :, None], axis=1)
        u = dsw + np.einsum("nrjk,nj->nrk", dWt, x)  # (N, 6, 6)
        Wtu = np.einsum("nrj,nrk->njk", Wt, u)  # (N, n, 6)
        dWte = np.einsum("nrjk,nr->njk", dWt, e)  # (N, n, 6)
        Ginv_Wtu = np.linalg.solve(Gs, Wtu)
        Ginv_dWte = np.linalg.solve(Gs, dWte)
        de = u - np.einsum("nrj,njk->nrk", Wt, Ginv_Wtu + Ginv_dWte)
        dx = -(Ginv_dWte + Ginv_Wtu)
        Jp = np.where(active[..., None], -(mg / s_pen)[:, None, None] * dx, 0.0)
        J = np.concatenate([de, Jp], axis=1)
        J[~ok] = np.nan
    return StaticsResidual(res, J, tau, ok, Jc)


def statics_rows(robot: Robot) -> int:
    """Rows of :func:`statics_residual`: 6 equilibrium rows and one penalty row per cable."""
    return 6 + robot.n_cables


def slack_cables(robot: Robot, tensions_n, threshold_n: float | None = None) -> np.ndarray:
    """(N, n) bool: cables whose measured tension is below ``threshold_n`` (default the robot
    file's ``slack_tension_n``): a slack cable is not a straight line, so its length and swivel
    readings are not the model's (issue 21). NaN tensions (not measured) are not slack."""
    T = np.atleast_2d(np.asarray(tensions_n, dtype=float))
    if T.shape[1] != robot.n_cables:
        raise ValueError(f"tensions: expected {robot.n_cables} columns (one per cable), got shape {T.shape}")
    thr = robot.slack_tension_n if threshold_n is None else float(threshold_n)
    with np.errstate(invalid="ignore"):
        return T < thr
