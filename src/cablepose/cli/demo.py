"""``cablepose demo``: simulate a short noisy run, estimate it, print the errors."""

from __future__ import annotations

import time

from cablepose.cli.common import load_solvers, nonnegative_int, positive_int, print_summary, progress_printer


def cmd_demo(args) -> int:
    say = progress_printer(args.quiet)
    if say is None:
        return _demo(args, None)
    from cablepose.firstrun import heartbeat

    # as estimate: a terminal's status line at once and every quarter second while nothing else is
    # written (the imports, the simulation, a first run's compile), sparse lines into a pipe
    try:
        with heartbeat(say, pending="demo: starting") as stage_say:
            return _demo(args, stage_say)
    finally:
        say.finish()  # type: ignore[attr-defined]


def _demo(args, say) -> int:
    load_solvers(say, "demo", ("cablepose.solvers.dk", "cablepose.sim.simulate"))
    from cablepose.firstrun import compile_notice
    from cablepose.io.estimates import result_frame
    from cablepose.models.robot import load_robot
    from cablepose.pipeline import sensors_for
    from cablepose.sim.errors import load_errors
    from cablepose.sim.simulate import simulate
    from cablepose.sim.trajectories import Trajectory, paper_trajectory
    from cablepose.solvers.dk import solve_trajectory
    from cablepose.solvers.termination import paper_setting

    if args.out:
        from cablepose.io.atomic import check_output_path

        check_output_path(args.out)
    robot = load_robot(args.robot)
    args.sensors = sensors_for(robot, args.sensors)
    full = paper_trajectory(rate_hz=100.0)
    tr = Trajectory(full.t[: args.samples], full.controlled[: args.samples], full.description)
    print(f"demo: {robot.name}, first {len(tr)} samples of the eq. 18 path at 100 Hz, Table 3 Gaussian errors "
          f"(seed {args.seed}), sensors {args.sensors}, Algorithm 2 (3 sigma)", flush=True)
    progress = say or (lambda _m: None)
    progress("simulating")
    sim = simulate(robot, tr, load_errors(robot, "table3_gaussian"), seed=args.seed)
    term = paper_setting("B-3sigma", robot)
    with compile_notice(progress):
        progress(f"dk: solving {len(tr)} rows")
        t0 = time.perf_counter()
        traj = solve_trajectory(robot, sim.measurements, term, sensors=args.sensors, progress=not args.quiet)
        elapsed = time.perf_counter() - t0
    frame = result_frame(robot, sim.t, traj, "dk")
    print_summary(frame, elapsed, sim.truth)
    if args.out:
        from cablepose.io.logs import write_table

        write_table(frame, args.out)
        print(f"wrote {args.out}")
    return 0


def add_parser(sub) -> None:
    d = sub.add_parser("demo", help="simulate a short noisy run of the prototype, estimate it, print the errors",
                       description="Simulate the first SAMPLES samples of the paper's eq. 18 path at 100 Hz with "
                                   "Table 3 Gaussian sensor errors, estimate every sample with per-sample DK "
                                   "(Algorithm 2, 3 sigma) and print the errors against the ground truth.")
    d.add_argument("--robot", default=None, help="robot TOML file (default: the shipped 4-cable prototype)")
    d.add_argument("--samples", type=positive_int, default=2000,
                   help="number of samples, 100 per second of the path (>= 1, default 2000 = 20 s)")
    d.add_argument("--sensors", default=None,
                   help="sensor set: letters s (swivel angles), l (cable lengths), i (IMU attitude); default: the robot's (sli with swivel pulleys, li with plain anchors only)")
    d.add_argument("--seed", type=nonnegative_int, default=0, help="random seed of the sensor errors (default 0)")
    d.add_argument("--out", default=None, help="optionally write the estimate table (.csv or .parquet)")
    d.add_argument("--quiet", action="store_true", help="no progress bar")
    d.set_defaults(func=cmd_demo)
