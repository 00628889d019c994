"""The measurement function h(zeta) and residuals r = h(zeta) - z (paper eqs. 4-6).

Channel order (SPEC section 3, eqs. 4-5 with theta restored): l_1..l_n, sigma_1..sigma_n,
roll, pitch, yaw. A measurement vector uses NaN for a channel that is not available.
Sensor sets are strings of the letters ``s`` (swivel angles), ``l`` (cable lengths) and
``i`` (inclinometer/IMU attitude), e.g. ``"sli"``, ``"li"``. A robot's sensor sets follow from
what it has: ``s`` only with swivel pulleys (an anchor cable's swivel channel is never a sensor,
see :attr:`cablepose.models.robot.Robot.swivel_cables`).
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass

import gtsam
import numpy as np

from cablepose.errors import OptionError
from cablepose.models.kinematics import CHUNK, cable_kinematics
from cablepose.models.robot import Robot
from cablepose.models.rotations import rpy_from_rotation, rpy_jacobian, wrap_angle

__all__ = [
    "Prediction",
    "predict",
    "residuals",
    "sensor_mask",
    "measurable_channels",
    "robot_sensor_letters",
    "SENSOR_LETTERS",
    "PoseModelCache",
]

SENSOR_LETTERS = {"l": "cable lengths", "s": "swivel angles", "i": "inclinometer/IMU roll, pitch, yaw"}


@dataclass(frozen=True)
class Prediction:
    """h(zeta) at N poses: values (N, m), Jacobians (N, m, 6) w.r.t. [omega, v], valid (N, m)."""

    h: np.ndarray
    J: np.ndarray | None
    valid: np.ndarray


def predict(robot: Robot, world_R_platform, world_p_platform, jacobians: bool = True) -> Prediction:
    """Model values of every channel (eq. 4) at N poses, with Jacobians w.r.t. [omega, v].

    Cable channels are invalid where the cable model is (see ``cable_kinematics``); attitude
    channels are invalid at pitch = +-90 deg, where roll/yaw are undefined.
    """
    R = np.asarray(world_R_platform, dtype=float)
    p = np.asarray(world_p_platform, dtype=float)
    if R.ndim == 2:
        R, p = R[None], p.reshape(1, 3)
    N, n = R.shape[0], robot.n_cables
    m = 2 * n + 3
    h = np.empty((N, m))
    valid = np.empty((N, m), dtype=bool)
    J = np.zeros((N, m, 6)) if jacobians else None
    for s in range(0, N, CHUNK):
        e = min(N, s + CHUNK)
        kin = cable_kinematics(robot, R[s:e], p[s:e], jacobians)
        rpy = rpy_from_rotation(R[s:e])
        h[s:e, :n] = kin.length_m
        h[s:e, n : 2 * n] = kin.swivel_rad
        h[s:e, 2 * n :] = rpy
        valid[s:e, :n] = kin.valid
        valid[s:e, n : 2 * n] = kin.valid
        valid[s:e, 2 * n :] = (np.abs(np.cos(rpy[:, 1])) > 1e-9)[:, None]
        if jacobians:
            J[s:e, :n] = kin.d_length
            J[s:e, n : 2 * n] = kin.d_swivel
            J[s:e, 2 * n :, :3] = rpy_jacobian(rpy)
    return Prediction(h, J, valid)


def residuals(robot: Robot, h: np.ndarray, z: np.ndarray) -> np.ndarray:
    """r = h - z (eq. 6) with angle residuals wrapped to (-pi, pi]; NaN where z is missing."""
    r = np.asarray(h, dtype=float) - np.asarray(z, dtype=float)
    ang = robot.angle_channels
    r[..., ang] = wrap_angle(r[..., ang])
    return r


def robot_sensor_letters(robot: Robot) -> str:
    """The sensor letters a robot can have: ``"sli"`` with swivel pulleys, ``"li"`` without."""
    return "sli" if robot.has_swivels else "li"


def measurable_channels(robot: Robot) -> np.ndarray:
    """(m,) bool: channels a sensor can measure (every channel but an anchor cable's swivel)."""
    mask = np.ones(robot.n_channels, dtype=bool)
    mask[robot.channel_slices()["s"]] = robot.swivel_cables
    return mask


def sensor_mask(robot: Robot, sensors: str) -> np.ndarray:
    """Boolean channel mask of a sensor set such as ``"sli"``, ``"li"``, ``"sl"``, ``"si"``.

    ``s`` selects the swivel angles of the cables with a swivel pulley only; on a robot without
    any, ``s`` raises :class:`cablepose.errors.OptionError` naming the robot."""
    if not isinstance(sensors, str) or not sensors:
        raise OptionError(f"sensors: expected letters from 'sli', got {sensors!r}")
    unknown = sorted(set(sensors) - set(SENSOR_LETTERS))
    if unknown:
        raise OptionError(
            f"sensors: unknown letter(s) {unknown} in {sensors!r}; use s (swivel), l (lengths), i (IMU attitude)"
        )
    if "s" in sensors and not robot.has_swivels:
        raise OptionError(
            f"sensors {sensors!r}: robot '{robot.name}' ({robot.source}) has no swivel pulleys (its cables "
            f"1-{robot.n_cables} are plain anchors), so it has no swivel angles 's'; use letters from 'li'"
        )
    mask = np.zeros(robot.n_channels, dtype=bool)
    for letter, sl in robot.channel_slices().items():
        if letter in sensors:
            mask[sl] = True
    return mask & measurable_channels(robot)


class PoseModelCache:
    """h(T), its Jacobian and validity for single poses, cached for the last few poses.

    One model evaluation (all channels at once, through :func:`predict`) serves every factor
    of a sample that is linearized or evaluated at the same pose. The model output depends
    only on the robot and the pose, so the cache is exact (keyed on the pose's matrix bytes).

    ``kernel``: ``"numba"`` evaluates single poses with the compiled
    :func:`cablepose.solvers.kernels.pose_model` (equal to :func:`predict` to 1e-15, about 10x
    faster at N = 1), ``"numpy"`` with :func:`predict`; None (default): the class attribute
    ``default_kernel`` (None: numba when it is importable). :meth:`prefill` is always vectorized.
    """

    default_kernel: str | None = None

    def __init__(self, robot: Robot, size: int | None = 4, kernel: str | None = None):
        self.robot = robot
        self._size = size  # None: keep everything until clear()
        self._kernel = kernel
        self._model = None  # the single-pose function, chosen at the first evaluation
        self._store: OrderedDict[bytes, tuple[np.ndarray, np.ndarray, np.ndarray]] = OrderedDict()

    def evaluate(self, world_T_platform: gtsam.Pose3) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(h (m,), J (m, 6), valid (m,)) at one pose."""
        M = world_T_platform.matrix()
        key = M.tobytes()
        hit = self._store.get(key)
        if hit is not None:
            return hit
        if self._model is None:
            self._model = self._single_pose_model()
        out = self._model(M)
        for arr in out:
            arr.setflags(write=False)
        self._store[key] = out
        if self._size is not None and len(self._store) > self._size:
            self._store.popitem(last=False)
        return out

    def _single_pose_model(self):
        kernel = self._kernel if self._kernel is not None else self.default_kernel
        if kernel != "numpy":
            from cablepose.solvers.kernels import pose_model, resolve

            if resolve(kernel) == "numba":
                robot = self.robot
                return lambda M: pose_model(robot, M[:3, :3], M[:3, 3])
        robot = self.robot

        def numpy_model(M):
            pred = predict(robot, M[None, :3, :3], M[None, :3, 3])
            return pred.h[0], pred.J[0], pred.valid[0]

        return numpy_model

    def prefill(self, world_T_platform: np.ndarray) -> None:
        """Evaluate many poses at once (vectorized) and keep them: (N, 4, 4) pose matrices,
        exactly as ``Pose3.matrix()`` gives them (e.g. from ``gtsam.utilities.extractPose3``)."""
        M = np.ascontiguousarray(world_T_platform, dtype=float).reshape(-1, 4, 4)
        pred = predict(self.robot, M[:, :3, :3], M[:, :3, 3])
        for arr in (pred.h, pred.J, pred.valid):
            arr.setflags(write=False)
        store = self._store
        for i in range(M.shape[0]):
            store[M[i].tobytes()] = (pred.h[i], pred.J[i], pred.valid[i])
        if self._size is not None:
            while len(store) > self._size:
                store.popitem(last=False)

    def clear(self) -> None:
        self._store.clear()
