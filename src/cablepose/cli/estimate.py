"""``cablepose estimate``: estimate the pose of every sample of one or more logs.

Everything is validated before any work: the options (finite, positive where needed), the
output paths (suffix, folder, not a directory, writable, not an input), the robot file. Outputs
are written atomically and carry their provenance (:mod:`cablepose.io.provenance`). Several
logs run in a process pool (``--jobs``; GTSAM holds the GIL, so threads would not help).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

from cablepose.cli.common import (
    ConfigError,
    _add_termination_options,
    _initial,
    _print_summary,
    _termination,
    check_solved,
    finite_float,
    nonnegative_int,
    positive_float,
    positive_int,
)

#: Options that are not part of the run configuration (never read from ``--config``).
_NOT_CONFIG = {"log", "config", "func", "debug", "help", "command", "_argv", "version"}


def _prior(args):
    import numpy as np

    from cablepose.smoothing.motion import MotionPrior

    psd = getattr(args, "prior_psd", None)
    return MotionPrior(model=args.prior_model, rw_trans=args.prior_speed, rw_rot=np.deg2rad(args.prior_rate_deg),
                       psd_rot=None if psd is None else psd[0], psd_trans=None if psd is None else psd[1])


def _dk_termination(args, term, mode: str = "dk"):
    """The trust options that live in the termination (--min-iterations, --max-std). The
    smoothers judge their own rows: their starting DK gets no std limit (with sensors sl every
    DK row is poorly determined, yet a fine start)."""
    changes = {}
    if mode not in ("dk", "batch"):
        changes.update(max_position_std_m=math.inf, max_rotation_std_rad=math.inf)
    if getattr(args, "min_iterations", None) is not None:
        changes["min_iterations"] = args.min_iterations
    if getattr(args, "max_std", None) is not None:
        changes["max_position_std_m"] = args.max_std[0] / 100.0
        changes["max_rotation_std_rad"] = math.radians(args.max_std[1])
    return term.with_options(**changes) if changes else term


def _smoother_max_std(args):
    """The std limits (m, rad) of a smoothed row: --max-std, or DK's defaults."""
    from cablepose.smoothing.statuses import DEFAULT_MAX_STD

    if getattr(args, "max_std", None) is None:
        return DEFAULT_MAX_STD
    return (args.max_std[0] / 100.0, math.radians(args.max_std[1]))


def _dk_options(args) -> dict:
    """Keyword options of solve_trajectory / solve_batch from the trust option group."""
    from cablepose.solvers.faults import FaultSettings
    from cablepose.solvers.plausibility import PlausibilityCheck

    opts = {"plausibility": None if getattr(args, "no_plausibility", False) else PlausibilityCheck()}
    if getattr(args, "no_fault_detection", False):
        opts["faults"] = None
    elif getattr(args, "fault_gate", None) is not None:
        opts["faults"] = FaultSettings(gate=args.fault_gate)
    if getattr(args, "loss", None) is not None:
        opts["loss"] = args.loss
    if getattr(args, "statics", False):  # issue 21: the statics rows (quasi-static logs)
        opts["statics"] = True
    return opts


def _honest(robot, traj, term, args):
    """Honest std (dk, batch): the log's variance factors, poorly_determined re-check, flag
    no_redundancy; returns (trajectory, note)."""
    from cablepose.solvers.honest import honest_std, mark_no_redundancy

    if getattr(args, "no_std_inflation", False):
        return mark_no_redundancy(traj), ""
    traj, factors = honest_std(robot, traj, term, statics=bool(getattr(args, "statics", False)))
    big = [f"{robot.channel_names[j]} x{factors[j]:.2f}" for j in range(factors.size) if factors[j] > 1.005]
    return traj, ("std inflated by the log's variance factors: " + ", ".join(big)) if big else ""


def _add_trust_options(e) -> None:
    g = e.add_argument_group("plausibility and robustness (dk, batch)")
    g.add_argument("--min-iterations", type=nonnegative_int, default=1,
                   help="Gauss-Newton steps every sample takes before the ITCs 2-5 may stop it (default 1: no row "
                        "repeats the previous one; 0: the paper's exact Algorithms 1 and 2)")
    g.add_argument("--max-std", type=positive_float, nargs=2, default=None, metavar=("CM", "DEG"),
                   help="a converged pose whose own position / rotation std (smoothers: its marginal std) exceeds "
                        "these is 'poorly_determined', not a solution (default 1.67 cm, 1.67 deg: 3 std inside 5 cm / 5 deg)")
    g.add_argument("--no-std-inflation", action="store_true",
                   help="report the std from the robot file's sigmas only (default: sigmas inflated, never "
                        "deflated, by the log's robust a-posteriori variance factor per channel)")
    g.add_argument("--no-plausibility", action="store_true",
                   help="skip the physical plausibility check (cables leave the pulleys downward, platform inside "
                        "the robot's workspace box) and its re-seeding")
    g.add_argument("--fault-gate", type=positive_float, default=None,
                   help="per-sample gate on the whitened residuals |r_i / sigma_i|: the worst channel beyond it is "
                        "dropped and the sample re-solved while more than 6 residuals remain (default 4)")
    g.add_argument("--statics", action="store_true",
                   help="quasi-static logs: add the platform's static equilibrium (robot file's mass, centre of mass "
                        "and statics model error) to every sample (docs/physics.md; wrong on a swinging platform)")
    g.add_argument("--no-fault-detection", action="store_true",
                   help="keep every reading: no range, frozen-encoder or slip detection and no per-sample gate")


def run_estimate(robot, log, args, mode: str):
    """Estimate a log in the requested mode; returns (estimate frame, seconds, note)."""
    from cablepose.io.estimates import result_frame

    term = _dk_termination(args, _termination(args, robot), mode)
    progress = not args.quiet
    t0 = time.perf_counter()
    note = ""
    if mode in ("dk", "batch"):
        if mode == "dk":
            from cablepose.solvers.dk import solve_trajectory

            traj = solve_trajectory(robot, log.measurements, term, _initial(args), sensors=args.sensors, progress=progress,
                                    t=log.t, tensions=log.tensions_n, **_dk_options(args))
        else:
            from cablepose.solvers.batch import solve_batch

            traj = solve_batch(robot, log.measurements, term, sensors=args.sensors, guess_method=args.guess,
                               guess_stride=args.guess_stride, t=log.t, tensions=log.tensions_n, **_dk_options(args))
        traj, note = _honest(robot, traj, term, args)
        elapsed = time.perf_counter() - t0
        return result_frame(robot, log.t, traj, mode), elapsed, note
    if mode == "smooth":
        from cablepose.smoothing.smoother import smooth_trajectory

        res = smooth_trajectory(robot, log.t, log.measurements, prior=_prior(args), sensors=args.sensors,
                                init_termination=term, marginals=not args.no_marginals, progress=progress,
                                loss=getattr(args, "loss", "none"), max_std=_smoother_max_std(args),
                                motion_loss=getattr(args, "motion_loss", "none"))
        note = f"smoother: {int(res.iterations[0]) if len(res.iterations) else 0} iterations; {res.stop_reason}"
        if res.prior is not None and res.prior.model == "wnoa":
            q = res.prior.q
            src = ("from the data (95% upper confidence bound of the likelihood)" if res.psd is not None
                   else "given")
            note += f"; WNOA prior q_rot {q[:3].mean():.3g} rad^2/s^3, q_trans {q[3:].mean():.3g} m^2/s^3 ({src})"
    elif mode == "window":
        from cablepose.smoothing.window import run_window

        res = run_window(robot, log.t, log.measurements, args.lag, prior=_prior(args), sensors=args.sensors,
                         initial=_initial(args), init_termination=term, progress=progress,
                         covariance=not args.no_marginals, loss=getattr(args, "loss", "none"),
                         max_std=_smoother_max_std(args))
        note = res.stop_reason
    else:
        raise ValueError(f"--mode: unknown mode {mode!r}")
    elapsed = time.perf_counter() - t0
    return result_frame(robot, log.t, res, mode), elapsed, note


def estimate_table(robot, log, args):
    """The estimate table the CLI writes for ``log`` (range-flagged cells included), the
    seconds the solve took and the solver's note."""
    from cablepose.io.estimates import add_flags

    if len(log) == 0:
        raise ConfigError(f"{log.source}: the log has no samples (0 rows)")
    from cablepose.cli.calibrate import calibrated_log  # --calibration / --self-calibrate (issue 9)

    log = calibrated_log(robot, log, args)
    frame, elapsed, note = run_estimate(robot, log, args, args.mode)
    if log.out_of_range is not None and log.out_of_range.any():
        frame = add_flags(frame, log.out_of_range, [f"range:{c}" for c in robot.channel_names])
    return frame, elapsed, note


def effective_config(args) -> dict:
    """The run configuration (every option but the inputs), JSON-able: what provenance records."""
    out = {}
    for k, v in sorted(vars(args).items()):
        if k in _NOT_CONFIG or k.startswith("_") or callable(v):
            continue
        out[k] = list(v) if isinstance(v, tuple) else v
    return out


def read_input_log(path, robot, args):
    from cablepose.io.logs import read_log

    return read_log(path, robot, units=getattr(args, "units", None), log_format=getattr(args, "log_format", None))


def estimate_one(log_path: str, out_path: str, opts: dict, argv: list | None = None, plot: str | None = None) -> dict:
    """Read, estimate and write one log; returns a summary (rows, solved, seconds). Runs in a
    worker process for ``--jobs``; the options are a plain dict (picklable)."""
    from cablepose.io.logs import require_sensors, write_table
    from cablepose.io.provenance import estimate_provenance
    from cablepose.models.robot import load_robot

    args = argparse.Namespace(**opts)
    robot = load_robot(args.robot)
    log = read_input_log(log_path, robot, args)
    require_sensors(log, robot, args.sensors)
    frame, elapsed, note = estimate_table(robot, log, args)
    meta = estimate_provenance(robot, log_path, args, frame, argv=argv, note=note, elapsed_s=elapsed)
    write_table(frame, out_path, metadata=meta)
    if plot:
        from cablepose.plots import plot_estimate

        plot_estimate(frame, plot, truth=log.ground_truth, title=f"{Path(log_path).name}: {args.mode}, {args.sensors}")
    from cablepose.cli.common import solved_mask

    return {"log": str(log_path), "out": str(out_path), "rows": len(frame), "solved": int(solved_mask(frame).sum()),
            "seconds": elapsed, "note": note, "frame": frame if not getattr(args, "_pool", False) else None,
            "truth": log.ground_truth if not getattr(args, "_pool", False) else None}


# ----------------------------------------------------------------------------- --config
def _convert(action, value, where: str):
    """Convert a configuration value with the option's own type and checks."""
    if isinstance(action, (argparse._StoreTrueAction, argparse._StoreFalseAction)):
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {value!r}")
        return value
    nargs = action.nargs
    if nargs not in (None, "?"):
        if not isinstance(value, list):
            raise ConfigError(f"{where}: expected a list of {nargs} values, got {value!r}")
        if isinstance(nargs, int) and len(value) != nargs:
            raise ConfigError(f"{where}: expected {nargs} values, got {len(value)}")
        return [_convert_one(action, v, where) for v in value]
    return _convert_one(action, value, where)


def _convert_one(action, value, where: str):
    if isinstance(value, (dict, list)):
        raise ConfigError(f"{where}: expected a single value, got {value!r}")
    try:
        v = action.type(value) if action.type is not None else value
    except (argparse.ArgumentTypeError, TypeError, ValueError) as exc:
        raise ConfigError(f"{where}: {exc}") from None
    if action.type is None and not isinstance(v, str):
        v = str(v)
    if action.choices is not None and v not in action.choices:
        raise ConfigError(f"{where}: {v!r} is not one of {', '.join(map(str, action.choices))}")
    return v


def load_config(path, parser) -> dict:
    """Read a run-configuration TOML: keys are the option names (``k-sigma`` or ``k_sigma``),
    at the top level or in tables (``[termination]``; the table name is only for grouping)."""
    import tomllib

    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"--config {p}: no such file")
    try:
        doc = tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"--config {p}: invalid TOML: {exc}") from None
    actions = {a.dest: a for a in parser._actions if a.dest not in _NOT_CONFIG}
    flat: dict[str, tuple[str, object]] = {}
    for key, value in doc.items():
        items = value.items() if isinstance(value, dict) else [(key, value)]
        prefix = f"[{key}] " if isinstance(value, dict) else ""
        for k, v in items:
            flat[k.replace("-", "_")] = (prefix + k, v)
    out = {}
    for dest, (label, value) in flat.items():
        if dest not in actions:
            raise ConfigError(f"--config {p}: unknown option {label!r}; valid: "
                              f"{', '.join(sorted(d.replace('_', '-') for d in actions))}")
        out[dest] = _convert(actions[dest], value, f"--config {p}: {label}")
    return out


def apply_config(args, parser) -> argparse.Namespace:
    """Re-parse the command line over the configuration file's values (flags win)."""
    if not getattr(args, "config", None):
        return args
    values = load_config(args.config, parser)
    parser.set_defaults(**values)
    new = parser.parse_args(args._argv)
    new._argv = args._argv
    return new


# ----------------------------------------------------------------------------- validation
def _outputs(args) -> list[tuple[str, str]]:
    from cablepose.io.atomic import OutputPathError, check_output_path

    logs = [str(p) for p in args.log]
    for p in logs:
        q = Path(p)
        if not q.exists():
            raise ConfigError(f"{p}: no such file")
        if q.is_dir():
            raise ConfigError(f"{p}: is a folder, expected a log file (.csv or .parquet)")
    if args.out and args.out_dir:
        raise ConfigError("give either --out (one log) or --out-dir (one or more logs), not both")
    if not args.out and not args.out_dir:
        raise ConfigError("--out FILE (one log) or --out-dir DIR (several logs) is required")
    if args.out:
        if len(logs) > 1:
            raise ConfigError(f"--out names one file but {len(logs)} logs were given; use --out-dir DIR")
        outs = [args.out]
    else:
        d = Path(args.out_dir)
        if d.exists() and not d.is_dir():
            raise OutputPathError(f"--out-dir {d}: exists and is not a directory")
        if not d.exists():
            if not d.parent.is_dir():
                raise OutputPathError(f"--out-dir {d}: folder {d.parent} does not exist")
            d.mkdir()
        outs = [str(d / f"{Path(p).stem}.est.{args.out_format}") for p in logs]
        seen: dict[str, str] = {}
        for p, o in zip(logs, outs):
            if o in seen:
                raise ConfigError(f"--out-dir: logs {seen[o]} and {p} would both write {o}; rename one")
            seen[o] = p
    for o in outs:
        check_output_path(o, inputs=logs + [args.robot, getattr(args, "log_format", None), args.config],
                          option="--out" if args.out else "--out-dir")
    if args.plot:
        if len(logs) > 1:
            raise ConfigError("--plot makes one PNG of one log; with several logs use cablepose evaluate --plot")
        check_output_path(args.plot, suffixes=(".png",), inputs=logs, option="--plot")
    return list(zip(logs, outs))


def _validate(args) -> None:
    from cablepose.io.units import parse_units

    parse_units(args.units)
    if args.units and args.log_format:
        raise ConfigError("give the log's units either with --units or in the --log-format file, not both")
    if args.log_format:
        from cablepose.io.formats import load_log_format

        load_log_format(args.log_format)
    sensors = args.sensors
    if not sensors or set(sensors) - set("sli") or len(set(sensors)) != len(sensors):
        raise ConfigError(f"--sensors {sensors!r}: use letters s (swivel), l (lengths), i (IMU), each once, e.g. sli")


def cmd_estimate(args) -> int:
    from cablepose.cli.common import NothingSolved
    from cablepose.models.robot import load_robot

    args = apply_config(args, _PARSER[0]) if _PARSER else args
    _validate(args)
    pairs = _outputs(args)
    load_robot(args.robot)  # a bad robot file is refused before any log is read
    opts = {k: v for k, v in vars(args).items() if k not in ("func",) and not k.startswith("_")}
    argv = getattr(args, "_argv", None)
    if len(pairs) == 1:
        (log_path, out_path), = pairs
        s = estimate_one(log_path, out_path, opts, argv=argv, plot=args.plot)
        if s["note"]:
            print(s["note"])
        _print_summary(s["frame"], s["seconds"], s["truth"])
        print(f"wrote {out_path}")
        if args.plot:
            print(f"wrote {args.plot}")
        check_solved(s["frame"], str(log_path))
        return 0
    return _many(pairs, opts, argv, args.jobs, NothingSolved)


#: Modules each --jobs worker imports once at start, by mode (numba's caches then load at the
#: worker's first log, once: a worker estimates many logs).
_WARM = {"dk": "cablepose.solvers.dk", "batch": "cablepose.solvers.batch", "smooth": "cablepose.smoothing.smoother",
         "window": "cablepose.smoothing.window"}


def _estimate_item(item) -> dict:
    """One --jobs work item (log, out, options, argv): a module-level function, so it pickles."""
    log_path, out_path, opts, argv = item
    return estimate_one(log_path, out_path, opts, argv)


def _log_size(item) -> float:
    try:
        return float(Path(item[0]).stat().st_size)
    except OSError:
        return 0.0


def _many(pairs, opts, argv, jobs: int, NothingSolved) -> int:
    """Several logs, one table each, on :func:`cablepose.parallel.map_jobs` (``jobs`` worker
    processes, the biggest log first); a log that fails is reported and the others go on."""
    from cablepose.cli import _bad_input_types
    from cablepose.parallel import map_jobs

    opts = dict(opts, quiet=True, _pool=True)
    results, failures = [], []
    t0 = time.perf_counter()
    items = [(lp, op, opts, argv) for lp, op in pairs]

    def report(o):
        log_path = pairs[o.index][0]
        if o.ok:
            res = o.value
            results.append(res)
            frac = res["solved"] / max(res["rows"], 1)
            print(f"{log_path}: {res['rows']} rows, {res['solved']} solved ({100 * frac:.1f}%), "
                  f"{res['seconds']:.2f} s -> {res['out']}", flush=True)
            if res["rows"] and res["solved"] == 0:
                failures.append((3, f"{log_path}: no row solved"))
            elif res["rows"] and frac < 0.5:
                print(f"cablepose: warning: {log_path}: only {res['solved']} of {res['rows']} rows solved", file=sys.stderr)
        else:
            types = _bad_input_types()  # an exception that did not pickle back is matched by name
            bad_input = (isinstance(o.exception, types) if o.exception is not None
                         else o.error_type in {t.__name__ for t in types})
            code = 2 if bad_input else 4
            msg = o.error if str(o.error).startswith(str(log_path)) else f"{log_path}: {o.error}"  # named once
            failures.append((code, msg))
            print(f"cablepose: error: {msg}", file=sys.stderr, flush=True)

    warm = ("pandas", "cablepose.io.logs", "cablepose.io.provenance", _WARM.get(opts.get("mode"), "cablepose.solvers.dk"))
    map_jobs(_estimate_item, items, jobs=min(jobs, len(items)), chunksize=1,
             cost=_log_size if jobs > 1 else None, warm=warm,
             on_result=report)
    total = time.perf_counter() - t0
    print(f"{len(results)} of {len(pairs)} logs estimated in {total:.2f} s (jobs {jobs})")
    if failures:
        code = max(c for c, _ in failures)
        if code == 3 and len(failures) == len(pairs):
            raise NothingSolved("; ".join(m for _, m in failures))
        print(f"cablepose: error: {len(failures)} of {len(pairs)} logs failed", file=sys.stderr)
        return code
    return 0


_PARSER: list = []


def add_parser(sub) -> None:
    e = sub.add_parser(
        "estimate", help="estimate the pose of every sample of one or more logs",
        description="Estimate the platform pose of every sample of a log (one row out per row in). "
                    "Options may also come from a TOML file (--config); flags on the command line win.")
    _PARSER[:] = [e]
    e.add_argument("log", nargs="+", help="log file(s) (.csv or .parquet) with columns t (s), l1..ln (m), sigma1..sigman (rad), "
                                          "roll, pitch, yaw (rad), optional gt_x..gt_yaw (m, rad); other units: "
                                          "--units; other column names: --log-format")
    e.add_argument("--config", default=None, metavar="TOML",
                   help="run configuration: any option below as 'name = value' (e.g. k-sigma = 3); flags override it")
    e.add_argument("--robot", default=None, help="robot TOML file (default: the shipped 4-cable prototype)")
    e.add_argument("--sensors", default="sli",
                   help="sensor set: letters s (swivel angles), l (cable lengths), i (IMU attitude); default sli")
    e.add_argument("--mode", default="dk", choices=["dk", "batch", "window", "smooth"],
                   help="dk: per-sample DK on GTSAM, warm-started (default); batch: the same estimator vectorized "
                        "in numpy; window: sliding-window smoother (compiled chain engine; iSAM2 is the reference); "
                        "smooth: whole-trajectory smoother")
    e.add_argument("--initial-xyz-m", type=finite_float, nargs=3, default=None, metavar=("X", "Y", "Z"),
                   help="first-sample guess position in m (default the paper's zeta_0: 0.5037 -0.5520 0.5155)")
    e.add_argument("--initial-rpy-deg", type=finite_float, nargs=3, default=None, metavar=("ROLL", "PITCH", "YAW"),
                   help="first-sample guess attitude in degrees (default the paper's zeta_0: -10.26 -10.07 0.51)")
    g = e.add_argument_group("input")
    g.add_argument("--units", default=None, metavar="KEY=UNIT,...",
                   help="units of the log's columns, converted to SI on reading, e.g. lengths=mm,angles=deg,time=ms. "
                        "Keys: lengths (m|dm|cm|mm|um), angles, swivels, attitude (rad|deg|mrad), time (s|ms|us|ns), "
                        "tensions (N|kN), truth_lengths, truth_angles. Default: all SI")
    g.add_argument("--log-format", default=None, metavar="TOML",
                   help="log-description file mapping a lab's own columns, units, signs, encoder counts, home values "
                        "and AHRS mounting to cablepose's: start from a copy of the shipped example 'irma_lab' "
                        "(log_formats/irma_lab.toml in the installed package cablepose.data); every key is "
                        "documented in the module cablepose.io.formats")
    g = e.add_argument_group("output")
    g.add_argument("--out", default=None, help="estimate table to write for one log (.csv or .parquet)")
    g.add_argument("--out-dir", default=None, metavar="DIR",
                   help="folder for one table per log, named <log stem>.est.<--out-format> (created if missing)")
    g.add_argument("--out-format", choices=["parquet", "csv"], default="parquet",
                   help="table format with --out-dir (default parquet)")
    g.add_argument("--jobs", type=positive_int, default=1,
                   help="with several logs: number of worker processes (default 1 = one after the other)")
    g.add_argument("--plot", default=None, metavar="PNG",
                   help="also plot the estimate (against the truth if the log has it) with +-3 std bands, "
                        "errors, residuals and a status strip")
    g.add_argument("--quiet", action="store_true", help="no progress bar")
    g = e.add_argument_group("batch mode")
    g.add_argument("--guess", choices=["decimated", "imu"], default="decimated",
                   help="per-sample starting guesses: DK on every GUESS_STRIDE-th sample, interpolated (default), "
                        "or the IMU attitude with a least-squares position from the lengths")
    g.add_argument("--guess-stride", type=positive_int, default=50,
                   help="decimated guesses: solve every GUESS_STRIDE-th sample with DK (>= 1, default 50)")
    g = e.add_argument_group("smoothers (window, smooth)")
    g.add_argument("--lag", type=positive_float, default=1.0, help="window: lag in seconds (> 0, default 1)")
    g.add_argument("--prior-model", choices=["wnoa", "random_walk"], default="wnoa",
                   help="motion prior between consecutive samples: wnoa (white noise on acceleration: pose and "
                        "body-twist states, constant-velocity mean; default) or random_walk (pose increments)")
    g.add_argument("--prior-psd", type=positive_float, nargs=2, default=None, metavar=("ROT", "TRANS"),
                   help="wnoa: power spectral density of the body acceleration, rotation rad^2/s^3 and translation "
                        "m^2/s^3 (> 0; default: chosen from the log: the 95%% upper confidence bound of its likelihood)")
    g.add_argument("--prior-speed", type=positive_float, default=0.001,
                   help="random_walk: translation std after one second, m/sqrt(s); over a step dt the std is "
                        "this times sqrt(dt) (> 0, default 0.001)")
    g.add_argument("--prior-rate-deg", type=positive_float, default=math.degrees(0.001),
                   help="random_walk: rotation std after one second, deg/sqrt(s) (> 0, default 0.057)")
    g.add_argument("--loss", choices=["none", "huber", "cauchy"], default="none",
                   help="every mode: robust loss per measurement channel (GTSAM's Huber k=1.345 / Cauchy k=2.385 on "
                        "the whitened residual; default none). smooth: channels beyond a chi-square gate are "
                        "dropped whatever the loss")
    g.add_argument("--motion-loss", choices=["none", "student"], default="none",
                   help="smooth, wnoa: loss on each motion-prior factor: none (Gaussian; default) or student "
                        "(Gaussian up to its mean error, a Student-t tail beyond, so a jump or a push is not smeared "
                        "over its neighbours; use it with --loss huber, or a spiked channel pulls its row)")
    g.add_argument("--no-marginals", action="store_true",
                   help="skip the per-row pose uncertainty (the smoothers' marginal covariances)")
    from cablepose.cli.calibrate import add_estimate_options  # calibration options (issue 9)

    add_estimate_options(e)
    _add_termination_options(e)
    _add_trust_options(e)
    e.set_defaults(func=cmd_estimate)
