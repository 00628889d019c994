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
``[swivel_delay]`` (s) and ``[length_scale]`` (1; measured = (1 + value) model + offset).
"""

from __future__ import annotations

from cablepose.errors import CalibrationFileError  # noqa: F401 - re-exported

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
from cablepose.models.robot import Robot

__all__ = ["write_calibration", "read_calibration", "CalibrationFileError", "file_sha256", "FILE_TABLES"]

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


def file_sha256(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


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


def write_calibration(path, calibration: Calibration, robot: Robot, provenance: dict | None = None) -> Path:
    """Write ``calibration`` atomically (temporary file in the same folder, then rename)."""
    path = Path(path)
    if path.suffix.lower() != ".toml":
        raise ValueError(f"{path}: a calibration file must end in .toml")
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
    for key in ("log_file", "log_sha256", "sensors", "groups", "samples_used", "samples_total", "iterations",
                "rounds", "stop_reason", "loss", "rate_halfwidth_s", "source", "prior_from"):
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
    if lim:
        lines.append("[calibration.observability_limit]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in lim.items()]
    sl = group_slices(robot.n_cables)
    for g, (table, unit, conv) in FILE_TABLES.items():
        s = sl[g]
        lines += ["", f"[{table}]", f"unit = {_toml_value(unit)}",
                  f"value = {_toml_value(calibration.value[s] * conv)}",
                  f"std = {_toml_value(calibration.std[s] * conv)}",
                  f"prior = {_toml_value(calibration.prior_value[s] * conv)}",
                  f"prior_std = {_toml_value(calibration.prior_std[s] * conv)}",
                  f"estimated = {_toml_value([bool(x) for x in calibration.estimated[s]])}"]
    text = "\n".join(lines) + "\n"
    tomllib.loads(text)  # never write a file this module cannot read back
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise ValueError(f"{path}: folder {parent} does not exist")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=parent)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def read_calibration(path, robot: Robot) -> Calibration:
    """Read a calibration file for ``robot`` (SI inside); errors name the file, table and key."""
    path = Path(path)
    try:
        doc = tomllib.loads(path.read_text())
    except OSError as exc:
        raise CalibrationFileError(f"{path}: cannot read calibration file ({exc.strerror})") from None
    except tomllib.TOMLDecodeError as exc:
        raise CalibrationFileError(f"{path}: not valid TOML: {exc}") from None
    head = doc.get("calibration")
    if not isinstance(head, dict) or head.get("format") != FORMAT:
        raise CalibrationFileError(f"{path}: not a cablepose calibration file (missing [calibration] format = "
                                   f"{FORMAT!r})")
    n = robot.n_cables
    if head.get("n_cables", n) != n:
        raise CalibrationFileError(f"{path}: calibration.n_cables = {head.get('n_cables')}, the robot has {n} cables")
    P = 3 * n + 5
    out = {k: np.zeros(P) for k in ("value", "std", "prior", "prior_std")}
    est = np.zeros(P, dtype=bool)
    sl = group_slices(n)
    for g, (table, unit, conv) in FILE_TABLES.items():
        s = sl[g]
        size = s.stop - s.start
        tab = doc.get(table)
        if tab is None:
            raise CalibrationFileError(f"{path}: missing table [{table}]")
        if tab.get("unit") != unit:
            raise CalibrationFileError(f"{path}: [{table}].unit: expected {unit!r}, got {tab.get('unit')!r}")
        for key in ("value", "std", "prior", "prior_std"):
            v = tab.get(key)
            try:
                arr = np.asarray(v, dtype=float)
            except (TypeError, ValueError):
                arr = np.empty(0)
            if arr.shape != (size,) or not np.all(np.isfinite(arr)):
                raise CalibrationFileError(f"{path}: [{table}].{key}: expected {size} finite numbers, got {v!r}")
            if key in ("std", "prior_std") and not np.all(arr > 0):
                raise CalibrationFileError(f"{path}: [{table}].{key}: standard deviations must be > 0, got {v!r}")
            out[key][s] = arr / conv
        e = tab.get("estimated")
        if not isinstance(e, list) or len(e) != size or not all(isinstance(x, bool) for x in e):
            raise CalibrationFileError(f"{path}: [{table}].estimated: expected {size} true/false values, got {e!r}")
        est[s] = e
    info = {k: v for k, v in head.items() if k != "observability_limit"}
    info["source"] = str(path)
    info.setdefault("groups", [])
    return Calibration(n, out["value"], out["std"], est, out["prior"], out["prior_std"], info)
