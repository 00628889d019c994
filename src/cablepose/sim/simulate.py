"""Simulate what the prototype would log: statics-consistent poses along a commanded path and
sensor readings with configurable errors (SPEC sections 5-7, 9)."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from cablepose import __version__
from cablepose.io.logs import log_frame, write_log
from cablepose.models.measurements import predict
from cablepose.models.robot import Robot
from cablepose.models.rotations import rotation_from_rpy
from cablepose.sim.errors import ErrorConfig, apply_errors
from cablepose.sim.statics import StaticsResult, solve_statics
from cablepose.sim.trajectories import Trajectory

__all__ = ["Simulation", "simulate", "simulation_frame", "save_simulation"]


@dataclass(frozen=True, eq=False)
class Simulation:
    t: np.ndarray  # (N,)
    truth: np.ndarray  # (N, 6) x, y, z, roll, pitch, yaw
    tensions_n: np.ndarray  # (N, n)
    clean: np.ndarray  # (N, m) model values at the truth
    measurements: np.ndarray  # (N, m) readings with errors (NaN = dropout)
    statics: StaticsResult
    metadata: dict

    def __len__(self) -> int:
        return int(self.t.size)


def simulate(robot: Robot, trajectory: Trajectory, errors: ErrorConfig | None, seed: int = 0,
             path_spacing_m: float = 0.005) -> Simulation:
    """Solve the statics along ``trajectory``, evaluate the models and add the errors.

    Samples whose statics did not converge (or whose geometry is invalid) carry NaN readings
    and are counted in the metadata; the run goes on.
    """
    st = solve_statics(robot, trajectory.controlled, path_spacing_m=path_spacing_m)
    X = st.xyz_rpy
    pred = predict(robot, rotation_from_rpy(X[:, 3:]), X[:, :3], jacobians=False)
    clean = pred.h.copy()
    bad = ~(st.converged & pred.valid.all(axis=1))
    clean[bad] = np.nan
    Z = apply_errors(robot, errors, trajectory.t, clean, st.tensions_n, seed)
    in_bounds = ((st.tensions_n >= robot.tension_min_n) & (st.tensions_n <= robot.tension_max_n)).all(axis=1)
    robot_text = Path(robot.source).read_text() if Path(robot.source).exists() else ""
    meta = {
        "cablepose_version": __version__,
        "robot_file": robot.source,
        "robot_name": robot.name,
        "robot_toml": robot_text,
        "robot_sha256": hashlib.sha256(robot_text.encode()).hexdigest(),
        "seed": int(seed),
        "errors_file": None if errors is None else errors.source,
        "errors": None if errors is None else errors.document,
        "trajectory": trajectory.description,
        "samples": int(trajectory.t.size),
        "statics_not_converged": int((~st.converged).sum()),
        "slack_samples": int(st.slack.sum()),
        "outside_tension_bounds": int((~in_bounds).sum()),
        "tension_bounds_n": [robot.tension_min_n, robot.tension_max_n],
    }
    return Simulation(trajectory.t, X, st.tensions_n, clean, Z, st, meta)


def simulation_frame(robot: Robot, sim: Simulation) -> pd.DataFrame:
    """The log table of SPEC section 9, plus ``statics_converged`` (1/0)."""
    frame = log_frame(robot, sim.t, sim.measurements, sim.tensions_n, sim.truth)
    frame["statics_converged"] = sim.statics.converged.astype(float)
    return frame


def save_simulation(robot: Robot, sim: Simulation, path) -> Path:
    """Write the log (CSV or Parquet) with the robot file, seed and error models recorded."""
    return write_log(path, simulation_frame(robot, sim), sim.metadata)
