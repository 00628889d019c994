"""Fault benchmark: every injected fault in every estimation mode, through the CLI's own path.

    python experiments/fault_matrix.py --out fault_matrix.md              # ~4,000 samples, sli, realistic
    python experiments/fault_matrix.py --rev affbdeb --out base.md        # the package as committed at a revision
    python experiments/fault_matrix.py --readme-samples 365000 --out f.md # the README log in full
    python experiments/fault_matrix.py --robot data/robots/cogiro_8cable.toml --out c.md  # another robot

A clean log of ``--samples`` samples of the eq. 18 path (``--rate``, default the paper's 20.24 Hz, so
the 50 s gap fits) is simulated with ``--errors`` (default ``realistic``); each fault of
``cablepose.sim.faults`` is injected into a copy, the copy is written as a Parquet log and estimated
by ``cablepose estimate LOG --mode M --sensors S --quiet`` (``cablepose.cli.main`` in a worker
process, so a crash in one run is recorded and the benchmark goes on). Per case and mode:

- ``flagged``: rows whose status is not a solution or whose ``flags`` are non-empty, and the share
  of the faulty rows among them (``fault rows flagged``) and of those that name the faulty channel
  (in ``flags`` or ``message``);
- ``fault err``: mean / max position error (cm) of the faulty rows that carry a pose;
- ``3-std cover``: share of the faulty rows with a pose whose x, y, z errors are all inside 3 reported
  std (issue 7: >= 95% on a 50 s gap; the gap is centred on a corner of the path);
- ``untouched ratio``: mean position error of the rows the fault did not touch, over the reference
  run's mean on the same rows (target <= 1.10);
- ``recover``: after each event (a spike, the jump, the end of a stuck/dead run, the end of the gap),
  the number of rows until the error is back to at most 1 mm above the reference run's error on 3
  consecutive rows (median / max over events); ``before`` counts the rows before the event that are
  worse than that (smoothers smear backwards). A row better than the reference is not damage.

The reference run is the clean log's estimate in the same mode, except for the jump: the platform
really is 25 cm elsewhere after it, and realistic errors depend on the pose, so the clean run's
errors after row N/2 are those of another path (per-sample DK, which cannot be affected by the
jump, was 22 rows "unrecovered" against it). The jump's reference is the same mode run on the
jumped log cut in two at the jump (the estimator that knows about the jump); ``untouched ratio
(clean)`` in the jump's message line gives the ratio against the clean run as well.
- ``ok > 5cm/5deg``: rows with a solution status more than 5 cm or 5 deg from the truth (the
  "confident wrong answer"; target 0), and in brackets those of them with empty ``flags``;
- ``first flag``: for persistent faults (stuck, dead, slip), seconds from the fault's start to the
  first row that is flagged (target for the slip: <= 1 s).

A run that exits 5 (the table written with a finding: a channel rejected on more than half its
rows, e.g. the slipped cable for the rest of the log) is scored like exit 0 and its finding is
listed under the messages.

Unit mistakes (lengths in mm, angles in degrees, times in ms) count as ``refused`` when the command
exits non-zero with a one-line message that names a unit, without a traceback. The README's
realistic log (``cablepose simulate --trajectory paper --rate 100 --errors realistic --seed 1``; its
first ``--readme-samples`` rows) is run with every sensor set and mode by the ``cablepose`` command:
rows ok but > 5 cm / 5 deg off. Timings were taken on a shared machine: read them as rough.

``--robot ROBOT.toml``: another robot (issue 23). Its log is the eq. 18 raster scaled into its
workspace (``workspace_raster``, 1 cm/s), every estimate gets ``--robot``, ``--sensors`` defaults
to the robot's own set (``li`` without swivel pulleys), cases on a swivel channel the robot does
not have are left out and the README log (the prototype's) is skipped.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import re
import sys
import tempfile
import time
import traceback
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from multiprocessing import get_context
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_common import (is_ok, markdown_table, package_description, run_child, simulate_truth,  # noqa: E402
                          use_revision)

MODES = ("dk", "batch", "window", "smooth")
PAPER_RATE_HZ = 73891 / 3650.0
TOL_RECOVER_M = 1e-3
WRONG_M, WRONG_DEG = 0.05, 5.0


# ----------------------------------------------------------------------------- worker side
def _cli(argv):
    """``cablepose.cli.main(argv)`` in this process: (exit code, stdout, stderr, seconds, frame or None)."""
    from cablepose.cli import main
    from cablepose.io.logs import read_table

    out, err = io.StringIO(), io.StringIO()
    t0 = time.perf_counter()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc = main(argv)
        except SystemExit as exc:  # argparse
            rc = exc.code if isinstance(exc.code, int) else 2
        except BaseException:  # an exception the CLI let through: a traceback for the user
            traceback.print_exc()
            rc = "traceback"
    seconds = time.perf_counter() - t0
    frame = None
    outp = argv[argv.index("--out") + 1]
    if rc in (0, 5) and Path(outp).exists():  # 5: the table is written, with a finding (a channel rejected on most rows)
        frame = read_table(outp)
    return rc, out.getvalue(), err.getvalue(), seconds, frame


# ----------------------------------------------------------------------------- metrics
def _errors(frame, truth):
    from cablepose.io.estimates import pose_errors

    est = frame[["x", "y", "z", "roll", "pitch", "yaw"]].to_numpy(dtype=float)
    pos, ang = pose_errors(est, truth)
    return pos, np.rad2deg(ang)


def _flags(frame):
    n = len(frame)
    flags = frame["flags"].fillna("").astype(str).to_numpy() if "flags" in frame else np.full(n, "", dtype=object)
    msg = frame["message"].fillna("").astype(str).to_numpy() if "message" in frame else np.full(n, "", dtype=object)
    return flags, msg


def _recovery(err, ref, events, n):
    """Rows after / before each event until err <= ref + tol on 3 consecutive rows."""
    bad = ~(err - ref <= TOL_RECOVER_M)  # NaN counts as not recovered
    after, before = [], []
    for a, b in events:
        k = b
        while k < n and bad[k:k + 3].any():
            k += 1
        after.append(k - b)
        k = a - 1
        while k >= 0 and bad[max(0, k - 2):k + 1].any():
            k -= 1
        before.append(a - 1 - k)
    return after, before


def case_metrics(frame, truth, fault, clean_frame, clean_truth, t, channels_named):
    """One row of the table (a dict) for one estimate frame."""
    n = len(frame)
    status = frame["status"].astype(str).to_numpy()
    ok = np.array([is_ok(s) for s in status])
    flags, msg = _flags(frame)
    flagged = ~ok | (flags != "")
    pos, ang = _errors(frame, truth)
    wrong = ok & ((pos > WRONG_M) | (ang > WRONG_DEG))
    out = {
        "ok": int(ok.sum()),
        "flagged": int(flagged.sum()),
        "ok_wrong": int(wrong.sum()),
        "ok_wrong_unflagged": int((wrong & (flags == "")).sum()),
        "max_ok_err_cm": float(np.nanmax(np.where(ok, pos, np.nan)) * 100) if ok.any() else np.nan,
    }
    rows = fault.rows if fault is not None else np.zeros(n, bool)
    if fault is not None and rows.any():
        out["fault_rows"] = int(rows.sum())
        out["fault_flagged_pct"] = 100.0 * flagged[rows].mean()
        if channels_named:
            pat = re.compile(r"(?<![a-z0-9])(" + "|".join(map(re.escape, channels_named)) + r")(?![0-9])")
            named = np.array([bool(pat.search(f) or pat.search(m)) for f, m in zip(flags, msg)])
            out["fault_named_pct"] = 100.0 * named[rows].mean()
        pose = np.isfinite(pos) & rows
        out["fault_err_mean_cm"] = float(pos[pose].mean() * 100) if pose.any() else np.nan
        out["fault_err_max_cm"] = float(pos[pose].max() * 100) if pose.any() else np.nan
        out["fault_with_pose"] = int(pose.sum())
        std_cols = ["std_x", "std_y", "std_z"]
        if pose.any() and all(c in frame for c in std_cols):
            est = frame[["x", "y", "z"]].to_numpy(dtype=float)[pose]
            std = frame[std_cols].to_numpy(dtype=float)[pose]
            inside = (np.abs(est - truth[pose, :3]) <= 3.0 * std).all(axis=1)
            out["fault_cover_pct"] = 100.0 * float(inside.mean())
    if clean_frame is not None:
        cpos, _ = _errors(clean_frame, clean_truth)
        if fault is not None and fault.keep is not None:
            cpos = cpos[fault.keep]
        untouched = ~rows & np.isfinite(pos) & np.isfinite(cpos)
        if fault is not None and fault.keep is not None:
            untouched[fault.events[0][0]] = False
        if untouched.any():
            out["untouched_ratio"] = float(pos[untouched].mean() / cpos[untouched].mean())
        if fault is not None and fault.events and fault.name.split("_")[0] in ("spikes", "spike", "jump", "stuck",
                                                                               "dead", "gap", "nan"):
            after, before = _recovery(pos, cpos, fault.events, n)
            out["recover_med"] = float(np.median(after))
            out["recover_max"] = int(np.max(after))
            out["before_max"] = int(np.max(before))
    if fault is not None and fault.name.split("_")[0] in ("stuck", "dead", "slip"):
        start = fault.events[0][0]
        hit = np.flatnonzero(flagged[start:])
        out["first_flag_s"] = float(t[start + hit[0]] - t[start]) if hit.size else np.inf
    return out


# ----------------------------------------------------------------------------- cases
def build_cases(robot, sim, traj, errors, seed, which):
    from cablepose.sim import faults as F

    N = len(sim)
    t, Z = sim.t, sim.measurements
    mid = N // 2
    gap_start = _gap_start(sim.truth, sim.t, 50.0, N)
    cases = {
        "spikes_l1": lambda: F.spikes(robot, t, Z, "l1", fraction=0.01, magnitude_m=0.10, seed=seed),
        "spikes_sigma2": lambda: F.spikes(robot, t, Z, "sigma2", fraction=0.01, magnitude_deg=30.0, seed=seed + 1),
        "spike_1m_l1": lambda: F.spike(robot, t, Z, "l1", mid, magnitude_m=1.0),
        "stuck_l1": lambda: F.stuck(robot, t, Z, "l1", N // 4, min(500, N // 4)),
        "dead_l1": lambda: F.dead(robot, t, Z, "l1", N // 4, min(500, N // 4)),
        "slip_l3": lambda: F.slip(robot, t, Z, "l3", mid, offset_m=0.02),
        "jump_25cm": lambda: F.jump(robot, traj, errors, seed, mid, offset_m=(0.0, 0.0, 0.25)),
        "nan_runs": lambda: F.nan_runs(robot, t, Z, robot.channel_names, runs=10, length=min(50, N // 40), seed=seed),
        "gap_50s": lambda: F.gap(robot, t, Z, gap_start, 50.0),
        "gap_50s_dropped": lambda: F.gap(robot, t, Z, gap_start, 50.0, drop=True),
        "units_mm": lambda: F.wrong_units(robot, t, Z, lengths="mm"),
        "units_deg": lambda: F.wrong_units(robot, t, Z, angles="deg"),
        "units_ms": lambda: F.wrong_units(robot, t, Z, time="ms"),
    }
    if which:
        cases = {k: v for k, v in cases.items() if k in which}
    return cases


def split_reference(robot, tdir, fault, truth, tensions, meta, mode, sensors, run):
    """The jump case's reference: ``mode`` run on the jumped log cut in two at the jump row (the
    two halves estimated independently), rows concatenated; None if a half fails."""
    import pandas as pd

    row = fault.events[0][0]
    frames = []
    for tag, sl in (("jump_ref_a", slice(0, row)), ("jump_ref_b", slice(row, None))):
        path = tdir / f"{tag}.parquet"
        write_case_log(robot, path, fault.t[sl], fault.measurements[sl], tensions[sl], truth[sl], meta)
        frame = run(path, mode, sensors, tag)[4]
        if frame is None:
            return None
        frames.append(frame)
    return pd.concat(frames, ignore_index=True)


def _gap_start(truth, t, duration_s, N):
    """Start row of a gap centred on the first corner of the path that leaves room for it (a gap
    over a straight segment is trivially bridged by any motion prior)."""
    d = np.diff(truth[:, :3], axis=0)
    u = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    turn = np.flatnonzero((u[1:] * u[:-1]).sum(axis=1) < 0.7) + 1
    half = duration_s / 2
    for c in turn:
        if t[c] - half > t[0] + 0.1 * (t[-1] - t[0]) and t[c] + half < t[-1]:
            return int(np.searchsorted(t, t[c] - half))
    return N // 4


def write_case_log(robot, path, t, Z, tensions, truth, meta):
    from cablepose.io.logs import log_frame, write_log

    write_log(path, log_frame(robot, t, Z, tensions, truth), meta)


UNIT_WORDS = re.compile(r"\b(mm|millimet|cm|centimet|deg|degree|ms|millisecond|unit|units)\b", re.I)


def unit_outcome(rc, stderr, frame, truth):
    if rc == "traceback" or "Traceback" in stderr:
        return "traceback", None
    if rc != 0:
        lines = [ln for ln in stderr.strip().splitlines() if ln.strip()]
        if UNIT_WORDS.search(stderr) and len(lines) <= 2:
            return "refused with message", lines[-1][:140] if lines else ""
        return f"exit {rc} (no unit hint)", (lines[-1][:140] if lines else "")
    return "accepted", None


def fmt(v, spec=".2f"):
    if v is None or (isinstance(v, float) and not np.isfinite(v) and v != np.inf):
        return "-"
    if v == np.inf:
        return "never"
    return format(v, spec) if isinstance(v, float) else str(v)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True, help="markdown file to write the tables to")
    ap.add_argument("--samples", type=int, default=4000)
    ap.add_argument("--rate", type=float, default=PAPER_RATE_HZ, help="sample rate, Hz (default the paper's 20.24)")
    ap.add_argument("--errors", default="realistic", help="error configuration of the simulated log")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--sensors", default=None, help="sensor set (default: the robot's, sli on the prototype)")
    ap.add_argument("--robot", default=None, help="robot TOML file (default the prototype); another robot runs "
                                                  "along the eq. 18 raster scaled into its workspace")
    ap.add_argument("--modes", default=",".join(MODES))
    ap.add_argument("--cases", default="", help="comma-separated subset of the cases (default all)")
    ap.add_argument("--readme-samples", type=int, default=20000,
                    help="rows of the README's realistic 100 Hz log to run with every sensor set and mode "
                         "(365000 = the whole log; 0 = skip)")
    ap.add_argument("--readme-sensors", default="sli,li,sl")
    ap.add_argument("--readme-window-samples", type=int, default=20000,
                    help="rows of the README log for the window mode (slowest; default 20000)")
    ap.add_argument("--rev", default=None, help="run the package as committed at this git revision")
    ap.add_argument("--legacy-truth", action="store_true",
                    help="simulate the commanded equilibrium as the truth, pushing cables and all (the simulator "
                         "before slack cables), so that a revision from before it is compared on the same logs")
    args = ap.parse_args()
    use_revision(args.rev)

    from cablepose.models.robot import load_robot
    from cablepose.pipeline import sensors_for
    from cablepose.sim.errors import load_errors
    from cablepose.sim.simulate import simulate
    from cablepose.sim.trajectories import Trajectory, paper_trajectory, workspace_raster

    t_start = time.perf_counter()
    modes = [m for m in args.modes.split(",") if m]
    robot = load_robot(args.robot)
    args.sensors = sensors_for(robot, args.sensors)
    errors = load_errors(robot, args.errors)
    full = (paper_trajectory(rate_hz=args.rate) if args.robot is None else
            workspace_raster(robot, rate_hz=args.rate, speed_mps=0.01, duration_s=(args.samples + 1) / args.rate))
    traj = Trajectory(full.t[:args.samples], full.controlled[:args.samples], full.description)
    sim = simulate_truth(simulate, robot, traj, errors, seed=args.seed, legacy_truth=args.legacy_truth)
    print(package_description())
    print(f"simulated {len(sim)} samples of {robot.name} at {args.rate:.2f} Hz, {args.errors} errors, seed "
          f"{args.seed}", flush=True)
    cases = build_cases(robot, sim, traj, errors, args.seed, [c for c in args.cases.split(",") if c])
    if args.robot is not None:
        absent = set(np.array(robot.channel_names)[robot.channel_slices()["s"]][~robot.swivel_cables])
        cases = {k: v for k, v in cases.items() if not absent & set(k.split("_"))}
        args.readme_samples = 0  # the README log is the prototype's

    tmp = tempfile.TemporaryDirectory()
    tdir = Path(tmp.name)
    ctx = get_context("spawn")
    pool = ProcessPoolExecutor(max_workers=1, mp_context=ctx)

    def run(log_path, mode, sensors, tag):
        nonlocal pool
        outp = str(tdir / f"est_{tag}_{mode}_{sensors}.parquet")
        argv = ["estimate", str(log_path), "--mode", mode, "--sensors", sensors, "--out", outp, "--quiet"]
        if args.robot is not None:
            argv += ["--robot", args.robot]
        try:
            return pool.submit(_cli, argv).result()
        except BrokenProcessPool:
            pool = ProcessPoolExecutor(max_workers=1, mp_context=ctx)
            return "crashed", "", "worker process died (segfault or killed)", np.nan, None

    meta = {"seed": args.seed, "errors_file": args.errors, "trajectory": traj.description}
    clean_path = tdir / "clean.parquet"
    write_case_log(robot, clean_path, sim.t, sim.measurements, sim.tensions_n, sim.truth, meta)
    clean = {}
    results = []  # (case, mode, metrics dict or outcome)
    for mode in modes:
        rc, _, err, sec, frame = run(clean_path, mode, args.sensors, "clean")
        clean[mode] = frame
        m = case_metrics(frame, sim.truth, None, None, None, sim.t, ()) if frame is not None else {}
        m.update(rc=rc, seconds=sec, err=err.strip().splitlines()[-1] if err.strip() else "")
        if frame is not None:
            pos, ang = _errors(frame, sim.truth)
            m["clean_mean_cm"] = float(np.nanmean(pos) * 100)
            m["clean_mean_deg"] = float(np.nanmean(ang))
        results.append(("clean", mode, m))
        print(f"  clean {mode}: {sec:.1f} s, rc {rc}", flush=True)

    for name, make in cases.items():
        fault = make()
        truth = fault.truth if fault.truth is not None else (sim.truth if fault.keep is None else sim.truth[fault.keep])
        tens = sim.tensions_n if fault.keep is None else sim.tensions_n[fault.keep]
        path = tdir / f"{name}.parquet"
        write_case_log(robot, path, fault.t, fault.measurements, tens, truth, meta)
        for mode in modes:
            rc, _, err, sec, frame = run(path, mode, args.sensors, name)
            if name.startswith("units"):
                outcome, msg = unit_outcome(rc, err, frame, truth)
                m = {"outcome": outcome, "message": msg, "seconds": sec}
                if frame is not None:
                    m.update(case_metrics(frame, truth, None, None, None, fault.t, ()))
            elif frame is None:
                lines = err.strip().splitlines()
                m = {"outcome": f"failed (rc {rc})", "message": lines[-1][:140] if lines else "", "seconds": sec}
            else:
                ref, ref_truth = clean.get(mode), sim.truth
                if name.startswith("jump"):
                    ref, ref_truth = split_reference(robot, tdir, fault, truth, tens, meta, mode, args.sensors,
                                                     run), truth
                m = case_metrics(frame, truth, fault, ref, ref_truth, fault.t, fault.channels)
                if name.startswith("jump") and clean.get(mode) is not None:
                    against_clean = case_metrics(frame, truth, fault, clean.get(mode), sim.truth, fault.t, ())
                    m["message"] = ("against the clean run instead of the split one: untouched ratio "
                                    f"{fmt(against_clean.get('untouched_ratio'), '.3f')}, recover "
                                    f"{fmt(against_clean.get('recover_med'), '.0f')}/"
                                    f"{against_clean.get('recover_max', '-')} ({against_clean.get('before_max', '-')})")
                if rc == 5:  # a finding: said on stderr, listed under the messages
                    found = [ln for ln in err.splitlines() if "finding:" in ln]
                    m["message"] = "exit 5, " + (found[0].split("finding: ", 1)[1][:160] if found else "finding")
                m["seconds"] = sec
            results.append((name, mode, m))
            print(f"  {name} {mode}: {sec:.1f} s, rc {rc}", flush=True)

    readme = []
    if args.readme_samples > 0:
        readme = run_readme(args, run, tdir)
    pool.shutdown()
    text = report(args, results, readme, time.perf_counter() - t_start, len(sim))
    Path(args.out).write_text(text)
    print(text)
    print(f"wrote {args.out}")


def _has_truth_option() -> bool:
    """Whether the package's simulator has the slack-cable truth (and ``simulate --truth``)."""
    import inspect

    from cablepose.sim.simulate import simulate

    return "slack" in inspect.signature(simulate).parameters


def run_readme(args, run, tdir):
    """The README's realistic log (its first rows), every sensor set and mode, via the CLI."""
    from cablepose.io.logs import read_log, write_log
    from cablepose.models.robot import load_robot
    import pandas as pd

    robot = load_robot()
    full = tdir / "readme_full.parquet"
    rc, _, err, sec, _ = run_child([sys.executable, "-c", "import sys; from cablepose.cli import main; "
                                    "sys.exit(main(sys.argv[1:]))", "simulate", "--trajectory", "paper", "--rate",
                                    "100", "--errors", "realistic", "--seed", "1", "--out", str(full)]
                                   + (["--truth", "commanded"] if args.legacy_truth and _has_truth_option() else []))
    if rc != 0:
        return [("simulate", "-", {"outcome": f"simulate failed: {err.strip()[-200:]}"})]
    import json

    import pyarrow.parquet as pq

    md = pq.read_schema(full).metadata or {}
    whole = pd.read_parquet(full)

    def prefix(rows, name):
        if rows >= len(whole):
            return full
        p = tdir / name
        write_log(p, whole.iloc[:rows], json.loads(md[b"cablepose"]) if b"cablepose" in md else None)
        return p

    paths = {"main": prefix(args.readme_samples, "readme.parquet"),
             "window": prefix(min(args.readme_samples, args.readme_window_samples), "readme_window.parquet")}
    logs = {k: read_log(p, robot) for k, p in paths.items()}
    print(f"README log: {len(logs['main'])} rows, window {len(logs['window'])} ({sec:.0f} s to simulate the whole "
          "log)", flush=True)
    out = []
    for sensors in args.readme_sensors.split(","):
        for mode in MODES:
            which = "window" if mode == "window" else "main"
            path, log = paths[which], logs[which]
            rc, _, err, secs, frame = run(path, mode, sensors, "readme")
            if frame is None:
                lines = err.strip().splitlines()
                out.append((sensors, mode, {"outcome": f"failed (rc {rc})", "message": lines[-1][:140] if lines else "",
                                            "seconds": secs}))
            else:
                m = case_metrics(frame, log.ground_truth, None, None, None, log.t, ())
                pos, ang = _errors(frame, log.ground_truth)
                m.update(rows=len(log), seconds=secs, mean_cm=float(np.nanmean(pos) * 100), mean_deg=float(np.nanmean(ang)),
                         above=int((frame["z"].to_numpy(dtype=float) > 1.839).sum()))
                out.append((sensors, mode, m))
            print(f"  README {sensors} {mode}: {secs:.1f} s, rc {rc}", flush=True)
    return out


def report(args, results, readme, total_s, n):
    lines = [f"# Fault matrix ({time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())})", "",
             f"{package_description()}", "",
             f"Log: {n} samples of the eq. 18 path"
             f"{'' if args.robot is None else ' scaled into the workspace of ' + args.robot} at {args.rate:.2f} Hz, "
             f"`{args.errors}` errors, seed {args.seed}; "
             f"sensors `{args.sensors}`; default options of `cablepose estimate`. Total run time {total_s:.0f} s "
             "(shared 2-core machine under load: times are rough).", "",
             f"Command: `python experiments/fault_matrix.py {' '.join(sys.argv[1:])}`", ""]
    header = ["case", "mode", "ok", "flagged", "fault rows flagged %", "named %", "fault err cm mean/max", "3-std cover %",
              "untouched ratio", "recover med/max (before)", "first flag s", "ok > 5cm/5deg (unflagged)", "s"]
    rows = []
    for case, mode, m in results:
        if "outcome" in m and "ok" not in m:
            rows.append([case, mode, m["outcome"], "", "", "", "", "", "", "", "", "", fmt(m.get("seconds"), ".1f")])
            if m.get("message"):
                rows[-1][3] = f"`{m['message']}`"
            continue
        if case.startswith("units"):
            rows.append([case, mode, f"{m['outcome']}: {m.get('ok', '-')} ok", m.get("flagged", "-"), "", "",
                         f"max ok {fmt(m.get('max_ok_err_cm'), '.1f')}", "", "", "", "",
                         f"**{m.get('ok_wrong', '-')}** ({m.get('ok_wrong_unflagged', '-')})",
                         fmt(m.get("seconds"), ".1f")])
            continue
        rec = ""
        if "recover_med" in m:
            rec = f"{m['recover_med']:.0f}/{m['recover_max']} ({m['before_max']})"
        err = ""
        if "fault_err_mean_cm" in m:
            err = f"{fmt(m['fault_err_mean_cm'])}/{fmt(m['fault_err_max_cm'])} ({m['fault_with_pose']} w/ pose)"
        elif case == "clean":
            err = f"clean mean {fmt(m.get('clean_mean_cm'), '.3f')} cm, {fmt(m.get('clean_mean_deg'), '.3f')} deg"
        rows.append([case, mode, m["ok"], m["flagged"], fmt(m.get("fault_flagged_pct"), ".1f"),
                     fmt(m.get("fault_named_pct"), ".1f"), err, fmt(m.get("fault_cover_pct"), ".1f"),
                     fmt(m.get("untouched_ratio"), ".3f"), rec,
                     fmt(m.get("first_flag_s"), ".2f"), f"**{m['ok_wrong']}** ({m['ok_wrong_unflagged']})",
                     fmt(m.get("seconds"), ".1f")])
    lines += ["## Fault cases", "", markdown_table(header, rows), ""]
    msgs = [(c, mo, m["message"]) for c, mo, m in results if m.get("message")]
    if msgs:
        lines += ["Messages (refused or failed runs; findings (exit 5); the jump against the clean run):", ""]
        lines += [f"- {c} {mo}: `{msg}`" for c, mo, msg in msgs]
        lines.append("")
    if readme:
        lines += [f"## README realistic log (first {args.readme_samples} rows of the 100 Hz log; window: first "
                  f"{min(args.readme_samples, args.readme_window_samples)}), every sensor set and mode", ""]
        hdr = ["sensors", "mode", "rows", "ok", "not ok or flagged", "mean err cm / deg", "max ok err cm", "rows z > 1.839 m",
               "ok > 5cm/5deg (unflagged)", "s"]
        rr = []
        for sensors, mode, m in readme:
            if "ok" not in m:
                rr.append([sensors, mode, "", m.get("outcome", ""), f"`{m.get('message', '')}`", "", "", "", "",
                           fmt(m.get("seconds"), ".1f")])
                continue
            rr.append([sensors, mode, m["rows"], m["ok"], m["flagged"], f"{m['mean_cm']:.2f} / {m['mean_deg']:.2f}",
                       fmt(m["max_ok_err_cm"], ".1f"), m["above"], f"**{m['ok_wrong']}** ({m['ok_wrong_unflagged']})",
                       fmt(m["seconds"], ".1f")])
        lines += [markdown_table(hdr, rr), ""]
    return "\n".join(lines)


if __name__ == "__main__":
    main()
