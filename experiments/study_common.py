"""Shared pieces of the sensor-set study scripts (observability_maps, design_study,
consistency, rates_study): the sensor sets compared and the static workspace grid."""

from __future__ import annotations

import numpy as np

from cablepose.models.observability import channel_mask
from cablepose.models.robot import Robot
from cablepose.sim.statics import solve_statics
from cablepose.sim.trajectories import workspace_grid

# name -> (sensor letters, attitude angles used); "li-rp": li with roll and pitch only (an
# inclinometer, no compass), "sl+yaw": swivels, lengths and the yaw angle alone
SENSOR_SETS = {
    "sli": ("sli", ("roll", "pitch", "yaw")),
    "li": ("li", ("roll", "pitch", "yaw")),
    "sl": ("sl", ()),
    "si": ("si", ("roll", "pitch", "yaw")),
    "li-rp": ("li", ("roll", "pitch")),
    "sl+yaw": ("sl", ("yaw",)),
    "l": ("l", ()),
}


def set_mask(robot: Robot, name: str) -> np.ndarray:
    """Channel mask of a named sensor set of :data:`SENSOR_SETS`."""
    letters, att = SENSOR_SETS[name]
    if "i" in letters:
        return channel_mask(robot, letters, att)
    mask = channel_mask(robot, letters)
    n = robot.n_cables
    for k, a in enumerate(("roll", "pitch", "yaw")):
        mask[2 * n + k] = a in att
    return mask


# The static workspace used throughout: the controlled coordinates x, y in +-1.1 m, z from
# -0.4 to 1.3 m, yaw in +-2 deg (the prototype cannot hold a larger yaw: at 4 deg only
# 6 poses of the 10 cm grid at two heights keep every tension >= 10 N), kept where the statics converge with every tension in the
# robot file's bounds (10-200 N for the prototype).
XY_RANGE_M = (-1.1, 1.1)
Z_RANGE_M = (-0.4, 1.3)
YAW_DEG = (-2.0, -1.0, 0.0, 1.0, 2.0)


def static_workspace(robot: Robot, step_m: float = 0.1, z_m=None, yaw_deg=YAW_DEG):
    """(grid (G, 4) controlled x, y, z, yaw; xyz_rpy (G, 6) equilibrium poses; inside (G,) bool):
    the statics-consistent poses of the grid, ``inside`` where the statics converged with
    every tension within the robot's bounds."""
    xy = np.arange(XY_RANGE_M[0], XY_RANGE_M[1] + 1e-9, step_m)
    zs = np.arange(Z_RANGE_M[0], Z_RANGE_M[1] + 1e-9, step_m) if z_m is None else np.asarray(z_m, float)
    grid = workspace_grid(xy, xy, zs, np.deg2rad(np.asarray(yaw_deg, float)))
    st = solve_statics(robot, grid)
    return grid, st.xyz_rpy, st.in_workspace(robot)
