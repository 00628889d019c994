"""Units at the edge of the package and range checks of every log channel.

Inside cablepose everything is SI (m, rad, s, N). A log in other units is converted on reading,
either by ``--units`` (:func:`parse_units`, e.g. ``lengths=mm,angles=deg,time=ms``) or by a
log-format file (:mod:`cablepose.io.formats`). After conversion every channel is checked
against ranges derived from the robot geometry (:func:`channel_ranges`):

- cable lengths in [0, 2 x span], span = largest distance between two cable entry points plus
  the largest entry-point height (10 m for the shipped prototype);
- swivel angles, roll and yaw in [-pi, pi], pitch in [-pi/2, pi/2];
- the median time step at least 10 us and below 1 s (a larger integer step is a counter of ms,
  us or ns); fractional stamps with a step of 0.2-100 s (10.5, 11.0, 11.5 or 49.407, 98.814:
  fractional milliseconds read as seconds?) are refused with the hint ``--units time=ms``; skipped when the time unit is stated (``--units time=s``, a time
  column named with its unit such as ``t_ms``) or the log was written by cablepose;
- ground-truth positions inside the same span around the entry points' centre.

A channel whose values are mostly (more than :data:`UNIT_MISTAKE_FRACTION`) outside its range
is a unit mistake: :func:`check_ranges` raises :class:`UnitError` with the conversion that
would bring the channel into range ("looks like millimetres: use --units lengths=mm").
Isolated cells outside the range are sensor faults, not unit mistakes: they are returned as a
mask so the caller can drop them (NaN) and flag the rows ``range:<channel>``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cablepose.errors import LogFormatError

__all__ = [
    "UnitError",
    "Units",
    "parse_units",
    "UNIT_FACTORS",
    "channel_ranges",
    "check_ranges",
    "RangeReport",
    "UNIT_MISTAKE_FRACTION",
]

#: Fraction of a channel's finite values outside its range above which the channel is taken
#: to be in the wrong unit (below it, the cells are faults of single samples).
UNIT_MISTAKE_FRACTION = 0.5

#: Conversion factors to SI, by quantity.
UNIT_FACTORS: dict[str, dict[str, float]] = {
    "length": {"m": 1.0, "dm": 0.1, "cm": 0.01, "mm": 1e-3, "um": 1e-6},
    "angle": {"rad": 1.0, "deg": math.pi / 180.0, "mrad": 1e-3},
    "time": {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9},
    "force": {"N": 1.0, "kN": 1e3},
}

#: ``--units`` keys: the quantity each converts and the columns it applies to.
UNIT_KEYS: dict[str, str] = {
    "lengths": "length",  # l1..ln
    "angles": "angle",  # sigma1..sigman, roll, pitch, yaw (swivels/attitude override it)
    "swivels": "angle",  # sigma1..sigman
    "attitude": "angle",  # roll, pitch, yaw
    "time": "time",  # t
    "tensions": "force",  # tau1..taun
    "truth_lengths": "length",  # gt_x, gt_y, gt_z
    "truth_angles": "angle",  # gt_roll, gt_pitch, gt_yaw
}


class UnitError(LogFormatError):
    """A log channel is outside its physical range as a whole: probably a unit mistake."""


@dataclass(frozen=True)
class Units:
    """Units of a log's columns (all SI by default). ``explicit`` lists the keys the user set."""

    lengths: str = "m"
    swivels: str = "rad"
    attitude: str = "rad"
    time: str = "s"
    tensions: str = "N"
    truth_lengths: str = "m"
    truth_angles: str = "rad"
    explicit: frozenset = frozenset()

    def factor(self, key: str) -> float:
        return UNIT_FACTORS[UNIT_KEYS[key]][getattr(self, key)]

    def column_factors(self, n_cables: int) -> dict[str, float]:
        """Multiplier to SI for every column name of a log."""
        f = {"t": self.factor("time")}
        for i in range(1, n_cables + 1):
            f[f"l{i}"] = self.factor("lengths")
            f[f"sigma{i}"] = self.factor("swivels")
            f[f"tau{i}"] = self.factor("tensions")
        for c in ("roll", "pitch", "yaw"):
            f[c] = self.factor("attitude")
        for c in ("gt_x", "gt_y", "gt_z"):
            f[c] = self.factor("truth_lengths")
        for c in ("gt_roll", "gt_pitch", "gt_yaw"):
            f[c] = self.factor("truth_angles")
        return f

    def describe(self) -> str:
        keys = ("lengths", "swivels", "attitude", "time", "tensions", "truth_lengths", "truth_angles")
        return ",".join(f"{k}={getattr(self, k)}" for k in keys)


def parse_units(text: str | None) -> Units:
    """``"lengths=mm,angles=deg,time=ms"`` -> :class:`Units`. Keys: lengths (m, dm, cm, mm, um),
    angles / swivels / attitude (rad, deg, mrad), time (s, ms, us, ns), tensions (N, kN),
    truth_lengths, truth_angles. ``angles`` sets swivels and attitude; a later key overrides."""
    if text is None or not str(text).strip():
        return Units()
    values: dict[str, str] = {}
    explicit: set[str] = set()
    for item in str(text).split(","):
        item = item.strip()
        if not item:
            continue
        if "=" not in item:
            raise ValueError(f"--units: {item!r} is not KEY=UNIT (e.g. lengths=mm,angles=deg,time=ms)")
        key, unit = (s.strip() for s in item.split("=", 1))
        if key not in UNIT_KEYS:
            raise ValueError(f"--units: unknown key {key!r}; valid keys: {', '.join(UNIT_KEYS)}")
        quantity = UNIT_KEYS[key]
        if unit not in UNIT_FACTORS[quantity]:
            raise ValueError(f"--units: unknown unit {unit!r} for {key}; valid: {', '.join(UNIT_FACTORS[quantity])}")
        targets = ("swivels", "attitude") if key == "angles" else (key,)
        for k in targets:
            values[k] = unit
            explicit.add(k)
    return Units(**values, explicit=frozenset(explicit))


def _span_m(robot) -> tuple[float, np.ndarray]:
    d = np.asarray(robot.entry_points_m, dtype=float)
    pair = float(np.max(np.linalg.norm(d[:, None, :] - d[None, :, :], axis=-1))) if len(d) > 1 else 0.0
    span = pair + float(np.max(np.abs(d[:, 2])))
    return max(span, 1e-3), d.mean(axis=0)


def channel_ranges(robot) -> dict[str, tuple[float, float]]:
    """Physical range (SI) of every log column the robot defines (see the module docstring)."""
    span, centre = _span_m(robot)
    r: dict[str, tuple[float, float]] = {}
    for i in range(1, robot.n_cables + 1):
        r[f"l{i}"] = (0.0, 2.0 * span)
        r[f"sigma{i}"] = (-math.pi, math.pi)
    r["roll"] = (-math.pi, math.pi)
    r["pitch"] = (-math.pi / 2, math.pi / 2)
    r["yaw"] = (-math.pi, math.pi)
    for k, c in enumerate(("gt_x", "gt_y", "gt_z")):
        r[c] = (float(centre[k] - span), float(centre[k] + span))
    r["gt_roll"] = (-math.pi, math.pi)
    r["gt_pitch"] = (-math.pi / 2, math.pi / 2)
    r["gt_yaw"] = (-math.pi, math.pi)
    return r


_KEY_OF_COLUMN = {"l": "lengths", "sigma": "swivels", "tau": "tensions"}


def _key_of(col: str) -> str:
    if col in ("roll", "pitch", "yaw"):
        return "attitude"
    if col in ("gt_x", "gt_y", "gt_z"):
        return "truth_lengths"
    if col.startswith("gt_"):
        return "truth_angles"
    return _KEY_OF_COLUMN[col.rstrip("0123456789")]


_LONG_UNIT = {"mm": "millimetres", "cm": "centimetres", "dm": "decimetres", "um": "micrometres",
              "deg": "degrees", "mrad": "milliradians"}


def _suggest_unit(key: str, values: np.ndarray, lo: float, hi: float, units: Units) -> str | None:
    """The unit that would bring most of ``values`` (already converted with ``units``) into range, or None."""
    quantity = UNIT_KEYS[key]
    current = UNIT_FACTORS[quantity][getattr(units, key)]
    hints = []
    for name, f in UNIT_FACTORS[quantity].items():
        scale = f / current
        if scale >= 1.0:
            continue
        inside = np.mean((values * scale >= lo) & (values * scale <= hi))
        if inside > 1.0 - UNIT_MISTAKE_FRACTION:
            hints.append((abs(math.log10(scale)), name))
    return min(hints)[1] if hints else None


def _combined_units(fixes: dict[str, str]) -> dict[str, str]:
    """Every key's fix in one mapping; swivels and attitude in the same unit become ``angles``."""
    if fixes.get("swivels") is None or fixes.get("swivels") != fixes.get("attitude"):
        return dict(fixes)
    out: dict = {}
    for k, v in fixes.items():
        if k in ("swivels", "attitude"):
            out.setdefault("angles", v)
        else:
            out[k] = v
    return out


def _suggest(key: str, values: np.ndarray, lo: float, hi: float, units: Units) -> str:
    """Name the unit that would bring most of ``values`` (already converted with ``units``) into range."""
    quantity = UNIT_KEYS[key]
    med = float(np.median(values))
    name = _suggest_unit(key, values, lo, hi, units)
    if name is not None:
        long = _LONG_UNIT.get(name, name)
        return f"looks like {long}: use --units {key}={name} (or a --log-format file)"
    if quantity == "length" and med < lo:
        return "negative lengths: relative encoders? give their home values in a --log-format file"
    if quantity == "angle" and np.all(values >= 0) and np.all(values <= 2 * math.pi + 1e-9):
        return "angles in [0, 2 pi): wrap them to (-pi, pi]"
    return "check the column's unit and sign"


@dataclass(frozen=True)
class RangeReport:
    """Cells outside their range: ``mask[:, j]`` for the j-th of ``columns``."""

    columns: tuple[str, ...]
    mask: np.ndarray  # (N, len(columns)) bool

    def count(self) -> int:
        return int(self.mask.sum())


#: Fractional time stamps with a median step from this up to 1 s are ambiguous (s or ms):
#: refused unless the unit is stated.
AMBIGUOUS_STEP_S = 0.2


def _time_check(t: np.ndarray, units: Units, source: str) -> None:
    if t.size < 2 or "time" in units.explicit:
        return
    dt = float(np.median(np.diff(t)))
    integer_stamps = bool(np.all(t == np.round(t)))
    # A real log sampled slower than 1 Hz is rare, and counters of ms/us/ns are integers; a
    # slow simulated path has fractional stamps. Refuse only what is very likely a unit mistake.
    if not integer_stamps and AMBIGUOUS_STEP_S <= dt < 1.0 and 1e-5 <= dt * 1e-3:
        # 10.5, 11.0, 11.5 ...: a rate below 5 Hz in s, or a robot's 2 kHz in ms
        raise UnitError(
            f"{source}: column 't': median time step {dt:g} s ({1 / dt:.3g} Hz) is slow for a robot log; "
            f"if the times are fractional milliseconds use --units time=ms (or --units time=s if they are seconds)")
    if not integer_stamps and 1.0 <= dt <= 100.0:
        # 49.407 ...: a 20 Hz log in ms read as seconds (0.02 Hz); a real log this slow is not a robot log
        raise UnitError(
            f"{source}: column 't': median time step {dt:g} s ({1 / dt:.3g} Hz) is implausible for a robot log; "
            f"looks like time in ms: use --units time=ms (or --units time=s if it really is seconds)")
    if dt >= 1e-5 and dt < 1.0:
        return
    if dt >= 1.0:
        for name in ("ms", "us", "ns"):
            if 1e-5 <= dt * UNIT_FACTORS["time"][name] <= 1.0:
                raise UnitError(
                    f"{source}: column 't': median time step {dt:g} s ({1 / dt:.3g} Hz) is implausible; "
                    f"looks like time in {name}: use --units time={name} (or --units time=s if it really is seconds)"
                )
    raise UnitError(
        f"{source}: column 't': median time step {dt:g} s is implausible (expected 10 us to 1 s); "
        "check the time unit (--units time=s|ms|us|ns)"
    )


def check_ranges(columns: dict[str, np.ndarray], robot, units: Units, source: str, row_label=None) -> RangeReport:
    """Check SI ``columns`` (name -> values) of a log; raise :class:`UnitError` for a unit
    mistake, return the mask of isolated out-of-range cells. ``row_label(i)`` names row i in
    messages (e.g. "line 12")."""
    if "t" in columns:
        _time_check(np.asarray(columns["t"], dtype=float), units, source)
    ranges = channel_ranges(robot)
    names, masks = [], []
    failures = []  # (column, message, key, suggested unit): every channel is checked before refusing
    for col, values in columns.items():
        if col not in ranges:
            continue
        v = np.asarray(values, dtype=float)
        lo, hi = ranges[col]
        fin = np.isfinite(v)
        bad = fin & ((v < lo) | (v > hi))
        if fin.sum() and bad.sum() > UNIT_MISTAKE_FRACTION * fin.sum():
            key = _key_of(col)
            unit = getattr(units, key)
            where = f"{row_label(int(np.flatnonzero(bad)[0]))}" if row_label is not None else source
            failures.append((col, (
                f"{where}, column '{col}': {int(bad.sum())} of {int(fin.sum())} values outside "
                f"[{lo:.4g}, {hi:.4g}] {'m' if UNIT_KEYS[key] == 'length' else 'rad'} (median {np.median(v[fin]):.4g} "
                f"after reading as {unit})"), key, _suggest_unit(key, v[fin], lo, hi, units),
                _suggest(key, v[fin], lo, hi, units)))
        names.append(col)
        masks.append(bad)
    if failures:
        col, msg, key, _, hint = failures[0]
        keys = list(dict.fromkeys(f[2] for f in failures))
        if len(keys) == 1:
            others = [f[0] for f in failures[1:]]
            also = f" (also {', '.join(others)})" if others else ""
            raise UnitError(f"{msg}{also}; {hint}")
        fixes: dict = {}
        for f in failures:
            fixes.setdefault(f[2], f[3])
        if all(u is not None for u in fixes.values()):
            fixes = _combined_units(fixes)
            what = ", ".join(f"{k} in {_LONG_UNIT.get(u, u)}" for k, u in fixes.items())
            fix = ",".join(f"{k}={u}" for k, u in fixes.items())
            hint = f"looks like {what}: use --units {fix} (or a --log-format file)"
        else:
            hint = "; ".join(f"{k}: {next(f[4] for f in failures if f[2] == k)}" for k in keys)
        others = [f[0] for f in failures[1:]]
        raise UnitError(f"{msg} (also {', '.join(others)}); {hint}")
    N = len(next(iter(columns.values()))) if columns else 0
    mask = np.stack(masks, axis=1) if masks else np.zeros((N, 0), dtype=bool)
    return RangeReport(tuple(names), mask)
