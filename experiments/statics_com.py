"""The default statics rows with a wrong centre of mass in the robot file (issue 21), measured.

For each simulated LOG (gt_ columns), sensor set and mode (smooth, window), three runs with the
default options: the right robot file, the file off by +2% mass and (3, 4, 0) mm centre of mass
(1 std of the declared 5 mm; "perturbed"), and ``statics="off"``. Per run: mean position / rotation
error (cm / deg) of the rows with a pose, and the 3-std coverage of the worst pose axis (x, y, z,
roll, pitch, yaw; rows with a pose and a finite std), and the estimated offset where the note
gives one. Runs on whichever cablepose is importable (a baseline's venv gives its figures).

    python experiments/statics_com.py LOG [LOG ...] [--sets sl,sli] [--modes smooth,window]
        [--arms right,perturbed,off] [--first ROWS]
"""

from __future__ import annotations

import argparse
import dataclasses
import re
import time
from pathlib import Path

import numpy as np
import pandas as pd

from cablepose.api import estimate_result
from cablepose.evaluation import ape
from cablepose.models.robot import load_robot

GT = [f"gt_{c}" for c in ("x", "y", "z", "roll", "pitch", "yaw")]
POSE = ["x", "y", "z", "roll", "pitch", "yaw"]
STD = [f"std_{c}" for c in POSE]
#: the robot file's error of the "perturbed" arm: +2% mass, centre of mass + (3, 4, 0) mm
MASS_FACTOR, COM_ERROR_M = 1.02, np.array([0.003, 0.004, 0.0])


def perturbed(robot):
    return dataclasses.replace(robot, mass_kg=MASS_FACTOR * robot.mass_kg,
                               center_of_mass_m=robot.center_of_mass_m + COM_ERROR_M)


def figures(frame: pd.DataFrame, X: np.ndarray) -> tuple[float, float, float, np.ndarray]:
    """(mean position cm, mean rotation deg, worst axis's 3-std coverage, per-axis coverage)."""
    E = frame[POSE].to_numpy()
    ep, eo = ape(E, X)
    has = np.isfinite(E).all(axis=1)
    err = E - X
    err[:, 3:] = (err[:, 3:] + np.pi) % (2 * np.pi) - np.pi
    sd = frame[STD].to_numpy()
    m = has & np.isfinite(sd).all(axis=1)
    cov = (np.abs(err[m]) <= 3 * sd[m]).mean(axis=0) if m.any() else np.full(6, np.nan)
    return 100 * float(ep[has].mean()), float(np.rad2deg(eo[has].mean())), float(np.min(cov)), cov


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("logs", type=Path, nargs="+")
    ap.add_argument("--sets", default="sl,sli")
    ap.add_argument("--modes", default="smooth")
    ap.add_argument("--arms", default="right,perturbed,off")
    ap.add_argument("--first", type=int, default=None, help="the first ROWS rows of each log only")
    a = ap.parse_args(argv)
    robot = load_robot()
    files = {"right": robot, "perturbed": perturbed(robot), "off": robot}
    print("| log | mode | set | arm | pos cm | rot deg | 3-std coverage (worst axis) | offset (mm) | s |")
    print("|---|---|---|---|---|---|---|---|---|")
    for log in a.logs:
        d = pd.read_parquet(log)
        if a.first:
            d = d.iloc[:a.first]
            log = log.with_name(f"{log.stem}.first{a.first}.parquet")
            if not log.exists():
                d.to_parquet(log)
        X = d[GT].to_numpy()
        for mode in a.modes.split(","):
            for s in a.sets.split(","):
                for arm in a.arms.split(","):
                    kw = {"statics": "off"} if arm == "off" else {}
                    t0 = time.perf_counter()
                    res = estimate_result(str(log), robot=files[arm], mode=mode, sensors=s, quiet=True, **kw)
                    sec = time.perf_counter() - t0
                    pm, om, cmin, _ = figures(res.frame, X)
                    m = re.search(r"centre-of-mass offset estimated: \[([^]]*)\]", res.note or "")
                    off = m.group(1).replace(", file's", "") if m else ""
                    print(f"| {log.stem} | {mode} | {s} | {arm} | {pm:.4f} | {om:.4f} | {cmin:.3f} | {off} | {sec:.0f} |",
                          flush=True)


if __name__ == "__main__":
    main()
