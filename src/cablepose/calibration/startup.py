"""Start-up calibration: relative encoders solved from a few static poses after power-on.

If the winch and pulley encoders count from zero at power-on, the log's lengths and swivel
angles are increments from the unknown power-on pose: the start values are length and swivel
offsets (measured = model + offset, paper eqs. 4-6 with the offsets of
:mod:`cablepose.calibration.params`). The lab's procedure drives the platform through K
distinct static poses; :func:`startup_calibration` solves the offsets (and the AHRS mounting
where the poses determine it) together with the K poses:

1. **Static dwells** (:func:`static_dwells`). Rows whose lengths stay within the chi-square
   quantile :data:`STILL_PROBABILITY` of the dwell's running median (whitened by the reading
   std), for at least ``min_rows`` rows and :data:`MIN_DWELL_S`,
   form a dwell; its readings are replaced by their per-channel median (robust to spikes and to
   the last rows of a deceleration). A dwell's median is one reading with the channel's std:
   errors that stay constant while the platform stands (stiction, AHRS bias, the rest of a
   sway) do not average out over a dwell, so the dwell's rows are not independent
   measurements. Rows outside every dwell (moving between poses, too short a stop) or without
   a length reading are dropped, and named with the reason (``info["startup"]["dropped"]``).
2. **No time offset.** Static poses carry no latency information (the readings do not
   change), and the swivels arrive in the same message as the lengths: the delay groups are
   never solved here (``info["startup"]["not_estimated"]`` says why).
3. **Multi-start.** The offsets' prior is centred on the readings at the guessed first pose
   (std ``start_std_m`` / ``start_std_deg``). The solve (:func:`cablepose.calibration.calibrate`
   on the dwells) is started from the guess and from the guess moved by +-``spread_m`` along
   each axis and +-``spread_deg`` in yaw (each start's offsets are the first dwell's readings
   minus the model at that start). The solution with the most dwells solved and the lowest
   cost wins. **Start sensitivity**: the largest distance of a parameter from the winner over
   the starts that reach the winner's cost (within :data:`SAME_MINIMUM_COST`); the reported
   std is never below it.
4. **Low tension.** A swivel reading of a dwell whose cable tension is below
   :data:`LOW_TENSION_N` is left out (pulley friction holds it off the cable: a bias that
   stays while the platform stands). The tension is the log's measured one when it has the
   ``tau`` columns, else the statics at the solved pose (then the starts are solved again).
5. **A held group is held.** A group that the winner does not determine (any parameter
   unobservable) is held at its prior and the others are solved again (multi-start again), so
   the file holds exactly the values the solve used, and fits as well as the solve did.
"""

from __future__ import annotations

import numpy as np

from cablepose.calibration.params import Calibration, default_prior, group_slices, parameter_groups, parameter_names
from cablepose.calibration.solver import CalibrationResult, calibrate, initial_poses
from cablepose.errors import LogFormatError, OptionError
from cablepose.models.calibration import static_model
from cablepose.models.robot import Robot
from cablepose.models.rotations import rotation_from_rpy, wrap_angle

__all__ = ["startup_calibration", "static_dwells", "row_ranges", "STILL_PROBABILITY", "SAME_MINIMUM_COST"]

#: a row belongs to a static dwell while its lengths' whitened squared distance from the dwell's
#: running median is within the chi-square quantile of this probability
STILL_PROBABILITY = 0.999
#: the shortest static dwell (s), beside its 5 rows
MIN_DWELL_S = 0.4
#: starts whose final cost is within this of the lowest (0.5 chi-square units: a 1-std change
#: of one parameter) reached the same minimum; their spread is the start sensitivity
SAME_MINIMUM_COST = 0.5
_DELAY_GROUPS = ("imu_delay", "swivel_delay")
_OFFSET_GROUPS = ("lengths", "swivels")
#: below this tension (N) a swivel pulley's friction holds it off the cable's direction (SPEC
#: section 10: swivel errors 2-4x larger below 30 N): its dwell reading is left out
LOW_TENSION_N = 30.0
_WHY_NO_DELAY = ("static poses carry no latency information (the readings do not change while the platform "
                 "stands) and the swivels arrive in the same message as the lengths")


def row_ranges(rows: np.ndarray, t: np.ndarray | None = None, limit: int = 12) -> str:
    """Rows (sorted indices) as compact ranges, 0-based like the log's data rows, with their
    times: ``"rows 21-37 (t 2.1-3.7 s), 58"``; beyond ``limit`` ranges, the count of the rest."""
    rows = np.asarray(rows, dtype=int)
    if rows.size == 0:
        return "none"
    cut = np.flatnonzero(np.diff(rows) > 1) + 1
    parts = []
    groups = np.split(rows, cut)
    for g in groups[:limit]:
        span = f"{g[0]}" if g.size == 1 else f"{g[0]}-{g[-1]}"
        if t is not None:
            span += f" (t {t[g[0]]:.1f} s)" if g.size == 1 else f" (t {t[g[0]]:.1f}-{t[g[-1]]:.1f} s)"
        parts.append(span)
    more = f", and {len(groups) - limit} more ranges" if len(groups) > limit else ""
    return "rows " + ", ".join(parts) + more


def static_dwells(robot: Robot, Z: np.ndarray, min_rows: int = 5, still_probability: float = STILL_PROBABILITY,
                  t=None, min_dwell_s: float = MIN_DWELL_S):
    """Static dwells of a log: a list of row-index arrays, one per dwell, and the per-row
    reason a row is in none (object array, "" inside a dwell).

    A dwell grows while the next row's lengths are within the ``still_probability`` quantile of
    the chi-square distance (whitened by the lengths' reading std) from the dwell's median so
    far; a run shorter than ``min_rows`` rows, or (with the times ``t``) than ``min_dwell_s``,
    is not a dwell (at 100 Hz a slow move creeps by less than the noise from row to row)."""
    n = robot.n_cables
    L = np.asarray(Z, dtype=float)[:, :n]
    from scipy.special import chdtri

    sd = robot.channel_std[:n]
    # the whitened distance of a row's lengths from the dwell's median: within the chi-square
    # quantile of STILL_PROBABILITY for the lengths it has (a row at rest passes 99.9 % of the time)
    limit = np.array([0.0] + [float(chdtri(k, 1.0 - still_probability)) for k in range(1, n + 1)])
    N = L.shape[0]
    reason = np.full(N, "", dtype=object)
    has = np.isfinite(L).any(axis=1)
    reason[~has] = "no length reading"
    dwells = []
    cur: list[int] = []

    why = f"moving (not in a static dwell of >= {min_rows} rows" + (f" and {min_dwell_s:g} s)" if t is not None
                                                                      else ")")

    def close():
        long_enough = t is None or float(t[cur[-1]] - t[cur[0]]) >= min_dwell_s - 1e-6
        if len(cur) >= min_rows and long_enough:
            dwells.append(np.array(cur))
        else:
            for i in cur:
                reason[i] = why

    for i in range(N):
        if not has[i]:
            continue
        if cur:
            med = np.nanmedian(L[cur[-min(len(cur), 50):]], axis=0)
            d = (L[i] - med) / sd
            fin = np.isfinite(d)
            if fin.any() and float(np.sum(d[fin] ** 2)) <= limit[int(fin.sum())]:
                cur.append(i)
                continue
            close()
        cur = [i]
    if cur:
        close()
    return dwells, reason


def _dwell_readings(robot: Robot, t, Z, dwells):
    """(times (K,), readings (K, m)): each dwell's mean time and per-channel median (angles
    about the dwell's first finite reading, so that a median never crosses the +-pi wrap)."""
    td = np.array([float(np.mean(t[d])) for d in dwells])
    Zd = np.full((len(dwells), Z.shape[1]), np.nan)
    ang = robot.angle_channels
    for k, d in enumerate(dwells):
        block = Z[d]
        for j in range(Z.shape[1]):
            v = block[:, j]
            v = v[np.isfinite(v)]
            if v.size == 0:
                continue
            if ang[j]:
                Zd[k, j] = wrap_angle(v[0] + np.median(wrap_angle(v - v[0])))
            else:
                Zd[k, j] = np.median(v)
    return td, Zd


def _starts(x0: np.ndarray, spread_m: float, spread_deg: float) -> list[np.ndarray]:
    out = [x0.copy()]
    for axis in range(3):
        for s in (1.0, -1.0):
            x = x0.copy()
            x[axis] += s * spread_m
            out.append(x)
    for s in (1.0, -1.0):
        x = x0.copy()
        x[5] += s * np.deg2rad(spread_deg)
        out.append(x)
    return out


def _offsets_at(robot: Robot, z0: np.ndarray, x: np.ndarray, base: np.ndarray) -> np.ndarray:
    """The calibration vector ``base`` with the length and swivel offsets that make the model
    at pose ``x`` read ``z0`` (the first dwell's readings)."""
    n = robot.n_cables
    h = static_model(robot, rotation_from_rpy(x[None, 3:]), x[None, :3], np.zeros(3 * n + 5), False)[0][0]
    sl = group_slices(n)
    c = base.copy()
    c[sl["lengths"]] = np.where(np.isfinite(z0[:n] - h[:n]), z0[:n] - h[:n], base[sl["lengths"]])
    sw = wrap_angle(z0[n:2 * n] - h[n:2 * n])
    c[sl["swivels"]] = np.where(np.isfinite(sw), sw, base[sl["swivels"]])
    return c


def _without_low_swivels(Zd: np.ndarray, low: np.ndarray | None, n: int) -> np.ndarray:
    out = Zd.copy()
    if low is not None:
        sw = out[:, n:2 * n]
        sw[low] = np.nan
    return out


def _error_scale(robot: Robot, td, Zd, res: CalibrationResult, m_med: float) -> np.ndarray:
    """(3,) factors on the length, swivel and attitude std: sqrt(sum of the group's squared
    whitened residuals at the solution / its share of the degrees of freedom), at least
    1.25 / sqrt(median dwell rows) (the std of a dwell's median of white noise)."""
    from cablepose.calibration.solver import whitened_residuals

    X = res.xyz_rpy
    use = res.used & np.isfinite(X).all(axis=1)
    Xs = np.where(use[:, None], X, 0.0)
    R, p = rotation_from_rpy(Xs[:, 3:]), Xs[:, :3]
    e, mask, *_ = whitened_residuals(robot, td, Zd, R, p, res.solved_value, use, None, False)
    n = robot.n_cables
    groups = (slice(0, n), slice(n, 2 * n), slice(2 * n, 2 * n + 3))
    count = int(mask.sum())
    unknowns = 6 * int(use.sum()) + int(np.count_nonzero(res.covariance.diagonal()))
    share = max(1.0 - unknowns / max(count, 1), 1e-3)
    floor = 1.25 / np.sqrt(max(m_med, 1.0))
    out = np.ones(3)
    for k, g in enumerate(groups):
        c = int(mask[:, g].sum())
        if c:
            out[k] = max(np.sqrt(float(np.sum(e[:, g][mask[:, g]] ** 2)) / (c * share)), floor)
    return out


def _scaled_robot(robot: Robot, scale: np.ndarray) -> Robot:
    from dataclasses import replace

    return replace(robot, length_std_m=np.asarray(robot.length_std_m) * scale[0],
                   swivel_std_rad=np.asarray(robot.swivel_std_rad) * scale[1],
                   attitude_std_rad=np.asarray(robot.attitude_std_rad) * scale[2])


def _multi_start(robot, td, Zd, starts, z0, prior, sensors, groups, kwargs):
    """Solve from every start; (winner, every result, the winner's index)."""
    results = []
    for x in starts:
        c0 = _offsets_at(robot, z0, x, prior.prior_value)
        X0, ok = initial_poses(robot, td, Zd, sensors, c0, kwargs.get("rate_halfwidth_s", 0.08), 3.0)
        X0 = np.where(ok[:, None], X0, np.nan)
        try:
            res = calibrate(robot, td, Zd, sensors=sensors, groups=groups, prior=prior, initial_xyz_rpy=X0,
                            initial_value=c0, **kwargs)
        except ValueError:  # too few dwells solved from this start
            res = None
        results.append(res)
    scored = [(-int(r.used.sum()), float(r.cost), i) for i, r in enumerate(results)
              if r is not None and r.calibration.info.get("converged", False) and np.isfinite(r.cost)]
    if not scored:
        scored = [(-int(r.used.sum()), float(r.cost) if np.isfinite(r.cost) else np.inf, i)
                  for i, r in enumerate(results) if r is not None]
    if not scored:
        raise LogFormatError("startup calibration: no start solved the static poses (a better --start-xyz-m, or "
                             "more distinct static poses, are needed)")
    best = min(scored)[2]
    return results[best], results, best


def startup_calibration(robot: Robot, t, measurements, start_xyz_rpy, *, sensors: str = "sli",
                        groups=("lengths", "swivels", "imu"), start_std_m: float = 0.2, start_std_deg: float = 20.0,
                        spread_m: float = 0.15, spread_deg: float = 10.0, min_rows: int = 5,
                        min_dwell_s: float = MIN_DWELL_S,
                        prior: Calibration | None = None, tensions_n=None, **kwargs) -> CalibrationResult:
    """Relative encoders: lengths and swivel angles logged as increments from an unknown start
    (see the module docstring for the steps).

    ``start_xyz_rpy``: a rough guess of the first static pose (m, rad; the power-on pose, e.g.
    the home pose). ``groups``: the groups to solve (delay groups are dropped: never estimated
    from static poses). ``spread_m`` / ``spread_deg``: the multi-start's moves of the guess
    (0 = one start). ``min_rows`` / ``min_dwell_s``: the shortest static dwell (rows, s).
    ``tensions_n`` (N, n): measured tensions (the log's ``tau`` columns), else the statics at the
    solved poses tell which swivel readings are at low tension (:data:`LOW_TENSION_N`: left
    out). Other keywords go to
    :func:`cablepose.calibration.calibrate`. Returns the winner's result on the log's rows:
    ``xyz_rpy`` the dwell's pose on each of its rows (NaN on dropped rows), ``used`` the rows of
    solved dwells; ``calibration.info["startup"]`` records the dwells, the dropped rows with
    their reasons, the starts and the start sensitivity."""
    n = robot.n_cables
    t = np.asarray(t, dtype=float)
    Z = np.array(measurements, dtype=float)
    x0 = np.asarray(start_xyz_rpy, dtype=float)
    if x0.shape != (6,) or not np.all(np.isfinite(x0)):
        raise OptionError(f"start_xyz_rpy: expected 6 finite numbers [x, y, z, roll, pitch, yaw], got {x0}")
    if Z.ndim != 2 or Z.shape != (t.size, robot.n_channels):
        raise ValueError(f"measurements: expected shape ({t.size}, {robot.n_channels}) in channel order, got {Z.shape}")
    from cablepose.calibration.params import parse_groups

    asked = tuple(g for g in parse_groups(groups) if g != "tensions")  # no load-cell offsets from dwells
    not_estimated = {g: _WHY_NO_DELAY for g in asked if g in _DELAY_GROUPS}
    solve_groups = tuple(g for g in asked if g not in _DELAY_GROUPS)
    if not solve_groups:
        raise OptionError("startup calibration: no group left to calibrate (latencies are not estimated from "
                          "static poses)")
    dwells, reason = static_dwells(robot, Z, min_rows, t=t, min_dwell_s=min_dwell_s)
    if len(dwells) < 2:
        raise LogFormatError(f"startup calibration: {len(dwells)} static dwell(s) of >= {min_rows} rows found; "
                             "one pose does not separate the offsets from the pose: log a few distinct static poses")
    td, Zd = _dwell_readings(robot, t, Z, dwells)
    z0 = Zd[0]
    prior = prior or default_prior(robot)
    sl = group_slices(n)
    pv, ps = prior.prior_value.copy(), prior.prior_std.copy()
    ps[sl["lengths"]] = start_std_m
    ps[sl["swivels"]] = np.deg2rad(start_std_deg)
    pv = _offsets_at(robot, z0, x0, pv)
    pr = Calibration(n, pv, ps, np.zeros(pv.size, bool), pv.copy(), ps.copy(), {"source": "start-up guess"})
    starts = _starts(x0, spread_m, spread_deg) if (spread_m > 0 or spread_deg > 0) else [x0.copy()]

    # swivels at low tension (pulley friction): left out of the dwells where the measured
    # tension (the log's, when it has them) or, else, the statics at the solved pose is below
    # LOW_TENSION_N
    low = None
    tension_source = "statics at the solved dwell poses"
    if tensions_n is not None and np.isfinite(tensions_n).any():
        T = np.asarray(tensions_n, dtype=float)
        Td = np.array([np.nanmedian(T[d], axis=0) if np.isfinite(T[d]).any() else np.full(n, np.nan)
                       for d in dwells])
        low = np.isfinite(Td) & (Td < LOW_TENSION_N)
        tension_source = "measured tensions"
    Zs = _without_low_swivels(Zd, low, n)

    held: list[str] = []
    current = solve_groups
    m_med = float(np.median([d.size for d in dwells]))
    while True:
        res0, results, best = _multi_start(robot, td, Zs, starts, z0, pr, sensors, current, kwargs)
        if low is None:
            from cablepose.models.statics import tensions_at

            Xd = res0.xyz_rpy
            ok = np.isfinite(Xd).all(axis=1)
            low = np.zeros((len(dwells), n), dtype=bool)
            if ok.any():
                low[ok] = tensions_at(robot, Xd[ok])[0] < LOW_TENSION_N
            if low.any():
                Zs = _without_low_swivels(Zd, low, n)
                continue
        res = res0
        # the dwells' error level, measured: each channel group's std scaled by its residual
        # rms over the fit's degrees of freedom, then the winner solved again with it
        scale = _error_scale(robot, td, Zs, res, m_med)
        robot_s = _scaled_robot(robot, scale)
        res = calibrate(robot_s, td, Zs, sensors=sensors, groups=current, prior=pr, initial_xyz_rpy=res.xyz_rpy,
                        initial_value=res.solved_value, **kwargs)
        cal = res.calibration
        # the offsets of relative encoders have no prior worth holding them at (the guess): only
        # the other groups are held, and the offsets solved again without them
        new_held = [g for g in current if g not in _OFFSET_GROUPS and not cal.estimated[sl[g]].all()]
        if not new_held:
            break
        held += new_held
        current = tuple(g for g in current if g not in new_held)
    failed = [g for g in current if g in _OFFSET_GROUPS and not cal.estimated[sl[g]].all()]

    # start sensitivity: spread over the starts that reached the winner's minimum
    names = parameter_names(n)
    grp = parameter_groups(n)
    free = np.isin(grp, current)
    same = [r for r in results if r is not None and r.calibration.info.get("converged", False)
            and int(r.used.sum()) == int(res0.used.sum()) and r.cost <= res0.cost + SAME_MINIMUM_COST]
    spread = np.zeros(3 * n + 5)
    for r in same:
        d = r.solved_value - res0.solved_value
        d[np.isin(grp, ("swivels",))] = wrap_angle(d[np.isin(grp, ("swivels",))])
        spread = np.maximum(spread, np.abs(d))
    other = sorted(float(r.cost - res0.cost) for r in results
                   if r is not None and r not in same and np.isfinite(r.cost))
    std = cal.std.copy()
    est = cal.estimated.copy()
    value = cal.value.copy()
    if failed:  # nothing is determined without the offsets: every parameter at its prior
        est[:] = False
        value, std = cal.prior_value.copy(), cal.prior_std.copy()
    std[est] = np.maximum(std[est], spread[est])

    # back onto the log's rows
    X = np.full((t.size, 6), np.nan)
    used = np.zeros(t.size, dtype=bool)
    for k, d in enumerate(dwells):
        if res.used[k]:
            X[d] = res.xyz_rpy[k]
            used[d] = True
        else:
            reason[d] = f"static dwell {k + 1}: its pose was not solved (fewer than 7 readings or no start pose)"
    dropped = {}
    for why in sorted({str(r) for r in reason if r}):
        rows = np.flatnonzero(reason == why)
        dropped[why] = f"{rows.size} {row_ranges(rows, t)}"
    info = dict(cal.info)
    info.update({"groups": list(current), "samples_used": int(used.sum()), "samples_total": int(t.size),
                 "samples_calibration": len(dwells), "source": "calibrate --startup",
                 "held_at_prior_groups": held or None})
    info["startup"] = {
        "start_xyz_rpy": [float(v) for v in x0], "start_std_m": start_std_m, "start_std_deg": start_std_deg,
        "static_dwells": len(dwells), "error_scale": {"lengths": float(scale[0]), "swivels": float(scale[1]),
                                                      "attitude": float(scale[2])},
        "offsets_not_determined": failed or None,
        "low_tension_swivels_left_out": int(low.sum()) if low is not None else 0,
        "low_tension_source": tension_source, "dwell_rows": [int(d.size) for d in dwells],
        "min_dwell_rows": int(min_rows), "min_dwell_s": float(min_dwell_s), "dwell_reading": "per-channel median, one reading's std",
        "starts": len(starts), "starts_at_minimum": len(same), "winner": int(best),
        "other_minima_cost": other,
        "not_estimated": not_estimated or None,
        "dropped": dropped or None,
    }
    info["start_sensitivity"] = {names[j]: float(spread[j]) for j in np.flatnonzero(free & est)}
    cal_out = Calibration(n, value, std, est, cal.prior_value.copy(), cal.prior_std.copy(), info)
    solved = cal.prior_value.copy()
    solved[free] = res.solved_value[free]
    return CalibrationResult(cal_out, X, used, res.covariance, res.iterations, res.stop_reason, res.cost, res.rounds,
                             solved)
