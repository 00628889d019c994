"""False-alarm benchmark: healthy logs of every regime and rate, every mode, through the CLI.

    python experiments/false_alarms.py --out false_alarms.md                   # 12 logs x 4 modes, 20 s each
    python experiments/false_alarms.py --rev main --out base.md                # the package at a revision
    python experiments/false_alarms.py --out fa.md --with-fault-matrix         # + the fault matrix beside it

Healthy logs (no injected fault) are simulated with ``cablepose simulate ... --errors realistic``
(Gaussian noise, encoder quantization, swivel stiction below 30 N, the IMU yaw bias drift, the
realistic file's rare spikes and AHRS dropouts) in three regimes:

- ``quasi``: the quasi-static eq. 18 path (statics poses, 1 cm/s);
- ``driven``: the same path with the winches driven point to point (``--dynamics``: cruise
  0.3 m/s, stops with residual swings);
- ``swing``: a free swing with locked winches (``--trajectory swing``: constant lengths).

at 100 Hz with the AHRS at 100 Hz and at 10 Hz, and at 1 kHz with the AHRS at 100 Hz and at
10 Hz (``--ahrs-rate``), ``--duration`` s each (default 20), and estimated by ``cablepose
estimate LOG --mode M --quiet`` in every mode (dk, batch, window, smooth; ``cablepose.cli.main``
in this process, one run after the other). Per log and mode:

- ``flagged or dropped %``: rows whose ``flags`` carry a fault token (``range:``, ``frozen:``,
  ``slip:``, ``dropped:``, ``suspect:``), the share of the rows (target <= 0.1%);
- ``worst channel %``: the channel with the most such rows and its share of the rows;
- ``tokens``: the count of each fault kind;
- ``inconsistent %``: rows refused with the flag ``inconsistent`` (readings that disagree beyond
  the gate with no single channel to blame, or the smoothers' rows whose readings disagree with
  their pose): not solved, so also a false alarm on a healthy log, reported beside the target;
- ``finding``: the rejected-channel finding of the run (a channel dropped on most rows), if any;
- ``rc``: exit code; ``s``: wall time of the estimate (a shared machine: rough).

The rare spikes of the realistic error file (0.01 Hz per swivel, 2 deg: about 0.004% of the
rows) are real faults; the table counts the rows that drop them in ``flagged or dropped`` anyway.

``--with-fault-matrix`` runs ``experiments/fault_matrix.py`` on the same package into
``<out stem>.fault_matrix.md`` and copies its fault-case table below.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import subprocess
import sys
import tempfile
import time
import traceback
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_common import is_ok, markdown_table, package_description, use_revision  # noqa: E402

MODES = ("dk", "batch", "window", "smooth")
REGIMES = {
    "quasi": ["--trajectory", "paper"],
    "driven": ["--trajectory", "paper", "--dynamics"],
    "swing": ["--trajectory", "swing"],
}
RATES = ((100.0, 100.0), (100.0, 10.0), (1000.0, 100.0), (1000.0, 10.0))  # (log rate, AHRS rate) Hz
FAULT_KINDS = ("range", "frozen", "slip", "dropped", "suspect")
TARGET_SHARE = 0.001


def _cli(argv):
    """``cablepose.cli.main(argv)`` here: (exit code, stdout, stderr, seconds)."""
    from cablepose.cli import main

    out, err = io.StringIO(), io.StringIO()
    t0 = time.perf_counter()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc = main(argv)
        except SystemExit as exc:
            rc = exc.code if isinstance(exc.code, int) else 2
        except BaseException:
            traceback.print_exc()
            rc = "traceback"
    return rc, out.getvalue(), err.getvalue(), time.perf_counter() - t0


def fault_tokens(flags) -> list[list[str]]:
    """Per row, the fault tokens (``kind:channel``) of a ``flags`` column."""
    out = []
    for f in flags:
        f = "" if f is None or (isinstance(f, float) and np.isnan(f)) else str(f)
        out.append([tok for tok in f.split(";") if tok.split(":", 1)[0] in FAULT_KINDS and ":" in tok])
    return out


def summarize(est_path, n_rows):
    from cablepose.io.logs import read_table

    frame = read_table(est_path)
    flags = frame["flags"].to_numpy() if "flags" in frame else np.full(len(frame), "", dtype=object)
    toks = fault_tokens(flags)
    hit = np.array([bool(t) for t in toks])
    by_kind: dict[str, int] = {}
    by_channel: dict[str, int] = {}
    for t in toks:
        for kind in {tok.split(":", 1)[0] for tok in t}:
            by_kind[kind] = by_kind.get(kind, 0) + 1
        for ch in {tok.split(":", 1)[1] for tok in t}:
            by_channel[ch] = by_channel.get(ch, 0) + 1
    worst = max(by_channel.items(), key=lambda kv: kv[1]) if by_channel else ("-", 0)
    inconsistent = np.array(["inconsistent" in ("" if not isinstance(f, str) else f).split(";") for f in flags])
    return {
        "inconsistent": float(inconsistent.mean()) if len(frame) else 0.0,
        "rows_out": len(frame),
        "share": float(hit.mean()) if len(frame) else 0.0,
        "worst": (worst[0], worst[1] / max(n_rows, 1)),
        "kinds": by_kind,
        "ok": int(sum(is_ok(s) for s in frame["status"].astype(str))) if "status" in frame else 0,
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True, help="markdown file to write")
    ap.add_argument("--duration", type=float, default=20.0, help="seconds per log (default 20)")
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("--errors", default="realistic")
    ap.add_argument("--modes", default=",".join(MODES))
    ap.add_argument("--regimes", default=",".join(REGIMES))
    ap.add_argument("--rates", default=",".join(f"{int(r)}/{int(a)}" for r, a in RATES),
                    help="comma-separated LOG_HZ/AHRS_HZ pairs (default 100/100,100/10,1000/100,1000/10)")
    ap.add_argument("--with-fault-matrix", action="store_true", help="also run experiments/fault_matrix.py")
    ap.add_argument("--rev", default=None, help="run the package as committed at this git revision")
    args = ap.parse_args()
    use_revision(args.rev)
    modes = [m for m in args.modes.split(",") if m]
    regimes = [r for r in args.regimes.split(",") if r]
    rates = [tuple(float(x) for x in pair.split("/")) for pair in args.rates.split(",") if pair]
    t_start = time.perf_counter()
    rows = []
    worst_share = 0.0
    with tempfile.TemporaryDirectory() as tdir:
        tdir = Path(tdir)
        for regime in regimes:
            for rate, ahrs in rates:
                tag = f"{regime}_{int(rate)}hz_ahrs{int(ahrs)}"
                log = tdir / f"{tag}.parquet"
                rc, _, err, secs = _cli(["simulate", *REGIMES[regime], "--rate", f"{rate:g}", "--duration",
                                         f"{args.duration:g}", "--ahrs-rate", f"{ahrs:g}", "--errors", args.errors,
                                         "--seed", str(args.seed), "--out", str(log), "--quiet"])
                if rc != 0:
                    rows.append([tag, "-", "simulate failed", f"rc {rc}: {err.strip().splitlines()[-1:]}", "", "", "",
                                 "", "", f"{secs:.1f}"])
                    continue
                import pandas as pd

                n_rows = len(pd.read_parquet(log, columns=["t"]))
                for mode in modes:
                    est = tdir / f"{tag}.{mode}.parquet"
                    rc, _, err, secs = _cli(["estimate", str(log), "--mode", mode, "--out", str(est), "--quiet"])
                    warn = " ".join(line.split(": ", 2)[-1] for line in err.strip().splitlines() if "finding" in line)
                    if not est.exists():
                        rows.append([tag, mode, n_rows, f"failed (rc {rc})", "", "", "", err.strip()[-160:], "",
                                     f"{secs:.1f}"])
                        worst_share = 1.0
                        continue
                    s = summarize(est, n_rows)
                    worst_share = max(worst_share, s["share"])
                    kinds = ", ".join(f"{k} {v}" for k, v in sorted(s["kinds"].items())) or "-"
                    mark = "**" if s["share"] > TARGET_SHARE else ""
                    rows.append([tag, mode, f"{n_rows} / {s['rows_out']} ({s['ok']} ok)", f"{mark}{100 * s['share']:.3f}{mark}",
                                 f"{s['worst'][0]} {100 * s['worst'][1]:.3f}", kinds, f"{100 * s['inconsistent']:.3f}",
                                 warn or "-", str(rc),
                                 f"{secs:.1f}"])
                    print(" | ".join(str(x) for x in rows[-1]), flush=True)
    total = time.perf_counter() - t_start
    lines = [f"# False alarms on healthy logs ({time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())})", "",
             package_description(), "",
             f"Healthy logs, `--errors {args.errors}`, seed {args.seed}, {args.duration:g} s each; every mode with its "
             f"defaults. Total {total:.0f} s (shared machine).", "",
             "Command: `python " + " ".join(sys.argv) + "`", "",
             f"Largest share of rows flagged or dropped: **{100 * worst_share:.3f}%** (target <= "
             f"{100 * TARGET_SHARE:.1f}%).", "",
             markdown_table(["log", "mode", "rows in / out", "flagged or dropped %", "worst channel %", "tokens",
                             "inconsistent %", "finding", "rc", "s"], rows), ""]
    if args.with_fault_matrix:
        fm = Path(args.out).with_suffix(".fault_matrix.md")
        cmd = [sys.executable, str(Path(__file__).resolve().parent / "fault_matrix.py"), "--out", str(fm)]
        if args.rev:
            cmd += ["--rev", args.rev]
        subprocess.run(cmd, check=False)
        if fm.exists():
            text = fm.read_text()
            part = text[text.index("## Fault cases"):] if "## Fault cases" in text else text
            lines += ["## The fault matrix, same package", "", f"From `{fm.name}`.", "", part]
    Path(args.out).write_text("\n".join(lines))
    print(f"wrote {args.out}; largest flagged-or-dropped share {100 * worst_share:.3f}%")


if __name__ == "__main__":
    main()
