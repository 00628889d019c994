"""The estimation pipeline: log + robot + configuration -> estimate.

This is the only place that decides a row's final status and flags. The command line
(``cablepose estimate``) and the Python API (:func:`cablepose.estimate`) are thin layers over
:func:`run`, so both give the same table. The steps, in order:

1. the calibration step (:func:`calibration_step`): a calibration file applied, or a
   self-calibration from the log, before any mode;
2. the mode: ``dk`` (per-sample DK, paper eq. 12 iterated under ITCs 1-5, warm-started),
   ``batch`` (the same estimator on every row at once), ``window`` (sliding-window smoother),
   ``smooth`` (whole-trajectory smoother), each on the engine of ``[solver] engine``
   (``compiled``: numba kernels; ``gtsam``: GTSAM's own solvers of the same graph; the engine
   that actually ran is ``Estimate.engine``, recorded in the provenance; docs/graph.md);
3. dk and batch: honest std (:func:`cablepose.solvers.honest.honest_std`: the log's a-posteriori
   variance factors, never below the robot file's sigmas) and the ``no_redundancy`` flag;
4. range flags (``range:<channel>``) of cells outside the sensor's range;
5. final statuses (:func:`finalize`): the ``solved`` column and the ``imprecise`` flag.

Status semantics (what a researcher can rely on):

- ``status`` says how the solver ended (an ITC, ``smoothed``, or why it failed);
- ``solved`` (bool) says whether the row carries a solution of its own readings: a converged,
  plausible pose (``itc*`` or ``smoothed``), or a converged, plausible pose whose honest std
  exceeds ``max_std`` (status ``poorly_determined``, flag ``imprecise``: the pose and its std
  are kept; the std is honest, even when it is large);
- rows with a pose that are not solved: the smoothers' ``bridged`` / ``prior_only`` rows and
  ``poorly_determined`` rows flagged ``inconsistent``, ``not_converged`` or
  ``not_self_determined``;
- a run has "nothing solved" (exit 3) only when no row has a pose at all.
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass, field
from dataclasses import replace as _replace
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pandas as pd

from cablepose.config import Config
from cablepose.errors import LogFormatError, OptionError, OutputPathError
from cablepose.firstrun import compile_notice
from cablepose.io.atomic import check_output_path
from cablepose.io.estimates import add_flags, result_frame
from cablepose.io.logs import Log, check_log_ranges, check_times, read_log, require_sensors
from cablepose.models.measurements import robot_sensor_letters, sensor_mask
from cablepose.models.robot import Robot, load_robot
from cablepose.models.rotations import rotation_from_rpy
from cablepose.models.statics import statics_residual
from cablepose.solvers.findings import table_findings
from cablepose.solvers.termination import PAPER_INITIAL_GUESS, SUCCESS, WITH_POSE, Status, Termination, set_a, set_b

__all__ = [
    "Estimate", "Progress", "run", "estimate_file", "read_input_log", "check_inputs", "check_outputs", "finalize",
    "calibration_step", "termination", "initial_guess", "motion_prior", "solved_mask", "has_pose_mask",
    "dk_params", "batch_params", "smoother_params", "window_params",
    "IMPRECISE", "NOT_SOLVED_FLAGS", "run_summary", "sensors_for", "with_robot_sensors",
]

#: flag of a solved row whose honest std exceeds ``max_std``
IMPRECISE = "imprecise"
#: flags that make a ``poorly_determined`` row not a solution of its own readings
NOT_SOLVED_FLAGS = ("inconsistent", "not_converged", "not_self_determined", "implausible")

#: ``progress(message)``: one line per stage (calibrating, compiling, solving ...)
Progress = Callable[[str], None]

_OK_TEXT = frozenset(s.value for s in SUCCESS)
_POSE_TEXT = frozenset(s.value for s in WITH_POSE)


@dataclass(frozen=True)
class Estimate:
    """What every mode returns: the estimate table (one row per log row, in order; the
    columns of :mod:`cablepose.io.estimates` plus ``solved``), the solver's note, the solve's
    seconds, the calibration applied (or None) and the warnings of the run."""

    frame: pd.DataFrame
    mode: str
    note: str = ""
    seconds: float = 0.0
    calibration: Any = None
    warnings: tuple[str, ...] = ()
    notes: tuple[str, ...] = field(default_factory=tuple)
    #: a channel rejected on most rows (:mod:`cablepose.solvers.findings`): one message each
    findings: tuple[str, ...] = ()
    #: what solved the mode's graph (``compiled ...`` or ``gtsam ...``, with the reason when the
    #: requested engine could not run it)
    engine: str = ""
    #: the physics' estimated variables (``--dynamics``: ``com_offset_m``, ``com_offset_std_m``,
    #: ``com_prior_std_m``, platform frame; empty otherwise), also in the provenance's ``physics``
    physics: dict = field(default_factory=dict)

    @property
    def rows(self) -> int:
        return len(self.frame)

    @property
    def solved(self) -> int:
        return int(self.frame["solved"].sum())

    @property
    def with_pose(self) -> int:
        return int(has_pose_mask(self.frame).sum())


# ----------------------------------------------------------------------------- config -> solver objects
def sensors_for(robot: Robot, sensors: str | None) -> str:
    """The sensor set of a run on ``robot``, the one rule every command and the API use: None
    (no ``--sensors`` given) is what the robot has (``robot_sensor_letters``: ``sli`` with
    swivel pulleys, ``li`` with plain anchors only); a set asking for ``s`` on a robot without
    swivel pulleys raises :class:`~cablepose.errors.OptionError` naming the robot and its cables."""
    if sensors is None:
        return robot_sensor_letters(robot)
    sensor_mask(robot, sensors)  # checks the letters against the robot
    return sensors


def with_robot_sensors(config: Config, robot: Robot) -> Config:
    """``config`` with its sensor set resolved for ``robot`` (:func:`sensors_for`)."""
    s = sensors_for(robot, config.input.sensors)
    return config if s == config.input.sensors else _replace(config, input=_replace(config.input, sensors=s))


def termination(config: Config, robot: Robot) -> Termination:
    """The termination of the DK solves (ITCs 1-5) with the trust options that live in it
    (``min_iterations``; ``max_std`` for dk and batch). The smoothers judge their own rows:
    their starting DK gets no std limit."""
    tc = config.termination
    common = dict(max_iterations=tc.max_iterations, step_tol=tc.step_tol, grad_tol=tc.grad_tol,
                  max_condition=tc.max_condition)
    term = set_a(tc.residual_norm_tol, **common) if tc.itc == "A" else set_b(robot, tc.k_sigma, **common)
    changes: dict[str, Any] = {"min_iterations": tc.min_iterations}
    if config.mode not in ("dk", "batch"):
        changes.update(max_position_std_m=math.inf, max_rotation_std_rad=math.inf)
    elif config.max_std_m_rad is not None:
        changes.update(max_position_std_m=config.max_std_m_rad[0], max_rotation_std_rad=config.max_std_m_rad[1])
    return term.with_options(**changes)


def initial_guess(config: Config) -> np.ndarray:
    """The first sample's guess [x, y, z, roll, pitch, yaw] (m, rad): the paper's zeta_0 unless given."""
    guess = PAPER_INITIAL_GUESS.copy()
    if config.input.initial_xyz_m is not None:
        guess[:3] = config.input.initial_xyz_m
    if config.input.initial_rpy_deg is not None:
        guess[3:] = np.deg2rad(config.input.initial_rpy_deg)
    return guess


def motion_prior(config: Config):
    """The smoothers' :class:`~cablepose.smoothing.motion.MotionPrior`."""
    from cablepose.smoothing.motion import MotionPrior

    pc = config.prior
    psd = pc.prior_psd
    return MotionPrior(model=pc.prior_model, rw_trans=pc.prior_speed, rw_rot=math.radians(pc.prior_rate_deg),
                       psd_rot=None if psd is None else psd[0], psd_trans=None if psd is None else psd[1])


def _smoother_max_std(config: Config) -> tuple[float, float]:
    from cablepose.smoothing.statuses import DEFAULT_MAX_STD

    return DEFAULT_MAX_STD if config.max_std_m_rad is None else config.max_std_m_rad


def auto_statics_set(sensors: str) -> bool:
    """``statics = "auto"`` puts statics rows on the sets with swivel angles (sl, sli, si) and
    leaves the others off. Measured (``experiments/physics_factors.py --statics-default``,
    docs/physics.md): with swivels auto is no worse than off on any regime (sl 1.2-2.6x better,
    si solvable, sli equal or better); with li (lengths and AHRS only) the swing with a 5 mm
    centre-of-mass error got 10% / 24% worse in position / rotation, and at 1 kHz with a 100 Hz
    AHRS 7% worse in position, with the rows between AHRS readings solved from lengths and
    statics alone below the 3-std coverage of the rest."""
    return "s" in sensors


def statics_setting(config: Config, robot: Robot, mode: str | None = None) -> tuple[bool, bool]:
    """(statics rows on, their noise counts each row's motion) of ``config`` on ``robot`` (issue 21):
    ``on``: (True, False), the declared model error only; ``off``: (False, False); ``auto``: on with
    the motion term (:func:`cablepose.models.statics.statics_motion_sigmas`) for an underactuated
    robot in dk, batch and smooth without measured tensions (their wrench balance is the same
    equilibrium) on the sets :func:`auto_statics_set` admits; else off (window: no statics rows).
    In batch, auto adds them only where the set needs them to be solved at all (si): batch is the
    vectorized fast path, and its statics re-solve every row with the per-sample solver (measured
    5-9x batch's time on sl and sli, docs/physics.md); ``on`` still asks for them."""
    v = config.trust.statics
    if v == "on":
        return True, False
    if v == "off":
        return False, False
    mode = config.mode if mode is None else mode
    sens = sensors_for(robot, config.input.sensors)
    if robot.n_cables >= 6 or mode == "window" or config.trust.tensions or not auto_statics_set(sens):
        return False, False
    if mode == "batch" and "l" in sens:  # lengths and swivels solve batch rows without statics
        return False, False
    return True, True


def _trust_params(config: Config, robot: Robot) -> dict[str, Any]:
    """The DK and batch parameters that come from ``[trust]``: plausibility, faults, loss, statics."""
    from cablepose.solvers.faults import FaultSettings
    from cablepose.solvers.plausibility import PlausibilityCheck

    tr = config.trust
    opts: dict[str, Any] = {"plausibility": None if tr.no_plausibility else PlausibilityCheck()}
    if tr.no_fault_detection:
        opts["faults"] = None
    elif tr.fault_gate is not None:
        opts["faults"] = FaultSettings(gate=tr.fault_gate)
    opts["loss"] = tr.loss
    statics, motion = statics_setting(config, robot)
    if statics:  # issue 21: the statics rows (auto: with each row's motion in their noise)
        opts["statics"] = True
        opts["statics_motion"] = motion
    if tr.tensions:  # issue 21: the measured tensions' wrench balance
        opts["tensions"] = True
    return opts


def dk_params(config: Config, robot: Robot, engine: str | None = None):
    """The per-sample DK's :class:`~cablepose.solvers.params.DKParams` of ``config`` on ``robot``
    (``engine``: :func:`dk_engine`'s)."""
    from cablepose.solvers.params import DKParams

    return DKParams(sensors=sensors_for(robot, config.input.sensors), engine=engine, **_trust_params(config, robot))


def batch_params(config: Config, robot: Robot, kernel: str | None = None):
    """Batch DK's :class:`~cablepose.solvers.params.BatchParams` of ``config`` on ``robot``
    (``kernel``: :func:`batch_engine`'s)."""
    from cablepose.solvers.params import BatchParams

    return BatchParams(sensors=sensors_for(robot, config.input.sensors), guess_method=config.batch.guess,
                       guess_stride=config.batch.guess_stride, kernel=kernel, **_trust_params(config, robot))


def smoother_params(config: Config, robot: Robot):
    """The whole-trajectory smoother's :class:`~cablepose.smoothing.params.SmootherParams` of ``config``."""
    from cablepose.smoothing.params import SmootherParams

    return SmootherParams(prior=motion_prior(config), sensors=sensors_for(robot, config.input.sensors),
                          init_termination=termination(config, robot), marginals=not config.trust.no_marginals,
                          loss=config.trust.loss, max_std=_smoother_max_std(config),
                          motion_loss=config.prior.motion_loss,
                          implementation="gtsam" if config.solver.engine == "gtsam" else "vectorized",
                          dynamics=config.trust.dynamics, statics=statics_setting(config, robot)[0],
                          statics_motion=statics_setting(config, robot)[1],
                          tensions=config.trust.tensions)


def window_params(config: Config, robot: Robot):
    """The sliding window's :class:`~cablepose.smoothing.params.WindowParams` of ``config``."""
    from cablepose.smoothing.params import WindowParams

    return WindowParams(lag_s=config.window.lag, prior=motion_prior(config), sensors=sensors_for(robot, config.input.sensors),
                        init_termination=termination(config, robot), covariance=not config.trust.no_marginals,
                        loss=config.trust.loss, max_std=_smoother_max_std(config),
                        engine="gtsam" if config.solver.engine == "gtsam" else None)


# ----------------------------------------------------------------------------- inputs, outputs
def read_input_log(path, robot: Robot, config: Config) -> Log:
    """Read a log with the configuration's units or log format. With a calibration file (and
    no self-calibration) the range check waits for the calibration (:func:`calibration_step`):
    relative encoders read as increments from power-on until their start-up offsets apply."""
    return read_log(path, robot, units=config.input.units, log_format=config.input.log_format,
                    check=not _checks_after_calibration(config))


def _checks_after_calibration(config: Config) -> bool:
    return bool(config.calibration.calibration) and not config.calibration.self_calibrate


def check_inputs(config: Config) -> None:
    """The checks of the configuration that read files (before any log is read): the log format
    loads, and units come from ``units`` or the log format, not both."""
    if config.input.units and config.input.log_format:
        raise OptionError("give the log's units either with --units or in the --log-format file, not both")
    if config.input.log_format:
        from cablepose.io.formats import load_log_format

        load_log_format(config.input.log_format)


def input_files(config: Config, logs=()) -> list[str]:
    """Every file the run reads: the logs and their provenance sidecars, the robot, the log
    format, the configuration and the calibration file. None of them is ever written."""
    out = []
    for p in logs:
        out += [str(p), str(Path(p).with_name(Path(p).name + ".meta.json"))]
    for p in (config.input.robot, config.input.log_format, config.source, config.calibration.calibration):
        if p:
            out.append(str(p))
    return out


def check_outputs(config: Config, logs) -> list[tuple[str, str | None]]:
    """(log, table to write) pairs, every output path checked before any work: suffix, folder,
    writable, not an input of the run (a log, its ``.meta.json``, the robot, log-format,
    configuration or calibration file) and no two outputs the same file. ``--out-dir`` is
    created here. Raises :class:`~cablepose.errors.OutputPathError` / ``OptionError``."""
    oc = config.output
    logs = [str(p) for p in logs]
    for p in logs:
        q = Path(p)
        if not q.exists():
            raise LogFormatError(f"{p}: no such file")
        if q.is_dir():
            raise LogFormatError(f"{p}: is a folder, expected a log file (.csv or .parquet)")
    inputs = input_files(config, logs)
    if oc.out and oc.out_dir:
        raise OptionError("give either --out (one log) or --out-dir (one or more logs), not both")
    if not oc.out and not oc.out_dir:
        raise OptionError("--out FILE (one log) or --out-dir DIR (several logs) is required")
    if oc.out:
        if len(logs) > 1:
            raise OptionError(f"--out names one file but {len(logs)} logs were given; use --out-dir DIR")
        outs = [oc.out]
        option = "--out"
    else:
        d = Path(str(oc.out_dir))
        if d.exists() and not d.is_dir():
            raise OutputPathError(f"--out-dir {d}: exists and is not a directory")
        if not d.exists() and not d.parent.is_dir():
            raise OutputPathError(f"--out-dir {d}: folder {d.parent} does not exist")
        outs = [str(d / f"{Path(p).stem}.est.{oc.out_format}") for p in logs]
        seen: dict[str, str] = {}
        for p, o in zip(logs, outs):
            if o in seen:
                raise OptionError(f"--out-dir: logs {seen[o]} and {p} would both write {o}; rename one")
            seen[o] = p
        option = "--out-dir"
        if not d.exists():
            d.mkdir()
    written: dict[str, str] = {}

    def claim(path: str, opt: str) -> None:
        key = str(Path(path).resolve())
        if key in written:
            raise OutputPathError(f"{opt} {path}: is also the {written[key]} output")
        written[key] = opt

    for o in outs:
        check_output_path(o, inputs=inputs, option=option)
        check_output_path(o + ".meta.json", suffixes=(), inputs=inputs, option=option)
        claim(o, option)
        claim(o + ".meta.json", option)
    if oc.plot:
        if len(logs) > 1:
            raise OptionError("--plot makes one PNG of one log; with several logs use cablepose evaluate --plot")
        check_output_path(oc.plot, suffixes=(".png",), inputs=inputs, option="--plot")
        claim(oc.plot, "--plot")
    check_calibration_out(config, logs)
    if config.calibration.calib_out:
        claim(config.calibration.calib_out, "--calib-out")
    return list(zip(logs, outs))


def check_calibration_out(config: Config, logs=()) -> None:
    """``--calib-out``: only with ``--self-calibrate``, a ``.toml`` that is not an input."""
    cc = config.calibration
    if cc.calib_out is None:
        return
    if not cc.self_calibrate:
        raise OptionError("--calib-out: only with --self-calibrate (it writes the calibration solved from the log)")
    check_output_path(cc.calib_out, suffixes=(".toml",), inputs=input_files(config, logs), option="--calib-out")


# ----------------------------------------------------------------------------- the calibration step
def calibration_step(robot: Robot, log: Log, config: Config, progress: Progress | None = None):
    """(log, calibration or None): the log with the calibration applied (a new Log; the input
    is not modified). ``--calibration``: read and applied; ``--self-calibrate``: solved from
    this log (:func:`self_calibration`), written to ``--calib-out`` when given, and applied.
    Neither given: modes smooth and window self-calibrate by default on long-enough logs
    (:func:`cablepose.calibration.default_self_calibration`; ``--no-self-calibrate`` turns
    it off); the calibration's info records that it ran by default and what it applied."""
    cc = config.calibration
    if cc.self_calibrate and cc.no_self_calibrate:
        raise OptionError("--self-calibrate and --no-self-calibrate: give one of them")
    by_default = ""
    if not cc.calibration and not cc.self_calibrate and not cc.no_self_calibrate:
        from cablepose.calibration import default_self_calibration

        on, why = default_self_calibration(log.t, sensors_for(robot, config.input.sensors), config.mode,
                                           log.measurements[:, robot.channel_slices()["i"]])
        by_default = why if on else ""
    if not cc.calibration and not cc.self_calibrate and not by_default:
        return log, None
    from cablepose.calibration import apply_calibration, read_calibration, write_calibration

    say = progress or (lambda _m: None)
    if cc.self_calibrate or by_default:
        say("self-calibrating from the log" + (f" by default ({by_default})" if by_default else ""))
        cal = self_calibration(robot, log, config, default_run=bool(by_default))
        cal.info["self_calibration_run"] = ("by default: " + by_default) if by_default else "--self-calibrate"
        applied = cal.info.get("applied_groups") or []
        say(f"self-calibration applied {', '.join(applied) if applied else 'nothing'}")
        for group, reason in (cal.info.get("not_applied") or {}).items():
            say(f"self-calibration: {group} not applied: {reason}")
        if by_default and not applied:
            return log, cal  # nothing passed the held-out check: the log as it is, the run recorded
        if cc.calib_out:
            write_calibration(cc.calib_out, cal, robot)
            say(f"wrote {cc.calib_out}")
    else:
        cal = read_calibration(cc.calibration, robot)
        say(f"calibration {cc.calibration} applied")
    Z = apply_calibration(robot, log.t, log.measurements, cal)
    log = _replace(log, measurements=Z)
    if _checks_after_calibration(config):  # read_input_log left it to this point
        log = check_log_ranges(log, robot, config.input.units if not config.input.log_format else None)
    return log, cal


def latency_after_calibration(robot: Robot, cal) -> Robot:
    """The robot whose AHRS latency std (what the smoothers' std counts for an unmodelled
    latency, :func:`cablepose.smoothing.systematic.add_systematic`) is the applied calibration's
    std when it estimated ``imu_delay`` (the stream was shifted), else the robot file's declared
    ``attitude_latency_std_ms`` (issue 18 item 6)."""
    if cal is None:
        return robot
    names = list(cal.names)
    if "imu_delay_s" not in names:
        return robot
    k = names.index("imu_delay_s")
    if not bool(cal.estimated[k]):
        return robot
    return _replace(robot, attitude_latency_std_s=float(cal.std[k]))


def tensions_after_calibration(robot: Robot, cal) -> Robot:
    """The robot whose load-cell offsets (the tension rows' and the slack rule's) are the applied
    calibration's ``tensions`` group where it was estimated (issue 21), else the robot file's."""
    from cablepose.calibration.tension_offsets import robot_with_calibrated_tensions

    return robot_with_calibrated_tensions(robot, cal)


def self_calibration(robot: Robot, log: Log, config: Config, default_run: bool = False):
    """The one call of the self-calibration (``--self-calibrate``, or the smoothers' default
    run with ``default_run``): the calibration solved from the log, with ``--calibration``
    (else the robot file's ``[calibration]`` table) as prior."""
    from cablepose.calibration import SELF_CALIBRATION_GROUPS, prior_from_robot_file, read_calibration, self_calibrate
    from cablepose.calibration.params import parse_groups
    from cablepose.calibration.selfcal import DEFAULT_RUN_GROUPS

    cc = config.calibration
    prior = read_calibration(cc.calibration, robot).as_prior() if cc.calibration else prior_from_robot_file(robot)
    # the validated, staged self-calibration (issue 18): only the groups that lower the held-out
    # cost are applied; --calib-groups, when given, replaces its default groups (the default
    # run's: the AHRS latency and mounting)
    groups = (parse_groups(cc.calib_groups) if cc.calib_groups else
              DEFAULT_RUN_GROUPS if default_run else SELF_CALIBRATION_GROUPS)
    if not cc.calib_groups and _tensions(log, config) is not None:
        groups = tuple(groups) + ("tensions",)  # the run uses the load cells: their offsets too (issue 21)
    res = self_calibrate(robot, log.t, log.measurements, sensors=sensors_for(robot, config.input.sensors), groups=groups,
                         prior=prior, tensions_n=log.tensions_n)
    cal = res.calibration
    cal.info["log_file"] = str(log.source)
    cal.info["stop_reason"] = res.stop_reason
    cal.info["iterations"] = cal.info.get("iterations")
    return cal


# ----------------------------------------------------------------------------- modes
def _tensions(log: Log, config: Config):
    """The log's measured tensions when slack detection or the tension rows are on (``--slack``,
    ``--tensions``, issue 21), else None."""
    return log.tensions_n if config.trust.slack or config.trust.tensions else None


def _numba() -> bool:
    from cablepose.solvers.kernels import available

    return available()


def dk_engine(config: Config) -> tuple[str | None, str]:
    """(``engine`` of the per-sample solver, what runs): ``compiled`` is the whole-sample compiled
    Gauss-Newton (numba), except with a robust loss, which only GTSAM's per-channel factors have."""
    want = config.solver.engine
    if want == "gtsam":
        return "gtsam", "gtsam (each sample's Gauss-Newton steps solved by GTSAM)"
    if not _numba():
        return "gtsam", "gtsam (numba is not importable: no compiled kernel)"
    if config.trust.loss != "none":
        return None, f"gtsam (robust loss {config.trust.loss}: GTSAM's per-channel robust factors; no compiled path)"
    return None, "compiled (numba per-sample Gauss-Newton)"  # None: the solver's default, numba


def batch_engine(config: Config) -> tuple[str | None, str]:
    """(``kernel`` of :func:`~cablepose.solvers.batch.solve_batch`, what runs)."""
    if config.solver.engine == "gtsam":
        return "gtsam", "gtsam (every row's Gauss-Newton steps solved by GTSAM, from the batch guesses)"
    if config.trust.loss != "none":
        return "numpy", f"numpy (vectorized IRLS for the robust loss {config.trust.loss}; no compiled path)"
    if not _numba():
        return "numpy", "numpy (numba is not importable: vectorized numpy)"
    return "numba", "compiled (numba batch Gauss-Newton)"


def _ran(engine: str, compiled: str, compiled_text: str, gtsam_text: str) -> str:
    """What a smoother result says ran (``<engine>[ + user factors ...]``), in words."""
    head, _, rest = (engine or "").partition(" ")
    return (compiled_text if head == compiled else gtsam_text) + (f" {rest}" if rest else "")


def _solve(robot: Robot, log: Log, config: Config, bar: bool, extra_factors=None) -> tuple[pd.DataFrame, str, str]:
    mode = config.mode
    term = termination(config, robot)
    if mode in ("dk", "batch"):
        if mode == "dk":
            from cablepose.solvers.dk import solve_trajectory

            engine, ran = dk_engine(config)
            traj = solve_trajectory(robot, log.measurements, term, initial_guess(config),
                                    params=dk_params(config, robot, engine), progress=bar, t=log.t,
                                    tensions=_tensions(log, config))
        else:
            from cablepose.solvers.batch import solve_batch

            kernel, ran = batch_engine(config)
            traj = solve_batch(robot, log.measurements, term, params=batch_params(config, robot, kernel), t=log.t,
                               tensions=_tensions(log, config))
        traj, note = _honest(robot, traj, term, config)
        return result_frame(robot, log.t, traj, mode), note, ran
    if mode == "smooth":
        from cablepose.smoothing.smoother import smooth_trajectory

        res = smooth_trajectory(robot, log.t, log.measurements, params=smoother_params(config, robot), progress=bar,
                                extra_factors=extra_factors, tensions=_tensions(log, config))
        note = f"smoother: {int(res.iterations[0]) if len(res.iterations) else 0} iterations; {res.stop_reason}"
        if res.prior is not None and res.prior.model == "wnoa":
            q = res.prior.q
            src = "from the data (95% upper confidence bound of the likelihood)" if res.psd is not None else "given"
            note += f"; WNOA prior q_rot {q[:3].mean():.3g} rad^2/s^3, q_trans {q[3:].mean():.3g} m^2/s^3 ({src})"
        ran = _ran(res.engine, "compiled", "compiled (numba chain solver)", "gtsam (GTSAM's elimination of the same graph)")
        frame = result_frame(robot, log.t, res, mode)
        if res.physics:  # the physics' estimated variables (the dynamics' centre-of-mass offset)
            frame.attrs["physics"] = dict(res.physics)
        return frame, note, ran
    if mode == "window":
        from cablepose.smoothing.window import run_window

        res = run_window(robot, log.t, log.measurements, params=window_params(config, robot),
                         initial=initial_guess(config), progress=bar, extra_factors=extra_factors)
        ran = _ran(res.engine, "chain", "compiled (numba chain fixed-lag smoother)",
                   "gtsam (GTSAM's linearization and elimination of the window's graph, same fixed-lag schedule)")
        return result_frame(robot, log.t, res, mode), res.stop_reason, ran
    raise OptionError(f"mode: unknown mode {mode!r}")  # pragma: no cover - Config checks it


def _honest(robot: Robot, traj, term: Termination, config: Config):
    """dk, batch: std from the log's variance factors (never below the file's sigmas), the
    poorly-determined re-check and the ``no_redundancy`` flag; (trajectory, note)."""
    from cablepose.solvers.honest import honest_std, mark_no_redundancy

    if config.trust.no_std_inflation:
        return mark_no_redundancy(traj), ""
    traj, factors = honest_std(robot, traj, term, statics=statics_setting(config, robot)[0])
    big = [f"{robot.channel_names[j]} x{factors[j]:.2f}" for j in range(factors.size) if factors[j] > 1.005]
    return traj, ("std inflated by the log's variance factors: " + ", ".join(big)) if big else ""


# ----------------------------------------------------------------------------- first run
#: the modules whose numba kernels a mode compiles (their sources key the warm-up marker)
_KERNEL_MODULES = {
    "dk": ("cablepose.solvers.kernels", "cablepose.solvers.leverage"),
    "batch": ("cablepose.solvers.kernels", "cablepose.solvers.leverage"),
    "smooth": ("cablepose.solvers.kernels", "cablepose.solvers.leverage", "cablepose.smoothing.chain_kernels",
               "cablepose.smoothing.psd"),
    "window": ("cablepose.solvers.kernels", "cablepose.solvers.leverage", "cablepose.smoothing.chain_kernels",
               "cablepose.smoothing.psd", "cablepose.smoothing.window_chain"),
}
#: rows of the warm-up solve (enough for every mode's code path; the kernels compile per type, not size)
WARM_UP_ROWS = 64


def _warm_up(robot: Robot, log: Log, config: Config):
    """On a first run (no warm marker for this mode and these kernel sources), solve the first
    :data:`WARM_UP_ROWS` rows quietly so that numba compiles the mode's kernels before the
    progress bar's clock starts. Returns the marker to write once the run succeeded (None when
    already warm). A short log is solved directly (its run is the warm-up)."""
    import importlib

    from cablepose.firstrun import is_warm, warm_marker

    files = []
    for name in _KERNEL_MODULES.get(config.mode, ()):
        mod = sys.modules.get(name) or importlib.import_module(name)
        files.append(str(mod.__file__))
    marker = warm_marker(f"{config.mode}-{config.trust.loss}", files)
    if is_warm(marker):
        return None
    if len(log) > 2 * WARM_UP_ROWS:
        k = WARM_UP_ROWS
        head = _replace(log, t=log.t[:k], measurements=log.measurements[:k],
                        tensions_n=None if log.tensions_n is None else log.tensions_n[:k],
                        ground_truth=None if log.ground_truth is None else log.ground_truth[:k],
                        out_of_range=None if log.out_of_range is None else log.out_of_range[:k])
        try:
            _solve(robot, head, config, bar=False)  # compile_notice (in run) ticks while numba compiles
        except Exception:  # noqa: BLE001 - only a warm-up: the real solve below reports any error
            return None
    return marker


def statics_slack(robot: Robot, frame: pd.DataFrame) -> np.ndarray:
    """(N, n) bool: without measured tensions, the cables whose tension eliminated by the statics
    (the weighted least-squares tensions of :func:`cablepose.models.statics.statics_residual`) at
    the row's pose is <= 0: the solution needs that cable slack (issue 21; a flag only, the
    readings stay, as the statics rows were solved with them)."""
    X = frame[["x", "y", "z", "roll", "pitch", "yaw"]].to_numpy(dtype=float)
    out = np.zeros((len(X), robot.n_cables), dtype=bool)
    has = np.isfinite(X).all(axis=1)
    if has.any():
        st = statics_residual(robot, rotation_from_rpy(X[has, 3:]), X[has, :3], jacobians=False)
        with np.errstate(invalid="ignore"):
            out[has] = st.valid[:, None] & (st.tensions_n <= 0.0)
    return out


# ----------------------------------------------------------------------------- final statuses
def finalize(frame: pd.DataFrame) -> pd.DataFrame:
    """The final statuses and flags (module docstring): a copy of ``frame`` with the boolean
    ``solved`` column right after ``status`` and the ``imprecise`` flag on solved rows whose
    std exceeds ``max_std`` (status ``poorly_determined``). The input is not modified (a
    shallow copy whose ``flags`` column is a new array)."""
    status = frame["status"]
    pose = np.isfinite(frame[["x", "y", "z", "roll", "pitch", "yaw"]].to_numpy(dtype=float)).all(axis=1)
    ok = status.isin(_OK_TEXT).to_numpy() & pose
    imprecise = (status == Status.POORLY_DETERMINED.value).to_numpy() & pose
    out = frame.drop(columns=["solved"]) if "solved" in frame.columns else frame.copy(deep=False)
    if "flags" not in out.columns:
        out["flags"] = ""
    rows = np.flatnonzero(imprecise)
    if rows.size:
        col = out["flags"].copy()  # only the imprecise rows' cells change (no whole-column rebuild)
        old = col.iloc[rows].tolist()
        new = []
        blocked = set(NOT_SOLVED_FLAGS)
        for k, i in enumerate(rows):
            f = old[k] if isinstance(old[k], str) else ""
            have = f.split(";") if f else []
            if not blocked.isdisjoint(have):
                imprecise[i] = False
                new.append(f)
            else:
                new.append(f if IMPRECISE in have else (f"{f};{IMPRECISE}" if f else IMPRECISE))
        col.iloc[rows] = new
        out["flags"] = col
    out.insert(int(out.columns.get_loc("status")) + 1, "solved", ok | imprecise)
    return out


def solved_mask(frame: pd.DataFrame) -> np.ndarray:
    """(N,) bool: rows with a solution of their own readings (the ``solved`` column; for an
    older table without it, the rows whose status is a solution)."""
    if "solved" in frame.columns:
        return frame["solved"].fillna(False).astype(bool).to_numpy()
    return frame["status"].astype(str).isin(_OK_TEXT).to_numpy()


def has_pose_mask(frame: pd.DataFrame) -> np.ndarray:
    """(N,) bool: rows that carry a pose (solved, or the smoothers' prior-only and bridged rows)."""
    return frame["status"].isin(_POSE_TEXT).to_numpy() | solved_mask(frame)


def run_summary(frame: pd.DataFrame, what: str, robot_sensors: str | None = None) -> tuple[int, list[str]]:
    """(exit code, warnings) of a finished table: 3 when no row has a pose ("nothing solved"),
    else 0 with a warning that gives the counts and what to do when fewer than half the rows
    are solved or any row is imprecise. ``estimate``, ``evaluate`` and ``export`` use it.
    ``robot_sensors``: every sensor letter the robot has (``robot_sensor_letters``), named in
    the "try more sensors" hint; None gives a hint without a set (a robot without swivel
    pulleys has no ``s``)."""
    n = len(frame)
    if n == 0:
        return 0, []
    solved = solved_mask(frame)
    pose = has_pose_mask(frame)
    counts = ", ".join(f"{s} {c}" for s, c in frame["status"].value_counts().items())
    if not pose.any():
        return 3, [f"{what}: no row has a pose ({n} rows: {counts})"]
    warnings = []
    k = int(solved.sum())
    if k < 0.5 * n:
        more = f"--sensors {robot_sensors}" if robot_sensors else "--sensors with every channel the robot has"
        warnings.append(f"{what}: only {k} of {n} rows solved ({100 * k / n:.1f}%; {int(pose.sum())} with a pose; "
                        f"{counts}); try more sensors ({more}), --mode smooth, or see the status column")
    # imprecise rows: solved and poorly determined (finalize's rule; no string search per row)
    imp = int((solved & (frame["status"] == Status.POORLY_DETERMINED.value).to_numpy()).sum())
    if imp:
        warnings.append(f"{what}: {imp} of {n} solved rows are imprecise (std beyond --max-std; pose and honest "
                        "std kept, flag 'imprecise'); with these sensors the pose is not determined to that limit, or an "
                        "uncalibrated AHRS latency counts in the std (the note says so: --self-calibrate, or "
                        "cablepose calibrate)")
    return 0, warnings


# ----------------------------------------------------------------------------- the pipeline
def _check_log(log: Log, robot: Robot, config: Config) -> None:
    if len(log) == 0:
        raise LogFormatError(f"{log.source}: the log has no samples (0 rows)")
    check_times(log.t, str(log.source))  # a Log built in memory meets the reader's rule too
    require_sensors(log, robot, sensors_for(robot, config.input.sensors))
    if config.trust.tensions and log.tensions_n is None:
        raise LogFormatError(f"{log.source}: --tensions needs the measured tensions, columns "
                             f"tau1..tau{robot.n_cables} (N); the log has none")


def _check_physics(robot: Robot, config: Config) -> None:
    """``--dynamics``: mode smooth with the WNOA prior, an underactuated robot; ``--statics``: an
    underactuated robot (issue 21)."""
    if config.trust.statics == "on":  # auto: off where statics cannot apply
        from cablepose.solvers.dk import check_statics  # as _solve: the solver modules load with the mode

        check_statics(robot)
        if config.mode == "window":
            # measured (experiments/physics_factors.py --smoother-statics, quasi-static log with
            # realistic errors): the window with a statics factor per pose diverged on sl (42 cm /
            # 112 deg mean, 13% of the rows within 3 std) and lost 20% in position on sli
            raise OptionError("statics: mode window has no statics rows (measured: with them the window "
                              "diverged on sensors sl); use --mode smooth, dk or batch (docs/physics.md)")
    if config.trust.tensions and config.mode == "window":
        raise OptionError("tensions: mode window has no tension rows (not measured there); use --mode smooth, dk "
                          "or batch (docs/physics.md)")
    if not config.trust.dynamics:
        return
    if config.mode != "smooth":
        raise OptionError(f"dynamics: only mode smooth has the Newton-Euler factor (got mode {config.mode}); "
                          "see docs/physics.md")
    if config.prior.prior_model != "wnoa":
        raise OptionError("dynamics: the Newton-Euler factor needs the WNOA prior's twists (prior_model wnoa, "
                          f"got {config.prior.prior_model})")
    if robot.n_cables >= 6:
        raise OptionError(f"dynamics: a robot with {robot.n_cables} >= 6 cables balances any wrench; the "
                          "Newton-Euler rows add no equation (they are for underactuated robots)")


def run(log: Log, robot: Robot, config: Config, *, progress: Progress | None = None,
        extra_factors=None) -> Estimate:
    """Estimate every row of ``log`` with ``config``; the only place that sets final statuses
    and flags. ``progress(message)`` gets one line per stage; the solvers' per-sample bars show
    unless ``config.output.quiet``. The log is not modified. ``extra_factors``: the user's own
    GTSAM factors on the pose / twist keys (modes smooth and window; docs/graph.md)."""
    config = with_robot_sensors(config, robot)
    _check_log(log, robot, config)
    _check_physics(robot, config)
    if extra_factors is not None and config.mode not in ("smooth", "window"):
        raise OptionError(f"extra_factors: only mode smooth or window takes user factors (the {config.mode} mode "
                          "solves each sample on its own); see docs/graph.md")
    say = progress or (lambda _m: None)
    with compile_notice(say):
        log, cal = calibration_step(robot, log, config, progress=say)
        robot = latency_after_calibration(robot, cal)
        robot = tensions_after_calibration(robot, cal)
        cold = _warm_up(robot, log, config)
        say(f"{config.mode}: solving {len(log)} rows")
        t0 = time.perf_counter()
        frame, note, engine = _solve(robot, log, config, bar=not config.output.quiet, extra_factors=extra_factors)
        seconds = time.perf_counter() - t0
        physics = dict(frame.attrs.pop("physics", None) or {})
    say(f"{config.mode}: solved in {seconds:.1f} s; final statuses, flags and findings")
    if cold is not None:
        from cablepose.firstrun import mark_warm

        mark_warm(cold)
    if log.out_of_range is not None and log.out_of_range.any():
        frame = add_flags(frame, log.out_of_range, [f"range:{c}" for c in robot.channel_names])
    if config.trust.statics == "on" and _tensions(log, config) is None and config.mode in ("dk", "batch"):
        frame = add_flags(frame, statics_slack(robot, frame), [f"statics_slack:cable{i + 1}"
                                                               for i in range(robot.n_cables)])
    frame = finalize(frame)
    _, warnings = run_summary(frame, str(log.source), robot_sensor_letters(robot))
    findings = tuple(f.message() for f in table_findings(robot, log.measurements, frame))
    return Estimate(frame=frame, mode=config.mode, note=note, seconds=seconds, calibration=cal,
                    warnings=tuple(warnings), notes=tuple(getattr(log, "notes", ())), findings=findings,
                    engine=engine, physics=physics)


def estimate_file(log_path, out_path: str | None, config: Config, *, argv=None, plot: str | None = None,
                  progress: Progress | None = None) -> tuple[Estimate, Log]:
    """Read, estimate and (``out_path``) write one log with its provenance; (estimate, log).
    The output paths must have been checked (:func:`check_outputs`)."""
    from cablepose.io.logs import write_table
    from cablepose.io.provenance import estimate_provenance

    robot = load_robot(config.input.robot)
    config = with_robot_sensors(config, robot)  # the provenance records the set that ran
    log = read_input_log(log_path, robot, config)
    if progress is not None:  # after the input checks: a refused log is one line on stderr
        _check_log(log, robot, config)
        progress(f"read {len(log)} rows of {log_path} (mode {config.mode}, sensors {config.input.sensors})")
    est = run(log, robot, config, progress=progress)
    if progress is not None and out_path is not None:
        progress(f"writing {out_path}")
    if out_path is not None:
        meta = estimate_provenance(robot, log_path, config.options(), est.frame, argv=argv, note=est.note,
                                   elapsed_s=est.seconds, config_file=config.source, calibration=est.calibration)
        meta["findings"] = list(est.findings)
        meta["engine"] = est.engine
        if est.physics:
            meta["physics"] = est.physics
        write_table(est.frame, out_path, metadata=meta)
    if plot:
        from cablepose.plots import plot_estimate

        plot_estimate(est.frame, plot, truth=log.ground_truth,
                      title=f"{Path(log_path).name}: {config.mode}, {config.input.sensors}")
    return est, log
