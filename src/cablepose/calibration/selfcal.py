"""Validated, staged self-calibration: the one entry point the pipeline calls (issue 18).

:func:`self_calibrate` estimates the calibration groups of a log in stages that cannot fall
into the wrong minimum the joint solve found on fast motion (a 10 ms AHRS latency on a
300 deg/s swing is 3 deg of attitude, which swivel offsets absorbed), and applies a group
only when it lowers the cost of data it was not fitted on:

1. **Held-out folds.** The log is cut into time blocks of ``block_s`` (interleaved: even
   blocks fold A, odd blocks fold B). Every stage below runs on one fold; the other scores it.
2. **Time offsets first, by a global 1-D search** (:func:`delay_search`): the misfit of a
   stream against the pose the other sensors give, over +-``max_delay_s`` in whole lags of
   the rows of :func:`search_grid` (every k-th row, at most 1.5 ``max_rows``; an AHRS at
   100 Hz in a 1 kHz log: its own rows), then a parabola through the best lags, on the
   stream's own readings. The AHRS is compared with the attitude of per-sample DK on the
   lengths and swivels; the swivels with the model along per-sample poses from the lengths
   and the (corrected) AHRS. A constant offset per channel is removed at every candidate, so
   offsets and mounting do not bias the delay. A grid search has no wrong local minimum to
   fall into; where its least cost is at the edge of the range the delay is not determined
   and held at its prior. Stuck swivel readings (:func:`stuck_swivels`) are left out of
   every stage.
3. **Then the rotation** (the AHRS mounting, a robust chordal mean of R_ref^T R_ahrs at the
   delay found), **then the offsets** (swivel offsets: robust mean of the swivel residuals
   along the poses of lengths and AHRS; length offsets start at the prior).
4. **Joint refinement** of every requested group from that start by Levenberg-Marquardt
   (:func:`cablepose.calibration.solver.calibrate` with ``method="lm"``) run to convergence;
   a refinement that stops at its iteration limit is not converged and nothing of it is applied
   (the time offset is held and the rest refined again). Each fold's refinements run on its
   own rows and a margin.
5. **Held-out check per group**, in the staged order (delays, mounting, offsets): the group is
   added to the already accepted ones with the values its fold estimated, and the other
   fold's cost (whitened Huber cost of per-sample poses solved with the calibration, per
   reading) is compared with and without it. A group is applied only where it lowers the
   held-out cost in both folds and in total by more than its parameter count (whitened cost
   units: a noise-fitted parameter raises the held-out cost by about 1/2 in expectation) and
   by at least :data:`MIN_GAIN_PER_READING` per held-out reading (model error, not noise, is
   what a tiny consistent gain fits),
   was found observable and converged in both folds, and the two folds' estimates agree within
   3 std (folds that disagree show model error, e.g. elastic cables or stiction, that the
   parameter would absorb: reported ``confounded``).
6. **Final values**: a joint LM solve on every row with only the accepted groups free; each
   parameter's std is at least half the spread of the two folds' estimates and, for offsets
   and mounting, at least one reading's std of its channel (:func:`model_error_floor`: model
   error of a reading's size is not separable from an offset), never only the white-noise std.

Groups that are not applied stay at their prior (value and std) with the reason in
:attr:`SelfCalibration.groups`; the held-out gains go to the calibration file
(``[calibration.heldout_gain]``).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from cablepose.calibration.model import apply_calibration, shift_delayed_streams, static_model
from cablepose.calibration.params import (
    Calibration,
    default_prior,
    group_slices,
    groups_for_sensors,
    parameter_names,
    parse_groups,
)
from cablepose.calibration.solver import (
    _huber,
    calibrate,
    initial_poses,
    reading_rates,
    solve_calibration,
    whitened_residuals,
)
from cablepose.calibration.tension_delay import QUASI_STATIC_SPACING_S as _DELAY_SPACING_S
from cablepose.calibration.tension_delay import calibrate_tension_delay
from cablepose.calibration.tension_offsets import calibrate_tension_offsets
from cablepose.models.calibration_groups import DEFAULT_SELF_CALIBRATION_MODES, vector_groups
from cablepose.models.measurements import sensor_mask
from cablepose.models.robot import Robot
from cablepose.models.rotations import rotation_from_rpy, wrap_angle

__all__ = ["SelfCalibration", "GroupReport", "self_calibrate", "delay_search", "heldout_folds",
           "STAGE_ORDER", "MIN_BLOCKS", "SELF_CALIBRATION_GROUPS", "default_self_calibration",
           "DEFAULT_SELF_CALIBRATION_MIN_S", "DEFAULT_SELF_CALIBRATION_MIN_ROWS", "DEFAULT_RUN_GROUPS",
           "DEFAULT_SELF_CALIBRATION_MIN_RATE_DEG_S", "attitude_rate_rms_deg_s", "calibration_rows", "model_error_floor", "search_grid",
           "stuck_swivels"]

#: Groups :func:`self_calibrate` estimates by default: not the swivel latency. The prototype's
#: swivel and length encoders arrive in one message (their latency is 0), and with locked
#: winches a common delay of swivels and AHRS against the lengths is not observable: asked
#: jointly, both delays came out unresolved at 2-3 ms std on the 100 Hz swing. Ask for
#: ``swivel_delay`` where the swivels are a separate stream.
SELF_CALIBRATION_GROUPS = ("lengths", "swivels", "imu", "imu_delay")
#: Groups of the smoothers' default run (:func:`default_self_calibration`; no
#: ``--self-calibrate``, ``--calibration`` or ``--calib-groups`` given): the AHRS latency and
#: mounting, the errors a smoother cannot average out. Not the offsets: on the quasi-static
#: raster with a latency and mounting (unobservable there: no motion, and the mounting 3.9x
#: its std limit jointly with the offsets) the length and swivel offsets passed the held-out
#: check by absorbing the mounting's misfit, and the smoother came out 9 % worse.
DEFAULT_RUN_GROUPS = ("imu", "imu_delay")
#: The order of the stages and of the held-out check: time offsets, rotation, offsets, scales.
STAGE_ORDER = ("imu_delay", "swivel_delay", "imu", "swivels", "lengths", "scale")
#: Fewest time blocks (both folds together) for a held-out check.
MIN_BLOCKS = 4
_HUBER_K = 3.0
#: Smallest held-out gain per held-out reading (whitened cost units; white noise costs 0.5 per
#: reading) for a group to be applied: a group must lower the mean whitened cost by 0.2 % of the
#: noise's. On the 100 Hz swing with nothing to calibrate, elastic cables and stiction made a
#: -1.2 ms AHRS latency lower the held-out cost in both folds (4e-4 per reading, 3 std from 0);
#: applied, the smoother was 7 % worse. The real 10 ms latency gains 0.015 per reading, a
#: -0.6 deg mounting 0.003 (0.0033 at 1 kHz with the AHRS at 100 Hz).
MIN_GAIN_PER_READING = 1e-3
#: Smallest significance of a group's held-out gain: its mean over the held-out time blocks
#: of both folds over the standard error of that mean (a t statistic, about 15 degrees of
#: freedom with 16 blocks).
MIN_GAIN_T = 2.5
#: Largest chance (p-value) that an applied group's value is its prior plus its own std's
#: scatter: a group whose chi-square against the prior (over the reported std, model error
#: included) is below the 1 - p quantile is not applied.
PRIOR_SIGNIFICANCE = 0.01
#: Smallest std (s) an applied latency is reported with (:func:`model_error_floor`).
LATENCY_MODEL_ERROR_S = 0.001
#: Most rows of the refinements and held-out checks (the global delay search uses every row).
MAX_ROWS = 4000


@dataclass(frozen=True)
class GroupReport:
    """The outcome of one requested group: applied or not, and why; held-out gains in whitened
    cost units (positive: the group lowers the cost of the data it was not fitted on)."""

    group: str
    applied: bool
    reason: str
    heldout_gain: float = float("nan")  # both folds, scaled to the whole log's readings
    heldout_gain_folds: tuple = (float("nan"), float("nan"))
    fold_values: tuple = ()  # (A values, B values) SI


@dataclass(frozen=True, eq=False)
class SelfCalibration:
    """What :func:`self_calibrate` returns.

    ``calibration``: the calibration to apply (only the applied groups ``estimated``; every other
    parameter at its prior value and std). ``groups``: one :class:`GroupReport` per requested
    group. ``stop_reason``: the final solve's (or why nothing was solved). ``staged``: the
    global (stage 2-3) estimates of fold A and B (P,) each, SI. ``info``: provenance.
    """

    calibration: Calibration
    groups: tuple
    stop_reason: str
    converged: bool
    staged: tuple = ()
    info: dict = field(default_factory=dict)

    @property
    def applied(self) -> tuple:
        return tuple(g.group for g in self.groups if g.applied)

    def lines(self) -> list[str]:
        """One line per group, for the command line."""
        out = []
        for g in self.groups:
            gain = "" if not np.isfinite(g.heldout_gain) else f"held-out gain {g.heldout_gain:+.4g}; "
            out.append(f"  {g.group:13s} {'applied' if g.applied else 'NOT applied'}: {gain}{g.reason}")
        return out


def heldout_folds(t: np.ndarray, block_s: float) -> np.ndarray:
    """Fold (0 or 1) of every row: interleaved time blocks of ``block_s``."""
    t = np.asarray(t, dtype=float)
    return (np.floor((t - t[0]) / block_s).astype(np.int64) % 2).astype(np.int8)


def delay_search(t, readings: np.ndarray, reference: np.ndarray, rows: np.ndarray, *, angles: bool = True,
                 max_delay_s: float = 0.05, step: int = 1) -> tuple[float, np.ndarray, np.ndarray]:
    """Global 1-D search of a stream's latency d: readings z (N, k) (NaN where the stream has
    none) against a reference (N, k) of what the other sensors say the stream should read at
    each row (NaN where unknown), with z(t) = ref(t - d) + a constant per channel.

    Every whole-row lag L within +-``max_delay_s`` is tried: each reading on row i (of ``rows``)
    is compared with the reference on row i - L, where both exist (a sparse stream on its
    own readings, a sparse reference on its own rows; nothing is interpolated and no NaN
    spreads). The cost of a lag is the Huber cost (k = 4, one robust scale per channel fixed
    over the lags) of the residuals minus their per-channel median, per compared pair. The
    best lag (of the cost smoothed over +-5 ms: each lag compares other pairs, so the cost's
    noise is independent per lag) is refined by the vertex of a least-squares parabola over
    +-10 ms, at least +-2 lags (the misfit of a delay error e is quadratic in e, rate^2 e^2,
    so the vertex is the delay also between rows). No interpolation matters: interpolating a noisy stream halves its noise
    variance half-way between samples, which pulled a 10 ms latency at 100 Hz to 5-8 ms.
    A grid search has no wrong local minimum. ``step``: the lags are whole multiples of
    ``step`` rows (the reference is then needed only on a grid of every ``step``-th row,
    :func:`search_grid`; the smoothing and the parabola keep their widths in seconds, at
    least +-2 lags). Returns (d (s), the lags (s), the cost per lag); d is NaN where fewer
    than 10 pairs could be compared, or where the least cost is at the edge of the range.
    """
    t = np.asarray(t, dtype=float)
    Zr = np.asarray(readings, dtype=float)
    H = np.asarray(reference, dtype=float)
    rows = np.asarray(rows, dtype=bool)
    N = t.size
    dt = float(np.median(np.diff(t))) if N > 1 else 0.0
    step = max(1, int(step))
    if not dt > 0:
        return float("nan"), np.zeros(0), np.zeros(0)
    L = max(2, int(np.ceil(max_delay_s / (step * dt) - 1e-9)))
    lags = np.arange(-L, L + 1) * step
    k = Zr.shape[1]
    idx = [np.flatnonzero(np.isfinite(Zr[:, c]) & rows) for c in range(k)]

    def residuals(lag):
        out = []
        for c in range(k):
            i = idx[c]
            i = i[(i - lag >= 0) & (i - lag < N)]
            r = Zr[i, c] - H[i - lag, c]
            r = r[np.isfinite(r)]
            out.append(wrap_angle(r) if angles else r)
        return out

    def costs(scale, kk):
        out = np.full(lags.size, np.nan)
        for li, lag in enumerate(lags):
            total, count = 0.0, 0
            for c, r in enumerate(residuals(lag)):
                if r.size < 10:
                    continue
                e = (r - np.median(r)) / scale[c]
                a = np.abs(e)
                total += float(np.where(a <= kk, 0.5 * e * e, kk * a - 0.5 * kk ** 2).sum())
                count += r.size
            out[li] = total / count if count >= 10 else np.nan
        return out

    def scales(lag):
        sc = []
        for r in residuals(lag):
            med = np.median(r) if r.size else 0.0
            s_ = 1.4826 * np.median(np.abs(r - med)) if r.size else 1.0
            sc.append(s_ if s_ > 0 else 1.0)
        return sc

    cost = costs(scales(0), 1e6)  # least squares, then Huber at the scale of the best lag
    if not np.isfinite(cost).any():
        return float("nan"), lags * dt, cost
    best = int(lags[np.nanargmin(cost)])
    cost = costs(scales(best), 4.0)
    if not np.isfinite(cost).any():
        return float("nan"), lags * dt, cost
    # each lag compares other pairs, so the cost has independent noise per lag: at 1 kHz the
    # curvature between neighbouring lags (1 ms) is below that noise. The minimum of the cost
    # smoothed over +-5 ms, then a least-squares parabola over +-10 ms (at least +-2 lags)
    fin = np.isfinite(cost)
    lag_dt = step * dt
    w = max(1, int(round(0.005 / lag_dt)))
    ker = np.ones(2 * w + 1)
    sm = np.convolve(np.where(fin, cost, 0.0), ker, mode="same") / np.maximum(
        np.convolve(fin.astype(float), ker, mode="same"), 1e-300)
    sm[~fin] = np.nan
    i = int(np.nanargmin(sm))
    half = max(2, int(round(0.010 / lag_dt)))
    sel = np.flatnonzero(fin & (np.abs(np.arange(lags.size) - i) <= half))
    d = float(lags[i])
    if sel.size >= 3:
        a2, a1, _ = np.polyfit(lags[sel].astype(float), cost[sel], 2)
        if a2 > 0:
            d = float(np.clip(-a1 / (2.0 * a2), lags[sel[0]], lags[sel[-1]]))
    fl = lags[fin]
    if d <= fl[0] + 0.5 * step or d >= fl[-1] - 0.5 * step:
        # the least cost at the edge of the range is no minimum (the driven regime's slow
        # motion: 50 ms in one fold, -17 ms in the other, the truth 10 ms); the refinement
        # then starts at the prior
        return float("nan"), lags * dt, cost
    return d * dt, lags * dt, cost


def search_grid(readings: np.ndarray, n_rows: int, budget: int) -> tuple[int, np.ndarray]:
    """Rows of the global stages: a grid of every ``step``-th row (phase r0) with at most
    ``budget`` rows, chosen (step from ceil(N / budget) to 4x that, every phase) to hold the
    most rows with a reading (``readings`` (N,) bool: the AHRS's). An AHRS at 100 Hz in a
    1 kHz log of 30 s: step 10 on the AHRS's own rows, 3,000 rows instead of 30,001; a
    reading every row: every k-th row. The lags of :func:`delay_search` are multiples of the
    step, so the reference is needed on the grid only. Returns (step, grid rows)."""
    N = int(n_rows)
    r = np.flatnonzero(np.asarray(readings, dtype=bool))
    s0 = max(1, int(np.ceil(N / max(int(budget), 1))))
    if s0 == 1 or r.size == 0:
        return s0, np.arange(0, N, s0)
    best = (-1, s0, 0)
    for s_ in range(s0, 4 * s0 + 1):
        counts = np.bincount(r % s_, minlength=s_)
        k = int(np.argmax(counts))
        if counts[k] > best[0]:
            best = (int(counts[k]), s_, k)
    _, step, r0 = best
    return step, np.arange(r0, N, step)


def _mounting(R_ref: np.ndarray, R_meas: np.ndarray) -> np.ndarray:
    """Robust chordal mean of R_ref^T R_meas (K, 3, 3) as a rotation vector (Huber-weighted,
    3 rounds)."""
    from cablepose.models.lie import so3_log

    M = np.einsum("kji,kjl->kil", R_ref, R_meas)
    w = np.ones(M.shape[0])
    Rm = np.eye(3)
    for _ in range(3):
        U, _, Vt = np.linalg.svd(np.einsum("k,kij->ij", w, M))
        D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
        Rm = U @ D @ Vt
        ang = np.linalg.norm(so3_log(np.einsum("ji,kjl->kil", Rm, M)), axis=1)
        s = 1.4826 * np.median(ang) + 1e-12
        w = np.where(ang <= _HUBER_K * s, 1.0, _HUBER_K * s / np.maximum(ang, 1e-300))
    return so3_log(Rm[None])[0]


def _with(c0: np.ndarray, c_src: np.ndarray, groups, n: int) -> np.ndarray:
    out = np.array(c0, dtype=float, copy=True)
    sl = group_slices(n)
    for g in groups:
        out[sl[g]] = c_src[sl[g]]
    return out


def _cal(n, value, prior: Calibration) -> Calibration:
    v = np.asarray(value, dtype=float)
    return Calibration(n, v, prior.prior_std.copy(), np.zeros(v.size, bool), prior.prior_value.copy(),
                       prior.prior_std.copy(), {})


class _Scorer:
    """Held-out cost of a calibration value on the rows of one fold: per-sample poses solved
    with the calibration (Huber k = 3 on the whitened residuals), cost per reading."""

    def __init__(self, robot, t, Z, X0, ok, halfwidth_s):
        self.robot, self.t, self.Z, self.halfwidth_s = robot, t, Z, halfwidth_s
        Xs = np.where(ok[:, None], X0, 0.0)
        self.R0, self.p0 = rotation_from_rpy(Xs[:, 3:]), Xs[:, :3].copy()
        self.ok = ok
        self.pr = default_prior(robot)

    def warm_start(self, xyz_rpy: np.ndarray) -> None:
        """Start the next solves at these poses (rows of ``ok`` with finite poses)."""
        X = np.asarray(xyz_rpy, dtype=float)
        good = self.ok & np.isfinite(X).all(axis=1)
        self.R0[good] = rotation_from_rpy(X[good, 3:])
        self.p0[good] = X[good, :3]

    def __call__(self, c: np.ndarray, rows: np.ndarray) -> tuple:
        use = rows & self.ok
        Zs = shift_delayed_streams(self.robot, self.t, self.Z, c)[0]
        use = use & (np.isfinite(Zs).sum(axis=1) >= 7)
        # Gauss-Newton over the poses alone, warm-started from the last solve of these rows
        _, R, p, cost, _, _ = solve_calibration(self.robot, self.t, self.Z, self.R0, self.p0, np.asarray(c, float), use,
                                     np.zeros(0, dtype=int), self.pr, self.halfwidth_s, _HUBER_K, 10, 1e-3)
        self.R0, self.p0 = np.where(use[:, None, None], R, self.R0), np.where(use[:, None], p, self.p0)
        count = int(np.isfinite(Zs[use]).sum())
        # each row's share of the cost (the same robust whitened residuals at the solved poses),
        # for the blocks' gains of the significance test
        c_ = np.asarray(c, float)
        Zn, shift, F = shift_delayed_streams(self.robot, self.t, self.Z, c_, noise=True)
        rates = reading_rates(self.robot, self.t, R, p, c_, use, self.halfwidth_s)
        e, mask, _, _, _ = whitened_residuals(self.robot, self.t, Zn, R, p, c_ - shift, use, rates, False, F)
        row_cost = np.where(mask, _huber(e, _HUBER_K)[0], 0.0).sum(axis=1)
        return float(cost), count, row_cost, mask.sum(axis=1)


def _stage(robot, t, Z, sensors, requested, prior, rows, X_sl, halfwidth_s, max_delay_s,
           grid=None, step=1) -> tuple[np.ndarray, dict]:
    """Stages 2-3 on one fold's rows: delays by global search, mounting, swivel offsets, on
    the rows of ``grid`` (every ``step``-th row, :func:`search_grid`; None = every row), where
    the reference poses ``X_sl`` (N, 6; NaN elsewhere) were solved. Returns the staged
    calibration value (P,) and notes."""
    n = robot.n_cables
    sl = group_slices(n)
    ch = robot.channel_slices()
    c = prior.prior_value.copy()
    notes: dict = {}
    on_grid = np.zeros(t.size, bool)
    on_grid[np.arange(t.size) if grid is None else grid] = True
    rows = rows & on_grid
    have_ref = X_sl is not None
    if "imu_delay" in requested and have_ref:
        d, _, _ = delay_search(t, Z[:, ch["i"]], X_sl[:, 3:], rows, max_delay_s=max_delay_s, step=step)
        if np.isfinite(d):
            c[sl["imu_delay"]] = d
        notes["imu_delay_search_s"] = d
    if "imu" in requested and have_ref:
        # the AHRS readings at their reading time against the reference attitude at t - d
        d = float(c[sl["imu_delay"]][0])
        ia = np.flatnonzero(np.isfinite(Z[:, ch["i"]]).all(axis=1) & rows)
        f = np.isfinite(X_sl).all(axis=1)
        if ia.size >= 10 and f.sum() >= 2:
            tq = t[ia] - d
            ref = np.stack([np.interp(tq, t[f], np.unwrap(X_sl[f, 3 + k])) for k in range(3)], axis=1)
            inside = (tq >= t[f][0]) & (tq <= t[f][-1])
            if inside.sum() >= 10:
                c[sl["imu"]] = _mounting(rotation_from_rpy(ref[inside]), rotation_from_rpy(Z[ia[inside]][:, ch["i"]]))
    need_li = ("swivel_delay" in requested or "swivels" in requested) and "l" in sensors and "i" in sensors
    if need_li:
        c_li = c.copy()
        c_li[sl["swivel_delay"]] = 0.0
        Zc = apply_calibration(robot, t, Z, _cal(n, c_li, prior))
        Zc[:, ch["s"]] = np.nan
        g = np.flatnonzero(on_grid)
        X_li = np.full((t.size, 6), np.nan)
        Xg, ok_li = initial_poses(robot, t[g], Zc[g], "li", np.zeros_like(c), halfwidth_s, None)
        X_li[g] = np.where(ok_li[:, None], Xg, np.nan)
        f = np.isfinite(X_li).all(axis=1)
        if f.sum() >= 10:
            H = np.full((t.size, n), np.nan)
            H[f] = static_model(robot, rotation_from_rpy(X_li[f, 3:]), X_li[f, :3], np.zeros_like(c),
                                jacobians=False)[0][:, ch["s"]]
            if "swivel_delay" in requested:
                d, _, _ = delay_search(t, Z[:, ch["s"]], H, rows, max_delay_s=max_delay_s, step=step)
                if np.isfinite(d):
                    c[sl["swivel_delay"]] = d
                notes["swivel_delay_search_s"] = d
            if "swivels" in requested:
                Zs = shift_delayed_streams(robot, t, Z, c)[0][:, ch["s"]]
                r = wrap_angle(Zs - H)
                r[~rows] = np.nan
                for k in range(n):
                    rk = r[:, k][np.isfinite(r[:, k])]
                    if rk.size >= 10:
                        c[sl["swivels"].start + k] = float(np.median(rk))
    return c, notes


def stuck_swivels(robot: Robot, Z: np.ndarray) -> np.ndarray:
    """(N, n) bool: swivel readings equal to the same channel's previous reading (the row before).

    A pulley that sticks (friction at low tension, SPEC section 10: swivel errors 2-4x larger
    below 30 N) holds its reading while the cable turns, until the error breaks it loose: its
    error grows with the motion and lags it, which a latency fit takes for a time offset (on
    the 1 kHz swing with the AHRS at 100 Hz, realistic stiction pulled a 10 ms AHRS latency to
    9.24 ms; without these readings 9.93 ms). The self-calibration leaves them out; a reading
    held at a turning point is also left out, which costs little (it carries little of a
    latency's information). The estimators still use every reading."""
    S = np.asarray(Z, dtype=float)[:, robot.channel_slices()["s"]]
    out = np.zeros(S.shape, dtype=bool)
    if S.shape[0] > 1:
        out[1:] = np.isfinite(S[1:]) & (S[1:] == S[:-1])
    return out


def model_error_floor(robot: Robot) -> np.ndarray:
    """(P,) the smallest std an applied offset or mounting is reported with: one reading's std
    of its channel (lengths, swivels) and the AHRS's declared bias level per axis (mounting).

    Model errors of about one reading's size do not average out and are not separable from a
    constant offset: cable stretch, pulley stiction, low-tension swivel errors (SPEC section 10:
    0.7-1.3 mm and 0.14-0.20 deg of residual at the truth), an AHRS bias. On the realistic 25 s
    swing with no swivel offsets, the swivel offsets came out at -0.06 deg with a white-noise
    std of 0.005 deg (12 std). Latencies: :data:`LATENCY_MODEL_ERROR_S` (the realistic errors
    alone, elastic cables and stiction with no latency, look like an AHRS latency of -1.2 ms on
    the 100 Hz swing; with a true 10 ms, 25 s swings gave 8.6-8.8 ms at a white-noise std of
    0.33 ms). Scales have no floor."""
    n = robot.n_cables
    sl = group_slices(n)
    ch = robot.channel_slices()
    out = np.zeros(3 * n + 5)
    std = np.asarray(robot.channel_std, dtype=float)
    out[sl["lengths"]] = std[ch["l"]]
    out[sl["swivels"]] = std[ch["s"]]
    bias = np.asarray(robot.channel_bias_std, dtype=float)[ch["i"]]
    out[sl["imu"]] = np.where(bias > 0, bias, std[ch["i"]])
    out[sl["imu_delay"]] = out[sl["swivel_delay"]] = LATENCY_MODEL_ERROR_S
    return out


def calibration_rows(robot: Robot, t, Z, sensors: str, max_rows: int) -> np.ndarray:
    """Row indices the refinement and the held-out check use: every row if there are at most
    ``max_rows``; else the rows with an AHRS reading (with ``i``), thinned by a whole stride
    to at most ``max_rows``."""
    N = int(np.asarray(t).size)
    if N <= max_rows:
        return np.arange(N)
    rows = np.arange(N)
    if "i" in sensors:
        att = np.isfinite(np.asarray(Z)[:, robot.channel_slices()["i"]]).all(axis=1)
        if att.sum() >= 50:
            rows = np.flatnonzero(att)
    stride = int(np.ceil(rows.size / max_rows))
    return rows[::stride]


def self_calibrate(robot: Robot, t, Z, *, sensors: str = "sli", groups=None, prior: Calibration | None = None,
                   progress=None, block_s: float | None = None, max_delay_s: float = 0.05,
                   max_iterations: int = 100, rate_halfwidth_s: float = 0.08,
                   max_rows: int = MAX_ROWS, tensions_n=None) -> SelfCalibration:
    """The validated, staged self-calibration of a log (:func:`_vector_self_calibrate`: the
    groups of the calibration vector), then, when ``groups`` asks for ``tensions``, the load-cell
    offsets from the log's raw tension readings ``tensions_n`` (N, n) (:func:`tension_group`).
    Their outcome is one more :class:`GroupReport`; the result goes to the calibration's info
    (``tension_offsets``: value, std, prior, prior_std, estimated; N)."""
    asked = parse_groups(SELF_CALIBRATION_GROUPS if groups is None else groups)
    vec = vector_groups(asked)
    kw = dict(sensors=sensors, prior=prior, progress=progress, block_s=block_s, max_delay_s=max_delay_s,
              max_iterations=max_iterations, rate_halfwidth_s=rate_halfwidth_s, max_rows=max_rows)
    if "tensions" not in asked:
        return _vector_self_calibrate(robot, t, Z, groups=vec, **kw)
    n = robot.n_cables
    t = np.asarray(t, dtype=float)
    if vec:
        res = _vector_self_calibrate(robot, t, Z, groups=vec, **kw)
    else:
        pr = default_prior(robot) if prior is None else prior
        cal0 = Calibration(n, pr.prior_value.copy(), pr.prior_std.copy(), np.zeros(3 * n + 5, bool),
                           pr.prior_value.copy(), pr.prior_std.copy(),
                           {"groups": [], "sensors": sensors, "source": "self-calibration", "samples_total": int(t.size),
                            "applied_groups": [], "not_applied": {}, "heldout_gain": {}})
        res = SelfCalibration(cal0, (), "no group of the calibration vector asked", True, (), cal0.info)
    say = progress if callable(progress) else (lambda msg: None)
    duration = float(t[-1] - t[0]) if t.size > 1 else 0.0
    block = float(block_s) if block_s else max(1.0, duration / 16.0)
    say("self-calibration: load-cell delay (tensions)")
    td = tension_delay_group(robot, t, Z, sensors, res.calibration, tensions_n, block)
    rep_d = GroupReport("tension_delay", td.applied, td.reason, td.heldout_gain, td.heldout_gain_folds,
                        ((td.fold_values[0],), (td.fold_values[1],)) if td.fold_values else ())
    timed = replace(robot, tension_delay_s=td.value()) if td.applied else robot
    say("self-calibration: load-cell offsets (tensions)")
    tc = tension_group(timed, t, Z, sensors, res.calibration, tensions_n, block, rate_halfwidth_s)
    rep = GroupReport("tensions", tc.applied, tc.reason, tc.heldout_gain, tc.heldout_gain_folds, tc.fold_values)
    info = dict(res.calibration.info)
    info["groups"] = list(info.get("groups") or []) + ["tensions"]
    info["tension_delay"] = {"value": [td.value()], "std": [td.std_s if td.applied else td.prior_std_s],
                             "prior": [td.prior_s], "prior_std": [td.prior_std_s], "estimated": [bool(td.applied)]}
    info["tension_delay_calibration"] = {"estimate_s": td.delay_s, "estimate_std_s": td.std_s,
                                         "heldout_t": td.heldout_t, "prior_chi2": td.prior_chi2, "rows": td.rows}
    info["heldout_gain"] = {**(info.get("heldout_gain") or {}), "tension_delay": td.heldout_gain}
    if td.applied:
        info["applied_groups"] = list(info.get("applied_groups") or []) + ["tension_delay"]
    else:
        info["not_applied"] = {**(info.get("not_applied") or {}), "tension_delay": td.reason}
    info["tension_offsets"] = {"value": tc.value().tolist(),
                               "std": (tc.std_n if tc.applied else tc.prior_std_n).tolist(),
                               "prior": tc.prior_n.tolist(), "prior_std": tc.prior_std_n.tolist(),
                               "estimated": [bool(tc.applied)] * n}
    info["tension_calibration"] = {"heldout_t": tc.heldout_t, "prior_chi2": tc.prior_chi2,
                                   "pose_noise_scale": tc.pose_noise_scale, "rows": tc.rows,
                                   "estimate_n": [float(v) for v in tc.offsets_n],
                                   "estimate_std_n": [float(v) for v in tc.std_n], **tc.nuisance}
    info["heldout_gain"] = {**(info.get("heldout_gain") or {}), "tensions": tc.heldout_gain}
    if tc.applied:
        info["applied_groups"] = list(info.get("applied_groups") or []) + ["tensions"]
    else:
        info["not_applied"] = {**(info.get("not_applied") or {}), "tensions": tc.reason}
    cal = replace(res.calibration, info=info)
    return SelfCalibration(cal, tuple(res.groups) + (rep_d, rep), res.stop_reason, res.converged, res.staged, info)


def tension_delay_group(robot: Robot, t, Z, sensors: str, calibration: Calibration, tensions_n, block_s: float,
                        poses=None):
    """The ``tensions`` group's delay (:func:`cablepose.calibration.tension_delay.calibrate_tension_delay`)
    at the smoother's poses (:func:`tension_delay_poses`; or ``poses`` (N, 6) given) on the readings
    with ``calibration`` applied; quasi-static samples are refused before the smoother runs.
    Returns its :class:`~cablepose.calibration.tension_delay.TensionDelayCalibration`."""
    t = np.asarray(t, dtype=float)
    if tensions_n is None or t.size < 20 or float(np.median(np.diff(t))) > _DELAY_SPACING_S:
        return calibrate_tension_delay(robot, t, tensions_n, np.full((t.size, 6), np.nan), block_s=block_s)
    X = tension_delay_poses(robot, t, Z, sensors, calibration) if poses is None else poses
    return calibrate_tension_delay(robot, t, np.asarray(tensions_n, dtype=float), X, block_s=block_s)


def tension_delay_poses(robot: Robot, t, Z, sensors: str, calibration: Calibration) -> np.ndarray:
    """(N, 6) the poses the tension delay is timed against: the smoother's (mode smooth's
    defaults, no tension rows) on the readings ``Z`` of ``sensors`` with ``calibration``
    applied; NaN where the smoother has no pose."""
    from cablepose.smoothing.smoother import smooth_trajectory  # GTSAM: loaded only for this group

    Zm = np.array(Z, dtype=float)
    Zm[:, ~sensor_mask(robot, sensors)] = np.nan
    Zc = apply_calibration(robot, np.asarray(t, dtype=float), Zm, calibration)
    sm = smooth_trajectory(robot, np.asarray(t, dtype=float), Zc, sensors=sensors)
    return np.where(sm.ok[:, None], sm.xyz_rpy, np.nan)


#: the rows of the tensions group's poses: about this spacing (s) (every k-th row of a 1 kHz log,
#: the AHRS's rows first)
TENSION_ROW_SPACING_S = 0.01


def tension_group(robot: Robot, t, Z, sensors: str, calibration: Calibration, tensions_n, block_s: float,
                  rate_halfwidth_s: float = 0.08):
    """The ``tensions`` group (:func:`cablepose.calibration.tension_offsets.calibrate_tension_offsets`)
    at per-sample poses solved on the readings with ``calibration`` applied (rows about
    :data:`TENSION_ROW_SPACING_S` apart). Returns its
    :class:`~cablepose.calibration.tension_offsets.TensionCalibration`."""
    n = robot.n_cables
    t = np.asarray(t, dtype=float)
    Zm = np.array(Z, dtype=float)
    Zm[:, ~sensor_mask(robot, sensors)] = np.nan
    if tensions_n is None:
        return calibrate_tension_offsets(robot, t, None, np.full((t.size, 6), np.nan), Zm, block_s=block_s)
    Zc = apply_calibration(robot, t, Zm, calibration)
    dt = float(np.median(np.diff(t))) if t.size > 1 else 1.0
    k = max(1, int(round(TENSION_ROW_SPACING_S / dt)))
    att = np.isfinite(Zc[:, robot.channel_slices()["i"]]).all(axis=1) if "i" in sensors else np.ones(t.size, bool)
    _, g = search_grid(att, t.size, int(np.ceil(t.size / k)))
    X, ok = initial_poses(robot, t[g], Zc[g], sensors, np.zeros(3 * n + 5), rate_halfwidth_s, _HUBER_K)
    X = np.where(ok[:, None], X, np.nan)
    return calibrate_tension_offsets(robot, t[g], np.asarray(tensions_n, dtype=float)[g], X, Zc[g], block_s=block_s)


def _vector_self_calibrate(robot: Robot, t, Z, *, sensors: str = "sli", groups=None, prior: Calibration | None = None,
                           progress=None, block_s: float | None = None, max_delay_s: float = 0.05,
                           max_iterations: int = 100, rate_halfwidth_s: float = 0.08,
                           max_rows: int = MAX_ROWS) -> SelfCalibration:
    """The validated, staged self-calibration of a log (module docstring): times ``t`` (N,),
    measurements ``Z`` (N, 2n+3) in channel order (not modified). ``groups``: requested groups
    (default :data:`SELF_CALIBRATION_GROUPS`); ``prior`` (default
    :func:`~cablepose.calibration.params.default_prior`); ``progress``: None or a callable
    taking a one-line message per stage. ``block_s``: held-out block length (default: the
    log's duration / 16, at least 1 s, so every fold has 8 blocks). ``max_rows``: rows of the
    refinements and held-out checks (:func:`calibration_rows`). Returns a
    :class:`SelfCalibration`; a group that fails any check stays at its prior."""
    # the compiled calibration model (numba, an optional heavy dependency: registered on import)
    import cablepose.solvers.kernels  # noqa: F401

    n = robot.n_cables
    t = np.asarray(t, dtype=float)
    Z0 = np.array(Z, dtype=float)
    if Z0.ndim != 2 or Z0.shape != (t.size, robot.n_channels):
        raise ValueError(f"measurements: expected shape ({t.size}, {robot.n_channels}), got {Z0.shape}")
    prior = default_prior(robot) if prior is None else prior
    requested = groups_for_sensors(parse_groups(SELF_CALIBRATION_GROUPS if groups is None else groups), sensors)
    order = tuple(g for g in STAGE_ORDER if g in requested)
    say = progress if callable(progress) else (lambda msg: None)
    Zm = Z0.copy()
    Zm[:, ~sensor_mask(robot, sensors)] = np.nan
    stuck = stuck_swivels(robot, Zm)
    Zm[:, robot.channel_slices()["s"]][stuck] = np.nan
    duration = float(t[-1] - t[0]) if t.size else 0.0
    block = float(block_s) if block_s else max(1.0, duration / 16.0)
    nblocks = int(np.floor(duration / block)) + 1 if t.size else 0
    info = {"groups": list(requested), "sensors": sensors, "block_s": block, "source": "self-calibration",
            "samples_total": int(t.size), "stuck_swivel_readings": int(stuck.sum())}

    def nothing(reason):
        rep = tuple(GroupReport(g, False, reason) for g in order)
        cal = Calibration(n, prior.prior_value.copy(), prior.prior_std.copy(), np.zeros(3 * n + 5, bool),
                          prior.prior_value.copy(), prior.prior_std.copy(), {**info, "stop_reason": reason,
                                                                              "heldout_gain": {}})
        return SelfCalibration(cal, rep, reason, False, (), info)

    if not order:
        return nothing("no group to calibrate with these sensors")
    if t.size < 50 or nblocks < MIN_BLOCKS:
        return nothing(f"log too short for a held-out check ({t.size} rows, {nblocks} blocks of {block:.3g} s; "
                       f"needs {MIN_BLOCKS} blocks)")
    fold = heldout_folds(t, block)
    say("self-calibration: reference poses")
    # the global stages on a grid of every step-th row (at most 1.5 max_rows; the AHRS's own
    # rows where it is sparse): their lags are multiples of the step
    ia = robot.channel_slices()["i"]
    att = np.isfinite(Zm[:, ia]).all(axis=1) if "i" in sensors else np.ones(t.size, bool)
    step, grid = search_grid(att, t.size, int(1.5 * max_rows))
    info["global_stage_rows"] = int(grid.size)
    info["global_stage_step_s"] = float(step * np.median(np.diff(t)))
    X_sl = None
    if "s" in sensors and "l" in sensors and ("imu_delay" in requested or "imu" in requested):
        Zsl = Zm[grid].copy()
        Zsl[:, ia] = np.nan
        # per-sample DK on lengths and swivels: its attitude is poor (degrees) but unbiased in time;
        # every finite pose counts (DK's "ok" also asks for cm accuracy)
        X_sl = np.full((t.size, 6), np.nan)
        X_sl[grid] = initial_poses(robot, t[grid], Zsl, "sl", prior.prior_value, rate_halfwidth_s, None)[0]
    staged = []
    for f in (0, 1):
        say(f"self-calibration: fold {'AB'[f]}: global delay search, mounting, offsets")
        c_st, notes = _stage(robot, t, Zm, sensors, requested, prior, fold == f, X_sl, rate_halfwidth_s,
                             max_delay_s, grid, step)
        staged.append(c_st)
        info[f"stage_fold_{'AB'[f]}"] = {k: float(v) for k, v in notes.items()}
    # a time offset whose global search found no minimum inside +-max_delay_s in a fold is not
    # determined by this log: it is held at its prior, not refined from nowhere (the driven
    # regime's slow motion: 10 deg/s against 3-7 deg of DK attitude noise; from 0 the
    # refinement wandered to 43-51 ms and stopped at its iteration limit)
    no_minimum = {}
    for g in ("imu_delay", "swivel_delay"):
        found = [info.get(f"stage_fold_{F}", {}).get(f"{g}_search_s") for F in "AB"]
        if g in order and any(v is not None and not np.isfinite(v) for v in found):
            no_minimum[g] = ("not determined: the global search found no minimum within "
                             f"+-{1e3 * max_delay_s:g} ms in fold " +
                             " and ".join(F for F, v in zip("AB", found) if v is not None and not np.isfinite(v)))
    # the refinements and held-out checks on at most max_rows rows (the global stages above ran
    # on every row): the rows with an AHRS reading first (a sparse AHRS in a 1 kHz log), then
    # every k-th of them
    keep = calibration_rows(robot, t, Zm, sensors, max_rows)
    info["samples_calibration"] = int(keep.size)
    blk = np.floor((t - t[0]) / block).astype(np.int64)[keep]
    t_all, Z_all = t, Zm
    t, Zm, fold = t[keep], Zm[keep], fold[keep]
    X0, ok0 = initial_poses(robot, t, Zm, sensors, prior.prior_value, rate_halfwidth_s, _HUBER_K)
    # each fold's refinements and held-out scores run on that fold's rows and a margin (the rate
    # stencil and the re-timing's reach; the margin's readings are NaN in a refinement, so that it
    # fits its own fold only): half the rows of the whole-log arrays
    dt_k = float(np.median(np.diff(t))) if t.size > 1 else 1.0
    margin = 2 * max(1, int(round(rate_halfwidth_s / (2.0 * dt_k)))) + int(np.ceil(max_delay_s / dt_k)) + 2
    sub = [np.flatnonzero(_dilate(fold == f, margin)) for f in (0, 1)]
    scorers = [_Scorer(robot, t[sub[g]], Zm[sub[g]], X0[sub[g]], ok0[sub[g]], rate_halfwidth_s) for g in (0, 1)]

    scored: dict = {}
    scorers_of = {"all": scorers}

    def score_full(c, g, which="all"):
        key = (g, which, np.asarray(c, dtype=float).tobytes())
        if which not in scorers_of:  # the lengths and swivels alone (the AHRS left out)
            Zsl = Zm.copy()
            Zsl[:, robot.channel_slices()["i"]] = np.nan
            scorers_of[which] = [_Scorer(robot, t[sub[h]], Zsl[sub[h]], X0[sub[h]], ok0[sub[h]], rate_halfwidth_s)
                                 for h in (0, 1)]
        if key not in scored:
            scored[key] = scorers_of[which][g](c, fold[sub[g]] == g)
        return scored[key]

    def score(c, g, which="all"):
        """Held-out cost (and readings) of calibration value c on fold g's rows (each value
        scored once: the check below asks for the same calibration with every group)."""
        return score_full(c, g, which)[:2]

    def block_gains(c_without, c_with, g, which="all"):
        """The held-out gain of c_with over c_without in each time block of fold g (whitened
        cost units, per block's readings as in the fold's total)."""
        _, _, r0, k0 = score_full(c_without, g, which)
        _, _, r1, k1 = score_full(c_with, g, which)
        b = blk[sub[g]]
        own = fold[sub[g]] == g
        out = []
        for j in np.unique(b[own]):
            m = own & (b == j)
            n0, n1 = float(k0[m].sum()), float(k1[m].sum())
            if n0 >= 1 and n1 >= 1:
                out.append((r0[m].sum() / n0 - r1[m].sum() / n1) * n0)
        return out

    sl = group_slices(n)
    # joint refinement of the requested groups on each fold, from the staged start. A group the
    # folds cannot determine jointly with the others is held at its prior and the rest refined
    # again, until every group left is determined, along two paths: (a) drop the group with the
    # worst marginal std against its limit; (b) stage priority: while a group is undetermined,
    # drop the last-stage group (the offsets before the rotation before the delays). Locked
    # winches: (b) drops the length offsets, nearly confounded with the poses, and then the
    # swivel offsets that take the mounting's information; large real offsets: (a) keeps them.
    # Of the two end sets the one with the lower held-out cost is kept.
    names = parameter_names(n)

    def refine(active):
        out = []
        for f in (0, 1):
            sf = sub[f]
            rows = fold[sf] == f
            say(f"self-calibration: fold {'AB'[f]}: joint Levenberg-Marquardt refinement of {', '.join(active)}")
            Zf = Zm[sf].copy()
            Zf[~rows] = np.nan
            out.append(calibrate(robot, t[sf], Zf, sensors=sensors, groups=tuple(active), prior=prior,
                                 initial_value=_with(prior.prior_value, staged[f], active, n),
                                 initial_xyz_rpy=np.where((rows & ok0[sf])[:, None], X0[sf], np.nan), method="lm",
                                 max_iterations=max_iterations, rate_halfwidth_s=rate_halfwidth_s,
                                 joint_start=True))
        return out

    def ratios(results, active):
        out = {}
        for g in active:
            ratio = 0.0
            for res in results:
                i = res.calibration.info
                for j in range(sl[g].start, sl[g].stop):
                    r_ = i["marginal_std"][names[j]] / i["limit"][names[j]]
                    if not res.calibration.estimated[j]:
                        r_ = max(r_, 1.0 + 1e-9)
                    ratio = max(ratio, r_)
            out[g] = ratio
        return out

    cache: dict = {}

    def path(rule):
        why = {g: ([no_minimum[g]] if g in no_minimum else []) for g in order}
        active = [g for g in order if g not in no_minimum]
        results: list = []
        while active:
            key = tuple(active)
            if key not in cache:
                cache[key] = refine(active)
            results = cache[key]
            bad = [f for f in (0, 1) if not results[f].calibration.info.get("converged", True)]
            if bad:
                # not converged: nothing of it is used. The time offsets (whose rates are
                # re-linearized every iteration) are held first, then the last stage's group,
                # and the rest refined again (the driven regime: the AHRS latency and mounting
                # together hit the iteration limit in one fold; the mounting alone converges)
                stop = "; ".join(f"fold {'AB'[f]}: {results[f].stop_reason}" for f in bad)
                delays = [g for g in active if g.endswith("_delay")]
                drop = delays[0] if delays else active[-1]
                why[drop].append(f"its refinement did not converge ({stop}; jointly with "
                                 f"{', '.join(g for g in active if g != drop) or 'nothing else'})")
                active = [g for g in active if g != drop]
                results = []
                continue
            r = ratios(results, active)
            undetermined = [g for g in active if r[g] > 1.0]
            if not undetermined:
                break
            drop = max(undetermined, key=lambda g: r[g]) if rule == "worst" else active[-1]
            others = [g for g in active if g != drop]
            why[drop].append(f"unobservable ({r[drop]:.3g} x its std limit, jointly with "
                             f"{', '.join(others) or 'nothing else'})" if r[drop] > 1.0 else
                             f"held at its prior: with it free, {', '.join(undetermined)} could not be determined")
            active = others
        return active, results, why

    try:
        paths = [path("worst"), path("stage")]
    except ValueError as exc:
        return nothing(f"calibration: {exc}")

    def heldout_total(active, results):
        if not active:
            return 0.0
        tot = 0.0
        for f in (0, 1):
            raw_f = _raw_value(results[f])
            c0, k0 = score(prior.prior_value.copy(), 1 - f)
            c1, k1 = score(_with(prior.prior_value, raw_f, active, n), 1 - f)
            tot += (c0 / max(k0, 1) - c1 / max(k1, 1)) * max(k0, 1)
        return tot

    def warm(results):
        """Per-row poses of the refinements (each fold's on its own rows), X0 elsewhere: the
        held-out scores and the final solve start there (fewer Gauss-Newton iterations to the
        same minimum)."""
        X = X0.copy()
        for f, res in enumerate(results):
            own = fold[sub[f]] == f
            Xf = res.xyz_rpy
            good = own & np.isfinite(Xf).all(axis=1) & ok0[sub[f]]
            X[sub[f][good]] = Xf[good]
        return X

    def warm_scorers(results):
        if not results:
            return
        X = warm(results)
        for g in (0, 1):
            scorers[g].warm_start(X[sub[g]])

    if paths[0][0] != paths[1][0]:
        warm_scorers(paths[0][1] or paths[1][1])
        totals = [heldout_total(a, r) for a, r, _ in paths]
        info["elimination_paths"] = {"worst_std": [list(paths[0][0]), totals[0]],
                                     "stage_priority": [list(paths[1][0]), totals[1]]}
        active, results, why = paths[int(np.argmax(totals))]
    else:
        active, results, why = paths[0]
    raw = [_raw_value(r) for r in results] if results else [prior.prior_value.copy()] * 2
    warm_scorers(results)
    # held-out check, backwards through the stages (offsets first, the delays last): each group
    # of the kept set is set back to its prior and the other fold's cost compared
    kept = [g for g in order if not why[g]]
    # the mounting held at its prior because this log does not determine it: its prior error
    # stays in every AHRS reading, and offsets fitted with those readings can take it up (the
    # quasi-static raster with a -0.6 deg mounting the log does not determine: the length
    # offsets passed the held-out check at chi2 22 and the smoother came out 26 % worse). The
    # offsets must then also lower the held-out cost of the lengths and swivels alone
    mount_held = "imu" in order and "i" in sensors and bool(why["imu"])

    def heldout(g, which):
        """Each fold's estimate of ``g`` (with the kept groups) scored on the other fold: the
        two gains, the readings, and the gain's t over the held-out blocks."""
        gains, counts, bg = [], [], []
        for f in (0, 1):
            other = 1 - f
            c_with = _with(prior.prior_value, raw[f], kept, n)
            c_without = _with(prior.prior_value, raw[f], [h for h in kept if h != g], n)
            c1, k1 = score(c_with, other, which)
            c0, k0 = score(c_without, other, which)
            gains.append((c0 / max(k0, 1) - c1 / max(k1, 1)) * max(k0, 1))
            counts.append(k0)
            bg.extend(block_gains(c_without, c_with, other, which))
        bg_a = np.asarray(bg, dtype=float)
        t_gain = (float(bg_a.mean() / (bg_a.std(ddof=1) / np.sqrt(bg_a.size))) if bg_a.size >= 3 and bg_a.std(ddof=1) > 0
                  else float("nan"))
        return gains, counts, t_gain, bg_a.size

    gains_of: dict[str, tuple] = {}
    gain_t: dict[str, float] = {}
    for g in reversed(order):
        if g not in kept:
            continue
        gains, counts, t_gain, nb = heldout(g, "all")
        gains_of[g] = (gains, counts)
        gain_t[g] = t_gain
        k = sl[g].stop - sl[g].start
        if mount_held and g in ("swivels", "lengths", "scale") and min(gains) > 0 and t_gain >= MIN_GAIN_T:
            g_sl, _, t_sl, _ = heldout(g, "sl")
            info.setdefault("heldout_gain_sl", {})[g] = [float(sum(g_sl)), t_sl]
            if min(g_sl) <= 0 or sum(g_sl) <= k or not t_sl >= MIN_GAIN_T:
                why[g].append(f"confounded with the AHRS mounting, which this log does not determine: held at its "
                              f"prior, its error is what the group fits (without the AHRS, held-out gain folds "
                              f"{g_sl[0]:+.3g}, {g_sl[1]:+.3g}, t = {t_sl:.3g})")
                kept.remove(g)
                continue
        total = float(sum(gains))
        per_reading = total / max(sum(counts), 1)
        va, vb = raw[0][sl[g]], raw[1][sl[g]]
        sa = np.sqrt(np.clip(np.diag(results[0].covariance)[sl[g]], 0.0, None))
        sb = np.sqrt(np.clip(np.diag(results[1].covariance)[sl[g]], 0.0, None))
        if min(gains) <= 0 or total <= k:
            why[g].append(f"does not lower the held-out cost enough (folds {gains[0]:+.3g}, {gains[1]:+.3g}; "
                          f"needs > 0 each and > {k} in total)")
        elif not t_gain >= MIN_GAIN_T:
            why[g].append(f"the held-out gain is not significant (t = {t_gain:.3g} over {nb} held-out "
                          f"blocks, needs {MIN_GAIN_T:g})")
        elif per_reading < MIN_GAIN_PER_READING:
            why[g].append(f"too small an effect to tell from model error (held-out gain {per_reading:.2g} per "
                          f"reading, needs {MIN_GAIN_PER_READING:g})")
        elif np.any(np.abs(va - vb) > 3.0 * np.sqrt(sa ** 2 + sb ** 2)):
            why[g].append("confounded: the two folds' estimates disagree beyond 3 std (model error the group "
                          "would absorb)")
        if why[g]:
            kept.remove(g)
    total_rows = int(ok0.sum())
    rows_other = sum(int((ok0 & (fold != f)).sum()) for f in (0, 1))
    reports = []
    for g in order:
        gains = gains_of.get(g, ((float("nan"), float("nan")), (0, 0)))[0]
        gain = float(sum(gains)) * total_rows / max(rows_other, 1)
        reports.append(GroupReport(g, g in kept, "; ".join(why[g]) if why[g] else
                                   "lowers the held-out cost in both folds", gain,
                                   (float(gains[0]), float(gains[1])),
                                   (raw[0][sl[g]].tolist(), raw[1][sl[g]].tolist())))
    info["heldout_gain"] = {r.group: r.heldout_gain for r in reports}
    info["heldout_gain_t"] = dict(gain_t)
    from scipy.special import chdtri  # scipy's import is deferred to the solve, as in startup.py

    floor = model_error_floor(robot)
    info["prior_chi2"] = {}
    while True:
        accepted = [r.group for r in reports if r.applied]
        info["applied_groups"] = list(accepted)
        info["not_applied"] = {r.group: r.reason for r in reports if not r.applied}
        if not accepted:
            cal = Calibration(n, prior.prior_value.copy(), prior.prior_std.copy(), np.zeros(3 * n + 5, bool),
                              prior.prior_value.copy(), prior.prior_std.copy(),
                              {**info, "stop_reason": "no group passed the held-out check"})
            return SelfCalibration(cal, tuple(reports), "no group passed the held-out check", True,
                                   tuple(staged), info)
        current = [_with(prior.prior_value, raw[f], accepted, n) for f in (0, 1)]
        say(f"self-calibration: final joint solve of {', '.join(accepted)}")
        start = 0.5 * (current[0] + current[1])
        res = calibrate(robot, t, Zm, sensors=sensors, groups=tuple(accepted), prior=prior, initial_value=start,
                        initial_xyz_rpy=np.where(ok0[:, None], warm(results), np.nan), method="lm",
                        max_iterations=max_iterations, rate_halfwidth_s=rate_halfwidth_s, joint_start=True)
        cal = res.calibration
        converged = bool(cal.info.get("converged", True))
        est = cal.estimated.copy()
        std = cal.std.copy()
        # the std holds the white-noise std and what the two folds disagree on (model error
        # that follows the motion of each fold's blocks: independent of the noise, so the two
        # add), and is at least the model-error floor
        spread = 0.5 * np.abs(current[0] - current[1])
        std[est] = np.hypot(std[est], spread[est])
        std_data = std.copy()  # what this log says (noise and fold disagreement), for the significance
        std[est] = np.maximum(std[est], floor[est])
        if "imu" in accepted and X_sl is not None:
            # an AHRS bias that drifts through the log (the realistic AHRS: 0.024 deg/min of yaw,
            # 1.5 deg over the hour-long raster) moves the mounting in time, and the interleaved
            # folds share it: the halves of the log do not. The mounting's std is at least the
            # difference of the first and second half's estimates (on the raster the yaw was
            # 1.8-4.2 of its std from the truth without it). Only the reported std: the
            # chi-square against the prior above uses the noise and the folds
            halves = _mounting_halves(robot, t_all, Z_all, X_sl, float(cal.value[sl["imu_delay"]][0]))
            if halves is not None:
                info["mounting_halves_spread_deg"] = [float(v) for v in np.rad2deg(halves)]
                info["mounting_std_data_deg"] = [float(v) for v in np.rad2deg(std_data[sl["imu"]])]
                m = sl["imu"]
                std[m] = np.where(est[m], np.maximum(std[m], halves), std[m])
        rep2, refused = [], False
        for r in reports:
            if r.applied and (not converged or not np.all(est[sl[r.group]])):
                r = replace(r, applied=False, reason="the final joint solve " +
                            ("did not converge" if not converged else "found it unobservable"))
            elif r.applied:
                # a value within its own std (the noise's and what the folds disagree on) of
                # the prior is no evidence of a calibration: applied, it is as likely to hurt
                # as to help
                g = r.group
                zz = (cal.value[sl[g]] - prior.prior_value[sl[g]]) / std_data[sl[g]]
                chi2 = float(zz @ zz)
                need = float(chdtri(zz.size, PRIOR_SIGNIFICANCE))
                info["prior_chi2"][g] = chi2
                if not chi2 >= need:
                    r = replace(r, applied=False, reason=(
                        f"not distinguishable from its prior: chi2 {chi2:.3g} of its {zz.size} parameter(s) "
                        f"against the prior over their std (fold disagreement included), needs {need:.3g} "
                        f"(p = {PRIOR_SIGNIFICANCE:g})"))
                    refused = True
            rep2.append(r)
        if refused and any(r.applied for r in rep2):
            reports = rep2  # solve again with the groups left
            continue
        break
    keep = np.zeros(est.size, bool)
    for r in rep2:
        if r.applied:
            keep[sl[r.group]] = True
    value = np.where(keep, cal.value, prior.prior_value)
    std = np.where(keep, std, prior.prior_std)
    info.update({k: v for k, v in cal.info.items() if k not in ("groups", "source", "samples_total")})
    info["applied_groups"] = [r.group for r in rep2 if r.applied]
    info["not_applied"] = {r.group: r.reason for r in rep2 if not r.applied}
    info["fold_spread"] = {nm: float(s) for nm, s, k in zip(parameter_names(n), spread, keep) if k}
    out = Calibration(n, value, std, keep, prior.prior_value.copy(), prior.prior_std.copy(), info)
    return SelfCalibration(out, tuple(rep2), res.stop_reason, converged, tuple(staged), info)


def _mounting_halves(robot: Robot, t, Z, X_ref, delay_s: float):
    """The difference (3,) rad of the AHRS mounting estimated on the first and on the second
    half of the log (a bias drifting linearly by D through the log: the halves differ by D/2,
    and one constant is D/2 from the bias at either end of the log) (robust chordal mean of R_ref^T R_ahrs, the reference attitude
    ``X_ref`` (N, 6; NaN where not solved) at t - ``delay_s``); None with too few readings."""
    ch = robot.channel_slices()
    A = np.asarray(Z, dtype=float)[:, ch["i"]]
    f = np.isfinite(X_ref).all(axis=1)
    if f.sum() < 20:
        return None
    tq = t - delay_s
    ia = np.flatnonzero(np.isfinite(A).all(axis=1) & (tq >= t[f][0]) & (tq <= t[f][-1]))
    if ia.size < 20:
        return None
    ref = np.stack([np.interp(tq[ia], t[f], np.unwrap(X_ref[f, 3 + k])) for k in range(3)], axis=1)
    mid = 0.5 * (t[0] + t[-1])
    est = []
    for part in (t[ia] < mid, t[ia] >= mid):
        if part.sum() < 10:
            return None
        est.append(_mounting(rotation_from_rpy(ref[part]), rotation_from_rpy(A[ia[part]])))
    return np.abs(est[0] - est[1])


def _dilate(mask: np.ndarray, k: int) -> np.ndarray:
    """``mask`` (N,) grown by ``k`` rows each side."""
    m = np.asarray(mask, dtype=bool)
    if k <= 0 or m.size == 0:
        return m.copy()
    return np.convolve(m.astype(float), np.ones(2 * k + 1), mode="same") > 0.5


def _raw_value(res) -> np.ndarray:
    """A refinement's solved values (also where not estimated: the held-out check decides)."""
    return np.asarray(res.solved_value if res.solved_value is not None else res.calibration.value, dtype=float)


#: Shortest log (s) on which :func:`default_self_calibration` turns the self-calibration on:
#: 16 held-out blocks of at least 1.25 s.
DEFAULT_SELF_CALIBRATION_MIN_S = 20.0
#: Fewest rows on which :func:`default_self_calibration` turns it on: 16 held-out blocks of at
#: least about 60 rows (a 300-sample quasi-static raster over an hour is not calibrated by default).
DEFAULT_SELF_CALIBRATION_MIN_ROWS = 1000


#: Least attitude motion (rms rate of the AHRS readings, deg/s) for the default run: where an
#: uncalibrated 10 ms latency costs at least the AHRS's own noise (0.3 deg). Below it the
#: latency is not determined (driven regime, 10 deg/s: no minimum within +-50 ms) and the
#: mounting took model error on the quasi-static raster with nothing to calibrate (position
#: +4.8 % smooth, +11 % window); the swing (150-300 deg/s) is where the default run helps.
DEFAULT_SELF_CALIBRATION_MIN_RATE_DEG_S = 30.0


def attitude_rate_rms_deg_s(t, attitude_rpy) -> float:
    """RMS angular rate (deg/s) of an attitude stream (N, 3) rpy rad, NaN where it has no
    reading: differences over 0.1-0.2 s between the stream's own readings (a sparse or bursty
    AHRS; over one 10 ms row the difference of two readings with 0.3 deg of noise alone is
    40 deg/s). NaN with fewer than 10 such pairs."""
    t = np.asarray(t, dtype=float)
    A = np.asarray(attitude_rpy, dtype=float)
    ok = np.isfinite(A).all(axis=1)
    if ok.sum() < 11:
        return float("nan")
    ts, As = t[ok], np.unwrap(A[ok], axis=0)
    j = np.searchsorted(ts, ts + 0.1)
    i = np.flatnonzero(j < ts.size)
    j = j[i]
    dt = ts[j] - ts[i]
    use = dt <= 0.2
    if use.sum() < 10:
        return float("nan")
    w = (As[j[use]] - As[i[use]]) / dt[use, None]
    return float(np.rad2deg(np.sqrt(np.mean(np.sum(w * w, axis=1)))))


def default_self_calibration(t, sensors: str, mode: str, attitude_rpy=None) -> tuple[bool, str]:
    """Whether ``estimate --mode MODE`` self-calibrates by default (no ``--self-calibrate`` and
    no ``--calibration`` given), and why: (decision, one-line reason).

    Yes for the smoothers (``smooth``, ``window``) on logs of at least
    :data:`DEFAULT_SELF_CALIBRATION_MIN_S` and :data:`DEFAULT_SELF_CALIBRATION_MIN_ROWS` with
    the AHRS and the cables (``i`` with ``l`` and ``s``) that move: with ``attitude_rpy``
    (N, 3; the AHRS columns), an attitude rate of at least
    :data:`DEFAULT_SELF_CALIBRATION_MIN_RATE_DEG_S` rms. The groups are
    :data:`DEFAULT_RUN_GROUPS`. A smoother averages many rows, so an AHRS latency or mounting
    it does not model is its largest error (issue 18: 0.56 -> 0.14 cm, 1.45 -> 0.24 deg on the
    100 Hz swing), while the held-out check applies nothing where nothing is to be calibrated
    (docs/self_calibration.md has the measurements on every regime). No for the
    per-sample modes (``dk``, ``batch``): there one row's AHRS error is within its own noise,
    and their cost is a small multiple of the calibration's.
    """
    t = np.asarray(t, dtype=float)
    if mode not in DEFAULT_SELF_CALIBRATION_MODES:
        return False, f"mode {mode}: per-sample modes do not self-calibrate by default"
    if not ("i" in sensors and "l" in sensors and "s" in sensors):
        return False, f"sensors {sensors}: the default self-calibration needs the AHRS, lengths and swivels"
    duration = float(t[-1] - t[0]) if t.size > 1 else 0.0
    if t.size < DEFAULT_SELF_CALIBRATION_MIN_ROWS:
        return False, (f"log of {t.size} rows: fewer than {DEFAULT_SELF_CALIBRATION_MIN_ROWS}, too few for a "
                       "default held-out check")
    if duration < DEFAULT_SELF_CALIBRATION_MIN_S:
        return False, (f"log of {duration:.3g} s: shorter than {DEFAULT_SELF_CALIBRATION_MIN_S:g} s, too short for "
                       "a held-out check")
    if attitude_rpy is not None:
        rate = attitude_rate_rms_deg_s(t, attitude_rpy)
        if not rate >= DEFAULT_SELF_CALIBRATION_MIN_RATE_DEG_S:
            what = (f"attitude rate {rate:.3g} deg/s rms" if np.isfinite(rate) else
                    "attitude rate unknown (the AHRS readings are more than 0.2 s apart)")
            return False, (f"{what}: below {DEFAULT_SELF_CALIBRATION_MIN_RATE_DEG_S:g} deg/s, where an AHRS latency "
                           "is not determined (ask with --self-calibrate)")
    return True, (f"mode {mode}, {duration:.3g} s log: self-calibration on by default (groups applied only where "
                  "they lower the held-out cost; --no-self-calibrate turns it off)")
