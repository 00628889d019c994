"""Accuracy of per-sample DK, sliding window and whole-trajectory smoothing on the simulated
eq. 18 log (73,891 samples, Table 3 Gaussian errors, sensor set sli); DK is Algorithm 2
(3 sigma), per sample warm-started (the paper's method) and batch.

    python experiments/compare_estimators.py --plot out/compare.png

Prints mean and max position and orientation errors of each estimator and the ratio of the
smoother's mean position error to DK's (target <= 1/3), and plots the errors over time.
"""

from __future__ import annotations

import argparse
import time

from common import PAPER_N, paper_log

from cablepose.solvers.batch import solve_batch
from cablepose.solvers.dk import solve_trajectory
from cablepose.io.estimates import error_summary, pose_errors
from cablepose.smoothing.motion import MotionPrior
from cablepose.smoothing.smoother import smooth_trajectory
from cablepose.solvers.termination import paper_setting
from cablepose.smoothing.window import run_window


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--samples", type=int, default=PAPER_N)
    ap.add_argument("--errors", default="table3_gaussian")
    ap.add_argument("--sensors", default="sli")
    ap.add_argument("--lag", type=float, default=1.0)
    ap.add_argument("--plot", default=None, help="PNG of the errors over time")
    args = ap.parse_args()
    robot, sim = paper_log(args.samples, errors=args.errors)
    term = paper_setting("B-3sigma", robot)
    runs = {}
    tq = time.perf_counter()
    runs["DK per sample (warm start)"] = solve_trajectory(robot, sim.measurements, term, sensors=args.sensors).xyz_rpy
    t0 = time.perf_counter()
    runs["DK batch (decimated guesses)"] = solve_batch(robot, sim.measurements, term, sensors=args.sensors).xyz_rpy
    t1 = time.perf_counter()
    runs[f"window ({args.lag:g} s lag)"] = run_window(robot, sim.t, sim.measurements, args.lag, sensors=args.sensors).xyz_rpy
    t2 = time.perf_counter()
    runs["smoother (random walk)"] = smooth_trajectory(
        robot, sim.t, sim.measurements, sensors=args.sensors, prior=MotionPrior(model="random_walk")).xyz_rpy
    t3 = time.perf_counter()
    runs["smoother (WNOA, default)"] = smooth_trajectory(robot, sim.t, sim.measurements, sensors=args.sensors).xyz_rpy
    t4 = time.perf_counter()
    seconds = [t0 - tq, t1 - t0, t2 - t1, t3 - t2, t4 - t3]
    print(f"{'estimator':30s} {'mean pos cm':>11s} {'max pos cm':>10s} {'mean ori deg':>12s} {'max ori deg':>11s} {'time s':>7s}")
    summaries = {}
    for (name, X), sec in zip(runs.items(), seconds):
        s = error_summary(X, sim.truth)
        summaries[name] = s
        print(f"{name:30s} {s['mean_pos_cm']:11.3f} {s['max_pos_cm']:10.3f} {s['mean_ori_deg']:12.3f} "
              f"{s['max_ori_deg']:11.3f} {sec:7.1f}")
    dk = summaries["DK per sample (warm start)"]["mean_pos_cm"]
    dkb = summaries["DK batch (decimated guesses)"]["mean_pos_cm"]
    for name in list(runs)[2:]:
        print(f"  {name}: mean position error / per-sample DK's = {summaries[name]['mean_pos_cm'] / dk:.2f}, "
              f"/ batch DK's = {summaries[name]['mean_pos_cm'] / dkb:.2f}")
    if args.plot:
        from cablepose.plots import plot_estimate_errors

        errs = {name: pose_errors(X, sim.truth) for name, X in runs.items()}
        print(f"wrote {plot_estimate_errors(sim.t, errs, args.plot, title='eq. 18 raster, ' + args.errors)}")


if __name__ == "__main__":
    main()
