"""The run configuration of ``cablepose estimate`` and ``cablepose.estimate()``: one frozen,
sectioned, typed object, validated once.

Sections (a TOML file may group its keys under these table names)::

    mode                                       dk | batch | window | smooth
    [input]        robot, sensors, units, log_format, initial_xyz_m, initial_rpy_deg
    [termination]  itc, k_sigma, residual_norm_tol, max_iterations, step_tol, grad_tol,
                   max_condition, min_iterations        (the paper's ITCs 1-5, Algorithms 1-2)
    [trust]        max_std, no_std_inflation, no_plausibility, fault_gate, no_fault_detection, statics, slack,
                   tensions, dynamics, loss, no_marginals
    [prior]        prior_model, prior_psd, prior_speed, prior_rate_deg, motion_loss
    [window]       lag
    [batch]        guess, guess_stride
    [calibration]  calibration, self_calibrate, no_self_calibrate, calib_groups, calib_out
    [solver]       engine                  (compiled | gtsam: what solves the mode's graph, docs/graph.md)
    [output]       out, out_dir, out_format, jobs, plot, quiet

A key is the command-line option's name with ``_`` or ``-`` (``k-sigma = 3``), at the top level
or in its section's table. The same rules check a command-line flag, a TOML value and a Python
keyword; an error names the field (:class:`~cablepose.errors.OptionError` for keywords and
flags, :class:`~cablepose.errors.ConfigError` for a file). Units: SI, except the options named
``_deg`` and ``max_std`` (cm, deg), as on the command line. Nothing here imports numpy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Callable, Mapping

from cablepose.errors import ConfigError, InputError, OptionError
from cablepose.files import did_you_mean, read_toml
from cablepose.models.calibration_groups import GROUP_ALIASES, GROUPS, parse_groups

__all__ = [
    "Config", "InputConfig", "TerminationConfig", "TrustConfig", "PriorConfig", "WindowConfig", "BatchConfig",
    "CalibrationConfig", "SolverConfig", "OutputConfig", "ENGINES", "UnknownOptionError", "MODES", "SECTIONS", "OPTION_SECTION",
    "read_config_file", "finite_float", "positive_float", "nonnegative_float", "positive_int", "nonnegative_int",
    "condition_limit", "calibration_file", "calibration_groups", "CALIBRATION_GROUPS", "CALIBRATION_GROUP_ALIASES", "DEFAULT_CALIBRATION_GROUPS",
]

MODES = ("dk", "batch", "window", "smooth")
#: ``[solver] engine``: the compiled (numba) solvers of every mode, or GTSAM's own solvers of the
#: same graph (dk, batch: per-sample GTSAM Gauss-Newton; smooth: GTSAM's elimination; window:
#: the same fixed-lag smoother on GTSAM's linearization and elimination)
ENGINES = ("compiled", "gtsam")

#: cablepose.calibration.params.GROUPS and its aliases, spelled out so that validating a
#: configuration imports no numpy or gtsam (a test holds them equal)
CALIBRATION_GROUPS = GROUPS
CALIBRATION_GROUP_ALIASES = GROUP_ALIASES
DEFAULT_CALIBRATION_GROUPS = "lengths,swivels,imu,time"


class UnknownOptionError(OptionError, TypeError):
    """An option name that does not exist (a ``TypeError`` too, as for an unknown keyword)."""


# ----------------------------------------------------------------------------- value rules
def _number(value, what: str) -> float:
    if isinstance(value, bool):
        raise ValueError(f"{value!r} is not a number ({what})")
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{value!r} is not a number ({what})") from None
    if not math.isfinite(v):
        raise ValueError(f"{value!r} is not a finite number ({what})")
    return v


def finite_float(value) -> float:
    """A finite float (refuses nan, inf)."""
    return _number(value, "expected a finite value")


def positive_float(value) -> float:
    """A finite float > 0."""
    v = _number(value, "expected a finite value > 0")
    if v <= 0:
        raise ValueError(f"{value!r} must be > 0")
    return v


def nonnegative_float(value) -> float:
    """A finite float >= 0."""
    v = _number(value, "expected a finite value >= 0")
    if v < 0:
        raise ValueError(f"{value!r} must be >= 0")
    return v


def _integer(value) -> int:
    if isinstance(value, bool):
        raise ValueError(f"{value!r} is not an integer")
    if isinstance(value, int):
        return value
    if isinstance(value, float) and value.is_integer():
        return int(value)
    try:
        return int(str(value).strip())
    except ValueError:
        raise ValueError(f"{value!r} is not an integer") from None


def positive_int(value) -> int:
    """An integer >= 1."""
    v = _integer(value)
    if v < 1:
        raise ValueError(f"{value!r} must be an integer >= 1")
    return v


def nonnegative_int(value) -> int:
    """An integer >= 0."""
    v = _integer(value)
    if v < 0:
        raise ValueError(f"{value!r} must be an integer >= 0")
    return v


def condition_limit(value) -> float:
    """A finite condition-number limit > 1."""
    v = _number(value, "expected a finite value > 1")
    if v <= 1:
        raise ValueError(f"{value!r} must be > 1 (a condition number)")
    return v


def _boolean(value) -> bool:
    if not isinstance(value, bool):
        raise ValueError(f"expected true or false, got {value!r}")
    return value


#: ``[trust] statics``: ``auto`` (default: the statics rows in dk, batch and smooth on an
#: underactuated robot, each row's noise counting the inertial wrench of the motion its
#: neighbours' readings show), ``on`` (the declared model error only: quasi-static logs), ``off``
STATICS_VALUES = ("auto", "on", "off")


def _statics_value(value) -> str:
    """``auto``, ``on`` or ``off``; a boolean is ``on`` (true) or ``off`` (false)."""
    if isinstance(value, bool):
        return "on" if value else "off"
    v = _text(value) if isinstance(value, (str, Path)) else None
    if v not in STATICS_VALUES:
        raise ValueError(f"expected one of {', '.join(STATICS_VALUES)} (or true / false), got {value!r}")
    return v


def _text(value) -> str:
    if isinstance(value, Path):
        return str(value)
    if not isinstance(value, str):
        raise ValueError(f"expected a string, got {value!r}")
    return value


def _choice(*choices: str) -> Callable[[Any], str]:
    def check(value) -> str:
        v = _text(value)
        if v not in choices:
            raise ValueError(f"{v!r} is not one of {', '.join(choices)}")
        return v

    return check


def _vector(n: int, one: Callable[[Any], float]) -> Callable[[Any], tuple]:
    def check(value) -> tuple:
        if isinstance(value, (str, bytes, Mapping)) or not hasattr(value, "__len__"):
            raise ValueError(f"expected a list of {n} values, got {value!r}")
        items = list(value)
        if len(items) != n:
            raise ValueError(f"expected {n} values, got {len(items)}")
        return tuple(one(v) for v in items)

    return check


def _sensors(value) -> str:
    s = _text(value)
    if not s or set(s) - set("sli") or len(set(s)) != len(s):
        raise ValueError(f"{s!r}: use letters s (swivel), l (lengths), i (IMU), each once, e.g. sli")
    return s


def _units(value) -> str:
    from cablepose.io.units import parse_units  # noqa: PLC0415 - io is below config; numpy-free check

    s = _text(value)
    try:
        parse_units(s)
    except InputError as exc:
        raise ValueError(str(exc)) from None
    return s


def calibration_file(value) -> str:
    """An existing ``.toml`` calibration file."""
    s = _text(value)
    p = Path(s)
    if p.suffix.lower() != ".toml":
        raise ValueError(f"{s}: a calibration file ends in .toml")
    if not p.is_file():
        raise ValueError(f"{s}: no such file")
    return s


def calibration_groups(value) -> str:
    """Calibration groups (comma-separated or a list; aliases time, offsets, all), canonical."""
    items = value.split(",") if isinstance(value, str) else list(value) if isinstance(value, (list, tuple)) else None
    if items is None:
        raise ValueError(f"expected a comma-separated string of groups, got {value!r}")
    out = parse_groups(items, what="")
    if not out:
        raise ValueError(f"{value!r}: no calibration group given")
    return ",".join(out)


def _optional(check: Callable[[Any], Any]) -> Callable[[Any], Any]:
    def opt(value):
        return None if value is None else check(value)

    opt.__wrapped__ = check  # type: ignore[attr-defined]
    return opt


def _rule(check: Callable[[Any], Any]):
    """Dataclass field metadata: the value rule of a field."""
    return {"check": check}


# ----------------------------------------------------------------------------- sections
@dataclass(frozen=True)
class InputConfig:
    """How to read the log and which sensors to use."""

    robot: str | None = field(default=None, metadata=_rule(_optional(_text)))
    #: None: the robot's own sensors (``cablepose.pipeline.sensors_for``: ``sli`` with swivel
    #: pulleys, ``li`` without), resolved once the robot is loaded
    sensors: str | None = field(default=None, metadata=_rule(_optional(_sensors)))
    units: str | None = field(default=None, metadata=_rule(_optional(_units)))
    log_format: str | None = field(default=None, metadata=_rule(_optional(_text)))
    initial_xyz_m: tuple[float, float, float] | None = field(default=None,
                                                             metadata=_rule(_optional(_vector(3, finite_float))))
    initial_rpy_deg: tuple[float, float, float] | None = field(default=None,
                                                               metadata=_rule(_optional(_vector(3, finite_float))))


@dataclass(frozen=True)
class TerminationConfig:
    """The iteration termination conditions ITC 1-5 (paper Algorithms 1 and 2)."""

    itc: str = field(default="B", metadata=_rule(_choice("A", "B")))
    k_sigma: float = field(default=3.0, metadata=_rule(positive_float))
    residual_norm_tol: float = field(default=1e-8, metadata=_rule(positive_float))
    max_iterations: int = field(default=100, metadata=_rule(positive_int))
    step_tol: float = field(default=1e-4, metadata=_rule(nonnegative_float))
    grad_tol: float = field(default=1e-4, metadata=_rule(nonnegative_float))
    max_condition: float = field(default=1e6, metadata=_rule(condition_limit))
    min_iterations: int = field(default=1, metadata=_rule(nonnegative_int))


@dataclass(frozen=True)
class TrustConfig:
    """Plausibility, robustness and the precision limit (``max_std``: cm, deg)."""

    max_std: tuple[float, float] | None = field(default=None, metadata=_rule(_optional(_vector(2, positive_float))))
    no_std_inflation: bool = field(default=False, metadata=_rule(_boolean))
    no_plausibility: bool = field(default=False, metadata=_rule(_boolean))
    fault_gate: float | None = field(default=None, metadata=_rule(_optional(positive_float)))
    no_fault_detection: bool = field(default=False, metadata=_rule(_boolean))
    loss: str = field(default="none", metadata=_rule(_choice("none", "huber", "cauchy")))
    no_marginals: bool = field(default=False, metadata=_rule(_boolean))
    #: the platform's static equilibrium as extra rows in every dk/batch sample and smoother pose
    #: (issue 21): ``auto``, ``on`` or ``off`` (:data:`STATICS_VALUES`; true = on, false = off)
    statics: str = field(default="auto", metadata=_rule(_statics_value))
    #: measured tensions (the log's tau columns): a cable below the robot's slack_tension_n is slack,
    #: its length and swivel dropped in that dk/batch row (issue 21)
    slack: bool = field(default=False, metadata=_rule(_boolean))
    #: measured tensions (the log's tau columns) as the wrench balance's rows in every dk/batch
    #: sample and on every smoother pose, slack cables dropped as with ``slack`` (issue 21)
    tensions: bool = field(default=False, metadata=_rule(_boolean))
    #: Newton-Euler between consecutive states (robot file's mass, centre of mass, inertia) in
    #: the smoother (mode smooth, WNOA prior; issue 21)
    dynamics: bool = field(default=False, metadata=_rule(_boolean))


@dataclass(frozen=True)
class PriorConfig:
    """The smoothers' motion prior."""

    prior_model: str = field(default="wnoa", metadata=_rule(_choice("wnoa", "random_walk")))
    prior_psd: tuple[float, float] | None = field(default=None, metadata=_rule(_optional(_vector(2, positive_float))))
    prior_speed: float = field(default=0.001, metadata=_rule(positive_float))
    prior_rate_deg: float = field(default=math.degrees(0.001), metadata=_rule(positive_float))
    motion_loss: str = field(default="none", metadata=_rule(_choice("none", "student")))


@dataclass(frozen=True)
class WindowConfig:
    """The sliding window."""

    lag: float = field(default=1.0, metadata=_rule(positive_float))


@dataclass(frozen=True)
class BatchConfig:
    """Batch DK's starting guesses."""

    guess: str = field(default="decimated", metadata=_rule(_choice("decimated", "imu")))
    guess_stride: int = field(default=50, metadata=_rule(positive_int))


@dataclass(frozen=True)
class CalibrationConfig:
    """A calibration file to apply, or a self-calibration from the log."""

    calibration: str | None = field(default=None, metadata=_rule(_optional(calibration_file)))
    self_calibrate: bool = field(default=False, metadata=_rule(_boolean))
    #: turn off the default self-calibration of the smoothers on long logs (issue 18,
    #: docs/self_calibration.md); ``self_calibrate`` asks for it in every mode
    no_self_calibrate: bool = field(default=False, metadata=_rule(_boolean))
    calib_groups: str | None = field(default=None, metadata=_rule(_optional(calibration_groups)))
    calib_out: str | None = field(default=None, metadata=_rule(_optional(_text)))


@dataclass(frozen=True)
class SolverConfig:
    """What solves the mode's factor graph (:data:`ENGINES`; docs/graph.md)."""

    engine: str = field(default="compiled", metadata=_rule(_choice(*ENGINES)))


@dataclass(frozen=True)
class OutputConfig:
    """Where and how the estimate is written (the command line's; the API writes nothing)."""

    out: str | None = field(default=None, metadata=_rule(_optional(_text)))
    out_dir: str | None = field(default=None, metadata=_rule(_optional(_text)))
    out_format: str = field(default="parquet", metadata=_rule(_choice("parquet", "csv")))
    jobs: int = field(default=1, metadata=_rule(positive_int))
    plot: str | None = field(default=None, metadata=_rule(_optional(_text)))
    quiet: bool = field(default=False, metadata=_rule(_boolean))


SECTIONS: dict[str, type] = {
    "input": InputConfig, "termination": TerminationConfig, "trust": TrustConfig, "prior": PriorConfig,
    "window": WindowConfig, "batch": BatchConfig, "calibration": CalibrationConfig, "solver": SolverConfig,
    "output": OutputConfig,
}

#: option name (the command line's ``dest``) -> its section ("" for ``mode``)
OPTION_SECTION: dict[str, str] = {"mode": ""}
for _sec, _cls in SECTIONS.items():
    for _f in fields(_cls):
        OPTION_SECTION[_f.name] = _sec

#: options that only the command line has (the API returns the table; it writes nothing)
OUTPUT_OPTIONS = tuple(f.name for f in fields(OutputConfig) if f.name != "quiet")


def _check(cls: type, name: str, value, where: str, error: type[InputError]):
    f = next(f for f in fields(cls) if f.name == name)
    try:
        return f.metadata["check"](value)
    except ValueError as exc:
        raise error(f"{where}: {exc}") from None


@dataclass(frozen=True)
class Config:
    """The whole run configuration (frozen; every value checked when built with
    :meth:`from_options`, :meth:`from_toml` or :meth:`from_mapping`)."""

    mode: str = "dk"
    input: InputConfig = field(default_factory=InputConfig)
    termination: TerminationConfig = field(default_factory=TerminationConfig)
    trust: TrustConfig = field(default_factory=TrustConfig)
    prior: PriorConfig = field(default_factory=PriorConfig)
    window: WindowConfig = field(default_factory=WindowConfig)
    batch: BatchConfig = field(default_factory=BatchConfig)
    calibration: CalibrationConfig = field(default_factory=CalibrationConfig)
    solver: SolverConfig = field(default_factory=SolverConfig)
    output: OutputConfig = field(default_factory=OutputConfig)
    #: the ``--config`` file the values came from (recorded in the provenance), or None
    source: str | None = None

    # ------------------------------------------------------------------ building
    @classmethod
    def from_mapping(cls, values: Mapping[str, Any], *, where: str = "option", error: type[InputError] = OptionError,
                     base: "Config | None" = None, allowed: tuple[str, ...] | None = None,
                     source: str | None = None, labels: Mapping[str, str] | None = None) -> "Config":
        """A configuration from flat option names (``k_sigma`` or ``k-sigma``) over ``base``
        (default: the defaults). ``where`` prefixes the messages (``"estimate()"``; ``""``: the
        command line's flag names, ``--k-sigma``); an unknown
        name raises :class:`UnknownOptionError` with a "did you mean"."""
        base = cls() if base is None else base
        valid = OPTION_SECTION if allowed is None else {k: OPTION_SECTION[k] for k in allowed}
        changes: dict[str, dict[str, Any]] = {}
        mode = base.mode
        for key, value in values.items():
            name = str(key).replace("-", "_")
            if name not in valid:
                raise UnknownOptionError(f"{where or 'estimate'}: unknown option {key!r}{did_you_mean(name, valid)}; valid: "
                                         f"{', '.join(sorted(valid))}")
            shown = labels.get(key, key) if labels else key
            label = f"{where}: {shown}" if where else f"--{str(shown).replace('_', '-')}"
            sec = valid[name]
            if not sec:
                mode = _check_mode(value, label, error)
                continue
            changes.setdefault(sec, {})[name] = _check(SECTIONS[sec], name, value, label, error)
        new = {sec: replace(getattr(base, sec), **kw) for sec, kw in changes.items()}
        return replace(base, mode=mode, source=source if source is not None else base.source, **new)

    @classmethod
    def from_options(cls, **options) -> "Config":
        """A configuration from Python keywords (the API): ``Config.from_options(mode="smooth",
        sensors="li", lag=2)``; errors are :class:`~cablepose.errors.OptionError`."""
        return cls.from_mapping(options, where="option")

    @classmethod
    def from_toml(cls, path, base: "Config | None" = None) -> "Config":
        """A configuration from a TOML file (keys at the top level or in their section's table)."""
        labelled = read_config_file(path)
        return cls.from_mapping({k: v for k, (_, v) in labelled.items()}, where=f"--config {path}", error=ConfigError,
                                base=base, source=str(path), labels={k: lab for k, (lab, _) in labelled.items()})

    # ------------------------------------------------------------------ reading
    def options(self) -> dict[str, Any]:
        """Flat ``{option name: value}`` (tuples as lists): JSON-able, what the provenance
        records, and what :meth:`from_mapping` reads back."""
        out: dict[str, Any] = {"mode": self.mode}
        for sec in SECTIONS:
            part = getattr(self, sec)
            for f in fields(part):
                v = getattr(part, f.name)
                out[f.name] = list(v) if isinstance(v, tuple) else v
        return dict(sorted(out.items()))

    def sections(self) -> dict[str, dict[str, Any]]:
        """``{section: {option: value}}`` (``mode`` at the top)."""
        out: dict[str, Any] = {"mode": self.mode}
        for sec in SECTIONS:
            part = getattr(self, sec)
            out[sec] = {f.name: (list(v) if isinstance(v := getattr(part, f.name), tuple) else v)
                        for f in fields(part)}
        return out

    def with_options(self, **options) -> "Config":
        """A copy with ``options`` changed (checked as in :meth:`from_options`)."""
        return Config.from_mapping(options, base=self)

    # ------------------------------------------------------------------ derived, SI
    @property
    def max_std_m_rad(self) -> tuple[float, float] | None:
        """``trust.max_std`` in (m, rad), or None (the defaults)."""
        ms = self.trust.max_std
        return None if ms is None else (ms[0] / 100.0, math.radians(ms[1]))

    @property
    def calibration_groups(self) -> str:
        return self.calibration.calib_groups or DEFAULT_CALIBRATION_GROUPS


def _check_mode(value, where: str, error: type[InputError]) -> str:
    try:
        return _choice(*MODES)(value)
    except ValueError as exc:
        raise error(f"{where}: {exc}") from None


def read_config_file(path) -> dict[str, tuple[str, Any]]:
    """The flat ``{option: (label, value)}`` of a run-configuration TOML (the label is how the
    file spells the key, for messages). Keys may sit at the top level or
    in their own section's table; an unknown table or key is a :class:`ConfigError` naming it."""
    what = f"--config {path}"
    doc = read_toml(path, what, ConfigError)
    flat: dict[str, Any] = {}
    labels: dict[str, str] = {}

    def put(name: str, value, label: str) -> None:
        if name in flat:
            raise ConfigError(f"{what}: {label}: given twice (also as {labels[name]})")
        flat[name], labels[name] = value, label

    for key, value in doc.items():
        name = key.replace("-", "_")
        if isinstance(value, dict) and name in SECTIONS:
            for k, v in value.items():
                n = k.replace("-", "_")
                label = f"[{key}] {k}"
                if n not in OPTION_SECTION or OPTION_SECTION[n] == "":
                    valid = [o for o, s in OPTION_SECTION.items() if s == name]
                    raise ConfigError(f"{what}: unknown option {label!r}{did_you_mean(n, valid)}; valid in "
                                      f"[{key}]: {', '.join(valid)}")
                if OPTION_SECTION[n] != name:
                    raise ConfigError(f"{what}: {label}: belongs in [{OPTION_SECTION[n]}], not [{key}]")
                put(n, v, label)
        elif isinstance(value, dict):
            raise ConfigError(f"{what}: unknown table [{key}]{did_you_mean(name, SECTIONS)}; tables: "
                              f"{', '.join(SECTIONS)}")
        else:
            if name not in OPTION_SECTION:
                raise ConfigError(f"{what}: unknown option {key!r}{did_you_mean(name, OPTION_SECTION)}; valid: "
                                  f"{', '.join(sorted(OPTION_SECTION))}")
            put(name, value, key)
    return {n: (labels[n], v) for n, v in flat.items()}
