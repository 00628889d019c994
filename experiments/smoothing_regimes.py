"""Smoothing on three motion regimes x sensor sets x modes, all with default options.

    python experiments/smoothing_regimes.py --out regimes.md                 # 60 s per regime at 100 Hz
    python experiments/smoothing_regimes.py --rev affbdeb --out base.md      # the package at a git revision

Regimes: ``quasi_static`` (the eq. 18 path of ``cablepose.sim.simulate``, 1 cm/s), ``driven`` (the
eq. 18 path driven through the winches with accelerations and stops, residual swings) and
``swing`` (winches locked, free swing), the last two from
``cablepose.sim.dynamics.simulate_regime(robot, regime, ...)`` when that module provides it (they
are skipped, and the table says so, otherwise). Each log has ``realistic`` errors and is estimated
by ``cablepose estimate LOG --mode M --sensors S --quiet`` with no other option (in a worker
process, one run at a time). Per run: mean and max position (cm) and orientation (deg) errors over
the rows with a pose, the ratio of each mode's mean errors to per-sample DK's on the same log, the
motion-prior noise level the smoother chose (when it prints or records one), rows with a solution
status more than 5 cm / 5 deg off, and the estimation time (the CLI's own figure; taken on a shared
2-core machine, so read it as rough).

Targets (issue 8): smooth <= 0.5x DK's mean errors on quasi_static and <= 0.7x on driven and
swing; window <= 0.8x on all three; neither ever worse than DK; window <= 1 ms per sample.
"""

from __future__ import annotations

import argparse
import inspect
import json
import re
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from multiprocessing import get_context
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_common import is_ok, markdown_table, package_description, simulate_truth, use_revision  # noqa: E402
from fault_matrix import _cli, _errors, fmt  # noqa: E402

MODES = ("dk", "batch", "window", "smooth")
REGIMES = ("quasi_static", "driven", "swing")


def quasi_static(robot, duration_s, rate_hz, errors, seed, paths="paper", legacy_truth=False):
    from cablepose.sim.simulate import simulate
    from cablepose.sim.trajectories import Trajectory, paper_trajectory, workspace_raster

    full = (paper_trajectory(rate_hz=rate_hz) if paths == "paper" else
            workspace_raster(robot, rate_hz=rate_hz, speed_mps=0.01, duration_s=duration_s))
    n = int(round(duration_s * rate_hz))
    return simulate_truth(simulate, robot, Trajectory(full.t[:n], full.controlled[:n], full.description), errors,
                          seed=seed, legacy_truth=legacy_truth)


def dynamic(robot, regime, duration_s, rate_hz, errors, seed, paths="paper"):
    """``cablepose.sim.dynamics.simulate_regime`` with the keyword arguments it accepts, or None."""
    try:
        from cablepose.sim import dynamics
    except ImportError:
        return None, "cablepose.sim.dynamics not available"
    fn = getattr(dynamics, "simulate_regime", None)
    if fn is None:
        return None, "cablepose.sim.dynamics.simulate_regime not available"
    params = inspect.signature(fn).parameters
    wanted = {"duration_s": duration_s, "rate_hz": rate_hz, "errors": errors, "seed": seed}
    if paths != "paper":
        wanted["paths"] = paths
    kwargs = {k: v for k, v in wanted.items() if k in params}
    return fn(robot, regime, **kwargs), ""


def chosen_q(stdout, path):
    """The motion-prior noise level a smoother printed or recorded, as text ('' when none)."""
    found = []
    for line in stdout.splitlines():
        m = re.search(r"q_rot\s*[=]?\s*([0-9.eE+-]+)[^,;]*,\s*q_trans\s*[=]?\s*([0-9.eE+-]+)", line)
        if m:
            found.append(f"q_rot {float(m.group(1)):.3g}, q_trans {float(m.group(2)):.3g}")
        elif re.search(r"\bpsd\b|\bq\b", line, re.I):
            found.append(line.strip())
    if found:
        return "; ".join(dict.fromkeys(found))[:160]
    try:
        import pyarrow.parquet as pq

        md = pq.read_schema(path).metadata or {}
        doc = json.loads(md.get(b"cablepose", b"{}"))

        def walk(d, pre=""):
            if isinstance(d, dict):
                for k, v in d.items():
                    if re.search(r"psd|^q(_|$)", str(k), re.I) and not isinstance(v, dict):
                        found.append(f"{pre}{k}={v}")
                    walk(v, f"{pre}{k}.")

        walk(doc)
    except Exception:
        pass
    return "; ".join(dict.fromkeys(found))[:160]


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True, help="markdown file to write the table to")
    ap.add_argument("--duration", type=float, default=60.0, help="seconds of motion per regime (default 60)")
    ap.add_argument("--rate", type=float, default=100.0, help="sample rate, Hz (default 100)")
    ap.add_argument("--errors", default="realistic")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--sensors", default="sli,li,sl")
    ap.add_argument("--modes", default=",".join(MODES))
    ap.add_argument("--regimes", default=",".join(REGIMES))
    ap.add_argument("--rev", default=None, help="run the package as committed at this git revision")
    ap.add_argument("--legacy-truth", action="store_true",
                    help="quasi-static: the commanded equilibrium as the truth, pushing cables and all (the simulator "
                         "before slack cables), to compare a revision from before it on the same logs")
    ap.add_argument("--robot", default=None, help="robot TOML file (default the prototype); another robot runs "
                    "the regimes' paths scaled into its workspace (simulate_regime(..., paths='workspace'))")
    args = ap.parse_args()
    use_revision(args.rev)

    from cablepose.io.logs import log_frame, write_log
    from cablepose.models.robot import load_robot
    from cablepose.sim.errors import load_errors

    t_start = time.perf_counter()
    robot = load_robot(args.robot)
    paths = "paper" if args.robot is None else "workspace"
    errors = load_errors(robot, args.errors)
    tmp = tempfile.TemporaryDirectory()
    tdir = Path(tmp.name)
    ctx = get_context("spawn")
    pool = ProcessPoolExecutor(max_workers=1, mp_context=ctx)
    print(package_description(), flush=True)

    rows, notes = [], []
    for regime in args.regimes.split(","):
        if regime == "quasi_static":
            sim, why = quasi_static(robot, args.duration, args.rate, errors, args.seed, paths,
                                     legacy_truth=args.legacy_truth), ""
        else:
            sim, why = dynamic(robot, regime, args.duration, args.rate, errors, args.seed, paths)
        if sim is None:
            notes.append(f"- {regime}: not run ({why})")
            print(f"{regime}: skipped ({why})", flush=True)
            continue
        t, truth = np.asarray(sim.t), np.asarray(sim.truth)
        speed = np.linalg.norm(np.diff(truth[:, :3], axis=0), axis=1) / np.diff(t)
        path = tdir / f"{regime}.parquet"
        write_log(path, log_frame(robot, t, sim.measurements, getattr(sim, "tensions_n", None), truth),
                  {"regime": regime, "seed": args.seed, "errors_file": args.errors})
        notes.append(f"- {regime}: {t.size} samples over {t[-1] - t[0]:.1f} s, mean speed {100 * speed.mean():.1f} cm/s, "
                     f"max {100 * speed.max():.1f} cm/s")
        for sensors in args.sensors.split(","):
            dk_mean = None
            for mode in args.modes.split(","):
                outp = tdir / f"est_{regime}_{sensors}_{mode}.parquet"
                argv = ["estimate", str(path), "--mode", mode, "--sensors", sensors, "--out", str(outp), "--quiet"]
                if args.robot is not None:
                    argv += ["--robot", args.robot]
                try:
                    rc, stdout, stderr, sec, frame = pool.submit(_cli, argv).result()
                except BrokenProcessPool:
                    pool = ProcessPoolExecutor(max_workers=1, mp_context=ctx)
                    rc, stdout, stderr, sec, frame = "crashed", "", "worker died (segfault or killed)", np.nan, None
                m = re.search(r"samples in ([0-9.]+) s", stdout)
                est_s = float(m.group(1)) if m else sec
                if frame is None:
                    last = stderr.strip().splitlines()[-1][:120] if stderr.strip() else ""
                    rows.append([regime, sensors, mode, f"failed (rc {rc}) `{last}`"] + [""] * 7 + [fmt(est_s, ".2f"), ""])
                    print(f"  {regime} {sensors} {mode}: failed rc {rc}", flush=True)
                    continue
                pos, ang = _errors(frame, truth)
                status = frame["status"].astype(str).to_numpy()
                ok = np.array([is_ok(s) for s in status])
                wrong = ok & ((pos > 0.05) | (ang > 5.0))
                mean = (float(np.nanmean(pos) * 100), float(np.nanmean(ang)))
                if mode == "dk":
                    dk_mean = mean
                ratio = "" if dk_mean is None else f"{mean[0] / dk_mean[0]:.2f} / {mean[1] / dk_mean[1]:.2f}"
                q = chosen_q(stdout, outp) if mode in ("window", "smooth") else ""
                rows.append([regime, sensors, mode, int(ok.sum()), int(np.isfinite(pos).sum()),
                             f"{mean[0]:.3f}", f"{np.nanmax(pos) * 100:.2f}", f"{mean[1]:.3f}", f"{np.nanmax(ang):.2f}",
                             ratio, f"**{int(wrong.sum())}**", fmt(est_s, ".2f"),
                             f"{1e3 * est_s / t.size:.3f}" + (f"; {q}" if q else "")])
                print(f"  {regime} {sensors} {mode}: {mean[0]:.3f} cm {mean[1]:.3f} deg, {est_s:.1f} s", flush=True)
    pool.shutdown()
    header = ["regime", "sensors", "mode", "ok rows", "rows with pose", "pos mean cm", "pos max cm", "ori mean deg",
              "ori max deg", "mean / DK's (pos / ori)", "ok > 5cm/5deg", "time s", "ms per sample; chosen q (q_rot rad^2/s^3, q_trans m^2/s^3)"]
    text = "\n".join([f"# Smoothing regimes ({time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())})", "",
                      package_description(), "",
                      f"`{args.errors}` errors, seed {args.seed}, {args.rate:g} Hz, {args.duration:g} s per regime, "
                      f"default options. Total {time.perf_counter() - t_start:.0f} s on a shared 2-core machine "
                      "(times are rough).", "",
                      f"Command: `python experiments/smoothing_regimes.py {' '.join(sys.argv[1:])}`", "",
                      *notes, "", markdown_table(header, rows), ""])
    Path(args.out).write_text(text)
    print(text)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
