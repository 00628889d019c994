"""Honest std and the ok rule of DK / batch DK, measured on two regimes and two error models.

    python experiments/honest_std.py --out honest_std.md                  # batch, 6,000 samples per log
    python experiments/honest_std.py --modes dk,batch --samples 3000 --out f.md
    python experiments/honest_std.py --out honest_std.md --jobs 2     # on 2 processes, the same table

Logs: ``simulate_regime(robot, R, samples / 100 s, 100 Hz, E, seed)`` for R in quasi_static (the
eq. 18 path) and swing (a fast free swing), E in table3_gaussian (clean) and realistic. Each log is
solved with every sensor set (sli, li, sl) by the CLI's defaults (set B, 3 sigma) under three rules:

- ``before``: std limits 5 cm / 15 deg on the robot file's sigmas (the rule before honest std);
- ``rule``: the default limits, 3 std inside 5 cm / 5 deg (1.67 cm, 1.67 deg), file sigmas;
- ``honest``: the default limits on the std inflated by the log's variance factors
  (:func:`cablepose.solvers.honest.honest_std`, what ``cablepose estimate`` does).

Per log, sensors and rule: rows ok; rows ok but more than 5 cm / 5 deg from the truth (target 0);
share of ok rows of ``before`` that the rule rejects (must stay small for sli and li on clean
data); share of the rows with a pose whose position or rotation error exceeds 3 std (sqrt of the
trace); median std; the largest variance factor.
"""

from __future__ import annotations

import argparse
import time
from functools import partial

import numpy as np


def _errors(X, T):
    from cablepose.models.rotations import rotation_from_rpy

    ep = np.linalg.norm(X[:, :3] - T[:, :3], axis=1) * 100
    c = (np.einsum("nij,nij->n", rotation_from_rpy(np.nan_to_num(X[:, 3:])), rotation_from_rpy(T[:, 3:])) - 1) / 2
    eo = np.rad2deg(np.arccos(np.clip(c, -1, 1)))
    bad = ~np.isfinite(X).all(axis=1)
    ep[bad] = np.nan
    eo[bad] = np.nan
    return ep, eo


def _metrics(traj, truth, ref_ok=None):
    ep, eo = _errors(traj.xyz_rpy, truth)
    d = np.diagonal(traj.covariance, axis1=1, axis2=2)
    sp, so = np.sqrt(d[:, 3:].sum(axis=1)) * 100, np.rad2deg(np.sqrt(d[:, :3].sum(axis=1)))
    ok = traj.ok
    has = np.isfinite(sp) & np.isfinite(ep)
    with np.errstate(invalid="ignore"):
        tail = has & ((ep > 3 * sp) | (eo > 3 * so))
        wrong = ok & ((ep > 5) | (eo > 5))
    rej = np.nan if ref_ok is None else 100.0 * (ref_ok & ~ok).sum() / max(ref_ok.sum(), 1)
    return dict(ok=int(ok.sum()), wrong=int(wrong.sum()), rejected=rej, tail=100.0 * tail.sum() / max(has.sum(), 1),
                sp=float(np.nanmedian(sp[has])) if has.any() else np.nan,
                so=float(np.nanmedian(so[has])) if has.any() else np.nan)


def _simulated(regime, err, samples, seed):
    """The regime's log (cached per process: the items of one log mostly share a worker)."""
    key = (regime, err, samples, seed)
    if _SIM.get("key") != key:
        from cablepose.models.robot import load_robot
        from cablepose.sim.dynamics import simulate_regime
        from cablepose.sim.errors import load_errors, shipped_errors

        robot = load_robot()
        _SIM.update(key=key, sim=simulate_regime(robot, regime, samples / 100.0, 100.0,
                                                 load_errors(robot, shipped_errors(err)), seed=seed))
    return _SIM["sim"]


_SIM: dict = {}


def _case(samples, seed, item):
    """One (regime, errors, mode, sensors) case (a pool item): its table rows and a summary line."""
    from cablepose.models.robot import load_robot
    from cablepose.solvers.batch import solve_batch
    from cablepose.solvers.dk import solve_trajectory
    from cablepose.solvers.honest import honest_std
    from cablepose.solvers.termination import set_b

    regime, err, mode, s = item
    robot = load_robot()
    rule = set_b(robot, 3.0)
    before = rule.with_options(max_position_std_m=0.05, max_rotation_std_rad=float(np.deg2rad(15.0)))
    sim = _simulated(regime, err, samples, seed)

    def solve(term):
        if mode == "dk":
            return solve_trajectory(robot, sim.measurements, term, sensors=s, t=sim.t)
        return solve_batch(robot, sim.measurements, term, sensors=s, t=sim.t)

    a = solve(before)
    b = solve(rule)
    c, f = honest_std(robot, b, rule)
    ma = _metrics(a, sim.truth)
    rows = []
    for name, tr in (("before", a), ("rule", b), ("honest", c)):
        m = _metrics(tr, sim.truth, None if name == "before" else a.ok)
        rows.append([regime, err, mode, s, name, m["ok"], m["wrong"],
                     "" if name == "before" else f"{m['rejected']:.2f}", f"{m['tail']:.2f}",
                     f"{m['sp']:.2f} / {m['so']:.2f}", f"{f.max():.2f}" if name == "honest" else ""])
    return rows, f"{regime} {err} {mode} {s}: before ok-wrong {ma['wrong']}, after {rows[-1][6]}"


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True, help="markdown file to write the table to")
    ap.add_argument("--samples", type=int, default=6000)
    ap.add_argument("--modes", default="batch", help="comma-separated: dk, batch")
    ap.add_argument("--sensors", default="sli,li,sl")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--jobs", type=int, default=1,
                    help="worker processes, one (regime, errors, mode, sensors) case each (default 1; the table "
                         "does not depend on it)")
    args = ap.parse_args()

    from cablepose.parallel import map_jobs, unwrap

    items = [(regime, err, mode, s) for regime in ("quasi_static", "swing") for err in ("table3_gaussian", "realistic")
             for mode in args.modes.split(",") for s in args.sensors.split(",")]
    t0 = time.perf_counter()

    def show(o):
        if o.ok:
            print(f"{o.value[1]} ({time.perf_counter() - t0:.0f} s)", flush=True)

    # consecutive cases share a log: chunks of one log's cases keep its simulation to one worker
    per_log = len(args.modes.split(",")) * len(args.sensors.split(","))
    cases = unwrap(map_jobs(partial(_case, args.samples, args.seed), items, jobs=args.jobs,
                            chunksize=per_log if args.jobs > 1 else None, on_result=show),
                   labels=[" ".join(it) for it in items])
    rows = [r for case_rows, _ in cases for r in case_rows]
    hdr = ["regime", "errors", "mode", "sensors", "rule", "ok", "ok > 5 cm/5 deg", "rejected % of before-ok",
           "err > 3 std %", "median std cm / deg", "max variance factor"]
    lines = [f"# Honest std: {args.samples} samples per log at 100 Hz, seed {args.seed}", "",
             "| " + " | ".join(hdr) + " |", "|" + "---|" * len(hdr)]
    lines += ["| " + " | ".join(str(v) for v in r) + " |" for r in rows]
    with open(args.out, "w") as fh:
        fh.write("\n".join(lines) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
