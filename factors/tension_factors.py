"""GTSAM factor of the measured cable tensions on Pose3 (issue 21).

:class:`TensionFactor` is a thin wrapper over
:func:`cablepose.models.tension_balance.tension_balance`: its error is the unit-noise wrench
balance L^-1 (W tau + w_g) of one quasi-static sample with its measured tensions tau (SPEC
section 6), its Jacobian the model's analytic Jacobian w.r.t. the Pose3 tangent [omega, v]
with the whitening L^-1 held (given at construction, or evaluated at the values the factor is
evaluated at). The noise (the readings' std through W, the robot file's mass, centre-of-mass
and model-error stds) is inside the residual, so the factor's noise model is the unit one.

Follows the CustomFactor contract (GTSAM_NOTES): the callback uses ``this``, assigns a fresh
2-D array to ``H[0]`` and returns a 1-D array.
"""

from __future__ import annotations

import functools

import gtsam
import numpy as np

from cablepose.models.robot import Robot
from cablepose.models.tension_balance import TENSION_ROWS, tension_balance

from .measurement_factors import InvalidGeometryError

__all__ = ["TensionFactor"]


def _tension_error(robot: Robot, tau: np.ndarray, std, whitening, this: gtsam.CustomFactor, values: gtsam.Values, H):
    pose = values.atPose3(this.keys()[0])
    M = pose.matrix()
    res = tension_balance(robot, M[None, :3, :3], M[None, :3, 3], tau[None], std, jacobians=H is not None,
                          whitening=whitening)
    if not res.valid[0]:
        raise InvalidGeometryError(f"tension balance undefined at pose {pose.translation()} (cable model invalid "
                                   "or a tension missing)")
    if H is not None:
        H[0] = np.ascontiguousarray(res.jacobian[0])
    return res.residual[0].copy()


class TensionFactor(gtsam.CustomFactor):
    """The wrench balance of one quasi-static sample with measured tensions ``tensions_n`` (n,)
    N on its Pose3 (6 unit-noise rows). ``tension_std_n`` (n,): the readings' std (default the
    robot file's ``[tensions] std_n``); ``whitening`` (6, 6): L^-1 held (default: evaluated at
    each evaluation's pose, held in the Jacobian); ``cauchy_k``: a Cauchy loss on the error's norm
    (GTSAM's ``mEstimator.Cauchy``; None: none)."""

    def __init__(self, key: int, robot: Robot, tensions_n, tension_std_n=None, whitening=None,
                 cauchy_k: float | None = None):
        tau = np.asarray(tensions_n, dtype=float).reshape(robot.n_cables)
        if not np.isfinite(tau).all():
            raise ValueError(f"TensionFactor: every tension must be finite, got {tau.tolist()}")
        self.robot = robot
        std = None if tension_std_n is None else np.asarray(tension_std_n, dtype=float).reshape(robot.n_cables)
        wh = None if whitening is None else np.asarray(whitening, dtype=float).reshape(1, 6, 6)
        noise = gtsam.noiseModel.Unit.Create(TENSION_ROWS)
        if cauchy_k is not None:
            noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Cauchy.Create(float(cauchy_k)), noise)
        super().__init__(noise, [key],
                         functools.partial(_tension_error, robot, tau, std, wh))
