"""Validated, staged self-calibration: the one entry point the pipeline calls (issue 18).

:func:`self_calibrate` estimates the calibration groups of a log in stages that cannot fall
into the wrong minimum the joint solve found on fast motion (a 10 ms AHRS latency on a
300 deg/s swing is 3 deg of attitude, which swivel offsets absorbed), and applies a group
only when it lowers the cost of data it was not fitted on:

1. **Held-out folds.** The log is cut into time blocks of ``block_s`` (interleaved: even
   blocks fold A, odd blocks fold B). Every stage below runs on one fold; the other scores it.
2. **Time offsets first, by a global 1-D search** (:func:`delay_search`): the misfit of a
   stream against the pose the other sensors give, over a grid of +-``max_delay_s`` (1 ms
   steps, then a parabola through the best three), on the stream's own readings. The AHRS
   is compared with the attitude of per-sample DK on the lengths and swivels; the swivels
   with the model along per-sample poses from the lengths and the (corrected) AHRS. A
   constant offset per channel is removed at every candidate, so offsets and mounting do not
   bias the delay. A grid search has no wrong local minimum to fall into.
3. **Then the rotation** (the AHRS mounting, a robust chordal mean of R_ref^T R_ahrs at the
   delay found), **then the offsets** (swivel offsets: robust mean of the swivel residuals
   along the poses of lengths and AHRS; length offsets start at the prior).
4. **Joint refinement** of every requested group from that start by Levenberg-Marquardt
   (:func:`cablepose.calibration.solver.calibrate` with ``method="lm"``) run to convergence;
   a refinement that stops at its iteration limit is not converged and nothing of it is applied.
5. **Held-out check per group**, in the staged order (delays, mounting, offsets): the group is
   added to the already accepted ones with the values its fold estimated, and the other
   fold's cost (whitened Huber cost of per-sample poses solved with the calibration, per
   reading) is compared with and without it. A group is applied only where it lowers the
   held-out cost in both folds and in total by more than its parameter count (whitened cost
   units: a noise-fitted parameter raises the held-out cost by about 1/2 in expectation),
   was found observable and converged in both folds, and the two folds' estimates agree within
   3 std (folds that disagree show model error, e.g. elastic cables or stiction, that the
   parameter would absorb: reported ``confounded``).
6. **Final values**: a joint LM solve on every row with only the accepted groups free; each
   parameter's std is at least half the spread of the two folds' estimates (what model error
   does to it), never only the white-noise std.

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
from cablepose.calibration.solver import _initial_poses, _solve, calibrate
from cablepose.models.measurements import sensor_mask
from cablepose.models.robot import Robot
from cablepose.models.rotations import rotation_from_rpy, rpy_from_rotation, wrap_angle

__all__ = ["SelfCalibration", "GroupReport", "self_calibrate", "delay_search", "heldout_folds",
           "STAGE_ORDER", "MIN_BLOCKS", "SELF_CALIBRATION_GROUPS"]

#: Groups :func:`self_calibrate` estimates by default: not the swivel latency. The prototype's
#: swivel and length encoders arrive in one message (their latency is 0), and with locked
#: winches a common delay of swivels and AHRS against the lengths is not observable: asked
#: jointly, both delays came out unresolved at 2-3 ms std on the 100 Hz swing. Ask for
#: ``swivel_delay`` where the swivels are a separate stream.
SELF_CALIBRATION_GROUPS = ("lengths", "swivels", "imu", "imu_delay")
#: The order of the stages and of the held-out check: time offsets, rotation, offsets, scales.
STAGE_ORDER = ("imu_delay", "swivel_delay", "imu", "swivels", "lengths", "scale")
#: Fewest time blocks (both folds together) for a held-out check.
MIN_BLOCKS = 4
_HUBER_K = 3.0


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
                 max_delay_s: float = 0.05) -> tuple[float, np.ndarray, np.ndarray]:
    """Global 1-D search of a stream's latency d: readings z (N, k) (NaN where the stream has
    none) against a reference (N, k) of what the other sensors say the stream should read at
    each row (NaN where unknown), with z(t) = ref(t - d) + a constant per channel.

    Every whole-row lag L within +-``max_delay_s`` is tried: each reading on row i (of ``rows``)
    is compared with the reference on row i - L, where both exist (a sparse stream on its
    own readings, a sparse reference on its own rows; nothing is interpolated and no NaN
    spreads). The cost of a lag is the Huber cost (k = 4, one robust scale per channel fixed
    over the lags) of the residuals minus their per-channel median, per compared pair. The
    best lag is refined by the vertex of the parabola through it and its two neighbours (the
    misfit of a delay error e is quadratic in e, rate^2 e^2, so the vertex is the delay also
    between rows). No interpolation matters: interpolating a noisy stream halves its noise
    variance half-way between samples, which pulled a 10 ms latency at 100 Hz to 5-8 ms.
    A grid search has no wrong local minimum. Returns (d (s), the lags (s), the cost per lag);
    d is NaN where fewer than 10 pairs could be compared.
    """
    t = np.asarray(t, dtype=float)
    Zr = np.asarray(readings, dtype=float)
    H = np.asarray(reference, dtype=float)
    rows = np.asarray(rows, dtype=bool)
    N = t.size
    dt = float(np.median(np.diff(t))) if N > 1 else 0.0
    if not dt > 0:
        return float("nan"), np.zeros(0), np.zeros(0)
    L = int(np.ceil(max_delay_s / dt - 1e-9))
    lags = np.arange(-L, L + 1)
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
    i = int(np.nanargmin(cost))
    d = float(lags[i])
    if 0 < i < lags.size - 1 and np.isfinite(cost[i - 1]) and np.isfinite(cost[i + 1]):
        y0, y1, y2 = cost[i - 1], cost[i], cost[i + 1]
        den = y0 - 2.0 * y1 + y2
        if den > 0:
            d += float(np.clip(0.5 * (y0 - y2) / den, -1.0, 1.0))
    return d * dt, lags * dt, cost


def _mounting(R_ref: np.ndarray, R_meas: np.ndarray) -> np.ndarray:
    """Robust chordal mean of R_ref^T R_meas (K, 3, 3) as a rotation vector (Huber-weighted,
    3 rounds)."""
    from cablepose.calibration.model import so3_log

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

    def __call__(self, c: np.ndarray, rows: np.ndarray) -> tuple[float, int]:
        use = rows & self.ok
        Zs = shift_delayed_streams(self.robot, self.t, self.Z, c)[0]
        use = use & (np.isfinite(Zs).sum(axis=1) >= 7)
        cost = _solve(self.robot, self.t, self.Z, self.R0, self.p0, np.asarray(c, float), use,
                      np.zeros(0, dtype=int), self.pr, self.halfwidth_s, _HUBER_K, 8, 1e-3)[3]
        count = int(np.isfinite(Zs[use]).sum())
        return float(cost), count


def _stage(robot, t, Z, sensors, requested, prior, rows, X_sl, halfwidth_s, max_delay_s) -> tuple[np.ndarray, dict]:
    """Stages 2-3 on one fold's rows: delays by global search, mounting, swivel offsets.
    Returns the staged calibration value (P,) and notes."""
    n = robot.n_cables
    sl = group_slices(n)
    ch = robot.channel_slices()
    c = prior.prior_value.copy()
    notes: dict = {}
    have_ref = X_sl is not None
    if "imu_delay" in requested and have_ref:
        d, _, _ = delay_search(t, Z[:, ch["i"]], X_sl[:, 3:], rows, max_delay_s=max_delay_s)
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
        X_li, ok_li = _initial_poses(robot, t, Zc, "li", np.zeros_like(c), halfwidth_s, None)
        X_li = np.where(ok_li[:, None], X_li, np.nan)
        f = np.isfinite(X_li).all(axis=1)
        if f.sum() >= 10:
            H = np.full((t.size, n), np.nan)
            H[f] = static_model(robot, rotation_from_rpy(X_li[f, 3:]), X_li[f, :3], np.zeros_like(c),
                                jacobians=False)[0][:, ch["s"]]
            if "swivel_delay" in requested:
                d, _, _ = delay_search(t, Z[:, ch["s"]], H, rows, max_delay_s=max_delay_s)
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


def self_calibrate(robot: Robot, t, Z, *, sensors: str = "sli", groups=None, prior: Calibration | None = None,
                   progress=None, block_s: float | None = None, max_delay_s: float = 0.05,
                   max_iterations: int = 100, rate_halfwidth_s: float = 0.08) -> SelfCalibration:
    """The validated, staged self-calibration of a log (module docstring): times ``t`` (N,),
    measurements ``Z`` (N, 2n+3) in channel order (not modified). ``groups``: requested groups
    (default :data:`SELF_CALIBRATION_GROUPS`); ``prior`` (default
    :func:`~cablepose.calibration.params.default_prior`); ``progress``: None or a callable
    taking a one-line message per stage. ``block_s``: held-out block length (default: the
    log's duration / 16, at least 1 s, so every fold has 8 blocks). Returns a
    :class:`SelfCalibration`; a group that fails any check stays at its prior."""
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
    duration = float(t[-1] - t[0]) if t.size else 0.0
    block = float(block_s) if block_s else max(1.0, duration / 16.0)
    nblocks = int(np.floor(duration / block)) + 1 if t.size else 0
    info = {"groups": list(requested), "sensors": sensors, "block_s": block, "source": "self-calibration",
            "samples_total": int(t.size)}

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
    X_sl = None
    if "s" in sensors and "l" in sensors and ("imu_delay" in requested or "imu" in requested):
        Zsl = Zm.copy()
        Zsl[:, robot.channel_slices()["i"]] = np.nan
        # per-sample DK on lengths and swivels: its attitude is poor (degrees) but unbiased in time;
        # every finite pose counts (DK's "ok" also asks for cm accuracy)
        X_sl = _initial_poses(robot, t, Zsl, "sl", prior.prior_value, rate_halfwidth_s, None)[0]
    X0, ok0 = _initial_poses(robot, t, Zm, sensors, prior.prior_value, rate_halfwidth_s, _HUBER_K)
    score = _Scorer(robot, t, Zm, X0, ok0, rate_halfwidth_s)

    staged = []
    for f in (0, 1):
        say(f"self-calibration: fold {'AB'[f]}: global delay search, mounting, offsets")
        c_st, notes = _stage(robot, t, Zm, sensors, requested, prior, fold == f, X_sl, rate_halfwidth_s,
                             max_delay_s)
        staged.append(c_st)
        info[f"stage_fold_{'AB'[f]}"] = {k: float(v) for k, v in notes.items()}

    sl = group_slices(n)
    accepted: list[str] = []
    reports = []
    current = [prior.prior_value.copy(), prior.prior_value.copy()]  # per fold: accepted groups solved
    total_rows = int(ok0.sum())
    for g in order:
        cand = tuple(accepted) + (g,)
        say(f"self-calibration: {g}: joint Levenberg-Marquardt refinement of {', '.join(cand)} on each fold")
        gains, vals, stds, why, results = [], [], [], [], []
        for f in (0, 1):
            rows = fold == f
            Zf = Zm.copy()
            Zf[~rows] = np.nan
            start = _with(staged[f], current[f], accepted, n)
            try:
                res = calibrate(robot, t, Zf, sensors=sensors, groups=cand, prior=prior, initial_value=start,
                                method="lm", max_iterations=max_iterations, rate_halfwidth_s=rate_halfwidth_s)
            except ValueError as exc:
                return nothing(f"fold {'AB'[f]}: {exc}")
            results.append(res)
            cal = res.calibration
            raw = _raw_value(res)
            vals.append(raw[sl[g]])
            stds.append(np.sqrt(np.clip(np.diag(res.covariance)[sl[g]], 0.0, None)))
            if not cal.info.get("converged", True):
                why.append(f"fold {'AB'[f]} did not converge ({res.stop_reason})")
            elif not np.all(cal.estimated[sl[g]]):
                why.append(f"fold {'AB'[f]}: unobservable")
            other = fold != f
            c0, k0 = score(current[f], other)
            c1, k1 = score(raw, other)
            gains.append((c0 / max(k0, 1) - c1 / max(k1, 1)) * max(k0, 1))
        rows_other = [int((ok0 & (fold != f)).sum()) for f in (0, 1)]
        gain = float(sum(gains)) * total_rows / max(sum(rows_other), 1)
        k = sl[g].stop - sl[g].start
        va, vb = vals
        disagree = np.abs(va - vb) > 3.0 * np.sqrt(stds[0] ** 2 + stds[1] ** 2)
        if not why:
            if min(gains) <= 0 or gain <= k:
                why.append(f"does not lower the held-out cost enough (folds {gains[0]:+.3g}, {gains[1]:+.3g}; "
                           f"needs > 0 each and > {k} in total)")
            elif np.any(disagree):
                why.append("confounded: the two folds' estimates disagree beyond 3 std (model error the group "
                           "would absorb)")
        ok_g = not why
        if ok_g:
            accepted.append(g)
            current = [_raw_value(results[0]), _raw_value(results[1])]
        reports.append(GroupReport(g, ok_g, "; ".join(why) if why else "lowers the held-out cost in both folds",
                                   gain, (float(gains[0]), float(gains[1])), (va.tolist(), vb.tolist())))
    info["heldout_gain"] = {r.group: r.heldout_gain for r in reports}
    info["applied_groups"] = list(accepted)
    info["not_applied"] = {r.group: r.reason for r in reports if not r.applied}
    if not accepted:
        cal = Calibration(n, prior.prior_value.copy(), prior.prior_std.copy(), np.zeros(3 * n + 5, bool),
                          prior.prior_value.copy(), prior.prior_std.copy(),
                          {**info, "stop_reason": "no group passed the held-out check"})
        return SelfCalibration(cal, tuple(reports), "no group passed the held-out check", True,
                               tuple(staged), info)
    say(f"self-calibration: final joint solve of {', '.join(accepted)}")
    start = 0.5 * (current[0] + current[1])
    res = calibrate(robot, t, Zm, sensors=sensors, groups=tuple(accepted), prior=prior, initial_value=start,
                    method="lm", max_iterations=max_iterations, rate_halfwidth_s=rate_halfwidth_s)
    cal = res.calibration
    converged = bool(cal.info.get("converged", True))
    est = cal.estimated.copy()
    std = cal.std.copy()
    spread = 0.5 * np.abs(current[0] - current[1])
    std[est] = np.maximum(std[est], spread[est])
    rep2 = []
    for r in reports:
        if r.applied and (not converged or not np.all(est[sl[r.group]])):
            r = replace(r, applied=False, reason="the final joint solve " +
                        ("did not converge" if not converged else "found it unobservable"))
        rep2.append(r)
    keep = np.zeros(est.size, bool)
    for r in rep2:
        if r.applied:
            keep[sl[r.group]] = True
    value = np.where(keep, cal.value, prior.prior_value)
    std = np.where(keep, std, prior.prior_std)
    info.update({k: v for k, v in cal.info.items() if k not in ("groups", "source")})
    info["applied_groups"] = [r.group for r in rep2 if r.applied]
    info["not_applied"] = {r.group: r.reason for r in rep2 if not r.applied}
    info["fold_spread"] = {nm: float(s) for nm, s, k in zip(parameter_names(n), spread, keep) if k}
    out = Calibration(n, value, std, keep, prior.prior_value.copy(), prior.prior_std.copy(), info)
    return SelfCalibration(out, tuple(rep2), res.stop_reason, converged, tuple(staged), info)


def _raw_value(res) -> np.ndarray:
    """A refinement's solved values (also where not estimated: the held-out check decides)."""
    return np.asarray(res.solved_value if res.solved_value is not None else res.calibration.value, dtype=float)
