"""Reproduce the paper's Tables 4-6 on a simulated log, next to the paper's numbers.

    python experiments/paper_tables.py --errors realistic     # or table3_gaussian

Table 4: sensor set sli with Algorithm 1 (T_r = 1e-8), Algorithm 2 (sigma) and (3 sigma).
Tables 5-6: Algorithm 2 (3 sigma) with sensor sets sli, li, sl, si.
Errors are over the solved samples (the paper's si column is NaN: the problem is rank
deficient). Times are per pose of the per-sample GTSAM path, warm-started as in the paper
(the paper's are MATLAB on the authors' machine: compare ratios, not absolutes).
"""

from __future__ import annotations

import argparse
import gc
import time

import numpy as np
from common import PAPER_N, paper_log

from cablepose.solvers.dk import solve_sample
from cablepose.io.estimates import error_summary
from cablepose.models.measurements import PoseModelCache
from cablepose.solvers.termination import PAPER_INITIAL_GUESS, paper_setting

PAPER_T4 = {"A": (0.159, 0.883, 0.216, 0.924, 6.30), "B-sigma": (0.163, 0.884, 0.217, 0.921, 5.20),
            "B-3sigma": (0.215, 1.21, 0.229, 1.19, 2.10)}
PAPER_T56 = {"sli": (0.215, 1.21, 0.229, 1.19, 2.06, 26.8), "li": (0.208, 1.16, 0.235, 1.17, 0.966, 5.36),
             "sl": (0.839, 3.62, 3.158, 11.1, 0.973, 9.72), "si": (np.nan, np.nan, np.nan, np.nan, 0.879, 11.5)}


def run(robot, Z, term, sensors):
    cache = PoseModelCache(robot)
    guess = PAPER_INITIAL_GUESS
    N = len(Z)
    X = np.full((N, 6), np.nan)
    ms = np.empty(N)
    statuses = {}
    gc.disable()
    for i in range(N):
        t0 = time.perf_counter()
        res = solve_sample(robot, Z[i], guess, term, sensors=sensors, cache=cache, covariance=False)
        ms[i] = 1e3 * (time.perf_counter() - t0)
        statuses[res.status.value] = statuses.get(res.status.value, 0) + 1
        if res.ok:
            guess = res.world_T_platform
            X[i] = res.xyz_rpy
    gc.enable()
    return X, ms, statuses


def row(name, s, ms, paper):
    ours = f"{s['mean_pos_cm']:7.3f} {s['max_pos_cm']:7.3f} {s['mean_ori_deg']:7.3f} {s['max_ori_deg']:7.3f} " \
           f"{ms.mean():7.3f} {ms.max():7.2f}"
    theirs = " ".join(f"{v:7.3f}" if np.isfinite(v) else f"{'NaN':>7s}" for v in paper)
    print(f"{name:10s} {ours}   | {theirs}")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--samples", type=int, default=PAPER_N)
    ap.add_argument("--errors", default="realistic")
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    robot, sim = paper_log(args.samples, errors=args.errors, seed=args.seed)
    head = (f"{'':10s} {'pos cm':>7s} {'max':>7s} {'ori deg':>7s} {'max':>7s} {'ms':>7s} {'max ms':>7s}   | "
            f"paper: pos, max, ori, max, ms[, max ms]")
    print("\nTable 4: sensor set sli")
    print(head)
    for name in ("A", "B-sigma", "B-3sigma"):
        X, ms, st = run(robot, sim.measurements, paper_setting(name, robot), "sli")
        row(name, error_summary(X, sim.truth), ms, PAPER_T4[name])
        print(f"{'':10s} statuses: {st}")
    print("\nTables 5-6: Algorithm 2 (3 sigma)")
    print(head)
    for sensors in ("sli", "li", "sl", "si"):
        X, ms, st = run(robot, sim.measurements, paper_setting("B-3sigma", robot), sensors)
        row(sensors, error_summary(X, sim.truth), ms, PAPER_T56[sensors])
        print(f"{'':10s} statuses: {st}")


if __name__ == "__main__":
    main()
