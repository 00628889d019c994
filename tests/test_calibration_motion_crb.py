"""Cramer-Rao bound of the calibration with the smoother's WNOA motion prior (issue 9): equal to
GTSAM's marginal of the same linearized graph, tends to the free-pose bound as q grows, and
is never looser than it."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from cablepose.calibration import calibration_crb, default_prior
from cablepose.calibration.model import calibrated_model, stream_rates
from cablepose.calibration.motion_crb import calibration_crb_motion_prior
from cablepose.calibration.params import group_slices
from cablepose.factors import calibration_indices, calibration_prior_factor, calibration_sample_factor
from cablepose.models.rotations import rotation_from_rpy
from cablepose.smoothing.motion import MotionPrior, initial_twists, motion_factors, pose_key, twist_key

N_CAB = 4


def swing(N: int, rate_hz: float = 100.0):
    t = np.arange(N) / rate_hz
    X = np.empty((N, 6))
    X[:, 0] = 0.3 * np.sin(2 * np.pi * 0.05 * t + 0.3)
    X[:, 1] = 0.3 * np.sin(2 * np.pi * 0.07 * t + 1.1)
    X[:, 2] = 0.6 + 0.2 * np.sin(2 * np.pi * 0.04 * t + 2.0)
    X[:, 3] = np.deg2rad(8) * np.sin(2 * np.pi * 0.9 * t + 0.5)
    X[:, 4] = np.deg2rad(8) * np.sin(2 * np.pi * 0.8 * t + 2.5)
    X[:, 5] = np.deg2rad(20) * np.sin(2 * np.pi * 0.03 * t + 4.0)
    return t, X


def calibration_value():
    sl = group_slices(N_CAB)
    c = np.zeros(3 * N_CAB + 5)
    c[sl["lengths"]] = [0.01, -0.015, 0.005, 0.02]
    c[sl["swivels"]] = np.deg2rad([1.0, -0.5, 1.5, -2.0])
    return c  # mounting 0 (GTSAM's additive chart equals the solver's there), delays 0


def test_motion_prior_bound_equals_gtsam_marginal_of_the_same_graph(robot):
    # the same information built by GTSAM from CalibratedMeasurementFactors (rates as data: the
    # stencil's along the true poses), WnoaMotionFactorPose3 and the prior, linearized at the
    # truth and marginalized by gtsam.Marginals
    t, X = swing(300)
    c = calibration_value()
    q = np.array([2.0, 2.0, 2.0, 0.5, 0.5, 0.5])
    got = calibration_crb_motion_prior(robot, t, X, c, q)
    R, p = rotation_from_rpy(X[:, 3:]), X[:, :3]
    h = calibrated_model(robot, R, p, c, None, jacobians=False)[0]
    rates = stream_rates(t, h, robot.angle_channels, 0.08)
    active = calibration_indices(N_CAB, "lengths,swivels,imu,time")
    C = gtsam.symbol("c", 0)
    g = motion_factors(t, MotionPrior(), q=q)
    values = gtsam.Values()
    M = np.zeros((t.size, 4, 4))
    M[:, :3, :3], M[:, :3, 3], M[:, 3, 3] = R, p, 1.0
    w = initial_twists(M, t)
    for k in range(t.size):
        g.add(calibration_sample_factor(pose_key(k), C, robot, h[k], active=active, fixed_value=c, rates=rates[k]))
        values.insert(pose_key(k), gtsam.Pose3(gtsam.Rot3(R[k]), p[k]))
        values.insert(twist_key(k), w[k])
    g.add(calibration_prior_factor(C, default_prior(robot), active))
    values.insert(C, c[active])
    want = np.sqrt(np.diag(gtsam.Marginals(g, values).marginalCovariance(C)))
    np.testing.assert_allclose(got[active], want, rtol=1e-6)


def test_motion_prior_bound_tends_to_free_poses_and_is_never_looser(robot):
    t, X = swing(500)
    c = calibration_value()
    free = calibration_crb(robot, t, X, c)
    asked = np.isfinite(free)
    loose = calibration_crb_motion_prior(robot, t, X, c, np.full(6, 1e6))
    np.testing.assert_allclose(loose[asked], free[asked], rtol=1e-4)
    tight = calibration_crb_motion_prior(robot, t, X, c, np.full(6, 1e-2))
    assert np.all(tight[asked] <= free[asked] * (1 + 1e-9))
    assert np.min(tight[asked] / free[asked]) < 0.9  # a strong prior does add information somewhere


def test_a_stationary_prior_barely_penalizes_an_exact_time_shift(robot):
    # what the bound's delay information rests on: the linearized shift x + d dx/dt has a large
    # prior curvature, the exact shift of the same motion (one sample, no interpolation) none
    from cablepose.calibration.motion_crb import time_shift_prior_check

    t, X = swing(600)
    X[:, 3] += np.deg2rad(2) * np.sin(2 * np.pi * 3.0 * t)  # a faster component: more jerk
    out = time_shift_prior_check(t, X, np.array([1e-3] * 3 + [1e-4] * 3))
    assert out["d_s"] == pytest.approx(0.01)
    assert out["linearized_curvature"] > 20.0
    assert abs(out["exact_shift_change"]) < 0.05 * out["linearized_curvature"]
