"""Accuracy of DK / batch DK under robust losses and fault rejection, clean and faulty data.

For each error model (``table3_gaussian``: clean Gaussian; ``realistic``) and two motion
regimes (the paper path in 4,000 samples: fast per sample; in 20,000: slow), and for each loss
(and, with ``--gate``, the chi-square fault gate), prints the mean position / orientation error
of the ok rows, the count of ok rows more than 5 cm / 5 deg off, on the clean log and on logs
with injected faults (:mod:`cablepose.sim.faults`: 10 cm spikes on l1 and 30 deg spikes on sigma2
on 1 % of the rows). Batch DK is used (the numpy path; equal to per-sample DK to 1e-12, see
``tests/test_batch.py``). Example::

    .venv/bin/python experiments/trust_accuracy.py --sensors sli
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd

from cablepose.models.robot import load_robot
from cablepose.models.rotations import rotation_angle_between, rotation_from_rpy
from cablepose.sim import faults
from cablepose.solvers.batch import solve_batch
from cablepose.solvers.faults import FaultSettings
from cablepose.solvers.robust import RobustLoss
from cablepose.solvers.termination import set_b

GT = ["gt_x", "gt_y", "gt_z", "gt_roll", "gt_pitch", "gt_yaw"]


def _log(errors: str, samples: int, seed: int, folder: Path) -> pd.DataFrame:
    out = folder / f"{errors}_{samples}_{seed}.parquet"
    if not out.exists():
        cmd = [str(Path(sys.executable).parent / "cablepose"), "simulate", "--trajectory", "paper", "--errors", errors,
               "--seed", str(seed), "--samples", str(samples), "--out", str(out)]
        subprocess.run(cmd, check=True, capture_output=True)
    return pd.read_parquet(out)


def _errors(X, G):
    pos = np.linalg.norm(X[:, :3] - G[:, :3], axis=1)
    ang = rotation_angle_between(rotation_from_rpy(np.nan_to_num(X[:, 3:])), rotation_from_rpy(G[:, 3:]))
    ang = np.where(np.isfinite(X).all(axis=1), ang, np.nan)
    return pos, np.rad2deg(ang)


def run(robot, t, Z, G, rows, term, sensors, loss, gate):
    faults = None if gate is None else FaultSettings(gate=None if gate == 0 else gate)
    tr = solve_batch(robot, Z, term, sensors=sensors, loss=loss, faults=faults, t=t)
    ok = tr.ok
    pos, ang = _errors(tr.xyz_rpy, G)
    bad = ok & ((pos > 0.05) | (ang > 5.0))
    untouched = ok & ~rows
    faulty = ok & rows
    return dict(ok=int(ok.sum()), pos_cm=100 * np.nanmean(pos[untouched]), ang_deg=np.nanmean(ang[untouched]),
                faulty_pos_cm=100 * np.nanmean(pos[faulty]) if faulty.any() else np.nan,
                faulty_ok=int(faulty.sum()), over_5=int(bad.sum()))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sensors", default="sli")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--samples", type=int, nargs="+", default=[4000, 20000])
    ap.add_argument("--errors", nargs="+", default=["table3_gaussian", "realistic"])
    ap.add_argument("--losses", nargs="+", default=["none", "huber:1.345", "huber:2", "cauchy:2.385", "cauchy:3"])
    ap.add_argument("--gate", type=float, nargs="*", default=None,
                    help="also run with fault detection and these per-sample gates (whitened residual; 0: "
                         "detectors without the gate); without: no fault detection at all")
    args = ap.parse_args(argv)
    robot = load_robot()
    term = set_b(robot, 3.0)
    folder = Path(tempfile.gettempdir()) / "cablepose_trust"
    folder.mkdir(exist_ok=True)
    losses = [RobustLoss("none") if s == "none" else RobustLoss(s.split(":")[0], float(s.split(":")[1]))
              for s in args.losses]
    gates = [None] + list(args.gate or [])
    print(f"sensors {args.sensors}, set B 3 sigma, min_iterations 1; mean errors of untouched ok rows; "
          f"'faulty' = ok rows whose readings were altered; over_5 = ok rows > 5 cm or > 5 deg off")
    for errors in args.errors:
        for samples in args.samples:
            d = _log(errors, samples, args.seed, folder)
            Z = d[list(robot.channel_names)].to_numpy()
            G = d[GT].to_numpy()
            t = d["t"].to_numpy()
            cases = {"clean": (Z, np.zeros(len(Z), dtype=bool))}
            f1 = faults.spikes(robot, t, Z, "l1", fraction=0.01, magnitude_m=0.10, seed=2)
            f2 = faults.spikes(robot, t, Z, "sigma2", fraction=0.01, magnitude_deg=30.0, seed=3)
            cases["spikes l1 10cm"] = (f1.measurements, f1.rows)
            cases["spikes sigma2 30deg"] = (f2.measurements, f2.rows)
            for case, (Zc, rows) in cases.items():
                base = None
                for gate in gates:
                    for loss in losses:
                        r = run(robot, t, Zc, G, rows, term, args.sensors, loss, gate)
                        base = base or r  # the first configuration (no detection, first loss) is the reference
                        rel = 100 * (r["pos_cm"] / base["pos_cm"] - 1)
                        print(f"{errors:16s} N={samples:6d} {case:20s} gate={gate!s:5s} {str(loss):18s} "
                              f"ok {r['ok']:6d} pos {r['pos_cm']:.4f} cm ({rel:+.1f}%) ori {r['ang_deg']:.4f} deg "
                              f"| faulty ok {r['faulty_ok']:4d} pos {r['faulty_pos_cm']:.3f} cm | over_5 {r['over_5']}",
                              flush=True)


if __name__ == "__main__":
    main()
