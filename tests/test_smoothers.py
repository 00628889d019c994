"""Whole-trajectory and sliding-window smoothers."""

import gtsam
import numpy as np
import pytest

from cablepose.solvers.batch import solve_batch
from cablepose.io.estimates import pose_errors
from cablepose.smoothing.motion import MotionPrior
from cablepose.sim.errors import load_errors
from cablepose.sim.simulate import simulate
from cablepose.sim.trajectories import Trajectory, paper_trajectory
from cablepose.smoothing.smoother import smooth_trajectory
from cablepose.solvers.termination import Status, paper_setting
from cablepose.smoothing.window import run_window


def _segment(robot, n, errors, seed=1, start=0):
    full = paper_trajectory(rate_hz=100.0)
    tr = Trajectory(full.t[start : start + n], full.controlled[start : start + n], full.description)
    return simulate(robot, tr, load_errors(robot, errors), seed=seed)


@pytest.fixture(scope="module")
def clean(robot):
    return _segment(robot, 600, "none")


@pytest.fixture(scope="module")
def noisy(robot):
    return _segment(robot, 1500, "table3_gaussian", seed=4, start=20000)


def _max_err(X, truth):
    pos, ang = pose_errors(X, truth)
    return pos.max(), ang.max()


# priors that do not contradict the true motion: a loose random walk (0.02 m, 0.02 rad per
# 100 Hz step), or a loose WNOA (constant velocity) prior
LOOSE = MotionPrior(model="random_walk", rw_rot=0.2, rw_trans=0.2)
WNOA_LOOSE = MotionPrior(model="wnoa", psd_rot=1.0, psd_trans=1.0)


@pytest.mark.parametrize("prior", [LOOSE, WNOA_LOOSE], ids=["random_walk", "wnoa"])
def test_noise_free_data_gives_the_truth(robot, clean, prior):
    s = smooth_trajectory(robot, clean.t, clean.measurements, prior=prior)
    assert s.stop_reason.startswith("converged") and s.ok.all()
    pos, ang = _max_err(s.xyz_rpy, clean.truth)
    assert pos < 1e-5 and ang < 1e-5
    if prior.model == "random_walk":
        w = run_window(robot, clean.t, clean.measurements, 0.5, prior=prior)
        pos, ang = _max_err(w.xyz_rpy, clean.truth)
        assert pos < 1e-5 and ang < 1e-5


def test_a_tight_random_walk_biases_toward_standing_still(robot, clean):
    """The random walk's default (1 mm after 1 s) trades a small lag on noise-free data for less noise."""
    s = smooth_trajectory(robot, clean.t, clean.measurements, prior=MotionPrior(model="random_walk"))
    pos, _ = _max_err(s.xyz_rpy, clean.truth)
    assert 1e-5 < pos < 3e-3


def test_smoothers_beat_dk_on_noisy_data(robot, noisy):
    dk = solve_batch(robot, noisy.measurements, paper_setting("B-3sigma", robot))
    e_dk = pose_errors(dk.xyz_rpy, noisy.truth)[0].mean()
    s = smooth_trajectory(robot, noisy.t, noisy.measurements)
    w = run_window(robot, noisy.t, noisy.measurements, 1.0, initial=noisy.truth[0])
    e_s = pose_errors(s.xyz_rpy, noisy.truth)[0].mean()
    e_w = pose_errors(w.xyz_rpy, noisy.truth)[0].mean()
    assert e_s < e_dk / 2 and e_w < e_dk / 2, (e_dk, e_s, e_w)


def test_missing_measurements_and_failed_samples_break_neither_smoother(robot, noisy):
    Z = noisy.measurements[:500].copy()
    Z[100:110] = np.nan  # nothing measured for 0.1 s
    Z[200, :4] = np.nan  # lengths missing
    Z[300, 2] = np.inf  # a broken reading
    Z[400, [0, 1, 4, 5, 6, 7, 8, 9]] = np.nan  # 3 residuals left: DK fails, smoothers bridge
    Z0 = Z.copy()
    t = noisy.t[:500]
    s = smooth_trajectory(robot, t, Z)
    w = run_window(robot, t, Z, 1.0)
    np.testing.assert_array_equal(Z, Z0)
    for res in (s, w):
        assert res.xyz_rpy.shape == (500, 6) and np.isfinite(res.xyz_rpy).all()
        assert all(res.status[i] is Status.BRIDGED for i in range(100, 110))
        assert res.status[300] is Status.SMOOTHED and "infinite" in res.message[300]
        pos, _ = pose_errors(res.xyz_rpy, noisy.truth[:500])
        assert pos.max() < 0.01
    dk = solve_batch(robot, Z, paper_setting("B-3sigma", robot))
    # 3 residuals: DK fails; the smoother gives a pose from the prior and says so
    assert not dk.ok[400] and s.status[400] is Status.PRIOR_ONLY and "prior_only" in s.flags[400]
    assert "3 residuals" in s.message[400]


def test_marginal_covariances_on_request(robot, noisy):
    s = smooth_trajectory(robot, noisy.t[:200], noisy.measurements[:200], marginals=True)
    assert np.isfinite(s.covariance).all()
    dk = solve_batch(robot, noisy.measurements[:200], paper_setting("B-sigma", robot))
    # the smoother knows more than any single sample
    assert np.all(np.trace(s.covariance[:, 3:, 3:], axis1=1, axis2=2) < np.trace(dk.covariance[:, 3:, 3:], axis1=1, axis2=2))


def test_smoother_bridges_a_sample_invalid_at_its_start(robot, noisy):
    X0 = noisy.truth[:100].copy()
    X0[40, :3] = robot.entry_points_m[0] - robot.attachments_m[0]  # a_1 on d_1: model invalid
    X0[40, 3:] = 0.0
    s = smooth_trajectory(robot, noisy.t[:100], noisy.measurements[:100], initial=X0)
    assert s.status[40] is Status.BRIDGED and "invalid at the starting pose" in s.message[40]
    assert s.stop_reason.startswith("converged")
    assert np.linalg.norm(s.xyz_rpy[40, :3] - noisy.truth[40, :3]) < 0.01
