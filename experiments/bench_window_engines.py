"""The sliding window's solve time: this tree's compiled (chain) and gtsam engines beside a baseline
revision's compiled engine, in the same run.

    python experiments/bench_window_engines.py --baseline-rev main --samples 6000 --repeats 3

Each figure: a fresh child process reads the bench_all log (the simulated eq. 18 log, Table 3
Gaussian errors, seed 1; ``--log`` another), warms up (imports, the compiled kernels' cache, a
300-row window), then times ``run_window`` on the first ``--samples`` rows with the pipeline's
defaults (1 s lag, marginals, screening, q from the data). The runs of the three variants are
interleaved (a, b, c, a, b, c, ...) so that the machine's load hits them alike; the median of
``--repeats`` is reported, with the ratios to the baseline. The gtsam engine is timed on
``--gtsam-samples`` rows (it is a reference, not an accelerator) and reported per sample.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_common import revision_env, run_child  # noqa: E402


def child(log: str, samples: int, engine: str, out: str) -> None:
    import time

    from cablepose.io.logs import read_log
    from cablepose.models.robot import load_robot
    from cablepose.smoothing.window import run_window

    robot = load_robot()
    lg = read_log(log, robot)
    kw = {} if engine == "chain" else {"engine": engine}
    run_window(robot, lg.t[:300], lg.measurements[:300], 1.0, **kw)  # warm-up
    t0 = time.process_time()
    res = run_window(robot, lg.t[:samples], lg.measurements[:samples], 1.0, **kw)
    cpu = time.process_time() - t0
    Path(out).write_text(json.dumps({"cpu_s": cpu, "samples": samples, "engine": res.engine,
                                     "ok": float(np.mean(res.ok))}))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--baseline-rev", default="main", help="git revision of the baseline package ('none': skip)")
    ap.add_argument("--log", default=None, help="log to replay (default: bench_all's 20,000-sample log)")
    ap.add_argument("--samples", type=int, default=6000)
    ap.add_argument("--gtsam-samples", type=int, default=1000, help="rows for the gtsam engine (0: skip it)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--child", nargs=4, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        return child(args.child[0], int(args.child[1]), args.child[2], args.child[3])
    log = args.log
    if log is None:
        from bench_all import make_log

        log = str(make_log(20000, "table3_gaussian", 1))
    variants = [("this tree, compiled", dict(os.environ), "chain", args.samples)]
    if args.baseline_rev != "none":
        variants.insert(0, (f"baseline {args.baseline_rev}, compiled", revision_env(args.baseline_rev), "chain",
                            args.samples))
    if args.gtsam_samples:
        variants.append(("this tree, gtsam", dict(os.environ), "gtsam", args.gtsam_samples))
    times: dict = {v[0]: [] for v in variants}
    with tempfile.TemporaryDirectory() as d:
        for r in range(args.repeats):
            for name, env, engine, n in variants:
                out = Path(d) / "r.json"
                code, _o, err, _s, _rss = run_child([sys.executable, __file__, "--child", log, str(n), engine, str(out)],
                                                    env=env)
                if code != 0:
                    raise SystemExit(f"{name}: exit {code}\n{err[-2000:]}")
                res = json.loads(out.read_text())
                times[name].append(res["cpu_s"] / res["samples"])
                print(f"  repeat {r + 1} {name}: {1e6 * times[name][-1]:.0f} us/sample ({res['engine']}, "
                      f"{100 * res['ok']:.1f}% solved)", flush=True)
    base = np.median(times[variants[0][0]])
    print(f"\nwindow solve CPU time per sample, median of {args.repeats} (interleaved; the machine's load at the time "
          f"applies to all):")
    for name, *_ in variants:
        med = np.median(times[name])
        print(f"  {name}: {1e6 * med:.0f} us/sample, {med / base:.2f}x the {variants[0][0]}")


if __name__ == "__main__":
    main()
