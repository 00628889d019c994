"""Shared smoother graph: vectorized linearization against the CustomFactor reference path,
robust losses against GTSAM's noiseModel.Robust, the WNOA factor against its formulas."""

import gtsam
import numpy as np
import pytest

from cablepose.io.estimates import pose_errors
from cablepose.models.rotations import pose_from_xyz_rpy
from cablepose.sim.errors import load_errors
from cablepose.sim.simulate import simulate
from cablepose.sim.trajectories import Trajectory, paper_trajectory
from cablepose.smoothing.graph import (
    add_measurement_factors,
    gauss_newton,
    linearize_measurements,
    pose_matrices,
    reference_graph,
)
from cablepose.solvers.robust import RobustLoss, as_loss
from cablepose.smoothing.motion import (
    MotionPrior,
    initial_twists,
    motion_factors,
    pose_key,
    twist_key,
    wnoa_covariance,
    wnoa_factor,
)
from cablepose.smoothing.smoother import smooth_trajectory


@pytest.fixture(scope="module")
def short(robot):
    full = paper_trajectory(rate_hz=100.0)
    tr = Trajectory(full.t[5000:5080], full.controlled[5000:5080], full.description)
    sim = simulate(robot, tr, load_errors(robot, "table3_gaussian"), seed=3)
    Z = sim.measurements.copy()
    Z[10, 0] += 0.05  # an outlier on one length
    Z[20, 5] += 0.3  # and on one swivel angle
    Z[30, [1, 6, 9]] = np.nan  # some channels missing
    Z[40:43] = np.nan  # no measurement at all
    return sim, Z


def _values(X):
    v = gtsam.Values()
    for k, x in enumerate(X):
        v.insert(pose_key(k), pose_from_xyz_rpy(x))
    return v


@pytest.mark.parametrize("loss", ["none", "huber", "cauchy"])
def test_vectorized_linearization_equals_custom_factors(robot, short, loss):
    sim, Z = short
    rng = np.random.default_rng(1)
    X = sim.truth + rng.normal(0, [2e-3] * 3 + [2e-3] * 3, sim.truth.shape)
    values = _values(X)
    rows = np.flatnonzero(np.isfinite(Z).any(axis=1))
    ref = reference_graph(robot, Z[rows], pose_key(rows), loss)
    lin = linearize_measurements(robot, pose_matrices(values)[rows], Z[rows], loss=loss, rows=rows)
    gfg = gtsam.GaussianFactorGraph()
    add_measurement_factors(gfg, lin, pose_key(rows))
    # the robust weights are active (some channels beyond the threshold) for the robust losses
    if loss != "none":
        assert (lin.weight[lin.used] < 0.999).sum() >= 2
    H_ref, g_ref = ref.linearize(values).hessian()
    H, g = gfg.hessian()
    scale = np.abs(H_ref).max()
    assert np.abs(H - H_ref).max() <= 1e-9 * scale
    assert np.abs(g - g_ref).max() <= 1e-9 * max(1.0, np.abs(g_ref).max())
    assert lin.total_cost == pytest.approx(ref.error(values), rel=1e-12)


def test_extra_columns_enter_the_factor_whitened(robot, short):
    """Calibration hook: an extra key with raw Jacobian columns is whitened and reweighted."""
    sim, Z = short
    values = _values(sim.truth[:5])
    lin = linearize_measurements(robot, pose_matrices(values), Z[:5], loss="huber")
    c = lin.channels.size
    Mx = -np.eye(c)[None].repeat(5, axis=0)  # offsets on every channel: dr/dc = -I
    gfg = gtsam.GaussianFactorGraph()
    add_measurement_factors(gfg, lin, pose_key(np.arange(5)), extra=[(10_000, Mx)])
    f = gfg.at(0)
    A, b = f.jacobian()
    np.testing.assert_allclose(A[:, 6:], -np.diag(lin.row_scale[0]), rtol=0, atol=1e-15)
    np.testing.assert_allclose(A[:, :6], lin.A[0], rtol=0, atol=1e-15)
    np.testing.assert_allclose(b, lin.b[0], rtol=0, atol=1e-15)


@pytest.mark.parametrize("name", ["huber", "cauchy"])
def test_robust_loss_formulas_are_gtsams(name):
    L = as_loss(name)
    est = {"huber": gtsam.noiseModel.mEstimator.Huber, "cauchy": gtsam.noiseModel.mEstimator.Cauchy}[name].Create(
        L.k)
    for u in (-7.3, -1.5, -0.2, 0.0, 0.4, 1.2, 2.5, 40.0):
        assert L.rho(np.array([u]))[0] == pytest.approx(est.loss(u), rel=1e-12, abs=1e-15)
        assert L.weight(np.array([u]))[0] == pytest.approx(est.weight(u), rel=1e-12)
    with pytest.raises(ValueError, match="loss"):
        as_loss("tukey")
    with pytest.raises(ValueError, match="tuning constant"):
        RobustLoss("huber", -1.0)


@pytest.mark.parametrize("loss", ["none", "huber"])
@pytest.mark.parametrize("model", ["wnoa", "random_walk"])
def test_smoother_equals_the_custom_factor_path(robot, short, loss, model):
    """Poses and marginal covariances of the vectorized smoother equal those of the
    CustomFactor graph solved by the same loop, with gtsam.Marginals on it (1e-9)."""
    sim, Z = short
    prior = MotionPrior(model=model, psd_rot=1e-2, psd_trans=1e-3)
    kw = dict(prior=prior, loss=loss, gate_probability=None, rel_tol=0.0, step_tol=1e-12, max_iterations=50)
    a = smooth_trajectory(robot, sim.t, Z, marginals=True, marginals_relinearize=True, systematic=False, **kw)
    b = smooth_trajectory(robot, sim.t, Z, implementation="reference", **kw)
    assert a.stop_reason.startswith("converged") and b.stop_reason.startswith("converged")
    pos, ang = pose_errors(a.xyz_rpy, b.xyz_rpy)
    assert pos.max() < 1e-9 and ang.max() < 1e-9
    # twists (m/s, rad/s) are determined less sharply by the cost at round-off level than poses
    np.testing.assert_allclose(a.twist, b.twist, rtol=0, atol=1e-8)
    # gtsam.Marginals on the reference graph at the same estimate (the robust weights, and so
    # the covariances, move with the estimate: compare at one point)
    from cablepose.smoothing.smoother import _Problem

    prob = _Problem(robot, sim.t, Z, prior, None if model == "random_walk" else np.broadcast_to(prior.q, (79, 6)),
                    b.xyz_rpy, as_loss(loss), reference=True)
    vals = _values(a.xyz_rpy)
    if model == "wnoa":
        for k in range(len(sim.t)):
            vals.insert(twist_key(k), a.twist[k])
    # the reference problem's whole linear system at that point: its CustomFactor measurement graph, the
    # motion prior and GTSAM's WNOA factors with their exact covariance (_Problem.linearize)
    marg = gtsam.Marginals(prob.linearize(vals), vals)
    for k in range(0, len(sim.t), 7):
        ref = marg.marginalCovariance(pose_key(k))
        assert np.abs(a.covariance[k] - ref).max() <= 1e-9 * np.abs(ref).max()
        if model == "wnoa":
            ref_v = marg.marginalCovariance(twist_key(k))
            assert np.abs(a.twist_covariance[k] - ref_v).max() <= 1e-9 * np.abs(ref_v).max()


def test_wnoa_factor_error_and_covariance_are_the_formulas():
    rng = np.random.default_rng(5)
    for _ in range(10):
        q = rng.uniform(0.01, 5.0, 6)
        t0, dt = rng.uniform(0, 10), rng.uniform(1e-3, 0.2)
        T0 = gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(0, 0.5, 3)), rng.normal(0, 1, 3))
        T1 = T0.compose(gtsam.Pose3.Expmap(rng.normal(0, 0.2, 6)))
        v0, v1 = rng.normal(0, 1, 6), rng.normal(0, 1, 6)
        f = wnoa_factor(3, 4, t0, t0 + dt, q)
        vals = gtsam.Values()
        vals.insert(pose_key(3), T0)
        vals.insert(twist_key(3), v0)
        vals.insert(pose_key(4), T1)
        vals.insert(twist_key(4), v1)
        xi = gtsam.Pose3.Logmap(T0.between(T1))
        Jr_inv = np.linalg.inv(gtsam.Pose3.ExpmapDerivative(xi))  # right Jacobian of SE(3) at xi
        expected = np.concatenate([xi - dt * v0, Jr_inv @ v1 - v0])
        np.testing.assert_allclose(f.unwhitenedError(vals), expected, rtol=1e-9, atol=1e-12)
        Q = wnoa_covariance(dt, q)
        R = f.noiseModel().R()  # square-root information: R^T R = Q^-1
        np.testing.assert_allclose(np.linalg.inv(R.T @ R), Q, rtol=1e-9, atol=1e-18)
    # check values (dt = 0.01, q = 1): dt^3/3, dt^2/2, dt
    Q = wnoa_covariance(0.01, np.ones(6))
    assert Q[0, 0] == pytest.approx(3.3333333e-7) and Q[0, 6] == pytest.approx(5e-5) and Q[6, 6] == pytest.approx(0.01)
    assert Q[0, 1] == 0.0 and Q[0, 7] == 0.0


def test_random_walk_sigma_grows_with_sqrt_dt():
    p = MotionPrior(model="random_walk", rw_rot=0.02, rw_trans=0.003)
    np.testing.assert_allclose(p.between_sigmas(0.04), [0.004] * 3 + [0.0006] * 3)
    np.testing.assert_allclose(p.between_sigmas(0.01) * 2, p.between_sigmas(0.04))
    with pytest.raises(ValueError, match="psd_rot"):
        MotionPrior(psd_rot=-1.0, psd_trans=1.0)
    with pytest.raises(ValueError, match="model"):
        MotionPrior(model="constant_velocity")


def test_noise_free_constant_twist_motion_is_recovered_exactly():
    """A pose chain moving with a constant body twist is the WNOA prior's mean: the smoother
    graph (prior only, poses pinned by strong priors) returns that twist at every sample."""
    t = np.linspace(0.0, 1.0, 21)
    w = np.array([0.3, -0.2, 0.5, 0.4, 0.1, -0.3])
    poses = [gtsam.Pose3.Expmap(w * tk) for tk in t]
    M = np.array([P.matrix() for P in poses])
    V0 = initial_twists(M, t)
    np.testing.assert_allclose(V0, np.tile(w, (21, 1)), atol=1e-12)
    g = motion_factors(t, MotionPrior(psd_rot=1.0, psd_trans=1.0))
    vals = gtsam.Values()
    for k, P in enumerate(poses):
        vals.insert(pose_key(k), P)
        vals.insert(twist_key(k), np.zeros(6))
        g.add(gtsam.PriorFactorPose3(pose_key(k), P, gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
    ordering = gtsam.Ordering()
    for k in range(21):
        ordering.push_back(pose_key(k))
        ordering.push_back(twist_key(k))
    out, rep = gauss_newton(vals, g.linearize, g.error, ordering, rel_tol=1e-15, step_tol=1e-13)
    assert rep.converged
    V = np.array([out.atVector(twist_key(k)) for k in range(21)])
    np.testing.assert_allclose(V, np.tile(w, (21, 1)), atol=1e-8)


class _Scalar:
    """One unknown for the toy Gauss-Newton problems below (``retract(delta, alpha)`` as ChainValues')."""

    def __init__(self, x):
        self.x = float(x)

    def retract(self, delta, alpha=1.0):
        return _Scalar(self.x + alpha * float(delta[0]))


class _System:
    def __init__(self, g):
        self.g = np.array([g])


def _overshooting(h_true, h_model, floor=10_000.0):
    """cost floor + h_true x^2 / 2, linearized with curvature h_model: for h_true near 2 h_model
    every full step overshoots the minimum and gains a small part of what its model predicts (as
    one-sided penalty rows switching on and off between steps do)."""
    cost = lambda v: floor + 0.5 * h_true * v.x ** 2  # noqa: E731
    linearize = lambda v: _System(-h_true * v.x)  # noqa: E731
    solve = lambda s: (s.g / h_model, None)  # noqa: E731
    return cost, linearize, solve


def test_spread_stop_waits_while_the_linear_model_predicts_a_large_decrease():
    """``spread_tol``: an accepted step gaining at most spread_tol sqrt(2 cost) ends the solve;
    with ``spread_predicted`` only if that step's model also predicted at most
    spread_predicted sqrt(2 cost). Overshooting steps (each realizing a tenth of the predicted
    decrease) stop the plain rule with an excess cost of several chi-square stds left; the guarded
    rule goes on until the model itself expects less than two."""
    cost, linearize, solve = _overshooting(1.9, 1.0)
    spread = np.sqrt(2 * 10_000.0)
    x0 = np.sqrt(2 * 1000.0 / 1.9)  # excess cost 1000
    kw = dict(solve=solve, max_iterations=100, rel_tol=0.0, step_tol=0.0, decrement_tol=1.0, spread_tol=1.0)
    plain, rep_plain = gauss_newton(_Scalar(x0), linearize, cost, **kw)
    guarded, rep = gauss_newton(_Scalar(x0), linearize, cost, spread_predicted=2.0, **kw)
    assert rep_plain.converged and rep.converged and "sqrt(2 cost)" in rep.stop_reason
    assert cost(plain) - 10_000.0 > 2 * spread  # stopped by the small realized decrease alone
    assert cost(guarded) - 10_000.0 < spread  # the model's prediction (1.9 x the excess) below 2 spreads
    assert rep.iterations > rep_plain.iterations
    # a model that is right: the first step reaches the minimum, the next one gains nothing and stops
    cost, linearize, solve = _overshooting(1.0, 1.0)
    exact, rep = gauss_newton(_Scalar(x0), linearize, cost, spread_predicted=2.0, **kw)
    assert rep.converged and rep.iterations == 2 and abs(exact.x) < 1e-12
