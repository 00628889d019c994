"""Batch DK: the per-sample estimator vectorized; equal to the GTSAM path."""

import numpy as np
import pytest
from conftest import perturbed_guess, random_workspace_poses

from cablepose.solvers.batch import guess_from_imu_and_lengths, initial_guesses, solve_batch
from cablepose.solvers.dk import solve_sample
from cablepose.models.lie import retract
from cablepose.models.measurements import predict
from cablepose.models.rotations import pose_from_xyz_rpy, rotation_from_rpy, xyz_rpy_from_pose
from cablepose.solvers.termination import Status, paper_setting, set_a


def _problem(robot, count, seed, noise=True):
    rng = np.random.default_rng(seed)
    truth = random_workspace_poses(rng, count)
    Z = predict(robot, rotation_from_rpy(truth[:, 3:]), truth[:, :3], jacobians=False).h
    if noise:
        Z = Z + rng.normal(size=Z.shape) * robot.channel_std
    guesses = np.array([xyz_rpy_from_pose(perturbed_guess(rng, t, 0.05, 10.0)) for t in truth])
    return truth, Z, guesses


def test_retract_matches_gtsam(robot):
    rng = np.random.default_rng(1)
    X = random_workspace_poses(rng, 50)
    xi = rng.normal(0, 0.3, (50, 6))
    xi[:5, :3] *= 1e-6  # the small-angle branch
    R, p = retract(rotation_from_rpy(X[:, 3:]), X[:, :3], xi)
    for i in range(50):
        T = pose_from_xyz_rpy(X[i]).retract(xi[i])
        np.testing.assert_allclose(R[i], T.rotation().matrix(), atol=1e-12)
        np.testing.assert_allclose(p[i], T.translation(), atol=1e-12)


@pytest.mark.parametrize("sensors", ["sli", "li"])
def test_batch_equals_per_sample_path_with_tight_tolerances(robot, sensors):
    truth, Z, G = _problem(robot, 60, 2)
    term = set_a(1e-13, step_tol=1e-12, grad_tol=0.0)
    b = solve_batch(robot, Z, term, G, sensors=sensors, workers=1)
    for i in range(len(Z)):
        s = solve_sample(robot, Z[i], G[i], term, sensors=sensors)
        assert b.status[i] is s.status and b.iterations[i] == s.iterations
        np.testing.assert_allclose(b.xyz_rpy[i], s.xyz_rpy, atol=1e-6)
        np.testing.assert_allclose(b.covariance[i], s.covariance, rtol=1e-6, atol=1e-14)
        assert b.condition[i] == pytest.approx(s.condition, rel=1e-6)
        assert b.cost[i] == pytest.approx(s.cost, rel=1e-6, abs=1e-12)


def test_batch_with_set_b_stops_within_thresholds_like_the_gtsam_path(robot):
    truth, Z, G = _problem(robot, 80, 3)
    term = paper_setting("B-3sigma", robot)
    b = solve_batch(robot, Z, term, G, workers=1)
    agree = 0
    for i in range(len(Z)):
        s = solve_sample(robot, Z[i], G[i], term)
        assert b.status[i] is s.status
        if b.status[i] is Status.RESIDUALS:
            assert np.all(np.abs(b.residuals[i]) <= term.residual_tol)
        agree += b.iterations[i] == s.iterations and np.allclose(b.xyz_rpy[i], s.xyz_rpy, atol=1e-9)
    assert agree == len(Z)


def test_batch_degenerate_rows_match_the_gtsam_path(robot):
    truth, Z, G = _problem(robot, 8, 4)
    Z = Z.copy()
    Z[0, 2] = np.inf
    Z[1, :7] = np.nan
    G[2, :3] = robot.entry_points_m[0] - robot.attachments_m[0]
    G[2, 3:] = 0.0
    term = paper_setting("B-3sigma", robot)
    b = solve_batch(robot, Z, term, G, workers=1)
    assert b.status[0] is Status.NONFINITE_MEASUREMENT and "l3 is infinite" in b.message[0]
    assert b.status[1] is Status.TOO_FEW_MEASUREMENTS
    assert b.status[2] is Status.INVALID_GEOMETRY
    si = solve_batch(robot, Z[3:], term, G[3:], sensors="si", workers=1)
    assert all(s is Status.RANK_DEFICIENT for s in si.status)
    lim = solve_batch(robot, Z[3:], term.with_options(max_iterations=0), G[3:], workers=1)
    div = solve_batch(robot, Z[3:], term.with_options(max_position_m=0.05), G[3:], workers=1)
    for i in range(3, 8):
        for batch, t, kw in ((si, term, {"sensors": "si"}), (lim, term.with_options(max_iterations=0), {}),
                             (div, term.with_options(max_position_m=0.05), {})):
            s = solve_sample(robot, Z[i], G[i], t, **kw)
            assert batch.status[i - 3] is s.status, (batch.status[i - 3], s.status)
            assert np.isnan(batch.xyz_rpy[i - 3]).all() == (not s.ok)
    assert np.isnan(b.xyz_rpy[:3]).all()


def test_threads_give_identical_results_and_rows_out_equal_rows_in(robot, monkeypatch):
    import cablepose.solvers.batch as batch

    monkeypatch.setattr(batch, "_BLOCK", 700)  # several blocks over the threads
    truth, Z, G = _problem(robot, 5000, 5)
    Z0, G0 = Z.copy(), G.copy()
    term = paper_setting("B-sigma", robot)
    one = solve_batch(robot, Z, term, G, workers=1)
    two = solve_batch(robot, Z, term, G, workers=2)
    np.testing.assert_array_equal(Z, Z0)
    np.testing.assert_array_equal(G, G0)
    assert one.xyz_rpy.shape == (5000, 6) and two.status.shape == (5000,)
    np.testing.assert_array_equal(one.xyz_rpy, two.xyz_rpy)
    assert list(one.status) == list(two.status)


def test_initial_guesses_without_sequential_dependency(robot):
    from cablepose.sim.errors import load_errors
    from cablepose.sim.simulate import simulate
    from cablepose.sim.trajectories import paper_trajectory

    sim = simulate(robot, paper_trajectory(rate_hz=1.0), load_errors(robot, "table3_gaussian"), seed=1)
    term = paper_setting("B-3sigma", robot)
    dec = initial_guesses(robot, sim.measurements, term, method="decimated", stride=20)
    err = np.linalg.norm(dec[:, :3] - sim.truth[:, :3], axis=1)
    assert np.median(err) < 0.01 and err.max() < 0.15
    imu, ok = guess_from_imu_and_lengths(robot, sim.measurements)
    assert ok.all()
    err = np.linalg.norm(imu[:, :3] - sim.truth[:, :3], axis=1)
    assert err.mean() < 0.02 and err.max() < 0.05
    b = solve_batch(robot, sim.measurements, term, guess_method="imu")
    assert b.ok.mean() > 0.99
    with pytest.raises(ValueError, match="initial guess method"):
        initial_guesses(robot, sim.measurements, term, method="magic")


@pytest.mark.parametrize("loss", ["huber", "cauchy"])
def test_robust_batch_equals_gtsam_robust_path(robot, loss):
    """IRLS in numpy and GTSAM's noiseModel.Robust on per-channel factors: same iterates."""
    from cablepose.solvers.dk import solve_sample
    from cablepose.solvers.termination import set_a

    rng = np.random.default_rng(12)
    poses = random_workspace_poses(rng, 12)
    Z = predict(robot, rotation_from_rpy(poses[:, 3:]), poses[:, :3]).h + rng.normal(size=(12, 11)) * robot.channel_std
    Z[::3, 1] += 0.05  # outliers
    Z[1::3, 6] += 0.3
    G = np.array([xyz_rpy_from_pose(perturbed_guess(rng, p, 0.03, 5.0)) for p in poses])
    term = set_a(1e-12, step_tol=1e-10, grad_tol=1e-9)
    b = solve_batch(robot, Z, term, G, loss=loss, faults=None, plausibility=None)
    for i in range(12):
        a = solve_sample(robot, Z[i], G[i], term, loss=loss)
        assert a.status is b.status[i] and a.iterations == b.iterations[i]
        np.testing.assert_allclose(a.xyz_rpy, b.xyz_rpy[i], atol=1e-10)
        np.testing.assert_allclose(a.covariance, b.covariance[i], rtol=1e-6, atol=1e-14)
        assert a.cost == pytest.approx(b.cost[i], rel=1e-8)
    # the robust fits resist the outliers that move least squares
    ls = solve_batch(robot, Z, term, G, loss="none", faults=None, plausibility=None)
    err = lambda tr: np.linalg.norm(tr.xyz_rpy[::3, :3] - poses[::3, :3], axis=1).mean()  # noqa: E731
    assert err(b) < err(ls)
