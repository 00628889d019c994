"""Issue 23's targets on every shipped robot, through the command line: ``cablepose simulate``
(quasi-static, ``--trajectory workspace``: the eq. 18 raster scaled into the robot's workspace)
then ``cablepose estimate`` in every mode (dk, batch, smooth, window) with lengths only (``l``),
with the IMU (``li``) and with the swivels where the robot has them (``sli``), and once with no
``--sensors`` (the robot's default set).

Per run: rows solved (the table's ``solved`` column), the mean position error of the solved
rows against the mean Cramer-Rao bound at the true poses (``cablepose.models.observability``),
the rows solved but imprecise (``poorly_determined``, flag ``imprecise``: the honest std is above
``--max-std``), the largest position / orientation error of an ok row (solved, not imprecise)
and of an imprecise one, and the median bound (position mm,
orientation deg) that says whether the set determines the pose. Targets: >= 99% solved, DK mean
error <= 1.2 x the bound, no ok row more than 5 cm / 5 deg off; on a set that does not
determine the pose the rows must be reported (not solved), never wrong.

    nice python experiments/robots_targets.py --out robots_targets.md [--rows 600] [--rate 10] [--speed 0.01]

The commands run in this process (``cablepose.cli.main``, the same code as the ``cablepose``
executable) so that the start-up of each command is not timed; every command is printed.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

from cablepose.cli import main as cli
from cablepose.models.measurements import robot_sensor_letters
from cablepose.models.observability import observability
from cablepose.models.robot import default_robot_path, load_robot
from cablepose.models.rotations import rotation_from_rpy

MODES = ("dk", "batch", "smooth", "window")
GT = ["gt_x", "gt_y", "gt_z", "gt_roll", "gt_pitch", "gt_yaw"]


def errors(table: pd.DataFrame, truth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Position (m) and orientation (deg, geodesic) error of every row."""
    X = table[["x", "y", "z", "roll", "pitch", "yaw"]].to_numpy(dtype=float)
    ep = np.linalg.norm(X[:, :3] - truth[:, :3], axis=1)
    Rd = np.einsum("nji,njk->nik", rotation_from_rpy(np.nan_to_num(X[:, 3:])), rotation_from_rpy(truth[:, 3:]))
    eo = np.degrees(np.arccos(np.clip((np.trace(Rd, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    eo[~np.isfinite(X[:, 3:]).all(axis=1)] = np.nan
    return ep, eo


def worst(ep: np.ndarray, eo: np.ndarray, rows: np.ndarray) -> str:
    """The largest position (mm) / orientation (deg) error over ``rows``, or "-"."""
    return f"{1e3 * np.nanmax(ep[rows]):.1f} / {np.nanmax(eo[rows]):.2f}" if rows.any() else "-"


def run(argv: list[str], shown: list[str], tmp: str) -> int:
    root = str(default_robot_path().parent)
    shown.append("cablepose " + " ".join(a.replace(tmp, "TMP").replace(root, "data/robots") for a in argv))
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        return cli(argv)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, help="markdown file for the table")
    ap.add_argument("--rows", type=int, default=600, help="rows per simulated log (default 600)")
    ap.add_argument("--rate", type=float, default=10.0, help="simulate --rate, Hz (default 10)")
    ap.add_argument("--speed", type=float, default=0.01, help="simulate --speed, m/s (default 0.01, simulate's own)")
    ap.add_argument("--errors", default="table3_gaussian", help="simulate --errors (default table3_gaussian)")
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--robots", default="", help="comma-separated robot file stems (default every shipped robot)")
    ap.add_argument("--modes", default=",".join(MODES))
    args = ap.parse_args()
    root = default_robot_path().parent
    names = [s for s in args.robots.split(",") if s] or sorted(p.stem for p in root.glob("*.toml"))
    modes = [m for m in args.modes.split(",") if m]
    lines = [f"# Issue 23 targets through the command line ({time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())})", "",
             f"`{args.errors}` errors, seed {args.seed}, {args.rows} rows per robot (quasi-static workspace raster, "
             f"{args.rate:g} Hz, {100 * args.speed:g} cm/s). `solved`: the table's solved column (ok rows and "
             "imprecise ones); `mean/CRB`: mean position error of the solved rows over the mean Cramer-Rao bound; "
             "`bound`: median CRB at the true poses (position mm / orientation deg); `ok max`: the largest error of "
             "an ok row (solved, not imprecise); `imprecise max`: of an imprecise row (reported with its std).", "",
             "| robot | n | sensors | mode | solved | imprecise | mean mm | mean/CRB | ok max mm / deg | "
             "imprecise max mm / deg | bound mm / deg | statuses | s |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    shown: list[str] = []
    t_all = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        for name in names:
            path = str(root / f"{name}.toml")
            robot = load_robot(path)
            log = str(Path(tmp) / f"{name}.parquet")
            duration = (args.rows - 1) / args.rate
            code = run(["simulate", "--robot", path, "--trajectory", "workspace", "--rate", f"{args.rate:g}",
                        "--speed", f"{args.speed:g}",
                        "--duration", f"{duration:g}", "--errors", args.errors, "--seed", str(args.seed),
                        "--out", log, "--quiet"], shown, tmp)
            assert code == 0, (name, code)
            truth = pd.read_parquet(log)[GT].to_numpy(dtype=float)
            letters = robot_sensor_letters(robot)
            sets = [s for s in ("l", "li", "sli") if set(s) <= set(letters)] + [None]
            for s in sets:
                crb_set = s or letters
                obs = observability(robot, truth, crb_set)
                if np.isfinite(obs.position_bound_m).any():
                    crb = float(np.nanmean(obs.position_bound_m))
                    bound = (f"{1e3 * np.nanmedian(obs.position_bound_m):.2f} / "
                             f"{np.degrees(np.nanmedian(obs.orientation_bound_rad)):.2f}")
                else:
                    crb, bound = np.nan, "unobservable"
                for mode in modes if s is not None else ["dk"]:
                    est = str(Path(tmp) / f"{name}-{s}-{mode}.parquet")
                    argv = ["estimate", log, "--robot", path, "--mode", mode, "--out", est, "--quiet"]
                    if s is not None:
                        argv += ["--sensors", s]
                    t0 = time.perf_counter()
                    code = run(argv, shown, tmp)
                    secs = time.perf_counter() - t0
                    if code not in (0, 1, 3):
                        lines.append(f"| {name} | {robot.n_cables} | {s} | {mode} | exit {code} |" + " |" * 8)
                        continue
                    tab = pd.read_parquet(est)
                    solved = tab["solved"].to_numpy(dtype=bool)
                    imp = solved & tab["flags"].fillna("").str.split(";").apply(lambda f: "imprecise" in f).to_numpy()
                    ok = solved & ~imp
                    ep, eo = errors(tab, truth)
                    counts = ", ".join(f"{k} {v}" for k, v in tab["status"].value_counts().items())
                    mean = ep[solved].mean() if solved.any() else np.nan
                    label = s if s is not None else f"(default: {letters})"

                    lines.append(
                        f"| {name} | {robot.n_cables} | {label} | {mode} | {solved.mean():.1%} | {imp.mean():.1%} | "
                        f"{1e3 * mean:.2f} | {mean / crb:.2f} | {worst(ep, eo, ok)} | {worst(ep, eo, imp)} | {bound} | {counts} | "
                        f"{secs:.1f} |")
                    print(lines[-1], flush=True)
    lines += ["", f"Total {time.perf_counter() - t_all:.0f} s. Commands (in this order):", "", "```"]
    lines += shown[:1 + len(MODES)] + ["... (the same for every robot and sensor set)"] + ["```", ""]
    Path(args.out).write_text("\n".join(lines))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
