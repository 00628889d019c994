"""Consistency of the estimators against the Cramer-Rao bound (issue 12, item 2).

    python experiments/consistency.py             # full size, ~4 min on 2 cores
    python experiments/consistency.py --quick     # a few seconds-to-a-minute development run
    python experiments/consistency.py --jobs 2    # the Monte Carlo runs on 2 processes, same numbers
    python experiments/consistency.py --robot data/robots/irma_4cable_si_design.toml --sets sli sl si --no-smoother

DK (``cablepose.solvers.batch.solve_batch``): at P poses drawn from the prototype's static
workspace (``study_common.static_workspace``), M independent noise draws each (Gaussian
``table3_gaussian`` and ``realistic`` errors of ``data/errors``), solved from a guess 2 cm /
2 deg off the truth with set A (converged, the estimator the bound describes) and with set B
(3 sigma, the paper's Algorithm 2). Per sensor set:
  * RMS error / CRB: the RMS position (rotation) error over the draws divided by the bound
    sqrt(tr P_vv) (sqrt(tr P_ww)) at the true pose, averaged over poses (1 = efficient);
  * NEES e^T P^-1 e of the tangent error e = [omega, v] (T_est = T_true Exp(e) to first order)
    with P the covariance the solver reports, ANEES over the K solved rows and its 95% band
    chi2(6K)/K, and the fraction of rows whose NEES is inside the per-row 95% band of chi2(6)
    (which stays meaningful when rows are correlated);
  * the statuses the package gives (rows not ``ok`` are not scored).
Smoother (``cablepose.smoothing.smoother.smooth_trajectory``, marginals on): S seeds of a short
eq. 18 log, same errors and sets; NEES with the marginal covariances, and the error over the
per-sample bound (the smoother can beat a per-sample bound: it also uses the motion prior).
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import Counter
from functools import partial
from pathlib import Path

import numpy as np
from scipy.stats import chi2

sys.path.insert(0, str(Path(__file__).resolve().parent))
from study_common import SENSOR_SETS, set_mask, static_workspace  # noqa: E402

from cablepose.models.lie import so3_log  # noqa: E402
from cablepose.models.measurements import predict  # noqa: E402
from cablepose.parallel import map_jobs, unwrap  # noqa: E402
from cablepose.models.observability import observability  # noqa: E402
from cablepose.models.robot import load_robot  # noqa: E402
from cablepose.models.rotations import rotation_from_rpy  # noqa: E402
from cablepose.sim.errors import apply_errors, load_errors  # noqa: E402
from cablepose.sim.simulate import simulate  # noqa: E402
from cablepose.sim.trajectories import Trajectory, paper_trajectory  # noqa: E402
from cablepose.solvers.batch import solve_batch  # noqa: E402
from cablepose.solvers.termination import set_a, set_b  # noqa: E402

DK_SETS = ("sli", "li", "sl", "si", "li-rp", "sl+yaw", "l")
SMOOTH_SETS = ("sli", "li", "sl", "si")
ERRORS = ("table3_gaussian", "realistic")


def tangent_error(xyz_rpy_est: np.ndarray, xyz_rpy_true: np.ndarray) -> np.ndarray:
    """e = [omega, v] with R_est = R_true Exp(omega), p_est = p_true + R_true v (N, 6)."""
    Rt, Re = rotation_from_rpy(xyz_rpy_true[:, 3:]), rotation_from_rpy(xyz_rpy_est[:, 3:])
    om = so3_log(Rt.transpose(0, 2, 1) @ Re)
    v = np.einsum("nji,nj->ni", Rt, xyz_rpy_est[:, :3] - xyz_rpy_true[:, :3])
    return np.concatenate([om, v], axis=1)


def nees(e: np.ndarray, P: np.ndarray) -> np.ndarray:
    """e^T P^-1 e per row (NaN where P is not finite or not invertible)."""
    out = np.full(e.shape[0], np.nan)
    good = np.isfinite(P).all(axis=(1, 2)) & np.isfinite(e).all(axis=1)
    if good.any():
        out[good] = np.einsum("ni,ni->n", e[good], np.linalg.solve(P[good], e[good][..., None])[..., 0])
    return out


def nees_stats(values: np.ndarray, dof: int = 6) -> dict:
    v = values[np.isfinite(values)]
    K = v.size
    if K == 0:
        return {"K": 0, "anees": np.nan, "lo": np.nan, "hi": np.nan, "inside": np.nan, "row_in": np.nan}
    lo, hi = chi2.ppf([0.025, 0.975], dof * K) / K
    rlo, rhi = chi2.ppf([0.025, 0.975], dof)
    a = float(v.mean())
    return {"K": K, "anees": a, "lo": lo, "hi": hi, "inside": bool(lo <= a <= hi),
            "row_in": float(((v >= rlo) & (v <= rhi)).mean())}


def masked(robot, Z: np.ndarray, name: str) -> np.ndarray:
    Zm = np.array(Z, dtype=float)
    Zm[:, ~set_mask(robot, name)] = np.nan
    return Zm


def status_text(status) -> str:
    c = Counter(s.value for s in status)
    return ", ".join(f"{k} {100 * v / len(status):.0f}%" for k, v in c.most_common(3))


def dk_inputs(robot, poses, draws, errors_name, seed):
    """(X, Z, guess) of :func:`dk_study`: the true poses repeated ``draws`` times, their noisy
    measurements and the guesses 2 cm / 2 deg off."""
    X = np.repeat(poses, draws, axis=0)
    R = rotation_from_rpy(X[:, 3:])
    clean = predict(robot, R, X[:, :3], jacobians=False).h
    from cablepose.sim.statics import tensions_at

    tau, _ = tensions_at(robot, X)
    t = np.arange(X.shape[0]) * 0.01
    Z = apply_errors(robot, load_errors(robot, errors_name), t, clean, tau, seed)
    rng = np.random.default_rng(seed + 100)
    d = rng.normal(size=(X.shape[0], 3))
    a = rng.normal(size=(X.shape[0], 3))
    guess = X.copy()
    guess[:, :3] += 0.02 * d / np.linalg.norm(d, axis=1, keepdims=True)
    guess[:, 3:] += np.deg2rad(2.0) * a / np.linalg.norm(a, axis=1, keepdims=True)
    return X, Z, guess


def dk_study(robot, poses, draws, errors_name, seed, progress, sets=DK_SETS, jobs=1):
    """Rows: one per (set, termination), each solved on a pool item (``jobs`` processes)."""
    return dk_studies(robot, poses, draws, (errors_name,), seed, progress, sets, jobs)


def dk_studies(robot, poses, draws, errors, seed, progress, sets=DK_SETS, jobs=1):
    """:func:`dk_study` of every error model in ``errors``, on one pool; rows in that order."""
    inputs = {e: dk_inputs(robot, poses, draws, e, seed) for e in errors}
    items = [(e, s, term) for e in errors for s in sets for term in ("A", "B3")]
    fn = partial(_dk_row, robot, poses, draws, inputs, 2 if jobs <= 1 else 1)
    return unwrap(map_jobs(fn, items, jobs=jobs, chunksize=1, progress="DK" if progress else False),
                  labels=[f"DK {e} {s} {t}" for e, s, t in items])


def _dk_row(robot, poses, draws, inputs, workers, item):
    """One (errors, set, termination) of :func:`dk_studies` (a pool item). ``workers``:
    solve_batch's threads (2 in one process, 1 per pool worker; the rows are solved
    independently either way)."""
    errors_name, name, term_name = item
    X, Z, guess = inputs[errors_name]
    P = len(poses)
    term = set_a() if term_name == "A" else set_b(robot, 3.0)
    res = solve_batch(robot, masked(robot, Z, name), term, guess, workers=workers)
    ok = res.ok
    obs = observability(robot, poses, set_mask(robot, name))
    e = tangent_error(res.xyz_rpy, X)
    rep = nees_stats(nees(e[ok], res.covariance[ok]))
    crb = nees_stats(nees(e[ok], np.repeat(obs.covariance, draws, axis=0)[ok]))
    pos_ratio, ori_ratio = [], []
    okp = ok.reshape(P, draws)
    ep = np.linalg.norm(e[:, 3:], axis=1).reshape(P, draws)
    eo = np.linalg.norm(e[:, :3], axis=1).reshape(P, draws)
    for k in range(P):
        if okp[k].sum() >= max(3, draws // 2) and not obs.rank_deficient[k]:
            pos_ratio.append(np.sqrt(np.mean(ep[k, okp[k]] ** 2)) / obs.position_bound_m[k])
            ori_ratio.append(np.sqrt(np.mean(eo[k, okp[k]] ** 2)) / obs.orientation_bound_rad[k])
    return {"set": name, "mode": f"dk-{term_name}", "errors": errors_name, "ok": float(ok.mean()),
            "pos_ratio": float(np.mean(pos_ratio)) if pos_ratio else np.nan,
            "ori_ratio": float(np.mean(ori_ratio)) if ori_ratio else np.nan,
            "rms_pos_mm": float(1e3 * np.sqrt(np.mean(ep[okp] ** 2))) if ok.any() else np.nan,
            "nees": rep, "nees_crb": crb, "status": status_text(res.status)}


def _smooth_run(robot, tr, item):
    """One (errors, set, seed) smoother run of :func:`smooth_studies` (a pool item)."""
    from cablepose.smoothing.smoother import smooth_trajectory

    errors_name, name, seed = item
    sim = simulate(robot, tr, load_errors(robot, errors_name), seed=seed + 1)
    res = smooth_trajectory(robot, sim.t, masked(robot, sim.measurements, name), marginals=True)
    ok = res.ok
    e = tangent_error(res.xyz_rpy, sim.truth)
    obs = observability(robot, sim.truth, set_mask(robot, name))
    return {"nees": nees(e[ok], res.covariance[ok]), "ep": np.linalg.norm(e[ok, 3:], axis=1),
            "eo": np.linalg.norm(e[ok, :3], axis=1), "bp": obs.position_bound_m[ok],
            "bo": obs.orientation_bound_rad[ok], "ok": ok, "status": list(res.status), "stop": res.stop_reason}


def smooth_study(robot, samples, seeds, errors_name, progress, sets=SMOOTH_SETS, jobs=1):
    """Rows: one per set, over ``seeds`` smoother runs (pool items on ``jobs`` processes)."""
    return smooth_studies(robot, samples, seeds, (errors_name,), progress, sets, jobs)


def smooth_studies(robot, samples, seeds, errors, progress, sets=SMOOTH_SETS, jobs=1):
    """:func:`smooth_study` of every error model in ``errors``, on one pool; rows in that order."""
    full = paper_trajectory(rate_hz=20.0)
    tr = Trajectory(full.t[:samples], full.controlled[:samples], full.description)
    items = [(e, s, seed) for e in errors for s in sets for seed in range(seeds)]
    runs = unwrap(map_jobs(partial(_smooth_run, robot, tr), items, jobs=jobs, chunksize=1,
                           progress="smooth" if progress else False),
                  labels=[f"smooth {e} {s} seed {k}" for e, s, k in items])
    rows = []
    for errors_name in errors:
        acc = {}
        for (e, name, _seed), run in zip(items, runs):  # in the items' order, whatever the completion order
            if e != errors_name:
                continue
            a = acc.setdefault(name, {"nees": [], "ep": [], "eo": [], "bp": [], "bo": [], "ok": [], "status": []})
            for k in ("nees", "ep", "eo", "bp", "bo", "ok"):
                a[k].append(run[k])
            a["status"].extend(run["status"])
            a["stop"] = run["stop"]
        rows += [_smooth_row(name, errors_name, a) for name, a in acc.items()]
    return rows


def _smooth_row(name, errors_name, a) -> dict:
    ep, eo, bp, bo = (np.concatenate(a[k]) for k in ("ep", "eo", "bp", "bo"))
    full_rank = np.isfinite(bp)
    return {"set": name, "mode": "smooth", "errors": errors_name, "ok": float(np.concatenate(a["ok"]).mean()),
            "pos_ratio": float(np.sqrt(np.mean(ep[full_rank] ** 2)) / np.sqrt(np.mean(bp[full_rank] ** 2)))
            if full_rank.any() else np.nan,
            "ori_ratio": float(np.sqrt(np.mean(eo[full_rank] ** 2)) / np.sqrt(np.mean(bo[full_rank] ** 2)))
            if full_rank.any() else np.nan,
            "rms_pos_mm": float(1e3 * np.sqrt(np.mean(ep ** 2))) if ep.size else np.nan,
            "nees": nees_stats(np.concatenate(a["nees"])), "nees_crb": None,
            "status": status_text(np.array(a["status"], dtype=object))}


def print_rows(rows):
    print(f"\n{'errors':16s} {'mode':7s} {'set':7s} {'ok':>5s} {'rmsPos':>7s} {'pos/':>6s} {'ori/':>6s} | "
          f"{'ANEES (reported cov)':^30s} {'rows in':>7s} | {'ANEES(CRB)':>10s} | statuses")
    print(f"{'':16s} {'':7s} {'':7s} {'[%]':>5s} {'[mm]':>7s} {'CRB':>6s} {'CRB':>6s} | "
          f"{'value':>8s} {'95% band':>15s} {'in?':>5s} {'[%]':>7s} | {'':>10s} |")
    for r in rows:
        n = r["nees"]
        band = f"[{n['lo']:.2f}, {n['hi']:.2f}]" if n["K"] else "-"
        inside = ("yes" if n["inside"] else "NO") if n["K"] else "-"
        crb = r["nees_crb"]
        crb_txt = f"{crb['anees']:10.2f}" if crb and crb["K"] else f"{'-':>10s}"
        print(f"{r['errors']:16s} {r['mode']:7s} {r['set']:7s} {100 * r['ok']:5.0f} {r['rms_pos_mm']:7.2f} "
              f"{r['pos_ratio']:6.2f} {r['ori_ratio']:6.2f} | {n['anees']:8.2f} {band:>15s} {inside:>5s} "
              f"{100 * n['row_in']:7.1f} | {crb_txt} | {r['status']}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--poses", type=int, default=40, help="workspace poses for DK (default 40)")
    ap.add_argument("--draws", type=int, default=100, help="noise draws per pose (default 100)")
    ap.add_argument("--samples", type=int, default=1000, help="samples of each smoother log (20 Hz; default 1000)")
    ap.add_argument("--seeds", type=int, default=4, help="smoother Monte Carlo runs per set (default 4)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--robot", default=None, help="robot TOML (default: the shipped prototype)")
    ap.add_argument("--sets", nargs="+", default=None, choices=list(SENSOR_SETS),
                    help=f"sensor sets (default DK: {' '.join(DK_SETS)}; smoother: {' '.join(SMOOTH_SETS)})")
    ap.add_argument("--quick", action="store_true", help="12 poses x 40 draws; 2 smoother runs of 300 samples")
    ap.add_argument("--no-smoother", action="store_true")
    ap.add_argument("--jobs", type=int, default=1,
                    help="worker processes for the Monte Carlo runs (default 1; the numbers do not depend on it)")
    args = ap.parse_args(argv)
    if args.quick:
        args.poses, args.draws, args.samples, args.seeds = 12, 40, 300, 2
    robot = load_robot(args.robot)
    t0 = time.perf_counter()
    grid, X, inside = static_workspace(robot, 0.1)
    rng = np.random.default_rng(args.seed)
    poses = X[inside][rng.choice(inside.sum(), size=args.poses, replace=False)]
    print(f"{robot.name}; DK: {args.poses} workspace poses x {args.draws} draws; smoother: {args.seeds} runs x {args.samples} samples "
          f"of the eq. 18 path at 20 Hz")
    rows = dk_studies(robot, poses, args.draws, ERRORS, args.seed, True, args.sets or DK_SETS, jobs=args.jobs)
    print_rows(rows)
    if not args.no_smoother:
        srows = smooth_studies(robot, args.samples, args.seeds, ERRORS, True, args.sets or SMOOTH_SETS, jobs=args.jobs)
        print_rows(srows)
    print(f"\ntotal {time.perf_counter() - t0:.1f} s")


if __name__ == "__main__":
    main()
