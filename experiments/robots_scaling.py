"""DK and batch time per sample for n = 3, 4, 6, 8 cables (issue 23: speed grows at most
linearly with n), and the accuracy of each shipped robot against its Cramer-Rao bound.

Each robot: a noisy (table3_gaussian) quasi-static workspace raster, sensor set li (every
robot has it), per-sample DK (``solve_trajectory``) and batch DK (``solve_batch``), median of
``--repeats`` timed runs after a warm-up (compilation). Printed beside the 4-cable prototype's
figures of the same run (the baseline): time per sample, the ratio to the prototype's, and
n / 4 (what linear growth would give).

    nice python experiments/robots_scaling.py [--rows 2000] [--repeats 3]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from cablepose.models.observability import observability
from cablepose.models.robot import default_robot_path, load_robot
from cablepose.sim.errors import load_errors, shipped_errors
from cablepose.sim.simulate import simulate
from cablepose.sim.trajectories import Trajectory, workspace_raster
from cablepose.solvers.batch import solve_batch
from cablepose.solvers.dk import solve_trajectory
from cablepose.solvers.termination import SUCCESS, set_b

ROBOTS = ("three_cable_swivel", "irma_4cable", "nist_robocrane_6cable", "cogiro_8cable", "ipanema1_8cable")


def _timed(fn, repeats):
    fn()  # warm-up: compilation and caches
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times)), out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, default=2000)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    root = default_robot_path().parent
    rows = []
    for name in ROBOTS:
        robot = load_robot(root / f"{name}.toml")
        tr = workspace_raster(robot, rate_hz=10.0, speed_mps=0.05)
        tr = Trajectory(tr.t[: args.rows], tr.controlled[: args.rows], tr.description)
        sim = simulate(robot, tr, load_errors(robot, shipped_errors("table3_gaussian")), seed=5)
        term = set_b(robot, 3.0)
        N = len(sim)
        t_dk, dk = _timed(lambda r=robot, z=sim.measurements, k=term: solve_trajectory(r, z, k, sensors="li"), args.repeats)
        t_b, bt = _timed(lambda r=robot, z=sim.measurements, k=term: solve_batch(r, z, k, sensors="li"), args.repeats)
        crb = float(np.nanmean(observability(robot, sim.truth, "li").position_bound_m))
        stats = []
        for res in (dk, bt):
            st = np.asarray([getattr(v, "value", v) for v in res.status])
            ok = np.isin(st, [s.value for s in SUCCESS])
            ep = np.linalg.norm(np.asarray(res.xyz_rpy)[ok, :3] - sim.truth[ok, :3], axis=1)
            stats.append((ok.mean(), ep.mean() / crb, ep.max()))
        rows.append((name, robot.n_cables, N, t_dk / N, t_b / N, crb, stats))
    base = next(r for r in rows if r[0] == "irma_4cable")
    print(f"{'robot':24s} {'n':>2s} {'rows':>5s} {'DK us/row':>10s} {'x proto':>7s} {'batch us/row':>12s} "
          f"{'x proto':>7s} {'n/4':>5s} {'CRB mm':>7s}  DK solved, mean/CRB, max mm | batch")
    for name, n, N, tdk, tb, crb, stats in rows:
        (s1, r1, m1), (s2, r2, m2) = stats
        print(f"{name:24s} {n:2d} {N:5d} {tdk * 1e6:10.1f} {tdk / base[3]:7.2f} {tb * 1e6:12.1f} {tb / base[4]:7.2f} "
              f"{n / 4:5.2f} {crb * 1e3:7.3f}  {s1:6.1%} {r1:.2f} {m1 * 1e3:5.2f} | {s2:6.1%} {r2:.2f} {m2 * 1e3:5.2f}")


if __name__ == "__main__":
    main()
