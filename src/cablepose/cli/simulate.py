"""``cablepose simulate``: simulate a log of the robot along a path."""

from __future__ import annotations

import time

import numpy as np

from cablepose.models.robot import load_robot


def _trajectory(args):
    from cablepose.sim.trajectories import paper_trajectory, waypoints_from_csv

    if args.trajectory == "paper":
        return paper_trajectory(rate_hz=args.rate, speed_mps=args.speed, samples=args.samples)
    tr = waypoints_from_csv(args.trajectory, speed_mps=args.speed, rate_hz=args.rate)
    if args.samples is not None:
        from cablepose.sim.trajectories import Trajectory

        tr = Trajectory(tr.t[: args.samples], tr.controlled[: args.samples], tr.description)
    return tr


def cmd_simulate(args) -> int:
    from cablepose.plots import plot_simulation
    from cablepose.sim.errors import load_errors
    from cablepose.sim.simulate import save_simulation, simulate

    robot = load_robot(args.robot)
    errors = load_errors(robot, args.errors)
    t0 = time.perf_counter()
    tr = _trajectory(args)
    sim = simulate(robot, tr, errors, seed=args.seed)
    elapsed = time.perf_counter() - t0
    save_simulation(robot, sim, args.out)
    md = sim.metadata
    X, tau = sim.truth, sim.tensions_n
    print(f"simulated {len(sim)} samples in {elapsed:.2f} s ({args.errors} errors, seed {args.seed})")
    print(f"  roll  {np.rad2deg(X[:, 3].min()):+.3f} .. {np.rad2deg(X[:, 3].max()):+.3f} deg")
    print(f"  pitch {np.rad2deg(X[:, 4].min()):+.3f} .. {np.rad2deg(X[:, 4].max()):+.3f} deg")
    print(f"  tensions {np.nanmin(tau):.2f} .. {np.nanmax(tau):.2f} N; "
          f"{md['outside_tension_bounds']} samples outside {robot.tension_min_n:g}-{robot.tension_max_n:g} N, "
          f"{md['slack_samples']} with a slack cable, {md['statics_not_converged']} statics failures")
    print(f"wrote {args.out}")
    if args.plot:
        plot_simulation(sim.t, X, tau, args.plot, (robot.tension_min_n, robot.tension_max_n),
                        title=f"{robot.name}: simulated {len(sim)} samples, {args.errors} errors, seed {args.seed}",
                        measurements=sim.measurements, clean=sim.clean, channel_names=robot.channel_names)
        print(f"wrote {args.plot}")
    return 0


def add_parser(sub) -> None:
    s = sub.add_parser("simulate", help="simulate a log of the robot along a path")
    s.add_argument("--robot", default=None, help="robot TOML file (default: the shipped 4-cable prototype)")
    s.add_argument("--trajectory", default="paper", help="'paper' (eq. 18) or a CSV of waypoints x, y, z[, yaw]")
    s.add_argument("--rate", type=float, default=100.0, help="sampling rate in Hz (default 100)")
    s.add_argument("--speed", type=float, default=0.01, help="path speed in m/s (default 0.01)")
    s.add_argument("--samples", type=int, default=None,
                   help="paper path: set the rate so the path has exactly this many samples (73891 = the paper's N); "
                        "waypoints: keep the first SAMPLES")
    s.add_argument("--errors", default="table3_gaussian",
                   help="error configuration TOML, or a shipped one: table3_gaussian, realistic, appendix_uniform, none")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--out", required=True, help="log to write (.csv or .parquet)")
    s.add_argument("--plot", default=None, help="PNG: 3D path, orientation and tensions over time")
    s.set_defaults(func=cmd_simulate)


