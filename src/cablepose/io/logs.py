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
    "check_times",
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
    #: one-line notes about the reading (e.g. the columns ignored), for the run's output
    notes: tuple[str, ...] = ()

    def __len__(self) -> int:
        return int(self.t.shape[0])


def _where(source: str, is_csv: bool, row: int) -> str:
    return f"{source}: line {row + 2}" if is_csv else f"{source}: row {row + 1}"


#: Columns cablepose's simulator adds to a log (read, not noted as ignored).
SIMULATOR_COLUMNS = ("statics_converged",)
#: the simulator's true tensions beside the load-cell readings (``cablepose.sim.tensions``); not read
_GT_TAU = re.compile(r"^gt_tau\d+$")
#: A CSV header longer than this is not a header (Python's csv field limit is 128 KiB).
MAX_HEADER_BYTES = 1 << 17
_TIME_NAMED = re.compile(r"^t(?:ime)?\s*(?:[\[(]\s*(s|ms|us|ns)\s*[\])]|_(s|ms|us|ns))$")
_NA = ["", "nan", "NaN", "NAN", "na", "NA", "null", "NULL", "None", "none"]


def _check_path(path: Path) -> str:
    suffix = path.suffix.lower()
    if not path.exists():
        raise LogFormatError(f"{path}: no such file")
    if path.is_dir():
        raise LogFormatError(f"{path}: is a folder, expected a log file (.csv or .parquet)")
    if suffix not in (".csv", ".parquet"):
        raise LogFormatError(f"{path}: unknown file type {suffix!r}; use .csv or .parquet")
    return suffix


def is_log_column(name: str) -> bool:
    """Whether ``name`` is one of cablepose's log columns (t, l1.., sigma1.., tau1.., roll, pitch,
    yaw, gt_*) or a time column with its unit in its name (``t_ms``, ``t [ms]``, ``time (us)``)."""
    return (name == "t" or bool(_INDEXED.match(name)) or name in ("roll", "pitch", "yaw") or name in GT_COLUMNS
            or name in SIMULATOR_COLUMNS or bool(_TIME_NAMED.match(name)) or bool(_GT_TAU.match(name)))


@dataclass(frozen=True)
class _Csv:
    sep: str
    decimal: str
    header: list


def _sniff_csv(path: Path) -> _Csv:
    """The header, separator (',', ';' or tab, by count in the header) and decimal mark of a CSV;
    refuses a file of NUL bytes (binary) and a header line beyond :data:`MAX_HEADER_BYTES`."""
    with open(path, "rb") as fh:
        head = fh.read(MAX_HEADER_BYTES + 1)
    if not head.strip():
        raise LogFormatError(f"{path}: empty file (expected a header line)")
    if b"\x00" in head:
        raise LogFormatError(f"{path}: holds NUL bytes: a binary or damaged file, not a CSV log")
    nl = head.find(b"\n")
    if nl < 0 and len(head) > MAX_HEADER_BYTES:
        raise LogFormatError(f"{path}: line 1: the header line is longer than {MAX_HEADER_BYTES // 1024} KiB: "
                             "not a CSV header (expected column names such as t, l1, sigma1, roll)")
    first = head[: nl if nl >= 0 else len(head)].decode("utf-8", errors="replace").lstrip("\ufeff").rstrip("\r")
    counts = {sep: first.count(sep) for sep in (",", ";", "\t")}
    sep = max(counts, key=lambda k: counts[k]) if max(counts.values()) else ","
    header = [h.strip() for h in next(csv.reader([first], delimiter=sep))]
    for h in header:
        if len(h) > 1024:
            raise LogFormatError(f"{path}: line 1: a column name of {len(h)} characters: not a CSV header")
    decimal = "."
    if sep == ";":  # a decimal comma goes with semicolons (a spreadsheet in many locales)
        rest = head[nl + 1:].decode("utf-8", errors="replace").splitlines()[:5] if nl >= 0 else []
        if any(re.search(r"\d,\d", line) for line in rest):
            decimal = ","
    return _Csv(sep, decimal, header)


def _read_frame(path: Path, wanted=None) -> tuple[pd.DataFrame, bool, list]:
    """The log's wanted columns as float64 (``wanted(name) -> bool``, default
    :func:`is_log_column`), whether it is a CSV, and the names of the columns left out. CSV:
    typed, column by column in the C parser (peak memory a small multiple of the numbers, not of
    the text); a cell that is not a number is found by a second, text pass that names its line."""
    suffix = _check_path(path)
    wanted = is_log_column if wanted is None else wanted
    if suffix == ".parquet":
        try:
            import pyarrow.parquet as pq

            names = pq.read_schema(path).names
            keep = [c for c in names if wanted(str(c).strip())]
            frame = pd.read_parquet(path, columns=keep)
        except Exception as exc:  # pyarrow raises many types
            raise LogFormatError(f"{path}: cannot read Parquet file: {exc}") from None
        return frame, False, [str(c) for c in names if c not in keep and not str(c).startswith("__index")]
    info = _sniff_csv(path)
    dup = sorted({h for h in info.header if info.header.count(h) > 1})
    if dup:
        raise LogFormatError(f"{path}: line 1: duplicate column name(s) {dup}")
    keep = [h for h in info.header if wanted(h)]
    ignored = [h for h in info.header if not wanted(h)]
    idx = [info.header.index(h) for h in keep]
    time_cols = [h for h in keep if h == "t" or _TIME_NAMED.match(h)]
    kw = dict(sep=info.sep, decimal=info.decimal, header=0, names=info.header, usecols=idx,
              skip_blank_lines=False, na_values=_NA, keep_default_na=False, engine="c")
    try:
        frame = pd.read_csv(path, dtype={h: "float64" for h in keep if h not in time_cols}
                            | {h: str for h in time_cols}, **kw)
    except ValueError:  # a cell that is not a number: the text pass names it
        frame = pd.read_csv(path, dtype=str, **kw)
        _first_bad_cell(frame, keep, time_cols, path)
        raise
    except (pd.errors.ParserError, csv.Error, UnicodeDecodeError) as exc:
        raise LogFormatError(f"{path}: malformed CSV: {str(exc).splitlines()[0]}") from None
    except pd.errors.EmptyDataError:
        raise LogFormatError(f"{path}: empty file (expected a header line)") from None
    frame.columns = [str(c).strip() for c in frame.columns]
    for h in time_cols:
        frame[h] = _time_values(frame[h], path, h, info.decimal)
    return frame, True, ignored


def _first_bad_cell(frame: pd.DataFrame, keep, time_cols, path) -> None:
    for col in keep:
        if col in time_cols:
            continue
        text = frame[col].fillna("").str.strip()
        vals = pd.to_numeric(text.where(~text.isin(_NA), None), errors="coerce")
        bad = vals.isna() & ~text.isin(_NA)
        if bad.any():
            row = int(np.flatnonzero(bad.to_numpy())[0])
            raise LogFormatError(f"{_where(str(path), True, row)}, column '{col}': cannot read "
                                 f"{frame[col].iloc[row]!r} as a number")


def _time_values(text: pd.Series, path, col: str, decimal: str = ".") -> np.ndarray:
    """A time column read as text: numbers, or ISO 8601 timestamps (seconds from the first)."""
    s = text.fillna("").str.strip()
    num = s.str.replace(",", ".", regex=False) if decimal == "," else s
    vals = pd.to_numeric(num.where(~s.isin(_NA), None), errors="coerce")
    bad = vals.isna() & ~s.isin(_NA)
    if not bad.any():
        return vals.to_numpy(dtype=float)
    first = s[~s.isin(_NA)].iloc[0] if (~s.isin(_NA)).any() else ""
    if re.match(r"^\d{4}-\d{2}-\d{2}[T ]\d", first):
        stamps = pd.to_datetime(s.where(~s.isin(_NA), None), errors="coerce", format="ISO8601", utc=True)
        badt = stamps.isna() & ~s.isin(_NA)
        if badt.any():
            row = int(np.flatnonzero(badt.to_numpy())[0])
            raise LogFormatError(f"{_where(str(path), True, row)}, column '{col}': cannot read {s.iloc[row]!r} "
                                 "as an ISO 8601 time like the first row's")
        ns = stamps.to_numpy(dtype="datetime64[ns]").astype("int64")
        missing = stamps.isna().to_numpy()
        out = (ns - ns[~missing].min()).astype(float) * 1e-9  # integer ns first: float64 holds 2**53 ns
        out[missing] = np.nan
        return out
    row = int(np.flatnonzero(bad.to_numpy())[0])
    raise LogFormatError(f"{_where(str(path), True, row)}, column '{col}': cannot read {s.iloc[row]!r} as a "
                         "time (seconds, or an ISO 8601 timestamp such as 2026-01-31T12:00:00.125)")


def _numeric(frame: pd.DataFrame, source: str, is_csv: bool) -> pd.DataFrame:
    """Every column as float; a Parquet column that is not numbers raises, naming it."""
    out = {}
    for col in frame.columns:
        s = frame[col]
        if pd.api.types.is_float_dtype(s):
            out[col] = s
            continue
        textual = s.dtype == object or pd.api.types.is_string_dtype(s)
        if pd.api.types.is_bool_dtype(s) or not (pd.api.types.is_numeric_dtype(s) or textual):
            raise LogFormatError(f"{source}: column '{col}' has type {s.dtype}, expected numbers")
        vals = pd.to_numeric(s, errors="coerce")
        bad = vals.isna() & s.notna()
        if bad.any():
            row = int(np.flatnonzero(bad.to_numpy())[0])
            raise LogFormatError(f"{_where(source, is_csv, row)}, column '{col}': cannot read {s.iloc[row]!r} as a number")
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
    if log_format is not None and units is not None and str(units).strip():
        raise LogFormatError(f"{source}: give the units either in the log-format file or with --units, not both")
    fmt = None
    if log_format is not None:
        from cablepose.io.formats import LogFormat, load_log_format

        fmt = log_format if isinstance(log_format, LogFormat) else load_log_format(log_format)
        mapped = {ch.column for ch in fmt.channels}
        raw, is_csv, ignored = _read_frame(path, wanted=lambda c: c in mapped)
    else:
        raw, is_csv, ignored = _read_frame(path)
    raw.columns = [str(c).strip() for c in raw.columns]
    if is_csv and raw.shape[1]:  # drop lines that are entirely empty (not samples)
        raw = raw.loc[~raw.isna().all(axis=1)]
    frame = _numeric(raw, source, is_csv)
    rows = raw.index.to_numpy()  # original row numbers, for messages
    notes = []
    if ignored:
        notes.append(f"{source}: ignored column(s) {', '.join(repr(c) for c in ignored)} "
                     f"({'not mapped by ' + str(fmt.source) if fmt is not None else 'not cablepose columns'})")
    if fmt is not None:
        frame = fmt.apply(frame, robot, source)
        units = Units(explicit=fmt.explicit_units)
    else:
        units = units if isinstance(units, Units) else parse_units(units)
        named = [c for c in frame.columns if _TIME_NAMED.match(c)]
        if named:  # the time unit in the column's name: t_ms, t [ms], time (us)
            if len(named) > 1 or "t" in frame.columns:
                raise LogFormatError(f"{source}: more than one time column: {', '.join(['t'] * ('t' in frame.columns) + named)}")
            if "time" in units.explicit:
                raise LogFormatError(f"{source}: column {named[0]!r} names its unit; drop time= from --units")
            m = _TIME_NAMED.match(named[0])
            assert m is not None  # named[0] was selected by this pattern
            unit = m.group(1) or m.group(2)
            from cablepose.io.units import UNIT_FACTORS

            frame = frame.rename(columns={named[0]: "t"})
            frame["t"] = frame["t"] * UNIT_FACTORS["time"][unit]
            units = replace(units, explicit=units.explicit | {"time"})
        factors = units.column_factors(robot.n_cables)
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
    check_times(t, source, lambda i: _where(source, is_csv, int(rows[i])))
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
    inf = np.isinf(Z)
    if inf.any():  # an infinite cell loses its channel on its row only, like NaN (flagged range:<ch>)
        out_of_range = inf if out_of_range is None else out_of_range | inf
        Z[inf] = np.nan
    tau_cols = [f"tau{i + 1}" for i in range(n)]
    tensions = frame[tau_cols].to_numpy() if all(c in frame.columns for c in tau_cols) else None
    gt = frame[list(GT_COLUMNS)].to_numpy() if all(c in frame.columns for c in GT_COLUMNS) else None
    meta = _read_metadata(path)
    return Log(t, Z, present, tensions, gt, source, meta, out_of_range, tuple(notes))


def check_times(t, source: str, label=None) -> None:
    """Refuse (:class:`LogFormatError`) sample times that are not finite or not strictly
    increasing, naming the first such row (``label(i)``, default "row i + 1")."""
    t = np.asarray(t, dtype=float)
    label = label or (lambda i: f"{source}: row {i + 1}")
    bad_t = ~np.isfinite(t)
    if bad_t.any():
        raise LogFormatError(f"{label(int(np.flatnonzero(bad_t)[0]))}, column 't': time is missing or not finite")
    dec = np.flatnonzero(np.diff(t) <= 0)
    if dec.size:
        i = int(dec[0]) + 1
        raise LogFormatError(
            f"{label(i)}, column 't': time {float(t[i])!r} is not greater than "
            f"the previous sample's {float(t[i - 1])!r} (time must be strictly increasing)"
        )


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


def check_log_ranges(log: Log, robot: Robot, units=None) -> Log:
    """The range check of :func:`read_log` (``check``) on a log already read without it, e.g.
    after a calibration that turns relative encoder readings into absolute ones: a new Log with
    the out-of-range cells NaN and marked in ``out_of_range`` (with the cells marked before);
    a channel out of range as a whole raises :class:`cablepose.io.units.UnitError`."""
    from cablepose.io.units import Units, check_ranges, parse_units

    units = units if isinstance(units, Units) else parse_units(units)
    if "cablepose_version" in log.metadata and "time" not in units.explicit:
        units = replace(units, explicit=units.explicit | {"time"})
    Z = np.array(log.measurements, dtype=float)
    names = robot.channel_names
    cols = {"t": np.asarray(log.t, dtype=float)}
    cols.update({name: Z[:, j] for j, name in enumerate(names) if log.present[j]})
    if log.ground_truth is not None:  # checked for unit mistakes, as by the reader
        cols.update({name: log.ground_truth[:, k] for k, name in enumerate(GT_COLUMNS)})
    report = check_ranges(cols, robot, units, log.source, lambda i: f"{log.source}: row {i + 1}")
    mask = np.zeros(Z.shape, dtype=bool)
    for k, name in enumerate(report.columns):
        if name in names:
            mask[:, names.index(name)] = report.mask[:, k]
    Z[mask] = np.nan
    if log.out_of_range is not None:
        mask = mask | log.out_of_range
    return replace(log, measurements=Z, out_of_range=mask)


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
    if _check_path(path) == ".parquet":
        try:
            frame = pd.read_parquet(path)
        except Exception as exc:  # pyarrow raises many types
            raise LogFormatError(f"{path}: cannot read Parquet file: {exc}") from None
    else:
        try:
            frame = pd.read_csv(path)
        except pd.errors.EmptyDataError:
            raise LogFormatError(f"{path}: empty file (expected a header line)") from None
        except (pd.errors.ParserError, csv.Error, UnicodeDecodeError) as exc:
            raise LogFormatError(f"{path}: malformed CSV: {str(exc).splitlines()[0]}") from None
        for col in ("status", "mode", "message", "flags"):  # text columns: an empty cell is "", not NaN
            if col in frame.columns:
                frame[col] = frame[col].astype(object).where(frame[col].notna(), "").astype(str)
    return frame
