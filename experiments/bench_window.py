"""Sliding-window smoother: milliseconds per sample (mean, p99) of the streaming API.

    python experiments/bench_window.py              # 1 s lag, 100 Hz, 20,000 samples

Feeds the simulated eq. 18 log at 100 Hz one sample at a time to SlidingWindow.add and
times every call; prints the per-sample DK of the same samples for comparison.
"""

from __future__ import annotations

import argparse
import gc
import resource
import time

import numpy as np
from common import paper_log

from cablepose.solvers.dk import solve_sample
from cablepose.io.estimates import error_summary
from cablepose.models.measurements import PoseModelCache
from cablepose.solvers.termination import PAPER_INITIAL_GUESS, paper_setting
from cablepose.smoothing.window import SlidingWindow


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--samples", type=int, default=20000)
    ap.add_argument("--lag", type=float, default=1.0)
    ap.add_argument("--rate", type=float, default=100.0)
    ap.add_argument("--sensors", default="sli")
    args = ap.parse_args()
    robot, sim = paper_log(args.samples, rate_hz=args.rate)
    win = SlidingWindow(robot, args.lag, sensors=args.sensors)
    ms = np.empty(len(sim))
    est = np.empty((len(sim), 6))
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    gc.disable()
    for i in range(len(sim)):
        t0 = time.perf_counter()
        up = win.add(sim.t[i], sim.measurements[i])
        ms[i] = 1e3 * (time.perf_counter() - t0)
        est[i] = up.xyz_rpy
    rss1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    # per-sample DK on the same samples, same loop shape
    term = paper_setting("B-3sigma", robot)
    cache = PoseModelCache(robot)
    guess = PAPER_INITIAL_GUESS
    dk_ms = np.empty(len(sim))
    for i in range(len(sim)):
        t0 = time.perf_counter()
        res = solve_sample(robot, sim.measurements[i], guess, term, sensors=args.sensors, cache=cache)
        dk_ms[i] = 1e3 * (time.perf_counter() - t0)
        if res.ok:
            guess = res.world_T_platform
    gc.enable()
    s = error_summary(est, sim.truth)
    print(f"sliding window, lag {args.lag:g} s at {args.rate:g} Hz ({int(args.lag * args.rate)} poses), {len(sim)} samples, "
          f"sensors {args.sensors}, {win.restarts} restarts")
    print(f"  window : mean {ms.mean():.3f} ms, p99 {np.percentile(ms, 99):.3f} ms, max {ms.max():.2f} ms per sample; "
          f"filtered estimate error: mean {s['mean_pos_cm']:.3f} cm, {s['mean_ori_deg']:.3f} deg")
    print(f"  peak RSS {rss0:.0f} MB before the run, {rss1:.0f} MB after {len(sim)} samples")
    print(f"  per-sample DK: mean {dk_ms.mean():.3f} ms, p99 {np.percentile(dk_ms, 99):.3f} ms; window / DK = "
          f"{ms.mean() / dk_ms.mean():.2f}x")


if __name__ == "__main__":
    main()
