"""Measured cable tensions (issue 21): the wrench-balance model, its factor, the load-cell stream,
the robot file's [tensions] keys, the tension rows in dk / batch / smooth and slack cables."""

import dataclasses

import gtsam
import numpy as np
import pytest

from cablepose.errors import RobotFileError
from cablepose.factors import TensionFactor
from cablepose.models.measurements import predict
from cablepose.models.robot import default_robot_path, robot_from_dict
from cablepose.models.rotations import pose_from_xyz_rpy, rotation_from_rpy
from cablepose.models.statics import wrench_matrix
from cablepose.models.tension_balance import tension_balance, tension_sigmas_model, tension_stream
from cablepose.sim.statics import solve_statics
from cablepose.sim.tensions import tension_readings
from cablepose.sim.trajectories import paper_trajectory
from cablepose.solvers.dk import TENSION_GATE, solve_sample, solve_trajectory
from cablepose.solvers.params import DKParams
from cablepose.solvers.termination import set_b

from conftest import numerical_jacobian, random_workspace_poses


def _doc():
    import tomllib

    return tomllib.loads(default_robot_path().read_text())


def _tb(robot, T: gtsam.Pose3, tau, **kw):
    M = T.matrix()
    return tension_balance(robot, M[None, :3, :3], M[None, :3, 3], np.atleast_2d(tau), **kw)


def test_spec_check_values_balance(robot):
    """SPEC section 6: at (0, 0, 0.5) level, every tau = 55.30 N; at (0.3, 0.1, 0.5) with roll 1.575
    / pitch -6.153 deg, tau = (53.51, 74.49, 38.84, 50.66) N: the wrench balance is ~0 (the
    check values' rounding, 0.005 N, times the 4 cables)."""
    X = np.array([[0, 0, 0.5, 0, 0, 0], [0.3, 0.1, 0.5, np.deg2rad(1.575), np.deg2rad(-6.153), 0]])
    T = np.array([[55.30] * 4, [53.51, 74.49, 38.84, 50.66]])
    res = tension_balance(robot, rotation_from_rpy(X[:, 3:]), X[:, :3], T)
    assert res.valid.all()
    assert np.abs(res.wrench[:, :3]).max() < 0.02  # N
    assert np.abs(res.wrench[:, 3:]).max() < 0.005  # N m
    # a 10 N error on one cable is many std away
    T2 = T.copy()
    T2[0, 1] += 10.0
    bad = tension_balance(robot, rotation_from_rpy(X[:, 3:]), X[:, :3], T2)
    assert float(bad.residual[0] @ bad.residual[0]) > TENSION_GATE


def test_wrench_and_covariance_are_independent_computations(robot):
    """e = W tau + w_g with the statics module's wrench matrix, and L^-1 whitens W S W^T + model."""
    rng = np.random.default_rng(2)
    X = random_workspace_poses(rng, 10)
    R = rotation_from_rpy(X[:, 3:])
    tau = rng.uniform(5, 90, (10, 4))
    std = np.array([0.5, 0.7, 1.0, 2.0])
    res = tension_balance(robot, R, X[:, :3], tau, std, jacobians=False)
    W, _ = wrench_matrix(robot, R, X[:, :3])
    mg = robot.mass_kg * np.array([0, 0, -9.81])
    for k in range(10):
        e = W[k] @ tau[k] + np.r_[mg, np.cross(R[k] @ robot.center_of_mass_m, mg)]
        np.testing.assert_allclose(res.wrench[k], e, rtol=1e-10, atol=1e-9)
        S = W[k] @ np.diag(std ** 2) @ W[k].T + tension_sigmas_model(robot, R[k])[0]
        Wh = res.whitening[k]
        np.testing.assert_allclose(Wh @ S @ Wh.T, np.eye(6), atol=1e-9)
        np.testing.assert_allclose(res.residual[k], Wh @ e, rtol=1e-10, atol=1e-9)


def test_model_covariance_terms(robot):
    """Mass std: on the vertical force; centre-of-mass std: on the x, y moments only."""
    R = np.eye(3)[None]
    base = dataclasses.replace(robot, mass_std_kg=0.0, center_of_mass_std_m=0.0)
    S0 = tension_sigmas_model(base, R)[0]
    np.testing.assert_allclose(np.diag(S0), [0.25] * 3 + [0.0025] * 3)
    Sm = tension_sigmas_model(dataclasses.replace(base, mass_std_kg=0.2), R)[0]
    assert Sm[2, 2] == pytest.approx(0.25 + (0.2 * 9.81) ** 2)
    assert Sm[0, 0] == pytest.approx(0.25)
    Sc = tension_sigmas_model(dataclasses.replace(base, center_of_mass_std_m=0.005), R)[0]
    c = (robot.mass_kg * 9.81 * 0.005) ** 2
    np.testing.assert_allclose(np.diag(Sc) - np.diag(S0), [0, 0, 0, c, c, 0], atol=1e-12)


@pytest.mark.parametrize("seed", [0, 1])
def test_jacobian_matches_numerical_derivative_through_retract(robot, seed):
    """With the whitening held (as the solvers hold it), the analytic Jacobian is exact."""
    rng = np.random.default_rng(seed)
    for x in random_workspace_poses(rng, 4):
        T = pose_from_xyz_rpy(x)
        tau = rng.uniform(0, 100, 4)
        res = _tb(robot, T, tau)
        def f(P, tau=tau, wh=res.whitening):
            return _tb(robot, P, tau, jacobians=False, whitening=wh).residual[0]

        Jn = numerical_jacobian(f, T)
        np.testing.assert_allclose(res.jacobian[0], Jn, atol=1e-6 * max(1.0, np.abs(Jn).max()))


def test_missing_tension_makes_the_row_invalid(robot):
    T = pose_from_xyz_rpy(np.array([0.1, 0.0, 0.6, 0, 0, 0]))
    res = _tb(robot, T, [40.0, np.nan, 40.0, 40.0])
    assert not res.valid[0] and np.isnan(res.residual).all()


def test_tension_factor_error_and_jacobian(robot):
    T = pose_from_xyz_rpy(np.array([-0.2, 0.3, 0.7, 0.05, -0.04, 0.3]))
    tau = np.array([30.0, 50.0, 45.0, 20.0])
    held = _tb(robot, T, tau).whitening[0]
    f = TensionFactor(3, robot, tau, whitening=held)
    values = gtsam.Values()
    values.insert(3, T)
    np.testing.assert_allclose(f.unwhitenedError(values), _tb(robot, T, tau).residual[0], rtol=1e-12)
    A, b = f.linearize(values).jacobian()

    def err(P):
        v = gtsam.Values()
        v.insert(3, P)
        return f.unwhitenedError(v)

    Jn = numerical_jacobian(err, T)
    np.testing.assert_allclose(A, Jn, atol=1e-6 * np.abs(Jn).max())
    with pytest.raises(ValueError, match="finite"):
        TensionFactor(3, robot, [1.0, np.nan, 2.0, 3.0])


def test_robot_file_tension_keys():
    doc = _doc()
    r = robot_from_dict(dict(doc, tensions={"std_n": [0.5, 0.6, 0.7, 0.8], "filter_hz": 4.0, "delay_s": 0.01,
                                            "offsets_n": [1, 2, 3, 4]}), "x.toml")
    np.testing.assert_allclose(r.tension_std_n, [0.5, 0.6, 0.7, 0.8])
    assert r.tension_filter_hz == 4.0 and r.tension_delay_s == 0.01
    np.testing.assert_allclose(r.tension_offsets_n, [1, 2, 3, 4])
    assert robot_from_dict(dict(doc, tensions={"std_n": 0.3}), "x.toml").tension_std_n.tolist() == [0.3] * 4
    for bad, field in (({"std_n": 0.0}, "tensions.std_n"), ({"std_n": [1, 2]}, "tensions.std_n"),
                       ({"filter_hz": -1.0}, "tensions.filter_hz"), ({"delay_s": 2.0}, "tensions.delay_s"),
                       ({"offsets_n": [1, 2, 3]}, "tensions.offsets_n"), ({"std": 1.0}, "did you mean 'std_n'")):
        with pytest.raises(RobotFileError, match=field.replace(".", r"\.")):
            robot_from_dict(dict(doc, tensions=bad), "x.toml")


def test_tension_stream_undoes_the_simulated_load_cell(robot):
    """Simulated readings (4 Hz filter, 20 ms delay, offsets, no noise) of a 1.5 Hz tension swing:
    the stream's compensation brings them back within a few % of the swing, the raw readings are
    off by much more; the std grows by the derivative's noise."""
    from cablepose.sim.errors import load_errors

    r = dataclasses.replace(robot, tension_std_n=np.full(4, 1e-9), tension_filter_hz=4.0, tension_delay_s=0.02,
                            tension_offsets_n=np.array([1.0, -1.0, 0.5, 0.0]))
    t = np.arange(0, 6, 0.001)
    tau = 50 + 30 * np.sin(2 * np.pi * 1.5 * t)[:, None] * np.ones(4)
    raw = tension_readings(r, t, tau, load_errors(robot, "table3_gaussian"), seed=1)
    fixed, std = tension_stream(r, t, raw)
    inner = (t > 1) & (t < 5)
    err_raw = np.abs(raw - tau)[inner].max()
    err_fixed = np.abs(fixed - tau)[inner].max()
    assert err_raw > 10.0 and err_fixed < 0.1 * err_raw
    assert (std > 1e-9).all()
    assert tension_readings(robot, t, tau, load_errors(robot, "table3_gaussian")) is None  # no table


def _equilibria(robot, count, seed):
    """A stretch of ``count`` taut samples of the eq. 18 path (a sample every 0.2 s), with Table 3
    noise on the readings and 0.5 N on the tensions: (poses, readings, tensions, times)."""
    rng = np.random.default_rng(seed)
    tr = paper_trajectory(rate_hz=5.0)
    C = tr.controlled
    for _ in range(50):
        start = int(rng.integers(0, len(C) - count))
        idx = np.arange(start, start + count)
        st = solve_statics(robot, C[idx])
        keep = st.converged & (st.tensions_n > 15.0).all(axis=1)  # taut: above the 5 N slack threshold
        if keep.all():
            break
    assert keep.all()
    X, tau = st.xyz_rpy, st.tensions_n
    pred = predict(robot, rotation_from_rpy(X[:, 3:]), X[:, :3], jacobians=False)
    Z = pred.h + rng.normal(size=pred.h.shape) * robot.channel_std
    T = tau + rng.normal(size=tau.shape) * 0.5
    return X, Z, T, np.asarray(tr.t, dtype=float)[idx]


def test_dk_sl_with_measured_tensions_is_more_accurate(robot):
    """Quasi-static sl (the weak set): the tension rows pin the tilt."""
    from cablepose.evaluation import ape

    r = dataclasses.replace(robot, tension_std_n=np.full(4, 0.5))
    X, Z, T, t = _equilibria(r, 30, seed=4)
    term = set_b(r, 3.0)
    out = {}
    for use in (False, True):
        tr = solve_trajectory(r, Z, term, sensors="sl", tensions=T, t=t,
                              params=DKParams(sensors="sl", tensions=use))
        assert len(tr.status) == len(X)
        ep, eo = ape(tr.xyz_rpy, X)
        out[use] = (np.nanmean(ep), np.nanmean(eo))
        if use:
            assert np.mean(["tensions_conflict" in f for f in tr.flags]) <= 0.1, list(tr.flags)
    assert out[True][1] < 0.6 * out[False][1]
    assert out[True][0] < out[False][0]


def test_tension_gate_drops_rows_that_disagree(robot):
    """A load cell 30 N off: the rows are dropped (flag), the sample solved from its readings."""
    r = dataclasses.replace(robot, tension_std_n=np.full(4, 0.5))
    X, Z, T, t = _equilibria(r, 5, seed=5)
    term = set_b(r, 3.0)
    bad = T[0] + np.array([30.0, 0, 0, 0])
    res = solve_sample(r, Z[0], pose_from_xyz_rpy(X[0]), term, sensors="sli", tension_rows=(bad, np.full(4, 0.5)))
    plain = solve_sample(r, Z[0], pose_from_xyz_rpy(X[0]), term, sensors="sli")
    assert "tensions_conflict" in res.flags
    np.testing.assert_allclose(res.xyz_rpy, plain.xyz_rpy, atol=1e-3)  # both within the stopping rule
    good = solve_sample(r, Z[0], pose_from_xyz_rpy(X[0]), term, sensors="sli", tension_rows=(T[0], np.full(4, 0.5)))
    assert "tensions_conflict" not in good.flags and good.status.has_pose


def _tension_log(tmp_path, robot, X, Z, T, t, name="log.parquet"):
    from cablepose.io.logs import log_frame

    frame = log_frame(robot, 0.01 * np.arange(len(t)), Z, T, X)  # a log at 100 Hz (the reader refuses slow ones)
    path = tmp_path / name
    frame.to_parquet(path)
    return path


def test_smoother_with_tensions_keeps_rows_and_pins_the_tilt(tmp_path, robot):
    """Mode smooth, sensors sl, quasi-static rows with measured tensions: rows out = rows in, the
    orientation error falls, no gate conflict; a slack cable is flagged."""
    import cablepose
    from cablepose.evaluation import ape

    r = dataclasses.replace(robot, tension_std_n=np.full(4, 0.5))
    X, Z, T, t = _equilibria(r, 40, seed=6)
    T[7, 2] = 0.0  # slack one row (its readings stay geometric here: only the flag is tested)
    log = _tension_log(tmp_path, r, X, Z, T, t)
    out = {}
    for use in (False, True):
        est = cablepose.estimate(log, robot=r, mode="smooth", sensors="sl", tensions=use, slack=True, quiet=True)
        assert len(est) == len(X)
        E = est[["x", "y", "z", "roll", "pitch", "yaw"]].to_numpy()
        out[use] = np.nanmean(ape(E, X)[1])
        assert "slack:cable3" in est["flags"][7].split(";")
        assert not any("slack" in f for k, f in enumerate(est["flags"]) if k != 7)
    assert out[True] < 0.7 * out[False]


def test_tensions_option_rules(tmp_path, robot):
    import cablepose
    from cablepose.errors import LogFormatError, OptionError
    from cablepose.io.logs import log_frame

    X, Z, T, t = _equilibria(robot, 6, seed=7)
    log = _tension_log(tmp_path, robot, X, Z, T, t)
    with pytest.raises(OptionError, match="tensions: mode window"):
        cablepose.estimate(log, mode="window", tensions=True, quiet=True)
    bare = tmp_path / "bare.parquet"
    log_frame(robot, 0.01 * np.arange(len(t)), Z).to_parquet(bare)
    with pytest.raises(LogFormatError, match="tau1..tau4"):
        cablepose.estimate(bare, tensions=True, quiet=True)


def test_statics_flags_cables_with_a_non_positive_eliminated_tension(robot):
    """Without measured tensions, --statics flags a cable whose least-squares tension at the
    solution is <= 0 (a flag only)."""
    import pandas as pd

    from cablepose.pipeline import statics_slack

    frame = pd.DataFrame([[0.0, 0.0, 0.5, 0.0, 0.0, 0.0], [0.3, 0.1, 0.5, 0.3, -0.3, 0.2],
                          [np.nan] * 6], columns=["x", "y", "z", "roll", "pitch", "yaw"])
    mask = statics_slack(robot, frame)
    assert not mask[0].any() and mask[1].any() and not mask[2].any()


def test_simulated_log_has_load_cell_readings_and_true_tensions(tmp_path, robot):
    from cablepose.cli import main
    from cablepose.io.logs import read_log

    doc = default_robot_path().read_text() + "\n[tensions]\nstd_n = 0.5\nfilter_hz = 4.0\ndelay_s = 0.01\n"
    rf = tmp_path / "r.toml"
    rf.write_text(doc)
    for name, extra in (("plain.parquet", []), ("lc.parquet", ["--robot", str(rf)])):
        assert main(["simulate", "--samples", "300", "--errors", "realistic", "--seed", "3", "--quiet",
                     "--out", str(tmp_path / name), *extra]) == 0
    import pandas as pd

    plain, lc = (pd.read_parquet(tmp_path / n) for n in ("plain.parquet", "lc.parquet"))
    assert "gt_tau1" not in plain.columns and "gt_tau1" in lc.columns
    np.testing.assert_allclose(lc[[f"gt_tau{i}" for i in range(1, 5)]], plain[[f"tau{i}" for i in range(1, 5)]])
    diff = lc[[f"tau{i}" for i in range(1, 5)]].to_numpy() - plain[[f"tau{i}" for i in range(1, 5)]].to_numpy()
    assert 0.2 < np.nanstd(diff) < 5.0  # noise and the filter's lag
    log = read_log(tmp_path / "lc.parquet", robot)
    assert log.tensions_n is not None and not any("gt_tau" in n for n in log.notes)


def test_batch_with_tensions_and_slack(robot):
    """solve_batch(tensions=True): the rows re-solved with the tension rows (sl orientation pinned),
    a slack cable flagged, rows out = rows in."""
    from cablepose.evaluation import ape
    from cablepose.solvers.batch import solve_batch
    from cablepose.solvers.params import BatchParams

    r = dataclasses.replace(robot, tension_std_n=np.full(4, 0.5))
    X, Z, T, t = _equilibria(r, 30, seed=8)
    T[4, 0] = 0.0
    term = set_b(r, 3.0)
    out = {}
    for use in (False, True):
        tr = solve_batch(r, Z, term, params=BatchParams(sensors="sl", tensions=use), tensions=T,
                         t=t)
        assert len(tr.status) == len(X)
        assert "slack:cable1" in tr.flags[4].split(";")
        out[use] = np.nanmean(ape(tr.xyz_rpy, X)[1])
    assert out[True] < 0.6 * out[False]


def test_inertial_wrench_cov_sizes(robot):
    """At rest: no model error; a constant spin about z at 2 rad/s: the moment omega x I omega of a
    diagonal inertia is 0, the centre of mass's centripetal force m |omega|^2 |r_G,xy| (0 here) and
    a linear acceleration of 1 m/s^2 along x: force m * 1 N."""
    from cablepose.models.tension_balance import inertial_wrench_cov, inertial_wrench_cov_from_poses

    t = np.arange(50) * 0.01
    V = np.zeros((50, 6))
    assert np.abs(inertial_wrench_cov(robot, t, V)).max() == 0.0
    V[:, 3] = t  # v_x grows by 1 m/s^2
    C = inertial_wrench_cov(robot, t, V)
    np.testing.assert_allclose(np.sqrt(C[10, 0, 0]), robot.mass_kg * 1.0, rtol=1e-9)
    np.testing.assert_allclose(np.sqrt(C[10, 3, 3]), robot.mass_kg * 0.173, rtol=1e-9)  # r_G x m a
    X = np.tile([0.1, 0.0, 0.6, 0.0, 0.0, 0.0], (50, 1))
    assert np.abs(inertial_wrench_cov_from_poses(robot, t, X)).max() < 1e-9
    X[:, 0] += 0.5 * t ** 2  # 1 m/s^2 along x
    C = inertial_wrench_cov_from_poses(robot, t, X)
    np.testing.assert_allclose(np.sqrt(C[25, 0, 0]), robot.mass_kg, rtol=1e-6)


def test_tension_innovation_separates_consistent_and_wrong_tensions(robot):
    from cablepose.solvers.dk import tension_innovation

    r = dataclasses.replace(robot, tension_std_n=np.full(4, 0.5))
    X, Z, T, _ = _equilibria(r, 3, seed=9)
    term = set_b(r, 3.0)
    plain = solve_sample(r, Z[0], pose_from_xyz_rpy(X[0]), term, sensors="sli")
    std = np.full(4, 0.5)
    assert tension_innovation(r, plain, (T[0], std)) < TENSION_GATE
    assert tension_innovation(r, plain, (T[0] + np.array([0, 30.0, 0, 0]), std)) > TENSION_GATE
