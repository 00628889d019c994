"""The WNOA q estimate's jump test on healthy logs and on the fault matrix's jump: its margin.

    python experiments/jump_margin.py                    # 10 s per healthy log (1 kHz: 5 s)
    python experiments/jump_margin.py --duration 20

Healthy logs: quasi-static, driven and swing (``cablepose simulate``), 100 Hz and 1 kHz, a 100 Hz
or 10 Hz AHRS, ``realistic`` errors, sensors ``sli`` and ``sl``; and the fault matrix's log (4,000
rows at 20.24 Hz) with its 25 cm jump. For each, the smoother's q-estimate inputs (batch DK to
convergence) are taken and ``cablepose.smoothing.psd`` is run: the largest step statistic
(the smaller of the near and far tests, :func:`cablepose.smoothing.psd._step_chi2`, per group
rotation / translation), the jumps found against ``psd.JUMP_CHI2``, and whether the q per
interval equals the estimate with the test off (``jump_chi2=None``). The test's threshold must
sit well above every healthy log's largest value and below the jump's.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_common import markdown_table, package_description  # noqa: E402

REGIMES = {"quasi_static": ["--trajectory", "paper"], "driven": ["--trajectory", "paper", "--dynamics"],
           "swing": ["--trajectory", "swing"]}
RATES = ((100, 100), (100, 10), (1000, 100), (1000, 10))


class _Stop(Exception):
    pass


def psd_inputs(log_path, sensors):
    """(t, X, C) the smoother hands to ``estimate_wnoa_psd`` on this log (the run stops there)."""
    import cablepose
    import cablepose.smoothing.psd as P

    orig, got = P.estimate_wnoa_psd, {}

    def grab(t, X, C=None, **kw):
        got["v"] = (np.array(t), np.array(X), None if C is None else np.array(C))
        raise _Stop

    P.estimate_wnoa_psd = grab
    try:
        cablepose.estimate(str(log_path), mode="smooth", sensors=sensors)
    except _Stop:
        pass
    finally:
        P.estimate_wnoa_psd = orig
    return got["v"]


def margin(t, X, C):
    """(largest rotation, translation statistic, jumps, q unchanged by the test)."""
    import cablepose.smoothing.psd as P

    seen = []
    orig = P._step_chi2

    def rec(*a, **k):
        out = orig(*a, **k)
        seen.append(np.minimum(out[0], out[1]))
        return out

    P._step_chi2 = rec
    try:
        est = P.estimate_wnoa_psd(t, X, C)
    finally:
        P._step_chi2 = orig
    off = P.estimate_wnoa_psd(t, X, C, jump_chi2=None)
    stat = seen[0] if seen else np.zeros((2, 1))
    same = np.array_equal(est.q_intervals(t), off.q_intervals(t))
    return float(stat[0].max()), float(stat[1].max()), est.jumps_s, same


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=10.0, help="seconds per 100 Hz log (1 kHz: half)")
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("--out", default=None, help="markdown file to write (default: print only)")
    args = ap.parse_args()
    from cablepose.cli import main as cli
    from cablepose.models.robot import load_robot
    from cablepose.sim import faults as F
    from cablepose.sim.errors import load_errors
    from cablepose.sim.simulate import simulate
    from cablepose.sim.trajectories import Trajectory, paper_trajectory
    from cablepose.smoothing.psd import JUMP_CHI2

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import fault_matrix as FM

    t0 = time.perf_counter()
    rows = []
    with tempfile.TemporaryDirectory() as tdir:
        tdir = Path(tdir)
        for regime, how in REGIMES.items():
            for rate, ahrs in RATES:
                log = tdir / f"{regime}_{rate}_{ahrs}.parquet"
                dur = args.duration if rate == 100 else args.duration / 2
                cli(["simulate", *how, "--rate", str(rate), "--duration", f"{dur:g}", "--ahrs-rate", str(ahrs),
                     "--errors", "realistic", "--seed", str(args.seed), "--out", str(log), "--quiet"])
                for sensors in ("sli", "sl"):
                    rot, trans, jumps, same = margin(*psd_inputs(log, sensors))
                    rows.append([f"{regime} {rate} Hz, AHRS {ahrs} Hz", sensors, f"{rot:.1f}", f"{trans:.1f}",
                                 len(jumps), "yes" if same else "**no**"])
                    print(" | ".join(map(str, rows[-1])), flush=True)
        robot = load_robot(None)
        errors = load_errors(robot, "realistic")
        full = paper_trajectory(rate_hz=FM.PAPER_RATE_HZ)
        traj = Trajectory(full.t[:4000], full.controlled[:4000], full.description)
        sim = simulate(robot, traj, errors, seed=1)
        fault = F.jump(robot, traj, errors, 1, 2000, offset_m=(0.0, 0.0, 0.25))
        log = tdir / "jump.parquet"
        FM.write_case_log(robot, log, fault.t, fault.measurements, sim.tensions_n, fault.truth, {"seed": 1})
        rot, trans, jumps, same = margin(*psd_inputs(log, "sli"))
        rows.append(["fault matrix jump_25cm (20.24 Hz)", "sli", f"{rot:.1f}", f"{trans:.1f}", len(jumps),
                     "yes" if same else "no (the jump left out)"])
        print(" | ".join(map(str, rows[-1])), flush=True)
    text = "\n".join([f"# Jump test margin ({time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())})", "",
                      package_description(), "",
                      f"Threshold `psd.JUMP_CHI2` = {JUMP_CHI2:g}; healthy logs {args.duration:g} s (1 kHz: half), "
                      f"`realistic`, seed {args.seed}; {time.perf_counter() - t0:.0f} s.", "",
                      markdown_table(["log", "sensors", "max step chi2 rotation", "max step chi2 translation",
                                      "jumps found", "q unchanged by the test"], rows), ""])
    print(text)
    if args.out:
        Path(args.out).write_text(text)


if __name__ == "__main__":
    main()
