"""Sensor streams of a simulated log: their own rates, per-stream latency and the AHRS
mounting rotation (issue 8 item 1, issue 9 item 6).

A log has one row per tick of its base clock (the simulation's output times ``t``). Three
streams fill its channels:
- ``lengths`` (l_1..l_n, the winch encoders), ``swivels`` (sigma_1..sigma_n, the pulley
  encoders) and ``attitude`` (roll, pitch, yaw of the AHRS).
- Rate: a stream at ``rate_hz`` samples at t_0 + j / rate_hz; its reading is written in the
  first row at or after each of those instants and the stream's channels are NaN in every
  other row. ``rate_hz=None`` (default) reports on every row. When the log rate is an integer
  multiple m of the stream rate the stream reports exactly on rows 0, m, 2m, ...
- Latency: a stream with latency d reports at row time t the true value at t - d (NaN while
  t - d is before the start of the simulated motion).
- AHRS mounting: the AHRS measures the attitude of its own frame,
  world_R_ahrs = world_R_platform @ platform_R_ahrs, with platform_R_ahrs =
  Rz(yaw) Ry(pitch) Rx(roll) of ``ahrs_mounting_rpy_rad`` (a fixed, small rotation); it
  reports roll, pitch, yaw of world_R_ahrs.

Every setting is recorded in the log metadata (:meth:`StreamConfig.metadata`) as the simulated
truth a calibration can be scored against.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from cablepose.models.measurements import predict
from cablepose.models.robot import Robot
from cablepose.models.rotations import rotation_from_rpy, rpy_from_rotation

__all__ = ["STREAMS", "Stream", "StreamConfig", "report_rows", "stream_readings", "apply_rates"]

STREAMS = ("lengths", "swivels", "attitude")

#: pose_fn(times (M,)) -> (world_R_platform (M, 3, 3), world_p_platform (M, 3)), NaN where unknown
PoseFunction = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]


@dataclass(frozen=True)
class Stream:
    """Rate (Hz; None = every row) and latency (s) of one sensor stream."""

    rate_hz: float | None = None
    latency_s: float = 0.0

    def __post_init__(self):
        if self.rate_hz is not None and not (np.isfinite(self.rate_hz) and self.rate_hz > 0):
            raise ValueError(f"stream rate_hz must be finite and > 0 (or None for every row), got {self.rate_hz}")
        if not (np.isfinite(self.latency_s) and self.latency_s >= 0):
            raise ValueError(f"stream latency_s must be finite and >= 0, got {self.latency_s}")


@dataclass(frozen=True)
class StreamConfig:
    """The three streams and the AHRS mounting rotation (rad)."""

    lengths: Stream = field(default_factory=Stream)
    swivels: Stream = field(default_factory=Stream)
    attitude: Stream = field(default_factory=Stream)
    ahrs_mounting_rpy_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self):
        m = np.asarray(self.ahrs_mounting_rpy_rad, dtype=float)
        if m.shape != (3,) or not np.all(np.isfinite(m)):
            raise ValueError(f"ahrs_mounting_rpy_rad: expected 3 finite angles, got {self.ahrs_mounting_rpy_rad!r}")
        object.__setattr__(self, "ahrs_mounting_rpy_rad", tuple(float(v) for v in m))

    def stream(self, name: str) -> Stream:
        return getattr(self, name)

    @property
    def is_identity(self) -> bool:
        """Every stream on every row, no latency, no mounting rotation."""
        return all(self.stream(s) == Stream() for s in STREAMS) and not any(self.ahrs_mounting_rpy_rad)

    @property
    def platform_R_ahrs(self) -> np.ndarray:
        return rotation_from_rpy(np.asarray(self.ahrs_mounting_rpy_rad))

    def metadata(self) -> dict:
        """JSON-able record of the settings (the simulated truth of latencies and mounting)."""
        out = {name: {"rate_hz": self.stream(name).rate_hz, "latency_s": self.stream(name).latency_s}
               for name in STREAMS}
        out["ahrs_mounting_rpy_rad"] = list(self.ahrs_mounting_rpy_rad)
        out["ahrs_mounting_convention"] = ("world_R_ahrs = world_R_platform @ platform_R_ahrs, platform_R_ahrs = "
                                           "Rz(yaw) Ry(pitch) Rx(roll) of ahrs_mounting_rpy_rad")
        out["latency_convention"] = "a stream with latency d reports at row time t the true value at t - d"
        return out


def _channels(robot: Robot, name: str) -> slice:
    return robot.channel_slices()[{"lengths": "l", "swivels": "s", "attitude": "i"}[name]]


def report_rows(t, rate_hz: float | None) -> np.ndarray:
    """Boolean mask of the rows (times ``t``) on which a stream at ``rate_hz`` reports: the
    first row at or after each stream instant t_0 + j / rate_hz (every row for None)."""
    t = np.asarray(t, dtype=float)
    if rate_hz is None or t.size == 0:
        return np.ones(t.size, dtype=bool)
    # stream ticks completed by each row; tolerance for floating-point row times
    j = np.floor((t - t[0]) * rate_hz + 1e-6)
    return np.r_[True, np.diff(j) > 0]


def stream_readings(robot: Robot, t, config: StreamConfig, pose_fn: PoseFunction,
                    clean_at_t: np.ndarray | None = None, pose_at_t=None, lengths_fn=None) -> np.ndarray:
    """Error-free readings (N, m) of every stream at the row times ``t``: each stream's
    channels from the true pose at t - latency (``pose_fn``), the attitude through the AHRS
    mounting. Every row is filled (rates are applied later by :func:`apply_rates`, after the
    error models). ``clean_at_t``: the model values at ``t`` if already known (reused for
    streams with zero latency when there is no mounting rotation); ``pose_at_t``: the true
    (world_R_platform, world_p_platform) at ``t`` if already known (used for zero latency);
    ``lengths_fn``: times -> (N, n) the lengths the encoders read where they differ from the
    model at the pose (a slack cable's paid-out length; NaN elsewhere), for a delayed length
    stream (``clean_at_t`` already holds them at ``t``)."""
    t = np.asarray(t, dtype=float)
    out = np.full((t.size, robot.n_channels), np.nan)
    cache: dict[float, np.ndarray] = {}
    poses: dict[float, tuple] = {} if pose_at_t is None else {0.0: pose_at_t}

    def pose(d: float):
        if d not in poses:
            poses[d] = pose_fn(t - d)
        return poses[d]

    for name in STREAMS:
        st = config.stream(name)
        sl = _channels(robot, name)
        mounted = name == "attitude" and any(config.ahrs_mounting_rpy_rad)
        if st.latency_s == 0.0 and clean_at_t is not None and not mounted:
            out[:, sl] = clean_at_t[:, sl]
            continue
        d = st.latency_s
        if name != "attitude" or not mounted:
            if d not in cache:
                R, p = pose(d)
                h = np.full((t.size, robot.n_channels), np.nan)
                ok = np.isfinite(p).all(axis=1) & np.isfinite(R).all(axis=(1, 2))
                if ok.any():
                    h[ok] = predict(robot, R[ok], p[ok], jacobians=False).h
                cache[d] = h
            out[:, sl] = cache[d][:, sl]
            if name == "lengths" and lengths_fn is not None:
                paid = np.asarray(lengths_fn(t - d), dtype=float)
                out[:, sl] = np.where(np.isfinite(paid), paid, out[:, sl])
        else:
            R, _ = pose(d)
            ok = np.isfinite(R).all(axis=(1, 2))
            att = np.full((t.size, 3), np.nan)
            att[ok] = rpy_from_rotation(R[ok] @ config.platform_R_ahrs)
            out[:, sl] = att
    return out


def apply_rates(robot: Robot, t, readings: np.ndarray, config: StreamConfig) -> np.ndarray:
    """A copy of ``readings`` with each stream's channels NaN on the rows it does not report."""
    Z = np.array(readings, dtype=float)
    for name in STREAMS:
        rows = report_rows(t, config.stream(name).rate_hz)
        Z[~rows, _channels(robot, name)] = np.nan
    return Z
