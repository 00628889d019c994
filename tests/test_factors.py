"""GTSAM factors: Jacobians through Values.retract, wrapping, contract, thresholds."""

import gtsam
import numpy as np
import pytest
from conftest import random_workspace_poses

from cablepose.factors import (
    AttitudeFactor,
    CableLengthFactor,
    InvalidGeometryError,
    PoseMeasurementFactor,
    SwivelAngleFactor,
)
from cablepose.models.measurements import PoseModelCache, predict
from cablepose.models.rotations import pose_from_xyz_rpy, rotation_from_rpy


def check_factor_jacobians(factor, values: gtsam.Values, delta=1e-6):
    """Python twin of EXPECT_CORRECT_FACTOR_JACOBIANS: the linearized whitened Jacobian vs
    central differences of the whitened error through Values.retract. Returns max rel. error."""
    A, b = factor.linearize(values).jacobian()
    np.testing.assert_allclose(b, -factor.whitenedError(values), atol=1e-12)
    key = factor.keys()[0]
    num = np.zeros_like(A)
    for k in range(6):
        d = np.zeros(6)
        d[k] = delta
        vp, vm = gtsam.VectorValues(), gtsam.VectorValues()
        vp.insert(key, d)
        vm.insert(key, -d)
        num[:, k] = (factor.whitenedError(values.retract(vp)) - factor.whitenedError(values.retract(vm))) / (2 * delta)
    return float(np.max(np.abs(A - num) / np.maximum(1.0, np.abs(num))))


def _factors_at(robot, pose_vec, rng):
    T = pose_from_xyz_rpy(pose_vec)
    h = predict(robot, T.rotation().matrix(), T.translation()).h[0]
    z = h + rng.normal(0, 1, h.size) * robot.channel_std  # off the model: non-zero residuals
    cache = PoseModelCache(robot)
    fs = [CableLengthFactor(7, robot, i, z[i], cache=cache) for i in range(4)]
    fs += [SwivelAngleFactor(7, robot, i, z[4 + i], cache=cache) for i in range(4)]
    fs += [AttitudeFactor(7, robot, z[8:], cache=cache), AttitudeFactor(7, robot, z[8:10], ("roll", "pitch"))]
    fs += [AttitudeFactor(7, robot, z[[10]], ("yaw",))]
    return T, fs


def test_factor_jacobians_match_numerical_derivatives(robot):
    rng = np.random.default_rng(10)
    worst = 0.0
    for pose_vec in random_workspace_poses(rng, 100):
        T, fs = _factors_at(robot, pose_vec, rng)
        values = gtsam.Values()
        values.insert(7, T)
        for f in fs:
            worst = max(worst, check_factor_jacobians(f, values))
    assert worst < 1e-6, worst


def test_factor_error_is_model_minus_measurement(robot):
    T = pose_from_xyz_rpy([0.1, 0.2, 0.6, 0.05, -0.02, 0.3])
    h = predict(robot, T.rotation().matrix(), T.translation()).h[0]
    values = gtsam.Values()
    values.insert(0, T)
    f = CableLengthFactor(0, robot, 2, h[2] - 0.004)
    assert f.residuals(values) == pytest.approx([0.004], abs=1e-15)
    assert f.measurement[0] == h[2] - 0.004 and f.std[0] == robot.length_std_m[2]
    assert f.error(values) == pytest.approx(0.5 * (0.004 / robot.length_std_m[2]) ** 2)
    a = AttitudeFactor(0, robot, h[[8, 9]] + [0.01, -0.02], ("roll", "pitch"), k_sigma=3)
    assert a.dim() == 2
    np.testing.assert_allclose(a.residuals(values), [-0.01, 0.02], atol=1e-14)
    np.testing.assert_allclose(a.thresholds, 3 * robot.attitude_std_rad[:2])
    assert a.channel_names == ("roll", "pitch")


def test_angle_residuals_are_wrapped(robot):
    T = pose_from_xyz_rpy([0.0, 0.0, 0.5, 0.0, 0.0, np.pi - 0.001])
    values = gtsam.Values()
    values.insert(0, T)
    f = AttitudeFactor(0, robot, [-np.pi + 0.001], ("yaw",))
    assert f.residuals(values)[0] == pytest.approx(-0.002, abs=1e-12)
    s = SwivelAngleFactor(0, robot, 0, 0.0)
    sig = predict(robot, T.rotation().matrix(), T.translation()).h[0, 4]
    s2 = SwivelAngleFactor(0, robot, 0, sig + 2 * np.pi)
    assert s2.residuals(values)[0] == pytest.approx(0.0, abs=1e-12)
    assert s.residuals(values)[0] == pytest.approx(sig)


def test_itc5_thresholds_carried_and_checked(robot):
    T = pose_from_xyz_rpy([0.0, 0.0, 0.5, 0, 0, 0])
    h = predict(robot, T.rotation().matrix(), T.translation()).h[0]
    values = gtsam.Values()
    values.insert(0, T)
    f = CableLengthFactor(0, robot, 0, h[0] + 0.002, threshold_m=0.003)
    assert f.thresholds[0] == 0.003 and f.within_thresholds(values)
    g = CableLengthFactor(0, robot, 0, h[0] + 0.004, threshold_m=0.003)
    assert not g.within_thresholds(values)
    k = SwivelAngleFactor(0, robot, 1, h[5], k_sigma=3)
    assert k.thresholds[0] == pytest.approx(3 * robot.swivel_std_rad[1])


def test_invalid_geometry_raises_through_gtsam(robot):
    d0, a0 = robot.entry_points_m[0], robot.attachments_m[0]
    values = gtsam.Values()
    values.insert(0, gtsam.Pose3(gtsam.Rot3(), d0 - a0))
    f = CableLengthFactor(0, robot, 0, 1.0)
    graph = gtsam.NonlinearFactorGraph()
    graph.add(f)
    with pytest.raises((InvalidGeometryError, RuntimeError)):
        graph.linearize(values)


def test_bad_constructor_arguments(robot):
    with pytest.raises(ValueError, match="cable index"):
        CableLengthFactor(0, robot, 4, 1.0)
    with pytest.raises(ValueError, match="angles"):
        AttitudeFactor(0, robot, [0.0], ("heading",))
    with pytest.raises(ValueError, match="finite"):
        PoseMeasurementFactor(0, robot, [0], [np.nan], [0.01])
    with pytest.raises(ValueError, match="std"):
        PoseMeasurementFactor(0, robot, [0], [1.0], [0.0])


def test_factors_drive_gtsam_gauss_newton_to_the_truth(robot):
    rng = np.random.default_rng(11)
    truth = np.array([0.3, -0.2, 0.7, 0.05, -0.04, 0.2])
    T = pose_from_xyz_rpy(truth)
    h = predict(robot, rotation_from_rpy(truth[3:]), truth[:3]).h[0]
    graph = gtsam.NonlinearFactorGraph()
    for i in range(4):
        graph.add(CableLengthFactor(0, robot, i, h[i]))
    graph.add(AttitudeFactor(0, robot, h[8:]))
    initial = gtsam.Values()
    initial.insert(0, T.retract(rng.normal(0, 0.05, 6)))
    result = gtsam.GaussNewtonOptimizer(graph, initial).optimize()
    assert result.atPose3(0).equals(T, 1e-9)


def test_debug_mode_validates_output(robot):
    from cablepose.factors import measurement_factors as mf

    values = gtsam.Values()
    values.insert(0, pose_from_xyz_rpy([0.0, 0.0, 0.5, 0, 0, 0]))
    f = PoseMeasurementFactor(0, robot, [0, 4, 8], [1.8, 0.7, 0.0], [0.01, 0.01, 0.01], debug=True)
    A, _ = f.linearize(values).jacobian()
    assert A.shape == (3, 6) and np.isfinite(A).all()
    with pytest.raises(FloatingPointError, match="Jacobian"):
        mf._check(np.zeros((2, 6)), np.zeros(3))
    with pytest.raises(FloatingPointError, match="finite"):
        mf._check(None, np.array([np.nan]))


def test_robust_loss_formulas_match_gtsam_mestimators():
    from cablepose.solvers.robust import RobustLoss

    e = np.linspace(-12, 12, 97)
    for name, make in (("huber", gtsam.noiseModel.mEstimator.Huber.Create),
                       ("cauchy", gtsam.noiseModel.mEstimator.Cauchy.Create)):
        for k in (1.0, 1.345, 2.385, 4.0):
            loss, est = RobustLoss(name, k), make(k)
            np.testing.assert_allclose(loss.weight(e), [est.weight(x) for x in e], rtol=1e-12)
            np.testing.assert_allclose(loss.rho(e), [est.loss(x) for x in e], rtol=1e-12, atol=1e-15)
    none = RobustLoss("none")
    np.testing.assert_allclose(none.weight(e), 1.0)
    np.testing.assert_allclose(none.rho(e), 0.5 * e * e)
    with pytest.raises(ValueError, match="loss"):
        RobustLoss("tukey")
    with pytest.raises(ValueError, match="tuning constant"):
        RobustLoss("huber", -1.0)


def test_robust_one_channel_factor_reweights_like_irls(robot):
    """GTSAM's Robust model on a one-channel factor scales the whitened row by sqrt(w(e)): the
    linearized system equals the numpy IRLS rows used by the batch path."""
    from cablepose.solvers.robust import RobustLoss, robust_noise_model

    rng = np.random.default_rng(11)
    pose_vec = random_workspace_poses(rng, 1)[0]
    T = pose_from_xyz_rpy(pose_vec)
    pred = predict(robot, T.rotation().matrix(), T.translation())
    values = gtsam.Values()
    values.insert(3, T)
    for name in ("huber", "cauchy"):
        loss = RobustLoss(name)
        for c, off in ((0, 0.02), (5, 0.001), (9, 0.05)):
            s = robot.channel_std[c]
            z = pred.h[0, c] + off
            f = PoseMeasurementFactor(3, robot, [c], [z], [s], noise_model=robust_noise_model(loss, float(s)))
            A, b = f.linearize(values).jacobian()
            e = (pred.h[0, c] - z) / s
            sw = np.sqrt(loss.weight(np.array([e])))[0]
            np.testing.assert_allclose(A[0], sw * pred.J[0, c] / s, rtol=1e-9, atol=1e-12)
            np.testing.assert_allclose(b[0], -sw * e, rtol=1e-9)
            assert f.error(values) == pytest.approx(float(loss.rho(np.array([e]))[0]), rel=1e-9)
