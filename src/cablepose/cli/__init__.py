"""Command line: ``cablepose estimate | simulate | demo``.

Inputs and outputs are SI; degrees appear only in options named ``..._deg``.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from cablepose.models.robot import RobotFileError, load_robot

__all__ = ["main"]


def _add_termination_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("termination (SPEC section 4)")
    g.add_argument("--itc", choices=["A", "B"], default="B",
                   help="stopping set: A = ITCs 1-4 (Algorithm 1), B = ITCs 1-3 and 5 (Algorithm 2; default)")
    g.add_argument("--k-sigma", type=float, default=3.0,
                   help="set B: per-residual thresholds T_r,i = k * sigma_i of the robot file (default 3)")
    g.add_argument("--residual-norm-tol", type=float, default=1e-8, help="set A: T_||r|| (m and rad; default 1e-8)")
    g.add_argument("--max-iterations", type=int, default=100, help="T_k (default 100)")
    g.add_argument("--step-tol", type=float, default=1e-4, help="T_||dzeta|| (default 1e-4)")
    g.add_argument("--grad-tol", type=float, default=1e-4, help="T_||grad f|| (default 1e-4)")
    g.add_argument("--max-condition", type=float, default=1e6,
                   help="whitened-Jacobian condition number above which a sample is rank deficient (default 1e6)")


def _termination(args, robot):
    from cablepose.solvers.termination import set_a, set_b

    common = dict(max_iterations=args.max_iterations, step_tol=args.step_tol, grad_tol=args.grad_tol,
                  max_condition=args.max_condition)
    if args.itc == "A":
        return set_a(args.residual_norm_tol, **common)
    return set_b(robot, args.k_sigma, **common)


def _initial(args) -> np.ndarray:
    from cablepose.solvers.termination import PAPER_INITIAL_GUESS

    guess = PAPER_INITIAL_GUESS.copy()
    if args.initial_xyz_m is not None:
        guess[:3] = args.initial_xyz_m
    if args.initial_rpy_deg is not None:
        guess[3:] = np.deg2rad(args.initial_rpy_deg)
    return guess


def _print_summary(frame, elapsed_s, truth=None, out=None) -> None:
    from cablepose.io.estimates import error_summary

    out = sys.stdout if out is None else out
    n = len(frame)
    counts = frame["status"].value_counts()
    print(f"{n} samples in {elapsed_s:.2f} s ({1e3 * elapsed_s / max(n, 1):.3f} ms per sample)", file=out)
    for status, c in counts.items():
        print(f"  {status:24s} {c}", file=out)
    if truth is not None:
        est = frame[["x", "y", "z", "roll", "pitch", "yaw"]].to_numpy()
        s = error_summary(est, truth)
        print(
            f"errors vs ground truth over {s['solved']} solved samples: position mean {s['mean_pos_cm']:.3f} cm, "
            f"max {s['max_pos_cm']:.3f} cm; orientation mean {s['mean_ori_deg']:.3f} deg, max {s['max_ori_deg']:.3f} deg",
            file=out,
        )


def _prior(args):
    from cablepose.smoothing.motion import MotionPrior

    return MotionPrior(speed_mps=args.prior_speed, angular_rate_radps=np.deg2rad(args.prior_rate_deg),
                       model=args.prior_model, accel_mps2=args.prior_accel,
                       angular_accel_radps2=np.deg2rad(args.prior_angular_accel_deg))


def run_estimate(robot, log, args, mode: str):
    """Estimate a log in the requested mode; returns (estimate frame, seconds, note)."""
    from cablepose.io.estimates import estimate_frame

    term = _termination(args, robot)
    progress = not args.quiet
    t0 = time.perf_counter()
    note = ""
    if mode in ("dk", "batch"):
        if mode == "dk":
            from cablepose.solvers.dk import solve_trajectory

            traj = solve_trajectory(robot, log.measurements, term, _initial(args), sensors=args.sensors, progress=progress)
        else:
            from cablepose.solvers.batch import solve_batch

            traj = solve_batch(robot, log.measurements, term, sensors=args.sensors, guess_method=args.guess,
                               guess_stride=args.guess_stride)
        elapsed = time.perf_counter() - t0
        frame = estimate_frame(robot, log.t, traj.xyz_rpy, traj.status, traj.iterations, mode, cost=traj.cost,
                               grad_norm=traj.grad_norm, step_norm=traj.step_norm, condition=traj.condition,
                               covariance=traj.covariance, residuals=traj.residuals, message=traj.message)
        return frame, elapsed, note
    if mode == "smooth":
        from cablepose.smoothing.smoother import smooth_trajectory

        res = smooth_trajectory(robot, log.t, log.measurements, prior=_prior(args), sensors=args.sensors,
                                init_termination=term, marginals=not args.no_marginals, progress=progress)
        note = f"smoother: {res.stop_reason} after {int(res.iterations[0]) if len(res.iterations) else 0} iterations"
    elif mode == "window":
        from cablepose.smoothing.window import run_window

        res = run_window(robot, log.t, log.measurements, args.lag, prior=_prior(args), sensors=args.sensors,
                         initial=_initial(args), init_termination=term, progress=progress,
                         covariance=not args.no_marginals)
        note = res.stop_reason
    else:
        raise ValueError(f"--mode: unknown mode {mode!r}")
    elapsed = time.perf_counter() - t0
    frame = estimate_frame(robot, log.t, res.xyz_rpy, res.status, res.iterations, mode, cost=res.cost,
                           covariance=res.covariance, residuals=res.residuals, message=res.message)
    return frame, elapsed, note


def cmd_estimate(args) -> int:
    from cablepose.io.logs import read_log, require_sensors, write_table

    robot = load_robot(args.robot)
    log = read_log(args.log, robot)
    require_sensors(log, robot, args.sensors)
    frame, elapsed, note = run_estimate(robot, log, args, args.mode)
    write_table(frame, args.out)
    if note:
        print(note)
    _print_summary(frame, elapsed, log.ground_truth)
    print(f"wrote {args.out}")
    return 0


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
                        title=f"{robot.name}: {tr.description.get('kind')}")
        print(f"wrote {args.plot}")
    return 0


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


def build_parser() -> argparse.ArgumentParser:
    from cablepose import __version__

    p = argparse.ArgumentParser(prog="cablepose", description="Pose estimation for underactuated cable robots")
    p.add_argument("--version", action="version", version=f"cablepose {__version__}")
    sub = p.add_subparsers(dest="command", required=True)

    e = sub.add_parser("estimate", help="estimate the pose of every sample of a log")
    e.add_argument("log", help="log file (.csv or .parquet; SPEC section 9 columns)")
    e.add_argument("--robot", default=None, help="robot TOML file (default: the shipped 4-cable prototype)")
    e.add_argument("--sensors", default="sli", help="sensor set: letters s (swivel), l (lengths), i (IMU); default sli")
    e.add_argument("--mode", default="dk", choices=["dk", "batch", "window", "smooth"],
                   help="dk: per-sample DK on GTSAM, warm-started (default); batch: the same estimator vectorized "
                        "in numpy; window: sliding-window smoother (iSAM2); smooth: whole-trajectory smoother")
    e.add_argument("--out", required=True, help="estimate table to write (.csv or .parquet)")
    e.add_argument("--initial-xyz-m", type=float, nargs=3, default=None, metavar=("X", "Y", "Z"),
                   help="first-sample guess position (default the paper's zeta_0)")
    e.add_argument("--initial-rpy-deg", type=float, nargs=3, default=None, metavar=("ROLL", "PITCH", "YAW"),
                   help="first-sample guess attitude in degrees")
    e.add_argument("--quiet", action="store_true", help="no progress bar")
    g = e.add_argument_group("batch mode")
    g.add_argument("--guess", choices=["decimated", "imu"], default="decimated",
                   help="per-sample starting guesses: DK on every GUESS_STRIDE-th sample, interpolated (default), "
                        "or the IMU attitude with a least-squares position from the lengths")
    g.add_argument("--guess-stride", type=int, default=50)
    g = e.add_argument_group("smoothers (window, smooth)")
    g.add_argument("--lag", type=float, default=1.0, help="window: lag in seconds (default 1)")
    g.add_argument("--prior-model", choices=["random_walk", "constant_velocity"], default="random_walk")
    g.add_argument("--prior-speed", type=float, default=0.01,
                   help="motion prior: translation std per second between samples, m/s (default 0.01)")
    g.add_argument("--prior-rate-deg", type=float, default=np.rad2deg(0.01),
                   help="motion prior: rotation std per second, deg/s (default 0.57)")
    g.add_argument("--prior-accel", type=float, default=0.01, help="constant velocity: m/s^2 (default 0.01)")
    g.add_argument("--prior-angular-accel-deg", type=float, default=np.rad2deg(0.01),
                   help="constant velocity: deg/s^2 (default 0.57)")
    g.add_argument("--no-marginals", action="store_true",
                   help="skip the per-row pose uncertainty (the smoothers' marginal covariances)")
    _add_termination_options(e)
    e.set_defaults(func=cmd_estimate)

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

    d = sub.add_parser("demo", help="simulate a short noisy run of the prototype, estimate it, print the errors")
    d.add_argument("--robot", default=None)
    d.add_argument("--samples", type=int, default=2000)
    d.add_argument("--sensors", default="sli")
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--out", default=None, help="optionally write the estimate table")
    d.add_argument("--quiet", action="store_true")
    d.set_defaults(func=cmd_demo)
    return p


def main(argv=None) -> int:
    from cablepose.io.logs import LogFormatError
    from cablepose.sim.errors import ErrorConfigError

    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (RobotFileError, LogFormatError, ErrorConfigError, ValueError, FileNotFoundError) as exc:
        print(f"cablepose: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
