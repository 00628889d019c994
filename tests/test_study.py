"""Cramer-Rao bound and conditioning helpers (cablepose.models.observability) and the
robot file of the si design study."""

from pathlib import Path

import numpy as np
import pytest

from cablepose.models.lie import retract
from cablepose.models.measurements import predict, residuals
from cablepose.models.observability import channel_mask, observability
from cablepose.models.robot import load_robot
from cablepose.models.rotations import rotation_from_rpy
from cablepose.sim.statics import solve_statics

ROOT = Path(__file__).resolve().parents[1]
POSES = np.array([[0.0, 0.0, 0.6, 0.0, 0.0, 0.0], [0.3, -0.4, 0.9, 0.05, -0.03, 0.02], [-0.5, 0.2, 0.2, -0.04, 0.06, 0.0]])


def _numerical_jacobian(robot, x, eps=1e-6):
    R, p = rotation_from_rpy(x[None, 3:]), x[None, :3]
    h0 = predict(robot, R, p, jacobians=False).h[0]
    J = np.empty((robot.n_channels, 6))
    for k in range(6):
        d = np.zeros(6)
        d[k] = eps
        R2, p2 = retract(R, p, d[None])
        J[:, k] = residuals(robot, predict(robot, R2, p2, jacobians=False).h[0], h0) / eps
    return J


def test_bound_equals_inverse_fisher_information_of_numerical_jacobian():
    robot = load_robot()
    mask = channel_mask(robot, "sli")
    o = observability(robot, POSES, mask)
    for i, x in enumerate(POSES):
        Jw = _numerical_jacobian(robot, x)[mask] / robot.channel_std[mask, None]
        P = np.linalg.inv(Jw.T @ Jw)
        np.testing.assert_allclose(o.covariance[i], P, rtol=1e-4, atol=1e-4 * np.abs(P).max())
        assert o.position_bound_m[i] == pytest.approx(np.sqrt(np.trace(P[3:, 3:])), rel=1e-4)
        s = np.linalg.svd(Jw, compute_uv=False)
        assert o.condition[i] == pytest.approx(s[0] / s[-1], rel=1e-4)


def test_more_channels_never_loosen_the_bound():
    robot = load_robot()
    sli = observability(robot, POSES, "sli")
    li = observability(robot, POSES, "li")
    assert np.all(sli.position_bound_m <= li.position_bound_m * (1 + 1e-12))
    assert np.all(sli.orientation_bound_rad <= li.orientation_bound_rad * (1 + 1e-12))


def test_prototype_si_and_l_are_rank_deficient_and_si_loses_a_translation():
    robot = load_robot()
    si = observability(robot, POSES, "si")
    assert si.rank_deficient.all() and np.isnan(si.covariance).all()
    # every swivel axis is parallel to world x: the lost direction is a translation along world x
    R = rotation_from_rpy(POSES[:, 3:])
    v_world = np.einsum("nij,nj->ni", R, si.weakest_direction[:, 3:])
    assert np.allclose(np.abs(v_world[:, 0]), 1.0, atol=1e-6)
    assert np.allclose(si.weakest_direction[:, :3], 0.0, atol=1e-6)
    assert observability(robot, POSES, "l").rank_deficient.all()  # 4 channels, 6 unknowns


def test_channel_mask_attitude_subsets():
    robot = load_robot()
    names = np.array(robot.channel_names)
    assert list(names[channel_mask(robot, "li", ("roll", "pitch"))]) == ["l1", "l2", "l3", "l4", "roll", "pitch"]
    assert list(names[channel_mask(robot, "sl", ("yaw",))])[-1] == "yaw"
    assert channel_mask(robot, "sl", ("yaw",)).sum() == 9
    with pytest.raises(ValueError, match="attitude"):
        channel_mask(robot, "li", ("heading",))


def test_si_design_robot_file_loads_and_si_is_full_rank_where_the_prototype_is_not():
    path = ROOT / "data" / "robots" / "irma_4cable_si_design.toml"
    design = load_robot(path)
    proto = load_robot()
    assert np.allclose(design.entry_points_m, proto.entry_points_m)  # same frame, new pulley frames
    # controlled x, y, z, yaw inside the prototype's static workspace, from its corners to its centre
    controlled = np.array([[0.0, 0.0, 0.5, 0.0], [-0.7, 0.9, 1.2, 0.0], [-0.5, 0.7, -0.4, np.deg2rad(1.0)],
                           [0.5, -0.7, -0.2, np.deg2rad(1.0)], [-0.5, 0.5, 1.2, 0.0], [-0.3, -0.5, -0.4, 0.0]])
    st_p = solve_statics(proto, controlled)
    st_d = solve_statics(design, controlled, initial=st_p.xyz_rpy)
    assert st_p.in_workspace(proto).all() and st_d.converged.all()
    assert observability(proto, st_p.xyz_rpy, "si").rank_deficient.all()
    si = observability(design, st_d.xyz_rpy, "si")
    assert not si.rank_deficient.any() and np.all(si.condition < 1e3)
    sli_d = observability(design, st_d.xyz_rpy, "sli").position_bound_m
    sli_p = observability(proto, st_p.xyz_rpy, "sli").position_bound_m
    assert np.all(sli_d <= 1.1 * sli_p)
