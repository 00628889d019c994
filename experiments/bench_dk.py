"""Per-sample GTSAM DK timing against a same-run baseline (trust issue items 2 and 5).

    python experiments/bench_dk.py --samples 5000

Milliseconds per sample, mean and p99, along the simulated eq. 18 trajectory at 100 Hz with
Table 3 Gaussian errors, warm-started sample to sample, garbage collector paused (as in
``solve_trajectory``). The baseline is ``solve_sample`` as it was before the trust work (commit
``BASELINE``: CustomFactor graph and GaussNewtonOptimizer per sample, vectorized checks at
N = 1), loaded from git into its own module and run in the same process on the same data.
Rows:

- ``baseline``: the old solver, the paper's Algorithm 2 (min_iterations 0);
- ``new, Algorithm 2``: today's ``solve_sample`` (one GTSAM JacobianFactor per step, scalar
  checks), min_iterations 0: the same iterations as the baseline;
- ``new, min 1``: with the default of one Gauss-Newton step at least (no sample-and-hold);
- ``..., numpy``: the same with the vectorized numpy model at N = 1 instead of the compiled
  single-pose model (``PoseModelCache(kernel="numpy")``; the baseline uses the numpy model too);
- ``runner, defaults``: ``solve_trajectory`` with every default (min 1, plausibility and
  re-seeding, fault detection and gate), total time / samples.

Also printed: mean position error and the staircase (share of rows identical to the previous).
"""

from __future__ import annotations

import argparse
import gc
import time
import types

import gtsam
import numpy as np
from common import module_at

from cablepose.io.estimates import error_summary
from cablepose.models.measurements import PoseModelCache
from cablepose.models.robot import load_robot
from cablepose.sim.errors import load_errors
from cablepose.sim.simulate import simulate
from cablepose.sim.trajectories import Trajectory, paper_trajectory
from cablepose.solvers.dk import solve_sample, solve_trajectory
from cablepose.solvers.termination import PAPER_INITIAL_GUESS, paper_setting, set_b

BASELINE = "affbdeb"  # main before the trust work
PAPER_MS = {"sli": (2.06, 26.8), "li": (0.966, 5.36), "sl": (0.973, 9.72), "si": (0.879, 11.5)}


def load_baseline(commit: str = BASELINE) -> types.ModuleType:
    """The dk.py module of ``commit`` (it imports today's models)."""
    return module_at(commit, "src/cablepose/solvers/dk.py", "baseline_dk")


def time_per_sample(solver, robot, Z, term, sensors, kernel=None):
    """Warm start from the last solution, garbage collector paused, timing each sample.
    ``kernel``: the single-pose model of the ``PoseModelCache`` (None: numba when importable)."""
    cache = PoseModelCache(robot, kernel=kernel)
    cache.evaluate(gtsam.Pose3())  # load the compiled model outside the timing
    cache.clear()
    guess = PAPER_INITIAL_GUESS
    ms = np.empty(len(Z))
    est = np.full((len(Z), 6), np.nan)
    iters = np.empty(len(Z), dtype=int)
    gc.disable()
    try:
        for i, z in enumerate(Z):
            t0 = time.perf_counter()
            res = solver(robot, z, guess, term, sensors=sensors, cache=cache)
            ms[i] = 1e3 * (time.perf_counter() - t0)
            if res.ok:
                guess = res.world_T_platform
                est[i] = res.xyz_rpy
            iters[i] = res.iterations
    finally:
        gc.enable()
    return ms, est, iters


def _staircase(est):
    same = np.all(est[1:] == est[:-1], axis=1) & np.isfinite(est[1:]).all(axis=1)
    return 100.0 * same.mean()


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--samples", type=int, default=5000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--sensors", nargs="+", default=["sli", "li"])
    ap.add_argument("--errors", default="table3_gaussian")
    args = ap.parse_args()
    robot = load_robot()
    full = paper_trajectory(rate_hz=100.0)
    tr = Trajectory(full.t[: args.samples], full.controlled[: args.samples], full.description)
    sim = simulate(robot, tr, load_errors(robot, args.errors), seed=args.seed)
    old = load_baseline()
    paper = paper_setting("B-3sigma", robot)
    print(f"per-sample DK, {len(tr)} samples of the eq. 18 path at 100 Hz, {args.errors} errors, set B 3 sigma; "
          f"baseline = dk.py of {BASELINE} loaded from git, same process")
    print(f"{'sensors':8s} {'variant':22s} {'mean ms':>8s} {'p99 ms':>8s} {'vs base':>8s} {'mean it':>8s} "
          f"{'pos cm':>7s} {'ori deg':>8s} {'held %':>7s}")
    for sensors in args.sensors:
        base = None
        for name, solver, term, kernel in (
                ("baseline", old.solve_sample, paper, "numpy"),
                ("new, Alg. 2, numpy", solve_sample, paper, "numpy"), ("new, Algorithm 2", solve_sample, paper, None),
                ("new, min 1, numpy", solve_sample, set_b(robot, 3.0), "numpy"),
                ("new, min 1", solve_sample, set_b(robot, 3.0), None)):
            ms, est, iters = time_per_sample(solver, robot, sim.measurements, term, sensors, kernel)
            base = base or ms.mean()
            s = error_summary(est, sim.truth)
            print(f"{sensors:8s} {name:22s} {ms.mean():8.3f} {np.percentile(ms, 99):8.3f} {base / ms.mean():7.2f}x "
                  f"{iters.mean():8.2f} {s['mean_pos_cm']:7.3f} {s['mean_ori_deg']:8.3f} {_staircase(est):7.1f}")
        gc.disable()
        t0 = time.perf_counter()
        traj = solve_trajectory(robot, sim.measurements, set_b(robot, 3.0), sensors=sensors, t=sim.t)
        el = 1e3 * (time.perf_counter() - t0) / len(tr)
        gc.enable()
        s = error_summary(traj.xyz_rpy, sim.truth)
        print(f"{sensors:8s} {'runner, defaults':22s} {el:8.3f} {'':>8s} {base / el:7.2f}x {traj.iterations.mean():8.2f} "
              f"{s['mean_pos_cm']:7.3f} {s['mean_ori_deg']:8.3f} {_staircase(traj.xyz_rpy):7.1f}")


if __name__ == "__main__":
    main()
