"""Calibration files (TOML): parameters with their std, prior, observability and provenance.

Layout (angles in degrees at this edge, as in robot files)::

    [calibration]
    format = "cablepose-calibration"
    version = 1
    robot_name = "..."; robot_file = "..."; robot_sha256 = "..."
    log_file = "..."; log_sha256 = "..."; sensors = "sli"; groups = ["lengths", ...]
    samples_used = 1234; samples_total = 1250; stop_reason = "..."; iterations = 9
    unobservable = ["imu_delay_s", ...]     # kept at their prior, not estimated

    [length_offset]            # one entry per cable; measured = model + value
    unit = "m"
    value = [...]; std = [...]; prior = [...]; prior_std = [...]; estimated = [true, ...]

and the same for ``[swivel_offset]`` (deg), ``[imu_mounting]`` (deg, rotation vector of
R_imu in the platform frame: the AHRS reports rpy(world_R_platform R_imu)), ``[imu_delay]`` (s),
``[swivel_delay]`` (s) and ``[length_scale]`` (1; measured = (1 + value) model + offset), and,
when the ``tensions`` group was asked, ``[tension_offset]`` (N, one per cable; load-cell reading =
tension + value; issue 21), which ``estimate --calibration`` uses as the robot file's
``[tensions] offsets_n`` when ``estimated``, and ``[tension_delay]`` (s, one value: the tension
stream's total delay, reading(t) = filtered tension(t - value)), used as ``[tensions] delay_s``.
"""

from __future__ import annotations

from cablepose.errors import CalibrationFileError, OutputPathError
from cablepose.files import read_toml

import datetime as _dt
import hashlib
import json
import math
import os
import tempfile
import tomllib
from pathlib import Path

import numpy as np

from cablepose import __version__
from cablepose.calibration.params import Calibration, group_slices
from cablepose.io.units import channel_ranges
from cablepose.models.robot import Robot

__all__ = ["write_calibration", "read_calibration", "CalibrationFileError", "FILE_TABLES", "HEAD_KEYS",
           "TABLE_KEYS"]

FORMAT = "cablepose-calibration"
#: group -> (table name, unit, factor from SI to the file's unit)
FILE_TABLES = {
    "lengths": ("length_offset", "m", 1.0),
    "swivels": ("swivel_offset", "deg", 180.0 / math.pi),
    "imu": ("imu_mounting", "deg", 180.0 / math.pi),
    "imu_delay": ("imu_delay", "s", 1.0),
    "swivel_delay": ("swivel_delay", "s", 1.0),
    "scale": ("length_scale", "1", 1.0),
}


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        f = float(v)
        if not math.isfinite(f):
            raise ValueError(f"calibration file: cannot write non-finite number {f}")
        return repr(f)
    if isinstance(v, str):
        return json.dumps(v)  # a JSON string is a valid TOML basic string
    if isinstance(v, (list, tuple, np.ndarray)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"calibration file: cannot write {type(v).__name__}")


def _startup_lines(info: dict) -> list[str]:
    """``[calibration.startup]`` (a start-up solve's dwells, starts, not-estimated groups),
    ``[calibration.start_sensitivity]`` and ``[calibration.dropped]`` (rows left out, by reason)."""
    su = info.get("startup")
    if not su:
        return []
    lines = ["[calibration.startup]"]
    for k, v in su.items():
        if v is None or isinstance(v, dict):
            continue
        lines.append(f"{k} = {_toml_value(v)}")
    for k, v in (su.get("error_scale") or {}).items():
        lines.append(f"error_scale_{k} = {_toml_value(float(v))}")
    for k, v in (su.get("not_estimated") or {}).items():
        lines.append(f"not_estimated_{k} = {_toml_value(str(v))}")
    if info.get("start_sensitivity"):
        lines.append("[calibration.start_sensitivity]")
        lines += [f"{k} = {_toml_value(float(v))}" for k, v in info["start_sensitivity"].items()]
    if su.get("dropped"):
        lines.append("[calibration.dropped]")
        lines += [f"{_toml_value(str(k))} = {_toml_value(str(v))}" for k, v in su["dropped"].items()]
    return lines


def write_calibration(path, calibration: Calibration, robot: Robot, provenance: dict | None = None) -> Path:
    """Write ``calibration`` atomically (temporary file in the same folder, then rename)."""
    path = Path(path)
    if path.suffix.lower() != ".toml":
        raise OutputPathError(f"{path}: a calibration file must end in .toml")
    info = dict(calibration.info)
    info.update(provenance or {})
    robot_text = Path(robot.source).read_bytes() if Path(robot.source).is_file() else b""
    head = {
        "format": FORMAT,
        "version": 1,
        "created_utc": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "cablepose_version": __version__,
        "robot_name": robot.name,
        "robot_file": str(robot.source),
        "robot_sha256": hashlib.sha256(robot_text).hexdigest(),
        "n_cables": robot.n_cables,
    }
    for key in ("log_file", "log_sha256", "sensors", "groups", "samples_used", "samples_total",
                "samples_calibration", "iterations", "rounds", "stop_reason", "converged", "loss", "rate_halfwidth_s",
                "source", "prior_from", "block_s", "applied_groups", "held_at_prior_groups"):
        if key in info and info[key] is not None:
            head[key] = info[key]
    head["unobservable"] = list(calibration.unobservable)
    lim = info.get("observability_limit")
    if lim:
        head["observability_rule"] = (
            "estimated only where std <= min(ratio * prior_std, limit of the group); otherwise unobservable and "
            "kept at the prior value with the prior std")
    lines = ["# cablepose calibration file: measured = model + offset (see cablepose.calibration)", "[calibration]"]
    lines += [f"{k} = {_toml_value(v)}" for k, v in head.items()]
    gains = {k: float(v) for k, v in (info.get("heldout_gain") or {}).items() if np.isfinite(v)}
    if info.get("heldout_gain") is not None:
        lines.append("heldout_rule = " + _toml_value(
            "a group is applied only where it lowers the whitened cost of the held-out time blocks (interleaved "
            "folds) in both folds, by more than its parameter count and by 1e-3 per held-out reading; "
            "heldout_gain: that gain (positive = better), scaled to the whole log"))
    if lim:
        lines.append("[calibration.observability_limit]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in lim.items()]
    if info.get("heldout_gain") is not None:
        lines.append("[calibration.heldout_gain]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in gains.items()]
    if info.get("not_applied"):
        lines.append("[calibration.not_applied]")
        lines += [f"{k} = {_toml_value(str(v))}" for k, v in info["not_applied"].items()]
    lines += _startup_lines(info)
    sl = group_slices(robot.n_cables)
    for g, (table, unit, conv) in FILE_TABLES.items():
        s = sl[g]
        lines += ["", f"[{table}]", f"unit = {_toml_value(unit)}",
                  f"value = {_toml_value(calibration.value[s] * conv)}",
                  f"std = {_toml_value(calibration.std[s] * conv)}",
                  f"prior = {_toml_value(calibration.prior_value[s] * conv)}",
                  f"prior_std = {_toml_value(calibration.prior_std[s] * conv)}",
                  f"estimated = {_toml_value([bool(x) for x in calibration.estimated[s]])}"]
    to = info.get("tension_offsets")
    if to:
        lines += ["", f"[{TENSION_TABLE}]", 'unit = "N"'] + [
            f"{k} = {_toml_value([float(v) for v in to[k]])}" for k in ("value", "std", "prior", "prior_std")]
        lines.append(f"estimated = {_toml_value([bool(v) for v in to['estimated']])}")
    td = info.get("tension_delay")
    if td:
        lines += ["", f"[{TENSION_DELAY_TABLE}]", 'unit = "s"'] + [
            f"{k} = {_toml_value([float(v) for v in td[k]])}" for k in ("value", "std", "prior", "prior_std")]
        lines.append(f"estimated = {_toml_value([bool(v) for v in td['estimated']])}")
    text = "\n".join(lines) + "\n"
    tomllib.loads(text)  # never write a file this module cannot read back
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise OutputPathError(f"{path}: folder {parent} does not exist")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=parent)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


#: the optional table of the ``tensions`` group (load-cell offsets, N)
TENSION_TABLE = "tension_offset"
#: largest load-cell offset magnitude (N) a file may hold
TENSION_OFFSET_LIMIT_N = 1000.0
#: the optional table of the ``tensions`` group's delay (s; the tension stream's total delay:
#: reading(t) = filtered tension(t - value)), and the largest magnitude a file may hold
TENSION_DELAY_TABLE = "tension_delay"
TENSION_DELAY_LIMIT_S = 1.0

#: Keys of the ``[calibration]`` head table (everything else is refused with a "did you mean")
HEAD_KEYS = ("format", "version", "created_utc", "cablepose_version", "robot_name", "robot_file", "robot_sha256",
             "n_cables", "log_file", "log_sha256", "sensors", "groups", "samples_used", "samples_total",
             "samples_calibration", "iterations", "rounds", "stop_reason", "converged", "loss", "rate_halfwidth_s",
             "source", "prior_from", "unobservable", "observability_rule", "observability_limit", "block_s",
             "applied_groups", "heldout_gain", "heldout_rule", "not_applied", "held_at_prior_groups",
             "startup", "start_sensitivity", "dropped")
#: Keys of every parameter table
TABLE_KEYS = ("unit", "value", "std", "prior", "prior_std", "estimated")
#: Largest magnitude (SI) of a value of each group that a file may hold (a latency of a second
#: or an offset beyond the sensor's range is a corrupted or hand-edited file, not a calibration);
#: lengths: the length channels' range, from the robot geometry
_LIMITS = {"swivels": math.pi, "imu": math.pi, "imu_delay": 1.0, "swivel_delay": 1.0, "scale": 0.5}


def _did_you_mean(key: str, allowed) -> str:
    import difflib

    close = difflib.get_close_matches(key, list(allowed), n=1, cutoff=0.6)
    return f"; did you mean {close[0]!r}?" if close else f"; known keys: {', '.join(allowed)}"


def _unknown(path, where: str, keys, allowed) -> None:
    for k in keys:
        if k not in allowed:
            raise CalibrationFileError(f"{path}: {where}: unknown key {k!r}{_did_you_mean(k, allowed)}")


def read_calibration(path, robot: Robot) -> Calibration:
    """Read a calibration file for ``robot`` (SI inside); errors name the file, table and key.

    Validated like a robot file: every table must be a table, every key known (else a
    "did you mean"), every value finite and within range (a latency beyond 1 s, a length offset
    beyond the length channels' range, an angle beyond 180 deg or a winch scale error beyond
    50 % is refused with the field named), standard deviations positive and within the same
    range. Raises :class:`CalibrationFileError`.
    """
    path = Path(path)
    doc = read_toml(path, f"calibration file {path}", CalibrationFileError)
    head = doc.get("calibration")
    if not isinstance(head, dict) or head.get("format") != FORMAT:
        raise CalibrationFileError(f"{path}: not a cablepose calibration file (missing [calibration] format = "
                                   f"{FORMAT!r})")
    tables = ("calibration",) + tuple(tab for tab, _, _ in FILE_TABLES.values()) + (TENSION_TABLE, TENSION_DELAY_TABLE)
    _unknown(path, "top level", doc.keys(), tables)
    _unknown(path, "[calibration]", head.keys(), HEAD_KEYS)
    for key in ("observability_limit", "heldout_gain", "not_applied"):
        if key in head and not isinstance(head[key], dict):
            raise CalibrationFileError(f"{path}: [calibration].{key}: expected a table, got {head[key]!r}")
    n = robot.n_cables
    n_file = head.get("n_cables", n)
    if not isinstance(n_file, int) or isinstance(n_file, bool) or n_file != n:
        raise CalibrationFileError(f"{path}: calibration.n_cables = {head.get('n_cables')!r}, the robot has {n} cables")
    P = 3 * n + 5
    out = {k: np.zeros(P) for k in ("value", "std", "prior", "prior_std")}
    est = np.zeros(P, dtype=bool)
    sl = group_slices(n)
    limits = dict(_LIMITS)
    limits["lengths"] = float(channel_ranges(robot)["l1"][1])
    for g, (table, unit, conv) in FILE_TABLES.items():
        s = sl[g]
        size = s.stop - s.start
        tab = doc.get(table)
        if tab is None:
            raise CalibrationFileError(f"{path}: missing table [{table}]")
        if not isinstance(tab, dict):
            raise CalibrationFileError(f"{path}: [{table}]: expected a table, got {tab!r}")
        _unknown(path, f"[{table}]", tab.keys(), TABLE_KEYS)
        if tab.get("unit") != unit:
            raise CalibrationFileError(f"{path}: [{table}].unit: expected {unit!r}, got {tab.get('unit')!r}")
        for key in ("value", "std", "prior", "prior_std"):
            v = tab.get(key)
            if not isinstance(v, list) or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v):
                raise CalibrationFileError(f"{path}: [{table}].{key}: expected a list of {size} numbers, got {v!r}")
            arr = np.asarray(v, dtype=float)
            if arr.shape != (size,) or not np.all(np.isfinite(arr)):
                raise CalibrationFileError(f"{path}: [{table}].{key}: expected {size} finite numbers, got {v!r}")
            if key in ("std", "prior_std") and not np.all(arr > 0):
                raise CalibrationFileError(f"{path}: [{table}].{key}: standard deviations must be > 0, got {v!r}")
            lim = limits[g] * conv
            if np.any(np.abs(arr) > lim):
                bad = float(arr[np.argmax(np.abs(arr))])
                raise CalibrationFileError(f"{path}: [{table}].{key}: {bad:g} {unit} is out of range (at most "
                                           f"{lim:g} {unit} in magnitude)")
            out[key][s] = arr / conv
        e = tab.get("estimated")
        if not isinstance(e, list) or len(e) != size or not all(isinstance(x, bool) for x in e):
            raise CalibrationFileError(f"{path}: [{table}].estimated: expected {size} true/false values, got {e!r}")
        est[s] = e
    info = {k: v for k, v in head.items() if k != "observability_limit"}
    if TENSION_TABLE in doc:
        info["tension_offsets"] = _read_tension_table(path, doc[TENSION_TABLE], n)
    if TENSION_DELAY_TABLE in doc:
        info["tension_delay"] = _read_tension_table(path, doc[TENSION_DELAY_TABLE], 1, TENSION_DELAY_TABLE, "s",
                                                    TENSION_DELAY_LIMIT_S)
    info["source"] = str(path)
    info.setdefault("groups", [])
    if not isinstance(info["groups"], list):
        raise CalibrationFileError(f"{path}: [calibration].groups: expected a list of group names, "
                                   f"got {info['groups']!r}")
    return Calibration(n, out["value"], out["std"], est, out["prior"], out["prior_std"], info)


def _read_tension_table(path, tab, n: int, table: str = TENSION_TABLE, unit: str = "N",
                        limit: float = TENSION_OFFSET_LIMIT_N) -> dict:
    """``[tension_offset]`` (N, one per cable) or ``[tension_delay]`` (s, one value): validated like
    the other tables; as the info's ``tension_offsets`` / ``tension_delay``."""
    where = f"[{table}]"
    if not isinstance(tab, dict):
        raise CalibrationFileError(f"{path}: {where}: expected a table, got {tab!r}")
    _unknown(path, where, tab.keys(), TABLE_KEYS)
    if tab.get("unit") != unit:
        raise CalibrationFileError(f"{path}: {where}.unit: expected {unit!r}, got {tab.get('unit')!r}")
    out: dict = {}
    for key in ("value", "std", "prior", "prior_std"):
        v = tab.get(key)
        if not isinstance(v, list) or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v):
            raise CalibrationFileError(f"{path}: {where}.{key}: expected a list of {n} numbers, got {v!r}")
        arr = np.asarray(v, dtype=float)
        if arr.shape != (n,) or not np.all(np.isfinite(arr)):
            raise CalibrationFileError(f"{path}: {where}.{key}: expected {n} finite numbers, got {v!r}")
        if key in ("std", "prior_std") and not np.all(arr > 0):
            raise CalibrationFileError(f"{path}: {where}.{key}: standard deviations must be > 0, got {v!r}")
        if np.any(np.abs(arr) > limit):
            raise CalibrationFileError(f"{path}: {where}.{key}: {float(arr[np.argmax(np.abs(arr))]):g} {unit} is out "
                                       f"of range (at most {limit:g} {unit} in magnitude)")
        out[key] = arr.tolist()
    e = tab.get("estimated")
    if not isinstance(e, list) or len(e) != n or not all(isinstance(x, bool) for x in e):
        raise CalibrationFileError(f"{path}: {where}.estimated: expected {n} true/false values, got {e!r}")
    out["estimated"] = list(e)
    return out
