"""Commanded paths of the controlled coordinates: the paper's raster (eq. 18), waypoint files
and a workspace grid.

A path is sampled at constant speed along straight segments between waypoints. Every
function returns times ``t`` (s) and the commanded coordinates ``(N, 4)`` = x, y, z, yaw
(m, rad); :func:`robot_controlled` maps them onto any robot's controlled coordinates (x, y, z
for 3 cables, all six with roll = pitch = 0 for 6 or more). :func:`workspace_raster` is the
eq. 18 raster scaled into any robot's workspace box.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from cablepose.errors import LogFormatError
from cablepose.solvers.plausibility import workspace_box

__all__ = ["Trajectory", "paper_setpoints", "polyline", "paper_trajectory", "waypoints_from_csv", "workspace_grid",
           "trapezoidal_profile", "driven_paper_trajectory", "read_waypoints", "robot_controlled",
           "workspace_raster", "workspace_setpoints", "workspace_center", "COMMANDED"]

#: The coordinates a trajectory commands, in column order.
COMMANDED = ("x", "y", "z", "yaw")


@dataclass(frozen=True, eq=False)
class Trajectory:
    t: np.ndarray  # (N,) s
    controlled: np.ndarray  # (N, 4) x, y, z (m), yaw (rad)
    description: dict

    def __len__(self) -> int:
        return int(self.t.size)


def robot_controlled(robot, commanded) -> np.ndarray:
    """The commanded x, y, z, yaw (N, 4) as ``robot.controlled_coordinates`` (N, k): a coordinate
    the path does not command (roll, pitch of a robot with 5 or more cables) is held at 0, a
    commanded one the robot does not control (yaw of a 3-cable robot) follows from statics."""
    C = np.atleast_2d(np.asarray(commanded, dtype=float))
    if C.shape[1] != len(COMMANDED):
        raise ValueError(f"commanded: expected columns {COMMANDED}, got {C.shape[1]}")
    cols = [C[:, COMMANDED.index(c)] if c in COMMANDED else np.zeros(C.shape[0])
            for c in robot.controlled_coordinates]
    return np.stack(cols, axis=1)


def workspace_setpoints(robot, fraction: float = 0.3, z_fraction: float = 0.5) -> np.ndarray:
    """The 66 eq. 18 set-points (66, 3) scaled to ``fraction`` of the robot's workspace box in
    x and y, centred below the exit points' centroid, the three heights over the middle
    ``z_fraction`` of the box in z (see :func:`workspace_raster`)."""
    box = workspace_box(robot)
    P = paper_setpoints()
    lo, hi = P.min(axis=0), P.max(axis=0)
    unit = (P - (lo + hi) / 2) / np.where(hi > lo, hi - lo, 1.0)  # in [-0.5, 0.5]
    c, size = workspace_center(robot), box[1] - box[0]
    return c + unit * size * np.array([fraction, fraction, z_fraction])


def workspace_center(robot) -> np.ndarray:
    """(3,) below the exit points' centroid (x, y), at the middle of the workspace box (z)."""
    c = workspace_box(robot).mean(axis=0)
    c[:2] = np.asarray(robot.entry_points_m)[:, :2].mean(axis=0)
    return c


def workspace_raster(robot, rate_hz: float = 100.0, speed_mps: float = 0.05, fraction: float = 0.3,
                     z_fraction: float = 0.5, duration_s: float | None = None) -> Trajectory:
    """The eq. 18 raster scaled into any robot's workspace (:func:`workspace_setpoints`), yaw 0,
    at ``speed_mps``: any robot's quasi-static test path. ``fraction`` 0.3 keeps every shipped
    robot's statics inside its tension limits."""
    W = workspace_setpoints(robot, fraction, z_fraction)
    t, C = polyline(W, speed_mps, rate_hz, 0.0, duration_s=duration_s)
    return Trajectory(t, C, {"kind": "workspace_raster", "rate_hz": float(rate_hz), "speed_mps": speed_mps,
                             "fraction": fraction, "z_fraction": z_fraction, "robot": robot.name})


def paper_setpoints() -> np.ndarray:
    """The 66 set-points of eq. 18 (m), (66, 3)."""
    i = np.arange(66)
    f22 = np.floor(i / 22)
    x = (-1.0) ** f22 * (0.5 - 0.1 * np.floor(i / 2)) - 1.1 * f22 + 4.4 * np.floor(i / 44)
    y = (-1.0) ** np.floor((i + 3) / 2) * 0.5
    z = 0.25 * (1 + f22)
    return np.stack([x, y, z], axis=1)


def polyline(waypoints, speed_mps: float, rate_hz: float, yaw_rad=0.0,
             duration_s: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Sample straight segments between waypoints (K, 3) at constant speed, t in [0, length/speed).

    ``yaw_rad``: a constant, or one value per waypoint (interpolated along the arc length).
    ``duration_s``: keep only t <= duration_s (without sampling the rest of the path).
    """
    W = np.asarray(waypoints, dtype=float)
    if W.ndim != 2 or W.shape[1] != 3 or W.shape[0] < 2:
        raise ValueError(f"waypoints: expected (K >= 2, 3), got {W.shape}")
    if not (speed_mps > 0 and rate_hz > 0):
        raise ValueError(f"speed_mps and rate_hz must be > 0, got {speed_mps}, {rate_hz}")
    seg = np.linalg.norm(np.diff(W, axis=0), axis=1)
    s_way = np.concatenate([[0.0], np.cumsum(seg)])
    duration = s_way[-1] / speed_mps
    count = int(np.ceil(duration * rate_hz - 1e-9))
    if duration_s is not None:
        count = min(count, int(np.floor(duration_s * rate_hz + 1e-9)) + 1)
    t = np.arange(count) / rate_hz
    s = t * speed_mps
    xyz = np.stack([np.interp(s, s_way, W[:, k]) for k in range(3)], axis=1)
    yaw = np.broadcast_to(np.asarray(yaw_rad, dtype=float), (W.shape[0],))
    return t, np.column_stack([xyz, np.interp(s, s_way, yaw)])


def paper_trajectory(rate_hz: float = 100.0, speed_mps: float = 0.01, samples: int | None = None,
                     yaw_rad: float = 0.0, duration_s: float | None = None) -> Trajectory:
    """The eq. 18 raster at ``speed_mps`` (default 1 cm/s): 36.5 m, 3650 s, 365,000 samples at
    100 Hz. ``samples`` instead sets the rate so that the path has exactly that many samples
    (the paper's N = 73,891 is ``samples=73891``). ``duration_s``: only the first part of the
    path, t <= duration_s."""
    W = paper_setpoints()
    if samples is not None:
        length = np.linalg.norm(np.diff(W, axis=0), axis=1).sum()
        rate_hz = samples / (length / speed_mps)
    t, c = polyline(W, speed_mps, rate_hz, yaw_rad, duration_s=duration_s)
    if samples is not None:
        t, c = t[:samples], c[:samples]
    desc = {"kind": "paper_eq18", "rate_hz": float(rate_hz), "speed_mps": speed_mps, "yaw_rad": yaw_rad}
    if duration_s is not None:
        desc["duration_s"] = float(t[-1])
    return Trajectory(t, c, desc)


def waypoints_from_csv(path, speed_mps: float = 0.01, rate_hz: float = 100.0) -> Trajectory:
    """Waypoints from a CSV with columns x, y, z (m) and optionally yaw (rad)."""
    W, yaw = read_waypoints(path)
    t, c = polyline(W, speed_mps, rate_hz, yaw)
    return Trajectory(t, c, {"kind": "waypoints", "file": str(path), "rate_hz": rate_hz, "speed_mps": speed_mps})


def read_waypoints(path) -> tuple[np.ndarray, np.ndarray | float]:
    """Waypoints (K, 3) and yaw (K,) or 0.0 from a CSV with columns x, y, z (m) and optionally
    yaw (rad); a bad cell is named by file line and column."""
    path = Path(path)
    try:
        df = pd.read_csv(path)
    except Exception as exc:
        raise LogFormatError(f"{path}: cannot read waypoints: {exc}") from None
    missing = [c for c in ("x", "y", "z") if c not in df.columns]
    if missing:
        raise LogFormatError(f"{path}: waypoint file needs columns x, y, z (m); missing {missing}")
    cols = ["x", "y", "z"] + (["yaw"] if "yaw" in df.columns else [])
    vals = df[cols].apply(pd.to_numeric, errors="coerce")
    bad = vals.isna().any(axis=1).to_numpy()
    if bad.any():
        row = int(np.flatnonzero(bad)[0])
        col = vals.columns[vals.iloc[row].isna().to_numpy()][0]
        raise LogFormatError(f"{path}: line {row + 2}, column '{col}': not a number")
    W = vals[["x", "y", "z"]].to_numpy()
    yaw = vals["yaw"].to_numpy() if "yaw" in vals else 0.0
    return W, yaw


def workspace_grid(x_m, y_m, z_m, yaw_rad=(0.0,)) -> np.ndarray:
    """All combinations of the given coordinate values: (N, 4) controlled coordinates."""
    g = np.meshgrid(np.asarray(x_m, float), np.asarray(y_m, float), np.asarray(z_m, float),
                    np.asarray(yaw_rad, float), indexing="ij")
    return np.stack([a.ravel() for a in g], axis=1)


def trapezoidal_profile(waypoints, speed_mps: float, accel_mps2: float, rate_hz: float, dwell_s: float = 0.0,
                        yaw_rad=0.0) -> tuple[np.ndarray, np.ndarray]:
    """Point-to-point motion through waypoints (K, 3) with a trapezoidal velocity profile on
    every segment: accelerate at ``accel_mps2`` to ``speed_mps``, cruise, decelerate to a stop
    at the next waypoint (a triangle when the segment is too short to reach the speed), then
    wait ``dwell_s``. Starts with a dwell at the first waypoint. Returns times t (s) at
    ``rate_hz`` and the controlled coordinates (N, 4) x, y, z, yaw; ``yaw_rad``: a constant or
    one value per waypoint (interpolated along each segment)."""
    W = np.asarray(waypoints, dtype=float)
    if W.ndim != 2 or W.shape[1] != 3 or W.shape[0] < 2:
        raise ValueError(f"waypoints: expected (K >= 2, 3), got {W.shape}")
    for name, v in (("speed_mps", speed_mps), ("accel_mps2", accel_mps2), ("rate_hz", rate_hz)):
        if not (np.isfinite(v) and v > 0):
            raise ValueError(f"{name} must be finite and > 0, got {v}")
    if not (np.isfinite(dwell_s) and dwell_s >= 0):
        raise ValueError(f"dwell_s must be finite and >= 0, got {dwell_s}")
    yaw = np.broadcast_to(np.asarray(yaw_rad, dtype=float), (W.shape[0],))
    seg = np.linalg.norm(np.diff(W, axis=0), axis=1)
    # per segment: acceleration time, peak speed, cruise time
    v_peak = np.minimum(speed_mps, np.sqrt(seg * accel_mps2))
    t_acc = v_peak / accel_mps2
    t_cru = np.where(v_peak > 0, (seg - v_peak * t_acc) / np.where(v_peak > 0, v_peak, 1.0), 0.0)
    t_seg = 2 * t_acc + t_cru
    starts = dwell_s + np.concatenate([[0.0], np.cumsum(t_seg + dwell_s)[:-1]])
    total = starts[-1] + t_seg[-1] + dwell_s
    t = np.arange(int(np.floor(total * rate_hz + 1e-9)) + 1) / rate_hz
    k = np.clip(np.searchsorted(starts, t, side="right") - 1, 0, seg.size - 1)
    tau = np.clip(t - starts[k], 0.0, t_seg[k])  # time inside the segment (clipped: dwell)
    a, vp, ta, tc = accel_mps2, v_peak[k], t_acc[k], t_cru[k]
    s = np.where(tau < ta, 0.5 * a * tau**2,
                 np.where(tau < ta + tc, 0.5 * a * ta**2 + vp * (tau - ta),
                          seg[k] - 0.5 * a * np.maximum(t_seg[k] - tau, 0.0) ** 2))
    frac = np.where(seg[k] > 0, s / np.where(seg[k] > 0, seg[k], 1.0), 1.0)
    before = t < starts[0]
    frac[before] = 0.0
    xyz = W[k] + frac[:, None] * (W[k + 1] - W[k])
    yw = yaw[k] + frac * (yaw[k + 1] - yaw[k])
    return t, np.column_stack([xyz, yw])


def driven_paper_trajectory(rate_hz: float = 100.0, speed_mps: float = 0.3, accel_mps2: float = 1.0,
                            dwell_s: float = 1.0, setpoints=None, yaw_rad: float = 0.0, points=None) -> Trajectory:
    """The eq. 18 set-points driven point to point with a trapezoidal velocity profile and a
    stop of ``dwell_s`` at each (the winches' motion; the platform's residual swings come from
    the dynamics). ``setpoints``: an index array or slice of the 66 set-points (decimated
    paths for short runs; default all). ``points``: other set-points (66, 3) in their place, e.g.
    :func:`workspace_setpoints` for any robot."""
    P = paper_setpoints() if points is None else np.asarray(points, dtype=float)
    if setpoints is not None:
        P = P[setpoints]
    t, c = trapezoidal_profile(P, speed_mps, accel_mps2, rate_hz, dwell_s, yaw_rad)
    return Trajectory(t, c, {"kind": "paper_eq18_driven", "rate_hz": float(rate_hz), "speed_mps": speed_mps,
                             "accel_mps2": accel_mps2, "dwell_s": dwell_s, "setpoints": int(P.shape[0]),
                             "yaw_rad": yaw_rad, "profile": "trapezoidal, stop at every set-point"})
