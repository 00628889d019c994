"""Where the default whole-trajectory smoother spends its time, now and at a baseline revision.

    python experiments/profile_smoother.py LOG [LOG ...] --baseline-dir BASE [--baseline-dir BASE2] [--top 25]

For each log and each package (the working tree; with ``--baseline-dir`` also the package in that
folder, e.g. an export's ``src``; named base, base2, ... in the order given) a fresh interpreter runs ``cablepose.estimate_result(LOG,
mode="smooth")`` once untimed (numba compile, caches) and then once under cProfile, and prints the
run's seconds, the smoother's own stage timers (``SmoothResult.timings``: initial (batch DK,
faults, q), solve, marginals, total) and the functions with the most time (cumulative and own).
cProfile counts CPU seconds (``time.process_time``, every thread), so a loaded machine's waits do not
count; its overhead grows with the number of Python calls: compare the two packages' figures
beside each other, not with a run of ``bench_command.py``.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_common import baseline_envs, profile_child  # noqa: E402

CHILD = r"""
import cProfile, io, json, pstats, sys, time
import cablepose
from cablepose.api import estimate_result
from cablepose.smoothing import smoother as _sm

log, top, sort = sys.argv[1], int(sys.argv[2]), sys.argv[3]
seen = {}
_orig = _sm.smooth_trajectory

def _spy(*a, **k):
    res = _orig(*a, **k)
    seen["timings"] = dict(res.timings)
    seen["iterations"] = int(res.iterations[0]) if len(res.iterations) else 0
    seen["stop"] = res.stop_reason
    return res

_sm.smooth_trajectory = _spy
estimate_result(log, mode="smooth")  # compile, warm caches
tic, cpu = time.perf_counter(), time.process_time()
estimate_result(log, mode="smooth")
plain, plain_cpu = time.perf_counter() - tic, time.process_time() - cpu
pr = cProfile.Profile(time.process_time)  # CPU seconds: a loaded machine's waits do not count
pr.enable()
estimate_result(log, mode="smooth")
pr.disable()
out = {"plain_s": plain, "plain_cpu_s": plain_cpu, **seen}
for key in ("cumulative", sort):
    s = io.StringIO()
    pstats.Stats(pr, stream=s).sort_stats(key).print_stats(top)
    out[key] = s.getvalue()
print("JSON" + json.dumps(out))
"""



def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("logs", nargs="+")
    ap.add_argument("--baseline-dir", action="append", default=[],
                    help="a folder holding a baseline's cablepose package (repeat for more than one)")
    ap.add_argument("--top", type=int, default=25)
    ap.add_argument("--sort", default="tottime", help="pstats key of the second listing (default tottime)")
    ap.add_argument("--no-listing", action="store_true", help="only the seconds and the stage timers")
    args = ap.parse_args()
    envs = baseline_envs(args.baseline_dir)
    for log in args.logs:
        for name, env in envs.items():
            r = profile_child(CHILD, log, env, args.top, args.sort)
            tm = ", ".join(f"{k} {v:.3f}" for k, v in r.get("timings", {}).items())
            print(f"## {Path(log).name} {name}: {r['plain_s']:.3f} s unprofiled (CPU {r['plain_cpu_s']:.3f} s); smoother {tm}; "
                  f"{r.get('iterations')} iterations; {r.get('stop')}", flush=True)
            if not args.no_listing:
                print(r["cumulative"])
                print(r[args.sort], flush=True)
    print(f"load average at the end: {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
