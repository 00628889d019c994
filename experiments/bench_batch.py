"""Batch DK vs the per-sample GTSAM path, same log, same run (issue: batch and smoothing).

    python experiments/bench_batch.py            # 73,891 samples, sli, Algorithm 2 (3 sigma)

Prints wall times (batch: median of --repeats runs, including the starting guesses), the time
per pose, and the ratios to the per-sample GTSAM path and to the paper's 2.06 ms (MATLAB).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from common import PAPER_N, paper_log

from cablepose.solvers.batch import initial_guesses, solve_batch
from cablepose.solvers.dk import solve_trajectory
from cablepose.io.estimates import error_summary
from cablepose.solvers.termination import PAPER_INITIAL_GUESS, paper_setting


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--samples", type=int, default=PAPER_N)
    ap.add_argument("--sensors", default="sli")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--workers", type=int, default=None)
    args = ap.parse_args()
    robot, sim = paper_log(args.samples)
    Z = sim.measurements
    term = paper_setting("B-3sigma", robot)
    N = len(Z)

    t0 = time.perf_counter()
    seq = solve_trajectory(robot, Z, term, PAPER_INITIAL_GUESS, sensors=args.sensors)
    t_seq = time.perf_counter() - t0

    runs, guess_s = [], []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        G = initial_guesses(robot, Z, term, sensors=args.sensors)
        t1 = time.perf_counter()
        b = solve_batch(robot, Z, term, G, sensors=args.sensors, workers=args.workers)
        runs.append(time.perf_counter() - t0)
        guess_s.append(t1 - t0)
    t_b = float(np.median(runs))
    s_seq, s_b = error_summary(seq.xyz_rpy, sim.truth), error_summary(b.xyz_rpy, sim.truth)
    print(f"sensor set {args.sensors}, Algorithm 2 (3 sigma), {N} samples")
    print(f"  per-sample GTSAM path : {t_seq:8.3f} s  {1e6 * t_seq / N:8.2f} us/pose  "
          f"mean pos {s_seq['mean_pos_cm']:.3f} cm  solved {s_seq['solved']}")
    print(f"  batch (numpy)         : {t_b:8.3f} s  {1e6 * t_b / N:8.2f} us/pose  "
          f"mean pos {s_b['mean_pos_cm']:.3f} cm  solved {s_b['solved']}  "
          f"(median of {len(runs)}: {', '.join(f'{r:.3f}' for r in runs)}; guesses {np.median(guess_s):.3f} s)")
    print(f"  batch iterations      : {np.bincount(b.iterations).tolist()} samples with 0, 1, 2, ... iterations")
    print(f"  speed-up vs per-sample GTSAM path: {t_seq / t_b:.1f}x; vs the paper's 2.06 ms/pose: "
          f"{2.06e-3 * N / t_b:.0f}x")


if __name__ == "__main__":
    main()
