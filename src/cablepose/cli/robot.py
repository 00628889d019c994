"""``cablepose robot check ROBOT.toml``: validate a robot file and print its workspace and the
conditioning of each sensor set it supports.

The file is loaded with every check of :func:`cablepose.models.robot.load_robot` (an error
names the field and exits 2). Then a grid of commanded positions inside the middle of the
workspace box (yaw 0) is solved for statics (:func:`cablepose.sim.statics.solve_statics`:
the free coordinates of an underactuated robot, the tension distribution of a robot with 6
or more cables), and at the reachable poses (every tension inside the file's limits) the
Cramer-Rao bound and the whitened-Jacobian condition of each sensor set are summarized
(:func:`cablepose.models.observability.observability`).
"""

from __future__ import annotations

__all__ = ["check_robot", "add_parser"]

_SETS = ("l", "li", "sl", "si", "sli")


def _grid(robot, points: int, fraction: float):
    import numpy as np

    from cablepose.solvers.plausibility import workspace_box
    from cablepose.sim.trajectories import workspace_grid

    box = workspace_box(robot)
    c, half = box.mean(axis=0), 0.5 * fraction * (box[1] - box[0])
    c[:2] = np.asarray(robot.entry_points_m)[:, :2].mean(axis=0)
    axes = [np.linspace(c[k] - half[k], c[k] + half[k], points) for k in range(3)]
    return workspace_grid(*axes)


def check_robot(robot, points: int = 5, fraction: float = 0.6) -> list[str]:
    """The report's lines for a loaded robot (see the module docstring)."""
    import numpy as np  # here, not at module level: the CLI's start-up parses without numpy

    from cablepose.models.measurements import robot_sensor_letters
    from cablepose.models.observability import observability
    from cablepose.sim.statics import solve_statics
    from cablepose.sim.trajectories import robot_controlled
    from cablepose.solvers.plausibility import workspace_box

    n = robot.n_cables
    models = robot.cable_models or ("swivel_pulley",) * n
    pulleys = int(robot.swivel_cables.sum())
    box = workspace_box(robot)
    lines = [
        f"robot:         {robot.name} ({robot.source})",
        f"cables:        {n} ({pulleys} swivel pulley{'s' if pulleys != 1 else ''}, {n - pulleys} plain "
        f"anchor{'s' if n - pulleys != 1 else ''}); configuration {robot.configuration}",
        f"controlled:    {', '.join(robot.controlled_coordinates)}"
        + ("" if n >= 6 else f" (the other {6 - n} coordinates follow from statics)"),
        f"sensor letters: {robot_sensor_letters(robot)}" + ("" if robot.has_swivels else
                                                           " (no swivel pulley: no 's')"),
        f"platform:      {robot.mass_kg:g} kg; tension limits {robot.tension_min_n:g}-{robot.tension_max_n:g} N",
        "workspace box: x {:.3f}..{:.3f}, y {:.3f}..{:.3f}, z {:.3f}..{:.3f} m".format(*box.T.ravel())
        + (" (declared)" if robot.workspace_box_m is not None else " (default from the exit points)"),
    ]
    for i, m in enumerate(models):
        d = robot.entry_points_m[i]
        lines.append(f"  cable {i + 1}: {m:13s} exit ({d[0]:.3f}, {d[1]:.3f}, {d[2]:.3f}) m"
                     + (f", radius {robot.radii_m[i]:.3f} m" if m == "swivel_pulley" else ""))
    G = _grid(robot, points, fraction)
    st = solve_statics(robot, robot_controlled(robot, G))
    reach = st.in_workspace(robot)
    tau = st.tensions_n[reach]
    lines.append(f"statics on a {points}x{points}x{points} grid over the middle {fraction:.0%} of the box (yaw 0): "
                 f"{int(reach.sum())}/{G.shape[0]} poses reachable (converged, every tension inside the limits)"
                 + (f"; tensions {tau.min():.1f}-{tau.max():.1f} N" if reach.any() else ""))
    if not reach.any():
        lines.append("no reachable pose on the grid: check the geometry, the mass and the tension limits")
        return lines
    X = st.xyz_rpy[reach]
    tilt = np.degrees(np.abs(X[:, 3:5]).max())
    if n < 6:
        lines.append(f"  largest roll/pitch at equilibrium: {tilt:.2f} deg")
    lines.append("sensor set  rank-deficient  condition (median, max)  position bound mm (median, max)  "
                 "orientation bound deg (median, max)")
    for s in _SETS:
        if "s" in s and not robot.has_swivels:
            continue
        o = observability(robot, X, s)
        good = ~o.rank_deficient
        row = f"  {s:9s} {1 - good.mean():14.0%}"
        if good.any():
            c = o.condition[good]
            p = o.position_bound_m[good] * 1e3
            q = np.degrees(o.orientation_bound_rad[good])
            row += (f"  {np.median(c):10.3g} {c.max():10.3g}  {np.median(p):14.3f} {p.max():10.3f}"
                    f"  {np.median(q):16.3f} {q.max():10.3f}")
        else:
            row += "  (unobservable: fewer than 6 independent channels or a singular Jacobian)"
        lines.append(row)
    return lines


def cmd_robot(args) -> int:
    from cablepose.models.robot import load_robot

    robot = load_robot(args.robot)
    for line in check_robot(robot, points=args.points, fraction=args.fraction):
        print(line)
    print("robot file OK")
    return 0


def add_parser(sub) -> None:
    r = sub.add_parser("robot", help="check a robot file: validate it, print its workspace and conditioning",
                       description="Validate a robot TOML file (an error names the field and exits 2) and print "
                                   "its cables, workspace box, the poses reachable by statics on a grid, and the "
                                   "Cramer-Rao bound and condition of each sensor set there.")
    r.add_argument("action", choices=["check"], help="check: validate and summarize")
    r.add_argument("robot", help="robot TOML file")
    r.add_argument("--points", type=int, default=5, help="grid points per axis (default 5)")
    r.add_argument("--fraction", type=float, default=0.6,
                   help="grid extent as a fraction of the workspace box (default 0.6)")
    r.set_defaults(func=cmd_robot)
