"""Where the default per-sample DK (``--mode dk``) spends its time, now and at a baseline revision.

    python experiments/profile_dk.py LOG [LOG ...] [--baseline-dir BASE] [--top 30] [--no-listing]

For each log and each package (the working tree; with ``--baseline-dir`` also the package in that
folder, e.g. an export's ``src``) a fresh interpreter runs ``cablepose.estimate_result(LOG, mode="dk")``
once untimed (numba compile, caches), once timed without a profiler, and once under cProfile, and prints
the seconds, the CPU seconds of the stages (the solver's trajectory loop, its statics motion fits and
fault detectors, honest std, the pipeline's final statuses) and the functions with the most time
(cumulative and own). cProfile counts CPU seconds (``time.process_time``), so a loaded machine's waits
do not count; its overhead grows with the number of Python calls: compare the two packages' figures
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

log, top, sort = sys.argv[1], int(sys.argv[2]), sys.argv[3]
stages = {}

def spy(mod, name, label):
    orig = getattr(mod, name)
    def wrapped(*a, **k):
        c = time.process_time()
        try:
            return orig(*a, **k)
        finally:
            stages[label] = stages.get(label, 0.0) + time.process_time() - c
    setattr(mod, name, wrapped)

import cablepose.pipeline as pl
spy(pl, "_solve", "solve (dk loop, honest std, table)")
spy(pl, "_honest", "honest std")
spy(pl, "finalize", "final statuses")
try:
    import cablepose.solvers.dk as dk
    spy(dk, "statics_motion_sigmas", "statics motion fits")
    spy(dk, "detect_channel_faults", "fault detectors")
except Exception:
    pass
estimate_result(log, mode="dk")  # compile, warm caches
stages.clear()
tic, cpu = time.perf_counter(), time.process_time()
estimate_result(log, mode="dk")
plain, plain_cpu = time.perf_counter() - tic, time.process_time() - cpu
plain_stages = dict(stages)
pr = cProfile.Profile(time.process_time)
pr.enable()
estimate_result(log, mode="dk")
pr.disable()
out = {"plain_s": plain, "plain_cpu_s": plain_cpu, "stages": plain_stages}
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
    ap.add_argument("--top", type=int, default=30)
    ap.add_argument("--sort", default="tottime", help="pstats key of the second listing (default tottime)")
    ap.add_argument("--no-listing", action="store_true", help="only the seconds and the stage timers")
    args = ap.parse_args()
    envs = baseline_envs(args.baseline_dir)
    for log in args.logs:
        for name, env in envs.items():
            r = profile_child(CHILD, log, env, args.top, args.sort)
            st = ", ".join(f"{k} {v:.3f} s" for k, v in r["stages"].items())
            print(f"## {Path(log).name} {name}: {r['plain_s']:.3f} s unprofiled (CPU {r['plain_cpu_s']:.3f} s); "
                  f"stages (CPU): {st}", flush=True)
            if not args.no_listing:
                print(r["cumulative"])
                print(r[args.sort], flush=True)
    print(f"load average at the end: {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
