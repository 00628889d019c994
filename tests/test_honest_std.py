"""Honest std: a-posteriori variance factors, inflated covariances, the 3-std accuracy rule,
the no_redundancy flag (cablepose.solvers.honest)."""

import numpy as np
import pytest
from conftest import random_workspace_poses

from cablepose.models.measurements import predict
from cablepose.models.rotations import rotation_from_rpy
from cablepose.solvers.batch import solve_batch
from cablepose.solvers.honest import NO_REDUNDANCY, honest_std, inflated_covariance, variance_factors
from cablepose.solvers.termination import (
    ACCURACY_POSITION_M,
    ACCURACY_ROTATION_RAD,
    STD_BOUND_K,
    Status,
    set_b,
)

N = 400


def _log(robot, seed, scale=None):
    """Noisy readings of N random workspace poses; ``scale`` (m,) multiplies each channel's noise."""
    rng = np.random.default_rng(seed)
    truth = random_workspace_poses(rng, N)
    Z = predict(robot, rotation_from_rpy(truth[:, 3:]), truth[:, :3], jacobians=False).h
    s = np.ones(robot.n_channels) if scale is None else np.asarray(scale, dtype=float)
    return truth, Z + rng.normal(size=Z.shape) * robot.channel_std * s


def _solve(robot, Z, truth, term=None, sensors="sli"):
    term = term or set_b(robot, 3.0)
    return solve_batch(robot, Z, term, truth.copy(), sensors=sensors, workers=1, faults=None)


def test_factors_are_one_when_the_file_sigmas_are_right(robot):
    truth, Z = _log(robot, 1)
    tr = _solve(robot, Z, truth)
    f = variance_factors(robot, tr.xyz_rpy, tr.residuals, tr.ok)
    assert f.shape == (robot.n_channels,)
    assert np.all(f >= 1.0) and np.all(f < 1.15), f


def test_a_noisier_channel_gets_its_factor_and_is_never_deflated(robot):
    scale = np.ones(robot.n_channels)
    l2 = robot.channel_names.index("l2")
    scale[l2] = 3.0
    truth, Z = _log(robot, 2, scale)
    tr = _solve(robot, Z, truth)
    f = variance_factors(robot, tr.xyz_rpy, tr.residuals, tr.ok)
    # one pass: the noisy channel stands out; part of its excess shows on the channels it pulls
    assert f[l2] > 1.8 and np.argmax(f) == l2, f
    swivels_imu = np.arange(robot.n_cables, robot.n_channels)
    assert np.all(f[swivels_imu] < 1.3), f
    # every channel quieter than the file says: never deflated below the file
    truth, Z = _log(robot, 2, np.full(robot.n_channels, 0.5))
    tr = _solve(robot, Z, truth)
    np.testing.assert_array_equal(variance_factors(robot, tr.xyz_rpy, tr.residuals, tr.ok), 1.0)


def test_inflated_covariance_with_unit_factors_is_the_solvers_covariance(robot):
    truth, Z = _log(robot, 3)
    tr = _solve(robot, Z, truth)
    cov = inflated_covariance(robot, tr.xyz_rpy, np.isfinite(tr.residuals), np.ones(robot.n_channels))
    np.testing.assert_allclose(cov, tr.covariance, rtol=1e-6, atol=1e-14)
    big = inflated_covariance(robot, tr.xyz_rpy, np.isfinite(tr.residuals), np.full(robot.n_channels, 2.0))
    np.testing.assert_allclose(big, 4.0 * tr.covariance, rtol=1e-6, atol=1e-14)


def test_inflated_std_turns_a_solution_poorly_determined(robot):
    scale = np.ones(robot.n_channels)
    scale[:4] = 4.0  # every length four times noisier than the robot file says
    truth, Z = _log(robot, 4, scale)
    loose = set_b(robot, 3.0, max_position_std_m=np.inf, max_rotation_std_rad=np.inf)
    tr = _solve(robot, Z, truth, loose)
    d = np.diagonal(tr.covariance, axis1=1, axis2=2)
    pos_std = np.sqrt(d[:, 3:].sum(axis=1))
    term = loose.with_options(max_position_std_m=1.5 * float(pos_std.max()))  # every row ok on the file's sigmas
    out, f = honest_std(robot, tr, term)
    assert np.all(f[:4] > 2.5)
    d2 = np.diagonal(out.covariance, axis1=1, axis2=2)
    assert np.all(d2 >= d * (1 - 1e-9))  # never smaller
    vague = np.array([s is Status.POORLY_DETERMINED for s in out.status])
    assert vague.mean() > 0.9
    assert all("variance factors" in out.message[q] for q in np.flatnonzero(vague))
    assert np.isfinite(out.xyz_rpy[vague]).all()  # pose and std kept
    # the inflated std covers the real error (3 std), the file's did not
    err = np.linalg.norm(tr.xyz_rpy[:, :3] - truth[:, :3], axis=1)
    assert np.mean(err > 3 * pos_std) > 3 * np.mean(err > 3 * np.sqrt(d2[:, 3:].sum(axis=1)))


def test_default_rule_is_three_std_inside_5cm_5deg(robot):
    term = set_b(robot, 3.0)
    assert term.max_position_std_m == pytest.approx(ACCURACY_POSITION_M / STD_BOUND_K)
    assert term.max_rotation_std_rad == pytest.approx(ACCURACY_ROTATION_RAD / STD_BOUND_K)
    assert ACCURACY_POSITION_M == 0.05 and ACCURACY_ROTATION_RAD == pytest.approx(np.deg2rad(5.0))
    truth, Z = _log(robot, 5)
    sli = _solve(robot, Z, truth, term, "sli")
    sl = _solve(robot, Z, truth, term, "sl")
    assert sli.ok.mean() > 0.99
    # sl: the orientation std is several degrees on clean data; not a solution at 5 deg
    assert np.mean([s is Status.POORLY_DETERMINED for s in sl.status]) > 0.9


def test_six_residual_rows_are_flagged_no_redundancy(robot):
    truth, Z = _log(robot, 6)
    Z = Z.copy()
    Z[:50, -1] = np.nan  # li with yaw missing: 4 lengths + roll + pitch = 6 residuals
    loose = set_b(robot, 3.0, max_position_std_m=np.inf, max_rotation_std_rad=np.inf)
    tr = _solve(robot, Z, truth, loose, "li")
    out, _ = honest_std(robot, tr, loose)
    has = np.array([s.has_pose for s in out.status])
    tagged = np.array([NO_REDUNDANCY in f.split(";") for f in out.flags])
    assert tagged[:50][has[:50]].all() and has[:50].any()
    assert not tagged[50:].any()


def test_poorly_determined_rows_still_warm_start_dk_and_batch_guesses(robot):
    """With sensors sl every row is poorly determined under the default rule; DK must warm-start
    from those poses and batch must build its guesses from them, exactly as with no std limit."""
    from cablepose.sim.errors import load_errors, shipped_errors
    from cablepose.sim.simulate import simulate
    from cablepose.sim.trajectories import paper_trajectory
    from cablepose.solvers.batch import initial_guesses
    from cablepose.solvers.dk import solve_trajectory

    sim = simulate(robot, paper_trajectory(rate_hz=20.0, duration_s=3.0), load_errors(robot, shipped_errors("table3_gaussian")),
                   seed=1)
    strict = set_b(robot, 3.0)
    loose = strict.with_options(max_position_std_m=np.inf, max_rotation_std_rad=np.inf)
    a = solve_trajectory(robot, sim.measurements, strict, sensors="sl", faults=None)
    b = solve_trajectory(robot, sim.measurements, loose, sensors="sl", faults=None)
    assert all(s is Status.POORLY_DETERMINED for s in a.status) and b.ok.all()
    np.testing.assert_allclose(a.xyz_rpy, b.xyz_rpy, atol=1e-12)
    ga = initial_guesses(robot, sim.measurements, strict, sensors="sl", stride=10)
    gb = initial_guesses(robot, sim.measurements, loose, sensors="sl", stride=10)
    np.testing.assert_allclose(ga, gb, atol=1e-12)


def test_cli_sl_rows_are_solved_and_imprecise_unless_the_limits_are_widened(tmp_path, capsys):
    import pandas as pd

    from cablepose.cli import main

    log = tmp_path / "run.parquet"
    assert main(["simulate", "--samples", "300", "--rate", "100", "--errors", "realistic", "--seed", "1",
                 "--out", str(log)]) == 0
    strict, wide = tmp_path / "strict.parquet", tmp_path / "wide.parquet"
    rc = main(["estimate", str(log), "--mode", "batch", "--sensors", "sl", "--out", str(strict), "--quiet"])
    cap = capsys.readouterr()
    # a converged, plausible pose with a large honest std is a solution: exit 0, a warning that says so
    assert rc == 0 and "imprecise" in cap.err and "errors vs ground truth over" in cap.out
    est = pd.read_parquet(strict)
    poorly = est["status"] == "poorly_determined"
    assert poorly.mean() > 0.85  # the rest: iteration limits, divergence (sl is nonlinear)
    imprecise = est["flags"].str.contains("imprecise")
    assert (imprecise == (poorly & est["solved"])).all() and not (imprecise & ~est["solved"]).any()
    assert (est["solved"] & imprecise).mean() > 0.85
    assert main(["estimate", str(log), "--mode", "batch", "--sensors", "sl", "--out", str(wide), "--quiet",
                 "--max-std", "5", "15", "--no-std-inflation"]) == 0
    assert (pd.read_parquet(wide)["status"] == "poorly_determined").mean() < 0.1
