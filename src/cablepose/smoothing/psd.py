"""The WNOA prior's noise level from the log itself (type-II maximum likelihood).

The white-noise-on-acceleration (constant-velocity Gaussian-process) prior of the smoothers,
GTSAM's ``WnoaMotionFactorPose3``, has a power spectral density q per twist axis: rotation in
rad^2/s^3, translation in m^2/s^3 (Barfoot, Tong, Sarkka, RSS 2014, eqs. 10-12 and 29; Anderson,
Barfoot, IROS 2015). This module chooses q by maximizing the marginal likelihood (the evidence)
of a linear per-axis WNOA model over the per-sample DK outputs:

    state per axis  x_k = [p_k, v_k],   x_k+1 = F_k x_k + w_k,   F_k = [[1, dt], [0, 1]],
    w_k ~ N(0, q Q_k),  Q_k = [[dt^3/3, dt^2/2], [dt^2/2, dt]],   y_k = p_k + e_k,  e_k ~ N(0, r_k)

with r_k from the DK covariances (that is: from the robot file's sensor sigmas) and a diffuse
start (the likelihood does not depend on the unknown first position and velocity).

**Frames.** GTSAM's factor puts white noise on the *body* twist [omega, v]. The model here is
linear in world coordinates: the three world position coordinates, and the rotation as
world-frame rotation vectors Log(R_k R_j^T) from an anchor row j, re-anchored
whenever the rotation gets 1 rad from it (an integral of the world angular velocity; the
running sum of the increments Log(R_k R_k-1^T) would add up the second-order terms of the
measurement noise like motion). With one isotropic q per group (rotation, translation), which
is the default, the frame does not matter for the noise: a rotated isotropic white noise is the same white noise.
World angular acceleration is exactly R times body angular acceleration; the world linear
acceleration also contains R (omega x v), a deterministic coupling this linear model neglects.
Per-axis values (``per_axis=True``) are world-frame diagnostics; feeding them to the body-frame
factor is an approximation.

**Evaluation.** The log-likelihood of each trial q is computed exactly from the band Cholesky
factor of the posterior information matrix (block tridiagonal, bandwidth 3; LAPACK ``dpbtrf``),
which gives the same number as one Kalman filter pass (tested) but runs all six axes, all
segments and all trial values of a pass in one compiled call. NaN rows add no measurement
(the chain continues through them), irregular time steps enter through dt_k.

**What the DK outputs must be.** The model takes the rows' errors as independent with the DK
covariance: :func:`converged_dk` solves them to convergence first (an early-stopped DK keeps
the previous row's error, which the evidence reads as motion); rows beyond their covariance
(spikes, stiction) are down-weighted by Student-t reweighting (``robust``); q below
``RHO_MIN`` 12 r / dt^3 is not evaluated (the information pass loses the readings to rounding
there, and the exact evidence is flat): such a q is reported at that floor, flagged at_bound.

**Motion that changes character.** ``segments="auto"`` (the default, chosen by the
measurements in ``experiments/bench_window.py``) cuts the log into windows of
``window_s``, tabulates every window's evidence on a grid of q, and picks change points by an
exact dynamic programme with a BIC penalty per segment; each segment's q is then refined by
golden-section search. ``segments="single"`` returns one q per group for the whole log.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import lapack

from cablepose.models.lie import so3_log
from cablepose.models.rotations import rotation_from_rpy

__all__ = ["PsdEstimate", "PsdSegment", "converged_dk", "estimate_wnoa_psd", "wnoa_loglik", "wnoa_linear_smooth",
           "world_coordinates", "peak_speeds", "loosen_long_gaps", "MIN_GAP_S"]

ISOTROPIC = ((0, 1, 2), (3, 4, 5))  # twist order [omega, v]: rotation group, translation group
PER_AXIS = tuple((a,) for a in range(6))
SEGMENT_MODES = ("auto", "single")
_LOG_2PI = float(np.log(2.0 * np.pi))
_GOLDEN = 0.5 * (np.sqrt(5.0) - 1.0)
_RESTART = 1e8  # process-noise inflation of a link across a long gap
JUMP_CHI2 = 2e2  # a step statistic (_step_chi2) beyond this at the log's own q is a jump
RHO_MIN = 1e-10  # smallest q dt^3 / (12 r) evaluated (the numerical floor of q, see _Windows)


@dataclass(frozen=True)
class PsdSegment:
    t_start_s: float
    t_end_s: float
    q: np.ndarray  # (6,) per twist axis [omega, v]
    samples: int
    at_bound: bool  # the maximum lies at a search bound: the data cannot tell a smaller/larger q


@dataclass(frozen=True, eq=False)
class PsdEstimate:
    """ML choice of the WNOA power spectral density. ``q`` is the whole-log value (6,) in twist
    order [omega (rad^2/s^3), v (m^2/s^3)]; ``segments`` are the per-segment values (one segment
    when the motion does not change character)."""

    q: np.ndarray
    log_likelihood: float  # of the whole log at ``q`` (one segment)
    segments: tuple[PsdSegment, ...]
    segmented_log_likelihood: float  # of the segmented model (equals log_likelihood with one segment)
    samples_used: int
    mode: str
    groups: tuple[tuple[int, ...], ...] = field(default=ISOTROPIC)
    bounds: tuple[float, float] = (1e-10, 1e4)
    #: (t before, t after) (s) of each jump left out of the estimate (``jump_chi2``): the rows
    #: on either side of the transition whose step the motion cannot explain
    jumps_s: tuple[tuple[float, float], ...] = ()

    @property
    def q_rot(self) -> float:
        return float(self.q[:3].mean())

    @property
    def q_trans(self) -> float:
        return float(self.q[3:].mean())

    def q_at(self, t_s) -> np.ndarray:
        """q (len(t), 6) of the segment containing each time (the first/last segment outside)."""
        t = np.asarray(t_s, dtype=float)
        starts = np.array([s.t_start_s for s in self.segments])
        idx = np.clip(np.searchsorted(starts, t, side="right") - 1, 0, len(self.segments) - 1)
        return np.stack([s.q for s in self.segments])[idx]

    def q_intervals(self, t_s) -> np.ndarray:
        """q (N-1, 6) for the motion factor between samples k and k+1 (the segment of sample k);
        across a jump (``jumps_s``) the search's upper bound: the motion on the two sides is
        not tied together (as in the log cut in two at the jump)."""
        t = np.asarray(t_s, dtype=float)
        q = self.q_at(t[:-1])
        for t0, t1 in self.jumps_s:
            q[(t[:-1] >= t0) & (t[1:] <= t1)] = self.bounds[1]
        return q

    def describe(self) -> str:
        def fmt(q):
            return f"q_rot {q[:3].mean():.3g} rad^2/s^3, q_trans {q[3:].mean():.3g} m^2/s^3"

        head = (f"WNOA prior PSD by maximum likelihood over {self.samples_used} DK samples ({self.mode}): "
                f"whole log {fmt(self.q)}")
        if self.jumps_s:
            head += (f"; {len(self.jumps_s)} jump(s) left out and not smoothed across (t "
                     + ", ".join(f"{b:.2f}" for _, b in self.jumps_s) + " s)")
        if len(self.segments) == 1:
            flag = " (at a search bound)" if self.segments[0].at_bound else ""
            return head + flag
        lines = [head, f"  {len(self.segments)} segments (log-likelihood gain "
                       f"{self.segmented_log_likelihood - self.log_likelihood:.1f}):"]
        for s in self.segments:
            flag = " (at a search bound)" if s.at_bound else ""
            lines.append(f"  t {s.t_start_s:9.2f} .. {s.t_end_s:9.2f} s ({s.samples:6d} samples): {fmt(s.q)}{flag}")
        return "\n".join(lines)


# --- the DK outputs the estimate needs: independent rows ---------------------------------------
#: ``converged_dk(incomplete_scale=)`` as the smoother calls it, and the share of the rows a
#: channel must be read on to count as one the log reads
INCOMPLETE_COV_SCALE = 100.0
USUAL_CHANNEL_SHARE = 0.8


def converged_dk(robot, measurements, xyz_rpy, termination=None, incomplete_scale: float = 1.0):
    """DK outputs (N, 6) and covariances (N, 6, 6) fit for :func:`estimate_wnoa_psd`: every row
    with a finite pose in ``xyz_rpy`` solved again from it to convergence (paper setting ``A``,
    T_r = 1e-8, unless ``termination`` is given; batch DK, no fault gate); the other rows NaN.

    Why: the linear model takes the DK errors as independent from row to row with the DK
    covariance. A DK that stops early (setting B, the 3-sigma residual stop) from the previous
    row's solution keeps most of that row's error: on slow motion its errors are correlated
    over tens of rows (lag-10 autocorrelation ~0.5 on the eq. 18 path at 100 Hz, ~0 once
    converged), and the evidence explains that slow wander as motion, choosing q 10^4-10^5 times
    too large. Started from the early-stopped solutions, convergence costs ~2 Gauss-Newton
    iterations per row (sensors sli; ~6 with sl).

    ``incomplete_scale``: the covariance of a row without a reading of a channel that at least
    :data:`USUAL_CHANNEL_SHARE` of the rows read (a NaN run, a dead or stuck stretch fault
    detection rejected) is multiplied by it: such a row's DK error is that of fewer channels,
    whose correlated errors (stiction, bias) the covariance from the sensor sigmas does not hold,
    and the evidence read them as motion (fault matrix: a 25 s dead or stuck l1 raised its
    segment's q_trans 2.0e-9 -> 8.0e-9 / 5.3e-9 and the smoother's untouched rows to 1.064 /
    1.041x the clean run's; with the clean run's q 0.997 / 0.996x). Left out instead (NaN), the
    chains restarted at every such stretch: 1.11x, and 1.45x on the slipped-cable log. A sparse
    channel (a 10 Hz AHRS in a faster log) or one rejected on half the log is not one of them."""
    from cablepose.solvers.batch import solve_batch
    from cablepose.solvers.termination import paper_setting

    X = np.asarray(xyz_rpy, dtype=float)
    Z = np.asarray(measurements, dtype=float)
    if X.ndim != 2 or X.shape[1] != 6 or Z.shape[0] != X.shape[0]:
        raise ValueError(f"xyz_rpy: expected ({Z.shape[0]}, 6) poses for the measurement rows, got {X.shape}")
    out = np.full(X.shape, np.nan)
    cov = np.full((X.shape[0], 6, 6), np.nan)
    rows = np.flatnonzero(np.isfinite(X).all(axis=1))
    if rows.size:
        term = termination if termination is not None else paper_setting("A", robot)
        sub = solve_batch(robot, Z[rows], term, X[rows], covariance=True, faults=None)
        ok = np.asarray(sub.ok, dtype=bool)
        out[rows[ok]] = np.asarray(sub.xyz_rpy)[ok]
        cov[rows[ok]] = np.asarray(sub.covariance)[ok]
    if incomplete_scale != 1.0 and Z.ndim == 2 and Z.shape[0]:
        fin = np.isfinite(Z)
        short = ~fin[:, fin.mean(axis=0) >= USUAL_CHANNEL_SHARE].all(axis=1)
        cov[short] *= incomplete_scale
    return out, cov


# --- measurements in world coordinates ---------------------------------------------------------
ANCHOR_ANGLE_RAD = 1.0  # a rotation coordinate is re-anchored when it gets this far from its anchor (rad)


def _anchored_rotation_vectors(R: np.ndarray, max_angle_rad: float = ANCHOR_ANGLE_RAD) -> np.ndarray:
    """Unrolled world rotation coordinates (N, 3) of rotations R (N, 3, 3): phi_k = Phi_j +
    Log(R_k R_j^T) with R_j the current anchor row; a row more than ``max_angle_rad`` from the
    anchor becomes the next anchor (Phi_next = its phi), so fast or long rotations unroll.

    Why not the running sum of the increments Log(R_k R_k-1^T): each increment carries the
    noise of two rows, and the sum of their second-order (BCH) terms walks like motion. With
    degree-level DK noise (sensors sl) that walk alone made the evidence choose q_rot ~1e-2
    rad^2/s^3 on a path whose best q is ~1e-9; anchored, the noise of the anchor row enters only
    at the (rare) re-anchorings."""
    n = R.shape[0]
    phi = np.empty((n, 3))
    a, Phi = 0, np.zeros(3)
    while a < n:
        start, block, nxt = a, 64, None
        while start < n:  # the rows in the chart of anchor a, in growing blocks
            e = min(n, start + block)
            v = so3_log(R[start:e] @ R[a].T)
            far = np.flatnonzero(np.linalg.norm(v, axis=1) > max_angle_rad)
            if far.size:
                j = int(far[0])
                phi[start:start + j] = Phi + v[:j]
                nxt = start + j
                break
            phi[start:e] = Phi + v
            start, block = e, min(2 * block, 4096)
        if nxt is None:
            break
        # the next anchor's coordinate: one increment from the row before it
        Phi = phi[nxt - 1] + so3_log((R[nxt] @ R[nxt - 1].T)[None])[0]
        a = nxt
    return phi


def world_coordinates(xyz_rpy, covariance=None, measurement_std=None):
    """Per-axis measurements for the linear model: y (N, 6) = [phi (rad), p (m)] and their
    variances r (N, 6); NaN where a row cannot be used.

    phi is the running sum of world-frame rotation increments between usable rows; the
    variances are the diagonals of R Sigma R^T of the DK covariance blocks (tangent [omega, v],
    body frame) or, without covariances, ``measurement_std`` (6,) [rad x3, m x3] squared."""
    X = np.asarray(xyz_rpy, dtype=float)
    if X.ndim != 2 or X.shape[1] != 6:
        raise ValueError(f"xyz_rpy: expected (N, 6) [x, y, z, roll, pitch, yaw], got {X.shape}")
    N = X.shape[0]
    ok = np.isfinite(X).all(axis=1)
    R = np.full((N, 3, 3), np.nan)
    R[ok] = rotation_from_rpy(X[ok, 3:])
    r = np.full((N, 6), np.nan)
    if covariance is not None:
        C = np.asarray(covariance, dtype=float)
        if C.shape != (N, 6, 6):
            raise ValueError(f"covariance: expected ({N}, 6, 6) in tangent order [omega, v], got {C.shape}")
        ok &= np.isfinite(C).all(axis=(1, 2))
        Ro = R[ok]
        r[ok, :3] = ((Ro @ C[ok, :3, :3]) * Ro).sum(axis=2)  # diag(R Sigma R^T)
        r[ok, 3:] = ((Ro @ C[ok, 3:, 3:]) * Ro).sum(axis=2)
        ok &= (r > 0).all(axis=1) & np.isfinite(r).all(axis=1)
    elif measurement_std is not None:
        s = np.asarray(measurement_std, dtype=float)
        if s.shape != (6,) or not (np.isfinite(s).all() and (s > 0).all()):
            raise ValueError(f"measurement_std: expected 6 positive stds [rad x3, m x3], got {s}")
        r[:] = s * s
    else:
        raise ValueError("estimate_wnoa_psd: give the DK covariances (N, 6, 6) or measurement_std (6,)")
    y = np.full((N, 6), np.nan)
    idx = np.flatnonzero(ok)
    if idx.size:
        y[idx, :3] = _anchored_rotation_vectors(R[idx])
        y[idx, 3:] = X[idx, :3]
    r[~ok] = np.nan
    return y, r


# --- the exact evidence of the linear model, by band Cholesky ----------------------------------
def _prepare_time(t_s) -> tuple[np.ndarray, np.ndarray]:
    t = np.asarray(t_s, dtype=float)
    if t.ndim != 1:
        raise ValueError(f"t_s: expected a 1-D array of times in s, got shape {t.shape}")
    keep = np.isfinite(t)
    # rows not after the last kept time (duplicates, out of order) are left out of the estimate
    if keep.any():
        run_max = np.maximum.accumulate(np.where(keep, t, -np.inf))
        prev = np.concatenate([[-np.inf], run_max[:-1]])
        keep &= t > prev
    return t, keep


class _Chains:
    """C independent chains (axes) of the same N sample times, cut into blocks (segments).

    ``block`` (N,) int: the block id of each sample; a transition links k and k+1 only inside a
    block. The band matrix is (2 C N) x (2 C N), states [p, tau v] per sample (tau = median dt
    balances the scales), chain-major."""

    def __init__(self, dt: np.ndarray, y: np.ndarray, r: np.ndarray, block: np.ndarray):
        self.C, self.N = y.shape
        self.dt = dt  # (N-1,)
        self.tau = float(np.median(dt)) if dt.size else 1.0
        self.block = block
        self.link = block[1:] == block[:-1]  # (N-1,)
        valid = np.isfinite(y) & np.isfinite(r)
        self.valid = valid
        yc = np.where(valid, y, 0.0)
        # subtracting a constant per chain leaves the diffuse likelihood unchanged (better numerics)
        cnt = np.maximum(valid.sum(axis=1, keepdims=True), 1)
        self.offset = yc.sum(axis=1, keepdims=True) / cnt
        self.y = np.where(valid, yc - self.offset, 0.0)
        self.w = np.where(valid, 1.0 / np.where(valid, r, 1.0), 0.0)
        self.nblocks = int(block.max()) + 1 if block.size else 0
        # constant parts of -2 log L per (chain, block)
        logr = np.where(valid, np.log(np.where(valid, r, 1.0)), 0.0)
        self.m = np.stack([np.bincount(block, valid[c], self.nblocks) for c in range(self.C)])
        self.const = np.stack([np.bincount(block, logr[c], self.nblocks) for c in range(self.C)]) + self.m * _LOG_2PI
        lg = np.where(self.link, np.log(np.where(self.link, dt, 1.0) ** 4 / 12.0), 0.0)
        self.const += np.bincount(block[:-1], lg, self.nblocks)[None, :] if self.N > 1 else 0.0
        self.nsamp = np.bincount(block, minlength=self.nblocks)

    def neg2_loglik(self, q_block: np.ndarray, want_mean: bool = False):
        """-2 log-likelihood (C, nblocks) for q (C, nblocks); inf where the factorization fails."""
        qs = q_block[:, self.block[:-1]] if self.N > 1 else np.ones((self.C, 0))
        return self.neg2_loglik_steps(qs, want_mean)

    def neg2_loglik_steps(self, qs: np.ndarray, want_mean: bool = False):
        """As :meth:`neg2_loglik` with q (C, N-1) per transition."""
        C, N, tau = self.C, self.N, self.tau
        link = self.link[None, :]
        dt = self.dt[None, :]
        iq = np.where(link, 1.0 / qs, 0.0)
        a = 12.0 / dt**3 * iq
        b = 6.0 / dt**2 * iq / tau
        c = 4.0 / dt * iq / tau**2
        e = 2.0 / dt * iq / tau**2
        ab = np.zeros((4, C, N, 2))
        ab[0, :, :, 0] = self.w
        ab[0, :, :-1, 0] += a
        ab[0, :, 1:, 0] += a
        ab[0, :, :-1, 1] += c
        ab[0, :, 1:, 1] += c
        ab[1, :, :-1, 0] += b  # (v_k, p_k) of F^T Qi F
        ab[1, :, 1:, 0] -= b  # (v_k+1, p_k+1) of Qi
        ab[1, :, :-1, 1] = -b  # (p_k+1, v_k)
        ab[2, :, :-1, 0] = -a  # (p_k+1, p_k)
        ab[2, :, :-1, 1] = e  # (v_k+1, v_k)
        ab[3, :, :-1, 0] = b  # (v_k+1, p_k)
        L, info = lapack.dpbtrf(ab.reshape(4, 2 * C * N), lower=1)
        if info != 0:
            return np.full((C, self.nblocks), np.inf), None
        rhs = np.zeros((C, N, 2))
        rhs[:, :, 0] = self.y * self.w
        x, info = lapack.dpbtrs(L, rhs.reshape(-1), lower=1)
        x = x.reshape(C, N, 2)
        p, v = x[:, :, 0], x[:, :, 1] / tau
        # y'R^-1 y - b' Lambda^-1 b = |y - p|^2_R + sum_k w_k' (q Q_k)^-1 w_k: a sum of terms >= 0
        per_sample = np.where(self.valid, (self.y - p) ** 2 * self.w, 0.0)
        per_sample += 2.0 * np.log(L[0].reshape(C, N, 2)).sum(axis=2) + 2.0 * np.log(tau)  # log det, v unscaled
        out = np.empty((C, self.nblocks))
        if N > 1:
            d0 = p[:, 1:] - p[:, :-1] - dt * v[:, :-1]
            d1 = v[:, 1:] - v[:, :-1]
            per_step = (12.0 / dt**3 * d0 * d0 - 12.0 / dt**2 * d0 * d1 + 4.0 / dt * d1 * d1) * iq
            per_step += np.where(link, 2.0 * np.log(np.where(link, qs, 1.0)), 0.0)
        for ci in range(C):
            out[ci] = np.bincount(self.block, per_sample[ci], self.nblocks)
            if N > 1:
                out[ci] += np.bincount(self.block[:-1], per_step[ci], self.nblocks)
        out += self.const
        return out, ((p + self.offset, v) if want_mean else None)


def wnoa_loglik(t_s, y, r, q) -> float:
    """Exact log-likelihood of per-axis measurements y (N, C) with variances r (N, C) (NaN =
    none) under the linear WNOA model with PSD q (C,) and a diffuse start (the evidence the
    estimator maximizes; equal to a Kalman filter's sum of innovation log-densities)."""
    t, keep = _prepare_time(t_s)
    y = np.asarray(y, dtype=float)[keep].T
    r = np.asarray(r, dtype=float)[keep].T
    ch = _Chains(np.diff(t[keep]), y, r, np.zeros(y.shape[1], dtype=int))
    out, _ = ch.neg2_loglik(np.asarray(q, dtype=float).reshape(-1, 1))
    return float(-0.5 * out.sum())


def wnoa_linear_smooth(t_s, y, r, q_intervals) -> np.ndarray:
    """Posterior mean (N, C) of the linear WNOA model (an RTS smoother's output) with PSD
    ``q_intervals`` (N-1, C) per transition; a cheap stand-in for the smoother when comparing
    choices of q. Rows that are not after the previous time are NaN."""
    t, keep = _prepare_time(t_s)
    yk = np.asarray(y, dtype=float)[keep].T
    rk = np.asarray(r, dtype=float)[keep].T
    qi = np.asarray(q_intervals, dtype=float)
    if qi.shape != (t.size - 1, yk.shape[0]):
        raise ValueError(f"q_intervals: expected ({t.size - 1}, {yk.shape[0]}), got {qi.shape}")
    ch = _Chains(np.diff(t[keep]), yk, rk, np.zeros(yk.shape[1], dtype=int))
    _, mean = ch.neg2_loglik_steps(qi[np.flatnonzero(keep)[:-1]].T, want_mean=True)
    out = np.full((t.size, yk.shape[0]), np.nan)
    if mean is not None:
        out[keep] = mean[0].T
    return out


# --- the estimator: composite evidence over windows, vectorized over windows, axes and trial q ---
class _Windows:
    """The log cut into windows of ``L`` samples, each an independent WNOA chain with a diffuse
    start. The evidence of a window is the information-filter (block Cholesky) forward pass,
    run for all axes, windows and trial values of q at once; L steps of ~30 array operations."""

    def __init__(self, t: np.ndarray, y: np.ndarray, r: np.ndarray, L: int, max_samples: int | None = None,
                 breaks: np.ndarray | None = None):
        n, C = y.shape
        W = -(-n // L)
        pad = W * L - n
        dt = np.diff(t)
        self.tau = tau = float(np.median(dt))
        dtp = np.concatenate([dt, [tau], np.full(pad, tau)]).reshape(W, L)  # dt[w, k]: sample k -> k+1
        valid = np.isfinite(y) & np.isfinite(r)
        yv = np.concatenate([np.where(valid, y, 0.0), np.zeros((pad, C))]).T.reshape(C, W, L)
        wv = np.concatenate([np.where(valid, 1.0 / np.where(valid, r, 1.0), 0.0), np.zeros((pad, C))]).T.reshape(C, W, L)
        vv = np.concatenate([valid, np.zeros((pad, C), dtype=bool)]).T.reshape(C, W, L)
        tt = np.concatenate([t, np.full(pad, t[-1])]).reshape(W, L)
        brk = np.zeros(n - 1, dtype=bool) if breaks is None else np.asarray(breaks, dtype=bool)
        lk = ~np.concatenate([brk, np.zeros(1 + pad, dtype=bool)]).reshape(W, L)[:, :-1]  # full links k -> k+1
        # long logs: evenly spread windows carrying at most max_samples samples (bounded cost)
        sel = np.arange(W)
        if max_samples is not None and n > max_samples:
            sel = np.unique(np.round(np.linspace(0, W - 1, max(2, max_samples // L))).astype(int))
        dtp, yv, wv, vv, tt, lk = dtp[sel], yv[:, sel], wv[:, sel], vv[:, sel], tt[sel], lk[sel]
        self.index = sel
        W = sel.size
        self.C, self.W, self.L = C, W, L
        self.t_start = tt[:, 0]
        # centre each (axis, window) on its first usable value: the diffuse evidence is unchanged
        first = np.argmax(vv, axis=2)
        y0 = np.take_along_axis(yv, first[..., None], axis=2)
        self.y = np.where(vv, yv - y0, 0.0)
        self.w = wv
        self.m = vv.sum(axis=2)  # (C, W)
        self.ok = self.m >= 3  # fewer than 3 readings cannot tell position, velocity and q apart
        logr = np.where(vv, np.log(np.where(vv, 1.0 / np.where(wv > 0, wv, 1.0), 1.0)), 0.0).sum(axis=2)
        h = dtp[:, :-1]
        self.const = logr + self.m * _LOG_2PI + np.where(lk, np.log(h**4 / 12.0), 0.0).sum(axis=1)[None, :] \
            + 2.0 * L * np.log(tau)
        self.nlink = lk.sum(axis=1)  # (W,)
        self.yy = (self.y**2 * self.w).sum(axis=2)
        # unit-q information blocks in the scaled state [p, tau v], per (window, step)
        # a broken link (a long gap) restarts the chain: its process noise is inflated by
        # _RESTART (the diffuse limit; the unmeasured rows of the gap stay tied to the data) and
        # it is not counted in the q-dependent terms
        fac = np.where(lk, 1.0, 1.0 / _RESTART)
        a = 12.0 / h**3 * fac
        b = 6.0 / h**2 / tau * fac
        c = 4.0 / h / tau**2 * fac
        e = 2.0 / h / tau**2 * fac
        z = np.zeros((W, 1))
        self.u00 = (np.concatenate([a, z], 1) + np.concatenate([z, a], 1)).T.copy()  # (L, W)
        self.u01 = (np.concatenate([b, z], 1) - np.concatenate([z, b], 1)).T.copy()
        self.u11 = (np.concatenate([c, z], 1) + np.concatenate([z, c], 1)).T.copy()
        # off-diagonal block (row k+1, col k) = -Qi F: [[-a, -b], [b, e]]
        self.o00, self.o01, self.o10, self.o11 = (-a).T.copy(), (-b).T.copy(), b.T.copy(), e.T.copy()
        self.yt = np.moveaxis(self.y * self.w, 2, 0).copy()  # (L, C, W) information vector b_k (p part)
        self.wt = np.moveaxis(self.w, 2, 0).copy()
        self.t_end = t[np.minimum(n - 1, (sel + 1) * L - 1)]
        # the information form subtracts the prior's information 12 / (q dt^3) from itself: once
        # it exceeds the readings' information 1 / r by ~1e11 the remainder is rounding noise
        # (measured against the band Cholesky: -2 log L off by > 1 below q dt^3 / (12 r) = 1e-11,
        # by < 0.01 above 3e-11), while the exact evidence is already flat there
        rmed = np.array([np.median(1.0 / wv[c][vv[c]]) if vv[c].any() else 1.0 for c in range(C)])
        self.q_floor = 12.0 * RHO_MIN * rmed / tau**3  # (C,)

    def neg2(self, q: np.ndarray, kernel: str | None = None) -> np.ndarray:
        """-2 log-likelihood (..., C, W) for q broadcastable to (..., C, W); 0 for windows
        with fewer than 3 readings, inf where the pass breaks down numerically. ``kernel``:
        ``numba`` (default when importable: the same pass, scalar loops compiled) or ``numpy``
        (the vectorized reference)."""
        shape = np.broadcast_shapes(np.shape(q), (self.C, self.W))
        # below its floor an axis's evidence is flat in exact arithmetic and garbage in floating
        # point: evaluate it at the floor
        iq = np.ascontiguousarray(1.0 / np.maximum(np.broadcast_to(q, shape), self.q_floor[:, None]))
        if (kernel or ("numba" if _neg2_kernel is not None else "numpy")) == "numba":
            flat = iq.reshape(-1, self.C, self.W)
            quad, logdet = _neg2_kernel(flat, self.u00, self.u01, self.u11, self.o00, self.o01, self.o10, self.o11,
                                        self.yt, self.wt)
            with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
                out = self.yy - quad.reshape(shape) + logdet.reshape(shape) + self.const \
                    + 2.0 * self.nlink * np.log(1.0 / iq)
            out = np.where(np.isfinite(out), out, np.inf)
            return np.where(self.ok, out, 0.0)
        s00, s01, s11, g0, g1, det, idet, logdet, quad = (np.empty(shape) for _ in range(9))
        o00, o01, o10, o11, m00, m01, m10, m11, tmp, tmp2 = (np.empty(shape) for _ in range(10))
        mul, add, sub = np.multiply, np.add, np.subtract
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            mul(iq, self.u00[0], out=s00)
            add(s00, self.wt[0], out=s00)
            mul(iq, self.u01[0], out=s01)
            mul(iq, self.u11[0], out=s11)
            g0[...] = self.yt[0]
            g1.fill(0.0)
            logdet.fill(0.0)
            quad.fill(0.0)
            for k in range(self.L):
                if k:
                    mul(iq, self.o00[k - 1], out=o00)
                    mul(iq, self.o01[k - 1], out=o01)
                    mul(iq, self.o10[k - 1], out=o10)
                    mul(iq, self.o11[k - 1], out=o11)
                    # M = O S_k-1^-1, S_k = Lambda_kk - M O^T, g_k = b_k - M g_k-1
                    mul(o00, s11, out=m00), sub(m00, mul(o01, s01, out=tmp), out=m00), mul(m00, idet, out=m00)
                    mul(o01, s00, out=m01), sub(m01, mul(o00, s01, out=tmp), out=m01), mul(m01, idet, out=m01)
                    mul(o10, s11, out=m10), sub(m10, mul(o11, s01, out=tmp), out=m10), mul(m10, idet, out=m10)
                    mul(o11, s00, out=m11), sub(m11, mul(o10, s01, out=tmp), out=m11), mul(m11, idet, out=m11)
                    mul(m00, g0, out=tmp), add(tmp, mul(m01, g1, out=tmp2), out=tmp)
                    mul(m10, g0, out=tmp2), add(tmp2, mul(m11, g1, out=g1), out=tmp2)
                    sub(self.yt[k], tmp, out=g0)
                    np.negative(tmp2, out=g1)
                    mul(iq, self.u00[k], out=s00), add(s00, self.wt[k], out=s00)
                    sub(s00, mul(m00, o00, out=tmp), out=s00), sub(s00, mul(m01, o01, out=tmp), out=s00)
                    mul(iq, self.u01[k], out=s01)
                    sub(s01, mul(m00, o10, out=tmp), out=s01), sub(s01, mul(m01, o11, out=tmp), out=s01)
                    mul(iq, self.u11[k], out=s11)
                    sub(s11, mul(m10, o10, out=tmp), out=s11), sub(s11, mul(m11, o11, out=tmp), out=s11)
                mul(s00, s11, out=det), sub(det, mul(s01, s01, out=tmp), out=det)
                np.divide(1.0, det, out=idet)
                add(logdet, np.log(det, out=tmp), out=logdet)
                # g' S^-1 g
                mul(g0, g0, out=tmp), mul(tmp, s11, out=tmp)
                mul(g0, g1, out=tmp2), mul(tmp2, s01, out=tmp2), mul(tmp2, 2.0, out=tmp2), sub(tmp, tmp2, out=tmp)
                mul(g1, g1, out=tmp2), mul(tmp2, s00, out=tmp2), add(tmp, tmp2, out=tmp)
                mul(tmp, idet, out=tmp)
                add(quad, tmp, out=quad)
            out = self.yy - quad + logdet + self.const + 2.0 * self.nlink * np.log(1.0 / iq)
        out = np.where(np.isfinite(out), out, np.inf)
        return np.where(self.ok, out, 0.0)


try:
    import numba as _numba
except ImportError:  # the numpy pass serves
    _numba = None
_neg2_kernel = None
if _numba is not None:

    @_numba.njit(cache=True, nogil=True, error_model="numpy")
    def _neg2_kernel(iq, u00, u01, u11, o00, o01, o10, o11, yt, wt):
        """The information-filter pass of :meth:`_Windows.neg2` for every (trial, axis, window):
        returns (quad, logdet) (P, C, W)."""
        P, C, W = iq.shape
        L = u00.shape[0]
        quad = np.zeros((P, C, W))
        logdet = np.zeros((P, C, W))
        # the windows' chains are independent: the loop over windows is innermost so that their
        # (latency-bound) recursions overlap; each chain's operations are those of one window alone
        s00 = np.empty(W)
        s01 = np.empty(W)
        s11 = np.empty(W)
        g0 = np.empty(W)
        g1 = np.empty(W)
        ld = np.empty(W)
        qd = np.empty(W)
        idet = np.empty(W)
        for p_ in range(P):
            for c in range(C):
                qv = iq[p_, c]
                for w in range(W):
                    q_ = qv[w]
                    s00[w] = q_ * u00[0, w] + wt[0, c, w]
                    s01[w] = q_ * u01[0, w]
                    s11[w] = q_ * u11[0, w]
                    g0[w] = yt[0, c, w]
                    g1[w] = 0.0
                    ld[w] = 0.0
                    qd[w] = 0.0
                    idet[w] = 0.0
                for k in range(L):
                    if k:
                        for w in range(W):
                            q_ = qv[w]
                            a00 = q_ * o00[k - 1, w]
                            a01 = q_ * o01[k - 1, w]
                            a10 = q_ * o10[k - 1, w]
                            a11 = q_ * o11[k - 1, w]
                            m00 = (a00 * s11[w] - a01 * s01[w]) * idet[w]
                            m01 = (a01 * s00[w] - a00 * s01[w]) * idet[w]
                            m10 = (a10 * s11[w] - a11 * s01[w]) * idet[w]
                            m11 = (a11 * s00[w] - a10 * s01[w]) * idet[w]
                            t0 = m00 * g0[w] + m01 * g1[w]
                            t1 = m10 * g0[w] + m11 * g1[w]
                            g0[w] = yt[k, c, w] - t0
                            g1[w] = -t1
                            n00 = q_ * u00[k, w] + wt[k, c, w] - m00 * a00 - m01 * a01
                            n01 = q_ * u01[k, w] - m00 * a10 - m01 * a11
                            n11 = q_ * u11[k, w] - m10 * a10 - m11 * a11
                            s00[w], s01[w], s11[w] = n00, n01, n11
                    for w in range(W):
                        det = s00[w] * s11[w] - s01[w] * s01[w]
                        idet[w] = 1.0 / det
                        ld[w] += np.log(det)
                        qd[w] += (g0[w] * g0[w] * s11[w] - 2.0 * g0[w] * g1[w] * s01[w] + g1[w] * g1[w] * s00[w]) \
                            * idet[w]
                for w in range(W):
                    quad[p_, c, w] = qd[w]
                    logdet[p_, c, w] = ld[w]
        return quad, logdet


def _golden(f, lo, hi, iters):
    """Vectorized golden-section minimization of f (vector in -> vector out) over [lo, hi]."""
    a, b = lo.copy(), hi.copy()
    c = b - _GOLDEN * (b - a)
    d = a + _GOLDEN * (b - a)
    fc, fd = f(c), f(d)
    for _ in range(iters):
        left = fc < fd
        b = np.where(left, d, b)
        a = np.where(left, a, c)
        new = np.where(left, b - _GOLDEN * (b - a), a + _GOLDEN * (b - a))
        fn = f(new)
        c, d, fc, fd = (np.where(left, new, d), np.where(left, c, new), np.where(left, fn, fd), np.where(left, fc, fn))
    return np.where(fc < fd, c, d), np.minimum(fc, fd)


def _refine(win: _Windows, groups, block: np.ndarray, nb: int, log_grid: np.ndarray, start: np.ndarray, iters: int):
    """Golden section in log q per (group, block) between the grid neighbours of ``start``
    (grid indices (G, nb)). ``block`` (W,) maps windows to blocks. Returns log q (G, nb)."""
    G = len(groups)
    step = log_grid[1] - log_grid[0]
    lo = log_grid[start] - step
    hi = log_grid[start] + step
    axis_group = np.empty(win.C, dtype=int)
    for g, axes in enumerate(groups):
        axis_group[list(axes)] = g

    def f(flat):
        logq = flat.reshape(G, nb)
        n2 = win.neg2(np.exp(logq[axis_group][:, block]))  # (C, W)
        per = np.stack([np.bincount(block, n2[list(axes)].sum(axis=0), nb) for axes in groups])
        return per.reshape(-1)

    best, _ = _golden(f, lo.reshape(-1), hi.reshape(-1), iters)
    return np.clip(best.reshape(G, nb), log_grid[0], log_grid[-1])


def _upper_bound(win: _Windows, groups, block: np.ndarray, nb: int, logq: np.ndarray, log_hi: float, delta: float,
                 iters: int = 14):
    """Per (group, block): the largest log q whose -2 log L exceeds that at ``logq`` (the maximum
    likelihood, (G, nb)) by at most ``delta`` (the profile-likelihood upper confidence bound),
    by vectorized bisection on [logq, log_hi]. The evidence of a group depends on its own q only."""
    axis_group = np.empty(win.C, dtype=int)
    for g, axes in enumerate(groups):
        axis_group[list(axes)] = g

    def f(lq):
        n2 = win.neg2(np.exp(lq[axis_group][:, block]))  # (C, W)
        return np.stack([np.bincount(block, n2[list(axes)].sum(axis=0), nb) for axes in groups])

    f0 = f(logq)
    lo = logq.copy()
    hi = np.full_like(logq, log_hi)
    top = f(hi) - f0 <= delta
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        inside = f(mid) - f0 <= delta
        lo = np.where(inside, mid, lo)
        hi = np.where(inside, hi, mid)
    return np.where(top, log_hi, lo)


def _blocks(n: int, breaks) -> np.ndarray:
    """Block id (n,) of each sample: a new block after every True of ``breaks`` (n-1,)."""
    if breaks is None or n < 2:
        return np.zeros(n, dtype=int)
    return np.concatenate([[0], np.cumsum(np.asarray(breaks, dtype=int))])


#: rows on each side of a transition fitted by :func:`_step_chi2`
JUMP_ROWS = 8


def _step_chi2(t, y, r, q, groups, rows: int = JUMP_ROWS) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Step tests at every transition k -> k+1, each (G, N-1): :func:`_step_chi2_on` with the
    nearest ``rows // 2`` rows on each side (near: it places a step), with the next ``rows // 2``
    (far), and the chi2 of the difference of their two steps (agree). A jump shows in near and
    far alike (agree small); a spike (one row far off its covariance) only in the one whose
    rows hold it (agree as large as that one)."""
    h = max(2, rows // 2)
    near, dn, vn = _step_chi2_on(t, y, r, q, groups, 0, h)
    far, df, vf = _step_chi2_on(t, y, r, q, groups, h, 2 * h)
    with np.errstate(invalid="ignore"):
        z2 = np.where(np.isfinite(vn + vf), (dn - df) ** 2 / (vn + vf), 0.0)
    agree = np.stack([z2[:, list(axes)].sum(axis=1) for axes in groups])
    return near, far, agree


def _step_chi2_on(t, y, r, q, groups, j0: int, j1: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One step test at every transition k -> k+1 (G, N-1): a constant-velocity line is fitted
    by weighted least squares (weights 1 / r) to the rows k - j (j0 <= j < j1) before and k + 1 +
    j after, both lines are extrapolated to the transition's midpoint, and their difference d
    is whitened per axis by the two fits' variances plus the motion the WNOA prior with PSD q
    (C,) allows over each side's span T (q T^3 / 3); the group's chi2 is the sum over its axes
    (about chi2 with one dof per axis on healthy motion), 0 where a side has fewer than 2
    readings; with the steps d (N-1, C) and their variances (N-1, C; inf there)."""
    n, C = y.shape
    out = np.zeros((len(groups), max(n - 1, 0)))
    if n < 4:
        return out, np.zeros((max(n - 1, 0), C)), np.full((max(n - 1, 0), C), np.inf)
    valid = np.isfinite(y) & np.isfinite(r) & (r > 0)
    w = np.where(valid, 1.0 / np.where(valid, r, 1.0), 0.0)
    yv = np.where(valid, y, 0.0)
    k = np.arange(n - 1)
    tm = 0.5 * (t[:-1] + t[1:])
    sides = []
    for side in (-1, 1):
        S0, S1, S2, Y0, Y1 = (np.zeros((n - 1, C)) for _ in range(5))
        span = np.zeros(n - 1)
        for j in range(j0, j1):
            i = k - j if side < 0 else k + 1 + j
            inside = (i >= 0) & (i < n)
            ii = np.clip(i, 0, n - 1)
            u = np.where(inside, t[ii] - tm, 0.0)
            wi = np.where(inside[:, None], w[ii], 0.0)
            S0 += wi
            S1 += wi * u[:, None]
            S2 += wi * (u * u)[:, None]
            Y0 += wi * yv[ii]
            Y1 += wi * (u[:, None] * yv[ii])
            span = np.maximum(span, np.where(inside, np.abs(u), 0.0))
        det = S0 * S2 - S1 * S1
        good = (det > 1e-12 * np.maximum(S0 * S2, 1e-300)) & (S0 > 0)
        with np.errstate(divide="ignore", invalid="ignore"):
            level = np.where(good, (S2 * Y0 - S1 * Y1) / np.where(good, det, 1.0), 0.0)
            var = np.where(good, S2 / np.where(good, det, 1.0), np.inf)
        sides.append((level, var + np.asarray(q, dtype=float)[None, :] * (span**3 / 3.0)[:, None], good))
    (yl, vl, gl), (yr, vr, gr) = sides
    good = gl & gr
    with np.errstate(invalid="ignore"):
        z2 = np.where(good, (yl - yr) ** 2 / (vl + vr), 0.0)
    for g, axes in enumerate(groups):
        out[g] = z2[:, list(axes)].sum(axis=1)
    return out, np.where(good, yl - yr, 0.0), np.where(good, vl + vr, np.inf)


def _jump_transitions(near: np.ndarray, far: np.ndarray, agree: np.ndarray, limit: float,
                      rows: int = JUMP_ROWS) -> np.ndarray:
    """The transitions (indices) of the jumps from the step tests of :func:`_step_chi2` (each
    (G, N-1)): where near and far both exceed ``limit`` in a group and agree on the step (their
    difference's chi2 below a quarter of either). Runs of such transitions less than ``rows``
    apart are one jump (the fits next to a jump see it too), placed at the largest near test
    within the run and ``rows // 2`` transitions around it."""
    if not near.size:
        return np.zeros(0, dtype=int)
    both = np.minimum(near, far)
    hit = np.flatnonzero(((both > limit) & (agree < 0.25 * both)).any(axis=0))
    if not hit.size:
        return hit
    loc = near.max(axis=0)
    h = max(2, rows // 2)
    out = []
    for run in np.split(hit, np.flatnonzero(np.diff(hit) >= rows) + 1):
        a, b = max(0, int(run[0]) - h), min(loc.size, int(run[-1]) + h + 1)
        out.append(a + int(np.argmax(loc[a:b])))
    return np.asarray(out, dtype=int)

def _student_weights(t, y, r, q, groups, nu, weights, breaks=None):
    """Row weights (N, C) in (0, 1] of Student-t measurement errors (nu dof) given the linear
    posterior mean at PSD q (C,) and the current weights (variances r / weights):
    (nu + d) / (nu + chi2) per group of d axes, chi2 the squared residual of the row in that
    group whitened by r; rows without a reading keep 1."""
    ch = _Chains(np.diff(t), y.T, (r / weights).T, _blocks(t.size, breaks))
    _, mean = ch.neg2_loglik_steps(np.repeat(np.asarray(q, dtype=float)[:, None], max(t.size - 1, 0), axis=1),
                                   want_mean=True)
    w = np.ones_like(r)
    if mean is None:  # the band factorization failed: no reweighting
        return w
    with np.errstate(invalid="ignore"):
        z2 = (y - mean[0].T) ** 2 / r
    for axes in groups:
        ax = list(axes)
        chi2 = z2[:, ax].sum(axis=1)
        wg = np.where(np.isfinite(chi2), np.minimum(1.0, (nu + len(ax)) / (nu + np.where(np.isfinite(chi2), chi2, 0.0))), 1.0)
        w[:, ax] = wg[:, None]
    return w


def estimate_wnoa_psd(
    t_s,
    xyz_rpy,
    covariance=None,
    *,
    measurement_std=None,
    segments: str = "auto",
    window_s: float = 5.0,
    min_segment_s: float = 10.0,
    per_axis: bool = False,
    bounds: tuple[float, float] = (1e-10, 1e4),
    penalty: float | None = None,
    chain_samples: int = 256,
    max_samples: int | None = 32768,
    max_gap_s: float = 0.25,
    robust: float | None = 4.0,
    robust_iterations: int = 3,
    confidence: float | None = 0.95,
    jump_chi2: float | None = JUMP_CHI2,
) -> PsdEstimate:
    """Choose the WNOA PSD q from a log's DK outputs by type-II maximum likelihood.

    t_s (N,) s; xyz_rpy (N, 6) DK poses [x, y, z, roll, pitch, yaw] (NaN rows = unsolved, skipped);
    covariance (N, 6, 6) DK covariances (tangent [omega, v]); without it ``measurement_std`` (6,).
    ``segments``: "auto" (change points between cells of ``window_s``; segments at least
    ``min_segment_s`` long; penalty per extra segment ``penalty`` in log-likelihood units,
    default BIC: 1.5 log N for two q values and a change point) or "single".
    ``per_axis``: one q per axis instead of one per group (rotation, translation).
    ``bounds``: the search range of q. The evidence is the sum over consecutive chains of
    ``chain_samples`` samples, each with a diffuse start (a composite likelihood: exact within a
    chain, it only forgets the state at the cuts); a log longer than ``max_samples`` rows (None:
    no limit) uses every k-th row (k = ceil(rows / max_samples), at most 0.8 max_gap_s apart),
    so the cost is bounded and every part of the log is seen (beyond that, evenly spread chains
    hold max_samples rows). A gap longer than ``max_gap_s``
    between usable rows restarts the chain (a fast rotation cannot be unrolled across it). Returns a :class:`PsdEstimate`; raises
    ValueError when fewer than 3 rows are usable.
    ``robust``: the DK errors are taken as Student-t with ``robust`` degrees of freedom (None:
    Gaussian): up to ``robust_iterations`` reweightings (IRLS) inflate the variance of rows whose
    residual to the linear posterior mean is beyond the DK covariance (spikes, stiction, a
    wrong branch), so that a few bad rows do not pass for motion; the reported likelihoods are
    those of the reweighted Gaussian model.
    ``confidence``: q is the one-sided upper confidence bound of the profile likelihood at this
    level (the largest q whose -2 log L is within chi2_1(2 confidence - 1) of the maximum: 2.71 at
    0.95), per group and segment, not the maximum-likelihood value; None: maximum likelihood.
    When the data cannot tell a small q from zero (a straight constant-speed segment: the
    likelihood is flat down to the numerical floor), the maximum likelihood sits at the floor
    and makes the prior nearly rigid: the smoothed std then shrinks with the segment's length
    while any motion the prior cannot follow (e.g. a rotation that makes the body-frame
    velocity vary) biases the poses (measured: 14% of the rows of a 10 Hz quasi-static log
    beyond 3 std, up to 8.6 std). The upper bound is the stiffest prior the data support.
    """
    if confidence is not None and not 0.5 < confidence < 1:
        raise ValueError(f"confidence: expected a level in (0.5, 1) or None, got {confidence}")
    if robust is not None and not (np.isfinite(robust) and robust > 0):
        raise ValueError(f"robust: expected Student-t degrees of freedom > 0 or None, got {robust}")
    if segments not in SEGMENT_MODES:
        raise ValueError(f"segments: expected one of {SEGMENT_MODES}, got {segments!r}")
    lo, hi = float(bounds[0]), float(bounds[1])
    if not (0 < lo < hi < np.inf):
        raise ValueError(f"bounds: expected 0 < low < high < inf, got {bounds}")
    if not (window_s > 0 and min_segment_s > 0):
        raise ValueError("window_s and min_segment_s: must be > 0")
    if int(chain_samples) < 3:
        raise ValueError(f"chain_samples: must be >= 3, got {chain_samples}")
    t, keep = _prepare_time(t_s)
    X = np.asarray(xyz_rpy, dtype=float)
    if X.shape != (t.size, 6):
        raise ValueError(f"xyz_rpy: expected ({t.size}, 6), got {X.shape}")
    C = None if covariance is None else np.asarray(covariance, dtype=float)
    if C is not None and C.shape != (t.size, 6, 6):
        raise ValueError(f"covariance: expected ({t.size}, 6, 6), got {C.shape}")
    y, r = world_coordinates(X[keep], None if C is None else C[keep], measurement_std)
    tk = t[keep]
    valid = np.isfinite(y).all(axis=1)
    used = int(valid.sum())
    if used < 3:
        raise ValueError(f"estimate_wnoa_psd: {used} usable rows (finite time, pose and covariance); need >= 3")
    first, last = np.flatnonzero(valid)[[0, -1]]
    tk, y, r = tk[first:last + 1], y[first:last + 1], r[first:last + 1]
    if max_samples is not None and tk.size > max_samples:
        # a long log: every k-th row. The evidence of the decimated rows is a likelihood of the
        # same continuous-time q and still sees every part of the log. Evenly spread windows of
        # consecutive rows, used before, left the rest unseen: on the 73,891-sample raster 56%
        # of the windows, with the corners in them, so merged segments kept a straight-line q
        # across corners and the motion gate loosened 2,777 intervals (mean error 0.046 cm;
        # decimated 0.033 cm; every row 0.028 cm).
        step = float(np.median(np.diff(tk)))
        k = min(-(-tk.size // int(max_samples)), max(1, int(0.8 * max_gap_s / step)) if step > 0 else 1)
        if k > 1:
            # chains keep chain_samples rows (k times longer in time): the upper confidence bound
            # of a small q needs long chains (chains of chain_samples / k rows raised the
            # 365,000-row raster's error from 0.038 to 0.053 cm)
            tk, y, r = tk[::k], y[::k], r[::k]
            used = int(np.isfinite(y).all(axis=1).sum())
    groups = PER_AXIS if per_axis else ISOTROPIC
    G = len(groups)
    # a long gap between usable rows restarts the chains: a rotation is not unrolled across it
    vi = np.flatnonzero(np.isfinite(y).all(axis=1))
    breaks = np.zeros(tk.size - 1, dtype=bool)
    gap = np.diff(tk[vi]) > max_gap_s
    breaks[vi[:-1][gap]] = True  # after the last usable row: the gap's rows lead into the next chain
    log_grid = np.linspace(np.log(lo), np.log(hi), max(3, int(round(np.log10(hi / lo))) + 1))  # ~1 decade

    def evidence_table(r_used):
        """The windows of r_used and every window's -2 log L on the grid, per group (G, grid, W)."""
        w_ = _Windows(tk, y, r_used, min(int(chain_samples), tk.size), max_samples, breaks)
        # 1) every window's evidence on the grid: one pass, vectorized over (grid, axis, window)
        table = w_.neg2(np.exp(log_grid)[:, None, None])  # (grid, C, W)
        finite = np.isfinite(table)
        dead = ~finite.any(axis=0)  # e.g. fewer than 3 readings after a restart
        w_.ok &= ~dead
        # a value of q at which a window's pass breaks down numerically fits it at least as badly as
        # its worst finite value (an extreme q): use that, so that one window cannot veto a q
        worst = np.where(finite, table, -np.inf).max(axis=0)
        table = np.where(finite, table, worst[None])
        table[:, dead] = 0.0
        return w_, np.stack([table[:, list(axes)].sum(axis=1) for axes in groups])

    win, tg = evidence_table(r)

    def segment(a_w, b_w, logq, qv):
        """Segment from window a_w up to (not including) window b_w; it runs until the next one starts."""
        floor = np.log([win.q_floor[list(axes)].max() for axes in groups])
        at_bound = bool(np.any(np.minimum(logq - np.maximum(log_grid[0], floor), log_grid[-1] - logq) < 0.1))
        t0 = tk[0] if a_w == 0 else win.t_start[a_w]
        t1 = np.inf if b_w >= win.W else win.t_start[b_w]
        inside = (tk >= t0) & (tk < t1)
        return PsdSegment(float(t0), float(tk[inside][-1]), qv, int(inside.sum()), at_bound)

    def fit(block, nb, upper=False, logq=None):
        """Maximum likelihood per (group, block) (from ``logq`` when given, e.g. the previous
        call's) or, with ``upper``, the upper confidence bound (only for the q returned: the
        robust reweighting iterates on the maximum likelihood)."""
        if logq is None:
            start = np.stack([np.stack([tg[g][:, block == b].sum(axis=1) for b in range(nb)], axis=1).argmin(axis=0)
                              for g in range(G)])  # (G, nb) grid index of the best value
            logq = _refine(win, groups, block, nb, log_grid, start, iters=12)
            floor = np.log([win.q_floor[list(axes)].max() for axes in groups])[:, None]
            logq = np.maximum(logq, floor)  # the evidence is flat below the floor: the floor is the answer
        if upper and confidence is not None:
            from scipy.special import gammaincinv  # chi2.ppf(p, 1) = 2 gammaincinv(1 / 2, p) (no scipy.stats import)

            logq = _upper_bound(win, groups, block, nb, logq, log_grid[-1],
                                float(2.0 * gammaincinv(0.5, 2 * confidence - 1)))
        q = np.empty((win.C, nb))
        for g, axes in enumerate(groups):
            q[list(axes)] = np.exp(logq[g])
        ll = float(-0.5 * win.neg2(q[:, block]).sum())
        return logq, q, ll

    jumps = np.zeros(0, dtype=int)
    for attempt in range(2):
        if attempt:
            win, tg = evidence_table(r)
        logq1, q1, ll1 = fit(np.zeros(win.W, dtype=int), 1)
        weights = np.ones_like(r)
        if robust is not None:
            # Student-t measurement errors as a scale mixture of Gaussians (EM / IRLS): each row's
            # variance per group is divided by its weight (nu + d) / (nu + chi2), chi2 the row's
            # squared residual to the linear posterior mean at the current q, whitened by the DK
            # covariance; weights are capped at 1, so the robot file's sigmas are never tightened
            for _ in range(int(robust_iterations)):
                w_new = _student_weights(tk, y, r, q1[:, 0], groups, float(robust), weights, breaks)
                if np.allclose(w_new, weights, rtol=0.0, atol=1e-3):
                    break
                weights = w_new
                win, tg = evidence_table(r / weights)
                logq1, q1, ll1 = fit(np.zeros(win.W, dtype=int), 1)
        if attempt or jump_chi2 is None:
            break
        # a jump (a knock, a re-homed encoder): a transition the whole log's own q, the loosest
        # single value its motion needs, still cannot explain is not motion to learn from; the
        # chains restart there as at a long gap and q is estimated again without it
        jumps = _jump_transitions(*_step_chi2(tk, y, r, q1[:, 0], groups), float(jump_chi2))
        jumps = jumps[~breaks[jumps]]
        if not jumps.size:
            break
        breaks = breaks.copy()
        breaks[jumps] = True
    jumps_s = tuple((float(tk[j]), float(tk[j + 1])) for j in jumps)
    if confidence is not None:
        logq1, q1, ll1 = fit(np.zeros(win.W, dtype=int), 1, upper=True, logq=logq1)
    single = (segment(0, win.W, logq1[:, 0], q1[:, 0]),)
    if jumps_s and segments == "auto":
        # each piece between jumps estimated on its own, as the log cut at the jumps would be:
        # a segment holding a jump's neighbourhood otherwise keeps a q the other side needs
        edges = [-np.inf] + [b for _, b in jumps_s] + [np.inf]
        segs, lls, n_used = [], 0.0, 0
        opts = dict(measurement_std=measurement_std, segments=segments, window_s=window_s,
                    min_segment_s=min_segment_s, per_axis=per_axis, bounds=bounds, penalty=penalty,
                    chain_samples=chain_samples, max_samples=max_samples, max_gap_s=max_gap_s, robust=robust,
                    robust_iterations=robust_iterations, confidence=confidence, jump_chi2=None)
        for a_s, b_s in zip(edges[:-1], edges[1:]):
            piece = (t >= a_s) & (t < b_s)
            try:
                e = estimate_wnoa_psd(t[piece], X[piece], None if C is None else C[piece], **opts)
            except ValueError:  # fewer than 3 usable rows: the whole log's q there
                inside = (tk >= a_s) & (tk < b_s)
                if inside.any():
                    segs.append(PsdSegment(float(tk[inside][0]), float(tk[inside][-1]), q1[:, 0], int(inside.sum()),
                                           single[0].at_bound))
                continue
            segs.extend(e.segments)
            lls += e.segmented_log_likelihood
            n_used += e.samples_used
        return PsdEstimate(q1[:, 0], ll1, tuple(segs), lls, used,
                           f"auto: {len(segs)} segments between {len(jumps_s)} jump(s)", groups, (lo, hi), jumps_s)
    if segments == "single" or tk[-1] - tk[0] < 2 * min_segment_s:
        return PsdEstimate(q1[:, 0], ll1, single, ll1, used, "single q", groups, (lo, hi), jumps_s)

    # 2) change points: exact partition of cells of window_s minimizing
    #    sum_segments min_q (-2 log L) + penalty per segment (dynamic programme over the grid table)
    cell = np.unique(np.floor((win.t_start - tk[0]) / window_s).astype(int), return_inverse=True)[1]
    K = int(cell.max()) + 1
    ct = np.stack([np.stack([np.bincount(cell, tg[g, gi], K) for gi in range(log_grid.size)]) for g in range(G)])
    cum = np.concatenate([np.zeros((G, log_grid.size, 1)), np.cumsum(ct, axis=2)], axis=2)  # (G, grid, K+1)
    pen = 2.0 * (0.5 * (G + 1) * np.log(used) if penalty is None else float(penalty))
    c_start = np.array([win.t_start[cell == k][0] for k in range(K)])
    c_end = np.array([win.t_end[cell == k][-1] for k in range(K)])
    best = np.full(K + 1, np.inf)
    best[0] = 0.0
    back = np.zeros(K + 1, dtype=int)
    for j in range(1, K + 1):
        i = np.arange(j)
        cost = (cum[:, :, j][:, :, None] - cum[:, :, i]).min(axis=1).sum(axis=0)  # (j,)
        long_enough = c_end[j - 1] - c_start[i] >= min_segment_s
        tot = np.where(long_enough, best[i] + cost + pen, np.inf)
        if not np.isfinite(tot).any():  # the log so far is shorter than one segment
            tot = best[i] + cost + pen
            tot[1:] = np.inf
        back[j] = int(np.argmin(tot))
        best[j] = tot[back[j]]
    cuts = [K]
    while cuts[-1] > 0:
        cuts.append(int(back[cuts[-1]]))
    cuts = cuts[::-1]
    # a last segment shorter than min_segment_s joins its predecessor
    while len(cuts) > 2 and c_end[-1] - c_start[cuts[-2]] < min_segment_s:
        del cuts[-2]
    if len(cuts) == 2:
        return PsdEstimate(q1[:, 0], ll1, single, ll1, used, "auto: one segment", groups, (lo, hi), jumps_s)
    # 3) refine every segment's q (vectorized golden section over (group, segment))
    block = np.searchsorted(np.array(cuts[1:-1]), cell, side="right")
    nb = len(cuts) - 1
    logq, q, lls = fit(block, nb, upper=True)
    wb = np.concatenate([[0], np.flatnonzero(np.diff(block)) + 1, [win.W]])
    segs = tuple(segment(wb[b], wb[b + 1], logq[:, b], q[:, b]) for b in range(nb))
    return PsdEstimate(q1[:, 0], ll1, segs, lls, used, f"auto: {nb} segments", groups, (lo, hi), jumps_s)


# --- long gaps: the learned q is not trusted to be stiffer than the kinematic reach ------------
#: A run of rows that their own readings do not determine, lasting at least this long, is a
#: long gap: the motion inside it is not the motion q was learned from (a quasi-static path
#: turns a corner; a swing is pushed), so the prior across it is loosened (:func:`loosen_long_gaps`).
MIN_GAP_S = 1.0


def peak_speeds(t_s, xyz_rpy, rows, baseline_s: float = 1.0) -> tuple[float, float]:
    """(w_max rad/s, v_max m/s): the largest angular and linear speeds of the poses ``xyz_rpy``
    over ``baseline_s`` (a long baseline: per-sample noise of 1 mm gives 1 mm/s, not 0.1 m/s at
    100 Hz) between rows of ``rows`` (e.g. those DK determines) that are at most 2 baselines
    apart; a median of three consecutive speeds removes single outlier rows. (0, 0) when no pair
    qualifies."""
    from cablepose.models.rotations import rotation_angle_between, rotation_from_rpy

    t = np.asarray(t_s, dtype=float)
    rows = np.asarray(rows, dtype=np.intp)
    X = np.asarray(xyz_rpy, dtype=float)
    rows = rows[np.isfinite(X[rows]).all(axis=1)]
    if rows.size < 2:
        return 0.0, 0.0
    tr = t[rows]
    j = np.searchsorted(tr, tr + baseline_s)
    keep = j < rows.size
    i, j = np.flatnonzero(keep), j[keep]
    dt = tr[j] - tr[i]
    keep = dt <= 2.0 * baseline_s
    i, j, dt = i[keep], j[keep], dt[keep]
    if i.size == 0:
        return 0.0, 0.0
    a, b = rows[i], rows[j]
    v = np.linalg.norm(X[b, :3] - X[a, :3], axis=1) / dt
    w = rotation_angle_between(rotation_from_rpy(X[a, 3:]), rotation_from_rpy(X[b, 3:])) / dt
    if v.size >= 3:
        v = np.median(np.stack([v[:-2], v[1:-1], v[2:]]), axis=0)
        w = np.median(np.stack([w[:-2], w[1:-1], w[2:]]), axis=0)
    return float(w.max()), float(v.max())


def loosen_long_gaps(t_s, q_intervals, determined, speeds, min_gap_s: float = MIN_GAP_S) -> tuple[np.ndarray, list]:
    """q per interval (N-1, 6) with the intervals of every long gap raised to at least the
    kinematic level, and the gaps [(first row, last row, duration s)] (first > last when the gap
    holds no row: a long time step between two determined rows).

    A long gap is a stretch of at least ``min_gap_s`` between consecutive rows that ``determined``
    (N,) marks True (or between the log's ends and its first / last determined row), whether it
    holds undetermined rows or is one long time step. A WNOA prior with PSD q lets the velocity
    change by sqrt(q T) (1 std) over T seconds; inside a long gap the platform may reverse its
    velocity, a change of up to 2 v_max, so q is raised to (2 v_max)^2 / T on the translation and
    (2 w_max)^2 / T on the rotation (``speeds`` = (w_max, v_max), e.g. :func:`peak_speeds`). Where
    the learned q is looser already it is kept. Without this, the stiff q of a quasi-static path
    carried across a corner bends the rows on both sides of the gap away from their own readings
    (roll off by 0.3-0.9 deg at 0.05 deg std)."""
    t = np.asarray(t_s, dtype=float)
    Q = np.array(q_intervals, dtype=float)
    det = np.asarray(determined, dtype=bool)
    N = t.size
    gaps = []
    if N < 2 or not det.any():
        return Q, gaps
    w_max, v_max = speeds
    idx = np.flatnonzero(det)
    A, B = idx[:-1], idx[1:]  # consecutive determined rows, then the log's ends
    if idx[0] > 0:
        A, B = np.r_[0, A], np.r_[idx[0], B]
    if idx[-1] < N - 1:
        A, B = np.r_[A, idx[-1]], np.r_[B, N - 1]
    span = t[B] - t[A]
    for j in np.flatnonzero((span >= min_gap_s) & (span > 0)):
        a, b, T = int(A[j]), int(B[j]), float(span[j])
        q_kin = np.array([(2.0 * w_max) ** 2 / T] * 3 + [(2.0 * v_max) ** 2 / T] * 3)
        Q[a:b] = np.maximum(Q[a:b], q_kin[None, :])
        first = a + 1 if det[a] else a
        last = b - 1 if det[b] else b
        gaps.append((first, last, T))
    return Q, gaps
