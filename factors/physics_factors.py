"""GTSAM factors of the platform's physics on Pose3 (issue 21): the statics factor.

:class:`StaticsFactor` is a thin wrapper over :func:`cablepose.models.statics.statics_residual`:
its error is the unit-noise statics residual (the gravity wrench per unit weight that the cable
directions at the pose cannot balance, projected on the null space of the whitened wrench
matrix, then one negative-tension penalty per cable), its Jacobian the model's analytic
Jacobian w.r.t. the Pose3 tangent [omega, v]. The noise (the robot file's centre-of-mass std
and declared model-error level, :func:`cablepose.models.statics.statics_sigmas`) is inside the
residual, so the factor's noise model is the unit one.

Follows the CustomFactor contract (GTSAM_NOTES): the callback uses ``this``, assigns a fresh
2-D array to ``H[0]`` and returns a 1-D array.
"""

from __future__ import annotations

import functools

import gtsam
import numpy as np

from cablepose.models.robot import Robot
from cablepose.models.statics import statics_residual, statics_rows

from .measurement_factors import InvalidGeometryError

__all__ = ["StaticsFactor"]


def _statics_error(robot: Robot, floor: float, s_pen, this: gtsam.CustomFactor, values: gtsam.Values, H):
    pose = values.atPose3(this.keys()[0])
    M = pose.matrix()
    res = statics_residual(robot, M[None, :3, :3], M[None, :3, 3], jacobians=H is not None,
                           tension_floor_n=floor, penalty_std_n=s_pen)
    if not res.valid[0]:
        raise InvalidGeometryError(f"statics undefined at pose {pose.translation()} (cable model invalid "
                                   "or the cable directions are degenerate)")
    if H is not None:
        H[0] = np.ascontiguousarray(res.jacobian[0])
    return res.residual[0].copy()


class StaticsFactor(gtsam.CustomFactor):
    """The equilibrium of one quasi-static sample on its Pose3 (6 + n unit-noise rows).

    ``tension_floor_n``: tensions below it are penalized (default 0 N), ``penalty_std_n``: the
    deficit counted as one std (default the robot's ``statics_force_std_n``).
    """

    def __init__(self, key: int, robot: Robot, tension_floor_n: float = 0.0, penalty_std_n: float | None = None):
        self.robot = robot
        noise = gtsam.noiseModel.Unit.Create(statics_rows(robot))
        super().__init__(noise, [key], functools.partial(_statics_error, robot, float(tension_floor_n), penalty_std_n))

    def tensions_n(self, values: gtsam.Values) -> np.ndarray:
        """The weighted least-squares tensions (n,) at the factor's pose in ``values``."""
        M = values.atPose3(self.keys()[0]).matrix()
        return statics_residual(self.robot, M[None, :3, :3], M[None, :3, 3], jacobians=False).tensions_n[0]
