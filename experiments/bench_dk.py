"""Per-sample DK timing against same-run baselines (trust issue items 2 and 5, issue 11 item 4).

    python experiments/bench_dk.py --samples 5000 [--revision d68d4e2]

Milliseconds per sample, mean and p99, along the simulated eq. 18 trajectory at 100 Hz with
Table 3 Gaussian errors, warm-started sample to sample, garbage collector paused (as in
``solve_trajectory``), each solver called once before the timing (numba's cache load). Two
baselines run in the same process on the same data, each loaded from git into its own module
(``common.module_at``; they import today's models):

- ``baseline``: ``solve_sample`` as it was before the trust work (commit ``BASELINE``:
  CustomFactor graph and GaussNewtonOptimizer per sample, vectorized checks at N = 1), the
  paper's Algorithm 2 (min_iterations 0); the ``vs base`` column;
- ``@REV``: dk.py at ``--revision`` (default :data:`REVISION`, the last commit before the
  compiled per-sample path: one GTSAM JacobianFactor per step), with the defaults (set B 3 sigma,
  at least one Gauss-Newton step); the ``vs rev`` column.

Rows: ``Algorithm 2`` (min_iterations 0) and ``min 1`` (the default: one step at least, no
sample-and-hold), each with today's default engine (numba: the whole sample in one compiled
call) and ``engine="gtsam"`` (each step GTSAM's solve of one JacobianFactor, the reference);
``runner, defaults``: ``solve_trajectory`` with every default (plausibility and re-seeding, fault
detection and gate), total time / samples, at the revision and today.

Also printed: mean iterations, mean position / orientation error and the staircase (share of
rows identical to the previous).
"""

from __future__ import annotations

import argparse
import functools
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
REVISION = "d68d4e2"  # dk.py before the compiled per-sample path (issue 11 item 4)
PAPER_MS = {"sli": (2.06, 26.8), "li": (0.966, 5.36), "sl": (0.973, 9.72), "si": (0.879, 11.5)}


def load_baseline(commit: str = BASELINE, name: str = "baseline_dk") -> types.ModuleType:
    """The dk.py module of ``commit`` (it imports today's models)."""
    return module_at(commit, "src/cablepose/solvers/dk.py", name)


def time_per_sample(solver, robot, Z, term, sensors, kernel=None):
    """Warm start from the last solution, garbage collector paused, timing each sample.
    ``kernel``: the single-pose model of the ``PoseModelCache`` (None: numba when importable)."""
    cache = PoseModelCache(robot, kernel=kernel)
    cache.evaluate(gtsam.Pose3())  # load the compiled model outside the timing
    cache.clear()
    guess = PAPER_INITIAL_GUESS
    solver(robot, Z[0], guess, term, sensors=sensors, cache=cache)  # compile / load outside the timing
    cache.clear()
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
    ap.add_argument("--revision", default=REVISION, help=f"baseline revision of dk.py (default {REVISION})")
    args = ap.parse_args()
    robot = load_robot()
    full = paper_trajectory(rate_hz=100.0)
    tr = Trajectory(full.t[: args.samples], full.controlled[: args.samples], full.description)
    sim = simulate(robot, tr, load_errors(robot, args.errors), seed=args.seed)
    old = load_baseline()
    rev = load_baseline(args.revision, "revision_dk")
    paper = paper_setting("B-3sigma", robot)
    default = set_b(robot, 3.0)
    gtsam_step = functools.partial(solve_sample, engine="gtsam")
    print(f"per-sample DK, {len(tr)} samples of the eq. 18 path at 100 Hz, {args.errors} errors, set B 3 sigma; "
          f"baselines = dk.py of {BASELINE} (base) and of {args.revision} (rev) loaded from git, same process")
    print(f"{'sensors':8s} {'variant':24s} {'mean ms':>8s} {'p99 ms':>8s} {'vs base':>8s} {'vs rev':>7s} {'mean it':>8s} "
          f"{'pos cm':>7s} {'ori deg':>8s} {'held %':>7s}")
    for sensors in args.sensors:
        base = None
        ref = None
        for name, solver, term, kernel in (
                ("baseline", old.solve_sample, paper, "numpy"),
                ("Algorithm 2, gtsam step", gtsam_step, paper, None),
                ("Algorithm 2", solve_sample, paper, None),
                (f"min 1 @{args.revision}", rev.solve_sample, default, None),
                ("min 1, gtsam step", gtsam_step, default, None),
                ("min 1 (default)", solve_sample, default, None)):
            ms, est, iters = time_per_sample(solver, robot, sim.measurements, term, sensors, kernel)
            base = base or ms.mean()
            if solver is rev.solve_sample:
                ref = ms.mean()
            vs_rev = f"{ref / ms.mean():6.2f}x" if ref else ""
            s = error_summary(est, sim.truth)
            print(f"{sensors:8s} {name:24s} {ms.mean():8.3f} {np.percentile(ms, 99):8.3f} {base / ms.mean():7.2f}x "
                  f"{vs_rev:>7s} {iters.mean():8.2f} {s['mean_pos_cm']:7.3f} {s['mean_ori_deg']:8.3f} "
                  f"{_staircase(est):7.1f}", flush=True)
        ref_run = None
        for name, runner in ((f"runner @{args.revision}", rev.solve_trajectory), ("runner, defaults", solve_trajectory)):
            runner(robot, sim.measurements[:2], default, sensors=sensors, t=sim.t[:2])  # compile / load
            gc.disable()
            t0 = time.perf_counter()
            traj = runner(robot, sim.measurements, default, sensors=sensors, t=sim.t)
            el = 1e3 * (time.perf_counter() - t0) / len(tr)
            gc.enable()
            ref_run = ref_run or el
            s = error_summary(traj.xyz_rpy, sim.truth)
            print(f"{sensors:8s} {name:24s} {el:8.3f} {'':>8s} {base / el:7.2f}x {ref_run / el:6.2f}x "
                  f"{traj.iterations.mean():8.2f} {s['mean_pos_cm']:7.3f} {s['mean_ori_deg']:8.3f} "
                  f"{_staircase(traj.xyz_rpy):7.1f}", flush=True)


if __name__ == "__main__":
    main()
