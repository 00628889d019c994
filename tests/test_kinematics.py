"""Measurement models: check values from independent geometry and Jacobians vs retract."""

import tomllib

import gtsam
import numpy as np
import pytest
from conftest import numerical_jacobian, random_workspace_poses

from cablepose.models.kinematics import cable_kinematics, cable_lengths
from cablepose.models.measurements import predict, residuals, sensor_mask
from cablepose.models.robot import default_robot_path, robot_from_dict
from cablepose.models.rotations import (
    pose_from_xyz_rpy,
    rotation_angle_between,
    rotation_from_rpy,
    rpy_from_rotation,
    wrap_angle,
)


def _geometric_cable(robot, i, a):
    """Independent construction: tangent from A to the pulley circle in the pulley plane."""
    d = robot.entry_points_m[i]
    x, y, z = robot.pulley_axes_world[i]
    r = robot.radii_m[i]
    rho = a - d
    # the pulley plane contains z and rho: its in-plane unit vector orthogonal to z
    perp = rho - (rho @ z) * z
    u = perp / np.linalg.norm(perp)
    sigma = np.arctan2(u @ y, u @ x)
    A = np.array([rho @ u, rho @ z])  # plane coordinates (u, z), origin at D
    C = np.array([r, 0.0])
    dist = np.linalg.norm(A - C)
    psi = np.arctan2(*(A - C)[::-1]) + np.arccos(r / dist)  # tangency point's angle about C
    B = C + r * np.array([np.cos(psi), np.sin(psi)])
    length = r * (np.pi - psi) + np.sqrt(dist**2 - r**2)
    b = d + B[0] * u + B[1] * z
    return sigma, psi, b, length, d + r * u


def test_check_values_match_independent_geometry(robot):
    rng = np.random.default_rng(1)
    poses = random_workspace_poses(rng, 20)
    R = rotation_from_rpy(poses[:, 3:])
    kin = cable_kinematics(robot, R, poses[:, :3])
    assert kin.valid.all()
    for s in range(len(poses)):
        for i in range(robot.n_cables):
            a = poses[s, :3] + R[s] @ robot.attachments_m[i]
            sigma, psi, b, length, c = _geometric_cable(robot, i, a)
            np.testing.assert_allclose(kin.attachment_m[s, i], a, atol=1e-14)
            assert kin.swivel_rad[s, i] == pytest.approx(sigma, abs=1e-12)
            assert kin.tangency_rad[s, i] == pytest.approx(psi, abs=1e-12)
            np.testing.assert_allclose(kin.exit_point_m[s, i], b, atol=1e-12)
            assert kin.length_m[s, i] == pytest.approx(length, abs=1e-12)
            # the free cable is tangent to the pulley at b
            assert np.linalg.norm(kin.exit_point_m[s, i] - c) == pytest.approx(robot.radii_m[i], abs=1e-12)
            assert (a - kin.exit_point_m[s, i]) @ (kin.exit_point_m[s, i] - c) == pytest.approx(0.0, abs=1e-12)


def test_four_cable_symmetry_at_centre(robot):
    kin = cable_kinematics(robot, np.eye(3), [0.0, 0.0, 0.5])
    np.testing.assert_allclose(kin.length_m[0], kin.length_m[0, 0], rtol=0, atol=1e-14)
    np.testing.assert_allclose(np.abs(kin.swivel_rad[0]), abs(kin.swivel_rad[0, 0]), atol=1e-14)
    np.testing.assert_allclose(kin.swivel_rad[0, [0, 2]], -kin.swivel_rad[0, [1, 3]], atol=1e-14)
    np.testing.assert_allclose(kin.tangency_rad[0], kin.tangency_rad[0, 0], atol=1e-14)
    # the value itself from the independent construction
    a = np.array([0.075, -0.075, 0.78])
    _, psi, _, length, _ = _geometric_cable(robot, 0, a)
    assert kin.length_m[0, 0] == pytest.approx(length, abs=1e-13)
    assert kin.tangency_rad[0, 0] == pytest.approx(psi, abs=1e-13)


def test_zero_radius_reduces_to_eyelets():
    doc = tomllib.loads(default_robot_path().read_text())
    for c in doc["cables"]:
        c["radius_m"] = 0.0
    eyelet = robot_from_dict(doc)
    rng = np.random.default_rng(2)
    poses = random_workspace_poses(rng, 50)
    R = rotation_from_rpy(poses[:, 3:])
    length, valid = cable_lengths(eyelet, R, poses[:, :3], jacobians=False)
    a = poses[:, None, :3] + np.einsum("nij,cj->nci", R, eyelet.attachments_m)
    assert valid.all()
    np.testing.assert_allclose(length, np.linalg.norm(a - eyelet.entry_points_m, axis=-1), atol=1e-14)


def test_invalid_geometry_is_reported_per_sample(robot):
    # sample 1 puts attachment point 1 on the entry point (rho_u = 0), sample 2 inside the circle
    d0, a0 = robot.entry_points_m[0], robot.attachments_m[0]
    u = robot.pulley_axes_world[0, 0]
    p = np.stack([[0.0, 0.0, 0.5], d0 - a0, d0 - a0 + 0.5 * robot.radii_m[0] * u + 0.001 * robot.pulley_axes_world[0, 2]])
    kin = cable_kinematics(robot, np.tile(np.eye(3), (3, 1, 1)), p)
    assert kin.valid[0].all()
    assert not kin.valid[1, 0] and not kin.valid[2, 0]
    assert np.isnan(kin.length_m[1:, 0]).all()
    pred = predict(robot, np.tile(np.eye(3), (3, 1, 1)), p)
    assert not pred.valid[1, 0] and not pred.valid[1, 4] and pred.valid[1, 8:].all() and pred.valid[0].all()


def test_rpy_convention_matches_gtsam():
    rng = np.random.default_rng(3)
    rpy = rng.uniform(-1.2, 1.2, (50, 3))
    R = rotation_from_rpy(rpy)
    for k in range(50):
        np.testing.assert_allclose(R[k], gtsam.Rot3.Ypr(rpy[k, 2], rpy[k, 1], rpy[k, 0]).matrix(), atol=1e-14)
        np.testing.assert_allclose(rpy_from_rotation(R[k]), gtsam.Rot3(R[k]).rpy(), atol=1e-12)
    np.testing.assert_allclose(rpy_from_rotation(R), rpy, atol=1e-12)


def test_wrap_angle_range():
    x = np.array([np.pi, -np.pi, 3 * np.pi, 0.1, -0.1 - 2 * np.pi, 7.0])
    w = wrap_angle(x)
    assert np.all(w > -np.pi) and np.all(w <= np.pi)
    np.testing.assert_allclose(w, [np.pi, np.pi, np.pi, 0.1, -0.1, 7.0 - 2 * np.pi], atol=1e-12)


def test_rotation_angle_between():
    R1 = rotation_from_rpy(np.array([0.1, 0.2, 0.3]))
    R2 = R1 @ gtsam.Rot3.Expmap(np.array([0.0, 0.0, 0.01])).matrix()
    assert rotation_angle_between(R1, R2) == pytest.approx(0.01, rel=1e-9)


def _model_fn(robot, which):
    def f(pose: gtsam.Pose3):
        M = pose.matrix()
        kin = cable_kinematics(robot, M[:3, :3], M[:3, 3], jacobians=False)
        if which == "rpy":
            return rpy_from_rotation(M[:3, :3])
        return {
            "attachment": kin.attachment_m[0].ravel(),
            "swivel": kin.swivel_rad[0],
            "tangency": kin.tangency_rad[0],
            "exit": kin.exit_point_m[0].ravel(),
            "length": kin.length_m[0],
        }[which]

    return f


@pytest.mark.parametrize("which", ["attachment", "swivel", "tangency", "exit", "length", "rpy"])
def test_model_jacobians_match_numerical_derivatives_through_retract(robot, which):
    rng = np.random.default_rng(4)
    poses = random_workspace_poses(rng, 100)
    R = rotation_from_rpy(poses[:, 3:])
    kin = cable_kinematics(robot, R, poses[:, :3], point_jacobians=True)
    pred = predict(robot, R, poses[:, :3])
    analytic = {
        "attachment": kin.d_attachment.reshape(100, -1, 6),
        "swivel": kin.d_swivel,
        "tangency": kin.d_tangency,
        "exit": kin.d_exit_point.reshape(100, -1, 6),
        "length": kin.d_length,
        "rpy": pred.J[:, 8:, :],
    }[which]
    f = _model_fn(robot, which)
    worst = 0.0
    for s in range(100):
        num = numerical_jacobian(f, pose_from_xyz_rpy(poses[s]), delta=1e-6)
        err = np.abs(analytic[s] - num) / np.maximum(1.0, np.abs(num))
        worst = max(worst, err.max())
    assert worst < 1e-6, worst


def test_full_prediction_jacobian_stacks_channel_jacobians(robot):
    rng = np.random.default_rng(5)
    poses = random_workspace_poses(rng, 10)
    R = rotation_from_rpy(poses[:, 3:])
    pred = predict(robot, R, poses[:, :3])
    kin = cable_kinematics(robot, R, poses[:, :3])
    np.testing.assert_array_equal(pred.J[:, :4], kin.d_length)
    np.testing.assert_array_equal(pred.J[:, 4:8], kin.d_swivel)
    assert np.all(pred.J[:, 8:, 3:] == 0)


def test_residuals_wrap_angles_not_lengths(robot):
    h = np.zeros(11)
    z = np.zeros(11)
    h[4], z[4] = np.pi - 0.01, -np.pi + 0.01  # swivel across the cut
    h[0], z[0] = 7.0, 0.0  # 7 m length residual stays 7
    r = residuals(robot, h, z)
    assert r[4] == pytest.approx(-0.02)
    assert r[0] == 7.0


def test_sensor_mask(robot):
    assert sensor_mask(robot, "li").tolist() == [True] * 4 + [False] * 4 + [True] * 3
    assert sensor_mask(robot, "s").sum() == 4
    with pytest.raises(ValueError, match="unknown letter"):
        sensor_mask(robot, "lx")


from hypothesis import given, settings
from hypothesis import strategies as st

angles = st.floats(-1.5, 1.5, allow_nan=False)


@settings(max_examples=200, deadline=None)
@given(st.floats(-1e3, 1e3, allow_nan=False))
def test_wrap_angle_property(x):
    w = float(wrap_angle(x))
    assert -np.pi < w <= np.pi
    k = (x - w) / (2 * np.pi)
    assert abs(k - round(k)) < 1e-9


@settings(max_examples=200, deadline=None)
@given(st.floats(-3.1, 3.1), st.floats(-1.5, 1.5), st.floats(-3.1, 3.1))
def test_rpy_round_trip_property(roll, pitch, yaw):
    rpy = np.array([roll, pitch, yaw])
    np.testing.assert_allclose(rpy_from_rotation(rotation_from_rpy(rpy)), rpy, atol=1e-9)
