"""``cablepose calibrate``: estimate sensor offsets, the AHRS mounting rotation and stream
latencies from a log, and write them to a calibration file for ``estimate --calibration``."""

from __future__ import annotations

import sys
import time
from pathlib import Path

#: cablepose.calibration.params.GROUPS and DEFAULT_GROUPS, spelled out so that building the
#: parser imports no numpy (a test holds them equal)
_GROUPS = ("lengths", "swivels", "imu", "imu_delay", "swivel_delay", "scale")
from cablepose.errors import LogFormatError, OptionError, OutputPathError

_DEFAULT_GROUPS_ARG = "lengths,swivels,imu,imu_delay"  # cablepose.calibration.SELF_CALIBRATION_GROUPS


def _check_out(out: str, inputs) -> Path:
    p = Path(out)
    if p.suffix.lower() != ".toml":
        raise OutputPathError(f"--out {out}: a calibration file must end in .toml")
    if p.is_dir():
        raise OutputPathError(f"--out {out}: is a directory")
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        raise OutputPathError(f"--out {out}: folder {parent} does not exist")
    for i in inputs:
        if i is not None and Path(i).exists() and p.exists() and p.resolve() == Path(i).resolve():
            raise OutputPathError(f"--out {out}: is also an input file; refusing to overwrite it")
    return p


def calibration_prior(robot, prior_path):
    """The prior: a calibration file (its values and std), else the robot file's optional
    ``[calibration]`` table, else the default weak prior."""
    from cablepose.calibration import prior_from_robot_file, read_calibration

    if prior_path:
        return read_calibration(prior_path, robot).as_prior()
    return prior_from_robot_file(robot)


def run_calibration(robot, log, args, out=None):
    """Calibrate from a read log with the parsed options; prints the table; returns the result
    (a :class:`cablepose.calibration.SelfCalibration`, or with ``--startup`` the start-up
    solve's :class:`cablepose.calibration.CalibrationResult`; both have ``calibration`` and
    ``stop_reason``)."""
    import numpy as np

    from cablepose.calibration import self_calibrate, startup_calibration
    from cablepose.files import file_sha256

    out = sys.stdout if out is None else out
    prior = calibration_prior(robot, getattr(args, "prior", None))
    t0 = time.perf_counter()
    if getattr(args, "startup", False):
        start = np.concatenate([args.start_xyz_m, np.deg2rad(args.start_rpy_deg)])
        # the delay groups are dropped there (static poses carry no latency information), a
        # group the dwells cannot determine is held at its prior and the others solved again
        try:
            res = startup_calibration(robot, log.t, log.measurements, start, sensors=args.sensors,
                                      groups=args.groups, prior=prior, loss=args.calib_loss,
                                      rate_halfwidth_s=args.rate_halfwidth, max_iterations=args.calib_max_iterations,
                                      tensions_n=log.tensions_n)
        except LogFormatError as exc:  # e.g. too few static dwells: name the log
            raise LogFormatError(f"{log.source}: --startup: {exc}") from None
        su = res.calibration.info["startup"]
        if su.get("offsets_not_determined"):
            raise LogFormatError(f"{log.source}: --startup: the {' and '.join(su['offsets_not_determined'])} offsets "
                                 f"are not determined by its {su['static_dwells']} static dwells; log more distinct "
                                 "static poses (8 or more, spread over the workspace)")
        summary = f"{res.iterations} iterations, {su['static_dwells']} static dwells on " \
                  f"{res.calibration.info['samples_used']} of {res.calibration.info['samples_total']} rows"
    else:
        res = self_calibrate(robot, log.t, log.measurements, sensors=args.sensors, groups=args.groups,
                             prior=prior, rate_halfwidth_s=args.rate_halfwidth,
                             max_iterations=args.calib_max_iterations, tensions_n=log.tensions_n)
        summary = f"applied: {', '.join(res.applied) or 'nothing'}"
    elapsed = time.perf_counter() - t0
    info = res.calibration.info
    src = Path(log.source)
    info["log_file"] = str(log.source)
    if src.is_file():
        info["log_sha256"] = file_sha256(src)
    info["elapsed_s"] = elapsed
    print_calibration(res.calibration, out)
    to = info.get("tension_offsets")
    if to:
        vals = ", ".join(f"{v:+.3g} +- {s:.2g}" for v, s in zip(to["value"], to["std"]))
        print(f"  tension offsets (N)              {vals}    "
              f"{'estimated' if all(to['estimated']) else 'not applied: kept at prior'}", file=out)
    td = info.get("tension_delay")
    if td:
        print(f"  tension stream delay (ms)        {1e3 * td['value'][0]:+.3g} +- {1e3 * td['std'][0]:.2g}    "
              f"{'estimated' if all(td['estimated']) else 'not applied: kept at the declared delay'}", file=out)
    if getattr(args, "startup", False):
        print_startup(res.calibration, out)
    if hasattr(res, "lines"):
        print("held-out check per group (gain: whitened cost of the data each fold was not fitted on):", file=out)
        for line in res.lines():
            print(line, file=out)
    print(f"calibration: {res.stop_reason}; {summary}; {elapsed:.2f} s", file=out)
    return res


def print_calibration(cal, out=None) -> None:
    import numpy as np

    from cablepose.calibration.params import parameter_groups

    out = sys.stdout if out is None else out
    asked = set(cal.info.get("groups", ()))
    groups = parameter_groups(cal.n_cables)
    for name, g, v, s, e in zip(cal.names, groups, cal.value, cal.std, cal.estimated):
        if g not in asked:
            continue
        if name.endswith("_rad"):
            name, v, s = name[:-4] + "_deg", np.rad2deg(v), np.rad2deg(s)
        state = "estimated" if e else "not applied: kept at prior"
        print(f"  {name:22s} {v:+12.6g} +- {s:<10.3g} {state}", file=out)


def print_startup(cal, out=None) -> None:
    """The start-up solve's held and not-estimated groups, start sensitivity and dropped rows."""
    import numpy as np

    from cablepose.calibration.startup import LOW_TENSION_N

    out = sys.stdout if out is None else out
    info = cal.info
    su = info["startup"]
    for g, why in (su.get("not_estimated") or {}).items():
        print(f"  {g}: not estimated: {why}", file=out)
    for g in info.get("held_at_prior_groups") or ():
        print(f"  {g}: held at its prior in the solve (not determined by the static dwells), written as its prior",
              file=out)
    sens = info.get("start_sensitivity") or {}
    if sens:
        worst_m = max((v for k, v in sens.items() if k.endswith("_m")), default=0.0)
        worst_deg = np.rad2deg(max((v for k, v in sens.items() if k.endswith("_rad")), default=0.0))
        print(f"start sensitivity: {su['starts_at_minimum']} of {su['starts']} starts reached the minimum; their "
              f"largest spread {worst_m * 1e3:.3g} mm, {worst_deg:.3g} deg (the std above is at least this)", file=out)
    if su.get("low_tension_swivels_left_out"):
        print(f"left out {su['low_tension_swivels_left_out']} swivel reading(s) of dwells below {LOW_TENSION_N:g} N "
              f"({su['low_tension_source']}): pulley friction", file=out)
    for why, rows in (su.get("dropped") or {}).items():
        print(f"dropped {why}: {rows}", file=out)


def add_calibration_options(p) -> None:
    """Options of ``calibrate``."""
    p.add_argument("--groups", default=_DEFAULT_GROUPS_ARG,
                   help=f"calibration groups to estimate, comma separated: {', '.join(_GROUPS)}; aliases time "
                        "(both delays), offsets (lengths, swivels), all (default lengths,swivels,imu,imu_delay: "
                        "not the swivel latency, the swivels arrive with the lengths); tensions: the load-cell "
                        "offsets of the log's tau columns (asked by name); each group is applied "
                        "only where it lowers the cost of held-out data")
    p.add_argument("--prior", default=None, metavar="CAL.toml",
                   help="prior values and std from a calibration file (default: the robot file's optional "
                        "[calibration] table, else zero with weak std)")
    p.add_argument("--calib-loss", choices=["huber", "none"], default="huber",
                   help="robust loss of the calibration solve (default huber, k = 3 sigma)")
    p.add_argument("--rate-halfwidth", type=float, default=0.08, metavar="S",
                   help="time span (s) of the central differences that give the stream rates for the time "
                        "offsets (default 0.08)")
    p.add_argument("--calib-max-iterations", type=int, default=100,
                   help="iteration limit of each Levenberg-Marquardt refinement (default 100); a solve that "
                        "reaches it is not converged and nothing of it is applied")


def _validate(args) -> None:
    import numpy as np

    from cablepose.calibration.params import parse_groups

    try:
        args.groups = parse_groups(args.groups)
    except ValueError as exc:
        raise OptionError(f"--groups: {exc}") from None
    if not args.groups:
        raise OptionError("--groups: no calibration group given")
    if not (np.isfinite(args.rate_halfwidth) and args.rate_halfwidth > 0):
        raise OptionError(f"--rate-halfwidth: must be a positive number of seconds, got {args.rate_halfwidth}")
    if args.calib_max_iterations < 1:
        raise OptionError(f"--calib-max-iterations: must be >= 1, got {args.calib_max_iterations}")


def cmd_calibrate(args) -> int:
    import numpy as np

    from cablepose.calibration import write_calibration
    from cablepose.io.logs import read_log, require_sensors
    from cablepose.models.robot import load_robot
    from cablepose.pipeline import sensors_for

    _validate(args)
    if args.startup:
        if args.start_xyz_m is None or not np.all(np.isfinite(args.start_xyz_m)) \
                or not np.all(np.isfinite(args.start_rpy_deg)):
            raise OptionError("--startup needs --start-xyz-m X Y Z (finite; a rough guess of the first pose)")
    out = _check_out(args.out, [args.log, args.robot, args.prior])
    robot = load_robot(args.robot)
    args.sensors = sensors_for(robot, args.sensors)
    # relative encoders log increments (negative, near zero): no range check of the raw readings
    log = read_log(args.log, robot, check=not args.startup)
    require_sensors(log, robot, args.sensors)
    res = run_calibration(robot, log, args)
    write_calibration(out, res.calibration, robot)
    unobs = res.calibration.unobservable
    if unobs:
        # named as in the table above (angles in degrees at the edge; the file keeps the SI names)
        shown = [n[:-len("_rad")] + "_deg" if n.endswith("_rad") else n for n in unobs]
        print(f"not applied (kept at their prior): {', '.join(shown)}")
    print(f"wrote {out}")
    return 0


def add_parser(sub) -> None:
    c = sub.add_parser("calibrate", help="estimate sensor offsets, AHRS mounting and latencies from a log",
                       description="Self-calibration: length and swivel offsets, the AHRS mounting rotation, "
                                   "the AHRS and swivel latencies against the length encoders and optionally "
                                   "winch scales, solved jointly with every sample's pose. Parameters the log "
                                   "cannot determine are reported unobservable and kept at their prior.")
    c.add_argument("log", help="log file (.csv or .parquet)")
    c.add_argument("--robot", default=None, help="robot TOML file (default: the shipped 4-cable prototype)")
    c.add_argument("--sensors", default=None,
                   help="sensor set: letters s (swivel angles), l (cable lengths), i (IMU attitude); default: the robot's (sli with swivel pulleys, li with plain anchors only)")
    c.add_argument("--out", required=True, help="calibration file to write (.toml)")
    add_calibration_options(c)
    g = c.add_argument_group("relative encoders (start-up calibration)")
    g.add_argument("--startup", action="store_true",
                   help="lengths and swivel angles are increments from an unknown start: solve the start values "
                        "(as offsets) from a log of a few distinct static poses after power-on")
    g.add_argument("--start-xyz-m", type=float, nargs=3, default=None, metavar=("X", "Y", "Z"),
                   help="rough first pose (m), e.g. the home pose; the offsets' prior is centred on it")
    g.add_argument("--start-rpy-deg", type=float, nargs=3, default=(0.0, 0.0, 0.0),
                   metavar=("ROLL", "PITCH", "YAW"), help="rough first attitude (deg; default 0 0 0)")
    c.set_defaults(func=cmd_calibrate)
