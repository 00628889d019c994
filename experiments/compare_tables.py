"""The estimate tables of the working tree and a reference revision, column by column.

    python experiments/compare_tables.py LOG [LOG ...] --reference-rev main [--modes dk,batch,window] [--args=...]

For each log and mode both packages run ``python -m cablepose estimate LOG --mode M --quiet --out OUT``
(fresh interpreters, as a user runs them; ``--reference-rev`` is exported with
``bench_common.export_revision``, ``--reference-dir`` takes a folder holding a ``cablepose``
package instead) and every column of the two tables is compared: the largest absolute difference
of each float column (NaN in the same rows), equality of the others (status, solved, flags,
messages, mode). The poses must agree to ``--pose-tol`` (default 1e-12), the other float columns
to ``--tol`` (relative, default 1e-9), the others exactly; the script prints one line per
log and mode and exits 1 when a table differs. A speed change of a solver that must not change its
answers (issue 19's dk speed) is checked with it.
"""

from __future__ import annotations

import argparse
import os
import shlex
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_common import child_usage, package_description, revision_env  # noqa: E402
from bench_command import baseline_dir_env  # noqa: E402

POSE = ["x", "y", "z", "roll", "pitch", "yaw"]


def compare(a, b, pose_tol: float, tol: float) -> tuple[bool, str]:
    """(equal, what differs) of two estimate tables."""
    import numpy as np

    if len(a) != len(b):
        return False, f"rows {len(a)} != {len(b)}"
    if list(a.columns) != list(b.columns):
        return False, f"columns differ: {sorted(set(a.columns) ^ set(b.columns))}"
    worst_pose, notes = 0.0, []
    for c in a.columns:
        x, y = a[c].to_numpy(), b[c].to_numpy()
        if x.dtype.kind == "f" and y.dtype.kind == "f":
            if not (np.isnan(x) == np.isnan(y)).all():
                notes.append(f"{c}: NaN in {int((np.isnan(x) != np.isnan(y)).sum())} other rows")
                continue
            fin = np.isfinite(x) & np.isfinite(y)
            d = np.abs(x[fin] - y[fin])
            if c in POSE:
                worst_pose = max(worst_pose, float(d.max(initial=0.0)))
                if d.max(initial=0.0) > pose_tol:
                    notes.append(f"{c}: {d.max():.2e}")
            elif (d > tol * np.maximum(1.0, np.abs(y[fin]))).any():
                notes.append(f"{c}: {d.max():.2e}")
            if not (x[~fin] == y[~fin]).all() and not (np.isnan(x[~fin]) & np.isnan(y[~fin])).all():
                notes.append(f"{c}: infinities differ")
        else:
            neq = int((a[c].astype(str).to_numpy() != b[c].astype(str).to_numpy()).sum())
            if neq:
                notes.append(f"{c}: {neq} rows differ")
    return not notes, f"max pose difference {worst_pose:.1e}" + ("; " + "; ".join(notes) if notes else "")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("logs", nargs="+")
    ap.add_argument("--reference-rev", default="main", help="the reference's git revision (default main)")
    ap.add_argument("--reference-dir", default=None, help="a folder holding the reference's cablepose package")
    ap.add_argument("--modes", default="dk")
    ap.add_argument("--args", default="", help="extra options for both commands, e.g. --args=--sensors=sl")
    ap.add_argument("--pose-tol", type=float, default=1e-12)
    ap.add_argument("--tol", type=float, default=1e-9)
    args = ap.parse_args()
    import pandas as pd

    envs = {"now": dict(os.environ), "ref": revision_env(args.reference_rev) if args.reference_dir is None
            else baseline_dir_env(Path(args.reference_dir))}
    print(package_description(), f"against {args.reference_dir or args.reference_rev}", flush=True)
    tmp = Path(tempfile.mkdtemp(prefix="compare_tables_"))
    bad = 0
    for log in args.logs:
        for mode in args.modes.split(","):
            frames, cpu = {}, {}
            for k, env in envs.items():
                out = tmp / f"{Path(log).stem}_{mode}_{k}.parquet"
                u = child_usage([sys.executable, "-m", "cablepose", "estimate", log, "--mode", mode, "--quiet",
                                 "--out", str(out), *shlex.split(args.args)], env=env)
                if u["rc"] not in (0, 3, 5):
                    raise SystemExit(f"{log} {mode} {k}: exit {u['rc']}: {u['stderr'].strip()[-400:]}")
                frames[k], cpu[k] = pd.read_parquet(out), u["cpu_s"]
            same, what = compare(frames["now"], frames["ref"], args.pose_tol, args.tol)
            bad += not same
            print(f"{Path(log).name} {mode} {args.args}: {'identical' if same else 'DIFFERENT'} ({len(frames['now'])} "
                  f"rows; {what}; CPU now {cpu['now']:.2f} s, reference {cpu['ref']:.2f} s, first runs included)",
                  flush=True)
    sys.exit(1 if bad else 0)


if __name__ == "__main__":
    main()
