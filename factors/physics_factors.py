"""GTSAM factors of the platform's physics on Pose3 (issue 21): the statics and dynamics factors.

:class:`StaticsFactor` is a thin wrapper over :func:`cablepose.models.statics.statics_residual`:
its error is the unit-noise statics residual (the gravity wrench per unit weight that the cable
directions at the pose cannot balance, projected on the null space of the whitened wrench
matrix, then one negative-tension penalty per cable), its Jacobian the model's analytic
Jacobian w.r.t. the Pose3 tangent [omega, v]. The noise (the robot file's centre-of-mass std
and declared model-error level, :func:`cablepose.models.statics.statics_sigmas`) is inside the
residual, so the factor's noise model is the unit one.

:class:`DynamicsFactor` wraps :func:`cablepose.models.dynamics.dynamics_residual` the same way
on two consecutive WNOA states (pose and body twist of samples k and k+1): Newton-Euler with the
tensions eliminated, for the smoothers (``cablepose.smoothing.physics``).

Follows the CustomFactor contract (GTSAM_NOTES): the callback uses ``this``, assigns a fresh
2-D array to ``H[0]`` and returns a 1-D array.
"""

from __future__ import annotations

import dataclasses
import functools

import gtsam
import numpy as np

from cablepose.models.dynamics import dynamics_residual, dynamics_rows
from cablepose.models.robot import Robot
from cablepose.models.statics import statics_residual, statics_rows

from .measurement_factors import InvalidGeometryError

__all__ = ["StaticsFactor", "DynamicsFactor"]


def _statics_error(robot: Robot, floor: float, s_pen, sigmas, com_axes, this: gtsam.CustomFactor,
                   values: gtsam.Values, H):
    keys = this.keys()
    pose = values.atPose3(keys[0])
    M = pose.matrix()
    if com_axes:  # the shared centre-of-mass offset (platform frame), its components com_axes
        offset = np.zeros(3)
        offset[list(com_axes)] = values.atVector(keys[1])
        robot = dataclasses.replace(robot, center_of_mass_m=robot.center_of_mass_m + offset)
    res = statics_residual(robot, M[None, :3, :3], M[None, :3, 3], jacobians=H is not None,
                           tension_floor_n=floor, penalty_std_n=s_pen, sigmas=sigmas,
                           com_jacobian=bool(com_axes) and H is not None)
    if not res.valid[0]:
        raise InvalidGeometryError(f"statics undefined at pose {pose.translation()} (cable model invalid "
                                   "or the cable directions are degenerate)")
    if H is not None:
        H[0] = np.ascontiguousarray(res.jacobian[0])
        if com_axes:
            H[1] = np.ascontiguousarray(res.com_jacobian[0][:, list(com_axes)])
    return res.residual[0].copy()


class StaticsFactor(gtsam.CustomFactor):
    """The equilibrium of one quasi-static sample on its Pose3 (6 + n unit-noise rows).

    ``tension_floor_n``: tensions below it are penalized (default 0 N), ``penalty_std_n``: the
    deficit counted as one std (default the force std). ``sigmas``: (6,) std per unit weight of
    the equilibrium rows at this sample (default the robot's
    :func:`~cablepose.models.statics.statics_sigmas`; ``statics="auto"`` passes the row's
    :func:`~cablepose.models.statics.statics_motion_sigmas`). ``com_key``: a Vector variable
    holding an offset of the robot file's centre of mass (platform frame) along ``com_axes``,
    shared by the statics rows of a whole log (a smoother's; the factor's second key).
    """

    def __init__(self, key: int, robot: Robot, tension_floor_n: float = 0.0, penalty_std_n: float | None = None,
                 sigmas=None, com_key: int | None = None, com_axes=(0, 1)):
        self.robot = robot
        self.sigmas = None if sigmas is None else np.asarray(sigmas, dtype=float).reshape(6)
        noise = gtsam.noiseModel.Unit.Create(statics_rows(robot))
        axes = tuple(int(a) for a in com_axes) if com_key is not None else ()
        super().__init__(noise, [key] if com_key is None else [key, com_key],
                         functools.partial(_statics_error, robot, float(tension_floor_n), penalty_std_n,
                                           self.sigmas, axes))

    def tensions_n(self, values: gtsam.Values) -> np.ndarray:
        """The weighted least-squares tensions (n,) at the factor's pose in ``values``."""
        M = values.atPose3(self.keys()[0]).matrix()
        return statics_residual(self.robot, M[None, :3, :3], M[None, :3, 3], jacobians=False,
                                sigmas=self.sigmas).tensions_n[0]


def _dynamics_error(robot: Robot, dt: float, floor: float, s_pen, sigmas, corr: float, this: gtsam.CustomFactor,
                    values: gtsam.Values, H):
    k = this.keys()
    M0 = values.atPose3(k[0]).matrix()
    M1 = values.atPose3(k[2]).matrix()
    w0 = values.atVector(k[1])
    w1 = values.atVector(k[3])
    if callable(sigmas):  # noise held by the caller (a smoother's solve), None: evaluate here
        sigmas = sigmas()
    res = dynamics_residual(robot, M0[None, :3, :3], M0[None, :3, 3], w0[None], M1[None, :3, :3], M1[None, :3, 3],
                            w1[None], dt, jacobians=H is not None, tension_floor_n=floor, penalty_std_n=s_pen,
                            sigmas=sigmas, correlation_s=corr)
    if not res.valid[0]:
        raise InvalidGeometryError(f"dynamics undefined between poses {M0[:3, 3]} and {M1[:3, 3]} (cable model "
                                   "invalid or the cable directions are degenerate)")
    if H is not None:
        for i in range(4):
            H[i] = np.ascontiguousarray(res.jacobians[i][0])
    return res.residual[0].copy()


class DynamicsFactor(gtsam.CustomFactor):
    """Newton-Euler between consecutive WNOA states k, k+1 (keys: pose_k, twist_k, pose_k+1,
    twist_k+1; 6 + n unit-noise rows), a thin wrapper over
    :func:`cablepose.models.dynamics.dynamics_residual`: the inertial and gravity wrench per unit
    weight that the cable directions cannot balance, then one negative-tension penalty per cable.

    ``dt_s``: the time between the states. ``sigmas`` (6,) or (6 + n,): the noise per unit weight
    (and each cable's tension-deficit std, N) to hold
    (default :func:`cablepose.models.dynamics.dynamics_sigmas` at the values the factor is
    evaluated at; held constant in the Jacobian), or a callable returning it or None (the
    smoothers hold the noise through a solve). ``correlation_s``: the model error's correlation
    time (``dynamics_residual``'s; the smoothers use
    :data:`cablepose.smoothing.physics.DYNAMICS_CORRELATION_S`).
    """

    def __init__(self, pose_key0: int, twist_key0: int, pose_key1: int, twist_key1: int, dt_s: float, robot: Robot,
                 tension_floor_n: float = 0.0, penalty_std_n: float | None = None, sigmas=None,
                 correlation_s: float = 0.0):
        if not (np.isfinite(dt_s) and dt_s > 0):
            raise ValueError(f"DynamicsFactor: dt_s must be finite and > 0, got {dt_s}")
        self.robot = robot
        sig = sigmas if sigmas is None or callable(sigmas) else np.asarray(sigmas, dtype=float).reshape(1, -1)
        noise = gtsam.noiseModel.Unit.Create(dynamics_rows(robot))
        super().__init__(noise, [pose_key0, twist_key0, pose_key1, twist_key1],
                         functools.partial(_dynamics_error, robot, float(dt_s), float(tension_floor_n), penalty_std_n,
                                           sig, float(correlation_s)))
