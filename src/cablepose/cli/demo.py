"""``cablepose demo``: simulate a short noisy run, estimate it, print the errors."""

from __future__ import annotations

import time


from cablepose.cli.common import _print_summary
from cablepose.models.robot import load_robot


def cmd_demo(args) -> int:
    from cablepose.solvers.dk import solve_trajectory
    from cablepose.io.estimates import estimate_frame
    from cablepose.sim.errors import load_errors
    from cablepose.sim.simulate import simulate
    from cablepose.sim.trajectories import paper_trajectory
    from cablepose.solvers.termination import paper_setting

    robot = load_robot(args.robot)
    full = paper_trajectory(rate_hz=100.0)
    from cablepose.sim.trajectories import Trajectory

    tr = Trajectory(full.t[: args.samples], full.controlled[: args.samples], full.description)
    print(f"demo: {robot.name}, first {len(tr)} samples of the eq. 18 path at 100 Hz, Table 3 Gaussian errors "
          f"(seed {args.seed}), sensors {args.sensors}, Algorithm 2 (3 sigma)")
    sim = simulate(robot, tr, load_errors(robot, "table3_gaussian"), seed=args.seed)
    term = paper_setting("B-3sigma", robot)
    t0 = time.perf_counter()
    traj = solve_trajectory(robot, sim.measurements, term, sensors=args.sensors, progress=not args.quiet)
    elapsed = time.perf_counter() - t0
    frame = estimate_frame(robot, sim.t, traj.xyz_rpy, traj.status, traj.iterations, "dk", covariance=traj.covariance)
    _print_summary(frame, elapsed, sim.truth)
    if args.out:
        from cablepose.io.logs import write_table

        write_table(frame, args.out)
        print(f"wrote {args.out}")
    return 0


def add_parser(sub) -> None:
    d = sub.add_parser("demo", help="simulate a short noisy run of the prototype, estimate it, print the errors")
    d.add_argument("--robot", default=None)
    d.add_argument("--samples", type=int, default=2000)
    d.add_argument("--sensors", default="sli")
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--out", default=None, help="optionally write the estimate table")
    d.add_argument("--quiet", action="store_true")
    d.set_defaults(func=cmd_demo)

