"""The whole ``cablepose estimate`` command, now against a baseline revision, paired and interleaved.

    python experiments/bench_command.py --baseline-rev c3a2954 --modes window --samples 4000,20000 --repeats 5
    python experiments/bench_command.py --baseline-rev c3a2954 --modes dk,smooth --now-args=--no-statics

Each run is a fresh interpreter (``python -m cablepose estimate LOG --mode M --quiet --out OUT``, the
console script's path: start-up, imports, reading, solving, statuses, writing, the process's end), on a
warm numba cache (one untimed run of each package and mode first). Runs alternate now / baseline (now first in
even pairs, the baseline first in odd ones), so a change of machine load hits both. Each figure is the
speed-up of a pair (baseline seconds / now seconds: above 1 = faster now), reported as the median and
the range over ``--repeats`` pairs, for the wall time and for the child's own CPU seconds
(``os.wait4``; on a loaded machine they vary much less than the wall time, since waiting for a core
does not count). The tables of the two packages are compared on the columns they share (statuses,
poses).

The log of each size is the simulated eq. 18 log of ``--errors`` (seed 1): ``realistic`` is the one
``first_run.py`` writes, the others the ones ``bench_all.py`` writes; ``--log`` gives a file instead.
``--args`` adds options to both commands (a baseline that does not know an option fails that mode),
``--now-args`` to the working tree's only (e.g. ``--now-args=--no-statics`` against a baseline
that has no statics rows). ``--baseline-dir DIR`` runs the baseline from a folder that holds its
``cablepose`` package (e.g. an export's ``src``) instead of exporting ``--baseline-rev`` itself.
"""

from __future__ import annotations

import argparse
import os
import shlex
import statistics
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_common import child_usage, markdown_table, package_description, revision_env  # noqa: E402

CLI = [sys.executable, "-m", "cablepose"]  # the console script's path (the process ends as a user's does)


def bench_log(samples: int, errors: str) -> Path:
    """The cached simulated log of ``samples`` rows with ``errors`` (seed 1)."""
    if errors == "realistic":
        from first_run import make_log

        return make_log(samples, Path(tempfile.gettempdir()) / f"first_run_{samples}.parquet")
    from bench_all import make_log as bench_all_log

    return bench_all_log(samples, errors, 1)


def baseline_dir_env(folder: Path) -> dict:
    """Environment for a child process that imports the ``cablepose`` package in ``folder``."""
    if not (folder / "cablepose" / "__init__.py").exists():
        raise SystemExit(f"--baseline-dir {folder}: no cablepose/__init__.py there")
    env = dict(os.environ)
    env["PYTHONPATH"] = str(folder.resolve()) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


def speedups(base: list[float], now: list[float]) -> list[float]:
    """Per-pair speed-ups baseline / now (above 1: now is faster)."""
    return [b / a for a, b in zip(now, base)]


def summary(ratios: list[float]) -> tuple[str, str]:
    """(median, "min-max") of the pair speed-ups."""
    return f"{statistics.median(ratios):.3f}x", f"{min(ratios):.2f}-{max(ratios):.2f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline-rev", required=True, help="the baseline's git revision (its name in the table)")
    ap.add_argument("--baseline-dir", default=None,
                    help="a folder holding the baseline's cablepose package (e.g. an exported tree's src/); "
                         "default: export --baseline-rev")
    ap.add_argument("--modes", default="dk,batch")
    ap.add_argument("--samples", default="4000", help="comma-separated log sizes (rows)")
    ap.add_argument("--errors", default="realistic", help="the simulated log's error model (default realistic)")
    ap.add_argument("--log", default=None, help="a log file to use instead of the simulated ones")
    ap.add_argument("--args", default="", help="extra options for both commands, e.g. --args=--lag=2")
    ap.add_argument("--now-args", default="",
                    help="extra options for the working tree's command only (an option the baseline does not have, "
                         "e.g. --now-args=--no-statics against a baseline without statics rows)")
    ap.add_argument("--repeats", type=int, default=5, help="timed pairs per mode and size (default 5)")
    ap.add_argument("--out", default=None, help="markdown file for the table")
    args = ap.parse_args()
    import numpy as np
    import pandas as pd

    logs = ([(Path(args.log), None)] if args.log else
            [(bench_log(int(n), args.errors), int(n)) for n in args.samples.split(",")])
    extra = {"now": shlex.split(args.args) + shlex.split(args.now_args), "base": shlex.split(args.args)}
    tmp = Path(tempfile.mkdtemp(prefix="bench_command_"))
    envs = {"now": dict(os.environ), "base": revision_env(args.baseline_rev) if args.baseline_dir is None else
            baseline_dir_env(Path(args.baseline_dir))}
    print(package_description(), flush=True)
    if os.environ.get("PYTHONDONTWRITEBYTECODE"):
        print("note: PYTHONDONTWRITEBYTECODE is set: both packages compile their sources at every start", flush=True)
    rows = []
    warm: set[str] = set()
    for log, n in logs:
        for mode in args.modes.split(","):
            outs = {k: tmp / f"{mode}_{n}_{k}.parquet" for k in envs}
            argv = {k: [*CLI, "estimate", str(log), "--mode", mode, "--quiet", "--out", str(outs[k]), *extra[k]]
                    for k in envs}
            for k in envs if mode not in warm else ():  # warm the numba caches (once per mode), untimed
                u = child_usage(argv[k], env=envs[k])
                if u["rc"] not in (0, 5):
                    raise SystemExit(f"{mode} {k}: exit {u['rc']}: {u['stderr'].strip()[-300:]}")
            warm.add(mode)
            wall: dict[str, list[float]] = {"now": [], "base": []}
            cpu: dict[str, list[float]] = {"now": [], "base": []}
            for i in range(args.repeats):
                for k in (("now", "base") if i % 2 == 0 else ("base", "now")):
                    u = child_usage(argv[k], env=envs[k])
                    if u["rc"] not in (0, 5):
                        raise SystemExit(f"{mode} {k}: exit {u['rc']}: {u['stderr'].strip()[-300:]}")
                    wall[k].append(u["wall_s"])
                    cpu[k].append(u["cpu_s"])
            a, b = pd.read_parquet(outs["now"]), pd.read_parquet(outs["base"])
            same_status = len(a) == len(b) and bool((a["status"].astype(str) == b["status"].astype(str)).all())
            cols = ["x", "y", "z", "roll", "pitch", "yaw"]
            dpose = float(np.nanmax(np.abs(a[cols].to_numpy() - b[cols].to_numpy()))) if len(a) == len(b) else np.nan
            w, c = summary(speedups(wall["base"], wall["now"])), summary(speedups(cpu["base"], cpu["now"]))
            rows.append([mode, str(n or log.name), f"{statistics.median(wall['now']):.2f} s",
                         f"{statistics.median(wall['base']):.2f} s", *w,
                         f"{statistics.median(cpu['now']):.2f} s", f"{statistics.median(cpu['base']):.2f} s", *c,
                         "yes" if same_status else "no", f"{dpose:.1e}"])
            print(" | ".join(rows[-1]), flush=True)
    load = os.getloadavg()
    text = (f"`python {shlex.join(sys.argv)}` ({args.errors if not args.log else 'given'} log; {args.repeats} "
            f"interleaved pairs; speed-up = baseline / now, above 1 = faster now; load average at the end "
            f"{load[0]:.1f} / {load[1]:.1f} / {load[2]:.1f})\n\n"
            + markdown_table(["mode", "rows", "wall now", f"wall {args.baseline_rev}", "wall speed-up (median)",
                              "wall range", "CPU now", f"CPU {args.baseline_rev}", "CPU speed-up (median)",
                              "CPU range", "same statuses", "max pose difference"], rows) + "\n")
    print(text)
    if args.out:
        Path(args.out).write_text(text)


if __name__ == "__main__":
    main()
