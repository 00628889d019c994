"""Custom GTSAM factors on Pose3 for cable-length, swivel-angle and attitude measurements.

Each factor is a thin wrapper over the numpy measurement model (:mod:`cablepose.models.measurements`):
its error is r = h(T) - z for its channels (angles wrapped to (-pi, pi]), its Jacobian the
model's analytic Jacobian w.r.t. the Pose3 tangent [omega, v]. Factors of one sample share a
:class:`~cablepose.models.measurements.PoseModelCache`, so the model runs once per pose, not once per
factor.

Follows the CustomFactor contract (GTSAM_NOTES): the callback uses ``this`` (no reference
cycle), assigns a fresh 2-D (m x 6) array to ``H[0]`` and returns a 1-D array.
"""

from __future__ import annotations

import functools
import os
from dataclasses import dataclass

import gtsam
import numpy as np

from cablepose.models.measurements import PoseModelCache
from cablepose.solvers import kernels as _kernels  # noqa: F401 - registers PoseModelCache's compiled model
from cablepose.models.robot import Robot
from cablepose.models.rotations import wrap_angle

__all__ = [
    "PoseMeasurementFactor",
    "sample_factor",
    "robot_noise_model",
    "CableLengthFactor",
    "SwivelAngleFactor",
    "AttitudeFactor",
    "InvalidGeometryError",
    "ATTITUDE_ANGLES",
]

ATTITUDE_ANGLES = ("roll", "pitch", "yaw")

#: Validate the shape and finiteness of every error and Jacobian (slow; for debugging).
DEBUG = os.environ.get("CABLEPOSE_DEBUG_FACTORS", "") not in ("", "0")


class InvalidGeometryError(ValueError):
    """The pose puts an attachment point inside a pulley circle (or at pitch = +-90 deg)."""


@dataclass(frozen=True, eq=False)
class _Channels:
    index: np.ndarray  # channel indices into h
    measurement: np.ndarray  # z for those channels
    is_angle: np.ndarray  # wrap these residuals
    any_angle: bool
    cache: PoseModelCache
    debug: bool


def _error(ch: _Channels, this: gtsam.CustomFactor, values: gtsam.Values, H) -> np.ndarray:
    pose = values.atPose3(this.keys()[0])
    h, J, valid = ch.cache.evaluate(pose)
    idx = ch.index
    if not valid[idx].all():
        raise InvalidGeometryError(
            f"model invalid at pose {pose.translation()} for channels {ch.cache.robot.channel_names[idx[~valid[idx]][0]]}"
        )
    e = h[idx] - ch.measurement
    if ch.any_angle:
        e[ch.is_angle] = wrap_angle(e[ch.is_angle])
    if H is not None:
        H[0] = J[idx]  # fancy indexing returns a fresh (m, 6) array
        if ch.debug:
            _check(H[0], e)
    elif ch.debug:
        _check(None, e)
    return e


def _check(Jac, e) -> None:
    if e.ndim != 1 or not np.all(np.isfinite(e)):
        raise FloatingPointError(f"factor error must be a finite 1-D array, got {e!r}")
    if Jac is not None and (Jac.shape != (e.size, 6) or not np.all(np.isfinite(Jac))):
        raise FloatingPointError(f"factor Jacobian must be a finite ({e.size}, 6) array, got shape {Jac.shape}")


class PoseMeasurementFactor(gtsam.CustomFactor):
    """Any set of measurement channels of one sample on one Pose3 (the general form).

    ``channels`` index the robot's channel order (l_1..l_n, sigma_1..sigma_n, roll, pitch, yaw).
    ``thresholds`` are the ITC-5 residual thresholds of those channels, in their units.
    """

    def __init__(
        self,
        key: int,
        robot: Robot,
        channels,
        measurement,
        std,
        thresholds=None,
        cache: PoseModelCache | None = None,
        noise_model: gtsam.noiseModel.Base | None = None,
        debug: bool | None = None,
    ):
        index = np.atleast_1d(np.asarray(channels, dtype=np.intp))
        z = np.atleast_1d(np.asarray(measurement, dtype=float)).copy()
        std = np.atleast_1d(np.asarray(std, dtype=float)).copy()
        m = index.size
        if m == 0 or z.shape != (m,) or std.shape != (m,):
            raise ValueError(f"channels, measurement and std must have the same length, got {m}, {z.shape}, {std.shape}")
        if np.any(index < 0) or np.any(index >= robot.n_channels):
            raise ValueError(f"channel index out of range 0..{robot.n_channels - 1}: {index}")
        if not np.all(np.isfinite(z)):
            raise ValueError(f"measurement must be finite, got {z}")
        if not np.all(std > 0):
            raise ValueError(f"std must be > 0, got {std}")
        thr = None if thresholds is None else np.atleast_1d(np.asarray(thresholds, dtype=float)).copy()
        if thr is not None and thr.shape != (m,):
            raise ValueError(f"thresholds must have one entry per channel ({m}), got {thr.shape}")
        self.robot = robot
        self.channels = index
        self.measurement = z
        self.std = std
        self.thresholds = thr
        self.cache = cache if cache is not None else PoseModelCache(robot)
        is_angle = robot.angle_channels[index]
        spec = _Channels(index, z, is_angle, bool(is_angle.any()), self.cache, DEBUG if debug is None else debug)
        if noise_model is None:
            noise_model = gtsam.noiseModel.Diagonal.Sigmas(std)
        super().__init__(noise_model, [key], functools.partial(_error, spec))

    @property
    def channel_names(self) -> tuple[str, ...]:
        return tuple(self.robot.channel_names[i] for i in self.channels)

    def residuals(self, values: gtsam.Values) -> np.ndarray:
        """r = h - z in measurement units (m, rad)."""
        return self.unwhitenedError(values)

    def within_thresholds(self, values: gtsam.Values) -> bool:
        """ITC 5 for this factor: every |r_i| <= T_r,i."""
        if self.thresholds is None:
            raise ValueError("this factor has no ITC-5 thresholds")
        return bool(np.all(np.abs(self.residuals(values)) <= self.thresholds))


def _threshold(robot: Robot, channel: int, threshold, k_sigma):
    if threshold is not None:
        return threshold
    if k_sigma is not None:
        return k_sigma * robot.channel_std[channel]
    return None


class CableLengthFactor(PoseMeasurementFactor):
    """Cable length l_i (eq. 3) of cable ``cable`` (0-based), measured in m."""

    def __init__(self, key, robot, cable: int, length_m: float, std_m: float | None = None,
                 threshold_m: float | None = None, cache=None, k_sigma: float | None = None):
        if not 0 <= cable < robot.n_cables:
            raise ValueError(f"cable index {cable} out of range 0..{robot.n_cables - 1}")
        std = robot.length_std_m[cable] if std_m is None else std_m
        thr = _threshold(robot, cable, threshold_m, k_sigma)
        super().__init__(key, robot, [cable], [length_m], [std], None if thr is None else [thr], cache)
        self.cable = cable


class SwivelAngleFactor(PoseMeasurementFactor):
    """Swivel angle sigma_i (eq. 1) of pulley ``cable`` (0-based), measured in rad."""

    def __init__(self, key, robot, cable: int, swivel_rad: float, std_rad: float | None = None,
                 threshold_rad: float | None = None, cache=None, k_sigma: float | None = None):
        if not 0 <= cable < robot.n_cables:
            raise ValueError(f"cable index {cable} out of range 0..{robot.n_cables - 1}")
        if not robot.swivel_cables[cable]:
            raise ValueError(f"cable {cable + 1} of robot '{robot.name}' is a plain anchor: it has no swivel angle")
        ch = robot.n_cables + cable
        std = robot.swivel_std_rad[cable] if std_rad is None else std_rad
        thr = _threshold(robot, ch, threshold_rad, k_sigma)
        super().__init__(key, robot, [ch], [swivel_rad], [std], None if thr is None else [thr], cache)
        self.cable = cable


class AttitudeFactor(PoseMeasurementFactor):
    """Roll, pitch, yaw (R = Rz(yaw) Ry(pitch) Rx(roll)), or any subset, measured in rad.

    ``angles`` names the measured angles, e.g. ``("roll", "pitch")`` for an inclinometer;
    ``measurement_rad``, ``std_rad`` and ``thresholds_rad`` follow that order.
    """

    def __init__(self, key, robot, measurement_rad, angles=ATTITUDE_ANGLES, std_rad=None,
                 thresholds_rad=None, cache=None, k_sigma: float | None = None):
        angles = tuple(angles)
        bad = [a for a in angles if a not in ATTITUDE_ANGLES]
        if bad or not angles or len(set(angles)) != len(angles):
            raise ValueError(f"angles: expected distinct names from {ATTITUDE_ANGLES}, got {angles}")
        base = 2 * robot.n_cables
        ch = [base + ATTITUDE_ANGLES.index(a) for a in angles]
        std = robot.channel_std[ch] if std_rad is None else std_rad
        if thresholds_rad is None and k_sigma is not None:
            thresholds_rad = k_sigma * robot.channel_std[ch]
        super().__init__(key, robot, ch, measurement_rad, std, thresholds_rad, cache)
        self.angles = angles


@functools.lru_cache(maxsize=4096)
def robot_noise_model(robot: Robot, channels: tuple[int, ...]) -> gtsam.noiseModel.Base:
    """Diagonal noise model of the robot's standard deviations for these channels (shared:
    noise models are immutable, and building one per factor costs more than the factor)."""
    return gtsam.noiseModel.Diagonal.Sigmas(robot.channel_std[list(channels)])


def sample_factor(key: int, robot: Robot, z: np.ndarray, cache: PoseModelCache | None = None,
                  thresholds: np.ndarray | None = None) -> PoseMeasurementFactor | None:
    """One factor with every finite channel of a sample's measurement vector ``z`` (m,)
    (NaN and inf are left out), weighted by the robot's standard deviations; None if none is finite."""
    ch = np.flatnonzero(np.isfinite(z))
    if ch.size == 0:
        return None
    chans = tuple(int(c) for c in ch)
    return PoseMeasurementFactor(key, robot, ch, z[ch], robot.channel_std[ch],
                                 None if thresholds is None else thresholds[ch], cache,
                                 noise_model=robot_noise_model(robot, chans))
