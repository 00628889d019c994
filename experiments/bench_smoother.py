"""Whole-trajectory smoother: wall time, peak memory and accuracy, beside a same-run baseline.

    python experiments/bench_smoother.py                       # 73,891 samples, sli, Table 3 errors
    python experiments/bench_smoother.py --samples 365000      # the full eq. 18 path at 100 Hz
    python experiments/bench_smoother.py --baseline-rev affbdeb --runs wnoa,random_walk,baseline
    python experiments/bench_smoother.py --runs wnoa,baseline --baseline-rev 3c70ef9 --repeat 3   # medians

Every run is a fresh child process that reads the log from a file, so its peak resident memory
(``os.wait4`` on that child) is its own. Runs:

- ``wnoa``: this package's default smoother (WNOA prior, q by maximum likelihood), marginals on;
- ``random_walk``: this package's smoother with the random-walk prior, marginals on;
- ``wnoa_gtsam``: the default smoother with ``implementation="gtsam"`` (the same factors as
  ``JacobianFactor``s eliminated by GTSAM instead of the compiled chain solver): the same-run
  baseline of the chain solver;
- ``baseline``: ``smooth_trajectory`` of the package at ``--baseline-rev`` (default affbdeb, main
  before the callback-free rebuild: random walk, CustomFactors, ``gtsam.Marginals``), marginals on.
  On logs longer than about 85,000 samples it overflows the stack inside ``gtsam.Marginals``
  (reported as the signal it died of).

Prints time (and the split initial / solve / marginals for this package), peak RSS, Gauss-Newton
iterations and stop reason, the chosen q, and mean/max position and orientation errors. With
``--repeat N`` the runs are interleaved N times (run 1 of every kind, then run 2, ...: load on a
shared machine hits all kinds alike) and the median time and the largest peak RSS are reported,
with their ratios to the baseline's.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402

from bench_common import package_description, revision_env, run_child  # noqa: E402
from common import PAPER_N, paper_log  # noqa: E402


def child(log_path: str, sensors: str, run: str) -> None:
    import numpy as np

    from cablepose.io.estimates import error_summary
    from cablepose.io.logs import read_log
    from cablepose.models.robot import load_robot
    from cablepose.smoothing.smoother import smooth_trajectory

    robot = load_robot()
    log = read_log(log_path, robot)
    kw = {}
    if run == "wnoa_gtsam":
        kw["implementation"] = "gtsam"
    if run == "random_walk":
        from cablepose.smoothing.motion import MotionPrior

        kw["prior"] = MotionPrior(model="random_walk")
    t0 = time.perf_counter()
    res = smooth_trajectory(robot, log.t, log.measurements, sensors=sensors, marginals=True, **kw)
    elapsed = time.perf_counter() - t0
    prior = getattr(res, "prior", None)
    q = None if prior is None or getattr(prior, "model", "") != "wnoa" else [float(x) for x in prior.q]
    std_ok = bool(np.isfinite(res.covariance).all())
    status = {}
    for s in res.status:
        status[str(getattr(s, "value", s))] = status.get(str(getattr(s, "value", s)), 0) + 1
    print(json.dumps({"seconds": elapsed, "timings": getattr(res, "timings", {}), "stop": res.stop_reason,
                      "iterations": int(res.iterations[0]), "q": q, "covariances_finite": std_ok, "status": status,
                      "summary": error_summary(res.xyz_rpy, log.ground_truth)}))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--samples", type=int, default=PAPER_N)
    ap.add_argument("--rate", type=float, default=None,
                    help="sampling rate in Hz (first SAMPLES of the path); default: the whole path in SAMPLES")
    ap.add_argument("--sensors", default="sli")
    ap.add_argument("--errors", default="table3_gaussian")
    ap.add_argument("--runs", default="wnoa,random_walk,baseline", help="comma-separated: wnoa, random_walk, wnoa_gtsam, baseline")
    ap.add_argument("--baseline-rev", default="affbdeb")
    ap.add_argument("--timeout", type=float, default=1800.0, help="seconds per run")
    ap.add_argument("--repeat", type=int, default=1, help="interleaved repetitions; medians are reported")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--run", default="wnoa", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        return child(args.child, args.sensors, args.run)
    from cablepose.sim.simulate import save_simulation

    print(package_description())
    robot, sim = paper_log(args.samples, errors=args.errors, rate_hz=args.rate)
    results = {}
    times = {}
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "log.parquet"
        save_simulation(robot, sim, path)
        for _ in range(max(1, args.repeat)):
            for run in args.runs.split(","):
                env = revision_env(args.baseline_rev) if run == "baseline" else None
                cmd = [sys.executable, __file__, "--child", str(path), "--sensors", args.sensors,
                       "--run", "wnoa" if run == "baseline" else run]
                code, out, err, wall, rss = run_child(cmd, env=env, timeout=args.timeout)
                if code != 0:
                    tail = err.strip().splitlines()[-1:] if err.strip() else []
                    results[run] = {"failed": f"exit {code}" + (" (SIGSEGV)" if code == -11 else "") +
                                    (f": {tail[0]}" if tail else ""), "wall": wall, "rss": rss}
                    continue
                r = json.loads(out.strip().splitlines()[-1])
                r.update(wall=wall, rss=rss)
                t = times.setdefault(run, {"seconds": [], "rss": []})
                t["seconds"].append(r["seconds"])
                t["rss"].append(rss)
                results[run] = r
    for run, t in times.items():  # medians over the repetitions (the last run's other figures)
        if "failed" not in results[run]:
            results[run]["seconds"] = float(np.median(t["seconds"]))
            results[run]["rss"] = float(max(t["rss"]))
    label = {"wnoa": "WNOA (default), marginals", "random_walk": "random walk, marginals",
             "wnoa_gtsam": "WNOA, implementation='gtsam' (GTSAM elimination), marginals",
             "baseline": f"baseline {args.baseline_rev} (random walk, CustomFactors, gtsam.Marginals)"}
    print(f"\nwhole-trajectory smoother, {len(sim)} samples, sensors {args.sensors}, {args.errors} errors"
          + (f"; median of {args.repeat} interleaved runs (largest peak RSS)" if args.repeat > 1 else ""))
    for run, r in results.items():
        print(f"- {label.get(run, run)}:")
        if "failed" in r:
            print(f"    FAILED {r['failed']} after {r['wall']:.1f} s (peak RSS {r['rss']:.0f} MB)")
            continue
        tm = r.get("timings") or {}
        split = (f" (initial {tm['initial']:.1f} + solve {tm['solve']:.1f} + marginals {tm.get('marginals', 0):.1f})"
                 if "solve" in tm else "")
        s = r["summary"]
        runs = times.get(run, {}).get("seconds", [])
        each = f" (runs: {', '.join(f'{x:.1f}' for x in runs)} s)" if len(runs) > 1 else ""
        print(f"    time {r['seconds']:.1f} s{each}{split}; peak RSS {r['rss']:.0f} MB; {r['iterations']} iterations "
              f"({r['stop']})")
        if r.get("q"):
            q = r["q"]
            print(f"    q_rot {sum(q[:3]) / 3:.3g} rad^2/s^3, q_trans {sum(q[3:]) / 3:.3g} m^2/s^3")
        print(f"    position error mean {s['mean_pos_cm']:.4f} cm, max {s['max_pos_cm']:.3f} cm; orientation mean "
              f"{s['mean_ori_deg']:.4f} deg, max {s['max_ori_deg']:.3f} deg; statuses {r['status']}; "
              f"covariances finite: {r['covariances_finite']}")
        if "marginals" in tm and tm["solve"] > 0:
            print(f"    marginals / solve = {tm['marginals'] / tm['solve']:.2f}")
    if "baseline" in results and "failed" not in results["baseline"]:
        base = results["baseline"]["seconds"]
        for run in ("wnoa", "random_walk"):
            if run in results and "failed" not in results[run]:
                print(f"{run}: {results[run]['seconds'] / base:.2f}x the baseline's time, "
                      f"{results[run]['rss'] / results['baseline']['rss']:.2f}x its peak RSS")
    if "wnoa_gtsam" in results and "wnoa" in results and "failed" not in results["wnoa_gtsam"] \
            and "failed" not in results["wnoa"]:
        g, c = results["wnoa_gtsam"], results["wnoa"]
        print(f"chain solver vs GTSAM elimination (same prior and data): time {c['seconds'] / g['seconds']:.2f}x, "
              f"peak RSS {c['rss'] / g['rss']:.2f}x")


if __name__ == "__main__":
    main()
