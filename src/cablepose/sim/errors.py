"""Sensor error models: composable, seeded, configured from a TOML file.

A configuration is a list of ``[[errors]]`` tables applied in order to the clean readings.
Each names its ``kind`` and the ``channels`` it acts on: group names ``lengths``, ``swivels``,
``attitude``, ``all``, or channel names such as ``l1``, ``sigma3``, ``yaw``. Parameters carry
their unit in their name: ``_m`` for length channels, ``_deg`` for angle channels (degrees
only at this edge), ``_n`` for tensions, ``_hz``/``_s`` for rates and durations.

Kinds:
- ``gaussian``: zero-mean, ``std_m`` / ``std_deg`` (scalar or one per channel; default the
  robot file's Table 3 values), times ``scale`` (default 1).
- ``uniform``: U(-b, b) with ``bound_m`` / ``bound_deg`` (the paper's appendix).
- ``quantization``: round to ``step_m`` / ``step_deg``; for lengths also ``motor_step_deg``
  with ``drum_radius_m`` (and ``gear_ratio``, default 1): step = r_drum * motor_step / ratio.
- ``offset``: a constant ``value_m`` / ``value_deg``, plus an unknown zero drawn once per
  channel with ``random_std_m`` / ``random_std_deg`` (relative encoders), plus a linear
  drift ``drift_m_per_s`` / ``drift_deg_per_s`` (an IMU yaw bias).
- ``scale`` (length channels only): a winch transmission-ratio error, reading = (1 + e) *
  reading with e = ``ratio_error`` (dimensionless, scalar or one per channel) plus a value
  drawn once per channel with ``ratio_random_std``. Put it before an ``offset`` entry for the
  convention reading = (1 + e) l + o.
- ``stiction`` (swivel channels only): while cable i's tension is below
  ``tension_threshold_n`` the pulley lags the model by up to ``breakaway_deg`` (default:
  stays put until the tension rises again); above it, the pulley follows the model.
- ``spikes``: at ``rate_hz`` per channel, a reading jumps by +-``magnitude_m`` / ``_deg``.
- ``dropouts``: runs of missing readings (NaN) starting at ``rate_hz`` per channel, with
  geometrically distributed lengths of mean ``mean_duration_s``.
"""

from __future__ import annotations

from cablepose.errors import ErrorConfigError  # noqa: F401 - re-exported
from cablepose.files import read_toml

from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np

from cablepose.models.robot import Robot
from cablepose.models.rotations import wrap_angle

__all__ = ["ErrorModel", "ErrorConfigError", "load_errors", "errors_from_dict", "apply_errors", "shipped_errors",
           "shipped_error_names", "KINDS"]

KINDS = ("gaussian", "uniform", "quantization", "offset", "scale", "stiction", "spikes", "dropouts")

_PARAMS = {
    "gaussian": {"std", "scale"},
    "uniform": {"bound"},
    "quantization": {"step", "motor_step_deg", "drum_radius_m", "gear_ratio"},
    "offset": {"value", "random_std", "drift"},
    "scale": {"ratio_error", "ratio_random_std"},
    "stiction": {"tension_threshold_n", "breakaway_deg"},
    "spikes": {"rate_hz", "magnitude"},
    "dropouts": {"rate_hz", "mean_duration_s"},
}


@dataclass(frozen=True, eq=False)
class ErrorModel:
    """One error model: its kind, the channel indices it acts on and its SI parameters."""

    kind: str
    channels: np.ndarray  # channel indices
    params: dict  # SI values; per-channel arrays where a parameter may differ by channel
    where: str = ""


@dataclass(frozen=True, eq=False)
class ErrorConfig:
    models: tuple[ErrorModel, ...]
    source: str = "<memory>"
    document: dict = field(default_factory=dict)


def shipped_errors(name: str) -> Path:
    """Path of a shipped error configuration (``table3_gaussian``, ``realistic``, ``appendix_uniform``, ``none``)."""
    p = Path(str(resources.files("cablepose.data").joinpath(f"errors/{name}.toml")))
    if not p.exists():
        raise ErrorConfigError(f"no shipped error configuration named {name!r}; use one of "
                               f"{', '.join(shipped_error_names())} or the path of a TOML file")
    return p


def shipped_error_names() -> list[str]:
    """Names of the shipped error configurations (``data/errors/*.toml``)."""
    folder = Path(str(resources.files("cablepose.data").joinpath("errors")))
    return sorted(f.stem for f in folder.glob("*.toml"))


def _select(robot: Robot, sel, where: str) -> np.ndarray:
    n = robot.n_cables
    groups = {
        "lengths": range(0, n),
        "swivels": range(n, 2 * n),
        "attitude": range(2 * n, 2 * n + 3),
        "all": range(0, 2 * n + 3),
    }
    items = [sel] if isinstance(sel, str) else sel
    if not isinstance(items, list) or not items:
        raise ErrorConfigError(f"{where}.channels: expected a name or a list of names, got {sel!r}")
    out: list[int] = []
    for it in items:
        if it in groups:
            out.extend(groups[it])
        elif it in robot.channel_names:
            out.append(robot.channel_names.index(it))
        else:
            raise ErrorConfigError(
                f"{where}.channels: unknown channel {it!r}; use lengths, swivels, attitude, all or one of {robot.channel_names}"
            )
    return np.array(sorted(set(out)), dtype=int)


def _per_channel(robot: Robot, entry: dict, base: str, ch: np.ndarray, where: str, default=None, required=True):
    """A parameter with unit suffix _m (length channels) and _deg (angle channels), in SI per channel."""
    is_angle = robot.angle_channels[ch]
    out = np.empty(ch.size)
    units = (("_m", ~is_angle, 1.0), ("_deg", is_angle, np.pi / 180.0))
    for unit, mask, _ in units:
        if not mask.any() and base + unit in entry:
            raise ErrorConfigError(f"{where}.{base}{unit}: given, but no selected channel is measured in {unit[1:]}")
    for unit, mask, conv in units:
        if not mask.any():
            continue
        key = base + unit
        if key in entry:
            v = entry[key]
            vals = np.asarray(v if isinstance(v, list) else [v] * int(mask.sum()), dtype=float)
            if vals.shape != (int(mask.sum()),) or not np.all(np.isfinite(vals)):
                raise ErrorConfigError(f"{where}.{key}: expected a finite number or one per selected channel "
                                       f"({int(mask.sum())}), got {v!r}")
            out[mask] = vals * conv
        elif default is not None:
            out[mask] = default[ch[mask]]
        elif required:
            raise ErrorConfigError(f"{where}: missing '{key}' for channels {[robot.channel_names[c] for c in ch[mask]]}")
        else:
            out[mask] = 0.0
    return out


def _scalar(entry, key, where, default=None, positive=False):
    if key not in entry:
        if default is None:
            raise ErrorConfigError(f"{where}: missing '{key}'")
        return default
    v = entry[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) or (positive and v <= 0) or v < 0:
        raise ErrorConfigError(f"{where}.{key}: expected a {'positive' if positive else 'non-negative'} number, got {v!r}")
    return float(v)


def _model(robot: Robot, entry: dict, where: str) -> ErrorModel:
    if not isinstance(entry, dict) or "kind" not in entry:
        raise ErrorConfigError(f"{where}: each [[errors]] entry needs a 'kind' (one of {KINDS})")
    kind = entry["kind"]
    if kind not in KINDS:
        raise ErrorConfigError(f"{where}.kind: unknown kind {kind!r}; use one of {KINDS}")
    ch = _select(robot, entry.get("channels", "all"), where)
    allowed = {"kind", "channels"}
    for p in _PARAMS[kind]:
        allowed |= {p, p + "_m", p + "_deg", p + "_m_per_s", p + "_deg_per_s"}
    unknown = sorted(set(entry) - allowed)
    if unknown:
        raise ErrorConfigError(f"{where}: unknown key(s) {unknown} for kind {kind!r}")
    P: dict = {}
    if kind == "gaussian":
        P["std"] = _per_channel(robot, entry, "std", ch, where, default=robot.channel_std) * _scalar(entry, "scale", where, 1.0)
    elif kind == "uniform":
        P["bound"] = _per_channel(robot, entry, "bound", ch, where)
    elif kind == "quantization":
        is_angle = robot.angle_channels[ch]
        if "motor_step_deg" in entry and not is_angle.any():
            r = _scalar(entry, "drum_radius_m", where, positive=True)
            g = _scalar(entry, "gear_ratio", where, 1.0, positive=True)
            P["step"] = np.full(ch.size, r * np.deg2rad(_scalar(entry, "motor_step_deg", where, positive=True)) / g)
        else:
            P["step"] = _per_channel(robot, entry, "step", ch, where)
        if np.any(P["step"] <= 0):
            raise ErrorConfigError(f"{where}: quantization steps must be > 0")
    elif kind == "offset":
        P["value"] = _per_channel(robot, entry, "value", ch, where, required=False)
        P["random_std"] = _per_channel(robot, entry, "random_std", ch, where, required=False)
        drift = np.zeros(ch.size)
        is_angle = robot.angle_channels[ch]
        for key, mask, conv in (("drift_m_per_s", ~is_angle, 1.0), ("drift_deg_per_s", is_angle, np.pi / 180)):
            if key in entry:
                drift[mask] = float(entry[key]) * conv
        P["drift"] = drift
    elif kind == "scale":
        n = robot.n_cables
        if np.any(ch >= n):
            raise ErrorConfigError(f"{where}: scale applies to length channels only (channels = \"lengths\")")
        for key in ("ratio_error", "ratio_random_std"):
            v = entry.get(key, 0.0)
            vals = np.asarray(v if isinstance(v, list) else [v] * ch.size, dtype=float)
            if vals.shape != (ch.size,) or not np.all(np.isfinite(vals)) or isinstance(v, bool):
                raise ErrorConfigError(f"{where}.{key}: expected a finite number or one per selected channel "
                                       f"({ch.size}), got {v!r}")
            if key == "ratio_random_std" and np.any(vals < 0):
                raise ErrorConfigError(f"{where}.{key}: must be >= 0, got {v!r}")
            P[key] = vals
    elif kind == "stiction":
        n = robot.n_cables
        if np.any((ch < n) | (ch >= 2 * n)):
            raise ErrorConfigError(f"{where}: stiction applies to swivel channels only (channels = \"swivels\")")
        P["tension_threshold_n"] = _scalar(entry, "tension_threshold_n", where, positive=True)
        P["breakaway"] = np.deg2rad(_scalar(entry, "breakaway_deg", where, np.inf))
    elif kind == "spikes":
        P["rate_hz"] = _scalar(entry, "rate_hz", where, positive=True)
        P["magnitude"] = _per_channel(robot, entry, "magnitude", ch, where)
    elif kind == "dropouts":
        P["rate_hz"] = _scalar(entry, "rate_hz", where, positive=True)
        P["mean_duration_s"] = _scalar(entry, "mean_duration_s", where, positive=True)
    if kind in ("gaussian", "uniform") and np.any(P.get("std", P.get("bound")) < 0):
        raise ErrorConfigError(f"{where}: standard deviations and bounds must be >= 0")
    return ErrorModel(kind, ch, P, where)


def errors_from_dict(robot: Robot, doc: dict, source: str = "<memory>") -> ErrorConfig:
    entries = doc.get("errors", [])
    if not isinstance(entries, list):
        raise ErrorConfigError(f"{source}: 'errors' must be an array of tables ([[errors]])")
    models = tuple(_model(robot, e, f"{source}: errors[{k}]") for k, e in enumerate(entries))
    return ErrorConfig(models, source, doc)


def load_errors(robot: Robot, path) -> ErrorConfig:
    """Load an error configuration (TOML) for ``robot``; a bare name picks a shipped one."""
    p = Path(path)
    if not p.exists() and p.suffix == "" and "/" not in str(path):
        p = shipped_errors(str(path))
    doc = read_toml(p, f"error configuration {p}", ErrorConfigError)
    return errors_from_dict(robot, doc, str(p))


def _sample_dt(t: np.ndarray) -> np.ndarray:
    dt = np.diff(t, prepend=t[0] - (t[1] - t[0] if t.size > 1 else 1.0))
    return dt


def _stiction(x: np.ndarray, low: np.ndarray, band: float) -> np.ndarray:
    """Play operator: y follows x within +-band while ``low``; y = x otherwise."""
    y = x.copy()
    idx = np.flatnonzero(low)
    if idx.size == 0:
        return y
    starts = idx[np.r_[True, np.diff(idx) > 1]]
    ends = idx[np.r_[np.diff(idx) > 1, True]]
    for s, e in zip(starts, ends):
        prev = x[s - 1] if s > 0 else x[s]
        if np.isinf(band):
            y[s : e + 1] = prev
            continue
        xs = x[s : e + 1].tolist()
        out = []
        for v in xs:
            prev = min(max(prev, v - band), v + band)
            out.append(prev)
        y[s : e + 1] = out
    return y


def apply_errors(robot: Robot, config: ErrorConfig | None, t, clean, tensions_n=None, seed: int = 0,
                 truth: dict | None = None) -> np.ndarray:
    """Readings = clean model values (N, m) with the configured errors, in order. Seeded:
    each model draws from its own stream of ``numpy.random.SeedSequence(seed)``.

    ``truth``: a dict that receives the realized constant errors (the simulated truth a
    calibration is scored against): ``offset`` (m,) the sum of every ``offset`` model's value
    and random zero per channel (m, rad; channel order), ``drift_per_s`` (m,), ``scale`` (m,)
    the winch scale errors e (reading = (1 + e) reading)."""
    Z = np.array(clean, dtype=float)
    if truth is not None:
        truth["offset"] = np.zeros(robot.n_channels)
        truth["drift_per_s"] = np.zeros(robot.n_channels)
        truth["scale"] = np.zeros(robot.n_channels)
    if config is None or not config.models:
        return Z
    t = np.asarray(t, dtype=float)
    N = t.size
    streams = np.random.SeedSequence(seed).spawn(len(config.models))
    dt = _sample_dt(t)
    for model, ss in zip(config.models, streams):
        rng = np.random.default_rng(ss)
        ch, P = model.channels, model.params
        k = model.kind
        if k == "gaussian":
            Z[:, ch] += rng.standard_normal((N, ch.size)) * P["std"]
        elif k == "uniform":
            Z[:, ch] += rng.uniform(-1.0, 1.0, (N, ch.size)) * P["bound"]
        elif k == "quantization":
            Z[:, ch] = np.round(Z[:, ch] / P["step"]) * P["step"]
        elif k == "offset":
            const = P["value"] + rng.standard_normal(ch.size) * P["random_std"]
            Z[:, ch] += const + (t - t[0])[:, None] * P["drift"]
            if truth is not None:
                truth["offset"][ch] += const
                truth["drift_per_s"][ch] += P["drift"]
        elif k == "scale":
            e = P["ratio_error"] + rng.standard_normal(ch.size) * P["ratio_random_std"]
            Z[:, ch] *= 1.0 + e
            if truth is not None:
                truth["scale"][ch] += e
        elif k == "stiction":
            if tensions_n is None:
                raise ValueError(f"{model.where}: stiction needs the cable tensions")
            tau = np.asarray(tensions_n, dtype=float)
            for c in ch:
                i = c - robot.n_cables
                Z[:, c] = _stiction(Z[:, c], tau[:, i] < P["tension_threshold_n"], P["breakaway"])
        elif k == "spikes":
            hit = rng.random((N, ch.size)) < (P["rate_hz"] * dt)[:, None]
            sign = rng.choice([-1.0, 1.0], size=(N, ch.size))
            Z[:, ch] += hit * sign * P["magnitude"]
        elif k == "dropouts":
            for c in ch:
                starts = np.flatnonzero(rng.random(N) < P["rate_hz"] * dt)
                mean_len = max(P["mean_duration_s"] / np.median(dt), 1.0)
                lengths = rng.geometric(min(1.0, 1.0 / mean_len), size=starts.size)
                for s, L in zip(starts, lengths):
                    Z[s : s + L, c] = np.nan
    A = Z[:, robot.angle_channels]
    out_of_range = (A > np.pi) | (A <= -np.pi)
    if out_of_range.any():
        Z[:, robot.angle_channels] = np.where(out_of_range, wrap_angle(A), A)
    return Z
