"""Logs and estimate tables (the README's "Data files"): CSV with a header line, or Parquet; SI units.

A log has one row per sample: ``t`` (s, strictly increasing), ``l1..ln`` (m), ``sigma1..sigman``
(rad), ``roll``, ``pitch``, ``yaw`` (rad), optionally ``tau1..taun`` (N) and ground truth
``gt_x, gt_y, gt_z, gt_roll, gt_pitch, gt_yaw``. Absent columns = sensor not available; an
empty cell or NaN = that sample's measurement is missing. Errors name the file, the line
(CSV; the header is line 1) or row (Parquet) and the column.
"""

from __future__ import annotations

from cablepose.errors import LogFormatError  # noqa: F401 - re-exported

import csv
import json
import re
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import pandas as pd

from cablepose.io.provenance import parse_provenance
from cablepose.models.robot import Robot

__all__ = [
    "Log",
    "LogFormatError",
    "read_log",
    "write_log",
    "log_frame",
    "write_table",
    "read_table",
    "GT_COLUMNS",
    "POSE_COLUMNS",
    "require_sensors",
]

POSE_COLUMNS = ("x", "y", "z", "roll", "pitch", "yaw")
GT_COLUMNS = tuple(f"gt_{c}" for c in POSE_COLUMNS)
_INDEXED = re.compile(r"^(l|sigma|tau)(\d+)$")


@dataclass(frozen=True, eq=False)
class Log:
    """A sensor log in the robot's channel order."""

    t: np.ndarray  # (N,) s
    measurements: np.ndarray  # (N, m) channel order, NaN where missing or the column is absent
    present: np.ndarray  # (m,) bool: the column exists
    tensions_n: np.ndarray | None  # (N, n)
    ground_truth: np.ndarray | None  # (N, 6) x, y, z, roll, pitch, yaw
    source: str = "<memory>"
    metadata: dict = field(default_factory=dict)
    #: (N, m) cells outside their physical range (set to NaN in ``measurements``); see
    #: :mod:`cablepose.io.units`. None when not checked.
    out_of_range: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.t.shape[0])


def _where(source: str, is_csv: bool, row: int) -> str:
    return f"{source}: line {row + 2}" if is_csv else f"{source}: row {row + 1}"


def _read_frame(path: Path) -> tuple[pd.DataFrame, bool]:
    suffix = path.suffix.lower()
    if not path.exists():
        raise LogFormatError(f"{path}: no such file")
    if path.is_dir():
        raise LogFormatError(f"{path}: is a folder, expected a log file (.csv or .parquet)")
    if suffix == ".parquet":
        try:
            return pd.read_parquet(path), False
        except Exception as exc:  # pyarrow raises many types
            raise LogFormatError(f"{path}: cannot read Parquet file: {exc}") from None
    if suffix != ".csv":
        raise LogFormatError(f"{path}: unknown file type {suffix!r}; use .csv or .parquet")
    try:
        frame = pd.read_csv(path, dtype=str, keep_default_na=False, skip_blank_lines=False, comment=None)
    except pd.errors.EmptyDataError:
        raise LogFormatError(f"{path}: empty file (expected a header line)") from None
    except pd.errors.ParserError as exc:
        raise LogFormatError(f"{path}: malformed CSV: {exc}") from None
    with open(path, newline="") as fh:
        header = [h.strip() for h in next(csv.reader(fh))]
    dup = sorted({h for h in header if header.count(h) > 1})
    if dup:
        raise LogFormatError(f"{path}: line 1: duplicate column name(s) {dup}")
    return frame, True


def _numeric(frame: pd.DataFrame, source: str, is_csv: bool) -> pd.DataFrame:
    """Every column as float; a cell that is not a number raises, naming its line and column."""
    out = {}
    for col in frame.columns:
        s = frame[col]
        if is_csv:
            text = s.str.strip()
            vals = pd.to_numeric(text.where(~text.str.lower().isin(["", "nan", "na", "null"]), None), errors="coerce")
            bad = vals.isna() & ~text.str.lower().isin(["", "nan", "na", "null"])
            if bad.any():
                row = int(np.flatnonzero(bad.to_numpy())[0])
                raise LogFormatError(f"{_where(source, True, row)}, column '{col}': cannot read {s.iloc[row]!r} as a number")
            out[col] = vals.astype(float)
        else:
            textual = s.dtype == object or pd.api.types.is_string_dtype(s)
            if pd.api.types.is_bool_dtype(s) or not (pd.api.types.is_numeric_dtype(s) or textual):
                raise LogFormatError(f"{source}: column '{col}' has type {s.dtype}, expected numbers")
            vals = pd.to_numeric(s, errors="coerce")
            bad = vals.isna() & s.notna()
            if bad.any():
                row = int(np.flatnonzero(bad.to_numpy())[0])
                raise LogFormatError(f"{_where(source, False, row)}, column '{col}': cannot read {s.iloc[row]!r} as a number")
            out[col] = vals.astype(float)
    return pd.DataFrame(out, index=frame.index)


def read_log(path, robot: Robot, units=None, log_format=None, check=True) -> Log:
    """Read and validate a log for ``robot`` (CSV or Parquet).

    ``units``: a :class:`cablepose.io.units.Units` or a ``--units`` string for a log in other
    units; ``log_format``: a :class:`cablepose.io.formats.LogFormat` (or its TOML path) for a
    log with its own column names and units. With ``check`` every channel is range-checked
    (:func:`cablepose.io.units.check_ranges`): a channel in the wrong unit raises
    :class:`cablepose.io.units.UnitError`, isolated out-of-range cells become NaN and are
    marked in ``Log.out_of_range``."""
    from cablepose.io.units import Units, check_ranges, parse_units

    path = Path(path)
    source = str(path)
    raw, is_csv = _read_frame(path)
    raw.columns = [str(c).strip() for c in raw.columns]
    if is_csv:  # drop lines that are entirely empty (not samples)
        empty = (raw == "").all(axis=1) if raw.shape[1] else pd.Series(False, index=raw.index)
        raw = raw.loc[~empty]
    frame = _numeric(raw, source, is_csv)
    rows = raw.index.to_numpy()  # original row numbers, for messages
    if log_format is not None and units is not None and str(units).strip():
        raise LogFormatError(f"{source}: give the units either in the log-format file or with --units, not both")
    if log_format is not None:
        from cablepose.io.formats import LogFormat, load_log_format

        fmt = log_format if isinstance(log_format, LogFormat) else load_log_format(log_format)
        frame = fmt.apply(frame, robot, source)
        units = Units(explicit=fmt.explicit_units)
    else:
        units = units if isinstance(units, Units) else parse_units(units)
        factors = units.column_factors(robot.n_cables)
        frame = frame.copy()
        for col in frame.columns:
            if col in factors and factors[col] != 1.0:
                frame[col] = frame[col] * factors[col]
    if "t" not in frame.columns:
        raise LogFormatError(f"{source}: missing column 't' (sample time, s)")
    n = robot.n_cables
    for col in frame.columns:
        m = _INDEXED.match(col)
        if m and not 1 <= int(m.group(2)) <= n:
            raise LogFormatError(f"{source}: column '{col}' does not exist for a {n}-cable robot ({robot.name})")
    t = frame["t"].to_numpy()
    bad_t = ~np.isfinite(t)
    if bad_t.any():
        row = int(rows[np.flatnonzero(bad_t)[0]])
        raise LogFormatError(f"{_where(source, is_csv, row)}, column 't': time is missing or not finite")
    dec = np.flatnonzero(np.diff(t) <= 0)
    if dec.size:
        i = int(dec[0]) + 1
        raise LogFormatError(
            f"{_where(source, is_csv, int(rows[i]))}, column 't': time {float(t[i])!r} is not greater than "
            f"the previous sample's {float(t[i - 1])!r} (time must be strictly increasing)"
        )
    names = robot.channel_names
    Z = np.full((t.size, robot.n_channels), np.nan)
    present = np.zeros(robot.n_channels, dtype=bool)
    for j, name in enumerate(names):
        if name in frame.columns:
            Z[:, j] = frame[name].to_numpy()
            present[j] = True
    out_of_range = None
    if check:
        def label(i):
            return _where(source, is_csv, int(rows[i]))

        cols = {c: frame[c].to_numpy() for c in frame.columns}
        meta = _read_metadata(path)
        if "cablepose_version" in meta and "time" not in units.explicit:  # written by cablepose: SI seconds
            units = replace(units, explicit=units.explicit | {"time"})
        report = check_ranges(cols, robot, units, source, label)
        out_of_range = np.zeros(Z.shape, dtype=bool)
        for k, name in enumerate(report.columns):
            if name in names:
                out_of_range[:, names.index(name)] = report.mask[:, k]
        Z[out_of_range] = np.nan
    tau_cols = [f"tau{i + 1}" for i in range(n)]
    tensions = frame[tau_cols].to_numpy() if all(c in frame.columns for c in tau_cols) else None
    gt = frame[list(GT_COLUMNS)].to_numpy() if all(c in frame.columns for c in GT_COLUMNS) else None
    meta = _read_metadata(path)
    return Log(t, Z, present, tensions, gt, source, meta, out_of_range)


def require_sensors(log: Log, robot: Robot, sensors: str) -> None:
    """Raise if the log has no column at all for a sensor the set ``sensors`` asks for."""
    from cablepose.models.measurements import sensor_mask

    sensor_mask(robot, sensors)  # validates the letters
    for letter, sl in robot.channel_slices().items():
        if letter not in sensors:
            continue
        cols = np.array(robot.channel_names)[sl]
        have = log.present[sl]
        if letter == "i":
            if not have.any():
                raise LogFormatError(f"{log.source}: sensor set {sensors!r} needs attitude columns roll, pitch and/or yaw; none found")
        elif not have.all():
            missing = ", ".join(cols[~have])
            raise LogFormatError(f"{log.source}: sensor set {sensors!r} needs columns {', '.join(cols)}; missing: {missing}")


def log_frame(robot: Robot, t, measurements, tensions_n=None, ground_truth=None, present=None) -> pd.DataFrame:
    """A log table from arrays (the columns of channels not ``present`` are left out)."""
    t = np.asarray(t, dtype=float)
    Z = np.asarray(measurements, dtype=float)
    cols = {"t": t}
    for j, name in enumerate(robot.channel_names):
        if present is None or present[j]:
            cols[name] = Z[:, j]
    if tensions_n is not None:
        for i in range(robot.n_cables):
            cols[f"tau{i + 1}"] = np.asarray(tensions_n)[:, i]
    if ground_truth is not None:
        for k, name in enumerate(GT_COLUMNS):
            cols[name] = np.asarray(ground_truth)[:, k]
    return pd.DataFrame(cols)


def _meta_path(path: Path) -> Path:
    return path.with_name(path.name + ".meta.json")


def _read_metadata(path: Path) -> dict:
    if path.suffix.lower() == ".parquet":
        try:
            import pyarrow.parquet as pq

            md = pq.read_schema(path).metadata or {}
            if b"cablepose" in md:
                return parse_provenance(md[b"cablepose"], f"{path} (Parquet metadata 'cablepose')")
        except LogFormatError:
            raise
        except Exception:
            return {}
        return {}
    mp = _meta_path(path)
    if mp.exists():
        return parse_provenance(mp.read_bytes(), mp)
    return {}


def write_table(frame: pd.DataFrame, path, metadata: dict | None = None) -> Path:
    """Write a log or estimate table as CSV or Parquet (by suffix). ``metadata`` (JSON-able)
    goes into the Parquet schema, or beside a CSV as ``<name>.meta.json``."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".csv", ".parquet"):
        raise LogFormatError(f"{path}: unknown file type {suffix!r}; use .csv or .parquet")
    from cablepose.io.atomic import atomic_path

    path.parent.mkdir(parents=True, exist_ok=True)
    if suffix == ".parquet":
        import pyarrow as pa
        import pyarrow.parquet as pq

        table = pa.Table.from_pandas(frame, preserve_index=False)
        if metadata is not None:
            md = dict(table.schema.metadata or {})
            md[b"cablepose"] = json.dumps(metadata, sort_keys=True, default=str).encode()
            table = table.replace_schema_metadata(md)
        # dictionary encoding only where values repeat (text, integer columns): parquet tries it on
        # every column by default, and on unique floats it is wasted work (73,891-row estimate
        # table: 0.14 -> 0.045 s, 20 -> 16 MB)
        dict_cols = [f.name for f in table.schema if not pa.types.is_floating(f.type)]
        with atomic_path(path) as tmp:
            pq.write_table(table, tmp, use_dictionary=dict_cols or False)
    else:
        if metadata is not None:  # the sidecar first: a table never pairs with a stale sidecar
            with atomic_path(_meta_path(path)) as tmp:
                tmp.write_text(json.dumps(metadata, indent=2, sort_keys=True, default=str))
        with atomic_path(path) as tmp:
            frame.to_csv(tmp, index=False)  # floats as repr: exact round trip
    return path


def write_log(path, frame: pd.DataFrame, metadata: dict | None = None) -> Path:
    """Write a log table (see :func:`log_frame`) with its metadata."""
    return write_table(frame, path, metadata)


def read_table(path) -> pd.DataFrame:
    """Read an estimate (or any) table written by :func:`write_table`."""
    path = Path(path)
    frame, is_csv = _read_frame(path)
    if is_csv:
        frame = pd.read_csv(path)
        for col in ("status", "mode", "message", "flags"):  # text columns: an empty cell is "", not NaN
            if col in frame.columns:
                frame[col] = frame[col].astype(object).where(frame[col].notna(), "").astype(str)
    return frame
