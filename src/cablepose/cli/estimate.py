"""``cablepose estimate``: estimate the pose of every sample of a log."""

from __future__ import annotations

import time

import numpy as np

from cablepose.cli.common import _add_termination_options, _initial, _print_summary, _termination
from cablepose.models.robot import load_robot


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


def add_parser(sub) -> None:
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


