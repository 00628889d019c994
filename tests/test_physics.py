"""Physics in the graph (issue 21): the statics model, its factor, and the statics rows in DK."""

import dataclasses

import gtsam
import numpy as np
import pytest

from cablepose.errors import RobotFileError
from cablepose.factors import StaticsFactor
from cablepose.models.measurements import predict
from cablepose.models.observability import observability
from cablepose.models.robot import load_robot, robot_from_dict
from cablepose.models.rotations import pose_from_xyz_rpy, rotation_from_rpy
from cablepose.models.statics import statics_residual, statics_sigmas, wrench_matrix
from cablepose.sim.statics import solve_statics
from cablepose.sim.trajectories import paper_trajectory
from cablepose.solvers.dk import solve_sample, solve_trajectory
from cablepose.solvers.termination import Status, set_b

from conftest import numerical_jacobian, random_workspace_poses


def _res(robot, T: gtsam.Pose3, **kw):
    M = T.matrix()
    return statics_residual(robot, M[None, :3, :3], M[None, :3, 3], **kw)


def test_zero_residual_and_spec_tensions_at_equilibrium(robot):
    st = solve_statics(robot, [[0.0, 0.0, 0.5, 0.0], [0.3, 0.1, 0.5, 0.0]])
    R = rotation_from_rpy(st.xyz_rpy[:, 3:])
    res = statics_residual(robot, R, st.xyz_rpy[:, :3])
    assert res.valid.all()
    assert np.abs(res.residual).max() < 1e-6
    # SPEC section 6 check values: the weighted least-squares tensions are the equilibrium's
    np.testing.assert_allclose(res.tensions_n[0], 55.30, atol=1e-2)
    np.testing.assert_allclose(res.tensions_n[1], [53.51, 74.49, 38.84, 50.66], atol=1e-2)


def test_residual_equals_an_independent_weighted_least_squares(robot):
    """e = S (W x + w_hat) at the weighted least-squares x, computed here with lstsq."""
    rng = np.random.default_rng(3)
    X = random_workspace_poses(rng, 20)
    R = rotation_from_rpy(X[:, 3:])
    res = statics_residual(robot, R, X[:, :3])
    W, _ = wrench_matrix(robot, R, X[:, :3])
    S = 1.0 / statics_sigmas(robot)
    mg = robot.mass_kg * 9.81
    for k in range(len(X)):
        rG = R[k] @ robot.center_of_mass_m
        w_hat = np.r_[0, 0, -1.0, np.cross(rG, [0, 0, -1.0])]
        x, *_ = np.linalg.lstsq(S[:, None] * W[k], -S * w_hat, rcond=None)
        np.testing.assert_allclose(res.residual[k, :6], S * (W[k] @ x + w_hat), atol=1e-8)
        np.testing.assert_allclose(res.tensions_n[k], mg * x, rtol=1e-9, atol=1e-8)
        pen = np.maximum(0.0, -mg * x) / robot.statics_force_std_n
        np.testing.assert_allclose(res.residual[k, 6:], pen, rtol=1e-9, atol=1e-9)


def test_level_platform_off_centre_check_values(robot):
    """Level platform at (0.3, 0.1, 0.5): not an equilibrium (it tilts by 1.6 / -6.2 deg): the
    residual is large in the moment rows; at the equilibrium tilt it vanishes."""
    res = statics_residual(robot, np.eye(3)[None], np.array([[0.3, 0.1, 0.5]]))
    # check value (shipped robot: 5 mm centre-of-mass std): 4.56 std, mostly the pitch moment
    assert np.linalg.norm(res.residual[0, :6]) == pytest.approx(4.560, abs=1e-3)
    assert np.argmax(np.abs(res.residual[0, :6])) == 4
    assert (res.residual[0, 6:] == 0).all()  # all tensions positive
    exact = dataclasses.replace(robot, center_of_mass_std_m=0.0)
    assert np.linalg.norm(statics_residual(exact, np.eye(3)[None], np.array([[0.3, 0.1, 0.5]])).residual[0, :6]) == pytest.approx(25.738, abs=1e-3)


def test_mass_drops_out_and_com_std_weighs_the_moment(robot):
    rng = np.random.default_rng(4)
    X = random_workspace_poses(rng, 10)
    R = rotation_from_rpy(X[:, 3:])
    heavy = dataclasses.replace(robot, mass_kg=2 * robot.mass_kg, statics_force_std_n=2 * robot.statics_force_std_n,
                                statics_moment_std_nm=2 * robot.statics_moment_std_nm)
    a = statics_residual(robot, R, X[:, :3])
    b = statics_residual(heavy, R, X[:, :3])
    np.testing.assert_allclose(a.residual[:, :6], b.residual[:, :6], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(b.tensions_n, 2 * a.tensions_n, rtol=1e-9)
    s0 = statics_sigmas(dataclasses.replace(robot, center_of_mass_std_m=0.0))
    s5 = statics_sigmas(dataclasses.replace(robot, center_of_mass_std_m=0.005))
    np.testing.assert_allclose(s5[[0, 1, 2, 5]], s0[[0, 1, 2, 5]])
    np.testing.assert_allclose(s5[3:5], np.hypot(s0[3:5], 0.005))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_jacobian_matches_numerical_derivative_through_retract(robot, seed):
    rng = np.random.default_rng(seed)
    for x in random_workspace_poses(rng, 4):
        T = pose_from_xyz_rpy(x)
        res = _res(robot, T)
        Jn = numerical_jacobian(lambda P: _res(robot, P, jacobians=False).residual[0], T)
        scale = max(1.0, np.abs(Jn).max())
        np.testing.assert_allclose(res.jacobian[0], Jn, atol=1e-6 * scale)


def test_penalty_rows_active_and_differentiated(robot):
    """A strongly tilted pose needs negative tensions: penalty rows active, Jacobian still right."""
    T = pose_from_xyz_rpy(np.array([0.3, 0.1, 0.5, 0.3, -0.3, 0.2]))
    res = _res(robot, T)
    assert (res.tensions_n[0] < 0).any() and (res.residual[0, 6:] > 0).any()
    Jn = numerical_jacobian(lambda P: _res(robot, P, jacobians=False).residual[0], T)
    np.testing.assert_allclose(res.jacobian[0], Jn, atol=1e-6 * np.abs(Jn).max())


def test_compiled_statics_equals_numpy(robot):
    from cablepose.solvers.kernels import available, statics_model_one

    if not available():
        pytest.skip("numba not importable")
    rng = np.random.default_rng(5)
    X = random_workspace_poses(rng, 30)
    R = rotation_from_rpy(X[:, 3:])
    ref = statics_residual(robot, R, X[:, :3])
    for k in range(len(X)):
        ok, e, J, tau = statics_model_one(robot, R[k], X[k, :3])
        assert ok
        np.testing.assert_allclose(e, ref.residual[k], rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(J, ref.jacobian[k], rtol=1e-8, atol=1e-8 * np.abs(ref.jacobian[k]).max())
        np.testing.assert_allclose(tau, ref.tensions_n[k], rtol=1e-9)


def test_statics_factor_error_and_jacobian(robot):
    T = pose_from_xyz_rpy(np.array([-0.2, 0.3, 0.7, 0.05, -0.04, 0.3]))
    f = StaticsFactor(7, robot)
    values = gtsam.Values()
    values.insert(7, T)
    np.testing.assert_allclose(f.unwhitenedError(values), _res(robot, T).residual[0])
    A, b = f.linearize(values).jacobian()

    def err(P):
        v = gtsam.Values()
        v.insert(7, P)
        return f.unwhitenedError(v)

    Jn = numerical_jacobian(err, T)
    np.testing.assert_allclose(A, Jn, atol=1e-6 * np.abs(Jn).max())
    np.testing.assert_allclose(b, -err(T))
    np.testing.assert_allclose(f.tensions_n(values), _res(robot, T).tensions_n[0])


def _noisy_equilibria(robot, count, seed):
    rng = np.random.default_rng(seed)
    C = paper_trajectory(rate_hz=0.5).controlled  # the eq. 18 path (reachable), every 2 cm
    st = solve_statics(robot, C[np.sort(rng.choice(len(C), count, replace=False))])
    X = st.xyz_rpy[st.converged & (st.tensions_n > 1.0).all(axis=1)]  # every cable taut
    assert len(X) >= 0.9 * count
    pred = predict(robot, rotation_from_rpy(X[:, 3:]), X[:, :3], jacobians=False)
    Z = pred.h + rng.normal(size=pred.h.shape) * robot.channel_std
    return X, Z


def _errors(X, est):
    from cablepose.evaluation import ape

    ep, eo = ape(est, X)
    return ep, eo


def test_dk_sl_with_statics_is_more_accurate_and_si_becomes_solvable(robot):
    X, Z = _noisy_equilibria(robot, 60, seed=11)
    term = set_b(robot, 3.0, max_position_std_m=np.inf, max_rotation_std_rad=np.inf)
    sl = {}
    for st in (False, True):
        res = [solve_sample(robot, Z[k], X[k], term, sensors="sl", statics=st) for k in range(len(X))]
        assert all(r.ok for r in res)
        sl[st] = _errors(X, np.array([r.xyz_rpy for r in res]))
    # orientation RMS at least 1.5x better (the CRB ratio is 2.2x), position better too
    assert np.sqrt(np.mean(sl[True][1] ** 2)) < np.sqrt(np.mean(sl[False][1] ** 2)) / 1.5
    assert np.sqrt(np.mean(sl[True][0] ** 2)) < np.sqrt(np.mean(sl[False][0] ** 2))
    si_plain = solve_sample(robot, Z[0], X[0], term, sensors="si")
    assert si_plain.status is Status.RANK_DEFICIENT
    si = [solve_sample(robot, Z[k], X[k], term, sensors="si", statics=True) for k in range(len(X))]
    # a pose, but resting on the statics model where the readings are blind: never a confident solution
    assert all(r.status is Status.POORLY_DETERMINED and "statics_only" in r.flags for r in si)
    ep, eo = _errors(X, np.array([r.xyz_rpy for r in si]))
    assert np.median(ep) < 0.15 and np.rad2deg(np.median(eo)) < 2.0


def test_statics_engines_agree(robot):
    from cablepose.solvers.kernels import available

    if not available():
        pytest.skip("numba not importable")
    X, Z = _noisy_equilibria(robot, 10, seed=12)
    term = set_b(robot, 3.0)
    for k in range(len(X)):
        guess = X[k] + np.r_[0.01, -0.01, 0.01, 0.02, -0.02, 0.02]
        a = solve_sample(robot, Z[k], guess, term, sensors="sl", statics=True, engine="numba")
        b = solve_sample(robot, Z[k], guess, term, sensors="sl", statics=True, engine="gtsam")
        assert a.status.has_pose and a.status == b.status and a.iterations == b.iterations
        np.testing.assert_allclose(a.xyz_rpy, b.xyz_rpy, atol=1e-9)
        np.testing.assert_allclose(a.covariance, b.covariance, rtol=1e-6, atol=1e-14)


def test_statics_factor_graph_path_from_the_truth(robot):
    """The CustomFactor graph (GaussNewtonOptimizer, no step halving) from the true pose: where
    plain Gauss-Newton converges it reaches the same solution as the compiled kernel."""
    X, Z = _noisy_equilibria(robot, 10, seed=12)
    term = set_b(robot, 3.0, max_position_std_m=np.inf, max_rotation_std_rad=np.inf)
    same = 0
    for k in range(len(X)):
        a = solve_sample(robot, Z[k], X[k], term, sensors="sl", statics=True)
        c = solve_sample(robot, Z[k], X[k], term, sensors="sl", statics=True, grouping="sample")
        if c.ok and c.iterations == a.iterations:
            np.testing.assert_allclose(a.xyz_rpy, c.xyz_rpy, atol=1e-9)
            same += 1
    assert same >= 5


def test_statics_covariance_is_the_bound(robot):
    """The DK covariance with statics is the statics CRB of models.observability at the pose."""
    X, Z = _noisy_equilibria(robot, 5, seed=13)
    term = set_b(robot, 3.0, max_position_std_m=np.inf, max_rotation_std_rad=np.inf)
    for k in range(len(X)):
        r = solve_sample(robot, Z[k], X[k], term, sensors="sl", statics=True)
        o = observability(robot, r.xyz_rpy[None], "sl", statics=True)
        np.testing.assert_allclose(r.covariance, o.covariance[0], rtol=1e-3, atol=1e-12)


def test_observability_with_statics(robot):
    X, _ = _noisy_equilibria(robot, 20, seed=14)
    plain = observability(robot, X, "sl")
    st = observability(robot, X, "sl", statics=True)
    assert (st.orientation_bound_rad < plain.orientation_bound_rad).all()
    assert np.median(plain.orientation_bound_rad / st.orientation_bound_rad) > 1.8
    assert observability(robot, X, "si").rank_deficient.all()
    assert not observability(robot, X, "si", statics=True).rank_deficient.any()


def test_trajectory_statics_keeps_rows_and_improves_sl(robot):
    X, Z = _noisy_equilibria(robot, 40, seed=15)
    order = np.argsort(X[:, 0])  # a rough path so the warm start matters
    X, Z = X[order], Z[order]
    term = set_b(robot, 3.0, max_position_std_m=0.05, max_rotation_std_rad=np.deg2rad(15))
    a = solve_trajectory(robot, Z, term, initial=X[0], sensors="sl")
    b = solve_trajectory(robot, Z, term, initial=X[0], sensors="sl", statics=True)
    assert len(b.status) == len(Z)
    eo_a = _errors(X, a.xyz_rpy)[1]
    eo_b = _errors(X, b.xyz_rpy)[1]
    assert np.nanmean(eo_b) < np.nanmean(eo_a)


def test_robot_file_physics_keys():
    from cablepose.models.robot import default_robot_path
    import tomllib

    doc = tomllib.loads(default_robot_path().read_text())
    r = robot_from_dict(doc, "x.toml")
    assert r.center_of_mass_std_m == 0.005 and r.mass_std_kg == 0.26
    bad = dict(doc, platform=dict(doc["platform"], center_of_mass_std_m=-1.0))
    with pytest.raises(RobotFileError, match="center_of_mass_std_m"):
        robot_from_dict(bad, "x.toml")
    bad = dict(doc, statics=dict(doc["statics"], model_force_std_n=0.0))
    with pytest.raises(RobotFileError, match="model_force_std_n"):
        robot_from_dict(bad, "x.toml")
    bare = dict(doc, platform={k: v for k, v in doc["platform"].items() if not k.endswith("_std_kg")
                               and not k.endswith("_std_m")})
    r = robot_from_dict(bare, "x.toml")
    assert r.center_of_mass_std_m == 0.0 and r.mass_std_kg == 0.0


def test_shipped_robot_loads(robot):
    assert load_robot().statics_force_std_n > 0


def test_slack_cables_are_dropped_and_flagged(robot):
    """A cable slack for the whole 0.12 s (100 Hz rows): sustained, its length and swivel are
    dropped (flags slack:l2;slack:sigma2, flag slack:cable2); one row below the threshold: flagged
    slack:cable3, its readings kept (a short slack leaves the readings in line:
    cablepose.solvers.slack); a NaN tension is not slack."""
    from cablepose.models.statics import slack_cables
    from cablepose.solvers.batch import solve_batch

    X, Z = _noisy_equilibria(robot, 12, seed=16)
    T = np.full((len(X), 4), 50.0)
    T[:, 1] = 0.0  # slack on every row
    T[5, 2] = robot.slack_tension_n - 0.1  # below the threshold, one row
    T[6, 0] = np.nan  # not measured: not slack
    s = slack_cables(robot, T)
    assert s.sum() == len(X) + 1 and s[:, 1].all() and s[5, 2]
    Z0, T0 = Z.copy(), T.copy()
    term = set_b(robot, 3.0)
    for run in (lambda **kw: solve_trajectory(robot, Z, term, initial=X[0], **kw),
                lambda **kw: solve_batch(robot, Z, term, **kw)):
        tr = run(tensions=T)
        np.testing.assert_array_equal(Z, Z0)  # inputs never modified
        np.testing.assert_array_equal(T, T0)
        for k in range(len(X)):
            toks = set(tr.flags[k].split(";"))
            assert {"slack:cable2", "slack:l2", "slack:sigma2"} <= toks
            assert ("slack:cable3" in toks) is (k == 5)
            assert not {"slack:l3", "slack:sigma3", "slack:cable1", "slack:l1"} & toks
        assert np.isnan(tr.residuals[:, [1, 5]]).all() and np.isfinite(tr.residuals[5, [2, 6]]).all()
        assert tr.ok.all()


def test_honest_std_keeps_the_statics_information(robot):
    from cablepose.solvers.honest import honest_std

    X, Z = _noisy_equilibria(robot, 30, seed=17)
    term = set_b(robot, 3.0, max_position_std_m=0.05, max_rotation_std_rad=np.deg2rad(15))
    tr = solve_trajectory(robot, Z, term, initial=X[0], sensors="sl", statics=True)
    factors = np.full(robot.n_channels, 1.5)  # force a recomputation
    with_st, _ = honest_std(robot, tr, term, factors=factors, statics=True)
    without, _ = honest_std(robot, tr, term, factors=factors)
    rot = lambda c: np.sqrt(np.trace(c[:, :3, :3], axis1=1, axis2=2))  # noqa: E731
    has = np.isfinite(with_st.covariance).all(axis=(1, 2))
    assert has.sum() >= 25
    # with statics: the sigmas x1.5 on the measurement rows only, so the std lies between 1x and 1.5x the solver's
    assert (rot(with_st.covariance[has]) < rot(without.covariance[has])).all()
    assert (rot(with_st.covariance[has]) >= rot(tr.covariance[has]) * (1 - 1e-9)).all()
    assert (rot(with_st.covariance[has]) <= 1.5 * rot(tr.covariance[has]) * (1 + 1e-9)).all()


def test_statics_conflict_gate_drops_the_statics_rows_on_a_moving_platform(robot):
    """A pose 8 deg off its equilibrium tilt (a swinging platform) read by sli: the statics rows
    disagree with the readings, so they are dropped (flag statics_conflict) and the result is the
    plain DK's; at a true equilibrium they are kept."""
    from cablepose.solvers.dk import statics_conflict

    X, Z = _noisy_equilibria(robot, 6, seed=18)
    term = set_b(robot, 3.0)
    rng = np.random.default_rng(19)
    for k in range(len(X)):
        tilted = X[k] + np.r_[0, 0, 0, np.deg2rad(8.0), np.deg2rad(-3.0), 0]
        pred = predict(robot, rotation_from_rpy(tilted[None, 3:]), tilted[None, :3], jacobians=False)
        z = pred.h[0] + rng.normal(size=robot.n_channels) * robot.channel_std
        a = solve_sample(robot, z, tilted, term, sensors="sli", statics=True)
        b = solve_sample(robot, z, tilted, term, sensors="sli")
        assert "statics_conflict" in a.flags and a.ok
        # the plain DK from another start (ITC 5 stops inside the thresholds): the same solution to ~mm / 0.1 deg
        np.testing.assert_allclose(a.xyz_rpy, b.xyz_rpy, atol=5e-3)
        c = solve_sample(robot, Z[k], X[k], term, sensors="sli", statics=True)
        assert "statics_conflict" not in c.flags
        assert statics_conflict(robot, c.world_T_platform) < statics_conflict(robot, a.world_T_platform)


def test_cli_slack_option_flags_slack_rows(tmp_path, robot):
    import pandas as pd

    from cablepose.cli import main

    X, Z = _noisy_equilibria(robot, 20, seed=20)
    from cablepose.io.logs import log_frame

    T = np.full((len(X), 4), 40.0)
    T[4, 2] = 0.0
    frame = log_frame(robot, 0.01 * np.arange(len(X)), Z, T)
    log = tmp_path / "log.parquet"
    frame.to_parquet(log)
    for extra, expect in (([], False), (["--slack"], True)):
        out = tmp_path / f"e{len(extra)}.parquet"
        assert main(["estimate", str(log), "--quiet", "--out", str(out), *extra]) == 0
        est = pd.read_parquet(out)
        assert len(est) == len(X)
        assert ("slack:cable3" in est["flags"][4]) is expect  # one row: flagged, readings kept
        assert not any("slack" in f for k, f in enumerate(est["flags"]) if k != 4)
