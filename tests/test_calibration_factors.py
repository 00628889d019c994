"""GTSAM factors with calibration keys (issue 9): Jacobians through Values.retract, the error
against the numpy model, the charts, and a GTSAM graph against the arrowhead solver."""

from __future__ import annotations

from dataclasses import replace

import gtsam
import numpy as np
import pytest
from conftest import random_workspace_poses

from cablepose.calibration import calibrate, default_prior, miscalibrated_measurements
from cablepose.calibration.model import calibrated_model, static_model
from cablepose.calibration.params import group_slices
from cablepose.factors import (
    CalibratedMeasurementFactor,
    InvalidGeometryError,
    calibration_indices,
    calibration_prior_factor,
    calibration_sample_factor,
    covariance_to_solver_tangent,
    full_calibration,
    mounting_chart_jacobian,
)
from cablepose.models.lie import so3_exp, so3_log
from cablepose.models.rotations import pose_from_xyz_rpy, rpy_from_rotation, wrap_angle

N_CAB = 4
P = 3 * N_CAB + 5
SL = group_slices(N_CAB)
POSE, CAL, TWIST = 1, 2, 3


def check_jacobians(factor, values: gtsam.Values, delta: float = 1e-6) -> list[float]:
    """Each linearized whitened Jacobian block vs central differences of the whitened error
    through Values.retract (Pose3 retract for the pose, vector addition for the others).
    Returns the max relative error per key."""
    A, b = factor.linearize(values).jacobian()
    np.testing.assert_allclose(b, -factor.whitenedError(values), atol=1e-12)
    out, col = [], 0
    for key in factor.keys():
        dim = 6 if key == POSE else values.atVector(key).size
        num = np.zeros((A.shape[0], dim))
        for k in range(dim):
            d = np.zeros(dim)
            d[k] = delta
            vp, vm = gtsam.VectorValues(), gtsam.VectorValues()
            vp.insert(key, d)
            vm.insert(key, -d)
            num[:, k] = (factor.whitenedError(values.retract(vp)) - factor.whitenedError(values.retract(vm))) / (2 * delta)
        blk = A[:, col:col + dim]
        col += dim
        out.append(float(np.max(np.abs(blk - num) / np.maximum(1.0, np.abs(num)))))
    assert col == A.shape[1]
    return out


def random_calibration(rng, delays=(0.010, 0.005)) -> np.ndarray:
    c = np.zeros(P)
    c[SL["lengths"]] = rng.uniform(-0.02, 0.02, N_CAB)
    c[SL["swivels"]] = np.deg2rad(rng.uniform(-2, 2, N_CAB))
    c[SL["imu"]] = np.deg2rad(rng.uniform(-3, 3, 3))
    c[SL["imu_delay"]], c[SL["swivel_delay"]] = delays
    c[SL["scale"]] = rng.uniform(-0.01, 0.01, N_CAB)
    return c


def _values(pose_vec, cal_vec, twist=None) -> gtsam.Values:
    v = gtsam.Values()
    v.insert(POSE, pose_from_xyz_rpy(pose_vec))
    v.insert(CAL, np.asarray(cal_vec, dtype=float))
    if twist is not None:
        v.insert(TWIST, np.asarray(twist, dtype=float))
    return v


def _model(robot, pose_vec, c, rates=None):
    M = pose_from_xyz_rpy(pose_vec).matrix()
    return calibrated_model(robot, M[None, :3, :3], M[None, :3, 3], c, rates, jacobians=False)[0][0]


def _noisy_z(robot, pose_vec, c, rng):
    return _model(robot, pose_vec, c) + rng.normal(size=robot.n_channels) * robot.channel_std


# ---------------------------------------------------------------- charts


def test_mounting_chart_jacobian_is_the_right_jacobian():
    rng = np.random.default_rng(1)
    for b in [np.zeros(3), np.array([1e-6, -2e-6, 0.0]), *rng.normal(size=(5, 3)) * 0.3]:
        Jr = mounting_chart_jacobian(b)
        np.testing.assert_allclose(Jr, gtsam.Rot3.ExpmapDerivative(b), atol=1e-12)  # GTSAM's right Jacobian
        d = 1e-6 * rng.normal(size=3)
        lhs = so3_log(so3_exp(b[None])[0].T @ so3_exp((b + d)[None])[0])
        np.testing.assert_allclose(lhs, Jr @ d, atol=1e-11)


def test_covariance_to_solver_tangent_maps_only_the_mounting_block():
    rng = np.random.default_rng(2)
    c = random_calibration(rng)
    act = calibration_indices(N_CAB, "lengths,imu")
    A = rng.normal(size=(act.size, act.size))
    cov = A @ A.T
    out = covariance_to_solver_tangent(N_CAB, c, cov, act)
    Jr = mounting_chart_jacobian(c[SL["imu"]])
    np.testing.assert_array_equal(out[:N_CAB, :N_CAB], cov[:N_CAB, :N_CAB])
    np.testing.assert_allclose(out[N_CAB:, N_CAB:], Jr @ cov[N_CAB:, N_CAB:] @ Jr.T, atol=1e-14)
    np.testing.assert_allclose(out[:N_CAB, N_CAB:], cov[:N_CAB, N_CAB:] @ Jr.T, atol=1e-14)


def test_indices_and_full_vector():
    idx = calibration_indices(N_CAB, "offsets,imu_delay")
    np.testing.assert_array_equal(idx, np.r_[0:8, 11])
    fixed = np.arange(P, dtype=float)
    c = full_calibration(N_CAB, np.full(idx.size, -1.0), idx, fixed)
    assert np.all(c[idx] == -1.0) and np.all(np.delete(c, idx) == np.delete(fixed, idx))
    with pytest.raises(ValueError, match="unknown group"):
        calibration_indices(N_CAB, "lengths,bias")


# ---------------------------------------------------------------- Jacobians


def test_jacobians_without_time_offsets(robot):
    """Pose and full-calibration blocks, a calibration far from zero (3 deg mounting: the
    additive chart of b differs from the solver's tangent by J_r(b))."""
    rng = np.random.default_rng(10)
    worst = np.zeros(2)
    for pose_vec in random_workspace_poses(rng, 15):
        c = random_calibration(rng)
        z = _noisy_z(robot, pose_vec, c, rng)
        f = CalibratedMeasurementFactor(POSE, CAL, robot, np.arange(robot.n_channels), z, debug=True)
        worst = np.maximum(worst, check_jacobians(f, _values(pose_vec, c)))
    assert np.all(worst < 1e-6), worst


def test_jacobians_with_twist_key(robot):
    """Pose, calibration and twist blocks, with both latencies, the mounting rotation and a
    fast twist (1-2 rad/s, 0.5 m/s): the rates' second-order terms are in the Jacobians."""
    rng = np.random.default_rng(11)
    worst = np.zeros(3)
    for pose_vec in random_workspace_poses(rng, 12):
        c = random_calibration(rng, delays=(0.03, -0.02))
        twist = np.r_[rng.normal(size=3) * 1.5, rng.normal(size=3) * 0.5]
        z = _noisy_z(robot, pose_vec, c, rng)
        f = CalibratedMeasurementFactor(POSE, CAL, robot, np.arange(robot.n_channels), z, twist_key=TWIST,
                                        debug=True)
        worst = np.maximum(worst, check_jacobians(f, _values(pose_vec, c, twist)))
    assert np.all(worst < 1e-6), worst


def test_jacobians_subset_of_channels_and_parameters(robot):
    """An attitude-only and a swivel-only factor on a key that holds only some groups."""
    rng = np.random.default_rng(12)
    act = calibration_indices(N_CAB, "swivels,imu,time")
    for pose_vec in random_workspace_poses(rng, 6):
        c = random_calibration(rng, delays=(0.02, 0.01))
        z = _noisy_z(robot, pose_vec, c, rng)
        twist = rng.normal(size=6)
        for ch in (np.r_[8, 10], np.r_[4, 6, 7]):
            f = CalibratedMeasurementFactor(POSE, CAL, robot, ch, z[ch], active=act, fixed_value=c, twist_key=TWIST)
            assert max(check_jacobians(f, _values(pose_vec, c[act], twist))) < 1e-6
        rates = rng.normal(size=robot.n_channels)
        f = CalibratedMeasurementFactor(POSE, CAL, robot, np.arange(11), z, active=act, fixed_value=c, rates=rates)
        assert max(check_jacobians(f, _values(pose_vec, c[act]))) < 1e-6


# ---------------------------------------------------------------- error = numpy model


def test_error_is_the_numpy_model_residual(robot):
    rng = np.random.default_rng(20)
    ang = robot.angle_channels
    for pose_vec in random_workspace_poses(rng, 10):
        c = random_calibration(rng)
        z = _noisy_z(robot, pose_vec, c, rng)
        z[ang] = wrap_angle(z[ang] + 2 * np.pi)  # the same angles, another branch: wrapped residuals
        twist = rng.normal(size=6)
        M = pose_from_xyz_rpy(pose_vec).matrix()
        Jp = static_model(robot, M[None, :3, :3], M[None, :3, 3], c)[2][0]
        rates = np.nan_to_num(rng.normal(size=robot.n_channels))
        cases = [(None, None, None), (TWIST, None, (Jp @ twist)[None]), (None, rates, rates[None])]
        for tk, given, model_rates in cases:
            f = CalibratedMeasurementFactor(POSE, CAL, robot, np.arange(11), z, twist_key=tk, rates=given)
            r = _model(robot, pose_vec, c, model_rates) - z
            r[ang] = wrap_angle(r[ang])
            got = f.residuals(_values(pose_vec, c, twist if tk else None))
            np.testing.assert_allclose(got, r, atol=1e-13)
            assert np.max(np.abs(got[ang])) < 0.1
            np.testing.assert_allclose(f.whitenedError(_values(pose_vec, c, twist if tk else None)),
                                       r / robot.channel_std, rtol=1e-12, atol=1e-10)


def test_twist_time_offset_is_the_delayed_reading_to_first_order(robot):
    """With a twist key and delay d, the factor's model is the reading of the pose d earlier,
    T Exp(-d varpi), up to O(d^2); without the delay terms it is off by O(d)."""
    rng = np.random.default_rng(21)
    pose_vec = random_workspace_poses(rng, 1)[0]
    twist = np.array([0.8, -0.5, 0.3, 0.2, -0.1, 0.15])
    T = pose_from_xyz_rpy(pose_vec)
    errs = []
    for d in (4e-3, 2e-3):
        c = np.zeros(P)
        c[SL["imu_delay"]] = c[SL["swivel_delay"]] = d
        Td = T.retract(-d * twist).matrix()
        z = static_model(robot, Td[None, :3, :3], Td[None, :3, 3], np.zeros(P), jacobians=False)[0][0]
        f = CalibratedMeasurementFactor(POSE, CAL, robot, np.arange(4, 11), z[4:], twist_key=TWIST)
        f0 = CalibratedMeasurementFactor(POSE, CAL, robot, np.arange(4, 11), z[4:])
        e = np.max(np.abs(f.residuals(_values(pose_vec, c, twist))))
        e0 = np.max(np.abs(f0.residuals(_values(pose_vec, c))))
        assert e < 0.05 * e0
        errs.append(e)
    assert 3.0 < errs[0] / errs[1] < 5.0  # second order in d


def test_sample_factor_prior_and_refusals(robot):
    rng = np.random.default_rng(30)
    pose_vec = random_workspace_poses(rng, 1)[0]
    c = random_calibration(rng)
    z = _noisy_z(robot, pose_vec, c, rng)
    z[[1, 9]] = np.nan
    f = calibration_sample_factor(POSE, CAL, robot, z)
    assert f.dim() == 9 and f.channel_names == tuple(robot.channel_names[i] for i in np.flatnonzero(np.isfinite(z)))
    assert calibration_sample_factor(POSE, CAL, robot, np.full(11, np.nan)) is None
    np.testing.assert_allclose(f.calibration(_values(pose_vec, c)), c)
    prior = default_prior(robot)
    act = calibration_indices(N_CAB, "imu")
    pf = calibration_prior_factor(CAL, prior, act)
    v = gtsam.Values()
    v.insert(CAL, np.full(3, np.deg2rad(5.0)))
    np.testing.assert_allclose(pf.whitenedError(v), np.ones(3), rtol=1e-12)
    with pytest.raises(ValueError, match="either twist_key"):
        CalibratedMeasurementFactor(POSE, CAL, robot, [0], [1.0], twist_key=TWIST, rates=np.zeros(11))
    with pytest.raises(ValueError, match="active"):
        CalibratedMeasurementFactor(POSE, CAL, robot, [0], [1.0], active=[0, 0])
    with pytest.raises(ValueError, match="fixed_value"):
        CalibratedMeasurementFactor(POSE, CAL, robot, [0], [1.0], fixed_value=np.zeros(3))
    with pytest.raises(ValueError, match="channels"):
        CalibratedMeasurementFactor(POSE, CAL, robot, [11], [1.0])
    # the attachment point on the first pulley's entry point: no cable model there
    v = gtsam.Values()
    v.insert(POSE, gtsam.Pose3(gtsam.Rot3(), robot.entry_points_m[0] - robot.attachments_m[0]))
    v.insert(CAL, c)
    f = CalibratedMeasurementFactor(POSE, CAL, robot, [0, 4], [1.0, 0.0])
    with pytest.raises(InvalidGeometryError, match="l1"):
        f.unwhitenedError(v)


# ---------------------------------------------------------------- end to end


REPEATS = 4  # samples per static pose


@pytest.fixture(scope="module")
def static_poses_log(robot):
    """30 equilibrium poses (sim statics), each read REPEATS times by a robot with unknown length
    and swivel offsets and an AHRS mounting rotation, with the robot file's noise."""
    from cablepose.sim.statics import solve_statics

    rng = np.random.default_rng(40)
    ctrl = np.column_stack([rng.uniform(-0.45, 0.45, 40), rng.uniform(-0.45, 0.45, 40), rng.uniform(0.3, 0.75, 40),
                            np.zeros(40)])  # the prototype's controlled x, y, z, yaw (yaw 0: in its workspace)
    st = solve_statics(robot, ctrl)
    X = st.xyz_rpy[st.in_workspace(robot)][:30]
    assert X.shape == (30, 6)
    X = np.repeat(X, REPEATS, axis=0)
    c = np.zeros(P)
    c[SL["lengths"]] = rng.uniform(-0.02, 0.02, N_CAB)
    c[SL["swivels"]] = np.deg2rad(rng.uniform(-2, 2, N_CAB))
    c[SL["imu"]] = np.deg2rad([8.0, -6.0, 10.0])  # large: GTSAM's chart of b and the solver's differ
    t = np.arange(X.shape[0]) * 0.5
    noise = np.random.default_rng(43).normal(size=(X.shape[0], robot.n_channels))
    return t, X, c, miscalibrated_measurements(robot, t, X, c) + noise * robot.channel_std


def _gtsam_calibration(robot, X, Z, act, fixed, seed, prior=None):
    """LM on a graph of one calibrated factor per sample (free poses, started a cm / 0.6 deg off
    the truth) and the default calibration prior: (calibration key, its marginal covariance, values)."""
    graph = gtsam.NonlinearFactorGraph()
    init = gtsam.Values()
    rng = np.random.default_rng(seed)
    for k in range(X.shape[0]):
        graph.add(calibration_sample_factor(10 + k, CAL, robot, Z[k], active=act, fixed_value=fixed))
        init.insert(10 + k, pose_from_xyz_rpy(X[k] + rng.normal(size=6) * 0.01))
    graph.add(calibration_prior_factor(CAL, default_prior(robot) if prior is None else prior, act))
    init.insert(CAL, np.zeros(act.size))
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(1e-14)
    params.setAbsoluteErrorTol(1e-14)
    params.setMaxIterations(50)
    est = gtsam.LevenbergMarquardtOptimizer(graph, init, params).optimize()
    return est.atVector(CAL), gtsam.Marginals(graph, est).marginalCovariance(CAL), est


def test_gtsam_graph_recovers_length_and_swivel_offsets_like_the_arrowhead_solver(robot, static_poses_log):
    """Lengths and swivel offsets from 30 static poses; the AHRS mounting is known (fixed_value)."""
    t, X, c_true, Z = static_poses_log
    groups = ("lengths", "swivels")
    act = calibration_indices(N_CAB, groups)
    fixed = np.where(np.isin(np.arange(P), act), 0.0, c_true)  # the known mounting rotation
    prior = replace(default_prior(robot), prior_value=fixed.copy(), value=fixed.copy())
    res = calibrate(robot, t, Z, sensors="sli", groups=groups, prior=prior, loss="none", tol=1e-10,
                    max_iterations=50)
    cal = res.calibration
    assert cal.estimated[act].all() and not cal.estimated[np.setdiff1d(np.arange(P), act)].any()

    c_gtsam, cov_gtsam, est = _gtsam_calibration(robot, X, Z, act, fixed, 41)
    std_gtsam = np.sqrt(np.diag(cov_gtsam))
    # recovers the simulated offsets (+-2 cm, +-2 deg) to a few mm / 0.1 deg, within 3.5 std
    err = c_gtsam - c_true[act]
    assert np.max(np.abs(err / std_gtsam)) < 3.5, err / std_gtsam
    assert np.all(std_gtsam[:N_CAB] < 0.004) and np.all(std_gtsam[N_CAB:] < np.deg2rad(0.15)), std_gtsam
    # the same minimum and the same marginal std as the arrowhead Schur solver
    np.testing.assert_allclose(c_gtsam, cal.value[act], rtol=0, atol=1e-6 * cal.std[act].min())
    np.testing.assert_allclose(std_gtsam, cal.std[act], rtol=1e-6)
    for k in range(X.shape[0]):
        T = est.atPose3(10 + k)
        np.testing.assert_allclose(T.translation(), res.xyz_rpy[k, :3], atol=1e-8)
        np.testing.assert_allclose(rpy_from_rotation(T.rotation().matrix()), res.xyz_rpy[k, 3:], atol=1e-8)


def test_gtsam_graph_mounting_rotation_chart_agrees_with_the_arrowhead_solver(robot, static_poses_log):
    """The AHRS mounting (about 14 deg) estimated too: weakly observable from static poses (std
    about 2 deg), so the observability limits are opened and its prior widened to 30 deg.
    GTSAM's additive chart of b and the solver's tangent give the same minimum, and the same
    covariance once GTSAM's is mapped by J_r(b) (unmapped, the std differ by percents)."""
    t, X, c_true, Z = static_poses_log
    groups = ("lengths", "swivels", "imu")
    act = calibration_indices(N_CAB, groups)
    prior = default_prior(robot)
    pstd = prior.prior_std.copy()
    pstd[SL["imu"]] = np.deg2rad(30.0)
    prior = replace(prior, prior_std=pstd, std=pstd.copy())
    limits = {"ratio": 1.0, "lengths": 1.0, "swivels": 1.0, "imu": 1.0, "imu_delay": 1.0, "swivel_delay": 1.0,
              "scale": 1.0}
    res = calibrate(robot, t, Z, sensors="sli", groups=groups, prior=prior, loss="none", tol=1e-10,
                    max_iterations=50, limits=limits)
    cal = res.calibration
    assert cal.estimated[act].all()
    c_gtsam, cov_gtsam, _ = _gtsam_calibration(robot, X, Z, act, None, 42, prior)
    std_gtsam = np.sqrt(np.diag(cov_gtsam))
    assert np.max(np.abs((c_gtsam - c_true[act]) / std_gtsam)) < 3.5
    # the solver takes its prior's gradient on b in its own tangent; with the prior centred on 0
    # that is the same (J_r(b)^T b = b), so the minima coincide
    np.testing.assert_array_less(np.abs(c_gtsam - cal.value[act]), 1e-5 * cal.std[act])
    cov_mapped = covariance_to_solver_tangent(N_CAB, c_gtsam, cov_gtsam, act)
    np.testing.assert_allclose(np.sqrt(np.diag(cov_mapped)), cal.std[act], rtol=1e-3)
    assert np.max(np.abs(std_gtsam / cal.std[act] - 1)) > 0.01  # the charts differ: the map is needed
