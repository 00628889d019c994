"""Statics and the inverse geometrico-static problem (SPEC section 6)."""

import numpy as np
import pytest

from cablepose.errors import LogFormatError

from cablepose.sim.statics import equilibrium_residual, gravity_wrench, solve_statics, wrench_matrix
from cablepose.sim.trajectories import paper_setpoints, paper_trajectory, polyline, workspace_grid


def test_spec_check_values(robot):
    res = solve_statics(robot, [[0.0, 0.0, 0.5, 0.0], [0.3, 0.1, 0.5, 0.0]])
    assert res.converged.all()
    np.testing.assert_allclose(np.rad2deg(res.xyz_rpy[0, 3:5]), [0.0, 0.0], atol=1e-3)
    np.testing.assert_allclose(res.tensions_n[0], 55.30, atol=1e-2)
    np.testing.assert_allclose(np.rad2deg(res.xyz_rpy[1, 3:5]), [1.575, -6.153], atol=1e-3)
    np.testing.assert_allclose(res.tensions_n[1], [53.51, 74.49, 38.84, 50.66], atol=1e-2)
    np.testing.assert_array_equal(res.xyz_rpy[:, [0, 1, 2, 5]], [[0, 0, 0.5, 0], [0.3, 0.1, 0.5, 0]])


def test_wrench_matrix_by_hand_at_the_centre(robot):
    W, valid = wrench_matrix(robot, np.eye(3)[None], np.array([[0.0, 0.0, 0.5]]))
    assert valid.all()
    # forces: unit vectors; moments: a' x t (R = I)
    np.testing.assert_allclose(np.linalg.norm(W[0, :3], axis=0), 1.0, atol=1e-14)
    for i in range(4):
        np.testing.assert_allclose(W[0, 3:, i], np.cross(robot.attachments_m[i], W[0, :3, i]), atol=1e-14)
    wg = gravity_wrench(robot, np.eye(3)[None])
    np.testing.assert_allclose(wg[0], [0, 0, -9.81 * 12.966, 0, 0, 0], atol=1e-12)


def test_equilibrium_residual_along_the_whole_eq18_path(robot):
    tr = paper_trajectory(rate_hz=10.0)  # the whole 36.5 m path, every 1 mm
    res = solve_statics(robot, tr.controlled, path_spacing_m=0.005)
    assert res.converged.all()
    resid = equilibrium_residual(robot, res.xyz_rpy, res.tensions_n)
    assert np.abs(resid).max() < 1e-9
    # the controlled coordinates are kept exactly
    np.testing.assert_array_equal(res.xyz_rpy[:, [0, 1, 2, 5]], tr.controlled)
    # orientations stay on the physical branch (small tilts)
    assert np.abs(res.xyz_rpy[:, 3:5]).max() < np.deg2rad(20)


def test_path_continuation_equals_pointwise_solution(robot):
    tr = paper_trajectory(rate_hz=2.0)
    a = solve_statics(robot, tr.controlled[:2000], path_spacing_m=0.05)
    b = solve_statics(robot, tr.controlled[:2000])
    np.testing.assert_allclose(a.xyz_rpy, b.xyz_rpy, atol=1e-9)
    np.testing.assert_allclose(a.tensions_n, b.tensions_n, atol=1e-7)


def test_sparse_path_stays_on_the_physical_branch(robot):
    """300 samples over the whole 36.5 m raster: no interpolation across 12 cm gaps."""
    tr = paper_trajectory(samples=300)
    sparse = solve_statics(robot, tr.controlled, path_spacing_m=0.005)
    direct = solve_statics(robot, tr.controlled)
    assert sparse.converged.all()
    np.testing.assert_allclose(sparse.xyz_rpy, direct.xyz_rpy, atol=1e-9)
    assert np.abs(sparse.xyz_rpy[:, 3:5]).max() < np.deg2rad(12)


def test_non_convergence_and_slack_are_reported(robot):
    # above the pulleys the cables would have to push: every tension negative
    res = solve_statics(robot, [[0.0, 0.0, 0.5, 0.0], [0.0, 0.0, 2.5, 0.0], [0.9, 0.9, 0.2, 0.0]])
    assert res.converged.all()
    assert res.slack.tolist() == [False, True, True]
    assert (res.tensions_n[1] < 0).all()
    assert res.in_workspace(robot).tolist() == [True, False, False]
    # too few iterations: reported as not converged, with its residual
    few = solve_statics(robot, [[0.3, 0.1, 0.5, 0.0]], max_iterations=1, continuation=False)
    assert not few.converged[0] and few.residual[0] > 1e-10 and not few.in_workspace(robot)[0]


def test_reachable_workspace_grid(robot):
    grid = workspace_grid(np.linspace(-0.8, 0.8, 9), np.linspace(-0.8, 0.8, 9), [0.5], [0.0])
    res = solve_statics(robot, grid)
    ws = res.in_workspace(robot)
    assert ws[np.flatnonzero((np.abs(grid[:, 0]) < 1e-12) & (np.abs(grid[:, 1]) < 1e-12))].all()
    assert 0 < ws.sum() < ws.size
    t = res.tensions_n[ws]
    assert t.min() >= robot.tension_min_n and t.max() <= robot.tension_max_n


def test_paper_setpoints_and_path_length():
    P = paper_setpoints()
    assert P.shape == (66, 3)
    np.testing.assert_allclose(P[0], [0.5, -0.5, 0.25])
    np.testing.assert_allclose(P[21], [-0.5, 0.5, 0.25])
    np.testing.assert_allclose(P[22], [-0.5, 0.5, 0.5])
    np.testing.assert_allclose(P[65], [-0.5, 0.5, 0.75])
    assert np.linalg.norm(np.diff(P, axis=0), axis=1).sum() == pytest.approx(36.5)
    tr = paper_trajectory()
    assert len(tr) == 365000 and tr.t[1] == pytest.approx(0.01)
    assert len(paper_trajectory(samples=73891)) == 73891
    step = np.linalg.norm(np.diff(tr.controlled[:1000, :3], axis=0), axis=1)
    np.testing.assert_allclose(step, 1e-4, atol=1e-12)


def test_polyline_and_waypoints_csv(tmp_path):
    from cablepose.sim.trajectories import waypoints_from_csv

    t, c = polyline([[0, 0, 0.5], [0.1, 0, 0.5]], 0.01, 10.0)
    assert t.size == 100 and c[-1, 0] == pytest.approx(0.099)
    p = tmp_path / "w.csv"
    p.write_text("x,y,z,yaw\n0,0,0.5,0\n0,0.2,0.5,0.1\n")
    tr = waypoints_from_csv(p, speed_mps=0.02, rate_hz=5)
    assert len(tr) == 50 and tr.controlled[-1, 3] == pytest.approx(0.098)
    p.write_text("x,y\n0,0\n")
    with pytest.raises(LogFormatError, match="missing"):
        waypoints_from_csv(p)
    p.write_text("x,y,z\n0,0,0.5\n0,abc,0.5\n")
    with pytest.raises(LogFormatError, match="line 3, column 'y'"):
        waypoints_from_csv(p)


def test_cli_simulate_unknown_trajectory_is_a_usage_error(tmp_path, capsys):
    """A --trajectory that is neither a named path nor a file is the user's error (exit 2, one line
    naming the option and the choices), never an internal error (exit 4); so is a bad waypoint file."""
    from cablepose.cli import main

    out = str(tmp_path / "s.parquet")
    assert main(["simulate", "--trajectory", "quasi-static", "--duration", "1", "--out", out]) == 2
    err = capsys.readouterr().err
    assert "--trajectory 'quasi-static'" in err and "paper, workspace, swing" in err and "internal" not in err
    bad = tmp_path / "w.csv"
    bad.write_text("x,y\n0,0\n")
    assert main(["simulate", "--trajectory", str(bad), "--out", out]) == 2
    assert "missing" in capsys.readouterr().err
