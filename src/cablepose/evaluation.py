"""Scoring an estimate against ground truth: absolute and relative pose errors (evo's definitions).

With P_i the estimated pose and Q_i the true pose of row i (4x4 homogeneous, world_T_platform):

- **APE** (absolute pose error, evo ``evo_ape`` without alignment): E_i = Q_i^-1 P_i; the
  translation error is ||trans(E_i)|| (= ||p_est - p_true||, m) and the rotation error the angle
  of rot(E_i) (rad; evo's ``angle_deg`` in degrees).
- **RPE** (relative pose error, evo ``evo_rpe``): for index pairs (i, j),
  E_ij = (Q_i^-1 Q_j)^-1 (P_i^-1 P_j). The pairs are evo's non-overlapping ones: with a delta in
  frames, i = 0, d, 2d, ...; in metres, the rows where the true path length travelled since the
  previous chosen row reaches the delta; in seconds (not in evo), the same with elapsed time.

Only rows with a solved status and a finite truth take part (evo needs a synchronized pair of
trajectories without gaps); the pairs of the RPE are taken on that filtered sequence, as evo
does on the trajectories it is given. Statistics are evo's: rmse, mean, median, std
(population), min, max, sse.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cablepose.models.rotations import rotation_angle_between, rotation_from_rpy, wrap_angle

__all__ = ["statistics", "ape", "rpe_pairs", "rpe", "estimate_time_offset", "evaluate_frame", "Evaluation"]


def statistics(values) -> dict[str, float]:
    """evo's statistics of an error vector."""
    v = np.asarray(values, dtype=float)
    if v.size == 0:
        nan = float("nan")
        return {"rmse": nan, "mean": nan, "median": nan, "std": nan, "min": nan, "max": nan, "sse": nan, "count": 0}
    return {"rmse": float(np.sqrt(np.mean(v**2))), "mean": float(np.mean(v)), "median": float(np.median(v)),
            "std": float(np.std(v)), "min": float(np.min(v)), "max": float(np.max(v)), "sse": float(np.sum(v**2)),
            "count": int(v.size)}


def ape(est_xyz_rpy, true_xyz_rpy) -> tuple[np.ndarray, np.ndarray]:
    """Per-row APE: translation (m) and rotation angle (rad)."""
    E = np.asarray(est_xyz_rpy, dtype=float).reshape(-1, 6)
    T = np.asarray(true_xyz_rpy, dtype=float).reshape(-1, 6)
    Rt = rotation_from_rpy(T[:, 3:])
    trans = np.einsum("nji,nj->ni", Rt, E[:, :3] - T[:, :3])  # R_true^T (p_est - p_true)
    return np.linalg.norm(trans, axis=1), rotation_angle_between(Rt, rotation_from_rpy(E[:, 3:]))


def rpe_pairs(true_xyz, t, delta: float, unit: str = "frames") -> np.ndarray:
    """evo's non-overlapping index pairs (K, 2) for a delta in ``frames``, ``m`` (true path
    length) or ``s`` (elapsed time)."""
    n = len(true_xyz)
    if unit == "frames":
        d = int(delta)
        if d < 1 or d != delta:
            raise ValueError(f"RPE delta in frames must be an integer >= 1, got {delta!r}")
        ids = np.arange(0, n, d)
    elif unit in ("m", "s"):
        if not (np.isfinite(delta) and delta > 0):
            raise ValueError(f"RPE delta must be a finite number > 0, got {delta!r}")
        if unit == "m":
            steps = np.r_[0.0, np.linalg.norm(np.diff(np.asarray(true_xyz, dtype=float), axis=0), axis=1)]
        else:
            steps = np.r_[0.0, np.diff(np.asarray(t, dtype=float))]
        ids, acc = [], 0.0
        for i in range(n):  # evo's filter_pairs_by_path (sequential accumulation)
            acc += steps[i]
            if acc >= delta:
                ids.append(i)
                acc = 0.0
        ids = np.asarray(ids, dtype=int)
    else:
        raise ValueError(f"RPE unit must be frames, m or s, got {unit!r}")
    return np.stack([ids[:-1], ids[1:]], axis=1) if ids.size > 1 else np.zeros((0, 2), dtype=int)


def rpe(est_xyz_rpy, true_xyz_rpy, pairs) -> tuple[np.ndarray, np.ndarray]:
    """Per-pair RPE: translation (m) and rotation angle (rad) of (Q_i^-1 Q_j)^-1 (P_i^-1 P_j)."""
    E = np.asarray(est_xyz_rpy, dtype=float).reshape(-1, 6)
    T = np.asarray(true_xyz_rpy, dtype=float).reshape(-1, 6)
    pairs = np.asarray(pairs, dtype=int).reshape(-1, 2)
    if pairs.shape[0] == 0:
        return np.zeros(0), np.zeros(0)
    i, j = pairs[:, 0], pairs[:, 1]
    RP, RQ = rotation_from_rpy(E[:, 3:]), rotation_from_rpy(T[:, 3:])
    # relative motions A = P_i^-1 P_j, B = Q_i^-1 Q_j (rotation, translation)
    RA = np.einsum("nji,njk->nik", RP[i], RP[j])
    tA = np.einsum("nji,nj->ni", RP[i], E[j, :3] - E[i, :3])
    RB = np.einsum("nji,njk->nik", RQ[i], RQ[j])
    tB = np.einsum("nji,nj->ni", RQ[i], T[j, :3] - T[i, :3])
    # B^-1 A = (RB^T RA, RB^T (tA - tB))
    trans = np.einsum("nji,nj->ni", RB, tA - tB)
    return np.linalg.norm(trans, axis=1), rotation_angle_between(RB, RA)


def estimate_time_offset(t, est_xyz, t_true, true_xyz, max_offset_s: float = 0.5) -> tuple[float, float]:
    """The time offset dt (s) that minimises the position RMSE between the estimate at t and the
    truth (linearly interpolated) at t + dt; returns (dt, rmse at dt). A positive dt means the
    estimate lags the truth. Grid search, then a finer grid around the best."""
    t = np.asarray(t, dtype=float)
    ok = np.isfinite(est_xyz).all(axis=1)
    tt = np.asarray(t_true, dtype=float)
    good = np.isfinite(true_xyz).all(axis=1)
    tt, X = tt[good], np.asarray(true_xyz, dtype=float)[good]
    if ok.sum() < 3 or tt.size < 3:
        return float("nan"), float("nan")

    def rmse(dt):
        q = t[ok] + dt
        inside = (q >= tt[0]) & (q <= tt[-1])
        if inside.sum() < max(3, 0.5 * ok.sum()):
            return np.inf
        tru = np.stack([np.interp(q[inside], tt, X[:, k]) for k in range(3)], axis=1)
        return float(np.sqrt(np.mean(np.sum((est_xyz[ok][inside] - tru) ** 2, axis=1))))

    step = np.median(np.diff(tt)) if tt.size > 1 else max_offset_s / 50
    lo, hi = -max_offset_s, max_offset_s
    best = 0.0
    for _ in range(4):
        grid = np.linspace(lo, hi, 41)
        vals = np.array([rmse(d) for d in grid])
        best = float(grid[int(np.argmin(vals))])
        width = (hi - lo) / 40
        lo, hi = best - width, best + width
        if width < step / 100:
            break
    return best, rmse(best)


@dataclass
class Evaluation:
    report: dict
    rows_used: np.ndarray  # (N,) bool: solved with a finite truth
    ape_trans_m: np.ndarray  # (N,) NaN where unused
    ape_rot_rad: np.ndarray
    truth: np.ndarray | None = None  # (N, 6) the truth scored against (time-shifted if applied)


def _stats_scaled(v, scale):
    s = statistics(v)
    return {k: (x * scale if k != "count" else x) for k, x in s.items()}


def evaluate_frame(frame, truth, rpe_deltas=((1.0, "s"),), time_offset: bool = False, max_offset_s: float = 0.5,
                   apply_time_offset: bool = False, t_truth=None) -> Evaluation:
    """Score an estimate table against ``truth`` (N, 6) on the same rows. Returns the report
    (JSON-able): counts per status; APE over solved rows (position cm, orientation deg, per axis);
    RPE per delta; the estimated time offset if asked (applied only with ``apply_time_offset``)."""
    from cablepose.solvers.termination import SUCCESS, WITH_POSE, Status

    est = frame[["x", "y", "z", "roll", "pitch", "yaw"]].to_numpy(dtype=float)
    t = frame["t"].to_numpy(dtype=float)
    truth = np.asarray(truth, dtype=float).reshape(-1, 6)
    t_truth = t if t_truth is None else np.asarray(t_truth, dtype=float)
    status = frame["status"].astype(str).to_numpy()
    counts = {str(k): int(v) for k, v in frame["status"].value_counts().items()}
    report: dict = {"rows": int(len(frame)), "status_counts": counts}
    if "flags" in frame.columns:
        report["flagged_rows"] = int((frame["flags"].fillna("").astype(str) != "").sum())
    offset = None
    if time_offset or apply_time_offset:
        dt, r = estimate_time_offset(t, est[:, :3], t_truth, truth[:, :3], max_offset_s)
        offset = dt
        report["time_offset"] = {"estimate_s": dt, "rmse_at_offset_cm": 100 * r, "applied": bool(apply_time_offset),
                                 "meaning": "the estimate at t matches the truth at t + offset"}
    if apply_time_offset and offset is not None and np.isfinite(offset):
        good = np.isfinite(truth).all(axis=1)
        q = t + offset
        tr = np.full_like(truth, np.nan)
        inside = (q >= t_truth[good][0]) & (q <= t_truth[good][-1])
        for k in range(6):
            vals = truth[good][:, k]
            if k >= 3:  # interpolate angles without the +-pi jump
                vals = np.unwrap(vals)
            tr[inside, k] = np.interp(q[inside], t_truth[good], vals)
        tr[:, 3:] = wrap_angle(tr[:, 3:])
        truth = tr
    elif truth.shape[0] != est.shape[0]:
        raise ValueError(f"the truth has {truth.shape[0]} rows, the estimate {est.shape[0]}")
    solved = np.isin(status, [s.value for s in SUCCESS])
    if "solved" in frame.columns:  # the pipeline's final verdict (includes imprecise solutions)
        solved = frame["solved"].fillna(False).astype(bool).to_numpy()
    posed = np.isin(status, [s.value for s in WITH_POSE])
    fin_t = np.isfinite(truth).all(axis=1)
    use = solved & fin_t & np.isfinite(est).all(axis=1)
    report["rows_evaluated"] = int(use.sum())
    report["rows_without_truth"] = int((~fin_t).sum())
    pos, ang = np.full(len(est), np.nan), np.full(len(est), np.nan)
    if use.any():
        pos[use], ang[use] = ape(est[use], truth[use])
    report["ape"] = {"position_cm": _stats_scaled(pos[use], 100.0), "orientation_deg": _stats_scaled(ang[use], 180 / np.pi)}
    d = est[use] - truth[use]
    d[:, 3:] = wrap_angle(d[:, 3:])
    axes = {}
    for k, name in enumerate(("x", "y", "z")):
        axes[f"{name}_cm"] = _stats_scaled(np.abs(d[:, k]), 100.0)
    for k, name in enumerate(("roll", "pitch", "yaw")):
        axes[f"{name}_deg"] = _stats_scaled(np.abs(d[:, 3 + k]), 180 / np.pi)
    report["ape_per_axis_abs"] = axes
    extra = posed & ~solved & fin_t & np.isfinite(est).all(axis=1)
    # Rows with a pose that is not a solution, in two groups that mean different things: the
    # smoothers' rows whose pose comes from the motion prior, and DK's/the smoothers' rows whose
    # pose is kept but its std is beyond the accuracy limit (poorly_determined).
    groups = (("ape_prior_rows", (Status.BRIDGED, Status.PRIOR_ONLY),
               "rows whose pose comes from the motion prior (bridged, prior_only)"),
              ("ape_poorly_determined_rows", (Status.POORLY_DETERMINED,),
               "rows whose pose is kept but poorly determined: 3 std beyond the accuracy limit (poorly_determined)"))
    for key, members, note in groups:
        sel = extra & np.isin(status, [m.value for m in members])
        if sel.any():
            p2, a2 = ape(est[sel], truth[sel])
            report[key] = {"rows": int(sel.sum()), "position_cm": _stats_scaled(p2, 100.0),
                           "orientation_deg": _stats_scaled(a2, 180 / np.pi), "note": note}
    rpes = []
    for delta, unit in rpe_deltas:
        pairs = rpe_pairs(truth[use][:, :3], t[use], delta, unit)
        rt, rr = rpe(est[use], truth[use], pairs)
        rpes.append({"delta": delta, "unit": unit, "pairs": int(len(pairs)), "translation_cm": _stats_scaled(rt, 100.0),
                     "rotation_deg": _stats_scaled(rr, 180 / np.pi)})
    report["rpe"] = rpes
    return Evaluation(report, use, pos, ang, truth)
