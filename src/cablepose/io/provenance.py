"""Provenance of estimate tables: what produced them.

Recorded in the Parquet schema metadata (key ``cablepose``) or in ``<table>.meta.json`` beside
a CSV, the same place simulated logs keep theirs: the package version, the command line, the
time, the input log (path, SHA-256), the robot file (path, name, SHA-256), the sensors, the
mode, the termination, the motion prior, the calibration, the log's units or log format, the
full effective configuration (``--config`` merged with the flags) and the status counts.
``cablepose info FILE`` prints it.
"""

from __future__ import annotations

import datetime as _dt
import json
import platform
import sys
from pathlib import Path

from cablepose import __version__
from cablepose.errors import LogFormatError
from cablepose.files import file_sha256

__all__ = ["file_sha256", "estimate_provenance", "read_provenance", "parse_provenance", "meta_path"]


def _jsonable(v):
    if isinstance(v, (str, int, float, bool)) or v is None:
        return v
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if hasattr(v, "tolist"):
        return v.tolist()
    return str(v)


def _format_record(name):
    if not name:
        return None
    from cablepose.io.formats import load_log_format

    src = Path(load_log_format(name).source).resolve()
    return {"path": str(src), "given_as": str(name), "sha256": file_sha256(src)}


def estimate_provenance(robot, log_path, config: dict, frame, argv=None, note: str = "",
                        elapsed_s: float | None = None, config_file: str | None = None, calibration=None) -> dict:
    """The provenance record of an estimate table made from ``log_path`` with the run
    configuration ``config`` (flat option names -> values: :meth:`cablepose.config.Config.options`,
    which reads it back). ``config_file``: the ``--config`` TOML the values came from."""
    robot_path = Path(robot.source) if robot.source and robot.source != "<memory>" else None
    term = {k: config.get(k) for k in ("itc", "k_sigma", "residual_norm_tol", "max_iterations", "step_tol",
                                       "grad_tol", "max_condition", "min_iterations") if k in config}
    prior = ({k: v for k, v in config.items() if k.startswith("prior_") or k in ("lag", "no_marginals", "motion_loss")}
             if config.get("mode") in ("window", "smooth") else None)
    counts = {str(k): int(v) for k, v in frame["status"].value_counts().items()} if "status" in frame else {}
    flagged = int((frame["flags"].astype(str) != "").sum()) if "flags" in frame else 0
    solved = int(frame["solved"].sum()) if "solved" in frame else None
    cal_info = None
    if calibration is not None:
        cal_info = {"names": list(calibration.names), "value": calibration.value, "std": calibration.std,
                    "unobservable": list(getattr(calibration, "unobservable", []) or [])}
        info = getattr(calibration, "info", None) or {}
        if "self_calibration_run" in info:  # the self-calibration: how it ran and what it applied
            cal_info["self_calibration"] = {"run": info["self_calibration_run"],
                                            "applied_groups": list(info.get("applied_groups") or []),
                                            "not_applied": dict(info.get("not_applied") or {})}
    return _jsonable({
        "kind": "estimate",
        "cablepose_version": __version__,
        "created_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "command": ["cablepose", "estimate", *argv] if argv is not None else None,
        "python": f"{platform.python_implementation()} {sys.version.split()[0]}",
        "log": {"path": str(Path(log_path).resolve()), "sha256": file_sha256(log_path)},
        "robot": {"path": str(robot_path.resolve()) if robot_path else None, "name": robot.name,
                  "sha256": file_sha256(robot_path) if robot_path else None},
        "sensors": config.get("sensors"),
        "mode": config.get("mode"),
        "termination": term,
        "prior": prior,
        "calibration": config.get("calibration"),
        "calibration_applied": cal_info,
        "units": config.get("units"),
        "log_format": _format_record(config.get("log_format")),
        "config_file": ({"path": str(config_file), "sha256": file_sha256(config_file)}
                        if config_file else None),
        "config": config,
        "rows": int(len(frame)),
        "status_counts": counts,
        "flagged_rows": flagged,
        "solved_rows": solved,
        "solver_note": note,
        "solve_seconds": elapsed_s,
    })


def parse_provenance(text, where) -> dict:
    """A provenance record from its JSON text (str or bytes); ``where`` names the file. Invalid
    JSON, a value that is not an object, or nesting too deep to read is a
    :class:`~cablepose.errors.LogFormatError` naming the file."""
    try:
        doc = json.loads(text)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise LogFormatError(f"{where}: metadata is not valid JSON: {' '.join(str(exc).split())}") from None
    except RecursionError:
        raise LogFormatError(f"{where}: metadata JSON is nested too deeply to read") from None
    if not isinstance(doc, dict):
        raise LogFormatError(f"{where}: metadata must be a JSON object, got a JSON {type(doc).__name__}")
    return doc


def read_provenance(path) -> dict:
    """The metadata recorded in a table (Parquet schema metadata or the CSV's sidecar), {} if none."""
    p = Path(path)
    if not p.exists():
        raise LogFormatError(f"{p}: no such file")
    if p.is_dir():
        raise LogFormatError(f"{p}: is a folder, expected a table (.csv or .parquet)")
    if p.suffix.lower() == ".parquet":
        import pyarrow.parquet as pq  # optional heavy dependency, only for Parquet tables

        try:
            md = pq.read_schema(p).metadata or {}
        except Exception as exc:  # noqa: BLE001 - pyarrow raises many types for a bad file
            raise LogFormatError(f"{p}: cannot read Parquet file: {' '.join(str(exc).split())}") from None
        return parse_provenance(md[b"cablepose"], f"{p} (Parquet metadata 'cablepose')") if b"cablepose" in md else {}
    if p.suffix.lower() == ".csv":
        mp = meta_path(p)
        if not mp.exists():
            return {}
        try:
            text = mp.read_bytes()
        except OSError as exc:
            raise LogFormatError(f"{mp}: cannot read: {exc.strerror or exc}") from None
        return parse_provenance(text, mp)
    raise LogFormatError(f"{p}: unknown file type {p.suffix!r}; use .csv or .parquet")


def meta_path(path) -> Path:
    """The provenance sidecar of a CSV table: ``<name>.meta.json`` beside it."""
    p = Path(path)
    return p.with_name(p.name + ".meta.json")
