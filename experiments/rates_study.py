"""Accuracy against the AHRS rate: 1 kHz encoders, AHRS at 10-100 Hz (issue 12, item 4).

    python experiments/rates_study.py            # 4 s logs at 1 kHz, ~6 min on 2 shared cores
    python experiments/rates_study.py --quick    # 3 s logs, two rates

Each log: the eq. 18 path sampled at 1 kHz (encoders, lengths and swivels, on every row) with
``table3_gaussian`` or ``realistic`` errors; the AHRS channels (roll, pitch, yaw) are kept on
one row in 1000/f for an AHRS rate f and NaN in between (f = 1000 is the every-row baseline).
Two motion regimes from the same start: the paper's speed (1 cm/s) and a fast traverse
(20 cm/s, quasi-static poses; the free swing is in ``experiments/smoothing_regimes.py``).
Estimators with defaults: batch DK (Algorithm 2, 3 sigma; rows without AHRS are solved from
their own channels, i.e. sl for sensor set sli and too few for li) and the whole-trajectory
smoother (``smooth_trajectory`` defaults). Printed: rows solved (``ok``), mean position and
orientation errors over the rows with a pose (DK: ok rows; smoother: rows with a pose) and
over the AHRS rows alone.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent))

from cablepose.io.estimates import pose_errors  # noqa: E402
from cablepose.models.robot import load_robot  # noqa: E402
from cablepose.sim.errors import load_errors  # noqa: E402
from cablepose.sim.simulate import simulate  # noqa: E402
from cablepose.sim.trajectories import Trajectory, paper_trajectory  # noqa: E402
from cablepose.solvers.batch import solve_batch  # noqa: E402
from cablepose.solvers.termination import Status, set_b  # noqa: E402

ENCODER_HZ = 1000
AHRS_HZ = (1000, 100, 20, 10)
REGIMES = {"1 cm/s": 0.01, "20 cm/s": 0.20}


def ahrs_at_rate(robot, Z: np.ndarray, rate_hz: int) -> tuple[np.ndarray, np.ndarray]:
    """(Z with the attitude channels NaN except on every (1000/rate)-th row, rows with AHRS)."""
    stride = ENCODER_HZ // rate_hz
    out = np.array(Z, dtype=float)
    rows = np.zeros(Z.shape[0], dtype=bool)
    rows[::stride] = True
    out[~rows, 2 * robot.n_cables:] = np.nan
    return out, rows


def run(robot, sim, Z, rows, sensors, smoother: bool):
    from cablepose.smoothing.smoother import smooth_trajectory

    out = {}
    t0 = time.perf_counter()
    dk = solve_batch(robot, Z, set_b(robot, 3.0), sensors=sensors, covariance=False)
    out["dk"] = (dk.xyz_rpy, dk.ok, time.perf_counter() - t0, dk.status)
    if smoother:
        t0 = time.perf_counter()
        sm = smooth_trajectory(robot, sim.t, Z, sensors=sensors)
        status = np.array([s if isinstance(s, Status) else Status(s) for s in sm.status], dtype=object)
        has = np.array([s.has_pose for s in status], dtype=bool)
        out["smooth"] = (sm.xyz_rpy, has, time.perf_counter() - t0, status)
    res = {}
    for mode, (X, use, secs, status) in out.items():
        pos, ori = pose_errors(X, sim.truth)
        good = use & np.isfinite(pos)
        ga = good & rows
        res[mode] = {
            "ok": float(np.mean([s.ok for s in status])),
            "pos_mm": 1e3 * float(np.mean(pos[good])) if good.any() else np.nan,
            "ori_deg": float(np.rad2deg(np.mean(ori[good]))) if good.any() else np.nan,
            "pos_ahrs_mm": 1e3 * float(np.mean(pos[ga])) if ga.any() else np.nan,
            "secs": secs,
            "status": ", ".join(f"{k} {100 * v / len(status):.0f}%" for k, v in
                                Counter(s.value for s in status).most_common(2)),
        }
    return res


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=4.0, help="log duration, s (default 4)")
    ap.add_argument("--rates", type=int, nargs="+", default=list(AHRS_HZ), help="AHRS rates, Hz (divisors of 1000)")
    ap.add_argument("--sensors", nargs="+", default=["sli", "li"])
    ap.add_argument("--errors", nargs="+", default=["table3_gaussian", "realistic"])
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--no-smoother", action="store_true")
    ap.add_argument("--quick", action="store_true", help="3 s logs, rates 1000 and 10 Hz, Gaussian errors")
    args = ap.parse_args(argv)
    if args.quick:
        args.seconds, args.rates, args.errors = 3.0, [1000, 10], ["table3_gaussian"]
    bad = [r for r in args.rates if r <= 0 or ENCODER_HZ % r]
    if bad:
        ap.error(f"--rates: {bad} do not divide the encoder rate {ENCODER_HZ} Hz")
    robot = load_robot()
    t_start = time.perf_counter()
    n = int(round(args.seconds * ENCODER_HZ))
    jobs = [(reg, err, s, r) for reg in REGIMES for err in args.errors for s in args.sensors for r in args.rates]
    sims = {}
    rows_out = []
    for reg, err, sensors, rate in tqdm(jobs, desc="runs"):
        key = (reg, err)
        if key not in sims:
            full = paper_trajectory(rate_hz=ENCODER_HZ, speed_mps=REGIMES[reg], samples=None)
            tr = Trajectory(full.t[:n], full.controlled[:n], full.description)
            sims[key] = simulate(robot, tr, load_errors(robot, err), seed=args.seed)
        sim = sims[key]
        Z, rows = ahrs_at_rate(robot, sim.measurements, rate)
        res = run(robot, sim, Z, rows, sensors, not args.no_smoother)
        for mode, r in res.items():
            rows_out.append((reg, err, sensors, rate, mode, r))
    print(f"\n{n} samples per log at {ENCODER_HZ} Hz (encoders on every row), AHRS at the given rate, NaN between")
    print(f"{'regime':8s} {'errors':16s} {'set':4s} {'AHRS':>5s} {'mode':7s} {'ok':>5s} {'mean pos':>9s} "
          f"{'mean ori':>9s} {'pos@AHRS':>9s} {'time':>6s}  statuses")
    print(f"{'':8s} {'':16s} {'':4s} {'[Hz]':>5s} {'':7s} {'[%]':>5s} {'[mm]':>9s} {'[deg]':>9s} {'[mm]':>9s} {'[s]':>6s}")
    for reg, err, sensors, rate, mode, r in rows_out:
        print(f"{reg:8s} {err:16s} {sensors:4s} {rate:5d} {mode:7s} {100 * r['ok']:5.1f} {r['pos_mm']:9.2f} "
              f"{r['ori_deg']:9.3f} {r['pos_ahrs_mm']:9.2f} {r['secs']:6.1f}  {r['status']}")
    print(f"\ntotal {time.perf_counter() - t_start:.1f} s")


if __name__ == "__main__":
    main()
