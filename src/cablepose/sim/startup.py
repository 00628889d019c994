"""A simulated start-up session: relative encoders and a few static poses after power-on.

The lab's procedure: the winch and pulley encoders count from zero at power-on, so the log's
lengths and swivel angles are increments from the unknown power-on pose; the platform is then
driven point to point through K distinct static poses (a dwell at each) and logged at a low
rate. :func:`startup_session` simulates that with the quasi-static simulator
(:func:`cablepose.sim.simulate.simulate`): the poses of :func:`startup_poses`, a trapezoidal
motion between them, the error models, and the length and swivel channels made relative to the
power-on reading (the first row's error-free reading: a counter reads exactly zero at power-on).

The log's calibration truth (``metadata["calibration_truth"]``) then holds the offsets the
start-up calibration must find: measured = model + offset, so the length offset is the error
model's offset minus the power-on length, the swivel offset likewise (wrapped), SI units.
"""

from __future__ import annotations

import numpy as np

from cablepose.models.robot import Robot
from cablepose.models.rotations import wrap_angle
from cablepose.sim.errors import ErrorConfig
from cablepose.sim.simulate import Simulation, simulate
from cablepose.sim.trajectories import Trajectory, trapezoidal_profile, workspace_center
from cablepose.solvers.plausibility import workspace_box

__all__ = ["startup_poses", "startup_trajectory", "startup_session", "relative_readings"]


def startup_poses(robot: Robot, k: int, fraction: float = 0.3, yaw_deg: float = 0.0) -> np.ndarray:
    """K static set-points (K, 4: x, y, z (m), yaw (rad)) of a start-up session.

    The first is the workspace centre (the power-on / home pose). K = 8: the centre and seven
    corners of a box of ``fraction`` of the workspace (the corner nearest to the centre's
    direction of travel left out); K = 27: the 3 x 3 x 3 grid of that box (centre first). Other
    K: the first K of the grid in that order, nearest the centre first. Yaw alternates
    +-``yaw_deg`` (0 at the centre; default 0: the prototype's statics leave a cable slack at
    any commanded yaw of 5 deg or more on this box). At ``fraction`` 0.3 four of the 27 poses
    hold a cable below 30 N (the swivel stiction band of SPEC section 10), at 0.2 none."""
    if not (isinstance(k, (int, np.integer)) and 2 <= k <= 27):
        raise ValueError(f"k: expected 2..27 static poses, got {k!r}")
    box = workspace_box(robot)
    c = workspace_center(robot)
    half = 0.5 * fraction * (box[1] - box[0])
    if k == 8:
        unit = np.array([[0, 0, 0]] + [[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)][1:],
                        dtype=float)
    else:
        grid = np.array([[sx, sy, sz] for sx in (-1, 0, 1) for sy in (-1, 0, 1) for sz in (-1, 0, 1)], dtype=float)
        order = np.argsort(np.linalg.norm(grid, axis=1), kind="stable")
        unit = grid[order][:k]
    xyz = c + unit * half
    yaw = np.deg2rad(yaw_deg) * np.where(np.arange(k) % 2 == 1, 1.0, -1.0)
    yaw[0] = 0.0
    return np.column_stack([xyz, yaw])


def startup_trajectory(robot: Robot, k: int, rate_hz: float = 10.0, dwell_s: float = 2.0, speed_mps: float = 0.1,
                       accel_mps2: float = 0.5, fraction: float = 0.3) -> Trajectory:
    """Point-to-point motion through :func:`startup_poses` with a stop of ``dwell_s`` at each,
    logged at ``rate_hz`` (the lab logs start-up sessions at 10 Hz)."""
    P = startup_poses(robot, k, fraction)
    t, C = trapezoidal_profile(P[:, :3], speed_mps, accel_mps2, rate_hz, dwell_s, P[:, 3])
    return Trajectory(t, C, {"kind": "startup_session", "static_poses": int(k), "rate_hz": float(rate_hz),
                             "dwell_s": float(dwell_s), "speed_mps": speed_mps, "accel_mps2": accel_mps2,
                             "fraction": fraction, "robot": robot.name})


def relative_readings(robot: Robot, measurements: np.ndarray, power_on: np.ndarray) -> np.ndarray:
    """Lengths and swivel angles as increments from the power-on readings ``power_on`` (m, rad;
    2n values); the AHRS keeps its absolute attitude. A new array."""
    n = robot.n_cables
    Z = np.array(measurements, dtype=float)
    ref = np.asarray(power_on, dtype=float)
    Z[:, :n] -= ref[:n]
    Z[:, n:2 * n] = wrap_angle(Z[:, n:2 * n] - ref[n:2 * n])
    return Z


def startup_session(robot: Robot, k: int, errors: ErrorConfig | None, seed: int = 0, *, rate_hz: float = 10.0,
                    dwell_s: float = 2.0, fraction: float = 0.3, path_spacing_m: float = 0.005) -> Simulation:
    """Simulate a start-up session of ``k`` static poses with relative length and swivel
    encoders (see the module docstring). The metadata's ``calibration_truth`` gives the offsets
    of the relative log (``length_offsets_m``, ``swivel_offsets_rad``) and the power-on
    readings (``power_on_readings``); ``relative_encoders`` is True."""
    sim = simulate(robot, startup_trajectory(robot, k, rate_hz, dwell_s, fraction=fraction), errors, seed,
                   path_spacing_m=path_spacing_m)
    n = robot.n_cables
    ref = sim.clean[0, :2 * n].copy()
    if not np.all(np.isfinite(ref)):
        raise ValueError("startup_session: the power-on pose has no valid reading (statics did not converge)")
    Z = relative_readings(robot, sim.measurements, ref)
    meta = dict(sim.metadata)
    truth = dict(meta["calibration_truth"])
    truth["length_offsets_m"] = (np.asarray(truth["length_offsets_m"]) - ref[:n]).tolist()
    truth["swivel_offsets_rad"] = wrap_angle(np.asarray(truth["swivel_offsets_rad"]) - ref[n:]).tolist()
    truth["power_on_readings"] = ref.tolist()
    truth["convention"] = ("relative encoders: length and swivel readings are increments from the power-on reading; "
                           + truth["convention"])
    meta["calibration_truth"] = truth
    meta["relative_encoders"] = True
    return Simulation(sim.t, sim.truth, sim.tensions_n, sim.clean, Z, sim.statics, meta, sim.twist_body)
