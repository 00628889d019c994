"""``cablepose estimate``: estimate the pose of every sample of one or more logs.

Argparse and printing only: the options become a :class:`cablepose.config.Config` (a
``--config`` TOML first, the flags over it), every input and output path is checked before any
work (:func:`cablepose.pipeline.check_outputs`), and :func:`cablepose.pipeline.estimate_file`
does the rest. Several logs run in a process pool (``--jobs``; GTSAM holds the GIL, so threads
would not help).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

from cablepose.cli.common import (
    EXIT_FINDINGS,
    add_termination_options,
    calibration_file,
    calibration_groups,
    finite_float,
    load_solvers,
    nonnegative_int,
    positive_float,
    positive_int,
    print_summary,
    progress_printer,
)
from cablepose.config import OPTION_SECTION, Config
from cablepose.errors import InputError, NothingSolved

_UNSET = object()


def config_from_args(args: argparse.Namespace, parser: argparse.ArgumentParser | None = None) -> Config:
    """The run configuration of parsed ``estimate`` arguments: the ``--config`` file's values
    with the flags given on the command line over them (every value checked once)."""
    values = {k: v for k, v in vars(args).items() if k in OPTION_SECTION}
    cfg_path = getattr(args, "config", None)
    if not cfg_path:
        return Config.from_mapping(values, where="")
    base = Config.from_toml(cfg_path)
    argv = getattr(args, "_argv", None)
    parser = parser or (_PARSER[0] if _PARSER else None)
    if argv is None or parser is None:  # no command line to tell given flags from defaults
        return base
    given = parser.parse_args(argv, namespace=argparse.Namespace(**{d: _UNSET for d in OPTION_SECTION}))
    explicit = {k: v for k, v in vars(given).items() if k in OPTION_SECTION and v is not _UNSET}
    return Config.from_mapping(explicit, base=base, where="")


def cmd_estimate(args) -> int:
    config = config_from_args(args)
    say = progress_printer(config.output.quiet)
    if say is None or len(args.log) != 1:
        return _estimate(args, config, None)
    from cablepose.firstrun import heartbeat

    # never silent on a terminal: a status line at once ("starting", then the heavy imports),
    # rewritten every quarter second while nothing else is written; into a file or a pipe only
    # the stage lines (the first after the input checks: a refused input stays one line on
    # stderr) and sparse "still working" lines
    try:
        with heartbeat(say, pending=f"estimate {args.log[0]}: starting") as stage_say:
            return _estimate(args, config, stage_say)
    finally:
        say.finish()  # type: ignore[attr-defined]


def _estimate(args, config: Config, say) -> int:
    load_solvers(say, f"estimate {args.log[0]}", (_WARM.get(config.mode, "cablepose.solvers.dk"),))
    from cablepose.models.robot import load_robot
    from cablepose.pipeline import check_inputs, check_outputs

    check_inputs(config)
    pairs = check_outputs(config, args.log)
    from cablepose.pipeline import sensors_for

    sensors_for(load_robot(config.input.robot), config.input.sensors)  # a bad robot file or sensor set: before any log
    argv = getattr(args, "_argv", None)
    if len(pairs) == 1:
        return _one(pairs[0], config, argv, say)
    return _many(pairs, config, argv)


def _one(pair, config: Config, argv, say=None) -> int:
    from cablepose.pipeline import estimate_file, run_summary

    log_path, out_path = pair
    say = say or progress_printer(config.output.quiet)
    est, log = estimate_file(log_path, out_path, config, argv=argv, plot=config.output.plot, progress=say)
    if est.calibration is not None:
        from cablepose.cli.calibrate import print_calibration

        print_calibration(est.calibration)
        info = est.calibration.info
        if "stop_reason" in info:
            print(f"calibration: {info['stop_reason']}; {info.get('iterations')} iterations")
    if est.note:
        print(est.note)
    if est.engine:
        print(f"engine: {est.engine}")
    print_summary(est.frame, est.seconds, log.ground_truth)
    print(f"wrote {out_path}")
    if config.output.plot:
        print(f"wrote {config.output.plot}")
    code, warnings = run_summary(est.frame, str(log_path))
    if code == 3:
        raise NothingSolved(warnings[0])
    for w in est.warnings:  # the pipeline's, which name the robot's own sensor set
        print(f"cablepose: warning: {w}", file=sys.stderr)
    for f in est.findings:
        print(f"cablepose: warning: {log_path}: finding: {f}", file=sys.stderr)
    for n in est.notes:  # e.g. the log's columns ignored (issue 20)
        print(f"cablepose: note: {n}", file=sys.stderr)
    return EXIT_FINDINGS if est.findings else 0


def estimate_one(log_path: str, out_path: str, config: Config, argv=None) -> dict:
    """Read, estimate and write one log; a summary (rows, solved, with pose, seconds, note).
    The ``--jobs`` work item (a module-level function, so it pickles)."""
    from cablepose.pipeline import estimate_file

    est, _ = estimate_file(log_path, out_path, config, argv=argv)
    return {"log": str(log_path), "out": str(out_path), "rows": est.rows, "solved": est.solved,
            "with_pose": est.with_pose, "seconds": est.seconds, "note": est.note, "findings": list(est.findings)}


def _estimate_item(item) -> dict:
    log_path, out_path, config, argv = item
    return estimate_one(log_path, out_path, config, argv)


#: Modules each --jobs worker imports once at start, by mode (numba's caches then load at the
#: worker's first log, once: a worker estimates many logs).
_WARM = {"dk": "cablepose.solvers.dk", "batch": "cablepose.solvers.batch", "smooth": "cablepose.smoothing.smoother",
         "window": "cablepose.smoothing.window"}


def _log_size(item) -> float:
    try:
        return float(Path(item[0]).stat().st_size)
    except OSError:
        return 0.0


def _many(pairs, config: Config, argv) -> int:
    """Several logs, one table each, on :func:`cablepose.parallel.map_jobs` (``--jobs`` worker
    processes, the biggest log first); a log that fails is reported and the others go on."""
    from cablepose.parallel import map_jobs

    jobs = config.output.jobs
    config = config.with_options(quiet=True)
    results, failures, noted = [], [], []
    t0 = time.perf_counter()
    items = [(lp, op, config, argv) for lp, op in pairs]

    def report(o):
        log_path = pairs[o.index][0]
        if o.ok:
            res = o.value
            results.append(res)
            frac = res["solved"] / max(res["rows"], 1)
            print(f"{log_path}: {res['rows']} rows, {res['solved']} solved ({100 * frac:.1f}%), "
                  f"{res['seconds']:.2f} s -> {res['out']}", flush=True)
            for f in res.get("findings") or ():
                noted.append(f)
                print(f"cablepose: warning: {log_path}: finding: {f}", file=sys.stderr)
            if res["rows"] and res["with_pose"] == 0:
                failures.append((3, f"{log_path}: no row has a pose"))
            elif res["rows"] and frac < 0.5:
                print(f"cablepose: warning: {log_path}: only {res['solved']} of {res['rows']} rows solved",
                      file=sys.stderr)
        else:
            # an exception that did not pickle back is matched by its type's name
            bad_input = (isinstance(o.exception, InputError) if o.exception is not None
                         else o.error_type in _input_error_names())
            code = 2 if bad_input else 4
            msg = o.error if str(o.error).startswith(str(log_path)) else f"{log_path}: {o.error}"  # named once
            failures.append((code, msg))
            print(f"cablepose: error: {msg}", file=sys.stderr, flush=True)

    warm = ("pandas", "cablepose.io.logs", "cablepose.io.provenance", "cablepose.pipeline",
            _WARM.get(config.mode, "cablepose.solvers.dk"))
    map_jobs(_estimate_item, items, jobs=min(jobs, len(items)), chunksize=1,
             cost=_log_size if jobs > 1 else None, warm=warm, on_result=report)
    total = time.perf_counter() - t0
    print(f"{len(results)} of {len(pairs)} logs estimated in {total:.2f} s (jobs {jobs})")
    if failures:
        code = max(c for c, _ in failures)
        if code == 3 and len(failures) == len(pairs):
            raise NothingSolved("; ".join(m for _, m in failures))
        print(f"cablepose: error: {len(failures)} of {len(pairs)} logs failed", file=sys.stderr)
        return code
    return EXIT_FINDINGS if noted else 0


def _input_error_names() -> set[str]:
    import cablepose.errors as E

    return {n for n in E.__all__ if isinstance(getattr(E, n), type) and issubclass(getattr(E, n), InputError)} | {
        "UnitError", "UnknownOptionError"}


# ----------------------------------------------------------------------------- experiments' entry points
def run_estimate(robot, log, args, mode: str):
    """(estimate frame, seconds, note) of a read log with parsed options ``args`` in ``mode``:
    the pipeline's :func:`~cablepose.pipeline.run` (kept for the experiments' benchmarks)."""
    from cablepose.pipeline import run

    config = config_from_args(args).with_options(mode=mode)
    est = run(log, robot, config)
    return est.frame, est.seconds, est.note


def estimate_table(robot, log, args):
    """(estimate table, seconds, note) of a read log with parsed options ``args``."""
    return run_estimate(robot, log, args, args.mode)


def add_trust_options(e) -> None:
    g = e.add_argument_group("plausibility, robustness and precision")
    g.add_argument("--min-iterations", type=nonnegative_int, default=1,
                   help="Gauss-Newton steps every sample takes before the ITCs 2-5 may stop it (default 1: no row "
                        "repeats the previous one; 0: the paper's exact Algorithms 1 and 2)")
    g.add_argument("--max-std", type=positive_float, nargs=2, default=None, metavar=("CM", "DEG"),
                   help="precision limit: a solved row whose own position / rotation std (smoothers: its marginal "
                        "std) exceeds these keeps its pose and std, gets status 'poorly_determined' and the flag "
                        "'imprecise' (default 1.67 cm, 1.67 deg: 3 std inside 5 cm / 5 deg)")
    g.add_argument("--no-std-inflation", action="store_true",
                   help="report the std from the robot file's sigmas only (default: sigmas inflated, never "
                        "deflated, by the log's robust a-posteriori variance factor per channel)")
    g.add_argument("--no-plausibility", action="store_true",
                   help="skip the physical plausibility check (cables leave the pulleys downward, platform inside "
                        "the robot's workspace box) and its re-seeding")
    g.add_argument("--fault-gate", type=positive_float, default=None,
                   help="per-sample gate on the whitened residuals |r_i / sigma_i|: the worst channel beyond it is "
                        "dropped and the sample re-solved while more than 6 residuals remain (default 4)")
    g.add_argument("--statics", action="store_const", const="on", default="auto",
                   help="the platform's static equilibrium (robot file's mass, centre of mass and statics model "
                        "error) in every dk/batch sample and smoother pose with the declared noise only: quasi-static "
                        "logs (default: auto, an underactuated robot's statics rows with each row's inertial wrench "
                        "from the motion its neighbours' readings show; docs/physics.md)")
    g.add_argument("--no-statics", dest="statics", action="store_const", const="off",
                   help="no statics rows (default: auto, see --statics)")
    g.add_argument("--dynamics", action="store_true",
                   help="mode smooth: add the platform's Newton-Euler equations (robot file's mass, centre of mass, "
                        "inertia and their std) between consecutive states, tensions eliminated (docs/physics.md)")
    g.add_argument("--slack", action="store_true",
                   help="logs with tensions tau1..n: slack cables from the load cells through the robot file's [tensions] "
                        "filter and delay; a tension below 1.5x slack_tension_n (default: half its tension_min_n) flags "
                        "the row slack:cable<i>, a sustained slack (0.1 s) drops the cable's length and swivel, flags "
                        "slack:l<i>;slack:sigma<i> (docs/physics.md)")
    g.add_argument("--tensions", action="store_true",
                   help="logs with tensions tau1..n: add the measured tensions' wrench balance (robot file's mass, "
                        "centre of mass and [tensions] std, filter, delay, offsets) to every dk/batch sample and "
                        "smoother pose, gated per row; implies --slack (docs/physics.md; quasi-static logs)")
    g.add_argument("--no-fault-detection", action="store_true",
                   help="keep every reading: no range, frozen-encoder or slip detection and no per-sample gate")


def _add_calibration_options(e) -> None:
    g = e.add_argument_group("calibration")
    g.add_argument("--calibration", type=calibration_file, default=None, metavar="CAL.toml",
                   help="apply a calibration file (from 'cablepose calibrate') before estimating, in every mode: "
                        "the AHRS and swivel columns are shifted in time by their latencies (linear "
                        "interpolation), then offsets, winch scales and the AHRS mounting rotation are removed")
    g.add_argument("--self-calibrate", action="store_true",
                   help="calibrate from this log first (with --calibration as the prior, if given) and apply "
                        "the result; parameters the log cannot determine stay at their prior")
    g.add_argument("--no-self-calibrate", action="store_true",
                   help="do not self-calibrate by default: modes smooth and window on a log of 20 s or more with "
                        "lengths, swivels and the AHRS run the validated self-calibration and apply only the "
                        "groups that lower the held-out cost, unless --calibration is given "
                        "(docs/self_calibration.md)")
    g.add_argument("--calib-groups", type=calibration_groups, default=None,
                   help="--self-calibrate: groups to estimate (as 'calibrate --groups'; default "
                        "lengths,swivels,imu,imu_delay: the swivel latency is left out, since with locked winches "
                        "it is not separable from the AHRS latency; with --tensions or --slack also tensions, the "
                        "load-cell offsets of the log's tau columns)")
    g.add_argument("--calib-out", default=None, metavar="CAL.toml",
                   help="--self-calibrate: also write the calibration to this file (never over an input)")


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
    e.add_argument("--sensors", default=None,
                   help="sensor set: letters s (swivel angles), l (cable lengths), i (IMU attitude); default: the robot's (sli with swivel pulleys, li with plain anchors only)")
    e.add_argument("--mode", default="dk", choices=["dk", "batch", "window", "smooth"],
                   help="dk: per-sample DK, warm-started (default); batch: the same estimator on every row at once "
                        "(guesses from decimated DK); window: sliding-window (fixed-lag) smoother; smooth: "
                        "whole-trajectory smoother. What solves each is --engine")
    e.add_argument("--engine", default="compiled", choices=["compiled", "gtsam"],
                   help="what solves the mode's factor graph: compiled (default: numba kernels; dk/batch Gauss-Newton "
                        "per sample, the smoothers' block-tridiagonal chain solver; with --loss huber/cauchy dk runs "
                        "GTSAM's robust factors and batch vectorized numpy) or gtsam (GTSAM's own solvers of the same "
                        "graph: dk/batch each Gauss-Newton step a GTSAM JacobianFactor solve, smooth GTSAM's "
                        "elimination, window the same fixed-lag smoother on GTSAM's linearization and elimination; slower). "
                        "The engine that ran is printed "
                        "and recorded in the provenance ('engine'); docs/graph.md")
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
    _add_calibration_options(e)
    add_termination_options(e)
    add_trust_options(e)
    e.set_defaults(func=cmd_estimate)
