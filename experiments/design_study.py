"""Sensor-design study: swivel-axis orientations and attachment points that make si and sl
well conditioned over the static workspace without hurting sli and li (issue 12, item 3).

    python experiments/design_study.py                 # full run, ~8 min on 2 shared cores
    python experiments/design_study.py --quick         # 40 random designs, 20 cm grid
    python experiments/design_study.py --jobs 2        # the designs evaluated on 2 processes, same results

Design space (entry points d_i and the frame stay where they are; stated ranges):
  * swivel-axis azimuth: each pulley frame rotated about the world vertical by beta_i in
    [-90, 90] deg (the prototype's axes are all parallel to world x, beta_i = 0);
  * swivel-axis tilt: each pulley frame rotated about its own y axis by gamma_i in [-30, 30] deg
    (the axis leaves the horizontal plane);
  * attachment points a'_i: half-width of the square in the platform's x-y plane in
    [0.05, 0.15] m (prototype 0.075 m), height in [0.20, 0.35] m (prototype 0.28 m).
Two families are searched: "mirror" designs (beta = (b, -b, b, -b), gamma = (g, -g, g, -g): the
robot keeps its mirror symmetries) and "free" designs (each beta_i, gamma_i independent), both
with random attachment points, plus a few hand-picked candidates; the best three admissible
designs are then refined by a short random local search (Gaussian steps of 10 deg, 5 deg, 1 cm,
2 cm; a step is kept when the design stays admissible and its score drops).

Every design is scored at the prototype's static workspace (the controlled x, y, z, yaw of
``study_common.static_workspace``): the design's statics are solved there (started from the
prototype's equilibria) and the bounds evaluated at the design's equilibria; "kept" is the
fraction of those poses whose tensions stay within the robot's bounds with the new design.
A design is admissible when the statics converge at every pose, it keeps >= 95% of the
workspace, no swivel angle sweeps more than 120 deg over the workspace (the prototype's sweep
75 deg; a pulley whose axis points near the cable swings wildly), si and sl are full rank at
every pose with si's condition number <= 1e3, and the p95 position and orientation bounds of
sli and li are at most 5% above the prototype's. Admissible designs are ranked by
    score = (p95 si position bound / p95 prototype sli bound) / 10
            + p95 sl position bound / prototype's + p95 sl orientation bound / prototype's
(the prototype's sl scores 2; si's term counts si at ten times sli's bound as 1). The best design is written as
``data/robots/irma_4cable_si_design.toml`` and checked again on a finer grid.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from functools import partial
from pathlib import Path

import numpy as np
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent))
from study_common import Z_RANGE_M, set_mask, static_workspace  # noqa: E402

from cablepose.models.kinematics import cable_kinematics  # noqa: E402
from cablepose.models.observability import observability  # noqa: E402
from cablepose.models.robot import Robot, load_robot  # noqa: E402
from cablepose.parallel import map_jobs, unwrap  # noqa: E402
from cablepose.models.rotations import rotation_from_rpy, wrap_angle  # noqa: E402
from cablepose.sim.statics import solve_statics  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
FIG_DIR = Path(__file__).resolve().parent / "figures"
SETS = ("sli", "li", "sl", "si")
AZIMUTH_RANGE_DEG = (-90.0, 90.0)
TILT_RANGE_DEG = (-30.0, 30.0)
HALF_WIDTH_RANGE_M = (0.05, 0.15)
HEIGHT_RANGE_M = (0.20, 0.35)
MIN_KEPT = 0.95  # fraction of the prototype's static workspace whose tensions stay within bounds
MAX_SWIVEL_RANGE_DEG = 120.0  # range of every swivel angle over the workspace (prototype: 75 deg)
MAX_SI_CONDITION = 1e3  # si must be well conditioned, not merely full rank


@dataclasses.dataclass(frozen=True)
class Design:
    """Pulley-frame rotations and attachment square of a candidate design."""

    family: str
    azimuth_deg: tuple  # beta_i, about the world vertical
    tilt_deg: tuple  # gamma_i, about the pulley's own y axis (before the azimuth)
    half_width_m: float  # attachment square half-width in platform x and y
    height_m: float  # attachment height in the platform frame

    def label(self) -> str:
        b = ",".join(f"{v:.0f}" for v in self.azimuth_deg)
        g = ",".join(f"{v:.0f}" for v in self.tilt_deg)
        return f"{self.family}: beta=({b}) gamma=({g}) a'=({self.half_width_m:.3f},{self.height_m:.3f})"


def _axis_rotation(axis, angle_rad: float) -> np.ndarray:
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle_rad) * K + (1 - np.cos(angle_rad)) * K @ K


def apply_design(base: Robot, d: Design) -> Robot:
    """The base robot with the design's pulley frames and attachment points."""
    frames = []
    for i in range(base.n_cables):
        F = base.pulley_axes_world[i]  # rows x_i, y_i, z_i
        Rot = _axis_rotation([0, 0, 1], np.deg2rad(d.azimuth_deg[i])) @ _axis_rotation(F[1], np.deg2rad(d.tilt_deg[i]))
        frames.append((Rot @ F.T).T)
    A = np.array(base.attachments_m)
    A[:, :2] = np.sign(A[:, :2]) * d.half_width_m
    A[:, 2] = d.height_m
    return dataclasses.replace(base, pulley_axes_world=np.array(frames), attachments_m=A,
                               name=f"{base.name} (design: {d.label()})")


PROTOTYPE = Design("prototype", (0, 0, 0, 0), (0, 0, 0, 0), 0.075, 0.28)


def candidates(rng, count: int) -> list[Design]:
    hand = [
        Design("hand", (90, 0, 90, 0), (0, 0, 0, 0), 0.075, 0.28),
        Design("hand", (45, -45, 45, -45), (0, 0, 0, 0), 0.075, 0.28),
        Design("hand", (0, 0, 0, 0), (30, -30, 30, -30), 0.075, 0.28),
    ]
    out = [PROTOTYPE] + hand
    for k in range(count):
        hw = rng.uniform(*HALF_WIDTH_RANGE_M)
        h = rng.uniform(*HEIGHT_RANGE_M)
        if k % 2 == 0:
            b, g = rng.uniform(*AZIMUTH_RANGE_DEG), rng.uniform(*TILT_RANGE_DEG)
            out.append(Design("mirror", (b, -b, b, -b), (g, -g, g, -g), hw, h))
        else:
            out.append(Design("free", tuple(rng.uniform(*AZIMUTH_RANGE_DEG, 4)), tuple(rng.uniform(*TILT_RANGE_DEG, 4)),
                              hw, h))
    return out


def evaluate(robot: Robot, controlled: np.ndarray, start: np.ndarray) -> dict:
    """Workspace kept and per-set bounds at the prototype's workspace poses."""
    st = solve_statics(robot, controlled, initial=start)
    keep = st.converged & st.valid_geometry
    X = st.xyz_rpy[keep]
    out = {"kept": float(st.in_workspace(robot).mean()), "solved": float(keep.mean()), "X": X, "at": controlled[keep]}
    for s in SETS:
        o = observability(robot, X, set_mask(robot, s))
        full = ~o.rank_deficient
        pos = np.where(full, o.position_bound_m * 1e3, np.inf)
        ori = np.where(full, np.rad2deg(o.orientation_bound_rad), np.inf)
        out[s] = {
            "deficient": float(o.rank_deficient.mean()) if X.size else 1.0,
            "pos_p50": float(np.median(pos)) if X.size else np.inf,
            "pos_p95": float(np.percentile(pos, 95)) if X.size else np.inf,
            "pos_max": float(pos.max()) if X.size else np.inf,
            "ori_p95": float(np.percentile(ori, 95)) if X.size else np.inf,
            "cond_max": float(np.max(np.where(full, o.condition, np.inf))) if X.size else np.inf,
            "obs": o,
        }
    sw = cable_kinematics(robot, rotation_from_rpy(X[:, 3:]), X[:, :3], jacobians=False).swivel_rad
    sw = wrap_angle(sw - np.median(sw, axis=0)) if X.size else sw
    out["swivel_range_deg"] = float(np.rad2deg(np.ptp(sw, axis=0)).max()) if X.size else np.nan
    return out


def evaluate_design(base: Robot, controlled: np.ndarray, start: np.ndarray, d: Design | None) -> dict:
    """:func:`evaluate` of design ``d`` applied to ``base`` (``None``: ``base`` itself; a pool
    item of :func:`map_jobs`)."""
    return evaluate(base if d is None else apply_design(base, d), controlled, start)


def admissible(ev: dict, ref: dict) -> bool:
    return (ev["solved"] == 1.0 and ev["kept"] >= MIN_KEPT and ev["swivel_range_deg"] <= MAX_SWIVEL_RANGE_DEG
            and ev["si"]["deficient"] == 0 and ev["sl"]["deficient"] == 0 and ev["si"]["cond_max"] <= MAX_SI_CONDITION
            and all(ev[s]["pos_p95"] <= 1.05 * ref[s]["pos_p95"] and ev[s]["ori_p95"] <= 1.05 * ref[s]["ori_p95"]
                    for s in ("sli", "li")))


def perturb(d: Design, rng) -> Design:
    """A random neighbour of a design in the same family, clipped to the stated ranges."""
    hw = float(np.clip(d.half_width_m + rng.normal(0, 0.01), *HALF_WIDTH_RANGE_M))
    h = float(np.clip(d.height_m + rng.normal(0, 0.02), *HEIGHT_RANGE_M))
    if d.family == "free":
        b = tuple(np.clip(np.array(d.azimuth_deg) + rng.normal(0, 10, 4), *AZIMUTH_RANGE_DEG))
        g = tuple(np.clip(np.array(d.tilt_deg) + rng.normal(0, 5, 4), *TILT_RANGE_DEG))
        return Design("free", b, g, hw, h)
    b = float(np.clip(d.azimuth_deg[0] + rng.normal(0, 10), *AZIMUTH_RANGE_DEG))
    g = float(np.clip(d.tilt_deg[0] + rng.normal(0, 5), *TILT_RANGE_DEG))
    return Design("mirror", (b, -b, b, -b), (g, -g, g, -g), hw, h)


def score(ev: dict, ref: dict) -> float:
    """Lower is better: the p95 si position bound relative to sli's, plus sl's p95 position and
    orientation bounds relative to the prototype's sl (so sl must not be traded away for si)."""
    return (ev["si"]["pos_p95"] / ref["sli"]["pos_p95"] / 10.0 + ev["sl"]["pos_p95"] / ref["sl"]["pos_p95"]
            + ev["sl"]["ori_p95"] / ref["sl"]["ori_p95"])


def print_table(rows, title):
    print(f"\n{title}")
    print(f"{'#':>3s} {'kept':>5s} {'swiv':>5s} | {'p95 position bound [mm]':^27s} | {'p95 orientation bound [deg]':^27s} "
          f"| {'max condition':^19s} | design")
    print(f"{'':>3s} {'[%]':>5s} {'[deg]':>5s} | " + " ".join(f"{s:>6s}" for s in SETS) + " | "
          + " ".join(f"{s:>6s}" for s in SETS) + " | " + " ".join(f"{s:>9s}" for s in ("sl", "si")) + " |")
    for k, (d, ev) in enumerate(rows):
        print(f"{k:3d} {100 * ev['kept']:5.1f} {ev['swivel_range_deg']:5.0f} | "
              + " ".join(f"{ev[s]['pos_p95']:6.2f}" if np.isfinite(ev[s]['pos_p95']) else f"{'rank':>6s}" for s in SETS) + " | "
              + " ".join(f"{ev[s]['ori_p95']:6.3f}" if np.isfinite(ev[s]['ori_p95']) else f"{'rank':>6s}" for s in SETS) + " | "
              + " ".join(f"{ev[s]['cond_max']:9.3g}" for s in ("sl", "si")) + f" | {d.label()}")


def robot_toml(base: Robot, d: Design, designed: Robot, note: str) -> str:
    """A robot file for ``designed`` (format of data/robots/irma_4cable.toml)."""
    def vec(v):
        return "[" + ", ".join(repr(float(x)) if abs(x) > 1e-15 else "0.0" for x in v) + "]"

    lines = [
        f"# {note}",
        "# Written by experiments/design_study.py (python experiments/design_study.py); see experiments/RESULTS.md.",
        f"# Design: {d.label()}",
        "# beta_i: pulley frame rotated about the world vertical; gamma_i: about the pulley's own y axis",
        "# (applied first); a': attachment square half-width and height. Everything else is the prototype's.",
        f'name = "{base.name} - si design"',
        f"controlled_coordinates = {list(base.controlled_coordinates)!r}".replace("'", '"'),
        "",
        "[platform]",
        f"mass_kg = {base.mass_kg}",
        f"center_of_mass_m = {vec(base.center_of_mass_m)}",
        "inertia_kg_m2 = [" + ", ".join(vec(r) for r in base.inertia_kg_m2) + "]",
        "",
        "[statics]",
        f"tension_min_n = {base.tension_min_n}",
        f"tension_max_n = {base.tension_max_n}",
    ]
    for i in range(designed.n_cables):
        F = designed.pulley_axes_world[i]
        lines += ["", "[[cables]]", f"entry_point_m = {vec(designed.entry_points_m[i])}",
                  f"pulley_x = {vec(F[0])}", f"pulley_y = {vec(F[1])}", f"pulley_z = {vec(F[2])}",
                  f"radius_m = {designed.radii_m[i]}", f"attachment_m = {vec(designed.attachments_m[i])}"]
    lines += ["", "[sensors]",
              f"length_std_m = {vec(base.length_std_m)}",
              f"swivel_std_deg = {vec(np.rad2deg(base.swivel_std_rad))}",
              f"roll_std_deg = {float(np.rad2deg(base.attitude_std_rad[0]))!r}",
              f"pitch_std_deg = {float(np.rad2deg(base.attitude_std_rad[1]))!r}",
              f"yaw_std_deg = {float(np.rad2deg(base.attitude_std_rad[2]))!r}", ""]
    return "\n".join(lines)


def plot_comparison(grid, inside, ref_ev, best_ev, z_m, path):
    """Position bound of sli, li, sl, si at one height: prototype (top) and design (bottom)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm

    xs, ys = np.unique(grid[:, 0]), np.unique(grid[:, 1])
    fig, axes = plt.subplots(2, 4, figsize=(11, 5.6), sharex=True, sharey=True)
    norm = LogNorm(1.0, 100.0)
    mesh = None
    for r, (label, ev) in enumerate((("prototype", ref_ev), ("si design", best_ev))):
        for c, s in enumerate(SETS):
            ax = axes[r, c]
            o = ev[s]["obs"]
            at = ev["grid_kept"]
            sel = np.isclose(at[:, 2], z_m) & np.isclose(at[:, 3], 0.0)
            V = np.full((ys.size, xs.size), np.nan)
            D = np.zeros((ys.size, xs.size), dtype=bool)
            ix = np.searchsorted(xs, at[sel, 0] - 1e-9)
            iy = np.searchsorted(ys, at[sel, 1] - 1e-9)
            V[iy, ix] = np.where(o.rank_deficient[sel], np.nan, o.position_bound_m[sel] * 1e3)
            D[iy, ix] = o.rank_deficient[sel]
            ax.pcolormesh(xs, ys, np.where(D, 1.0, np.nan), cmap="Greys", vmin=0, vmax=2.5, shading="nearest")
            mesh = ax.pcolormesh(xs, ys, np.clip(V, 1.0, 100.0), norm=norm, cmap="viridis", shading="nearest")
            ax.set_aspect("equal")
            ax.set_title(f"{label}: {s}", fontsize=9)
            if c == 0:
                ax.set_ylabel("y [m]")
            if r == 1:
                ax.set_xlabel("x [m]")
    fig.suptitle(f"RMS position bound at z = {z_m:.2f} m, yaw 0 (grey: rank deficient)", fontsize=10)
    fig.tight_layout(rect=(0, 0, 0.9, 1))
    cax = fig.add_axes((0.91, 0.15, 0.015, 0.7))
    fig.colorbar(mesh, cax=cax, label="RMS position bound sqrt(tr P_vv) [mm]", extend="both")
    fig.savefig(path, dpi=72)
    plt.close(fig)
    print(f"wrote {path} ({path.stat().st_size / 1024:.0f} KB)")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--designs", type=int, default=120, help="random designs (default 120)")
    ap.add_argument("--refine", type=int, default=25, help="local refinement steps per top design (default 25)")
    ap.add_argument("--step", type=float, default=0.1, help="search grid step in x, y, m (default 0.1)")
    ap.add_argument("--z-step", type=float, default=0.2, help="search grid step in z, m (default 0.2)")
    ap.add_argument("--check-step", type=float, default=0.05, help="final check grid step in x, y, m (default 0.05)")
    ap.add_argument("--check-z-step", type=float, default=0.2, help="final check grid step in z, m (default 0.2)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true", help="40 designs, 20 cm search grid, 10 cm check")
    ap.add_argument("--out", default=None,
                    help="robot file of the best design (default data/robots/irma_4cable_si_design.toml; "
                         "with --quick nothing is written unless --out is given)")
    ap.add_argument("--no-plots", action="store_true")
    ap.add_argument("--jobs", type=int, default=1,
                    help="worker processes for the design evaluations (default 1; the results do not depend on it; "
                         "the local refinement is one random walk and stays sequential)")
    args = ap.parse_args(argv)
    if args.quick:
        args.designs, args.refine, args.step, args.z_step, args.check_step, args.check_z_step = 40, 5, 0.2, 0.2, 0.1, 0.1
    base = load_robot()
    t0 = time.perf_counter()
    grid, X0, inside = static_workspace(base, args.step, np.arange(Z_RANGE_M[0], Z_RANGE_M[1] + 1e-9, args.z_step))
    C, S0 = grid[inside], X0[inside]
    print(f"prototype static workspace: {inside.sum()} poses (x, y step {args.step} m, z step {args.z_step} m) [{time.perf_counter() - t0:.1f} s]")
    rng = np.random.default_rng(args.seed)
    designs = candidates(rng, args.designs)
    evs = unwrap(map_jobs(partial(evaluate_design, base, C, S0), designs, jobs=args.jobs, progress="designs"),
                 labels=[d.label() for d in designs])
    results = list(zip(designs, evs))
    ref = results[0][1]
    ok = [(d, ev) for d, ev in results[1:] if admissible(ev, ref)]
    ok.sort(key=lambda de: score(de[1], ref))
    refined = []
    for d0, ev0 in tqdm(ok[:3], desc="local refinement"):
        for _ in range(args.refine):
            d1 = perturb(d0, rng)
            ev1 = evaluate(apply_design(base, d1), C, S0)
            if admissible(ev1, ref) and score(ev1, ref) < score(ev0, ref):
                d0, ev0 = d1, ev1
        refined.append((d0, ev0))
    ok = sorted(refined + ok[3:], key=lambda de: score(de[1], ref))
    print(f"\n{len(ok)} of {len(designs) - 1} designs admissible (see the rules above: statics everywhere, >= 95% of the "
          f"workspace kept, swivel sweep <= 120 deg, si and sl full rank, si condition <= 1e3, sli and li p95 bounds "
          f"within 5% of the prototype's)")
    print_table([results[0]] + results[1:4], "prototype (row 0) and the hand-picked candidates")
    print_table(ok[:8], "best admissible designs (ranked by score, see above)")
    if not ok:
        print("no admissible design: nothing written")
        return 1
    best = ok[0][0]
    # the finer check of the best design, against the prototype on the same grid
    zs = np.arange(Z_RANGE_M[0], Z_RANGE_M[1] + 1e-9, args.check_z_step)
    grid2, X2, inside2 = static_workspace(base, args.check_step, zs)
    C2, S2 = grid2[inside2], X2[inside2]
    designed = apply_design(base, best)
    ev_ref, ev_best = unwrap(map_jobs(partial(evaluate_design, base, C2, S2), [None, best], jobs=args.jobs))
    ev_best["grid_kept"] = ev_best["at"]
    ev_ref["grid_kept"] = ev_ref["at"]
    print_table([(PROTOTYPE, ev_ref), (best, ev_best)],
                f"check on a finer grid (x, y step {args.check_step} m, z step {args.check_z_step} m: {inside2.sum()} poses)")
    for s in SETS:
        r, b = ev_ref[s], ev_best[s]
        print(f"  {s:4s} rank deficient: prototype {100 * r['deficient']:5.1f}% -> design {100 * b['deficient']:5.1f}%; "
              f"median / max position bound {r['pos_p50']:.2f} / {r['pos_max']:.2f} -> {b['pos_p50']:.2f} / "
              f"{b['pos_max']:.2f} mm")
    si_vs_sli = ev_best["si"]["obs"].position_bound_m / ev_best["sli"]["obs"].position_bound_m
    print(f"  design: si position bound / sli position bound at the same pose: median {np.median(si_vs_sli):.1f}, "
          f"max {si_vs_sli.max():.1f}")
    if args.out is None and args.quick:
        print("--quick: robot file and figure not written (give --out to write the robot file)")
        print(f"total {time.perf_counter() - t0:.1f} s")
        return 0
    out = Path(args.out) if args.out else ROOT / "data" / "robots" / "irma_4cable_si_design.toml"
    note = ("IRMA L@B 4-cable prototype with re-oriented swivel pulleys: the si set (swivels + IMU) is full rank "
            "over the prototype's static workspace")
    out.write_text(robot_toml(base, best, designed, note))
    check = load_robot(out)
    assert np.allclose(check.pulley_axes_world, designed.pulley_axes_world, atol=1e-6)
    print(f"wrote {out}")
    if not args.no_plots:
        FIG_DIR.mkdir(parents=True, exist_ok=True)
        plot_comparison(grid2, inside2, ev_ref, ev_best, 0.4,
                        FIG_DIR / "design_position_bound.png")
    print(f"total {time.perf_counter() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
