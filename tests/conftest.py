"""Shared fixtures: the shipped robot and random workspace poses."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from cablepose.models.robot import load_robot
from cablepose.models.rotations import pose_from_xyz_rpy


@pytest.fixture(scope="session")
def robot():
    return load_robot()


def random_workspace_poses(rng: np.random.Generator, count: int) -> np.ndarray:
    """[x, y, z, roll, pitch, yaw] inside the prototype's workspace (well below the pulleys)."""
    lo = np.array([-0.7, -0.7, 0.25, np.deg2rad(-15), np.deg2rad(-15), np.deg2rad(-40)])
    hi = np.array([0.7, 0.7, 1.1, np.deg2rad(15), np.deg2rad(15), np.deg2rad(40)])
    return lo + (hi - lo) * rng.random((count, 6))


def perturbed_guess(rng: np.random.Generator, xyz_rpy, dist_m: float, angle_deg: float) -> gtsam.Pose3:
    """A pose dist_m away in a random direction and rotated angle_deg about a random axis."""
    T = pose_from_xyz_rpy(xyz_rpy)
    d = rng.normal(size=3)
    d *= dist_m / np.linalg.norm(d)
    axis = rng.normal(size=3)
    axis *= np.deg2rad(angle_deg) / np.linalg.norm(axis)
    R = T.rotation().compose(gtsam.Rot3.Expmap(axis))
    return gtsam.Pose3(R, T.translation() + d)


def numerical_jacobian(f, pose: gtsam.Pose3, delta: float = 1e-6) -> np.ndarray:
    """Central differences of f(pose) (a 1-D array) through Pose3.retract."""
    cols = []
    for k in range(6):
        xi = np.zeros(6)
        xi[k] = delta
        cols.append((f(pose.retract(xi)) - f(pose.retract(-xi))) / (2 * delta))
    return np.stack(cols, axis=-1)


def drifting_swing(N: int, rate_hz: float, seed: int, tilt_deg: float, roll_hz: float, pitch_hz: float):
    """(t, xyz_rpy) of a platform swinging in roll and pitch (``tilt_deg`` at ``roll_hz`` /
    ``pitch_hz``) while it drifts through the workspace (and slowly in yaw, 20 deg)."""
    rng = np.random.default_rng(seed)
    t = np.arange(N) / rate_hz
    ph = rng.uniform(0, 2 * np.pi, 6)
    X = np.empty((N, 6))
    X[:, 0] = 0.3 * np.sin(2 * np.pi * 0.05 * t + ph[0])
    X[:, 1] = 0.3 * np.sin(2 * np.pi * 0.07 * t + ph[1])
    X[:, 2] = 0.6 + 0.2 * np.sin(2 * np.pi * 0.04 * t + ph[2])
    X[:, 3] = np.deg2rad(tilt_deg) * np.sin(2 * np.pi * roll_hz * t + ph[3])
    X[:, 4] = np.deg2rad(tilt_deg) * np.sin(2 * np.pi * pitch_hz * t + ph[4])
    X[:, 5] = np.deg2rad(20) * np.sin(2 * np.pi * 0.03 * t + ph[5])
    return t, X


def noisy_readings(robot, Z, seed):
    """Z plus white Gaussian noise of the robot file's sigmas."""
    return Z + np.random.default_rng(seed).normal(size=Z.shape) * robot.channel_std

