"""Sensor and platform faults injected into a simulated log, for the fault benchmark
(``experiments/fault_matrix.py``) and for tests of fault detection.

Every function takes the sample times ``t`` (N,) and a measurement matrix ``Z`` (N, m) in the
robot's channel order (``robot.channel_names``; NaN = missing), never modifies them, and returns
a :class:`Fault`: the faulty copy, a mask of the rows whose readings were altered, the channels
hit and the row ranges of each fault event (to measure recovery). Magnitudes are SI (m, rad, s);
``_deg`` parameters are degrees at this edge only.

Faults: :func:`spikes` (a fraction of rows, one channel), :func:`spike` (one row),
:func:`stuck` (an encoder holds its last value), :func:`dead` (an encoder reads a constant, 0 by
default), :func:`slip` (a cable slips on its drum: a constant length offset from a row on),
:func:`nan_runs` (runs of missing readings), :func:`gap` (no data for a while: all-NaN rows or no
rows), :func:`wrong_units` (mm, cm, degrees, ms) and :func:`jump` (the platform itself jumps:
the commanded path is offset and re-simulated, so truth and readings agree).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from cablepose.models.robot import Robot

__all__ = ["Fault", "spikes", "spike", "stuck", "dead", "slip", "nan_runs", "gap", "wrong_units", "jump_trajectory",
           "jump", "LENGTH_UNITS", "ANGLE_UNITS", "TIME_UNITS"]

#: Factor from SI to the wrong unit: a reading in SI times the factor is what a mistaken log holds.
LENGTH_UNITS = {"mm": 1e3, "cm": 1e2}
ANGLE_UNITS = {"deg": 180.0 / np.pi}
TIME_UNITS = {"ms": 1e3, "us": 1e6}


@dataclass(frozen=True, eq=False)
class Fault:
    """A faulty copy of a log's readings.

    ``rows``: (N,) bool, the rows whose readings (or truth) the fault altered. ``events``: the
    half-open row ranges [start, stop) of each separate occurrence. ``truth``: the ground truth
    when the fault changes the platform's motion (``jump``), else None (unchanged).
    ``keep``: for faults that remove rows (``gap(drop=True)``), the indices of the input rows
    kept, else None.
    """

    name: str
    t: np.ndarray
    measurements: np.ndarray
    rows: np.ndarray
    channels: tuple[str, ...]
    events: list[tuple[int, int]] = field(default_factory=list)
    truth: np.ndarray | None = None
    keep: np.ndarray | None = None
    description: str = ""


def _inputs(robot: Robot, t, Z) -> tuple[np.ndarray, np.ndarray]:
    t = np.array(t, dtype=float)
    Z = np.array(Z, dtype=float)
    if Z.ndim != 2 or Z.shape[1] != robot.n_channels:
        raise ValueError(f"measurements: expected shape (N, {robot.n_channels}), got {Z.shape}")
    if t.shape != (Z.shape[0],):
        raise ValueError(f"t: expected shape ({Z.shape[0]},), got {t.shape}")
    return t, Z


def _channel(robot: Robot, name: str) -> int:
    if name not in robot.channel_names:
        raise ValueError(f"channel {name!r} does not exist; use one of {list(robot.channel_names)}")
    return robot.channel_names.index(name)


def _rows(N: int, start: int, count: int | None, what: str) -> slice:
    if not 0 <= start < N:
        raise ValueError(f"{what}: start row {start} outside the log's {N} rows")
    stop = N if count is None else start + int(count)
    if count is not None and (count < 1 or stop > N):
        raise ValueError(f"{what}: rows {start}..{stop - 1} do not fit in the log's {N} rows")
    return slice(start, stop)


def _mask(N: int, sl: slice) -> np.ndarray:
    m = np.zeros(N, dtype=bool)
    m[sl] = True
    return m


def _magnitude(robot: Robot, ch: int, magnitude: float | None, magnitude_deg: float | None, what: str) -> float:
    angle = bool(robot.angle_channels[ch])
    if angle:
        if magnitude_deg is None:
            raise ValueError(f"{what}: channel {robot.channel_names[ch]} is an angle; give magnitude_deg")
        return float(np.deg2rad(magnitude_deg))
    if magnitude is None:
        raise ValueError(f"{what}: channel {robot.channel_names[ch]} is a length; give magnitude_m")
    return float(magnitude)


def spikes(robot: Robot, t, Z, channel: str, *, fraction: float = 0.01, magnitude_m: float | None = None,
           magnitude_deg: float | None = None, seed: int = 0) -> Fault:
    """Outliers of +-magnitude on ``channel`` in ``fraction`` of the rows.

    The log is cut into blocks of ``round(1 / fraction)`` rows and one row of each block (away from
    its ends, so consecutive spikes are at least a few rows apart) gets a spike of random sign.
    """
    t, Z = _inputs(robot, t, Z)
    N = Z.shape[0]
    if not 0 < fraction <= 0.2:
        raise ValueError(f"fraction must be in (0, 0.2], got {fraction}")
    ch = _channel(robot, channel)
    mag = _magnitude(robot, ch, magnitude_m, magnitude_deg, "spikes")
    block = int(round(1.0 / fraction))
    rng = np.random.default_rng(seed)
    margin = max(1, block // 10)
    starts = np.arange(0, N - block + 1, block)
    rows = starts + rng.integers(margin, block - margin, starts.size)
    sign = rng.choice([-1.0, 1.0], rows.size)
    Z[rows, ch] += sign * mag
    mask = np.zeros(N, dtype=bool)
    mask[rows] = True
    return Fault(f"spikes_{channel}", t, Z, mask, (channel,), [(int(r), int(r) + 1) for r in rows],
                 description=f"{rows.size} spikes of +-{magnitude_m if magnitude_deg is None else magnitude_deg}"
                             f" {'m' if magnitude_deg is None else 'deg'} on {channel}")


def spike(robot: Robot, t, Z, channel: str, row: int, *, magnitude_m: float | None = None,
          magnitude_deg: float | None = None) -> Fault:
    """One outlier of +magnitude on ``channel`` at ``row``."""
    t, Z = _inputs(robot, t, Z)
    ch = _channel(robot, channel)
    mag = _magnitude(robot, ch, magnitude_m, magnitude_deg, "spike")
    sl = _rows(Z.shape[0], row, 1, "spike")
    Z[sl, ch] += mag
    return Fault(f"spike_{channel}", t, Z, _mask(Z.shape[0], sl), (channel,), [(row, row + 1)],
                 description=f"one spike on {channel} at row {row}")


def stuck(robot: Robot, t, Z, channel: str, start: int, count: int) -> Fault:
    """``channel`` holds its last reading before ``start`` for ``count`` rows (a frozen encoder)."""
    t, Z = _inputs(robot, t, Z)
    ch = _channel(robot, channel)
    sl = _rows(Z.shape[0], start, count, "stuck")
    before = Z[:start, ch]
    finite = np.flatnonzero(np.isfinite(before))
    if finite.size == 0:
        raise ValueError(f"stuck: {channel} has no finite reading before row {start} to hold")
    Z[sl, ch] = before[finite[-1]]
    return Fault(f"stuck_{channel}", t, Z, _mask(Z.shape[0], sl), (channel,), [(sl.start, sl.stop)],
                 description=f"{channel} frozen for rows {sl.start}..{sl.stop - 1}")


def dead(robot: Robot, t, Z, channel: str, start: int, count: int, value: float = 0.0) -> Fault:
    """``channel`` reads ``value`` (SI; default 0) for ``count`` rows (a dead encoder)."""
    t, Z = _inputs(robot, t, Z)
    ch = _channel(robot, channel)
    sl = _rows(Z.shape[0], start, count, "dead")
    Z[sl, ch] = value
    return Fault(f"dead_{channel}", t, Z, _mask(Z.shape[0], sl), (channel,), [(sl.start, sl.stop)],
                 description=f"{channel} = {value} for rows {sl.start}..{sl.stop - 1}")


def slip(robot: Robot, t, Z, channel: str, start: int, offset_m: float = 0.02) -> Fault:
    """Cable ``channel`` slips on its drum at ``start``: from then on its length reads ``offset_m`` off."""
    t, Z = _inputs(robot, t, Z)
    ch = _channel(robot, channel)
    if robot.angle_channels[ch]:
        raise ValueError(f"slip: {channel} is not a cable length")
    sl = _rows(Z.shape[0], start, None, "slip")
    Z[sl, ch] += offset_m
    return Fault(f"slip_{channel}", t, Z, _mask(Z.shape[0], sl), (channel,), [(sl.start, sl.stop)],
                 description=f"{channel} off by {offset_m} m from row {start}")


def nan_runs(robot: Robot, t, Z, channels, *, runs: int = 10, length: int = 50, seed: int = 0) -> Fault:
    """``runs`` runs of ``length`` missing readings, each on one channel drawn from ``channels``,
    in separate blocks of the log (so runs do not overlap)."""
    t, Z = _inputs(robot, t, Z)
    N = Z.shape[0]
    idx = [_channel(robot, c) for c in channels]
    block = N // runs
    if runs < 1 or length < 1 or block < length + 2:
        raise ValueError(f"nan_runs: {runs} runs of {length} rows do not fit in {N} rows")
    rng = np.random.default_rng(seed)
    mask = np.zeros(N, dtype=bool)
    events, hit = [], set()
    for b in range(runs):
        s = b * block + int(rng.integers(1, block - length))
        c = idx[int(rng.integers(len(idx)))]
        Z[s:s + length, c] = np.nan
        mask[s:s + length] = True
        events.append((s, s + length))
        hit.add(robot.channel_names[c])
    return Fault("nan_runs", t, Z, mask, tuple(sorted(hit)), events,
                 description=f"{runs} runs of {length} NaN readings on {sorted(hit)}")


def gap(robot: Robot, t, Z, start: int, duration_s: float = 50.0, *, drop: bool = False) -> Fault:
    """No data for ``duration_s`` from row ``start``: every reading NaN (the logger kept its rows),
    or, with ``drop``, the rows removed (a jump in ``t``; ``keep`` lists the kept input rows and
    ``rows`` marks the first row after the gap)."""
    t, Z = _inputs(robot, t, Z)
    N = Z.shape[0]
    _rows(N, start, 1, "gap")
    inside = (t >= t[start]) & (t < t[start] + duration_s)
    stop = int(np.flatnonzero(inside)[-1]) + 1
    if stop >= N:
        raise ValueError(f"gap: {duration_s} s from row {start} reaches the end of the log")
    if not drop:
        Z[inside] = np.nan
        return Fault("gap", t, Z, inside, tuple(robot.channel_names), [(start, stop)],
                     description=f"no readings for {duration_s} s (rows {start}..{stop - 1})")
    keep = np.flatnonzero(~inside)
    mask = np.zeros(keep.size, dtype=bool)
    mask[start] = True  # the first row after the gap, at the new index of input row ``stop``
    return Fault("gap_dropped", t[keep], Z[keep], mask, tuple(robot.channel_names), [(start, start + 1)],
                 keep=keep, description=f"{stop - start} rows ({duration_s} s) removed from row {start}")


def wrong_units(robot: Robot, t, Z, *, lengths: str | None = None, angles: str | None = None,
                time: str | None = None) -> Fault:
    """The log in a wrong unit: lengths in ``mm``/``cm``, angles in ``deg``, times in ``ms``/``us``."""
    t, Z = _inputs(robot, t, Z)
    parts = []
    chans: list[str] = []
    is_angle = robot.angle_channels
    if lengths is not None:
        if lengths not in LENGTH_UNITS:
            raise ValueError(f"lengths: unknown unit {lengths!r}; use one of {list(LENGTH_UNITS)}")
        Z[:, ~is_angle] *= LENGTH_UNITS[lengths]
        parts.append(f"lengths in {lengths}")
        chans += [c for c, a in zip(robot.channel_names, is_angle) if not a]
    if angles is not None:
        if angles not in ANGLE_UNITS:
            raise ValueError(f"angles: unknown unit {angles!r}; use one of {list(ANGLE_UNITS)}")
        Z[:, is_angle] *= ANGLE_UNITS[angles]
        parts.append(f"angles in {angles}")
        chans += [c for c, a in zip(robot.channel_names, is_angle) if a]
    if time is not None:
        if time not in TIME_UNITS:
            raise ValueError(f"time: unknown unit {time!r}; use one of {list(TIME_UNITS)}")
        t = t * TIME_UNITS[time]
        parts.append(f"time in {time}")
    if not parts:
        raise ValueError("wrong_units: give lengths, angles or time")
    N = Z.shape[0]
    return Fault("units_" + "_".join(u for u in (lengths, angles, time) if u), t, Z, np.ones(N, dtype=bool),
                 tuple(chans), [(0, N)], description=", ".join(parts))


def jump_trajectory(trajectory, row: int, offset_m=(0.25, 0.0, 0.0)):
    """The commanded path with its position offset by ``offset_m`` (m, world x, y, z) from ``row`` on."""
    from cablepose.sim.trajectories import Trajectory

    c = np.array(trajectory.controlled, dtype=float)
    _rows(c.shape[0], row, 1, "jump")
    c[row:, :3] += np.asarray(offset_m, dtype=float)
    desc = dict(trajectory.description)
    desc["jump"] = {"row": int(row), "offset_m": [float(v) for v in offset_m]}
    return Trajectory(np.array(trajectory.t, dtype=float), c, desc)


def jump(robot: Robot, trajectory, errors, seed: int, row: int, offset_m=(0.25, 0.0, 0.0)) -> Fault:
    """The platform jumps by ``offset_m`` at ``row`` (e.g. a knock): the path is offset and
    re-simulated with the same errors and seed, so truth and readings both jump."""
    from cablepose.sim.simulate import simulate

    sim = simulate(robot, jump_trajectory(trajectory, row, offset_m), errors, seed=seed)
    mask = np.zeros(len(sim), dtype=bool)
    mask[row] = True
    return Fault("jump", sim.t, sim.measurements, mask, (), [(row, row + 1)], truth=sim.truth,
                 description=f"platform jump of {np.linalg.norm(offset_m):.3g} m at row {row}")
