"""Many logs at once: ``cablepose estimate LOG1 .. LOG8 --out-dir DIR --jobs N``.

Simulates 8 logs of the paper's 73,891 samples (different seeds), then times the same command
with ``--jobs 1`` (one after the other) and ``--jobs 2`` (a process pool), as subprocesses,
median of ``--repeat`` runs, and prints the ratio with the machine's load average before and
after each run (the pool's gain depends on how many cores are actually free).

    python experiments/bench_many_logs.py [--logs 8] [--samples 73891] [--mode dk] [--repeat 1]
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--logs", type=int, default=8, help="number of logs (default 8)")
    ap.add_argument("--samples", type=int, default=73891, help="samples per log (default 73891)")
    ap.add_argument("--mode", default="dk", help="estimation mode (default dk)")
    ap.add_argument("--jobs", type=int, default=2, help="pool size to compare with sequential (default 2)")
    ap.add_argument("--repeat", type=int, default=1, help="runs per setting; the median is reported (default 1)")
    ap.add_argument("--workdir", default=None, help="folder for the logs (default: a temporary one)")
    a = ap.parse_args()
    exe = [sys.executable, "-m", "cablepose"]
    work = Path(a.workdir or tempfile.mkdtemp(prefix="cablepose_many_"))
    work.mkdir(parents=True, exist_ok=True)
    logs = []
    t0 = time.perf_counter()
    for k in range(a.logs):
        p = work / f"log{k}.parquet"
        if not p.exists():
            subprocess.run([*exe, "simulate", "--samples", str(a.samples), "--seed", str(k), "--out", str(p)],
                           check=True, stdout=subprocess.DEVNULL)
        logs.append(str(p))
    print(f"{a.logs} logs of {a.samples} samples in {work} ({time.perf_counter() - t0:.1f} s to simulate)")
    print(f"cores: {os.cpu_count()}")
    times = {}
    for jobs in (1, a.jobs):
        runs = []
        for r in range(a.repeat):
            out = work / f"out_j{jobs}_{r}"
            load0 = os.getloadavg()[0]
            ru0 = resource.getrusage(resource.RUSAGE_CHILDREN)
            t = time.perf_counter()
            subprocess.run([*exe, "estimate", *logs, "--mode", a.mode, "--quiet", "--out-dir", str(out),
                            "--jobs", str(jobs)], check=True, stdout=subprocess.DEVNULL)
            runs.append(time.perf_counter() - t)
            ru1 = resource.getrusage(resource.RUSAGE_CHILDREN)
            cpu = (ru1.ru_utime - ru0.ru_utime) + (ru1.ru_stime - ru0.ru_stime)
            print(f"  --jobs {jobs} run {r + 1}: {runs[-1]:.1f} s wall, {cpu:.1f} s CPU (all processes; "
                  f"CPU/wall {cpu / runs[-1]:.2f} = cores actually obtained); 1-min load average {load0:.2f} "
                  f"before, {os.getloadavg()[0]:.2f} after")
        times[jobs] = statistics.median(runs)
    ratio = times[a.jobs] / times[1]
    print(f"sequential {times[1]:.1f} s, --jobs {a.jobs} {times[a.jobs]:.1f} s: ratio {ratio:.2f} (target <= 0.6)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
