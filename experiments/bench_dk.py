"""Per-sample DK timing (issue: core). Milliseconds per sample, mean and p99, of the
GTSAM per-sample direct kinematics along the simulated eq. 18 trajectory at 100 Hz with
Table 3 Gaussian errors, Algorithm 2 (3 sigma), warm-started sample to sample.

    python experiments/bench_dk.py --samples 5000

Prints the figures next to the paper's MATLAB times (Table 6: sli 2.06 ms, li 0.966 ms).
"""

from __future__ import annotations

import argparse
import gc
import time

import numpy as np

from cablepose.solvers.dk import solve_sample
from cablepose.io.estimates import error_summary
from cablepose.models.measurements import PoseModelCache
from cablepose.models.robot import load_robot
from cablepose.sim.errors import load_errors
from cablepose.sim.simulate import simulate
from cablepose.sim.trajectories import Trajectory, paper_trajectory
from cablepose.solvers.termination import PAPER_INITIAL_GUESS, paper_setting

PAPER_MS = {"sli": (2.06, 26.8), "li": (0.966, 5.36), "sl": (0.973, 9.72), "si": (0.879, 11.5)}


def time_per_sample(robot, Z, term, sensors, grouping="sample"):
    """Like dk.solve_trajectory (warm start, garbage collector paused), timing each sample."""
    cache = PoseModelCache(robot)
    guess = PAPER_INITIAL_GUESS
    ms = np.empty(len(Z))
    est = np.full((len(Z), 6), np.nan)
    iters = np.empty(len(Z), dtype=int)
    gc.disable()
    for i, z in enumerate(Z):
        t0 = time.perf_counter()
        res = solve_sample(robot, z, guess, term, sensors=sensors, cache=cache, grouping=grouping)
        ms[i] = 1e3 * (time.perf_counter() - t0)
        if res.ok:
            guess = res.world_T_platform
            est[i] = res.xyz_rpy
        iters[i] = res.iterations
    gc.enable()
    return ms, est, iters


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--samples", type=int, default=5000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--sensors", nargs="+", default=["sli", "li"])
    ap.add_argument("--grouping", choices=["sample", "sensor", "channel"], default="sample")
    args = ap.parse_args()
    robot = load_robot()
    full = paper_trajectory(rate_hz=100.0)
    tr = Trajectory(full.t[: args.samples], full.controlled[: args.samples], full.description)
    sim = simulate(robot, tr, load_errors(robot, "table3_gaussian"), seed=args.seed)
    term = paper_setting("B-3sigma", robot)
    print(f"per-sample DK, {len(tr)} samples of the eq. 18 path at 100 Hz, Table 3 Gaussian errors, "
          f"Algorithm 2 (3 sigma), factor grouping '{args.grouping}', garbage collector paused as in solve_trajectory")
    print(f"{'sensors':8s} {'mean ms':>8s} {'p99 ms':>8s} {'max ms':>8s} {'paper mean':>11s} {'ratio':>6s} "
          f"{'mean it':>8s} {'pos cm':>7s} {'ori deg':>8s}")
    for sensors in args.sensors:
        ms, est, iters = time_per_sample(robot, sim.measurements, term, sensors, args.grouping)
        s = error_summary(est, sim.truth)
        paper = PAPER_MS.get(sensors, (np.nan, np.nan))[0]
        print(f"{sensors:8s} {ms.mean():8.3f} {np.percentile(ms, 99):8.3f} {ms.max():8.3f} {paper:11.3f} "
              f"{paper / ms.mean():6.1f} {iters.mean():8.2f} {s['mean_pos_cm']:7.3f} {s['mean_ori_deg']:8.3f}")


if __name__ == "__main__":
    main()
