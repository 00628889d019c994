"""``cablepose simulate``: simulate a log of the robot, quasi-static along a path or dynamic
(a free swing with the winches locked, or the winches driven along a path).

Options are SI; degrees only in options named ``_deg`` and milliseconds only in options named
``_ms``, converted here at the edge.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

from cablepose.cli.common import ConfigError, finite_float, nonnegative_float, positive_float, positive_int
from cablepose.errors import OptionError

METHODS = ("LSODA", "DOP853", "Radau", "BDF", "RK45")
#: the named paths of ``--trajectory`` (anything else is a waypoint CSV)
TRAJECTORIES = ("paper", "workspace", "swing")


def _trajectory_quasi_static(args, robot):
    from cablepose.sim.trajectories import Trajectory, paper_trajectory, waypoints_from_csv, workspace_raster

    speed = 0.01 if args.speed is None else args.speed
    if args.trajectory == "workspace":
        tr = workspace_raster(robot, rate_hz=args.rate, speed_mps=speed,
                              duration_s=None if args.samples is not None else args.duration)
        if args.samples is not None:
            tr = Trajectory(tr.t[: args.samples], tr.controlled[: args.samples], tr.description)
    elif args.trajectory == "paper":
        tr = paper_trajectory(rate_hz=args.rate, speed_mps=speed, samples=args.samples,
                              duration_s=None if args.samples is not None else args.duration)
    else:
        tr = waypoints_from_csv(args.trajectory, speed_mps=speed, rate_hz=args.rate)
        if args.samples is not None:
            tr = Trajectory(tr.t[: args.samples], tr.controlled[: args.samples], tr.description)
    if args.duration is not None:
        n = int(math.floor(args.duration * tr.description["rate_hz"] + 1e-9)) + 1
        tr = Trajectory(tr.t[:n], tr.controlled[:n], {**tr.description, "duration_s": float(tr.t[:n][-1])})
    return tr


def _trajectory_driven(args, robot):
    import numpy as np

    from cablepose.sim.trajectories import (Trajectory, driven_paper_trajectory, read_waypoints, trapezoidal_profile,
                                            workspace_setpoints)

    speed = 0.3 if args.speed is None else args.speed
    plan_rate = max(50.0, min(args.rate, 200.0))
    if args.trajectory in ("paper", "workspace"):
        points = workspace_setpoints(robot) if args.trajectory == "workspace" else None
        return driven_paper_trajectory(rate_hz=plan_rate, speed_mps=speed, accel_mps2=args.accel,
                                       dwell_s=args.dwell_s, points=points)
    W, yaw = read_waypoints(args.trajectory)
    t, c = trapezoidal_profile(W, speed, args.accel, plan_rate, args.dwell_s, yaw)
    return Trajectory(t, c, {"kind": "waypoints_driven", "file": str(args.trajectory), "rate_hz": plan_rate,
                             "speed_mps": speed, "accel_mps2": args.accel, "dwell_s": args.dwell_s,
                             "setpoints": int(np.asarray(W).shape[0]), "profile": "trapezoidal, stop at every waypoint"})


def _streams(args):
    from cablepose.sim.streams import Stream, StreamConfig

    def rate(specific, encoder=None):
        r = specific if specific is not None else encoder
        if r is not None and r > args.rate * (1 + 1e-9):
            raise ConfigError(f"a stream rate of {r:g} Hz exceeds the log rate --rate {args.rate:g} Hz")
        return r

    ms = 1e-3
    mount = [math.radians(v) for v in args.ahrs_mounting_deg] if args.ahrs_mounting_deg else (0.0, 0.0, 0.0)
    return StreamConfig(
        lengths=Stream(rate(args.length_rate, args.encoder_rate), args.length_latency_ms * ms),
        swivels=Stream(rate(args.swivel_rate, args.encoder_rate), args.swivel_latency_ms * ms),
        attitude=Stream(rate(args.ahrs_rate), args.ahrs_latency_ms * ms),
        ahrs_mounting_rpy_rad=tuple(mount),
    )


def _validate(args) -> None:
    dynamic = args.trajectory == "swing" or args.dynamics
    if args.startup_poses is not None:
        if dynamic or args.trajectory != "paper" or args.samples is not None or args.duration is not None:
            raise ConfigError("--startup-poses is a path of its own (quasi-static, with --rate and --dwell-s): "
                              "not with --trajectory, --dynamics, --samples or --duration")
        if not 2 <= args.startup_poses <= 27:
            raise ConfigError(f"--startup-poses: expected 2..27 static poses, got {args.startup_poses}")
    if dynamic and args.samples is not None:
        raise ConfigError("--samples applies to quasi-static paths only; use --duration S and --rate HZ "
                          "with dynamic simulations")
    if not dynamic:
        for opt, val in (("--swing-amplitude-deg", args.swing_amplitude_deg), ("--center-xyz-m", args.center_xyz_m),
                         ("--method", args.method), ("--rtol", args.rtol)):
            if val is not None:
                raise ConfigError(f"{opt} applies to dynamic simulations only (--trajectory swing or --dynamics)")


def cmd_simulate(args) -> int:
    from cablepose.io.atomic import check_output_path

    _validate(args)
    if args.trajectory not in TRAJECTORIES and not Path(args.trajectory).is_file():
        raise OptionError(f"--trajectory {args.trajectory!r}: neither a named path ({', '.join(TRAJECTORIES)}) "
                          "nor a waypoint CSV file (x, y, z in m, optional yaw in rad)")
    check_output_path(args.out, inputs=[args.robot, args.trajectory if args.trajectory not in TRAJECTORIES
                                        else None, args.errors])
    if args.plot:
        check_output_path(args.plot, suffixes=(".png",), option="--plot")

    from cablepose.models.robot import load_robot
    from cablepose.sim.errors import load_errors

    robot = load_robot(args.robot)
    errors = load_errors(robot, args.errors)
    streams = _streams(args)
    say = (lambda *a, **k: None) if args.quiet else print
    t0 = time.perf_counter()
    try:
        sim = _run(args, robot, errors, streams)
    except RuntimeError as exc:
        from cablepose.sim.dynamics import DynamicsError

        if isinstance(exc, DynamicsError):  # caused by the options (start pose, amplitudes, path)
            raise ConfigError(f"dynamic simulation: {exc}") from exc
        raise
    elapsed = time.perf_counter() - t0
    _report(args, robot, sim, elapsed, say)
    return 0


def _planned_rows(args, speed_default: float, robot=None) -> tuple[float, str]:
    """Rows the simulation will have (known before any array is built) and the options that set it."""
    if args.samples is not None:
        return float(args.samples), f"--samples {args.samples}"
    if args.duration is not None:
        return args.duration * args.rate + 1, f"--rate {args.rate:g} Hz x --duration {args.duration:g} s"
    if args.trajectory == "swing":
        return 49.0 * args.rate + 1, f"--rate {args.rate:g} Hz x the swing's 49 s"
    speed = speed_default if args.speed is None else args.speed
    if args.trajectory == "paper":
        return 36.5 / speed * args.rate + 1, f"--rate {args.rate:g} Hz x the paper path's {36.5 / speed:.4g} s"
    if args.trajectory == "workspace" and robot is not None:
        import numpy as np

        from cablepose.sim.trajectories import workspace_setpoints

        length = float(np.linalg.norm(np.diff(workspace_setpoints(robot), axis=0), axis=1).sum())
        return length / speed * args.rate + 1, f"--rate {args.rate:g} Hz x the workspace path's {length / speed:.4g} s"
    return 0.0, ""  # a waypoint file: checked once its length is known


def _swing_center(args, robot) -> tuple[float, float, float]:
    """The swing's default equilibrium: (0, 0, 0.5 m) on the shipped prototype (no --robot), the
    centre of the robot's workspace with --robot (below the exit points' centroid, mid-height)."""
    if args.robot is None:
        return (0.0, 0.0, 0.5)
    from cablepose.sim.trajectories import workspace_center

    return tuple(float(v) for v in workspace_center(robot))


def _run(args, robot, errors, streams):
    from cablepose.sim.simulate import check_simulation_size, simulate

    if args.startup_poses is not None:
        from cablepose.sim.startup import startup_session

        return startup_session(robot, args.startup_poses, errors, args.seed, rate_hz=args.rate, dwell_s=args.dwell_s)

    rows, what = _planned_rows(args, 0.3 if args.dynamics else 0.01, robot)
    check_simulation_size(robot, rows, what)  # before anything is allocated (issue 20)

    dyn_kw = {}
    if args.method is not None:
        dyn_kw["method"] = args.method
    if args.rtol is not None:
        dyn_kw["rtol"] = args.rtol
    if args.trajectory == "swing":
        from cablepose.sim.dynamics import simulate_swing

        center = tuple(args.center_xyz_m or _swing_center(args, robot)) + (math.radians(args.center_yaw_deg),)
        duration = 49.0 if args.duration is None else args.duration
        sim = simulate_swing(robot, duration, args.rate, errors, args.seed, streams, center=center,
                             amplitude_deg=args.swing_amplitude_deg, progress=not args.quiet, **dyn_kw)
    elif args.dynamics:
        from cablepose.sim.dynamics import simulate_driven

        tr = _trajectory_driven(args, robot)
        sim = simulate_driven(robot, tr, args.rate, errors, args.seed, streams, duration_s=args.duration,
                              progress=not args.quiet, **dyn_kw)
    else:
        tr = _trajectory_quasi_static(args, robot)
        sim = simulate(robot, tr, errors, seed=args.seed, streams=streams,
                       slack=getattr(args, "truth", "settled") == "settled")
    return sim


def _report(args, robot, sim, elapsed, say) -> None:
    import numpy as np

    from cablepose.sim.simulate import save_simulation

    sim.metadata["command"] = "cablepose simulate " + " ".join(getattr(args, "_argv", []) or [])
    save_simulation(robot, sim, args.out)
    md = sim.metadata
    X, tau = sim.truth, sim.tensions_n
    kind = md["trajectory"].get("kind")
    say(f"simulated {len(sim)} samples ({md['simulator']}, {kind}) in {elapsed:.2f} s "
        f"({args.errors} errors, seed {args.seed})")
    for k, name in ((3, "roll "), (4, "pitch"), (5, "yaw  ")):
        say(f"  {name} {np.rad2deg(np.nanmin(X[:, k])):+.3f} .. {np.rad2deg(np.nanmax(X[:, k])):+.3f} deg")
    if "motion_summary" in md:
        ms = md["motion_summary"]
        say(f"  speed mean {ms['speed_mean_mps']:.3f} m/s, p95 {ms['speed_p95_mps']:.3f}, max {ms['speed_max_mps']:.3f}; "
            f"angular rate max {ms['angular_rate_max_deg_s']:.0f} deg/s; integrator {md['dynamics']['method']} "
            f"rtol {md['dynamics']['rtol']:g}, {md['dynamics']['nfev']} evaluations")
    say(f"  tensions {np.nanmin(tau):.2f} .. {np.nanmax(tau):.2f} N; "
        f"{md['outside_tension_bounds']} samples outside {robot.tension_min_n:g}-{robot.tension_max_n:g} N, "
        f"{md['slack_samples']} with a slack cable, {md['statics_not_converged']} statics failures")
    from cablepose.models.measurements import robot_sensor_letters

    letters = robot_sensor_letters(robot)
    say(f"  sensors: {letters}" + ("" if robot.has_swivels else " (no swivel pulleys: the sigma columns are empty)"))
    traj = md["trajectory"]
    if traj.get("kind") == "swing" and traj.get("push_scale", 1.0) < 1.0:
        taut = ", ".join("-" if a is None else f"{a:.2g}" for a in traj["taut_amplitude_deg"])
        say(f"  the swing is capped at the amplitudes that keep every cable taut (roll, pitch, yaw {taut} deg; pushes x{traj['push_scale']:.2g})")
    say(f"wrote {args.out}")
    if args.plot:
        from cablepose.plots import plot_simulation

        plot_simulation(sim.t, X, tau, args.plot, (robot.tension_min_n, robot.tension_max_n),
                        title=f"{robot.name}: simulated {len(sim)} samples ({kind}), {args.errors} errors, "
                              f"seed {args.seed}",
                        measurements=sim.measurements, clean=sim.clean, channel_names=robot.channel_names)
        say(f"wrote {args.plot}")


def add_parser(sub) -> None:
    s = sub.add_parser(
        "simulate", help="simulate a log of the robot along a path",
        description="Simulate a log of the robot. Quasi-static (default): statics-consistent poses along a path. "
                    "Dynamic: '--trajectory swing' (free swing, winches locked) or '--dynamics' (winches driven "
                    "along the path with a trapezoidal velocity profile and stops at the set-points).")
    s.add_argument("--robot", default=None, help="robot TOML file (default: the shipped 4-cable prototype)")
    s.add_argument("--trajectory", default="paper",
                   help="'paper' (the eq. 18 raster, the prototype's workspace), 'workspace' (the eq. 18 raster scaled "
                        "into the robot's workspace: any robot), 'swing' (locked winches, pushed and pumped by a hand; "
                        "dynamic) or a CSV of waypoints with columns x, y, z (m) [, yaw (rad)]")
    s.add_argument("--dynamics", action="store_true",
                   help="with 'paper' or a waypoint CSV: simulate the dynamics with the winches driven point to "
                        "point (stops at every set-point leave residual swings) instead of quasi-static poses")
    s.add_argument("--rate", type=positive_float, default=100.0,
                   help="log rate in Hz: one row per tick, the fastest stream's rate (default 100)")
    s.add_argument("--duration", type=positive_float, default=None, metavar="S",
                   help="simulated time in s (default: the whole path; 49 s for the swing). The quasi-static "
                        "paper path is 3650 s long (365,000 rows at 100 Hz)")
    s.add_argument("--speed", type=positive_float, default=None,
                   help="path speed in m/s: quasi-static constant speed (default 0.01), driven cruise speed "
                        "(default 0.3)")
    s.add_argument("--samples", type=positive_int, default=None,
                   help="quasi-static paper path: set the rate so the path has exactly this many samples (73891 = "
                        "the paper's N); waypoints: keep the first SAMPLES")
    s.add_argument("--errors", default="table3_gaussian",
                   help="error configuration TOML, or a shipped one: table3_gaussian, realistic, appendix_uniform, "
                        "none (default table3_gaussian)")
    s.add_argument("--seed", type=int, default=0, help="seed of every random error draw: same seed, same log (default 0)")
    s.add_argument("--out", required=True, help="log to write (.csv or .parquet)")
    s.add_argument("--plot", default=None, help="PNG: 3D path, orientation, tensions and the measured channels")
    s.add_argument("--quiet", action="store_true", help="print nothing (no summary, no progress bar)")
    s.add_argument("--truth", choices=("settled", "commanded"), default="settled",
                   help="quasi-static truth: 'settled' (default) lets a cable that would have to push hang slack; "
                        "'commanded' keeps the commanded equilibrium, pushing cable and all (the simulator before "
                        "slack cables, to reproduce its logs)")

    s.add_argument("--startup-poses", type=positive_int, default=None, metavar="K",
                   help="a start-up session instead of a trajectory: K static poses (8 or 27 in the lab's "
                        "procedure) with a stop of --dwell-s at each, lengths and swivels relative to the "
                        "power-on pose (relative encoders; the true offsets in the log's calibration_truth); "
                        "e.g. --startup-poses 8 --rate 10 --dwell-s 2 --errors realistic")
    d = s.add_argument_group("dynamics (--trajectory swing or --dynamics)")
    d.add_argument("--accel", type=positive_float, default=1.0,
                   help="driven winches: path acceleration and deceleration in m/s^2 (default 1.0)")
    d.add_argument("--dwell-s", type=nonnegative_float, default=1.0,
                   help="driven winches and --startup-poses: stop at every set-point for this many seconds (default 1.0)")
    d.add_argument("--center-xyz-m", type=finite_float, nargs=3, default=None, metavar=("X", "Y", "Z"),
                   help="swing: the equilibrium the winches are locked at (default 0 0 0.5 on the prototype; with "
                        "--robot the centre of its workspace)")
    d.add_argument("--center-yaw-deg", type=finite_float, default=0.0, help="swing: yaw of that equilibrium (default 0)")
    d.add_argument("--swing-amplitude-deg", type=finite_float, nargs=2, default=None, metavar=("ROLL", "PITCH"),
                   help="swing: the largest roll and pitch amplitudes the hand pumps the swing to (default 35 25; "
                        "the whole schedule scales with them)")
    d.add_argument("--method", choices=METHODS, default=None,
                   help="scipy solve_ivp method (default LSODA)")
    d.add_argument("--rtol", type=positive_float, default=None, help="integrator relative tolerance (default 1e-8)")

    st = s.add_argument_group("sensor streams (rates in Hz, at most --rate; latencies in ms)")
    st.add_argument("--encoder-rate", type=positive_float, default=None,
                    help="rate of the winch and swivel encoders (default: every row)")
    st.add_argument("--length-rate", type=positive_float, default=None,
                    help="rate of the cable-length stream (overrides --encoder-rate)")
    st.add_argument("--swivel-rate", type=positive_float, default=None,
                    help="rate of the swivel-angle stream (overrides --encoder-rate)")
    st.add_argument("--ahrs-rate", type=positive_float, default=None,
                    help="rate of the AHRS attitude stream (default: every row); NaN on the rows between")
    st.add_argument("--length-latency-ms", type=nonnegative_float, default=0.0,
                    help="latency of the cable lengths: a row at time t holds the lengths of t - latency (default 0)")
    st.add_argument("--swivel-latency-ms", type=nonnegative_float, default=0.0, help="latency of the swivel angles (default 0)")
    st.add_argument("--ahrs-latency-ms", type=nonnegative_float, default=0.0, help="latency of the AHRS attitude (default 0)")
    st.add_argument("--ahrs-mounting-deg", type=finite_float, nargs=3, default=None, metavar=("ROLL", "PITCH", "YAW"),
                    help="AHRS mounting rotation platform_R_ahrs = Rz(yaw) Ry(pitch) Rx(roll): the AHRS reports the "
                         "attitude of the platform frame rotated by it (default 0 0 0)")
    s.set_defaults(func=cmd_simulate)
