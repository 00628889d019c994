"""Physics in the graph (issue 21 item 2): the Newton-Euler model between consecutive WNOA
states, its GTSAM factor, its blocks in the compiled chain and the smoother's ``dynamics``."""

import dataclasses

import gtsam
import numpy as np
import pytest

from cablepose.errors import RobotFileError
from cablepose.factors import DynamicsFactor
from cablepose.models.dynamics import accelerations, dynamics_residual, dynamics_residual_chain, dynamics_sigmas
from cablepose.models.robot import load_robot, robot_from_dict
from cablepose.models.rotations import pose_from_xyz_rpy, rotation_from_rpy
from cablepose.models.statics import GRAVITY_MPS2, statics_residual, statics_sigmas, wrench_matrix
from cablepose.smoothing.motion import pose_key, twist_key
from cablepose.smoothing.physics import DynamicsTerms

from conftest import numerical_jacobian, random_workspace_poses


@pytest.fixture(scope="module")
def swing():
    """3 s of the simulator's pumped swing at 100 Hz (its dynamics: elastic cables, damping, hand)."""
    from cablepose.sim.dynamics import simulate_swing

    return simulate_swing(load_robot(), 3.0, 100.0)


def _states(rng, n, step=0.003):
    X0 = random_workspace_poses(rng, n)
    X1 = X0 + rng.normal(0, step, X0.shape)
    W0 = rng.normal(0, 0.4, (n, 6))
    W1 = W0 + rng.normal(0, 0.05, (n, 6))
    return X0, W0, X1, W1


def _res(robot, X0, W0, X1, W1, dt, **kw):
    return dynamics_residual(robot, rotation_from_rpy(X0[:, 3:]), X0[:, :3], W0, rotation_from_rpy(X1[:, 3:]),
                             X1[:, :3], W1, dt, **kw)


def test_at_rest_it_is_the_statics_residual(robot):
    """Zero twists, the same pose at both ends: the statics rows, noise and Jacobian (split over the
    two poses), with the statics' tension-deficit std (the force std); by default the dynamics
    counts a deficit in the least-squares tension's own std, which is never smaller."""
    rng = np.random.default_rng(0)
    X = random_workspace_poses(rng, 10)
    R = rotation_from_rpy(X[:, 3:])
    zero = np.zeros((10, 6))
    own = dynamics_residual(robot, R, X[:, :3], zero, R, X[:, :3], zero, 0.01, jacobians=False)
    mg = robot.mass_kg * float(np.linalg.norm(GRAVITY_MPS2))
    assert (own.penalty_std_n >= mg * own.sigmas[:, :1] * (1 - 1e-12)).all()
    assert (own.penalty_std_n > 2 * mg * own.sigmas[:, :1]).any()
    d = dynamics_residual(robot, R, X[:, :3], zero, R, X[:, :3], zero, 0.01,
                          penalty_std_n=robot.statics_force_std_n)
    s = statics_residual(robot, R, X[:, :3])
    np.testing.assert_allclose(d.residual[:, :6], own.residual[:, :6], rtol=1e-12, atol=1e-12)
    active = own.residual[:, 6:] > 0
    np.testing.assert_allclose(own.residual[:, 6:][active] * own.penalty_std_n[active],
                               d.residual[:, 6:][active] * robot.statics_force_std_n, rtol=1e-9)
    np.testing.assert_allclose(d.residual, s.residual, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(d.sigmas, np.broadcast_to(statics_sigmas(robot), (10, 6)), rtol=1e-12)
    np.testing.assert_allclose(d.jacobians[0] + d.jacobians[2], s.jacobian, atol=1e-8 * np.abs(s.jacobian).max())
    np.testing.assert_allclose(d.tensions_n, s.tensions_n, rtol=1e-9)


def test_residual_equals_an_independent_newton_euler_least_squares(robot):
    """e = S (W x + w_hat) at the weighted least-squares x, with w_hat written out from
    Newton-Euler about P here (same pose at both ends, so W and R are the pose's)."""
    rng = np.random.default_rng(1)
    X = random_workspace_poses(rng, 8)
    W0 = rng.normal(0, 0.5, (8, 6))
    W1 = W0 + rng.normal(0, 0.02, (8, 6))
    dt = 0.01
    d = _res(robot, X, W0, X, W1, dt)
    R = rotation_from_rpy(X[:, 3:])
    Wm, _ = wrench_matrix(robot, R, X[:, :3])
    m, rG, I = robot.mass_kg, robot.center_of_mass_m, robot.inertia_kg_m2
    g = np.array([0, 0, -9.81])
    for k in range(len(X)):
        om, v = (W0[k, :3] + W1[k, :3]) / 2, (W0[k, 3:] + W1[k, 3:]) / 2
        al, dv = (W1[k, :3] - W0[k, :3]) / dt, (W1[k, 3:] - W0[k, 3:]) / dt
        aP = R[k] @ (dv + np.cross(om, v))  # world acceleration of P
        aG = aP + R[k] @ (np.cross(al, rG) + np.cross(om, np.cross(om, rG)))
        # cable wrench W tau must supply m aG - m g, and about P: r_PG x m (aG - g) + R (I al + om x I om)
        need = np.r_[m * (aG - g), np.cross(R[k] @ rG, m * (aG - g)) + R[k] @ (I @ al + np.cross(om, I @ om))]
        S = 1.0 / d.sigmas[k]
        x, *_ = np.linalg.lstsq(S[:, None] * Wm[k], S * need, rcond=None)
        np.testing.assert_allclose(d.residual[k, :6], S * (Wm[k] @ x - need) / (m * 9.81), atol=1e-8)
        np.testing.assert_allclose(d.tensions_n[k], x, rtol=1e-8, atol=1e-7)


def test_the_simulators_swing_satisfies_it_and_a_tilt_does_not(robot, swing):
    """At the simulated truth (pose, body twist) the Newton-Euler rows are within their noise;
    the same motion 2 deg tilted in roll is not."""
    X, V, t = swing.truth, swing.twist_body, swing.t
    d = _res(robot, X[:-1], V[:-1], X[1:], V[1:], np.diff(t), jacobians=False)
    chi = np.sum(d.residual[:, :6] ** 2, axis=1)
    assert d.valid.all()
    assert np.median(chi) < 0.5 and np.percentile(chi, 99) < 9.2  # 2 dof: the 99% quantile is 9.2
    Xt = X.copy()
    Xt[:, 3] += np.deg2rad(2.0)
    dt_ = _res(robot, Xt[:-1], V[:-1], Xt[1:], V[1:], np.diff(t), jacobians=False)
    assert np.median(np.sum(dt_.residual[:, :6] ** 2, axis=1)) > 2 * np.median(chi) + 0.3
    # the motion matters: the same poses at rest (the statics rows, same noise) do not fit
    om, al, aG, _ = accelerations(robot, V[:-1], V[1:], np.diff(t))
    assert np.abs(om).max() > 0.5 and np.abs(aG).max() > 0.3
    Z = np.zeros_like(V)
    still = _res(robot, X[:-1], Z[:-1], X[1:], Z[1:], np.diff(t), jacobians=False, sigmas=d.sigmas)
    assert np.median(np.sum(still.residual[:, :6] ** 2, axis=1)) > 3 * np.median(chi)


@pytest.mark.parametrize("seed", [0, 1])
def test_jacobians_match_numerical_derivatives(robot, seed):
    """Poses through Pose3.retract, twists by plain vector perturbation (noise held, as the factor)."""
    rng = np.random.default_rng(seed)
    X0, W0, X1, W1 = _states(rng, 3)
    dt = 0.01
    for k in range(3):
        a = [pose_from_xyz_rpy(X0[k]), W0[k], pose_from_xyz_rpy(X1[k]), W1[k]]
        base = dynamics_residual(robot, a[0].rotation().matrix()[None], a[0].translation()[None], a[1][None],
                                 a[2].rotation().matrix()[None], a[2].translation()[None], a[3][None], dt)
        sig = np.concatenate([base.sigmas, base.penalty_std_n], axis=1)  # the noise and deficit std, held

        def f(b, sig=sig):
            return dynamics_residual(robot, b[0].rotation().matrix()[None], b[0].translation()[None], b[1][None],
                                     b[2].rotation().matrix()[None], b[2].translation()[None], b[3][None], dt,
                                     jacobians=False, sigmas=sig).residual[0]

        for i in range(4):
            if i in (0, 2):
                Jn = numerical_jacobian(lambda P, a=a, i=i: f(a[:i] + [P] + a[i + 1:]), a[i])
            else:
                cols = []
                for j in range(6):
                    e = np.zeros(6)
                    e[j] = 1e-6
                    cols.append((f(a[:i] + [a[i] + e] + a[i + 1:]) - f(a[:i] + [a[i] - e] + a[i + 1:])) / 2e-6)
                Jn = np.stack(cols, axis=-1)
            np.testing.assert_allclose(base.jacobians[i][0], Jn, atol=2e-6 * max(1.0, np.abs(Jn).max()))
        assert (base.residual[0, 6:] > 0).any() or k < 2  # random twists: some tension negative somewhere


def test_noise_grows_with_the_motion_and_the_declared_uncertainty(robot):
    om = np.array([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0]])
    al = np.array([[0.0, 0.0, 0.0], [0.0, 5.0, 0.0]])
    tq = al @ robot.inertia_kg_m2.T + np.cross(om, om @ robot.inertia_kg_m2.T)
    f = np.array([[0, 0, -1.0], [0, 0, -1.0]])
    s = dynamics_sigmas(robot, om, al, tq, f)
    np.testing.assert_allclose(s[0], statics_sigmas(robot), rtol=1e-12)
    assert np.all(s[1] > s[0])
    # c (|alpha| + |omega|^2) / g on the force: 5 mm x 9 / 9.81 against 0.5 N / (m g)
    mg = robot.mass_kg * 9.81
    np.testing.assert_allclose(s[1, 0], np.hypot(0.5 / mg, 0.005 * 9.0 / 9.81), rtol=1e-12)
    exact = dataclasses.replace(robot, center_of_mass_std_m=0.0, inertia_std_kg_m2=0.0, mass_std_kg=0.0)
    np.testing.assert_allclose(dynamics_sigmas(exact, om, al, tq, f)[1],
                               [0.5 / mg] * 3 + [0.05 / mg] * 3, rtol=1e-12)


def test_chain_evaluation_equals_the_per_interval_one(robot):
    """dynamics_residual_chain (each pose's cable geometry once) is dynamics_residual on the
    consecutive pairs: residual, Jacobians, tensions, noise and deficit std."""
    rng = np.random.default_rng(9)
    N = 7
    X = random_workspace_poses(rng, 1) + np.cumsum(rng.normal(0, 0.01, (N, 6)), axis=0)
    W = rng.normal(0, 0.5, (N, 6))
    dt = rng.uniform(0.008, 0.012, N - 1)
    R = rotation_from_rpy(X[:, 3:])
    a = dynamics_residual_chain(robot, R, X[:, :3], W, dt)
    b = dynamics_residual(robot, R[:-1], X[:-1, :3], W[:-1], R[1:], X[1:, :3], W[1:], dt)
    assert (a.residual[:, 6:] > 0).any()  # some penalty rows active
    for u, v in [(a.residual, b.residual), (a.tensions_n, b.tensions_n), (a.sigmas, b.sigmas),
                 (a.penalty_std_n, b.penalty_std_n), *zip(a.jacobians, b.jacobians)]:
        np.testing.assert_allclose(u, v, rtol=1e-12, atol=1e-12 * max(1.0, np.abs(v).max()))


def test_intervals_shorter_than_the_correlation_time_share_its_information(robot):
    """correlation_s: an interval of dt < correlation_s gets the noise times sqrt(correlation_s /
    dt) (10 intervals of 1 ms carry the information of one of 10 ms); longer ones are unchanged."""
    rng = np.random.default_rng(3)
    X0, W0, X1, W1 = _states(rng, 4)
    for dt, factor in ((0.001, np.sqrt(10.0)), (0.01, 1.0), (0.05, 1.0)):
        a = _res(robot, X0, W0, X1, W1, dt, jacobians=False)
        b = _res(robot, X0, W0, X1, W1, dt, jacobians=False, correlation_s=0.01)
        np.testing.assert_allclose(b.sigmas, factor * a.sigmas, rtol=1e-12)
        if factor == 1.0:
            np.testing.assert_allclose(b.residual, a.residual, rtol=1e-12)
        else:
            np.testing.assert_allclose(b.residual[:, :6], a.residual[:, :6] / factor, rtol=1e-9,
                                       atol=1e-9 * np.abs(a.residual[:, :6]).max())


def test_factor_error_and_jacobians(robot):
    rng = np.random.default_rng(4)
    X0, W0, X1, W1 = _states(rng, 1)
    keys = [pose_key(5), twist_key(5), pose_key(6), twist_key(6)]
    f = DynamicsFactor(*keys, 0.01, robot)
    v = gtsam.Values()
    v.insert(keys[0], pose_from_xyz_rpy(X0[0]))
    v.insert(keys[1], W0[0])
    v.insert(keys[2], pose_from_xyz_rpy(X1[0]))
    v.insert(keys[3], W1[0])
    ref = _res(robot, X0, W0, X1, W1, 0.01)
    np.testing.assert_allclose(f.unwhitenedError(v), ref.residual[0], rtol=1e-9, atol=1e-9)
    lf = f.linearize(v)
    A, b = lf.jacobian()
    np.testing.assert_allclose(A, np.concatenate([J[0] for J in ref.jacobians], axis=1), rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(b, -ref.residual[0], rtol=1e-9, atol=1e-9)
    with pytest.raises(ValueError, match="dt_s"):
        DynamicsFactor(*keys, 0.0, robot)


def test_chain_blocks_equal_gtsam_factors(robot):
    """DynamicsTerms' vectorized blocks are the GTSAM factors' Gauss-Newton system, term for term."""
    from cablepose.smoothing.chain import ChainValues

    rng = np.random.default_rng(6)
    N = 5
    X = random_workspace_poses(rng, 1) + np.cumsum(rng.normal(0, 0.003, (N, 6)), axis=0)
    W = rng.normal(0, 0.3, (N, 6))
    t = np.cumsum(np.r_[0.0, rng.uniform(0.008, 0.012, N - 1)])
    terms = DynamicsTerms(robot, t)
    M = np.stack([pose_from_xyz_rpy(x).matrix() for x in X])
    D, U, g = np.zeros((N, 12, 12)), np.zeros((N - 1, 12, 12)), np.zeros((N, 12))
    cost = terms.add_to_chain(ChainValues.from_matrices(M, W), D, U, g)
    v = gtsam.Values()
    for k in range(N):
        v.insert(pose_key(k), gtsam.Pose3(M[k]))
        v.insert(twist_key(k), W[k])
    graph = terms.factors()
    H, eta = graph.linearize(v).hessian()
    order = [pose_key(k) if j == 0 else twist_key(k) for k in range(N) for j in (0, 1)]
    assert sorted(order) == order  # GTSAM's default ordering of these keys is the chain's
    Hc = np.zeros((12 * N, 12 * N))
    for k in range(N):
        Hc[12 * k:12 * k + 12, 12 * k:12 * k + 12] = D[k]
        if k < N - 1:
            Hc[12 * k:12 * k + 12, 12 * k + 12:12 * k + 24] = U[k]
            Hc[12 * k + 12:12 * k + 24, 12 * k:12 * k + 12] = U[k].T
    np.testing.assert_allclose(Hc, H, rtol=1e-8, atol=1e-8 * np.abs(H).max())
    np.testing.assert_allclose(g.ravel(), eta, rtol=1e-8, atol=1e-8 * np.abs(eta).max())
    np.testing.assert_allclose(cost, graph.error(v), rtol=1e-10)
    np.testing.assert_allclose(terms.cost(ChainValues.from_matrices(M, W)), cost, rtol=1e-12)


def test_robot_file_inertia_std_key():
    import tomllib

    from cablepose.models.robot import default_robot_path

    doc = tomllib.loads(default_robot_path().read_text())
    assert robot_from_dict(dict(doc, platform=dict(doc["platform"], inertia_std_kg_m2=0.03)), "x.toml"
                           ).inertia_std_kg_m2 == 0.03
    with pytest.raises(RobotFileError, match="inertia_std_kg_m2"):
        robot_from_dict(dict(doc, platform=dict(doc["platform"], inertia_std_kg_m2=-0.01)), "x.toml")
    bare = {k: v for k, v in doc["platform"].items() if k != "inertia_std_kg_m2"}
    assert robot_from_dict(dict(doc, platform=bare), "x.toml").inertia_std_kg_m2 == 0.0
    assert load_robot().inertia_std_kg_m2 == 0.02  # the shipped prototype declares it



def test_dynamics_option_is_refused_where_it_has_no_meaning(tmp_path, robot):
    import pandas as pd

    import cablepose
    from cablepose.errors import OptionError
    from cablepose.models.measurements import predict
    from cablepose.models.robot import default_robot_path

    X = np.tile([0.0, 0.0, 0.5, 0.0, 0.0, 0.0], (5, 1))
    h = predict(robot, rotation_from_rpy(X[:, 3:]), X[:, :3], jacobians=False).h
    log = tmp_path / "still.csv"
    frame = pd.DataFrame(h, columns=list(robot.channel_names))
    frame.insert(0, "t", np.arange(5) * 0.01)
    frame.to_csv(log, index=False)
    with pytest.raises(OptionError, match="only mode smooth"):
        cablepose.estimate(log, mode="dk", dynamics=True)
    with pytest.raises(OptionError, match="WNOA"):
        cablepose.estimate(log, mode="smooth", dynamics=True, prior_model="random_walk")
    with pytest.raises(OptionError, match="mode window has no statics"):
        cablepose.estimate(log, mode="window", statics=True)
    six = load_robot(default_robot_path().with_name("nist_robocrane_6cable.toml"))
    with pytest.raises(ValueError, match="balances any wrench"):
        DynamicsTerms(six, np.arange(3) * 0.01)


def _noisy(robot, swing, seed):
    rng = np.random.default_rng(seed)
    return swing.clean + rng.normal(size=swing.clean.shape) * robot.channel_std


def test_smoother_with_dynamics_follows_newton_euler(robot, swing):
    """sli on 3 s of the simulated swing: with the dynamics factor the smoothed states satisfy
    Newton-Euler (median squared residual, tension penalty included, at the truth's noise: below
    the 2-dof chi-square median 1.39, and lower than without), every row keeps a pose, and the
    tilt is not made worse beyond 10% (the accuracy gain is measured on the whole swing,
    experiments/physics_factors.py)."""
    from cablepose.evaluation import ape
    from cablepose.smoothing.smoother import smooth_trajectory

    Z = _noisy(robot, swing, 1)
    T, VT, dt = swing.truth, swing.twist_body, np.diff(swing.t)
    sig = _res(robot, T[:-1], VT[:-1], T[1:], VT[1:], dt, jacobians=False).sigmas  # the truth's noise, both
    chi, rot = {}, {}
    for dyn in (False, True):
        r = smooth_trajectory(robot, swing.t, Z, sensors="sli", dynamics=dyn)
        assert r.xyz_rpy.shape == (len(swing.t), 6) and np.isfinite(r.xyz_rpy).all()
        assert "not converged" not in r.stop_reason
        X, V = r.xyz_rpy, r.twist
        d = _res(robot, X[:-1], V[:-1], X[1:], V[1:], dt, jacobians=False, sigmas=sig)
        chi[dyn] = np.median(np.sum(d.residual ** 2, axis=1))
        rot[dyn] = np.rad2deg(ape(X, swing.truth)[1].mean())
    assert chi[True] < min(1.39, chi[False]), chi
    assert rot[True] < 1.1 * rot[False], rot


def test_unconverged_physics_falls_back_to_the_smoother_without_it(robot, swing, monkeypatch):
    """sl on the same 3 s with the physics solve's own stopping rules off (one solve, no
    statistical stop): it reaches its iteration limit; the smoother then keeps its own solution
    without the physics (to the solver's tolerance: it re-solves from there), with the reason in
    the note. (With the default rules sl converges here.)"""
    import cablepose.smoothing.smoother as sm

    Z = _noisy(robot, swing, 1)
    a = sm.smooth_trajectory(robot, swing.t, Z, sensors="sl")
    assert "not converged" not in sm.smooth_trajectory(robot, swing.t, Z, sensors="sl", dynamics=True).stop_reason
    for name, value in (("PHYSICS_ATTEMPTS", 1), ("PHYSICS_REL_TOL", 0.0), ("PHYSICS_DECREMENT_TOL", 0.0),
                        ("PHYSICS_DECREMENT_SPREAD", 0.0), ("DYNAMICS_STOP_SPREAD", 0.0)):
        monkeypatch.setattr(sm, name, value)
    b = sm.smooth_trajectory(robot, swing.t, Z, sensors="sl", dynamics=True, max_iterations=3)
    assert "physics factor(s) not converged" in b.stop_reason
    np.testing.assert_allclose(b.xyz_rpy, a.xyz_rpy, atol=1e-4)
    assert (b.status == a.status).all()


def test_gtsam_path_equals_the_compiled_chain(robot, swing):
    """The DynamicsFactor graph (GTSAM's elimination) and the vectorized chain blocks give the
    same smoothed trajectory (to the stopping tolerance: 1 mm / 1 mrad against a std of about
    1.5 mm / 5 mrad). The GTSAM path keeps the file's centre of mass (no estimated offset), so
    the chain is compared with ``dynamics_com=False``, the same model."""
    from cablepose.smoothing.smoother import smooth_trajectory

    n = 40
    Z = _noisy(robot, swing, 2)[:n]
    a = smooth_trajectory(robot, swing.t[:n], Z, sensors="sli", dynamics=True, gate_probability=None,
                          dynamics_com=False)
    b = smooth_trajectory(robot, swing.t[:n], Z, sensors="sli", dynamics=True, gate_probability=None,
                          implementation="gtsam")
    from cablepose.smoothing.smoother import PHYSICS_DECREMENT_TOL

    assert a.engine.startswith("compiled") and b.engine.startswith("gtsam")
    assert "converged" in a.stop_reason and "converged" in b.stop_reason
    # both stop where the predicted decrease is below the tolerance: the same minimum within it
    assert abs(a.error_history[-1] - b.error_history[-1]) < 2 * PHYSICS_DECREMENT_TOL
    np.testing.assert_allclose(a.xyz_rpy, b.xyz_rpy, atol=1e-3)


def test_smoother_statics_fixes_the_tilt_on_a_quasi_static_log(robot):
    """sl on 300 samples of the eq. 18 path (quasi-static, Table 3 Gaussian errors): the statics
    rows on every pose of the smoother bring the tilt error down."""
    from cablepose.evaluation import ape
    from cablepose.sim.errors import load_errors, shipped_errors
    from cablepose.sim.simulate import simulate
    from cablepose.sim.trajectories import paper_trajectory
    from cablepose.smoothing.smoother import smooth_trajectory

    errors = load_errors(robot, shipped_errors("table3_gaussian"))
    sim = simulate(robot, paper_trajectory(samples=300), errors, seed=3)
    rot = {}
    for st in (False, True):
        r = smooth_trajectory(robot, sim.t, sim.measurements, sensors="sl", statics=st)
        rot[st] = np.rad2deg(ape(r.xyz_rpy, sim.truth)[1].mean())
    assert rot[True] < 0.6 * rot[False], rot


def _chain_states(robot, rng, N=30):
    X = random_workspace_poses(rng, 1) + np.cumsum(rng.normal(0, 0.01, (N, 6)), axis=0)
    X[N // 2, 0] = np.nan  # no cable geometry at this pose: both of its intervals are invalid
    W = rng.normal(0, 0.8, (N, 6))
    t = np.concatenate([[0.0], np.cumsum(rng.uniform(0.002, 0.015, N - 1))])  # some below the correlation time
    return X, W, t


@pytest.mark.parametrize("floor", [0.0, 30.0, -np.inf])
def test_compiled_blocks_equal_the_numpy_model(robot, floor):
    """The compiled twin (smoothing.dynamics_kernels, DynamicsTerms' default) gives the numpy
    model's residuals, tensions, noise, tension-deficit std, validity and Jacobian blocks, and
    the same Gauss-Newton blocks D, U, g and cost, with the noise evaluated and held, damping on,
    an invalid pose (NaN rows, nothing added), intervals shorter than the correlation time, and
    the tension penalty active (floor 30 N), at 0 N or off (-inf)."""
    from cablepose.smoothing.chain import ChainValues
    from cablepose.smoothing.physics import DYNAMICS_CORRELATION_S

    rng = np.random.default_rng(11)
    X, W, t = _chain_states(robot, rng)
    N = len(t)
    M4 = np.zeros((N, 4, 4))
    M4[:, :3, :3], M4[:, :3, 3], M4[:, 3, 3] = rotation_from_rpy(X[:, 3:]), X[:, :3], 1.0
    values = ChainValues.from_matrices(M4, W)
    terms = {k: DynamicsTerms(robot, t, tension_floor_n=0.0 if not np.isfinite(floor) else floor, kernel=k)
             for k in ("numba", "numpy")}
    if not np.isfinite(floor):
        for d in terms.values():
            d.penalty = False
    ref = dynamics_residual_chain(robot, values.R, values.p, values.W, np.diff(t), correlation_s=DYNAMICS_CORRELATION_S,
                                  tension_floor_n=floor)
    assert (~ref.valid).sum() == 2 and ref.valid.sum() == N - 3
    if floor == 30.0:
        assert (ref.residual[ref.valid, 6:] > 0).any()
    _, got = terms["numba"].compiled(values.R, values.p, values.W, True, store_jacobians=True)
    ok = ref.valid
    np.testing.assert_array_equal(got.valid, ok)
    assert np.isnan(got.residual[~ok]).all()
    for u, v in [(got.residual[ok], ref.residual[ok]), (got.tensions_n[ok], ref.tensions_n[ok]),
                 (got.sigmas, ref.sigmas), (got.penalty_std_n, ref.penalty_std_n),
                 *((a[ok], b[ok]) for a, b in zip(got.jacobians, ref.jacobians))]:
        np.testing.assert_allclose(u, v, rtol=1e-7, atol=1e-7 * np.abs(v).max())
    for held in (False, True):  # first linearization: the noise evaluated; then held (and damping)
        out = {}
        for k, d in terms.items():
            if held:
                d.damping = 0.01
            D, U, g = np.zeros((N, 12, 12)), np.zeros((N - 1, 12, 12)), np.zeros((N, 12))
            c = d.add_to_chain(values, D, U, g)
            out[k] = (c, D, U, g, d.cost(values), d.invalid)
        a, b = out["numba"], out["numpy"]
        assert a[5] == b[5] == 2
        np.testing.assert_allclose(a[0], b[0], rtol=1e-9)
        np.testing.assert_allclose(a[4], b[4], rtol=1e-9)
        for u, v in zip(a[1:4], b[1:4]):
            np.testing.assert_allclose(u, v, rtol=1e-7, atol=1e-7 * np.abs(v).max())
        np.testing.assert_allclose(terms["numba"].sigmas, terms["numpy"].sigmas, rtol=1e-9)


def test_compiled_blocks_are_the_numerical_derivative(robot):
    """The compiled twin's Jacobian blocks (not only the numpy model's) against central
    differences through Pose3.retract (poses) and plain steps (twists), held noise."""
    rng = np.random.default_rng(12)
    N = 3
    X = random_workspace_poses(rng, 1) + np.cumsum(rng.normal(0, 0.01, (N, 6)), axis=0)
    W = rng.normal(0, 0.5, (N, 6))
    t = np.array([0.0, 0.01, 0.02])
    d = DynamicsTerms(robot, t, tension_floor_n=40.0, kernel="numba")
    T = [pose_from_xyz_rpy(x) for x in X]

    def res(poses, twists):
        R = np.array([p.rotation().matrix() for p in poses])
        p = np.array([p.translation() for p in poses])
        return d.compiled(R, p, twists, False)[1].residual

    base = d.compiled(np.array([p.rotation().matrix() for p in T]), X[:, :3].copy(), W, True,
                      store_jacobians=True)[1]
    assert base.valid.all() and (base.residual[:, 6:] > 0).any()
    h = 1e-5  # central differences: truncation ~h^2, round-off ~1e-16 |r| / h
    for k in range(N - 1):
        for j, block in ((k, 0), (k + 1, 2)):
            num = np.empty((10, 6))
            for c in range(6):
                e = np.zeros(6)
                e[c] = h
                up = list(T)
                dn = list(T)
                up[j], dn[j] = T[j].retract(e), T[j].retract(-e)
                num[:, c] = (res(up, W)[k] - res(dn, W)[k]) / (2 * h)
            np.testing.assert_allclose(base.jacobians[block][k], num, rtol=1e-5, atol=1e-6 * np.abs(num).max())
            num = np.empty((10, 6))
            for c in range(6):
                Wu, Wd = W.copy(), W.copy()
                Wu[j, c] += h
                Wd[j, c] -= h
                num[:, c] = (res(T, Wu)[k] - res(T, Wd)[k]) / (2 * h)
            np.testing.assert_allclose(base.jacobians[block + 1][k], num, rtol=1e-5, atol=1e-6 * np.abs(num).max())


def test_dynamics_solve_with_lengths_and_attitude_stops_at_the_cost_spread(robot, swing, monkeypatch):
    """li on the 3 s swing: the physics solve stops at an accepted step gaining at most one
    sqrt(2 cost) whose model predicted at most two (DYNAMICS_STOP_SPREAD); with the sl rule
    (a tenth of it) it takes more iterations for the same answer: the trajectories differ by less
    than a twentieth of the error against the truth. sl (its centre-of-mass offset estimated too)
    stops by the same rule.
    (The centre of mass fixed at the file's, ``dynamics_com=False``: with the offset estimated
    both rules stop after 5 iterations on this 3 s log, the offset's own steps setting the count.)"""
    from cablepose.evaluation import ape
    import cablepose.smoothing.smoother as sm

    Z = _noisy(robot, swing, 1)
    a = sm.smooth_trajectory(robot, swing.t, Z, sensors="li", dynamics=True, dynamics_com=False)
    assert "<= 1 sqrt(2 cost)" in a.stop_reason
    assert "<= 1 sqrt(2 cost)" in sm.smooth_trajectory(robot, swing.t, Z, sensors="sl", dynamics=True).stop_reason
    monkeypatch.setattr(sm, "DYNAMICS_STOP_SPREAD", sm.PHYSICS_DECREMENT_SPREAD)
    monkeypatch.setattr(sm, "DYNAMICS_STOP_PREDICTED", 0.0)
    b = sm.smooth_trajectory(robot, swing.t, Z, sensors="li", dynamics=True, dynamics_com=False)
    assert "<= 1 sqrt(2 cost)" not in b.stop_reason
    assert a.iterations[0] < b.iterations[0]
    err = ape(b.xyz_rpy, swing.truth)
    diff = ape(a.xyz_rpy, b.xyz_rpy)
    assert diff[0].mean() < 0.05 * err[0].mean() and diff[1].mean() < 0.05 * err[1].mean()
