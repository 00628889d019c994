"""Physics in the graph (issue 21): statics rows and slack detection, measured.

1. Cramer-Rao bound per sensor set with and without the statics rows (models.observability):
   100 equilibrium poses of the eq. 18 path (median of sqrt(trace)), and the reachable poses of
   a workspace grid, for the shipped robot (2% mass / 5 mm centre-of-mass std declared) and an
   exact mass model (centre-of-mass std 0).
2. Regimes x sensor sets x modes, each without and with ``statics``: quasi-static (eq. 18 path),
   driven (winches driven point to point, stops at the set-points) and free swing, Table 3
   Gaussian and ``realistic`` errors, 100 Hz and 1 kHz with a 100 Hz / 10 Hz AHRS. With statics
   also an estimator whose robot file is off by +2% mass and a 5 mm centre of mass ("perturbed").
   Per run: solved share, mean / max position and rotation error of the solved rows, RMS of the
   rows with a pose (solved or poorly determined), std coverage (solved rows within 3 std).
3. Slack detection on the swing (measured tensions): slack rows flagged, ok rows beyond 5 cm / 5 deg.
4. ``--dynamics LOG``: the smoother (mode smooth) without and with the dynamics factor
   (Newton-Euler between consecutive states), and with it on a robot file off by +2% mass and a
   5 mm centre of mass, for sli, li and sl on a simulated log (gt_ columns): mean / max errors of
   the rows with a pose, std coverage, seconds (same run: the ratio is the figure).

    python experiments/physics_factors.py [--quick] [--work DIR] [--csv OUT.csv]
    cablepose simulate --trajectory swing --errors realistic --seed 4 --out swing.parquet
    python experiments/physics_factors.py --dynamics swing.parquet [--first ROWS] [--sets sli,li,sl] [--com-axes xyz]
        [--no-fixed]   (without the arms whose centre of mass is fixed at the file's: half the runs)
    python experiments/physics_factors.py --smoother-statics quasi_static.parquet   (mode smooth)

5. ``--smoother-statics LOG``: mode smooth without and with ``statics`` on a
   quasi-static log (2 runs DK and batch only).
6. ``--dynamics-bound LOG``: the dynamics model at the simulator's TRUE states of the default
   swing (the whole log, or its first ``--first`` rows, simulated again without errors: poses and
   body twists; the same rate, the same noise function and correlation time as the smoother's), its
   whitened residual against the declared noise (the 6 - n = 2 projected rows: a mean squared
   norm of 2 when the noise is right), and the linearized posterior std of the smoother's graph
   at the true states (WNOA prior with the q the smoother picks on LOG, LOG's channels of each
   set, no robust loss), without and with the dynamics rows: what the dynamics can give each set
   in principle (a Cramer-Rao-style bound; the tension inequality is not in it), for the robot
   file's declared uncertainty and for an exact mass model.

    python experiments/physics_factors.py --dynamics-bound swing.parquet --sets sl,li,sli

7. ``--statics-ratio LOG``: per-sample DK (default options) without and with ``statics`` on a
   quasi-static LOG, RMS error of the rows with a pose against the statics Cramer-Rao bound at
   the true poses (RMS of sqrt(trace), models.observability), for ``--sets`` (e.g. sl,si).

    python experiments/physics_factors.py --statics-ratio pf/quasi-static_gauss.parquet --sets sl,si
8. ``--tensions``: measured tensions (``--tensions``: the wrench balance, slack cables dropped)
   on the quasi-static, driven and swing logs with ``realistic`` errors, their tau columns
   replaced by simulated load-cell readings (``cablepose.sim.tensions``: 0.5 N std, a
   ``--loadcell-hz`` first-order filter, 5 ms delay, declared offsets; the true tensions kept as
   gt_tau), for the estimator's robot file off by +2% mass and a 5 mm centre of mass (and exact,
   for reference). Sets sli, li, sl; modes dk and smooth; mean / max errors of the solved rows,
   std coverage, rows beyond 5 cm / 5 deg, slack-row recall and precision (truth: a true tension
   <= 0), the rows whose tension rows the gate dropped, seconds.

    python experiments/physics_factors.py --tensions [--work DIR] [--sets sli,li,sl] [--modes dk,smooth]
        [--loadcell-hz 4] [--regimes "swing realistic" ...] [--every-extra K] [--csv OUT.csv]
    python experiments/physics_factors.py --slack-table [--work DIR]   (the slack rule alone, full-rate swing)
    python experiments/physics_factors.py --slack-detect [--work DIR] [--seeds 3]   (the detector, slack.py)
    python experiments/physics_factors.py --slack-e2e [--work DIR]   (its flags in the estimate table, full rate)
9. ``--statics-default``: the default options (``statics = "auto"``: statics rows whose noise counts
   each row's inertial wrench from its neighbours' readings) against ``--no-statics`` on every
   regime of ``--regimes`` (default: quasi-static Table 3 Gaussian and realistic, driven, swing at
   100 Hz and 1 kHz with a 100 Hz AHRS), sets and modes, and auto on an estimator robot file off
   by +2% mass and a 5 mm centre of mass. Per cell: mean position / rotation error over the rows
   with a pose in both runs, the ratio auto / off, std coverage (solved rows within 3 std), the
   solved share; then the quasi-static Table 3 log's RMS against the statics Cramer-Rao bound.

    python experiments/physics_factors.py --statics-default [--work DIR] [--sets sl,si,sli,li]
        [--modes dk,smooth] [--regimes "quasi-static gauss" ...] [--csv OUT.csv]
10. ``--tension-calibration``: the ``tensions`` calibration group (load-cell offsets,
   ``cablepose.calibration.selfcal.tension_group``) on 20 s ``realistic`` logs (quasi-static at 100
   Hz, driven, swing at 100 Hz and at 1 kHz with a 100 Hz AHRS) and the quasi-static raster (1,000
   samples over the eq. 18 path), each simulated for ``--seeds`` seeds with a 4 Hz load cell and its
   readings drawn again per run (``--draws``) from the log's true tensions (gt_tau) with offsets of
   1.5-3 N (random signs) that the estimator's robot file declares as zero, and with none. Per
   regime: applied share, offsets within 3 std (coverage over the applied runs and over every
   estimate), mean |error|, and (``--e2e``) per-sample DK sli with ``--tensions`` and the
   calibrated offsets against without tensions, with the undeclared offsets and with the true ones.

    python experiments/physics_factors.py --tension-calibration [--work DIR] [--seeds 5] [--draws 2]
        [--regimes ...] [--e2e [--e2e-seeds K]] [--csv OUT.csv]

   With ``--delays`` (ms, e.g. ``0,10,30``) the group's delay part instead
   (``cablepose.calibration.selfcal.tension_delay_group``: the Newton-Euler balance at the smoother's
   poses): per log the smoother runs once (sli, the readings as they are), then the load-cell
   readings are drawn (``--draws``) from gt_tau with each true delay and the 4 Hz filter, the
   estimator's robot file declaring the filter and a delay of 0. Per regime and true delay: runs,
   applied, within 3 std (applied runs), mean |error| and std (ms); the true delay 0 is the
   nothing-to-calibrate case (applied should be 0 of N). Regimes also ``driven 1 kHz ahrs100`` and
   ``quasi-static taut 100 Hz`` (20 s of the eq. 18 path whose cables stay taut).
   ``--declared-filter-hz 0``: the estimator does not know the 4 Hz filter.

    python experiments/physics_factors.py --tension-calibration --delays 0,10,30 [--work DIR]
        [--seeds 2] [--draws 2] [--regimes ...] [--csv OUT.csv]
11. ``--speed LOG [LOG ...]``: the cost of the default statics rows in per-sample DK:
   ``estimate --mode dk`` with the default (auto) against ``--no-statics``, paired and
   interleaved (the order alternates), after a warm-up run of each: the pipeline's wall time (the
   command's ``main`` in this process), the dk solver's (its ``solve_trajectory``), each stage's
   (``SPEED_STAGES``: motion bound, solves with and without statics rows, conflict re-solves,
   fault gate, honest std, writing) and the whole command as a fresh process; medians and ranges
   of the paired ratios. ``--rev REV`` times the package of a git revision instead (a baseline).

    cablepose simulate --errors realistic --duration 20 --seed 1 --out qs100.parquet
    cablepose simulate --errors realistic --duration 20 --rate 1000 --ahrs-rate 100 --seed 1 --out qs1k.parquet
    python experiments/physics_factors.py --speed qs100.parquet qs1k.parquet --sets sli,sl --repeats 5
12. ``--statics-motion LOG [LOG ...]``: the statics rows' motion bound (``statics_motion_sigmas``)
   against the true inertial wrench of simulated logs: rows kept, median std / declared, and the
   kept rows whose true inertial force or moment is beyond 3 times their std. ``--statics-default
   --regimes rates`` runs item 9 on 20 s realistic logs at 100 Hz and at 1 kHz (AHRS 100 Hz and
   10 Hz): quasi-static, driven and swing (``RATE_REGIMES``), with the statics rows kept per cell.

    python experiments/physics_factors.py --statics-motion qs100.parquet qs1k.parquet --sets sl,sli,si
    python experiments/physics_factors.py --statics-default --regimes rates --sets sl,sli,si --no-perturbed
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

import cablepose
from cablepose.api import estimate_result
from cablepose.evaluation import ape
from cablepose.models.observability import observability
from cablepose.models.robot import load_robot
from cablepose.sim.statics import solve_statics
from cablepose.sim.trajectories import paper_trajectory, workspace_grid

SETS = ("sli", "li", "sl", "si")
GT = [f"gt_{c}" for c in ("x", "y", "z", "roll", "pitch", "yaw")]

#: name: (simulate arguments, keep every k-th row, first rows)
REGIMES = {
    "quasi-static gauss": (["--samples", "7390", "--errors", "table3_gaussian", "--seed", "1"], 5, None),
    "quasi-static realistic": (["--samples", "7390", "--errors", "realistic", "--seed", "2"], 5, None),
    "driven gauss": (["--dynamics", "--duration", "120", "--errors", "table3_gaussian", "--seed", "5"], 4, None),
    "driven realistic": (["--dynamics", "--duration", "120", "--errors", "realistic", "--seed", "6"], 4, None),
    "swing gauss": (["--trajectory", "swing", "--errors", "table3_gaussian", "--seed", "3"], 1, None),
    "swing realistic": (["--trajectory", "swing", "--errors", "realistic", "--seed", "4"], 1, None),
    "swing realistic 1kHz ahrs100": (["--trajectory", "swing", "--rate", "1000", "--ahrs-rate", "100",
                                      "--errors", "realistic", "--seed", "7"], 1, 10000),
    "swing realistic 1kHz ahrs10": (["--trajectory", "swing", "--rate", "1000", "--ahrs-rate", "10",
                                     "--errors", "realistic", "--seed", "8"], 1, 10000),
    # 20 s logs at 100 Hz and at 1 kHz with a sparse AHRS (the statics rows' motion bound at both rates)
    "quasi-static 20s": (["--duration", "20", "--errors", "realistic", "--seed", "1"], 1, None),
    "quasi-static 20s 1kHz ahrs100": (["--duration", "20", "--rate", "1000", "--ahrs-rate", "100",
                                       "--errors", "realistic", "--seed", "1"], 1, None),
    "quasi-static 20s 1kHz ahrs10": (["--duration", "20", "--rate", "1000", "--ahrs-rate", "10",
                                      "--errors", "realistic", "--seed", "1"], 1, None),
    "driven 20s": (["--dynamics", "--duration", "20", "--errors", "realistic", "--seed", "6"], 1, None),
    "driven 20s 1kHz ahrs100": (["--dynamics", "--duration", "20", "--rate", "1000", "--ahrs-rate", "100",
                                 "--errors", "realistic", "--seed", "6"], 1, None),
    "swing 20s": (["--trajectory", "swing", "--duration", "20", "--errors", "realistic", "--seed", "4"], 1, None),
    "swing 10s 1kHz ahrs100": (["--trajectory", "swing", "--duration", "10", "--rate", "1000", "--ahrs-rate", "100",
                                "--errors", "realistic", "--seed", "7"], 1, None),
}
#: the --statics-default regimes at both rates (``--regimes rates``)
RATE_REGIMES = ("quasi-static 20s", "quasi-static 20s 1kHz ahrs100", "quasi-static 20s 1kHz ahrs10", "driven 20s",
                "driven 20s 1kHz ahrs100", "swing 20s", "swing 10s 1kHz ahrs100")


def bounds_table(robot) -> list[str]:
    tr = paper_trajectory(rate_hz=1.0)
    idx = np.linspace(0, len(tr.controlled) - 1, 100).astype(int)
    st = solve_statics(robot, tr.controlled[idx], path_spacing_m=0.005)
    path = st.xyz_rpy[st.converged]
    grid = workspace_grid(np.arange(-0.9, 0.91, 0.15), np.arange(-0.9, 0.91, 0.15), np.arange(0.1, 1.21, 0.15))
    gs = solve_statics(robot, grid)
    ws = gs.xyz_rpy[gs.in_workspace(robot)]
    lines = ["| poses | robot | set | without statics cm / deg | with statics cm / deg | solvable without / with |",
             "|---|---|---|---|---|---|"]
    for pname, X in (("eq.18 path (100)", path), (f"workspace grid ({len(ws)})", ws)):
        for rname, r in (("2% / 5 mm std", robot), ("exact mass model", dataclasses.replace(robot, center_of_mass_std_m=0.0))):
            for s in SETS:
                a = observability(r, X, s)
                b = observability(r, X, s, statics=True)

                def fmt(o):
                    ok = ~o.rank_deficient
                    if not ok.any():
                        return "rank deficient"
                    return (f"{100 * np.median(o.position_bound_m[ok]):.3g} / "
                            f"{np.rad2deg(np.median(o.orientation_bound_rad[ok])):.3g}")
                lines.append(f"| {pname} | {rname} | {s} | {fmt(a)} | {fmt(b)} | "
                             f"{(~a.rank_deficient).mean():.0%} / {(~b.rank_deficient).mean():.0%} |")
    return lines


def make_log(work: Path, name: str, quick: bool) -> Path:
    args, every, first = REGIMES[name]
    raw = work / (name.replace(" ", "_") + ".raw.parquet")
    out = work / (name.replace(" ", "_") + ".parquet")
    if not out.exists():
        if not raw.exists():
            subprocess.run([sys.executable, "-m", "cablepose", "simulate", *args, "--out", str(raw), "--quiet"],
                           check=True)
        d = pd.read_parquet(raw)
        if first:
            d = d.iloc[:first]
        d = d.iloc[::every * (4 if quick else 1)].reset_index(drop=True)
        d.to_parquet(out)
    return out


def run(log: Path, robot, mode: str, sensors: str, statics: bool) -> dict:
    d = pd.read_parquet(log)
    t0 = time.perf_counter()
    # the decimated logs have 2.5-10 s steps: their times are seconds (the log check would take them for ms)
    est = cablepose.estimate(log, robot=robot, mode=mode, sensors=sensors, statics=statics, slack=True, units="time=s")
    elapsed = time.perf_counter() - t0
    X = d[GT].to_numpy()
    E = est[["x", "y", "z", "roll", "pitch", "yaw"]].to_numpy()
    ep, eo = ape(E, X)
    ok = est["status"].isin([s for s in est["status"].unique() if s.startswith("itc") and "max_iter" not in s]).to_numpy()
    has = np.isfinite(E).all(axis=1)
    sp = np.sqrt((est[["std_x", "std_y", "std_z"]].to_numpy() ** 2).sum(axis=1))
    so = np.sqrt((est[["std_roll", "std_pitch", "std_yaw"]].to_numpy() ** 2).sum(axis=1))
    cover = ((ep <= 3 * sp) & (eo <= 3 * so))[ok]
    out = dict(rows=len(d), solved=ok.mean(), seconds=elapsed)
    if ok.any():
        out.update(pos_mean_cm=100 * ep[ok].mean(), pos_max_cm=100 * ep[ok].max(),
                   rot_mean_deg=np.rad2deg(eo[ok].mean()), rot_max_deg=np.rad2deg(eo[ok].max()),
                   coverage_3std=cover.mean())
    if has.any():
        out.update(pose_share=has.mean(), pos_rms_cm=100 * np.sqrt(np.mean(ep[has] ** 2)),
                   rot_rms_deg=np.rad2deg(np.sqrt(np.mean(eo[has] ** 2))))
    if "tau1" in d.columns:
        slack = (d[[c for c in d.columns if c.startswith("tau")]].to_numpy() <= 0).any(axis=1)
        flagged = est["flags"].fillna("").str.contains("slack").to_numpy()
        out.update(slack_rows=int(slack.sum()), slack_flagged=flagged[slack].mean() if slack.any() else np.nan,
                   ok_beyond_5=int(((ep > 0.05) | (eo > np.deg2rad(5)))[ok].sum()))
    return out


#: the pipeline stages ``--speed`` times (label, module, attribute): wall seconds of the outermost
#: calls (a stage inside another is counted in both), and the number of calls
SPEED_STAGES = (
    ("dk solve (solve_trajectory)", "cablepose.solvers.dk", "solve_trajectory"),
    ("  fault detectors", "cablepose.solvers.dk", "detect_channel_faults"),
    ("  statics_motion_sigmas", "cablepose.solvers.dk", "statics_motion_sigmas"),
    ("  per-row fault gate (with its re-solves)", "cablepose.solvers.dk", "_gated"),
    ("  statics conflict test", "cablepose.solvers.dk", "statics_conflict"),
    ("  inconsistent rows re-solved without statics", "cablepose.solvers.dk", "_without_statics"),
    ("  statics-only check", "cablepose.solvers.dk", "_statics_only"),
    ("honest std", "cablepose.pipeline", "_honest"),
    ("writing the table", "cablepose.io.logs", "write_table"),
)


class _StageClock:
    """Wraps the :data:`SPEED_STAGES` (and the compiled per-sample solve, split into statics
    solves, plain solves and the plain re-solves after a statics conflict) for one run; the
    wrappers cost the same in both variants."""

    def __init__(self):
        import importlib

        self.t: dict = {}
        self.n: dict = {}
        self._saved = []
        self._depth: dict = {}
        self._conflict = False
        for label, mod, attr in SPEED_STAGES:
            m = importlib.import_module(mod)
            self._wrap(m, attr, label)
        dk = importlib.import_module("cablepose.solvers.dk")
        self._wrap_compiled(dk)
        self._wrap_conflict(dk)

    def _add(self, label, dt):
        self.t[label] = self.t.get(label, 0.0) + dt
        self.n[label] = self.n.get(label, 0) + 1

    def _wrap(self, m, attr, label):
        f = getattr(m, attr)
        self._saved.append((m, attr, f))
        if attr == "statics_conflict":
            return  # wrapped by _wrap_conflict

        def timed(*a, **k):
            d = self._depth.get(label, 0)
            self._depth[label] = d + 1
            t0 = time.perf_counter()
            try:
                return f(*a, **k)
            finally:
                self._depth[label] = d
                if d == 0:
                    self._add(label, time.perf_counter() - t0)
                elif label.startswith("dk solve"):
                    self._add("  fault pass (plain DK of every row)", time.perf_counter() - t0)
        setattr(m, attr, timed)

    def _wrap_conflict(self, dk):
        f = dk.statics_conflict
        gate = dk._statics_gate

        def timed(robot, *a, **k):
            t0 = time.perf_counter()
            v = f(robot, *a, **k)
            self._add("  statics conflict test", time.perf_counter() - t0)
            self._conflict = v > gate(robot)
            return v
        dk.statics_conflict = timed

    def _wrap_compiled(self, dk):
        f = dk._solve_compiled
        self._saved.append((dk, "_solve_compiled", f))

        def timed(robot, z, initial, termination, used, covariance, statics=False, statics_sigma=None):
            label = ("  compiled solves with statics rows" if statics else
                     "  re-solves after a statics conflict" if self._conflict else "  compiled plain solves")
            self._conflict = False
            t0 = time.perf_counter()
            try:
                return f(robot, z, initial, termination, used, covariance, statics, statics_sigma)
            finally:
                self._add(label, time.perf_counter() - t0)
        dk._solve_compiled = timed
        fs = getattr(dk, "_solve_compiled_statics", None)
        if fs is None:  # an older revision: the statics solves go through _solve_compiled
            return
        self._saved.append((dk, "_solve_compiled_statics", fs))
        gate = dk._statics_gate

        def timed_st(robot, *a, **k):
            t0 = time.perf_counter()
            res, chi2 = fs(robot, *a, **k)
            self._add("  compiled solves with statics rows", time.perf_counter() - t0)
            self._conflict = bool(res.status.has_pose and chi2 > gate(robot))
            return res, chi2
        dk._solve_compiled_statics = timed_st

    def restore(self):
        for m, attr, f in reversed(self._saved):
            setattr(m, attr, f)


def _speed_run(log: Path, sens: str, statics: bool, out: Path, stages: bool):
    from cablepose.cli import main as cli_main

    argv = ["estimate", str(log), "--mode", "dk", "--sensors", sens, "--out", str(out), "--quiet"]
    argv += [] if statics else ["--no-statics"]
    clock = _StageClock() if stages else None
    import contextlib
    import io

    t0, c0 = time.perf_counter(), time.process_time()
    try:
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
            code = cli_main(argv)
    finally:
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        if clock is not None:
            clock.restore()
    if code not in (0, 1):
        raise SystemExit(f"speed: estimate exited {code} on {log} ({sens})")
    return wall, cpu, clock


def _command_wall(log: Path, sens: str, statics: bool, out: Path) -> tuple[float, float]:
    """(wall, CPU) seconds of ``cablepose estimate LOG --mode dk`` as a fresh process."""
    import resource

    cmd = [sys.executable, "-m", "cablepose", "estimate", str(log), "--mode", "dk", "--sensors", sens,
           "--out", str(out), "--quiet"] + ([] if statics else ["--no-statics"])
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run(cmd, check=False, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)


def _ratio_text(a, b) -> str:
    r = np.asarray(b) / np.asarray(a)
    return f"{np.median(r):.2f}x ({r.min():.2f}-{r.max():.2f})"


def speed(logs, repeats: int = 3, sets=("sli", "sl"), command: bool = True, work: Path | None = None) -> list[str]:
    """Per-sample DK (``estimate --mode dk``) with the default statics rows (auto) against
    ``--no-statics`` on each of ``logs``, for ``sets``: paired and interleaved (the order
    alternates between repeats), in one process after a warm-up run of each variant. Per pair:
    the pipeline's wall time (the command's ``main`` in process: reading, solving, honest std,
    final statuses, writing), the dk solver's (its ``solve_trajectory`` call) and each stage's
    (:data:`SPEED_STAGES`); with ``command`` also the whole command as a fresh process
    (interpreter start, imports and the compiled kernels' cache load included). Prints the
    medians and ranges of the paired ratios auto / off and returns the markdown rows."""
    import os
    import tempfile

    work = Path(tempfile.mkdtemp(prefix="cablepose_speed_")) if work is None else work
    work.mkdir(parents=True, exist_ok=True)
    table = ["| log | set | pipeline wall, off -> auto | pipeline wall ratio | pipeline CPU ratio | solver ratio | "
             "command wall ratio | command CPU ratio |", "|---|---|---|---|---|---|---|---|"]
    for log in logs:
        log = Path(log)
        for sens in sets:
            outs = {v: work / f"{log.stem}_{sens}_{v}.parquet" for v in ("off", "auto")}
            for v in ("off", "auto"):  # warm-up: compiled kernels loaded, caches filled
                _speed_run(log, sens, v == "auto", outs[v], stages=False)
            wall = {"off": [], "auto": []}
            cpu = {"off": [], "auto": []}
            solver = {"off": [], "auto": []}
            cmd = {"off": [], "auto": []}
            cmd_cpu = {"off": [], "auto": []}
            st = {"off": [], "auto": []}
            for r in range(repeats):
                order = ("off", "auto") if r % 2 == 0 else ("auto", "off")
                for v in order:
                    w, c, clock = _speed_run(log, sens, v == "auto", outs[v], stages=True)
                    wall[v].append(w)
                    cpu[v].append(c)
                    solver[v].append(clock.t.get("dk solve (solve_trajectory)", np.nan))
                    st[v].append((dict(clock.t), dict(clock.n)))
                if command:
                    for v in order:
                        w, c = _command_wall(log, sens, v == "auto", outs[v])
                        cmd[v].append(w)
                        cmd_cpu[v].append(c)
            frame = pd.read_parquet(outs["auto"], columns=["flags"])["flags"].fillna("")
            rows = len(frame)
            conflict = int(frame.str.contains("statics_conflict").sum())
            print(f"\n## {log.name} ({rows} rows), sensors {sens}: {repeats} pairs, load {os.getloadavg()[0]:.1f}",
                  flush=True)
            print(f"pipeline wall: off {np.median(wall['off']):.2f} s, auto {np.median(wall['auto']):.2f} s: "
                  f"{_ratio_text(wall['off'], wall['auto'])}; CPU off {np.median(cpu['off']):.2f} s, auto "
                  f"{np.median(cpu['auto']):.2f} s: {_ratio_text(cpu['off'], cpu['auto'])}")
            print(f"dk solver:     off {np.median(solver['off']):.2f} s, auto {np.median(solver['auto']):.2f} s: "
                  f"{_ratio_text(solver['off'], solver['auto'])}")
            if command:
                print(f"whole command: off {np.median(cmd['off']):.2f} s, auto {np.median(cmd['auto']):.2f} s: "
                      f"{_ratio_text(cmd['off'], cmd['auto'])}; CPU off {np.median(cmd_cpu['off']):.2f} s, auto "
                      f"{np.median(cmd_cpu['auto']):.2f} s: {_ratio_text(cmd_cpu['off'], cmd_cpu['auto'])}")
            print(f"rows flagged statics_conflict (re-solved without statics): {conflict}")
            labels = [s[0] for s in SPEED_STAGES[:1]] + ["  fault pass (plain DK of every row)"] + \
                [s[0] for s in SPEED_STAGES[1:]] + ["  compiled solves with statics rows", "  compiled plain solves",
                                                      "  re-solves after a statics conflict"]
            print(f"{'stage (median s, calls)':48s} {'off':>16s} {'auto':>16s}")
            for lab in labels:
                cells = []
                for v in ("off", "auto"):
                    ts = [s[0].get(lab, 0.0) for s in st[v]]
                    ns = [s[1].get(lab, 0) for s in st[v]]
                    cells.append(f"{np.median(ts):8.3f} {int(np.median(ns)):7d}")
                print(f"{lab:48s} {cells[0]:>16s} {cells[1]:>16s}")
            table.append(f"| {log.name} | {sens} | {np.median(wall['off']):.2f} -> {np.median(wall['auto']):.2f} s | "
                         f"{_ratio_text(wall['off'], wall['auto'])} | {_ratio_text(cpu['off'], cpu['auto'])} | "
                         f"{_ratio_text(solver['off'], solver['auto'])} | "
                         + (f"{_ratio_text(cmd['off'], cmd['auto'])} | {_ratio_text(cmd_cpu['off'], cmd_cpu['auto'])} |"
                            if command else "- | - |"))
    print("\n" + "\n".join(table), flush=True)
    return table


def dynamics_bench(log: Path, robot, perturbed, sets=("sli", "li", "sl"), first: int | None = None,
                   option: str = "dynamics", modes=("smooth",), fixed_com: bool = True) -> list[dict]:
    """A smoother without and with the physics ``option`` (``dynamics`` or ``statics``; and with
    it on the perturbed robot file) on one log: mean / max position and rotation error of the
    rows with a pose, the solved share, std coverage (rows with a pose whose error is within 3
    std, position and rotation) and the seconds (same run: the ratio is the figure). With
    ``dynamics`` (and ``fixed_com``) also the dynamics with the centre of mass fixed at the file's
    (the behaviour before it was an estimated variable), exact and perturbed; the ratio of every
    arm to "without"."""
    d = pd.read_parquet(log)
    if first:
        d = d.iloc[:first].reset_index(drop=True)
        log = log.with_name(log.stem + f".first{first}.parquet")
        d.to_parquet(log)
    X = d[GT].to_numpy()
    out = []
    arms = [("without", robot, False, True), (option, robot, True, True), (f"{option} perturbed", perturbed, True, True)]
    if option == "dynamics" and fixed_com:  # the centre of mass fixed at the file's (its std in the noise)
        arms += [("dynamics fixed-com", robot, True, False), ("dynamics fixed-com perturbed", perturbed, True, False),
                 ("without perturbed", perturbed, False, True)]  # the default statics rows use the file too
    for mode, s in ((m, s) for m in modes for s in sets):
        for label, r, dyn, com in arms:
            t0 = time.perf_counter()
            with _dynamics_com(com):
                full = estimate_result(log, robot=r, mode=mode, sensors=s, quiet=True, **{option: dyn})
            est = full.frame
            el = time.perf_counter() - t0
            E = est[["x", "y", "z", "roll", "pitch", "yaw"]].to_numpy()
            ep, eo = ape(E, X)
            has = np.isfinite(E).all(axis=1)
            sp = np.sqrt((est[["std_x", "std_y", "std_z"]].to_numpy() ** 2).sum(axis=1))
            so = np.sqrt((est[["std_roll", "std_pitch", "std_yaw"]].to_numpy() ** 2).sum(axis=1))
            res = dict(log=log.name, mode=mode, sensors=s, physics=label, rows=len(d), seconds=el, solved=est["solved"].mean(),
                       pos_mean_cm=100 * ep[has].mean(), pos_max_cm=100 * ep[has].max(),
                       rot_mean_deg=np.rad2deg(eo[has].mean()), rot_max_deg=np.rad2deg(eo[has].max()),
                       coverage_3std=((ep <= 3 * sp) & (eo <= 3 * so))[has].mean())
            com_est = re.search(r"centre-of-mass offset estimated: \[([^]]*)\] mm", full.note or "")
            res["com_offset_mm"] = com_est.group(1) if com_est else ""
            out.append(res)
            print(f"{mode:6s} {s:4s} {label:28s} mean {res['pos_mean_cm']:.3f} cm / {res['rot_mean_deg']:.3f} deg, "
                  f"max {res['pos_max_cm']:.2f} / {res['rot_max_deg']:.2f}, cover {res['coverage_3std']:.3f}, "
                  f"solved {res['solved']:.3f}, {el:.1f} s" + (f", dr_G [{res['com_offset_mm']}] mm" if res["com_offset_mm"]
                                                               else ""), flush=True)
    base = {(o["mode"], o["sensors"]): o for o in out if o["physics"] == "without"}
    for o in out:
        b = base[(o["mode"], o["sensors"])]
        if o is not b:
            print(f"ratio {o['mode']} {o['sensors']:4s} {o['physics']:28s} / without: position "
                  f"{o['pos_mean_cm'] / b['pos_mean_cm']:.3f}x, rotation {o['rot_mean_deg'] / b['rot_mean_deg']:.3f}x "
                  f"(gain {b['pos_mean_cm'] / o['pos_mean_cm']:.2f}x / {b['rot_mean_deg'] / o['rot_mean_deg']:.2f}x)",
                  flush=True)
    return out


#: ``--com-axes``: the components of the dynamics' centre-of-mass offset the "dynamics" arms
#: estimate (None: the smoother's default, x and y; "xyz": all three, the behaviour before)
COM_AXES = None


@contextlib.contextmanager
def _dynamics_com(on: bool):
    """The pipeline's smoother with the dynamics' centre-of-mass offset estimated (``on``, the
    default; its components ``COM_AXES``) or fixed at the robot file's (its std in the
    per-interval noise: the behaviour before)."""
    import cablepose.pipeline as pl

    orig = pl.smoother_params
    if not on:
        pl.smoother_params = lambda config, robot: dataclasses.replace(orig(config, robot), dynamics_com=False)
    elif COM_AXES:
        pl.smoother_params = lambda config, robot: dataclasses.replace(orig(config, robot), dynamics_com_axes=COM_AXES)
    try:
        yield
    finally:
        pl.smoother_params = orig


def dynamics_bound(log: Path, robot, first: int | None, sets) -> None:
    from cablepose.io.logs import read_log
    from cablepose.models.dynamics import dynamics_residual_chain
    from cablepose.models.rotations import rotation_from_rpy
    from cablepose.sim.dynamics import simulate_swing
    from cablepose.smoothing.chain import ChainProblem, ChainValues
    from cablepose.smoothing.physics import COM_AXES as SHIPPED, DynamicsTerms, PhysicsTerms
    from cablepose.smoothing.smoother import smooth_trajectory

    lg = read_log(log, robot)
    first = first or lg.t.size  # default: the whole log, as the estimator sees it
    t, Z = lg.t[:first], lg.measurements[:first]
    sim = simulate_swing(robot, float(t[-1] - t[0]), 1.0 / float(np.median(np.diff(t))))
    X, V = sim.truth[:first], sim.twist_body[:first]
    gt = pd.read_parquet(log)[GT].to_numpy()[:first]
    print(f"truth vs LOG's gt_ columns: largest difference {np.abs(X - gt).max():.2g}")
    R = rotation_from_rpy(X[:, 3:])
    M = np.zeros((first, 4, 4))
    M[:, :3, :3], M[:, :3, 3], M[:, 3, 3] = R, X[:, :3], 1.0
    exact = dataclasses.replace(robot, center_of_mass_std_m=0.0, inertia_std_kg_m2=0.0, mass_std_kg=0.0)
    for rname, r in (("declared 2% / 5 mm / inertia std", robot), ("exact mass model", exact)):
        res = dynamics_residual_chain(r, R, X[:, :3], V, np.diff(t), jacobians=False)
        e = res.residual[res.valid][:, :6]
        print(f"{rname}: at the truth, mean squared whitened projected residual {np.mean(np.sum(e * e, 1)):.3g} "
              f"(2 if the declared noise were right; per row RMS {np.sqrt(np.mean(e * e, 0)).round(3)})")
    for s in sets:
        prior = smooth_trajectory(robot, t, Z, sensors=s).prior
        Zg = Z.copy()
        for j, name in enumerate(robot.channel_names):
            kind = "l" if name.startswith("l") else "s" if name.startswith("sigma") else "i"
            if kind not in s:
                Zg[:, j] = np.nan
        axes_shipped = "".join("xyz"[a] for a in SHIPPED)
        for rname, r, com in (("declared", robot, ()), (f"declared, com {axes_shipped} estimated", robot, SHIPPED),
                              ("declared, com xyz estimated", robot, (0, 1, 2)), ("exact mass model", exact, ())):
            out = {}
            for dyn in (False, True):
                phys = PhysicsTerms([DynamicsTerms(r, t, estimate_com=bool(com), com_axes=com or (0, 1, 2))]) \
                    if dyn else None
                prob = ChainProblem(r, t, Zg, prior, None, "none", ([0], M[:1], 10.0), 10.0, physics=phys)
                values = ChainValues.from_matrices(M, V)
                if dyn and com:
                    S = _marginals_with_globals(prob, values.with_globals(np.zeros(len(com))))
                else:
                    S = prob.marginals(values)
                po = np.sqrt(np.trace(S[:, 3:6, 3:6], axis1=1, axis2=2))
                ro = np.sqrt(np.trace(S[:, :3, :3], axis1=1, axis2=2))
                out[dyn] = (100 * np.sqrt(np.mean(po ** 2)), np.rad2deg(np.sqrt(np.mean(ro ** 2))))
            print(f"bound {s:4s} {rname:27s}: RMS sqrt(trace) without {out[False][0]:.3f} cm / {out[False][1]:.3f} deg, "
                  f"with dynamics {out[True][0]:.3f} / {out[True][1]:.3f}: "
                  f"{out[False][0] / out[True][0]:.2f}x / {out[False][1] / out[True][1]:.2f}x", flush=True)


def _marginals_with_globals(prob, values):
    """(N, s, s) marginal covariances of the states when the system has global variables (the
    centre-of-mass offset, one unknown of the whole log): the states' own marginals (H^-1)_kk plus
    Y_k S^-1 Y_k^T, Y = H^-1 C, S = H_gg - C^T Y (the Schur complement)."""
    from cablepose.smoothing import chain_kernels as ck

    system = prob.linearize(values)
    glob = system.glob
    f = prob.factorize(system, overwrite=True)
    N, s, G = glob.C.shape
    Y = np.stack([ck.block_solve(f.L, f.Mt, np.ascontiguousarray(glob.C[:, :, j])) for j in range(G)], axis=-1)
    Sg = glob.H - glob.C.reshape(N * s, G).T @ Y.reshape(N * s, G)
    Sinv = np.linalg.inv(0.5 * (Sg + Sg.T))
    print(f"  centre-of-mass offset: posterior std {np.round(1e3 * np.sqrt(np.diag(Sinv)), 3)} mm", flush=True)
    S = f.L
    ck.block_marginals_into(S, f.Mt, S)
    return S + np.einsum("nia,ab,njb->nij", Y, Sinv, Y)


def statics_ratio(log: Path, robot, sets) -> None:
    d = pd.read_parquet(log)
    X = d[GT].to_numpy()
    for s in sets:
        o = observability(robot, X, s, statics=True)
        full = ~o.rank_deficient
        pb = np.sqrt(np.mean(o.position_bound_m[full] ** 2))
        rb = np.sqrt(np.mean(o.orientation_bound_rad[full] ** 2))
        for st in (False, True, "default"):
            opts = {} if st == "default" else {"statics": st}
            est = cablepose.estimate(log, robot=robot, mode="dk", sensors=s, quiet=True, units="time=s", **opts)
            E = est[["x", "y", "z", "roll", "pitch", "yaw"]].to_numpy()
            has = np.isfinite(E).all(axis=1)
            if not has.any():
                print(f"{s:4s} statics={st!s:5s}: no row with a pose ({est['status'].iloc[0]})")
                continue
            ep, eo = ape(E[has], X[has])
            p, r = np.sqrt(np.mean(ep ** 2)), np.sqrt(np.mean(eo ** 2))
            print(f"{s:4s} statics={st!s:5s}: rows with a pose {has.mean():.3f}, RMS {100 * p:.3f} cm / "
                  f"{np.rad2deg(r):.3f} deg; statics bound {100 * pb:.3f} cm / {np.rad2deg(rb):.3f} deg "
                  f"({full.mean():.0%} of the poses full rank): ratio {p / pb:.2f}x / {r / rb:.2f}x", flush=True)
#: the regimes of the --statics-default case
DEFAULT_REGIMES = ("quasi-static gauss", "quasi-static realistic", "driven realistic", "swing realistic",
                   "swing realistic 1kHz ahrs100")


def _errors(est: pd.DataFrame, X: np.ndarray):
    E = est[["x", "y", "z", "roll", "pitch", "yaw"]].to_numpy()
    ep, eo = ape(E, X)
    has = np.isfinite(E).all(axis=1)
    sp = np.sqrt((est[["std_x", "std_y", "std_z"]].to_numpy() ** 2).sum(axis=1))
    so = np.sqrt((est[["std_roll", "std_pitch", "std_yaw"]].to_numpy() ** 2).sum(axis=1))
    solved = est["solved"].to_numpy().astype(bool)
    cover = ((ep <= 3 * sp) & (eo <= 3 * so))[solved].mean() if solved.any() else np.nan
    return ep, eo, has, solved, cover


def _pose_coverage(est: pd.DataFrame, X: np.ndarray) -> float:
    """3-std coverage over every row with a pose and a finite std (solved or not: the smoother's
    sl rows are all above ``--max-std``, so none is solved)."""
    ep, eo, has, _, _ = _errors(est, X)
    sp = np.sqrt((est[["std_x", "std_y", "std_z"]].to_numpy() ** 2).sum(axis=1))
    so = np.sqrt((est[["std_roll", "std_pitch", "std_yaw"]].to_numpy() ** 2).sum(axis=1))
    m = has & np.isfinite(sp) & np.isfinite(so)
    return float(((ep <= 3 * sp) & (eo <= 3 * so))[m].mean()) if m.any() else np.nan


def statics_rows_kept(log: Path, robot, sensors: str) -> tuple[int, float]:
    """The rows of ``log`` whose statics std (``statics_motion_sigmas`` of its ``sensors``'
    readings, before the fault detectors) is somewhere within ``MOTION_SKIP_RATIO`` of the declared
    one: the rows per-sample DK gives statics rows under ``statics = "auto"`` (the smoother keeps
    every row, these at nearly their declared weight). Returns (count, median of the rows' smallest
    std / declared)."""
    from cablepose.io.logs import read_log
    from cablepose.models.statics import statics_motion_sigmas, statics_rows_worth, statics_sigmas
    from cablepose.solvers.dk import measurement_matrix_mask

    lg = read_log(log, robot, units="time=s")
    Z = measurement_matrix_mask(robot, lg.measurements, sensors)
    S = statics_motion_sigmas(robot, lg.t, Z)
    with np.errstate(invalid="ignore"):
        ratio = np.min(S / statics_sigmas(robot), axis=1)
    return int(statics_rows_worth(robot, S).sum()), float(np.median(ratio))


def true_inertial_per_weight(robot, t: np.ndarray, xyz_rpy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(force (N,), moment (N,)) per unit weight of the inertial wrench at a simulated log's true
    poses, the bound ``statics_motion_sigmas`` estimates: |a_G| / |g| and (|r_G| |a_G| + I_max / m
    |alpha|) / |g|, from finite differences of the centre of mass and of the body rate."""
    from cablepose.models.lie import so3_log
    from cablepose.models.rotations import rotation_from_rpy
    from cablepose.models.statics import GRAVITY_MPS2

    g = float(np.linalg.norm(GRAVITY_MPS2))
    R = rotation_from_rpy(xyz_rpy[:, 3:])
    pG = xyz_rpy[:, :3] + R @ robot.center_of_mass_m
    a = np.gradient(np.gradient(pG, t, axis=0), t, axis=0)
    w = so3_log(np.einsum("nji,njk->nik", R[:-1], R[1:])) / np.diff(t)[:, None]  # body rate per interval
    w = np.vstack([w, w[-1:]])
    alpha = np.gradient(w, t, axis=0)
    i_over_m = float(np.max(np.linalg.eigvalsh(robot.inertia_kg_m2))) / robot.mass_kg
    an = np.linalg.norm(a, axis=1)
    return an / g, (float(np.linalg.norm(robot.center_of_mass_m)) * an + i_over_m * np.linalg.norm(alpha, axis=1)) / g


def statics_motion_check(logs, robot, sets) -> list[dict]:
    """The statics rows' motion bound against the truth of simulated logs (``--statics-motion``):
    per log and set, the rows per-sample DK keeps (``statics_rows_worth``), the median of the rows'
    smallest std / declared, the share of rows whose true inertial wrench is beyond 3x the declared
    std ("moving"), and the kept rows whose true inertial force or moment exceeds 3 times the std
    their statics rows carry (``under 3 std``: a statics row more confident than the motion allows)."""
    from cablepose.io.logs import read_log
    from cablepose.models.statics import statics_motion_sigmas, statics_rows_worth, statics_sigmas
    from cablepose.solvers.dk import measurement_matrix_mask

    base = statics_sigmas(robot)
    out = []
    print("| log | set | rows | kept | median std / declared | moving | kept and moving | kept, under 3 std (force / moment) |")
    print("|---|---|---|---|---|---|---|---|")
    for log in logs:
        lg = read_log(log, robot, units="time=s")
        f_in, m_in = true_inertial_per_weight(robot, lg.t, lg.ground_truth)
        moving = np.maximum(f_in / base[0], m_in / base[3]) > 3
        for sens in sets:
            S = statics_motion_sigmas(robot, lg.t, measurement_matrix_mask(robot, lg.measurements, sens))
            kept = statics_rows_worth(robot, S)
            with np.errstate(invalid="ignore"):
                med = float(np.median(np.min(S / base, axis=1)))
            uf = int((kept & (np.hypot(base[0], f_in) > 3 * S[:, 0])).sum())
            um = int((kept & (np.hypot(base[3], m_in) > 3 * S[:, 3])).sum())
            row = dict(log=Path(log).name, sensors=sens, rows=len(kept), kept=int(kept.sum()), median_ratio=med,
                       moving=float(moving.mean()), kept_moving=float((kept & moving).mean()), under_force=uf,
                       under_moment=um)
            out.append(row)
            print(f"| {row['log']} | {sens} | {row['rows']} | {row['kept']} | {med:.2f} | {row['moving']:.3f} | "
                  f"{row['kept_moving']:.3f} | {uf} / {um} |", flush=True)
    return out


def truth_statics(logs, robot) -> list[dict]:
    """The estimators' statics model (``models.statics.tensions_at``) at the truth of simulated
    quasi-static LOGs (``--truth-statics``): per cable the least-squares tension's range and the
    share of rows below 0, the largest wrench it leaves unbalanced (N, N m), and the largest
    difference to the log's true tensions (``gt_tau``, else ``tau``). A truth that is an
    equilibrium of the robot the estimators model has no negative tension and no residual."""
    from cablepose.models.statics import tensions_at

    rows = []
    for log in logs:
        d = pd.read_parquet(log) if str(log).endswith(".parquet") else pd.read_csv(log)
        X = d[GT].to_numpy()
        ok = np.isfinite(X).all(axis=1)
        tau, resid = tensions_at(robot, X[ok])
        n = tau.shape[1]
        cols = [f"gt_tau{i + 1}" for i in range(n)]
        cols = cols if all(c in d for c in cols) else [f"tau{i + 1}" for i in range(n)]
        logged = d[cols].to_numpy()[ok] if all(c in d for c in cols) else np.full_like(tau, np.nan)
        row = {"log": Path(log).name, "rows": int(ok.sum()),
               "resid_force_n": float(np.abs(resid[:, :3]).max()), "resid_moment_nm": float(np.abs(resid[:, 3:]).max()),
               "vs_log_n": float(np.nanmax(np.abs(tau - logged))) if np.isfinite(logged).any() else float("nan")}
        for i in range(n):
            row[f"tau{i + 1}_n"] = f"{tau[:, i].min():.3f} .. {tau[:, i].max():.3f}"
            row[f"tau{i + 1}_below0"] = float((tau[:, i] < -1e-6).mean())
        rows.append(row)
        print(" ".join(f"{k} {v:.3g}" if isinstance(v, float) else f"{k} {v}" for k, v in row.items()), flush=True)
    return rows


def statics_default(work: Path, robot, perturbed, regimes, sets, modes, perturbed_runs: bool = True) -> list[dict]:
    """The default options (statics auto) against --no-statics per regime, mode and set (item 9)."""
    out = []
    print("| regime | mode | set | statics rows (median std / declared) | off cm / deg | auto cm / deg | auto / off "
          "| max off -> auto cm / deg | auto, +2% / 5 mm | its / off | coverage off / auto / +2% (rows with a pose: off "
          "/ auto) | solved off / auto "
          "| seconds off / auto |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for name in regimes:
        log = make_log(work, name, False)
        X = pd.read_parquet(log)[GT].to_numpy()
        for mode in modes:
            for s in sets:
                kept, med = statics_rows_kept(log, robot, s)
                runs = {}
                variants = [("off", robot, {"statics": False}), ("auto", robot, {})]
                if perturbed_runs:
                    variants.append(("perturbed", perturbed, {}))
                for label, r, opts in variants:
                    t0 = time.perf_counter()
                    est = cablepose.estimate(log, robot=r, mode=mode, sensors=s, quiet=True, units="time=s", **opts)
                    runs[label] = (*_errors(est, X), time.perf_counter() - t0, _pose_coverage(est, X))
                if not perturbed_runs:  # not run: NaN figures
                    none = np.full(len(X), np.nan)
                    runs["perturbed"] = (none, none, runs["auto"][2], none, np.nan, np.nan, np.nan)
                common = runs["off"][2] & runs["auto"][2] & runs["perturbed"][2]
                row = dict(regime=name, mode=mode, sensors=s, rows=len(X), common=common.mean(), statics_rows=kept,
                           statics_std_ratio_median=med)
                for label, v in runs.items():
                    ep, eo = v[0][common], v[1][common]
                    row.update({f"{label}_pos_cm": 100 * ep.mean() if common.any() else np.nan,
                                f"{label}_rot_deg": np.rad2deg(eo.mean()) if common.any() else np.nan,
                                f"{label}_pos_max_cm": 100 * ep.max() if common.any() else np.nan,
                                f"{label}_rot_max_deg": np.rad2deg(eo.max()) if common.any() else np.nan,
                                f"{label}_cover": v[4], f"{label}_solved": np.mean(v[3]), f"{label}_s": v[5],
                                f"{label}_cover_pose": v[6]})
                for label in ("auto", "perturbed"):
                    row[f"{label}_pos_ratio"] = row[f"{label}_pos_cm"] / row["off_pos_cm"]
                    row[f"{label}_rot_ratio"] = row[f"{label}_rot_deg"] / row["off_rot_deg"]
                out.append(row)
                print(f"| {name} | {mode} | {s} | {kept} of {len(X)} ({med:.2f}) | "
                      f"{row['off_pos_cm']:.3f} / {row['off_rot_deg']:.3f} | "
                      f"{row['auto_pos_cm']:.3f} / {row['auto_rot_deg']:.3f} | "
                      f"{row['auto_pos_ratio']:.3f} / {row['auto_rot_ratio']:.3f} | "
                      f"{row['off_pos_max_cm']:.2f} / {row['off_rot_max_deg']:.2f} -> "
                      f"{row['auto_pos_max_cm']:.2f} / {row['auto_rot_max_deg']:.2f} | "
                      f"{row['perturbed_pos_cm']:.3f} / {row['perturbed_rot_deg']:.3f} | "
                      f"{row['perturbed_pos_ratio']:.3f} / {row['perturbed_rot_ratio']:.3f} | "
                      f"{row['off_cover']:.3f} / {row['auto_cover']:.3f} / {row['perturbed_cover']:.3f} "
                      f"({row['off_cover_pose']:.3f} / {row['auto_cover_pose']:.3f}) | "
                      f"{row['off_solved']:.3f} / {row['auto_solved']:.3f} | "
                      f"{row['off_s']:.1f} / {row['auto_s']:.1f} |", flush=True)
    return out


#: the regimes of the --tensions case (``REGIMES`` names) and the extra decimation of each log
TENSION_REGIMES = {"quasi-static realistic": 1, "driven realistic": 2, "swing realistic": 2}
#: the simulated load cells of the --tensions case (a robot file's [tensions] table)
LOADCELL = {"std_n": 0.5, "delay_s": 0.005, "offsets_n": [0.4, -0.3, 0.2, -0.5]}


#: --undeclared-offsets: the load cells' offsets in the log, absent from the estimator's robot file
UNDECLARED_OFFSETS_N = (3.0, -2.0, 1.5, -2.5)


def loadcell_robot(work: Path, filter_hz: float, offsets_n=None) -> Path:
    """The shipped robot file with a [tensions] table (``LOADCELL``, ``filter_hz``; ``offsets_n``
    instead of LOADCELL's)."""
    from cablepose.models.robot import default_robot_path

    offsets_n = LOADCELL["offsets_n"] if offsets_n is None else offsets_n
    tag = "" if offsets_n == LOADCELL["offsets_n"] else "_off" + "_".join(f"{v:g}" for v in offsets_n)
    path = work / f"robot_loadcell_{filter_hz:g}hz{tag}.toml"
    offs = ", ".join(f"{v:g}" for v in offsets_n)
    path.write_text(default_robot_path().read_text() + f"""
[tensions]
std_n = {LOADCELL['std_n']}
filter_hz = {filter_hz}
delay_s = {LOADCELL['delay_s']}
offsets_n = [{offs}]
""")
    return path


def tension_log(work: Path, name: str, robot_file: Path, every: int) -> Path:
    """The regime's log (``make_log``) with load-cell readings in tau1..n and the true tensions in
    gt_tau1..n (every ``every``-th row after the filter ran on the whole log)."""
    from cablepose.sim.errors import load_errors
    from cablepose.sim.tensions import tension_readings

    out = work / (name.replace(" ", "_") + f".{robot_file.stem}.x{every}.parquet")
    if out.exists():
        return out
    args, step, first = REGIMES[name]
    raw = work / (name.replace(" ", "_") + ".raw.parquet")
    make_log(work, name, False)
    d = pd.read_parquet(raw)
    if first:
        d = d.iloc[:first]
    r = load_robot(robot_file)
    tau_cols = [f"tau{i + 1}" for i in range(r.n_cables)]
    true = d[tau_cols].to_numpy()
    seed = int(args[args.index("--seed") + 1]) if "--seed" in args else 0
    meas = tension_readings(r, d["t"].to_numpy(), true, load_errors(r, "realistic"), seed)
    d = d.copy()
    d[tau_cols] = meas
    for i, c in enumerate(tau_cols):
        d[f"gt_{c}"] = true[:, i]
    d = d.iloc[::step * every].reset_index(drop=True)
    d.to_parquet(out)
    return out


def tension_run(log: Path, robot, mode: str, sensors: str, tensions: bool) -> dict:
    d = pd.read_parquet(log)
    t0 = time.perf_counter()
    est = cablepose.estimate(log, robot=robot, mode=mode, sensors=sensors, tensions=tensions, quiet=True)
    elapsed = time.perf_counter() - t0
    X = d[GT].to_numpy()
    E = est[["x", "y", "z", "roll", "pitch", "yaw"]].to_numpy()
    ep, eo = ape(E, X)
    ok = est["solved"].fillna(False).astype(bool).to_numpy()
    sp = np.sqrt((est[["std_x", "std_y", "std_z"]].to_numpy() ** 2).sum(axis=1))
    so = np.sqrt((est[["std_roll", "std_pitch", "std_yaw"]].to_numpy() ** 2).sum(axis=1))
    flags = est["flags"].fillna("").astype(str)
    G = d[[c for c in d.columns if c.startswith("gt_tau")]].to_numpy()
    slack = (G <= 0).any(axis=1)
    flagged = flags.str.contains("slack:").to_numpy()
    out = dict(rows=len(d), solved=ok.mean(), seconds=elapsed, slack_rows=int(slack.sum()),
               slack_recall=flagged[slack].mean() if slack.any() else np.nan,
               slack_precision=slack[flagged].mean() if flagged.any() else np.nan,
               conflict_share=flags.str.contains("tensions_conflict").mean(),
               ok_beyond_5=int(((ep > 0.05) | (eo > np.deg2rad(5)))[ok].sum()))
    # solved rows without the imprecise flag (status ok: their std is within --max-std): the
    # solved means above include imprecise rows whose std covers tens of degrees
    conf = ok & ~flags.str.contains("imprecise").to_numpy()
    out.update(confident_share=conf.mean(), confident_beyond_5=int(((ep > 0.05) | (eo > np.deg2rad(5)))[conf].sum()))
    if conf.any():
        out.update(conf_pos_mean_cm=100 * ep[conf].mean(), conf_rot_mean_deg=np.rad2deg(eo[conf].mean()))
    if ok.any():
        out.update(pos_mean_cm=100 * ep[ok].mean(), pos_max_cm=100 * ep[ok].max(),
                   rot_mean_deg=np.rad2deg(eo[ok].mean()), rot_max_deg=np.rad2deg(eo[ok].max()),
                   coverage_3std=((ep <= 3 * sp) & (eo <= 3 * so))[ok].mean())
    has = np.isfinite(E).all(axis=1)
    if has.any():  # the rows with a pose (a smoother's sl rows are rarely "solved")
        out.update(pose_share=has.mean(), pose_pos_mean_cm=100 * ep[has].mean(),
                   pose_rot_mean_deg=np.rad2deg(eo[has].mean()))
    return out


def slack_table(work: Path) -> list[str]:
    """Slack-row recall / precision of the compensated load-cell readings (the estimator's rule,
    ``cablepose.solvers.dk.apply_slack`` after ``tension_stream``) on the full-rate swing, per
    threshold and load-cell filter (no solve: the rule needs only the tensions)."""
    from cablepose.models.tension_balance import tension_stream
    from cablepose.sim.errors import load_errors
    from cablepose.sim.tensions import tension_readings

    make_log(work, "swing realistic", False)
    d = pd.read_parquet(work / "swing_realistic.raw.parquet")
    t = d["t"].to_numpy()
    G = d[[f"tau{i}" for i in range(1, 5)]].to_numpy()
    truth = (G <= 0).any(axis=1)
    lines = [f"swing: {len(d)} rows, {truth.mean():.2%} with a slack cable (true tension 0); recall / precision",
             "| threshold | " + " | ".join(f"{fc:g} Hz load cell" if fc else "unfiltered" for fc in (0.0, 4.0)) + " |",
             "|---|---|---|"]
    cols = {}
    for fc in (0.0, 4.0):
        r = load_robot(loadcell_robot(work, fc))
        C, _ = tension_stream(r, t, tension_readings(r, t, G, load_errors(r, "realistic"), 4))
        cols[fc] = C
    for thr in (1.0, 2.0, 5.0, 10.0, 15.0, 20.0):
        cells = []
        for fc in (0.0, 4.0):
            f = (cols[fc] < thr).any(axis=1)
            cells.append(f"{f[truth].mean():.3f} / {truth[f].mean() if f.any() else np.nan:.3f} ({f.mean():.1%} flagged)")
        lines.append(f"| {thr:g} N | " + " | ".join(cells) + " |")
    return lines


#: the --slack-detect logs (``REGIMES`` names, read at their full rate) and their seeds' base
SLACK_LOGS = {"swing 100 Hz": "swing realistic", "swing 1 kHz": "swing realistic 1kHz ahrs100",
              "driven 100 Hz": "driven realistic", "quasi-static": "quasi-static realistic"}


def slack_detect(work: Path, seeds: int = 3, logs=tuple(SLACK_LOGS)) -> list[str]:
    """The slack rule (``cablepose.solvers.slack.detect_slack``) against the old one (the
    compensated stream of ``tension_stream`` below ``slack_tension_n``), per log at its full rate,
    unfiltered and 4 Hz load cells (``LOADCELL``), ``seeds`` load-cell noise draws (the motion is
    the same). Truth: a true tension <= 0. Per row (any cable): recall, precision, precision
    against "a true tension below slack_tension_n" (near slack), the share of the rows without a
    slack cable that are flagged (false rate) and of the rows whose cables are all at or above
    slack_tension_n (false rate, taut), and the share of rows whose readings are dropped."""
    from cablepose.models.tension_balance import tension_stream
    from cablepose.sim.errors import load_errors
    from cablepose.sim.tensions import tension_readings
    from cablepose.solvers.slack import detect_slack

    lines = ["| log | load cell | rule | recall | precision | precision (near slack) | false rate | false rate (taut) "
             "| rows dropped |", "|---|---|---|---|---|---|---|---|---|"]
    for label in logs:
        name = SLACK_LOGS[label]
        make_log(work, name, False)
        d = pd.read_parquet(work / (name.replace(" ", "_") + ".raw.parquet"))
        t = d["t"].to_numpy()
        G = d[[f"tau{i}" for i in range(1, 5)]].to_numpy()
        args = REGIMES[name][0]
        seed0 = int(args[args.index("--seed") + 1])
        for fc in (0.0, 4.0):
            r = load_robot(loadcell_robot(work, fc))
            thr = r.slack_tension_n
            truth, near = (G <= 0).any(axis=1), (G < thr).any(axis=1)
            acc: dict = {"old": [], "new": []}
            for k in range(seeds):
                raw = tension_readings(r, t, G, load_errors(r, "realistic"), seed0 + 100 * k)
                old = (tension_stream(r, t, raw)[0] < thr).any(axis=1)
                det = detect_slack(r, t, raw)
                for rule, f, drop in (("old", old, old), ("new", det.suspected.any(axis=1), det.drop.any(axis=1))):
                    acc[rule].append((f[truth].mean() if truth.any() else np.nan, truth[f].mean() if f.any() else np.nan,
                                      near[f].mean() if f.any() else np.nan, f[~truth].mean(), f[~near].mean(),
                                      drop.mean()))
            for rule in ("old", "new"):
                a = np.array(acc[rule])
                cells = [f"{np.nanmin(a[:, j]):.3f}-{np.nanmax(a[:, j]):.3f}" for j in range(6)]
                lines.append(f"| {label} ({len(d)} rows, {truth.mean():.2%} slack) | "
                             f"{'unfiltered' if fc == 0 else f'{fc:g} Hz'} | {rule} | " + " | ".join(cells) + " |")
                print(lines[-1], flush=True)
    return lines


def slack_e2e(work: Path) -> list[str]:
    """The slack flags of the estimate table (``cablepose.estimate(..., mode="dk", sensors="sli",
    slack=True)``) on the full-rate swing with load-cell readings: 100 Hz with an unfiltered and a
    4 Hz cell, 1 kHz (AHRS 100 Hz) with a 4 Hz cell; recall / precision of the rows flagged
    ``slack:``, status-ok rows (solved, not imprecise) beyond 5 cm / 5 deg, rows with dropped
    readings, seconds."""
    lines = []
    for name, fc in (("swing realistic", 0.0), ("swing realistic", 4.0), ("swing realistic 1kHz ahrs100", 4.0)):
        rfile = loadcell_robot(work, fc)
        r = load_robot(rfile)
        log = tension_log(work, name, rfile, 1)
        d = pd.read_parquet(log)
        if REGIMES[name][2]:  # tension_log keeps the regime's first rows: the whole run here
            from cablepose.sim.errors import load_errors
            from cablepose.sim.tensions import tension_readings

            d = pd.read_parquet(work / (name.replace(" ", "_") + ".raw.parquet"))
            G = d[[f"tau{i}" for i in range(1, 5)]].to_numpy()
            args = REGIMES[name][0]
            raw = tension_readings(r, d["t"].to_numpy(), G, load_errors(r, "realistic"),
                                   int(args[args.index("--seed") + 1]))
            d[[f"tau{i}" for i in range(1, 5)]] = raw
            for i in range(4):
                d[f"gt_tau{i + 1}"] = G[:, i]
            log = work / (name.replace(" ", "_") + f".{rfile.stem}.full.parquet")
            d.to_parquet(log)
        truth = (d[[f"gt_tau{i}" for i in range(1, 5)]].to_numpy() <= 0).any(axis=1)
        t0 = time.perf_counter()
        est = cablepose.estimate(log, robot=r, mode="dk", sensors="sli", slack=True, quiet=True)
        sec = time.perf_counter() - t0
        fl = est["flags"].fillna("").astype(str)
        f = fl.str.contains("slack:").to_numpy()
        ep, eo = ape(est[["x", "y", "z", "roll", "pitch", "yaw"]].to_numpy(), d[GT].to_numpy())
        ok = est["solved"].fillna(False).astype(bool).to_numpy() & ~fl.str.contains("imprecise").to_numpy()
        lines.append(f"{name}, {'unfiltered' if fc == 0 else f'{fc:g} Hz'} load cell: {len(d)} rows, slack rows flagged "
                     f"{f[truth].mean():.3f}, precision {truth[f].mean():.3f}, status-ok rows beyond 5 cm / 5 deg "
                     f"{int(((ep > 0.05) | (eo > np.deg2rad(5)))[ok].sum())}, rows with dropped readings "
                     f"{fl.str.contains('slack:l').mean():.3f}, {sec:.0f} s")
        print(lines[-1], flush=True)
    return lines


def tensions_bench(work: Path, regimes, sets, modes, filter_hz: float, every_extra: int = 1,
                   exact: bool = True, undeclared: bool = False) -> list[dict]:
    """The ``--tensions`` case (module docstring, item 6). ``undeclared``: the log's load cells
    have ``UNDECLARED_OFFSETS_N`` and the estimator's robot file declares none."""
    work.mkdir(parents=True, exist_ok=True)
    rfile = loadcell_robot(work, filter_hz, list(UNDECLARED_OFFSETS_N) if undeclared else None)
    exact_robot = load_robot(rfile)
    if undeclared:
        exact_robot = dataclasses.replace(exact_robot, tension_offsets_n=None)
    perturbed = dataclasses.replace(exact_robot, mass_kg=1.02 * exact_robot.mass_kg,
                                    center_of_mass_m=exact_robot.center_of_mass_m + np.array([0.003, 0.004, 0.0]))
    rows = []
    for name in regimes:
        log = tension_log(work, name, rfile, TENSION_REGIMES.get(name, 1) * every_extra)
        for mode in modes:
            for s in sets:
                variants = [("without", perturbed, False), ("tensions perturbed", perturbed, True)]
                if exact:
                    variants.append(("tensions exact", exact_robot, True))
                for label, r, use in variants:
                    res = tension_run(log, r, mode, s, use)
                    res.update(regime=name, mode=mode, sensors=s, physics=label, loadcell_hz=filter_hz)
                    rows.append(res)
                    print(f"{name:24s} {mode:6s} {s:4s} {label:18s} rows {res['rows']} solved {res['solved']:.3f} "
                          f"mean {res.get('pos_mean_cm', np.nan):.3f} cm / {res.get('rot_mean_deg', np.nan):.3f} deg, "
                          f"max {res.get('pos_max_cm', np.nan):.2f} / {res.get('rot_max_deg', np.nan):.2f}, "
                          f"cover {res.get('coverage_3std', np.nan):.3f}, ok>5 {res['ok_beyond_5']}, "
                          f"pose rows {res.get('pose_share', np.nan):.3f}: {res.get('pose_pos_mean_cm', np.nan):.3f} cm / "
                          f"{res.get('pose_rot_mean_deg', np.nan):.3f} deg, "
                          f"status ok {res['confident_share']:.3f}: {res.get('conf_pos_mean_cm', np.nan):.3f} cm / "
                          f"{res.get('conf_rot_mean_deg', np.nan):.3f} deg, >5 {res['confident_beyond_5']}, "
                          f"slack rows {res['slack_rows']} recall {res['slack_recall']:.3f} "
                          f"precision {res['slack_precision']:.3f}, conflict {res['conflict_share']:.3f}, "
                          f"{res['seconds']:.1f} s", flush=True)
    return rows


#: --tension-calibration: regime -> simulate options (no seed), 20 s realistic logs and the raster
TCAL_REGIMES = {
    "quasi-static raster": "--samples 1000 --errors realistic",
    "quasi-static 20 s": "--duration 20 --errors realistic",
    "driven 100 Hz": "--dynamics --rate 100 --duration 20 --errors realistic",
    "swing 100 Hz": "--trajectory swing --rate 100 --duration 20 --errors realistic",
    "swing 1 kHz ahrs100": "--trajectory swing --rate 1000 --duration 20 --ahrs-rate 100 --errors realistic",
}


TCAL_DELAY_REGIMES = dict(TCAL_REGIMES)
TCAL_DELAY_REGIMES["driven 1 kHz ahrs100"] = "--dynamics --rate 1000 --duration 20 --ahrs-rate 100 --errors realistic"
#: a quasi-static log whose cables stay taut (the 20 s quasi-static log above has a cable below
#: 5 N throughout): 20 s of the eq. 18 path at 100 Hz from t = 2550 s, built here (not a CLI regime)
TCAL_DELAY_REGIMES["quasi-static taut 100 Hz"] = None
QS_TAUT_START_S = 2550.0


def _delay_log(work: Path, name: str, rfile: Path, robot, seed: int):
    """(t, readings, true tensions) of one ``--delays`` regime's log (simulated once, kept in ``work``)."""
    from cablepose.cli import main as cli_main
    from cablepose.io import read_log

    log_path = work / f"tcal_{name.replace(' ', '_')}_{seed}.parquet"
    n = robot.n_cables
    if TCAL_DELAY_REGIMES[name] is None:
        from cablepose.io.logs import log_frame
        from cablepose.sim.errors import load_errors
        from cablepose.sim.simulate import simulate
        from cablepose.sim.trajectories import Trajectory, paper_trajectory

        if not log_path.exists():
            tr = paper_trajectory(rate_hz=100.0)
            k0 = int(round(QS_TAUT_START_S * 100.0))
            seg = slice(k0, k0 + 2001)
            part = Trajectory(np.asarray(tr.t[seg], dtype=float) - float(tr.t[k0]), tr.controlled[seg], {})
            sim = simulate(dataclasses.replace(robot, tension_std_n=None), part, load_errors(robot, "realistic"), seed=seed)
            log_frame(robot, sim.t, sim.measurements, sim.tensions_n, sim.truth).to_parquet(log_path)
        log = read_log(log_path, robot)
        return log.t, log.measurements, log.tensions_n  # the true tensions (no load-cell model in it)
    if not log_path.exists():
        assert cli_main(["simulate", "--robot", str(rfile), *TCAL_DELAY_REGIMES[name].split(), "--seed", str(seed),
                         "--quiet", "--out", str(log_path)]) == 0
    d = pd.read_parquet(log_path)
    log = read_log(log_path, robot)
    return log.t, log.measurements, d[[f"gt_tau{i + 1}" for i in range(n)]].to_numpy()


def tension_delay_calibration(work: Path, regimes, seeds: int, draws: int, delays_ms,
                              declared_filter_hz: float = 4.0) -> list[dict]:
    """Item 10 of the module docstring, ``--delays``: the tensions group's delay (the load cells
    have a 4 Hz filter; the estimator's robot file declares ``declared_filter_hz``)."""
    from cablepose.calibration.params import Calibration, default_prior
    from cablepose.calibration.selfcal import tension_delay_group, tension_delay_poses
    from cablepose.sim.errors import load_errors
    from cablepose.sim.tensions import tension_readings

    work.mkdir(parents=True, exist_ok=True)
    rfile = loadcell_robot(work, 4.0, [0.0, 0.0, 0.0, 0.0])
    truth_robot = dataclasses.replace(load_robot(rfile), tension_delay_s=0.0)
    robot = dataclasses.replace(truth_robot, tension_filter_hz=float(declared_filter_hz))
    n = robot.n_cables
    errs = load_errors(robot, "realistic")
    rows = []
    for name in regimes:
        cells = []
        for seed in range(seeds):
            t, Z, true_tau = _delay_log(work, name, rfile, robot, seed)
            block = max(1.0, float(t[-1] - t[0]) / 16.0)
            prior = default_prior(robot)
            cal0 = Calibration(n, prior.prior_value.copy(), prior.prior_std.copy(), np.zeros(3 * n + 5, bool),
                               prior.prior_value.copy(), prior.prior_std.copy(), {})
            t0 = time.perf_counter()
            quasi = t.size < 20 or float(np.median(np.diff(t))) > 0.05
            X = None if quasi else tension_delay_poses(robot, t, Z, "sli", cal0)
            sm_sec = time.perf_counter() - t0
            for dms in delays_ms:
                cell = dataclasses.replace(truth_robot, tension_delay_s=1e-3 * float(dms))
                for k in range(draws):
                    raw = tension_readings(cell, t, true_tau, errs, seed=1000 * seed + 10 * k + int(dms))
                    t0 = time.perf_counter()
                    td = tension_delay_group(robot, t, Z, "sli", cal0, raw, block, poses=X)
                    sec = time.perf_counter() - t0
                    err_ms = 1e3 * (td.delay_s - 1e-3 * float(dms))
                    row = dict(regime=name, seed=seed, draw=k, true_ms=float(dms), declared_filter_hz=declared_filter_hz,
                               applied=td.applied,
                               est_ms=1e3 * td.delay_s, std_ms=1e3 * td.std_s, err_ms=err_ms,
                               within3=bool(abs(err_ms) <= 3e3 * td.std_s) if np.isfinite(err_ms) else False,
                               heldout_t=td.heldout_t, rows_used=td.rows, seconds=sec, smoother_seconds=sm_sec,
                               reason=td.reason)
                    cells.append(row)
                    rows.append(row)
                    print(f"{name:22s} seed {seed} draw {k} true {dms:>4} ms: est {row['est_ms']:7.2f} +- "
                          f"{row['std_ms']:5.2f} ms applied {td.applied!s:5s} within3 {row['within3']!s:5s} "
                          f"t {td.heldout_t:5.2f} rows {td.rows} {sec:.1f} s (smoother {sm_sec:.1f} s): "
                          f"{td.reason[:80]}", flush=True)
        c = pd.DataFrame(cells)
        for dms in delays_ms:
            v = c[c.true_ms == float(dms)]
            ap_ = v[v.applied]
            print(f"## {name}, true delay {dms} ms (declared 0; 4 Hz filter, {declared_filter_hz:g} Hz declared): runs "
                  f"{len(v)}, applied "
                  f"{int(v.applied.sum())}, within 3 std (applied) "
                  f"{ap_.within3.mean() if len(ap_) else float('nan'):.2f}, all estimates {v.within3.mean():.2f}; "
                  f"|err| applied {ap_.err_ms.abs().mean() if len(ap_) else float('nan'):.2f} ms (max "
                  f"{ap_.err_ms.abs().max() if len(ap_) else float('nan'):.2f}), std applied "
                  f"{ap_.std_ms.mean() if len(ap_) else float('nan'):.2f} ms", flush=True)
    return rows


def tension_calibration(work: Path, regimes, seeds: int, draws: int, e2e: bool, e2e_seeds: int = 1) -> list[dict]:
    """Item 10 of the module docstring."""
    from cablepose.calibration.params import Calibration, default_prior
    from cablepose.calibration.selfcal import tension_group
    from cablepose.calibration.tension_offsets import robot_with_calibrated_tensions
    from cablepose.cli import main as cli_main
    from cablepose.io import read_log
    from cablepose.sim.errors import load_errors
    from cablepose.sim.tensions import tension_readings

    work.mkdir(parents=True, exist_ok=True)
    rfile = loadcell_robot(work, 4.0, [0.0, 0.0, 0.0, 0.0])
    robot = load_robot(rfile)
    n = robot.n_cables
    errs = load_errors(robot, "realistic")
    rows = []
    for name in regimes:
        opts = TCAL_REGIMES[name].split()
        cells = []
        for seed in range(seeds):
            log_path = work / f"tcal_{name.replace(' ', '_')}_{seed}.parquet"
            if not log_path.exists():
                assert cli_main(["simulate", "--robot", str(rfile), *opts, "--seed", str(seed), "--quiet",
                                 "--out", str(log_path)]) == 0
            d = pd.read_parquet(log_path)
            log = read_log(log_path, robot)
            true_tau = d[[f"gt_tau{i + 1}" for i in range(n)]].to_numpy()
            t = log.t
            duration = float(t[-1] - t[0])
            prior = default_prior(robot)
            cal0 = Calibration(n, prior.prior_value.copy(), prior.prior_std.copy(), np.zeros(3 * n + 5, bool),
                               prior.prior_value.copy(), prior.prior_std.copy(), {})
            for k in range(draws):
                rng = np.random.default_rng([seed, k, 2121])
                for variant in ("offsets", "none"):
                    true_o = (rng.uniform(1.5, 3.0, n) * rng.choice([-1.0, 1.0], n) if variant == "offsets"
                              else np.zeros(n))
                    cell = dataclasses.replace(robot, tension_offsets_n=true_o)
                    raw = tension_readings(cell, t, true_tau, errs, seed=1000 * seed + 10 * k + (variant == "none"))
                    t0 = time.perf_counter()
                    tc = tension_group(robot, t, log.measurements, "sli", cal0, raw, max(1.0, duration / 16.0))
                    sec = time.perf_counter() - t0
                    err = tc.offsets_n - true_o
                    row = dict(regime=name, seed=seed, draw=k, variant=variant, applied=tc.applied,
                               within3=bool(np.all(np.abs(err) <= 3 * tc.std_n)) if np.isfinite(err).all() else False,
                               err_abs_mean_n=float(np.nanmean(np.abs(err))), std_mean_n=float(np.nanmean(tc.std_n)),
                               heldout_t=tc.heldout_t, kappa=tc.pose_noise_scale, rows_used=tc.rows, seconds=sec,
                               reason=tc.reason, true=np.round(true_o, 2).tolist(),
                               est=np.round(tc.offsets_n, 2).tolist(), std=np.round(tc.std_n, 2).tolist())
                    if e2e and variant == "offsets" and k == 0 and seed < e2e_seeds and "1 kHz" not in name:
                        tmp = work / "tcal_e2e.parquet"
                        d2 = d.copy()
                        d2[[f"tau{i + 1}" for i in range(n)]] = raw
                        d2.to_parquet(tmp)
                        calib = robot_with_calibrated_tensions(robot, _CalInfo(tc))
                        for lab, r_, use in (("without", robot, False), ("undeclared", robot, True),
                                             ("calibrated", calib, True),
                                             ("true", dataclasses.replace(robot, tension_offsets_n=true_o), True)):
                            res = tension_run(tmp, r_, "dk", "sli", use)
                            row[f"e2e_{lab}_pos_cm"] = res.get("pose_pos_mean_cm", np.nan)
                            row[f"e2e_{lab}_rot_deg"] = res.get("pose_rot_mean_deg", np.nan)
                    cells.append(row)
                    rows.append(row)
                    print(f"{name:20s} seed {seed} draw {k} {variant:7s} applied {tc.applied!s:5s} "
                          f"within3 {row['within3']!s:5s} |err| {row['err_abs_mean_n']:.2f} N std {row['std_mean_n']:.2f} "
                          f"t {tc.heldout_t:.2f} kappa {tc.pose_noise_scale:.3g} rows {tc.rows} {sec:.1f} s "
                          f"est {row['est']} true {row['true']}: {tc.reason[:90]}", flush=True)
                    if "e2e_without_pos_cm" in row:
                        print("   e2e dk sli " + ", ".join(f"{lab} {row[f'e2e_{lab}_pos_cm']:.3f} cm / "
                                                         f"{row[f'e2e_{lab}_rot_deg']:.3f} deg"
                                                         for lab in ("without", "undeclared", "calibrated", "true")),
                              flush=True)
        c = pd.DataFrame(cells)
        for variant in ("offsets", "none"):
            v = c[c.variant == variant]
            ap_ = v[v.applied]
            print(f"## {name} {variant}: runs {len(v)}, applied {int(v.applied.sum())}, within 3 std: applied "
                  f"{ap_.within3.mean() if len(ap_) else float('nan'):.2f}, all estimates {v.within3.mean():.2f}; "
                  f"|err| applied {ap_.err_abs_mean_n.mean() if len(ap_) else float('nan'):.2f} N, "
                  f"std {v.std_mean_n.mean():.2f} N, {v.seconds.mean():.1f} s per run", flush=True)
    return rows


class _CalInfo:
    """A calibration-like holder of one tensions group result (``info['tension_offsets']``)."""

    def __init__(self, tc):
        self.info = {"tension_offsets": {"value": tc.value().tolist(), "estimated": [bool(tc.applied)] * tc.prior_n.size}}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="every 4th row of each log, sets sli and sl, dk only")
    ap.add_argument("--work", type=Path, default=Path("physics_factors_work"), help="folder for the simulated logs")
    ap.add_argument("--csv", type=Path, default=None, help="write every run's figures here")
    ap.add_argument("--regimes", nargs="*", default=list(REGIMES), help="subset of the regimes")
    ap.add_argument("--no-bounds", action="store_true")
    ap.add_argument("--speed", type=Path, nargs="+", default=None, metavar="LOG",
                    help="only time estimate --mode dk with the default statics rows (auto) against --no-statics on "
                         "each LOG: paired, interleaved, the pipeline's stages and the whole command")
    ap.add_argument("--repeats", type=int, default=3, help="with --speed: pairs per log and set")
    ap.add_argument("--no-command", action="store_true", help="with --speed: skip the whole-command (fresh process) runs")
    ap.add_argument("--rev", default=None, help="with --speed, --statics-default or --statics-motion: run the package "
                                               "of this git revision instead (exported, as bench_command.py's baseline)")
    ap.add_argument("--dynamics", type=Path, default=None, metavar="LOG",
                    help="only the smoother without / with the dynamics factor on LOG (a simulated log with gt_ columns)")
    ap.add_argument("--smoother-statics", type=Path, default=None, metavar="LOG",
                    help="only mode smooth without / with the statics factor on LOG (quasi-static)")
    ap.add_argument("--dynamics-bound", type=Path, default=None, metavar="LOG",
                    help="only the dynamics model at the simulated swing's true states and its bound (LOG: that swing)")
    ap.add_argument("--statics-ratio", type=Path, default=None, metavar="LOG",
                    help="only DK without / with statics on a quasi-static LOG against the statics bound")
    ap.add_argument("--first", type=int, default=None, help="with --dynamics: the first rows of LOG only")
    ap.add_argument("--com-axes", default=None,
                    help="with --dynamics: the centre-of-mass offset's components estimated (default xy; xyz: before)")
    ap.add_argument("--no-fixed", action="store_true",
                    help="with --dynamics: skip the arms with the centre of mass fixed at the file's (half the runs)")
    ap.add_argument("--sets", default="sli,li,sl", help="with --dynamics: sensor sets (comma-separated)")
    ap.add_argument("--tensions", action="store_true",
                    help="only the measured-tension case (item 6 of the module docstring)")
    ap.add_argument("--modes", default="dk,smooth", help="with --tensions: modes (comma-separated)")
    ap.add_argument("--loadcell-hz", type=float, default=4.0,
                    help="with --tensions: the simulated load cells' first-order filter (Hz; 0: none)")
    ap.add_argument("--every-extra", type=int, default=1, help="with --tensions: keep every k-th row more")
    ap.add_argument("--no-exact", action="store_true", help="with --tensions: skip the exact-mass-model runs")
    ap.add_argument("--undeclared-offsets", action="store_true",
                    help="with --tensions: load-cell offsets of a few N in the log, none declared to the estimator")
    ap.add_argument("--statics-default", action="store_true",
                    help="only the default options (statics auto) against --no-statics on every regime (item 9); "
                         "--regimes rates: the 20 s logs at 100 Hz and 1 kHz (RATE_REGIMES)")
    ap.add_argument("--statics-motion", type=Path, nargs="+", default=None, metavar="LOG",
                    help="only the statics rows' motion bound against the truth of simulated LOGs (gt_ columns)")
    ap.add_argument("--truth-statics", type=Path, nargs="+", default=None, metavar="LOG",
                    help="only the estimators' statics model at the truth of simulated LOGs: least-squares tensions "
                         "(range, share below 0), the wrench left unbalanced, the difference to the log's tensions")
    ap.add_argument("--no-perturbed", action="store_true",
                    help="with --statics-default: skip the runs on the +2%% / 5 mm robot file")
    ap.add_argument("--slack-table", action="store_true",
                    help="only the slack rule's recall / precision per threshold on the full-rate swing")
    ap.add_argument("--slack-detect", action="store_true",
                    help="only the slack detector against the old rule: swing 100 Hz / 1 kHz, driven, quasi-static, "
                         "unfiltered and 4 Hz load cells, --seeds noise draws")
    ap.add_argument("--seeds", type=int, default=3, help="with --slack-detect: load-cell noise draws per log")
    ap.add_argument("--slack-e2e", action="store_true",
                    help="only the estimate table's slack flags (dk sli --slack) on the full-rate swing")
    ap.add_argument("--tension-calibration", action="store_true",
                    help="only the tensions calibration group on 20 s realistic logs and the raster (item 10)")
    ap.add_argument("--draws", type=int, default=2, help="with --tension-calibration: load-cell draws per log")
    ap.add_argument("--e2e", action="store_true",
                    help="with --tension-calibration: also dk sli --tensions with the calibrated offsets")
    ap.add_argument("--e2e-seeds", type=int, default=1, help="with --e2e: on the first K seeds of each regime")
    ap.add_argument("--declared-filter-hz", type=float, default=4.0,
                    help="with --delays: the estimator's declared load-cell filter (the cells have 4 Hz)")
    ap.add_argument("--delays", default=None,
                    help="with --tension-calibration: the delay part instead, these true delays (ms, comma-separated)")
    a = ap.parse_args(argv)
    if a.tension_calibration and a.delays:
        regimes = list(TCAL_DELAY_REGIMES) if a.regimes == list(REGIMES) else a.regimes
        rows = tension_delay_calibration(a.work, regimes, a.seeds, a.draws,
                                         [float(v) for v in a.delays.split(",") if v.strip()], a.declared_filter_hz)
        if a.csv:
            pd.DataFrame(rows).to_csv(a.csv, index=False)
        return
    if a.tension_calibration:
        regimes = list(TCAL_REGIMES) if a.regimes == list(REGIMES) else a.regimes
        rows = tension_calibration(a.work, regimes, 5 if a.seeds == 3 and "--seeds" not in (argv or sys.argv) else
                                   a.seeds, a.draws, a.e2e, a.e2e_seeds)
        if a.csv:
            pd.DataFrame(rows).to_csv(a.csv, index=False)
        return
    if a.slack_e2e:
        a.work.mkdir(parents=True, exist_ok=True)
        slack_e2e(a.work)
        return
    if a.slack_detect:
        a.work.mkdir(parents=True, exist_ok=True)
        slack_detect(a.work, a.seeds)
        return
    if a.slack_table:
        a.work.mkdir(parents=True, exist_ok=True)
        print("\n".join(slack_table(a.work)))
        return
    if a.tensions:
        regimes = [r for r in a.regimes if r in TENSION_REGIMES] if a.regimes != list(REGIMES) else list(TENSION_REGIMES)
        rows = tensions_bench(a.work, regimes, tuple(a.sets.split(",")), tuple(a.modes.split(",")), a.loadcell_hz,
                              a.every_extra, exact=not a.no_exact, undeclared=a.undeclared_offsets)
        if a.csv:
            pd.DataFrame(rows).to_csv(a.csv, index=False)
        return
    if a.rev is not None and (a.speed is not None or a.statics_default or a.statics_motion is not None):
        sys.path.insert(0, str(Path(__file__).resolve().parent))
        from bench_common import package_description, use_revision

        use_revision(a.rev)  # re-executes this script on that revision's package
        print(package_description(), flush=True)
    if a.speed is not None:
        speed(a.speed, a.repeats, sets=tuple(a.sets.split(",")) if a.sets != "sli,li,sl" else ("sli", "sl"),
              command=not a.no_command)
        return
    robot = load_robot()
    if a.truth_statics is not None:
        rows = truth_statics(a.truth_statics, robot)
        if a.csv:
            pd.DataFrame(rows).to_csv(a.csv, index=False)
        return
    if a.statics_motion is not None:
        rows = statics_motion_check(a.statics_motion, robot, tuple(a.sets.split(",")) if a.sets != "sli,li,sl"
                                    else ("sl", "sli", "si"))
        if a.csv:
            pd.DataFrame(rows).to_csv(a.csv, index=False)
        return
    if a.statics_ratio is not None:
        statics_ratio(a.statics_ratio, robot, tuple(a.sets.split(",")))
        return
    if a.dynamics_bound is not None:
        dynamics_bound(a.dynamics_bound, robot, a.first, tuple(a.sets.split(",")))
        return
    perturbed = dataclasses.replace(robot, mass_kg=1.02 * robot.mass_kg,
                                    center_of_mass_m=robot.center_of_mass_m + np.array([0.003, 0.004, 0.0]))
    if a.statics_default:
        a.work.mkdir(parents=True, exist_ok=True)
        regimes = DEFAULT_REGIMES if a.regimes == list(REGIMES) else RATE_REGIMES if a.regimes == ["rates"] \
            else a.regimes
        sets = tuple(a.sets.split(",")) if a.sets != "sli,li,sl" else ("sl", "si", "sli", "li")
        rows = statics_default(a.work, robot, perturbed, regimes, sets, tuple(a.modes.split(",")),
                               perturbed_runs=not a.no_perturbed)
        if a.csv:
            pd.DataFrame(rows).to_csv(a.csv, index=False)
        if "quasi-static gauss" in regimes:
            statics_ratio(make_log(a.work, "quasi-static gauss", False), robot, ("sl", "si"))
        return
    if a.dynamics is not None or a.smoother_statics is not None:
        global COM_AXES
        COM_AXES = a.com_axes
        if a.dynamics is not None:
            rows = dynamics_bench(a.dynamics, robot, perturbed, tuple(a.sets.split(",")), a.first,
                                  fixed_com=not a.no_fixed)
        else:
            rows = dynamics_bench(a.smoother_statics, robot, perturbed, tuple(a.sets.split(",")), a.first,
                                  option="statics", modes=("smooth",))
        if a.csv:
            pd.DataFrame(rows).to_csv(a.csv, index=False)
        return
    if not a.no_bounds:
        print("## Cramer-Rao bound (median sqrt(trace)), position cm / rotation deg")
        print("\n".join(bounds_table(robot)))
    a.work.mkdir(parents=True, exist_ok=True)
    rows = []
    sets = ("sli", "sl") if a.quick else SETS
    modes = ("dk",) if a.quick else ("dk", "batch")
    for name in a.regimes:
        log = make_log(a.work, name, a.quick)
        for mode in modes:
            for s in sets:
                for label, r, st in (("without", robot, False), ("statics", robot, True),
                                     ("statics perturbed", perturbed, True)):
                    res = run(log, r, mode, s, st)
                    res.update(regime=name, mode=mode, sensors=s, physics=label)
                    rows.append(res)
                    print(f"{name:30s} {mode:5s} {s:4s} {label:18s} solved {res['solved']:.3f} "
                          f"mean {res.get('pos_mean_cm', np.nan):.3f} cm / {res.get('rot_mean_deg', np.nan):.3f} deg, "
                          f"max {res.get('pos_max_cm', np.nan):.2f} / {res.get('rot_max_deg', np.nan):.2f}, "
                          f"rms(pose rows) {res.get('pos_rms_cm', np.nan):.3f} / {res.get('rot_rms_deg', np.nan):.3f}, "
                          f"cover {res.get('coverage_3std', np.nan):.3f}, "
                          f"slack flagged {res.get('slack_flagged', np.nan):.3f}, ok>5 {res.get('ok_beyond_5', -1)}, "
                          f"{1e3 * res['seconds'] / res['rows']:.3f} ms/row", flush=True)
    if a.csv:
        pd.DataFrame(rows).to_csv(a.csv, index=False)


if __name__ == "__main__":
    main()
