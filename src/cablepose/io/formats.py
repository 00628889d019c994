"""Log formats: a TOML file that maps a lab's own log layout onto cablepose's SI columns.

A log-format file names, for each of cablepose's channels, the lab's column, its unit and how
to turn a reading into the SI value::

    value_SI = home_value + sign * scale(unit) * (reading - home_reading)

``scale`` converts the unit to SI: m, dm, cm, mm, um; rad, deg, mrad; s, ms, us, ns; N, kN; or
``counts`` for an incremental encoder: a cable length changes by 2 pi r / (counts_per_rev x
transmission_ratio) per count (``drum_radius_m`` r, ``transmission_ratio`` = motor turns per
drum turn), a swivel angle by 2 pi / (counts_per_rev x transmission_ratio). ``home_value``
(SI) and ``home_reading`` (raw) give the zero of a relative encoder: the channel's value when
the reading was ``home_reading`` (e.g. the homing pose's length and the counter at homing).

Layout of the file (every table optional except what the log has)::

    name = "my lab"
    [time]      column = "Time", unit = "ms"
    [lengths]   columns = ["L1", "L2", "L3", "L4"]   # cable order; defaults for l1..ln:
                unit = "mm", sign = 1, home_value = 0.0, home_reading = 0.0
    [swivels]   columns = [...], unit = "deg"
    [attitude]  columns = ["Roll", "Pitch", "Yaw"], unit = "deg",
                mounting_rpy_deg = [0, 0, 0]   # the AHRS frame's orientation in the platform frame
    [tensions]  columns = [...], unit = "N"
    [truth]     columns = ["X", "Y", "Z", "Roll", "Pitch", "Yaw"], length_unit = "mm", angle_unit = "deg"
    [channels.l2]   # per-channel overrides of the group defaults
                column = "Enc2", unit = "counts", counts_per_rev = 4096, drum_radius_m = 0.05,
                transmission_ratio = 10, sign = -1, home_value = 1.25

The AHRS reports the rotation of its own frame, world_R_ahrs; with the mounting rotation
platform_R_ahrs the platform attitude is world_R_platform = world_R_ahrs platform_R_ahrs^T. With a
mounting rotation a row whose attitude is incomplete has no attitude (all three NaN): the
rotation mixes the angles.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from cablepose.errors import LogFormatError
from cablepose.files import read_toml
from cablepose.io.units import UNIT_FACTORS
from cablepose.models.robot import unknown_key_message

__all__ = ["LogFormat", "ChannelMap", "load_log_format", "log_format_from_dict", "shipped_log_format"]

_GROUPS = {"lengths": "length", "swivels": "angle", "attitude": "angle", "tensions": "force"}
_CHANNEL_KEYS = {"column", "unit", "sign", "home_value", "home_reading", "counts_per_rev", "drum_radius_m",
                 "transmission_ratio"}


@dataclass(frozen=True)
class ChannelMap:
    """How one of cablepose's columns is read from a lab's column."""

    name: str  # cablepose column (l1, sigma2, roll, gt_x, t, ...)
    column: str  # the lab's column
    scale: float  # SI per reading unit
    sign: float = 1.0
    home_value: float = 0.0  # SI
    home_reading: float = 0.0  # raw
    unit: str = ""

    def convert(self, raw: np.ndarray) -> np.ndarray:
        return self.home_value + self.sign * self.scale * (np.asarray(raw, dtype=float) - self.home_reading)


@dataclass(frozen=True)
class LogFormat:
    name: str
    channels: tuple[ChannelMap, ...]
    mounting_rpy_rad: np.ndarray | None = None  # platform_R_ahrs as roll, pitch, yaw
    source: str = "<memory>"
    explicit_units: frozenset = field(default_factory=frozenset)

    def apply(self, frame: pd.DataFrame, robot, source: str) -> pd.DataFrame:
        """The log in cablepose's columns and SI units (a new frame; ``frame`` is not modified)."""
        n = robot.n_cables
        out = {}
        for ch in self.channels:
            if ch.column not in frame.columns:
                raise LogFormatError(f"{source}: column {ch.column!r} (mapped to {ch.name!r} by {self.source}) "
                                     f"not in the log; its columns: {', '.join(map(str, frame.columns))}")
            m = re.match(r"^(l|sigma|tau)(\d+)$", ch.name)
            if m and not 1 <= int(m.group(2)) <= n:
                raise LogFormatError(f"{self.source}: channel {ch.name!r} does not exist for a {n}-cable robot")
            out[ch.name] = ch.convert(frame[ch.column].to_numpy())
        if "t" not in out:
            raise LogFormatError(f"{self.source}: no [time] column mapped")
        if self.mounting_rpy_rad is not None and all(c in out for c in ("roll", "pitch", "yaw")):
            from cablepose.models.rotations import rotation_from_rpy, rpy_from_rotation

            A = np.stack([out["roll"], out["pitch"], out["yaw"]], axis=1)
            ok = np.isfinite(A).all(axis=1)
            R_mount = rotation_from_rpy(self.mounting_rpy_rad.reshape(1, 3))[0]
            res = np.full_like(A, np.nan)
            if ok.any():
                R = rotation_from_rpy(A[ok]) @ R_mount.T
                res[ok] = rpy_from_rotation(R)
            out["roll"], out["pitch"], out["yaw"] = res[:, 0], res[:, 1], res[:, 2]
        return pd.DataFrame(out, index=frame.index)


def _scale(where: str, quantity: str, spec: dict) -> float:
    unit = spec.get("unit", {"length": "m", "angle": "rad", "time": "s", "force": "N"}[quantity])
    if unit == "counts":
        if quantity not in ("length", "angle"):
            raise LogFormatError(f"{where}: unit 'counts' is only for cable lengths and swivel angles")
        cpr = _positive(where, spec, "counts_per_rev")
        ratio = _positive(where, spec, "transmission_ratio", 1.0)
        if quantity == "length":
            r = _positive(where, spec, "drum_radius_m")
            return 2 * math.pi * r / (cpr * ratio)
        return 2 * math.pi / (cpr * ratio)
    units = UNIT_FACTORS[quantity]
    if unit not in units:
        extra = ", counts" if quantity in ("length", "angle") else ""
        raise LogFormatError(f"{where}: unknown unit {unit!r}; valid: {', '.join(units)}{extra}")
    return units[unit]


def _positive(where: str, spec: dict, key: str, default=None) -> float:
    if key not in spec:
        if default is None:
            raise LogFormatError(f"{where}: unit 'counts' needs {key}")
        return default
    v = spec[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
        raise LogFormatError(f"{where}: {key} must be a finite number > 0, got {v!r}")
    return float(v)


def _number(where: str, spec: dict, key: str, default: float) -> float:
    v = spec.get(key, default)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise LogFormatError(f"{where}: {key} must be a finite number, got {v!r}")
    return float(v)


def _channel(where: str, name: str, quantity: str, spec: dict) -> ChannelMap:
    valid = sorted(_CHANNEL_KEYS | {"columns", "mounting_rpy_deg", "length_unit", "angle_unit"})
    unknown = sorted(set(spec) - set(valid))
    if unknown:
        raise LogFormatError(f"{where}: {unknown_key_message(unknown[0], valid)}")
    col = spec.get("column")
    if not isinstance(col, str) or not col:
        raise LogFormatError(f"{where}: 'column' (the log's column name) is required")
    sign = _number(where, spec, "sign", 1.0)
    if sign not in (1.0, -1.0):
        raise LogFormatError(f"{where}: sign must be 1 or -1, got {sign:g}")
    return ChannelMap(name, col, _scale(where, quantity, spec), sign, _number(where, spec, "home_value", 0.0),
                      _number(where, spec, "home_reading", 0.0), str(spec.get("unit", "")))


def log_format_from_dict(doc: dict, source: str = "<memory>") -> LogFormat:
    """Build a :class:`LogFormat` from a parsed TOML document (see the module docstring)."""
    known = {"name", "time", "lengths", "swivels", "attitude", "tensions", "truth", "channels"}
    unknown = sorted(set(doc) - known)
    if unknown:
        raise LogFormatError(f"{source}: {unknown_key_message(unknown[0], sorted(known))}")
    chans: dict[str, ChannelMap] = {}
    explicit = set()
    overrides = doc.get("channels", {})
    if not isinstance(overrides, dict):
        raise LogFormatError(f"{source}: [channels] must be a table of [channels.<name>] tables")
    t = doc.get("time")
    if not isinstance(t, dict):
        raise LogFormatError(f"{source}: a [time] table with the time column is required")
    chans["t"] = _channel(f"{source}: [time]", "t", "time", t)
    explicit.add("time")
    groups = {"lengths": ("l", None), "swivels": ("sigma", None), "attitude": (None, ("roll", "pitch", "yaw")),
              "tensions": ("tau", None)}
    for group, (prefix, fixed) in groups.items():
        g = doc.get(group)
        if g is None:
            continue
        if not isinstance(g, dict):
            raise LogFormatError(f"{source}: [{group}] must be a table")
        cols = g.get("columns", [])
        if not isinstance(cols, list) or not all(isinstance(c, str) for c in cols):
            raise LogFormatError(f"{source}: [{group}] columns must be a list of column names")
        names = list(fixed) if fixed else [f"{prefix}{i + 1}" for i in range(len(cols))]
        if fixed and len(cols) not in (0, 3):
            raise LogFormatError(f"{source}: [attitude] columns must list roll, pitch, yaw (3 names)")
        defaults = {k: v for k, v in g.items() if k not in ("columns", "mounting_rpy_deg")}
        for name, col in zip(names, cols):
            chans[name] = _channel(f"{source}: [{group}] {name}", name, _GROUPS[group], {**defaults, "column": col})
        explicit.add({"lengths": "lengths", "swivels": "swivels", "attitude": "attitude", "tensions": "tensions"}[group])
    truth = doc.get("truth")
    if truth is not None:
        cols = truth.get("columns", [])
        if not isinstance(cols, list) or len(cols) != 6:
            raise LogFormatError(f"{source}: [truth] columns must list x, y, z, roll, pitch, yaw (6 names)")
        lu = {"unit": truth.get("length_unit", "m")}
        au = {"unit": truth.get("angle_unit", "rad")}
        for k, (name, col) in enumerate(zip(("gt_x", "gt_y", "gt_z", "gt_roll", "gt_pitch", "gt_yaw"), cols)):
            spec = {**(lu if k < 3 else au), "column": col}
            chans[name] = _channel(f"{source}: [truth] {name}", name, "length" if k < 3 else "angle", spec)
        explicit |= {"truth_lengths", "truth_angles"}
    for name, spec in overrides.items():
        if not isinstance(spec, dict):
            raise LogFormatError(f"{source}: [channels.{name}] must be a table")
        prefix = name.rstrip("0123456789")
        group = {"l": "lengths", "sigma": "swivels", "tau": "tensions"}.get(prefix, "")
        if name in ("roll", "pitch", "yaw"):
            group = "attitude"
        if not group:
            raise LogFormatError(f"{source}: [channels.{name}]: not a channel name (l1.., sigma1.., tau1.., roll, pitch, yaw)")
        base = {k: v for k, v in doc.get(group, {}).items() if k not in ("columns", "mounting_rpy_deg")}
        if name in chans:
            base["column"] = chans[name].column
        chans[name] = _channel(f"{source}: [channels.{name}]", name, _GROUPS[group], {**base, **spec})
    mount = None
    att = doc.get("attitude", {})
    if "mounting_rpy_deg" in att:
        m = att["mounting_rpy_deg"]
        if (not isinstance(m, list) or len(m) != 3
                or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in m)):
            raise LogFormatError(f"{source}: [attitude] mounting_rpy_deg must be 3 finite numbers (degrees)")
        if any(v != 0 for v in m):
            mount = np.deg2rad(np.asarray(m, dtype=float))
    seen: dict[str, str] = {}
    for ch in chans.values():
        if ch.column in seen and not ch.name.startswith("gt_") and not seen[ch.column].startswith("gt_"):
            raise LogFormatError(f"{source}: column {ch.column!r} mapped twice ({seen[ch.column]} and {ch.name})")
        seen.setdefault(ch.column, ch.name)
    return LogFormat(str(doc.get("name", Path(source).stem)), tuple(chans.values()), mount, source, frozenset(explicit))


def load_log_format(path) -> LogFormat:
    """Read a log-format TOML file (a path, or the name of a shipped one, e.g. ``irma_lab``)."""
    p = Path(path)
    if not p.exists() and not p.suffix:
        shipped = shipped_log_format(str(path))
        if shipped is not None:
            p = shipped
    if not p.is_file():
        raise LogFormatError(f"{path}: no such log-format file (shipped ones: {', '.join(_shipped_names())})")
    doc = read_toml(p, f"log format {p}", LogFormatError)
    return log_format_from_dict(doc, str(p))


def _shipped_dir() -> Path:
    from importlib.resources import files

    return Path(str(files("cablepose.data") / "log_formats"))


def _shipped_names() -> list[str]:
    d = _shipped_dir()
    return sorted(p.stem for p in d.glob("*.toml")) if d.is_dir() else []


def shipped_log_format(name: str) -> Path | None:
    """Path of a shipped log-format file by name (``irma_lab``), or None."""
    p = _shipped_dir() / f"{name}.toml"
    return p if p.is_file() else None
