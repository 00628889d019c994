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
