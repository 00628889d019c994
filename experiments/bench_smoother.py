"""Whole-trajectory smoother: wall time and peak memory on the simulated eq. 18 log.

    python experiments/bench_smoother.py            # 73,891 samples, sli, Table 3 errors

The smoother runs in a fresh child process that reads the log from a file, so the peak
resident memory it reports is the smoother's own (plus the interpreter and libraries).
Also prints the batch DK time of the same run for scale.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from common import PAPER_N, paper_log


def child(log_path: str, sensors: str, marginals: bool) -> None:
    from cablepose.io.estimates import error_summary
    from cablepose.io.logs import read_log
    from cablepose.models.robot import load_robot
    from cablepose.smoothing.smoother import smooth_trajectory

    robot = load_robot()
    log = read_log(log_path, robot)
    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t0 = time.perf_counter()
    res = smooth_trajectory(robot, log.t, log.measurements, sensors=sensors, marginals=marginals)
    elapsed = time.perf_counter() - t0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    print(json.dumps({"seconds": elapsed, "peak_rss_mb": peak / 1024, "rss_before_mb": base / 1024,
                      "stop": res.stop_reason, "iterations": int(res.iterations[0]), "errors": res.error_history,
                      "summary": error_summary(res.xyz_rpy, log.ground_truth)}))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--samples", type=int, default=PAPER_N)
    ap.add_argument("--sensors", default="sli")
    ap.add_argument("--marginals", action="store_true", help="also compute every pose's marginal covariance")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        return child(args.child, args.sensors, args.marginals)
    from cablepose.solvers.batch import solve_batch
    from cablepose.sim.simulate import save_simulation
    from cablepose.solvers.termination import paper_setting

    robot, sim = paper_log(args.samples)
    t0 = time.perf_counter()
    solve_batch(robot, sim.measurements, paper_setting("B-3sigma", robot), sensors=args.sensors)
    t_batch = time.perf_counter() - t0
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "log.parquet"
        save_simulation(robot, sim, path)
        cmd = [sys.executable, __file__, "--child", str(path), "--sensors", args.sensors]
        if args.marginals:
            cmd.append("--marginals")
        out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout
    r = json.loads(out.strip().splitlines()[-1])
    s = r["summary"]
    print(f"whole-trajectory smoother, {len(sim)} samples, sensors {args.sensors}, marginals {args.marginals}")
    print(f"  time {r['seconds']:.1f} s ({1e3 * r['seconds'] / len(sim):.3f} ms/pose), {r['iterations']} Gauss-Newton "
          f"iterations ({r['stop']}), peak RSS {r['peak_rss_mb']:.0f} MB (before: {r['rss_before_mb']:.0f} MB)")
    print(f"  graph error per iteration: {', '.join(f'{e:.6g}' for e in r['errors'])}")
    print(f"  mean position error {s['mean_pos_cm']:.3f} cm, max {s['max_pos_cm']:.3f} cm; "
          f"orientation {s['mean_ori_deg']:.3f} / {s['max_ori_deg']:.3f} deg")
    print(f"  batch DK on the same log: {t_batch:.2f} s; smoother / batch DK = {r['seconds'] / t_batch:.0f}x")


if __name__ == "__main__":
    main()
