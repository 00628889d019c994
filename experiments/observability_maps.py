"""Observability maps of every sensor set over the static workspace (issue 12, item 1).

    python experiments/observability_maps.py            # full size (step 5 cm), ~1 min
    python experiments/observability_maps.py --quick    # step 10 cm
    python experiments/observability_maps.py --robot data/robots/irma_4cable_si_design.toml --tag si_design

At statics-consistent poses on a grid of the controlled coordinates (x, y at several heights z
and yaw values; tensions within the robot file's bounds), for each sensor set: the Cramer-Rao
bound P = (J^T Q^-1 J)^-1 with the robot file's sigmas (``cablepose.models.observability``),
reported as the RMS 3-D position bound sqrt(tr P_vv) and the RMS rotation bound
sqrt(tr P_ww), the whitened-Jacobian condition number, and the poses where the set is rank
deficient (condition above the solvers' limit 1e6). Figures: one row per sensor set, one
column per height, yaw 0; grey = rank deficient, white = outside the static workspace.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent))
from study_common import SENSOR_SETS, YAW_DEG, set_mask, static_workspace  # noqa: E402

from cablepose.models.observability import observability  # noqa: E402
from cablepose.models.robot import load_robot  # noqa: E402

FIG_DIR = Path(__file__).resolve().parent / "figures"


def compute_maps(robot, step_m, heights_m, yaw_deg, sets=tuple(SENSOR_SETS), progress=True):
    """Observability of every set at the workspace grid. Returns (grid, X, inside, {set: result})."""
    grid, X, inside = static_workspace(robot, step_m, heights_m, yaw_deg)
    out = {}
    for name in tqdm(sets, desc="sensor sets", disable=not progress):
        out[name] = observability(robot, X[inside], set_mask(robot, name))
    return grid, X, inside, out


def summary_rows(results):
    """Per set: (name, % rank deficient, pos median/p95/max mm, ori median/p95/max deg, cond median/p95/max)."""
    rows = []
    for name, o in results.items():
        full = ~o.rank_deficient
        pos = o.position_bound_m[full] * 1e3
        ori = np.rad2deg(o.orientation_bound_rad[full])
        cond = o.condition[full]

        def q(a):
            return (np.median(a), np.percentile(a, 95), a.max()) if a.size else (np.nan,) * 3

        rows.append((name, 100 * o.rank_deficient.mean(), *q(pos), *q(ori), *q(cond)))
    return rows


def print_summary(results, title):
    print(f"\n{title}")
    print(f"{'set':8s} {'rank-def':>8s} | {'position bound [mm]':^23s} | {'orientation bound [deg]':^23s} | "
          f"{'condition (full-rank poses)':^27s}")
    print(f"{'':8s} {'[%]':>8s} | {'median':>7s} {'p95':>7s} {'max':>7s} | {'median':>7s} {'p95':>7s} {'max':>7s} | "
          f"{'median':>8s} {'p95':>8s} {'max':>9s}")
    for r in summary_rows(results):
        print(f"{r[0]:8s} {r[1]:8.1f} | {r[2]:7.2f} {r[3]:7.2f} {r[4]:7.2f} | {r[5]:7.3f} {r[6]:7.3f} {r[7]:7.3f} | "
              f"{r[8]:8.1f} {r[9]:8.1f} {r[10]:9.3g}")


def plot_maps(grid, inside, results, quantity, path, heights_m, yaw_rad=0.0, title=""):
    """One figure: rows = sensor sets, columns = heights; colour = ``quantity`` on a log scale."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm

    label, fn, lo, hi = {
        "position": ("RMS position bound sqrt(tr P_vv) [mm]", lambda o: o.position_bound_m * 1e3, 0.5, 200.0),
        "orientation": ("RMS orientation bound sqrt(tr P_ww) [deg]", lambda o: np.rad2deg(o.orientation_bound_rad),
                        0.05, 60.0),
        "condition": ("whitened-Jacobian condition number", lambda o: np.where(o.rank_deficient, np.nan, o.condition),
                      1.0, 1e4),
    }[quantity]
    names = list(results)
    xs = np.unique(grid[:, 0])
    ys = np.unique(grid[:, 1])
    fig, axes = plt.subplots(len(names), len(heights_m), figsize=(2.0 * len(heights_m) + 1.2, 1.75 * len(names) + 0.8),
                             sharex=True, sharey=True, squeeze=False)
    idx_inside = np.flatnonzero(inside)
    norm = LogNorm(lo, hi)
    mesh = None
    for r, name in enumerate(names):
        o = results[name]
        val = fn(o)
        for c, z in enumerate(heights_m):
            ax = axes[r, c]
            sel = np.isclose(grid[idx_inside, 2], z) & np.isclose(grid[idx_inside, 3], yaw_rad)
            V = np.full((ys.size, xs.size), np.nan)
            D = np.zeros((ys.size, xs.size), dtype=bool)
            ix = np.searchsorted(xs, grid[idx_inside[sel], 0] - 1e-9)
            iy = np.searchsorted(ys, grid[idx_inside[sel], 1] - 1e-9)
            V[iy, ix] = np.where(o.rank_deficient[sel], np.nan, val[sel])
            D[iy, ix] = o.rank_deficient[sel]
            ax.pcolormesh(xs, ys, np.where(D, 1.0, np.nan), cmap="Greys", vmin=0, vmax=2.5, shading="nearest")
            mesh = ax.pcolormesh(xs, ys, np.clip(V, lo, hi), norm=norm, cmap="viridis", shading="nearest")
            ax.set_aspect("equal")
            if r == 0:
                ax.set_title(f"z = {z:.2f} m", fontsize=9)
            if c == 0:
                ax.set_ylabel(f"{name}\ny [m]", fontsize=9)
            if r == len(names) - 1:
                ax.set_xlabel("x [m]", fontsize=9)
            ax.tick_params(labelsize=7)
    fig.suptitle((title + "\n" if title else "") + f"yaw {np.rad2deg(yaw_rad):.0f} deg; grey: rank deficient; "
                 "white: outside the static workspace", fontsize=9)
    fig.tight_layout(rect=(0, 0, 0.88, 1))
    cax = fig.add_axes((0.9, 0.15, 0.02, 0.7))
    fig.colorbar(mesh, cax=cax, label=label, extend="both")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=72)
    plt.close(fig)
    print(f"wrote {path} ({path.stat().st_size / 1024:.0f} KB)")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--robot", default=None, help="robot TOML (default: the shipped prototype)")
    ap.add_argument("--step", type=float, default=0.05, help="grid step in x and y, m (default 0.05)")
    ap.add_argument("--heights", type=float, nargs="+", default=[0.0, 0.4, 0.8, 1.2], help="heights z, m")
    ap.add_argument("--yaw-deg", type=float, nargs="+", default=list(YAW_DEG), help="yaw values, deg (default -2 -1 0 1 2)")
    ap.add_argument("--quick", action="store_true", help="step 0.1 m (development; figure names end in _quick)")
    ap.add_argument("--tag", default="prototype", help="figure name suffix (default 'prototype')")
    ap.add_argument("--no-plots", action="store_true")
    args = ap.parse_args(argv)
    robot = load_robot(args.robot)
    step = 0.1 if args.quick else args.step
    tag = args.tag + ("_quick" if args.quick else "")
    if 0.0 not in args.yaw_deg:
        ap.error("--yaw-deg must include 0 (the figures show yaw 0)")
    t0 = time.perf_counter()
    grid, X, inside, res = compute_maps(robot, step, args.heights, args.yaw_deg)
    print(f"{robot.name}: {inside.sum()} of {len(grid)} grid poses in the static workspace (step {step} m, "
          f"z {args.heights} m, yaw {args.yaw_deg} deg) [{time.perf_counter() - t0:.1f} s]")
    print_summary(res, "all heights and yaw values")
    for yaw in args.yaw_deg:
        sel = np.isclose(grid[inside, 3], np.deg2rad(yaw))
        print(f"  yaw {yaw:+.0f} deg: rank deficient [%] " + ", ".join(
            f"{k} {100 * o.rank_deficient[sel].mean():.0f}" for k, o in res.items()))
    if not args.no_plots:
        for q in ("position", "orientation", "condition"):
            plot_maps(grid, inside, res, q, FIG_DIR / f"{q}_bound_{tag}.png" if q != "condition"
                      else FIG_DIR / f"condition_{tag}.png", args.heights, title=f"{robot.name}: {q}")
    print(f"total {time.perf_counter() - t0:.1f} s")


if __name__ == "__main__":
    main()
