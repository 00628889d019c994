"""Many logs at once: ``cablepose estimate LOG1 .. LOG8 --out-dir DIR --jobs N``.

Simulates 8 logs of the paper's 73,891 samples (different seeds), then times the same command
with ``--jobs 1`` (one after the other: the same-run baseline) and ``--jobs N`` (the process
pool of :mod:`cablepose.parallel`), as subprocesses, ``--repeat`` pairs run alternately
(sequential, pool, sequential, pool, ...) so that a change of the machine's load hits both
sides. Per run: wall time, CPU time of all its processes, CPU/wall (the cores the run actually
got) and the 1-min load average before and after; per pair the ratio pool / sequential; the
median of the pair ratios at the end.

``--profile`` adds a timeline of one pool run in this process (the CLI's own work item,
``cablepose.cli.estimate._estimate_item``, on :func:`cablepose.parallel.map_jobs`): per worker
the start-up (pool creation to its first item: process spawn, imports), each log's wall and CPU
time split into the estimate itself and the rest (reading, provenance, writing, result
pickling), the first log against the later ones (numba's cache load, lazy imports), and the
idle time at the end (uneven work).

    python experiments/bench_many_logs.py [--logs 8] [--samples 73891] [--mode dk] [--repeat 3] [--profile]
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


def timed_run(cmd) -> tuple[float, float, float, float]:
    """(wall s, CPU s of the child and its children, load before, load after)."""
    load0 = os.getloadavg()[0]
    ru0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - t
    ru1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (ru1.ru_utime - ru0.ru_utime) + (ru1.ru_stime - ru0.ru_stime)
    return wall, cpu, load0, os.getloadavg()[0]


def profile(logs, work: Path, mode: str, jobs: int) -> None:
    """A timeline of one pool run, per worker (see the module docstring)."""
    from cablepose.cli import build_parser
    from cablepose.cli.estimate import _WARM, _estimate_item, _log_size
    from cablepose.parallel import map_jobs

    out = work / "out_profile"
    args = build_parser("estimate").parse_args(["estimate", *logs, "--mode", mode, "--quiet", "--out-dir", str(out)])
    out.mkdir(exist_ok=True)
    opts = {k: v for k, v in vars(args).items() if k != "func" and not k.startswith("_")}
    opts.update(quiet=True, _pool=True)
    items = [(lp, str(out / f"{Path(lp).stem}.est.parquet"), opts, None) for lp in logs]
    warm = ("pandas", "cablepose.io.logs", "cablepose.io.provenance", _WARM[mode])
    ru0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    c0 = time.process_time()
    t0 = time.time()
    arrived = {}
    outs = map_jobs(_estimate_item, items, jobs=jobs, chunksize=1, cost=_log_size, warm=warm,
                    on_result=lambda o: arrived.__setitem__(o.index, time.time()))
    t_end = time.time()
    parent_cpu = time.process_time() - c0
    ru1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    workers_cpu = (ru1.ru_utime - ru0.ru_utime) + (ru1.ru_stime - ru0.ru_stime)
    wall = t_end - t0
    print(f"\nprofile: {len(logs)} logs, --jobs {jobs}, mode {mode}: {wall:.1f} s wall; CPU: workers {workers_cpu:.1f} s "
          f"(all of their lives), parent {parent_cpu:.2f} s; load {os.getloadavg()[0]:.2f}")
    by_pid: dict[int, list] = {}
    for o in outs:
        if not o.ok:
            print(f"  log {o.index} failed: {o.error}")
            continue
        by_pid.setdefault(o.pid, []).append(o)
    item_cpu = 0.0
    for pid, os_ in by_pid.items():
        os_.sort(key=lambda o: o.started)
        first = os_[0].started - t0
        busy = sum(o.seconds for o in os_)
        last_end = max(o.started + o.seconds for o in os_)
        print(f"  worker {pid}: start-up (spawn, imports) {first:.2f} s wall; {len(os_)} logs, busy {busy:.1f} s; "
              f"idle at the end {t_end - last_end:.2f} s")
        for o in os_:
            est = o.value["seconds"]
            item_cpu += o.cpu_seconds
            back = arrived[o.index] - (o.started + o.seconds)
            print(f"    {Path(o.value['log']).name}: {o.seconds:6.2f} s wall, {o.cpu_seconds:6.2f} s CPU "
                  f"(CPU/wall {o.cpu_seconds / max(o.seconds, 1e-9):.2f}); estimate {est:6.2f} s, read + write + "
                  f"provenance {o.seconds - est:5.2f} s; result back in the parent {1e3 * back:.0f} ms")
    rest = workers_cpu - item_cpu
    print(f"  CPU outside the items (spawn, imports, warm modules, shut-down): {rest:.2f} s over {len(by_pid)} workers")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--logs", type=int, default=8, help="number of logs (default 8)")
    ap.add_argument("--samples", type=int, default=73891, help="samples per log (default 73891)")
    ap.add_argument("--mode", default="dk", help="estimation mode (default dk)")
    ap.add_argument("--jobs", type=int, default=2, help="pool size to compare with sequential (default 2)")
    ap.add_argument("--repeat", type=int, default=3, help="pairs of runs; the median pair ratio is reported (default 3)")
    ap.add_argument("--workdir", default=None, help="folder for the logs (default: a temporary one; reused if given)")
    ap.add_argument("--profile", action="store_true", help="also print a per-worker timeline of one pool run")
    ap.add_argument("--no-compare", action="store_true", help="only the --profile timeline")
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
    if not a.no_compare:
        ratios, seq, par = [], [], []
        for r in range(a.repeat):
            pair = {}
            for jobs in (1, a.jobs):
                out = work / f"out_j{jobs}_{r}"
                wall, cpu, l0, l1 = timed_run([*exe, "estimate", *logs, "--mode", a.mode, "--quiet", "--out-dir",
                                               str(out), "--jobs", str(jobs)])
                pair[jobs] = wall
                print(f"  pair {r + 1} --jobs {jobs}: {wall:.1f} s wall, {cpu:.1f} s CPU (all processes; CPU/wall "
                      f"{cpu / wall:.2f} = cores actually obtained); 1-min load average {l0:.2f} before, {l1:.2f} after",
                      flush=True)
            seq.append(pair[1])
            par.append(pair[a.jobs])
            ratios.append(pair[a.jobs] / pair[1])
            print(f"  pair {r + 1}: ratio {ratios[-1]:.2f}", flush=True)
        print(f"sequential median {statistics.median(seq):.1f} s, --jobs {a.jobs} median {statistics.median(par):.1f} s; "
              f"pair ratios {', '.join(f'{x:.2f}' for x in ratios)}: median {statistics.median(ratios):.2f} "
              f"(target <= 0.6)")
    if a.profile:
        profile(logs, work, a.mode, a.jobs)
    return 0


if __name__ == "__main__":
    sys.exit(main())
