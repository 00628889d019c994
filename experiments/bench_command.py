"""The whole ``cablepose estimate`` command, now against a baseline revision, interleaved.

    python experiments/bench_command.py --baseline-rev 71328b8 --modes dk,batch --samples 4000 --repeats 5

Each run is a fresh interpreter (``python -m cablepose estimate LOG --mode M --quiet --out OUT``, the
console script's path: start-up, imports, reading, solving, statuses, writing, the process's end), on a warm numba cache (one untimed run of each
package first). Runs alternate now / baseline, so a change of machine load hits both; the
figure is the median of ``--repeats`` pairs and the median of the per-pair ratios. The tables
of the two packages are compared on the columns they share (statuses, flags, poses).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_common import markdown_table, package_description, revision_env, run_child  # noqa: E402
from first_run import make_log  # noqa: E402

CLI = [sys.executable, "-m", "cablepose"]  # the console script's path (the process ends as a user's does)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline-rev", required=True)
    ap.add_argument("--modes", default="dk,batch")
    ap.add_argument("--samples", type=int, default=4000)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    import numpy as np
    import pandas as pd

    log = make_log(args.samples, Path(tempfile.gettempdir()) / f"first_run_{args.samples}.parquet")
    tmp = Path(tempfile.mkdtemp(prefix="bench_command_"))
    envs = {"now": dict(os.environ), "base": revision_env(args.baseline_rev)}
    print(package_description(), flush=True)
    rows = []
    for mode in args.modes.split(","):
        outs = {k: tmp / f"{mode}_{k}.parquet" for k in envs}
        argv = {k: [*CLI, "estimate", str(log), "--mode", mode, "--quiet", "--out", str(outs[k])] for k in envs}
        for k in envs:  # warm the numba caches, untimed
            rc = run_child(argv[k], env=envs[k])[0]
            if rc not in (0, 5):
                raise SystemExit(f"{mode} {k}: exit {rc}")
        sec: dict[str, list[float]] = {"now": [], "base": []}
        for i in range(args.repeats):
            for k in (("now", "base") if i % 2 == 0 else ("base", "now")):
                sec[k].append(run_child(argv[k], env=envs[k])[3])
        ratios = [a / b for a, b in zip(sec["now"], sec["base"])]
        a, b = pd.read_parquet(outs["now"]), pd.read_parquet(outs["base"])
        same_status = bool((a["status"].astype(str) == b["status"].astype(str)).all())
        cols = ["x", "y", "z", "roll", "pitch", "yaw"]
        dpose = float(np.nanmax(np.abs(a[cols].to_numpy() - b[cols].to_numpy()))) if len(a) == len(b) else np.nan
        rows.append([mode, f"{statistics.median(sec['now']):.2f} s", f"{statistics.median(sec['base']):.2f} s",
                     f"{statistics.median(ratios):.3f}", ", ".join(f"{r:.2f}" for r in ratios),
                     "yes" if same_status else "no", f"{dpose:.1e}"])
        print(" | ".join(rows[-1]), flush=True)
    text = (f"`{' '.join(sys.argv)}` ({args.samples} rows, realistic errors)\n\n"
            + markdown_table(["mode", "now", args.baseline_rev, "median ratio", "pair ratios", "same statuses",
                              "max pose difference"], rows) + "\n")
    print(text)
    if args.out:
        Path(args.out).write_text(text)


if __name__ == "__main__":
    main()
