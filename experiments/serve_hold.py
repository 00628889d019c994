"""Should ``cablepose serve`` hold a slow stream's last reading by default? (issue 22, item 4)

With 1 kHz encoders and a 100 Hz AHRS, 9 packets in 10 carry no attitude. Without a hold those
rows are solved from lengths and swivels (sensor set sl: mostly ``poorly_determined``); with one
(``hold_s=None``: 1.5 times the stream's mean gap, learnt from the stream) the last attitude is
moved to the packet's time by the motion model and used with a sigma that includes the motion
model's error over its age. The serve estimator runs in process on simulated logs; per regime
and hold: the share of rows that are solutions, the pose error of the rows with a pose (mean,
first second skipped), and the *confident wrong* share: rows with a pose whose position or
rotation error exceeds 3 times its std (sqrt of the covariance trace block; the honest std is
meant to cover the error), over the rows with a pose (``confident_wrong_%``) and over the
solutions (``ok_wrong_%``, the target: <= 0.1%). ``--baseline-rev REV`` runs the study on the
package as committed at REV (e.g. ``main``) instead of the working tree.

    python experiments/serve_hold.py [--duration 10] [--regimes swing,paper,dynamics] [--errors table3_gaussian,realistic]
    python experiments/serve_hold.py --errors realistic --baseline-rev main
"""

from __future__ import annotations

import argparse
import os
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

PY = sys.executable
SOLUTIONS = ("itc5_residuals", "itc4_residual_norm", "itc3_gradient", "itc2_step")


def simulate(path: Path, regime: str, rate: float, ahrs_rate: float, duration: float, errors: str, seed: int) -> None:
    traj = ["--dynamics"] if regime == "dynamics" else ["--trajectory", regime]
    subprocess.run([PY, "-m", "cablepose", "simulate", *traj, "--rate", str(rate), "--ahrs-rate", str(ahrs_rate),
                    "--duration", str(duration), "--errors", errors, "--seed", str(seed), "--out", str(path),
                    "--quiet"], check=True)


def replay(robot, log, frame, hold_s, serve_args=()):
    from cablepose.cli import build_parser
    from cablepose.cli.serve import serve_settings
    from cablepose.models.rotations import rotation_angle_between, rotation_from_rpy
    from cablepose.serve.estimator import StreamEstimator

    args = build_parser("serve").parse_args(["serve", "--budget-ms", "1000", *serve_args])
    settings = serve_settings(args, robot)
    from dataclasses import replace

    est = StreamEstimator(robot, replace(settings, hold_s=hold_s))
    N = len(log.t)
    X = np.full((N, 6), np.nan)
    C = np.full((N, 6, 6), np.nan)
    st = np.empty(N, dtype=object)
    t0 = time.perf_counter()
    for i in range(N):
        r = est.step(float(log.t[i]), log.measurements[i], seq=i)
        X[i], C[i], st[i] = r.xyz_rpy, r.covariance, r.status
    per_row = (time.perf_counter() - t0) / N
    truth = frame[["gt_x", "gt_y", "gt_z", "gt_roll", "gt_pitch", "gt_yaw"]].to_numpy()
    keep = log.t >= log.t[0] + 1.0
    has = np.isfinite(X).all(axis=1) & keep
    pos = np.linalg.norm(X[has, :3] - truth[has, :3], axis=1)
    ori = rotation_angle_between(rotation_from_rpy(X[has, 3:]), rotation_from_rpy(truth[has, 3:]))
    d = np.diagonal(C[has], axis1=1, axis2=2)
    with np.errstate(invalid="ignore"):
        pos_std = np.sqrt(d[:, 3:].sum(axis=1))
        rot_std = np.sqrt(d[:, :3].sum(axis=1))
        wrong = (pos > 3 * pos_std) | (ori > 3 * rot_std)
    sol = np.isin(st[keep], SOLUTIONS)
    ok_has = np.isin(st[has], SOLUTIONS)
    return {"solutions_%": 100 * sol.mean(),
            "ok_wrong_%": 100 * wrong[ok_has].mean() if ok_has.any() else np.nan, "pos_cm": 100 * pos.mean(), "ori_deg": np.rad2deg(ori.mean()),
            "sol_pos_cm": 100 * pos[np.isin(st[has], SOLUTIONS)].mean() if sol.any() else np.nan,
            "sol_ori_deg": np.rad2deg(ori[np.isin(st[has], SOLUTIONS)].mean()) if sol.any() else np.nan,
            "confident_wrong_%": 100 * wrong.mean() if has.any() else np.nan, "us_per_row": 1e6 * per_row}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=10.0)
    p.add_argument("--regimes", default="swing,paper,dynamics")
    p.add_argument("--errors", default="table3_gaussian,realistic")
    p.add_argument("--rates", default="1000/100,100/10", help="encoder rate / AHRS rate pairs (Hz)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--holds", default="none,auto", help="hold settings: none (0), auto, or milliseconds")
    p.add_argument("--baseline-rev", default=None, help="run on the package at this git revision")
    p.add_argument("--serve-args", default="", help="more options of 'cablepose serve', e.g. \"--delay-ms attitude=10\"")
    a = p.parse_args(argv)
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_common import package_description, use_revision

    use_revision(a.baseline_rev)
    import pandas as pd

    from cablepose.io.logs import read_log
    from cablepose.models.robot import load_robot

    robot = load_robot(None)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for regime in a.regimes.split(","):
            for errors in a.errors.split(","):
                for pair in a.rates.split(","):
                    rate, ahrs = (float(x) for x in pair.split("/"))
                    path = Path(tmp) / f"{regime}_{errors}_{pair.replace('/', '_')}.parquet"
                    simulate(path, regime, rate, ahrs, a.duration, errors, a.seed)
                    log = read_log(path, robot)
                    frame = pd.read_parquet(path)
                    for name in a.holds.split(","):
                        hold = 0.0 if name == "none" else None if name == "auto" else float(name) / 1000.0
                        r = replay(robot, log, frame, hold, shlex.split(a.serve_args))
                        rows.append({"regime": regime, "errors": errors, "rates": pair, "hold": name, **r})
                        print(rows[-1], file=sys.stderr, flush=True)
    table = pd.DataFrame(rows)
    pd.set_option("display.width", 250)
    print(f"serve hold study, {a.duration:g} s per log, seed {a.seed}; load average {os.getloadavg()[0]:.2f}; "
          f"{package_description()}")
    print(table.to_string(index=False, float_format=lambda v: f"{v:.3f}"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
