"""The smoothers' final status rule (smoothing/statuses.py): smoothed rows with a wide marginal
std, or from a smoother that did not converge, are poorly_determined, never ok."""

import numpy as np
import pytest

from cablepose.smoothing.statuses import DEFAULT_MAX_STD, requalify_rows
from cablepose.solvers.termination import Status


def _cov(pos_std_m, rot_std_rad):
    C = np.zeros((6, 6))
    C[:3, :3] = np.eye(3) * rot_std_rad**2 / 3
    C[3:, 3:] = np.eye(3) * pos_std_m**2 / 3
    return C


def test_wide_std_rows_become_poorly_determined_and_inputs_stay():
    status = np.array([Status.SMOOTHED, Status.SMOOTHED, Status.SMOOTHED, Status.BRIDGED, Status.SMOOTHED],
                      dtype=object)
    cov = np.stack([_cov(0.001, 0.001), _cov(0.03, 0.001), _cov(0.001, np.deg2rad(4.0)), _cov(0.5, 0.5),
                    np.full((6, 6), np.nan)])
    flags = np.array(["", "dropped:l1", "", "", ""], dtype=object)
    message = np.array([""] * 5, dtype=object)
    s, f, m, _ = requalify_rows(status, cov, flags, message)
    assert list(s) == [Status.SMOOTHED, Status.POORLY_DETERMINED, Status.POORLY_DETERMINED, Status.BRIDGED,
                       Status.SMOOTHED]
    assert f[1] == "dropped:l1;poorly_determined" and f[2] == "poorly_determined" and f[0] == ""
    assert "position std 3 cm" in m[1] and "rotation std 4 deg" in m[2]
    assert status[1] is Status.SMOOTHED and flags[1] == "dropped:l1"  # inputs untouched
    # the limit itself is DK's: 3 std inside 5 cm / 5 deg
    assert np.isclose(DEFAULT_MAX_STD[0], 0.05 / 3) and np.isclose(DEFAULT_MAX_STD[1], np.deg2rad(5) / 3)


def test_a_smoother_that_did_not_converge_returns_no_ok_row():
    status = np.array([Status.SMOOTHED] * 3 + [Status.PRIOR_ONLY], dtype=object)
    cov = np.stack([_cov(0.001, 0.001)] * 4)
    s, f, _, _ = requalify_rows(status, cov, np.array([""] * 4, dtype=object), np.array([""] * 4, dtype=object),
                             converged=False)
    assert not any(x.ok for x in s) and s[3] is Status.PRIOR_ONLY
    assert all("not_converged" in x for x in f[:3])


def test_smoother_marks_sl_orientation_rows_it_cannot_pin(robot):
    """Sensor set sl cannot fix the orientation to 5 deg from one sample; with a loose motion prior
    the smoother's marginal std says so and the rows are not ok."""
    from cablepose.sim.errors import load_errors
    from cablepose.sim.simulate import simulate
    from cablepose.sim.trajectories import Trajectory, paper_trajectory
    from cablepose.smoothing.motion import MotionPrior
    from cablepose.smoothing.smoother import smooth_trajectory

    full = paper_trajectory(rate_hz=20.0)
    tr = Trajectory(full.t[:300], full.controlled[:300], full.description)
    sim = simulate(robot, tr, load_errors(robot, "table3_gaussian"), seed=3)
    loose = MotionPrior(model="random_walk", rw_trans=10.0, rw_rot=10.0)
    res = smooth_trajectory(robot, sim.t, sim.measurements, sensors="sl", prior=loose, marginals=True)
    std_rot = np.sqrt(np.einsum("nii->n", res.covariance[:, :3, :3]))
    wide = std_rot > DEFAULT_MAX_STD[1]
    assert wide.any()
    assert all(s is not Status.SMOOTHED for s in res.status[wide])
    sli = smooth_trajectory(robot, sim.t, sim.measurements, sensors="sli", prior=loose, marginals=True)
    assert np.mean([s is Status.SMOOTHED for s in sli.status]) > 0.99  # well-determined rows stay solutions


def test_a_mirror_pose_from_a_smoother_is_implausible_with_a_nan_pose(robot):
    status = np.array([Status.SMOOTHED, Status.BRIDGED, Status.SMOOTHED], dtype=object)
    X = np.array([[0.0, 0.0, 0.5, 0, 0, 0], [0.0, 0.0, 2.3, 0, 0, 0], [0.1, 0.0, 2.5, 0, 0, 0]])
    cov = np.stack([_cov(0.001, 0.001)] * 3)
    s, f, m, X2 = requalify_rows(status, cov, np.array([""] * 3, dtype=object), np.array([""] * 3, dtype=object),
                                 robot=robot, xyz_rpy=X)
    assert s[0] is Status.SMOOTHED and np.isfinite(X2[0]).all()
    assert s[1] is Status.IMPLAUSIBLE and s[2] is Status.IMPLAUSIBLE
    assert np.isnan(X2[1:]).all() and all("implausible" in x for x in f[1:]) and m[2].startswith("implausible pose")
    assert np.isfinite(X).all()  # input untouched


def test_window_does_not_trust_a_dead_encoder(robot):
    from cablepose.sim.errors import load_errors
    from cablepose.sim.faults import dead
    from cablepose.sim.simulate import simulate
    from cablepose.sim.trajectories import Trajectory, paper_trajectory
    from cablepose.smoothing.window import run_window

    full = paper_trajectory(rate_hz=20.0)
    tr = Trajectory(full.t[:400], full.controlled[:400], full.description)
    sim = simulate(robot, tr, load_errors(robot, "table3_gaussian"), seed=5)
    f = dead(robot, sim.t, sim.measurements, "l1", start=150, count=100)
    res = run_window(robot, sim.t, f.measurements, 1.0)
    hit = f.rows
    assert all("l1" in x for x in res.flags[hit])
    err = np.linalg.norm(res.xyz_rpy[:, :3] - sim.truth[:, :3], axis=1)
    ok = np.array([s.ok for s in res.status])
    assert ok[hit].mean() > 0.9 and np.nanmax(err[ok]) < 0.05


def test_rows_out_of_reach_of_a_self_determined_row_are_not_solutions():
    from cablepose.smoothing.statuses import within_reach

    t = np.arange(6) * 0.1
    lim = DEFAULT_MAX_STD
    V = np.full((6, 2), np.inf)
    V[0] = [(0.5 * lim[1]) ** 2, (0.5 * lim[0]) ** 2]  # only row 0 is determined by its own readings
    slow = within_reach(t, V, growth=np.array([1e-6, 1e-8]), power=3.0)
    assert slow.all()
    # fast motion: the prior's variance grows past the limit after ~0.2 s
    g = np.array([lim[1] ** 2, lim[0] ** 2]) * 0.75 / 0.2 ** 3
    fast = within_reach(t, V, growth=g, power=3.0)
    assert list(fast) == [True, True, True, False, False, False]
    assert not within_reach(t, np.full((6, 2), np.inf), growth=np.zeros(2)).any()


def test_own_pose_variance_is_finite_for_sli_and_infinite_for_si(robot):
    from cablepose.models.measurements import predict
    from cablepose.models.rotations import rotation_from_rpy
    from cablepose.smoothing.statuses import own_pose_variance

    X = np.array([[0.1, -0.1, 0.6, 0.02, -0.03, 0.1], [0.0, 0.2, 0.5, 0.0, 0.05, -0.1]])
    Z = predict(robot, rotation_from_rpy(X[:, 3:]), X[:, :3], jacobians=False).h
    V = own_pose_variance(robot, X, Z)
    assert np.isfinite(V).all() and (V[:, 1] < (0.01) ** 2).all()
    si = Z.copy()
    si[:, : robot.n_cables] = np.nan  # swivels and IMU only: x is unobservable on the prototype
    assert np.isinf(own_pose_variance(robot, X, si)).all()


def test_a_row_whose_readings_disagree_with_its_smoothed_pose_is_not_ok(robot):
    from cablepose.smoothing.statuses import inconsistent_rows, inconsistent_whitened

    m = robot.n_channels
    r = np.tile(robot.channel_std, (3, 1)) * 0.5
    r[1, 0] = 30 * robot.channel_std[0]  # one length 30 sigma off (e.g. a prior smearing a jump)
    r[2, :] = np.nan
    assert list(inconsistent_rows(robot, r)) == [False, True, False]
    assert (inconsistent_whitened(r / robot.channel_std) == inconsistent_rows(robot, r)).all()  # one rule
    status = np.array([Status.SMOOTHED] * 3, dtype=object)
    s, f, _, _ = requalify_rows(status, np.stack([_cov(0.001, 0.001)] * 3), np.array([""] * 3, dtype=object),
                                np.array([""] * 3, dtype=object), robot=robot, residuals=r)
    assert s[1] is Status.POORLY_DETERMINED and f[1] == "inconsistent" and s[0] is Status.SMOOTHED
    assert m == r.shape[1]


def test_reach_covariance_widens_undetermined_rows_by_the_distance_to_the_nearest_determined_row():
    from cablepose.smoothing.statuses import reach_covariance

    t = np.arange(10.0)
    cov = np.tile(np.eye(6) * 1e-6, (10, 1, 1))
    anchor = np.array([1, 1, 0, 0, 0, 0, 0, 1, 1, 1], dtype=bool)
    twist = np.zeros((10, 6))
    twist[:, 3] = 0.03  # 3 cm/s
    twist[:, 0] = 0.3  # 0.3 rad/s
    out = reach_covariance(t, cov, anchor, twist)
    tau = np.array([0, 0, 1, 2, 3, 2, 1, 0, 0, 0.0])
    assert np.allclose(out[:, 3, 3], 1e-6 + np.where(anchor, 0, (2 * 0.03 * tau / 3) ** 2))
    assert np.allclose(out[:, 0, 0], 1e-6 + np.where(anchor, 0, (2 * 0.3 * tau / 3) ** 2))
    assert np.array_equal(cov, np.tile(np.eye(6) * 1e-6, (10, 1, 1)))  # input unchanged
    assert np.array_equal(reach_covariance(t, cov, np.ones(10, bool), twist), cov)


def test_systematic_level_sees_a_bias_and_a_drift_but_not_white_noise():
    from cablepose.smoothing.systematic import systematic_channel_std

    rng = np.random.default_rng(0)
    t = np.arange(20000) * 0.01
    sig = np.array([1e-3, 1e-3, 1e-3])
    r = rng.normal(size=(t.size, 3)) * sig
    r[:, 1] += 4e-4  # a constant bias of 0.4 sigma
    r[:, 2] += 1e-5 * t  # a drift: 0 to 2 mm over 200 s
    r[::7, 0] = np.nan
    s = systematic_channel_std(t, r, sig)
    assert s[0] < 1e-4  # white noise: (almost) nothing
    assert s[1] == pytest.approx(4e-4, rel=0.15)
    assert s[2] == pytest.approx(np.sqrt(np.mean((1e-5 * t) ** 2)), rel=0.15)


def test_smoothed_std_covers_time_correlated_sensor_errors(robot):
    """Realistic errors (stiction, quantization): without the systematic term the smoothed
    position std covered 68-93% of the rows per axis at 3 std."""
    from cablepose.sim.errors import load_errors
    from cablepose.sim.simulate import simulate
    from cablepose.sim.trajectories import Trajectory, paper_trajectory
    from cablepose.smoothing.smoother import smooth_trajectory
    from cablepose.solvers.uncertainty import pose_std_from_covariance

    full = paper_trajectory(rate_hz=20.24)
    tr = Trajectory(full.t[:2000], full.controlled[:2000], full.description)
    sim = simulate(robot, tr, load_errors(robot, "realistic"), seed=1)
    s = smooth_trajectory(robot, sim.t, sim.measurements, marginals=True)
    ok = np.array([x.ok for x in s.status])
    std = pose_std_from_covariance(s.xyz_rpy[ok], s.covariance[ok])
    e = np.abs(s.xyz_rpy[ok] - sim.truth[ok])
    assert ((e[:, :3] <= 3 * std[:, :3]).mean(axis=0) >= 0.95).all()
    assert ((e[:, 3:5] <= 3 * std[:, 3:5]).mean(axis=0) >= 0.95).all()


def test_window_std_covers_time_correlated_sensor_errors_too(robot):
    """The sliding window adds the same systematic term (measured from its residuals): on realistic
    errors its position std covered 94.3% of the rows in y at 3 std without it (4,000 rows), at
    least 99.9% with it; on white Gaussian errors the term is zero and the std unchanged."""
    from cablepose.sim.errors import load_errors
    from cablepose.sim.simulate import simulate
    from cablepose.sim.trajectories import Trajectory, paper_trajectory
    from cablepose.smoothing.window import run_window
    from cablepose.solvers.uncertainty import pose_std_from_covariance

    full = paper_trajectory(rate_hz=20.24)
    tr = Trajectory(full.t[:2000], full.controlled[:2000], full.description)
    sim = simulate(robot, tr, load_errors(robot, "realistic"), seed=1)
    cover = {}
    for systematic in (False, True):
        w = run_window(robot, sim.t, sim.measurements, systematic=systematic)
        std = pose_std_from_covariance(w.xyz_rpy, w.covariance)
        cover[systematic] = (np.abs(w.xyz_rpy[:, :3] - sim.truth[:, :3]) <= 3 * std[:, :3]).mean(axis=0)
    assert (cover[True] >= 0.99).all() and cover[False].min() < 0.97
    # white Gaussian errors and an AHRS declared white (attitude_bias_std_deg = 0): the measured
    # term is zero and the std unchanged
    import dataclasses

    white_ahrs = dataclasses.replace(robot, attitude_bias_std_rad=np.zeros(3))
    white = simulate(robot, tr, load_errors(robot, "table3_gaussian"), seed=1)
    a = run_window(white_ahrs, white.t, white.measurements, systematic=False)
    b = run_window(white_ahrs, white.t, white.measurements)
    assert np.allclose(a.covariance, b.covariance, rtol=0.05, atol=0.0)


def test_smoothers_do_not_claim_an_attitude_better_than_the_ahrs_bias_allows(robot):
    """The realistic AHRS yaw bias (0.2 deg) is absorbed by the pose and leaves no residual: with
    the measured systematic term only (an AHRS declared white) the smoother's yaw was inside 3 std
    on 1.4% of the rows. With the prototype file's declared AHRS bias level (attitude_bias_std_deg,
    default the attitude std) every pose component is inside 3 std on >= 99% of the rows, the
    attitude std is never below one reading's where only the AHRS sees it, and the note says so.
    The errors themselves do not change (only the std)."""
    import dataclasses

    from cablepose.sim.errors import load_errors
    from cablepose.sim.simulate import simulate
    from cablepose.sim.trajectories import Trajectory, paper_trajectory
    from cablepose.smoothing.smoother import smooth_trajectory
    from cablepose.solvers.uncertainty import pose_std_from_covariance

    assert np.allclose(robot.channel_bias_std[-3:], np.deg2rad([0.30, 0.16, 0.35]))
    assert not robot.channel_bias_std[:-3].any()
    full = paper_trajectory(rate_hz=20.24)
    tr = Trajectory(full.t[:2000], full.controlled[:2000], full.description)
    sim = simulate(robot, tr, load_errors(robot, "realistic"), seed=1)
    cover, X, notes = {}, {}, {}
    for name, rb in (("declared", robot), ("white", dataclasses.replace(robot, attitude_bias_std_rad=np.zeros(3)))):
        s = smooth_trajectory(rb, sim.t, sim.measurements, marginals=True)
        ok = np.array([x.ok for x in s.status])
        assert ok.all()
        std = pose_std_from_covariance(s.xyz_rpy, s.covariance)
        e = np.abs(s.xyz_rpy - sim.truth)
        e[:, 3:] = np.abs((e[:, 3:] + np.pi) % (2 * np.pi) - np.pi)
        cover[name] = (e <= 3 * std).mean(axis=0)
        X[name], notes[name] = s.xyz_rpy, s.stop_reason
        if name == "declared":
            assert (np.median(std[:, 5]) >= 0.9 * np.deg2rad(0.35))
    assert (cover["declared"] >= 0.99).all(), cover["declared"]
    assert cover["white"][5] < 0.5  # what the declared level fixes
    np.testing.assert_array_equal(X["declared"], X["white"])
    assert "AHRS bias level" in notes["declared"] and "AHRS bias level" not in notes["white"]


def _reference_rules(robot, M, Z, max_condition):
    """observable_samples' and own_pose_variance's rules written out: eigvalsh and SVD on every row."""
    from cablepose.smoothing.chain import measurement_information

    n_used = np.isfinite(Z).sum(axis=1)
    info, valid = measurement_information(robot, M, Z)
    ev = np.linalg.eigvalsh(info)
    with np.errstate(divide="ignore", invalid="ignore"):
        cond = np.where(valid & (ev[:, 0] > 0) & (n_used >= 6), np.sqrt(ev[:, -1] / ev[:, 0]), np.inf)
    s = np.linalg.svd(info, compute_uv=False)
    full = (s[:, -1] > 1e-12 * np.maximum(s[:, 0], 1e-300)) & (n_used >= 6)
    var = np.full((Z.shape[0], 2), np.inf)
    d = np.diagonal(np.linalg.inv(info[full]), axis1=1, axis2=2)
    var[full, 0], var[full, 1] = d[:, :3].sum(axis=1), d[:, 3:].sum(axis=1)
    return cond <= max_condition, cond, var


def test_own_information_equals_the_eigen_and_svd_rules_on_every_branch(robot):
    """own_information decides most rows from the traces of H and H^-1 (a bound on the condition
    number); held bitwise equal to the exact rules, with a limit at the rows' median condition
    number so that rows fall on both sides of it and into the exact branch, plus rank-deficient
    rows (swivels and IMU only), rows with < 6 readings and NaN poses."""
    from cablepose.models.measurements import predict
    from cablepose.models.rotations import rotation_from_rpy
    from cablepose.smoothing.statuses import own_information, own_pose_variance

    rng = np.random.default_rng(3)
    n = 400
    X = np.column_stack([rng.uniform(-0.3, 0.3, n), rng.uniform(-0.3, 0.3, n), rng.uniform(0.3, 0.8, n),
                         rng.normal(0, 0.1, (n, 2)), rng.uniform(-np.pi, np.pi, n)])
    R = rotation_from_rpy(X[:, 3:])
    Z = predict(robot, R, X[:, :3], jacobians=False).h + rng.normal(0, 1, (n, robot.n_channels)) * robot.channel_std
    Z[rng.random(Z.shape) < 0.15] = np.nan  # rows with fewer readings, some below 6
    Z[:40, : robot.n_cables] = np.nan  # rank deficient: no cable length
    M = np.zeros((n, 4, 4))
    M[:, :3, :3], M[:, :3, 3], M[:, 3, 3] = R, X[:, :3], 1.0
    cond_all = _reference_rules(robot, M, Z, np.inf)[1]
    finite = cond_all[np.isfinite(cond_all)]
    assert (np.isfinite(cond_all) & (np.arange(n) < 40)).sum() < 40 and finite.size > 200
    for limit in (1e6, float(np.median(finite)), float(np.quantile(finite, 0.9))):
        obs_ref, cond_ref, var_ref = _reference_rules(robot, M, Z, limit)
        obs, cond, var = own_information(robot, M, Z, limit)
        assert 0 < obs_ref.sum() < n
        np.testing.assert_array_equal(obs, obs_ref)
        np.testing.assert_array_equal(cond[~obs], cond_ref[~obs])  # exact where not observable
        assert (cond[obs] >= cond_ref[obs] * (1 - 1e-9)).all()  # an upper bound elsewhere
        np.testing.assert_array_equal(var, var_ref)
    Xn = X.copy()
    Xn[5] = np.nan
    V = own_pose_variance(robot, Xn, Z)
    assert np.isinf(V[5]).all() and np.isinf(V[:40]).all()
    ok = np.isfinite(V).all(axis=1)
    assert ok.sum() > 200
