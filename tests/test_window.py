"""Sliding window (smoothing/window.py): WNOA prior with q from the data, statuses, marginals."""

import gtsam
import numpy as np
import pytest

from cablepose.io.estimates import pose_errors
from cablepose.models.measurements import predict
from cablepose.models.rotations import pose_from_xyz_rpy, rotation_from_rpy
from cablepose.sim.errors import load_errors
from cablepose.sim.simulate import simulate
from cablepose.sim.trajectories import Trajectory, paper_trajectory
from cablepose.smoothing.motion import MotionPrior
from cablepose.smoothing.smoother import smooth_trajectory
from cablepose.smoothing.window import START_PSD, SlidingWindow, run_window
from cablepose.solvers.batch import solve_batch
from cablepose.solvers.termination import Status, paper_setting


@pytest.fixture(scope="module")
def noisy(robot):
    full = paper_trajectory(rate_hz=100.0)
    tr = Trajectory(full.t[20000:21500], full.controlled[20000:21500], full.description)
    return simulate(robot, tr, load_errors(robot, "table3_gaussian"), seed=4)


def swing_log(robot, seconds, rate_hz=100.0, seed=0, still_s=0.0):
    """Measurements of a kinematic swing (x, y +-8 cm at 1.5 / 1.9 Hz, roll, pitch +-17 deg),
    optionally after ``still_s`` seconds at rest, with the robot file's Gaussian sensor noise."""
    t = np.arange(int(round(seconds * rate_hz))) / rate_hz
    s = np.clip(t - still_s, 0.0, None)
    ramp = np.clip(s / 0.5, 0.0, 1.0)
    X = np.zeros((t.size, 6))
    X[:, 0] = 0.08 * ramp * np.sin(2 * np.pi * 1.5 * s)
    X[:, 1] = 0.08 * ramp * np.sin(2 * np.pi * 1.9 * s + 0.4)
    X[:, 2] = 0.5 + 0.01 * ramp * np.sin(2 * np.pi * 3.7 * s)
    X[:, 3] = 0.3 * ramp * np.sin(2 * np.pi * 1.5 * s + 1.0)
    X[:, 4] = 0.3 * ramp * np.sin(2 * np.pi * 1.9 * s + 2.0)
    pred = predict(robot, rotation_from_rpy(X[:, 3:]), X[:, :3], jacobians=False)
    Z = pred.h + np.random.default_rng(seed).normal(size=pred.h.shape) * robot.channel_std
    return t, X, Z


def test_window_longer_than_the_log_gives_the_whole_trajectory_answer(robot, noisy):
    sub = slice(0, 300)
    for prior in (MotionPrior(psd_rot=1e-3, psd_trans=1e-4), MotionPrior(model="random_walk")):
        s = smooth_trajectory(robot, noisy.t[sub], noisy.measurements[sub], rel_tol=1e-12, prior=prior, gate_probability=None)
        w = run_window(robot, noisy.t[sub], noisy.measurements[sub], 100.0, initial=noisy.truth[0], prior=prior,
                       relinearize_threshold=1e-5, relinearize_tol=1e-6, covariance=False)
        pos, ang = pose_errors(w.xyz_rpy, s.xyz_rpy)
        # the window's weak start priors (pose 1 m, twist 10 m/s) are the only difference
        assert pos.max() < 2e-5 and ang.max() < 2e-5, (prior.model, pos.max(), ang.max())
        if prior.model == "wnoa":
            assert np.abs(w.twist - s.twist)[20:-20].max() < 1e-3


def test_quasi_static_log_q_from_the_data_and_accuracy(robot, noisy):
    dk = solve_batch(robot, noisy.measurements, paper_setting("B-3sigma", robot))
    w = run_window(robot, noisy.t, noisy.measurements, 1.0, initial=noisy.truth[0])
    assert w.psd and np.all(w.prior.q < START_PSD / 100)  # q adapted down from the loose start
    assert "from the data" in w.stop_reason
    e_dk = pose_errors(dk.xyz_rpy, noisy.truth)
    e_w = pose_errors(w.xyz_rpy, noisy.truth)
    assert e_w[0].mean() < 0.5 * e_dk[0].mean() and e_w[1].mean() < 0.5 * e_dk[1].mean()
    assert all(s is Status.SMOOTHED for s in w.status)
    assert w.twist.shape == (1500, 6) and np.isfinite(w.twist).all()


def test_motion_that_starts_swinging_raises_q_at_once(robot):
    t, X, Z = swing_log(robot, 12.0, still_s=8.0)
    dk = solve_batch(robot, Z, paper_setting("B-3sigma", robot))
    w = run_window(robot, t, Z, 0.5, initial=X[0], covariance=False)
    alarms = [h for h in w.psd if h[2] == "innovation alarm"]
    assert alarms and 8.0 <= alarms[0][0] < 8.6  # within 0.6 s of the start of the swing
    swing = t >= 8.0
    e_dk = pose_errors(dk.xyz_rpy[swing], X[swing])
    e_w = pose_errors(w.xyz_rpy[swing], X[swing])
    assert e_w[0].mean() < e_dk[0].mean() and e_w[1].mean() < e_dk[1].mean()


def test_statuses_say_when_the_measurements_cannot_determine_the_pose(robot, noisy):
    n = 200
    Z = noisy.measurements[:n].copy()
    Z[100:110] = np.nan  # nothing measured: bridged
    Z[150, [0, 1, 4, 5, 6, 7, 8, 9]] = np.nan  # 3 residuals: prior only
    w = run_window(robot, noisy.t[:n], Z, 0.5, initial=noisy.truth[0])
    assert all(w.status[i] is Status.BRIDGED for i in range(100, 110))
    assert w.status[150] is Status.PRIOR_ONLY and "3 residual" in w.message[150] and w.flags[150] == "prior_only"
    assert np.isfinite(w.covariance[100:110]).all()
    # si (swivels and AHRS): rank deficient on this robot
    si = run_window(robot, noisy.t[:n], noisy.measurements[:n], 0.5, initial=noisy.truth[0], sensors="si")
    assert all(s is Status.PRIOR_ONLY for s in si.status[1:]) and "rank deficient" in si.message[50]
    # the pose leans on the prior along the free direction; its std says so and covers the error
    err = np.array([gtsam.Pose3.Logmap(pose_from_xyz_rpy(si.xyz_rpy[i]).between(pose_from_xyz_rpy(noisy.truth[i])))
                    for i in range(n)])
    std = np.sqrt(np.diagonal(si.covariance, axis1=1, axis2=2))
    assert np.mean(np.all(np.abs(err) <= 3 * std, axis=1)) >= 0.95
    assert np.median(std[:, 3]) > 10 * np.median(std[:, 4])  # x is the free direction of si


def test_window_marginals_equal_gtsam_key_by_key(robot, noisy):
    w = SlidingWindow(robot, 0.5, initial=noisy.truth[0], prior=MotionPrior(psd_rot=1e-3, psd_trans=1e-4),
                      relinearize_threshold=1e-9, relinearize_skip=1)
    for i in range(120):
        w.add(noisy.t[i], noisy.measurements[i])
    w.flush(2)
    keys = list(range(80, 120))
    batch = w.window_covariances(keys)
    assert sorted(batch) == keys
    for k in keys:
        ref = w.covariance(k)
        np.testing.assert_allclose(batch[k], ref, rtol=1e-5, atol=1e-5 * np.abs(ref).max())
    res = run_window(robot, noisy.t[:300], noisy.measurements[:300], 0.5)
    std = np.sqrt(np.diagonal(res.covariance, axis1=1, axis2=2))
    # sub-3 mm position std, sli, 100 Hz (the first rows, before the window has filled, up to 3.1 mm)
    assert np.isfinite(std).all() and np.median(std[:, 3:]) < 0.003 and np.all(std[:, 3:] < 0.004)
    no = run_window(robot, noisy.t[:50], noisy.measurements[:50], 0.5, covariance=False)
    assert np.isnan(no.covariance).all()


def test_robust_loss_keeps_a_spike_from_moving_the_pose(robot, noisy):
    n = 300
    Z = noisy.measurements[:n].copy()
    Z[150, 0] += 0.10  # a 10 cm spike on l1
    prior = MotionPrior(psd_rot=1e-3, psd_trans=1e-4)
    # screen=False: the loss alone (the default screening would drop the spike before the window)
    plain = run_window(robot, noisy.t[:n], Z, 0.5, initial=noisy.truth[0], prior=prior, covariance=False,
                       screen=False)
    huber = run_window(robot, noisy.t[:n], Z, 0.5, initial=noisy.truth[0], prior=prior, covariance=False,
                       loss="huber", screen=False)
    e_plain = pose_errors(plain.xyz_rpy[140:160], noisy.truth[140:160])[0]
    e_huber = pose_errors(huber.xyz_rpy[140:160], noisy.truth[140:160])[0]
    assert e_huber.max() < 0.5 * e_plain.max() and e_huber.max() < 0.003


def test_window_rejects_late_samples_and_restarts_after_a_fault(robot, noisy):
    w = SlidingWindow(robot, 0.5, initial=noisy.truth[0])
    ups = [w.add(noisy.t[i], noisy.measurements[i]) for i in range(50)]
    assert all(u.status is Status.SMOOTHED for u in ups)
    late = w.add(noisy.t[10], noisy.measurements[10])
    assert late.status is Status.REJECTED and "out of order" in late.message and late.key is None
    assert w.add(noisy.t[49], noisy.measurements[49]).status is Status.REJECTED
    calls = {"n": 0}

    class Boom:  # a fault inside GTSAM: the next update raises once
        def __init__(self, inner):
            self.inner = inner

        def __getattr__(self, name):
            return getattr(self.inner, name)

        def update(self, *a):
            calls["n"] += 1
            raise RuntimeError("map::at")

    w._smoother = Boom(w._smoother)
    up = w.add(noisy.t[50], noisy.measurements[50])
    assert calls["n"] == 1 and w.restarts == 1 and "restarted" in up.message
    assert up.status is Status.SMOOTHED and np.linalg.norm(up.xyz_rpy[:3] - noisy.truth[50, :3]) < 0.01
    nxt = [w.add(noisy.t[i], noisy.measurements[i]) for i in range(51, 120)]
    assert all(u.status is Status.SMOOTHED for u in nxt)
    assert np.linalg.norm(nxt[-1].xyz_rpy[:3] - noisy.truth[119, :3]) < 0.01


def test_offline_window_survives_a_restart(robot, noisy, monkeypatch):
    from cablepose.smoothing import window as W

    real_add = W.SlidingWindow._add_block
    state = {"n": 0}

    def flaky(self, ts, Z, msgs):
        state["n"] += 1
        if state["n"] in (15, 16):  # the block of rows 140-149 fails, and so does the retry of row 140
            raise RuntimeError("simulated fault")
        return real_add(self, ts, Z, msgs)

    monkeypatch.setattr(W.SlidingWindow, "_add_block", flaky)
    res = run_window(robot, noisy.t[:300], noisy.measurements[:300], 0.5)
    assert "1 restart" in res.stop_reason and "restarted" in res.message[140]
    assert np.isfinite(res.xyz_rpy).all()
    assert pose_errors(res.xyz_rpy, noisy.truth[:300])[0].max() < 0.01


def test_bad_options_are_named(robot):
    with pytest.raises(ValueError, match="lag_s"):
        SlidingWindow(robot, 0.0)
    with pytest.raises(ValueError, match="psd_update_s"):
        SlidingWindow(robot, 1.0, psd_update_s=float("nan"))
    with pytest.raises(ValueError, match="measurements"):
        run_window(robot, np.arange(3.0), np.zeros((3, 2)))


def test_chain_engine_agrees_with_isam2(robot, noisy):
    """The compiled chain engine (default) against the iSAM2 reference on the same log: streaming
    (filtered) and fixed-lag poses, twists and marginal std."""
    n = 400
    t, Z = noisy.t[:n], noisy.measurements[:n]
    prior = MotionPrior(psd_rot=1e-3, psd_trans=1e-4)
    out = {}
    for engine in ("isam2", "chain"):
        w = SlidingWindow(robot, 0.5, initial=noisy.truth[0], prior=prior, engine=engine,
                          relinearize_threshold=1e-5, relinearize_skip=1, relinearize_tol=1e-6)
        ups = [w.add(t[i], Z[i]) for i in range(n)]
        keys = list(range(n - 40, n))
        cov = w.window_covariances(keys)
        out[engine] = (np.array([u.xyz_rpy for u in ups]), np.array([w.estimate(k) for k in keys]),
                       np.array([w.twist(k) for k in keys]), np.array([np.sqrt(np.diag(cov[k])) for k in keys]),
                       [u.status for u in ups])
    (f_i, s_i, v_i, std_i, st_i), (f_c, s_c, v_c, std_c, st_c) = out["isam2"], out["chain"]
    assert st_i == st_c
    # streaming estimates: each engine takes one Gauss-Newton step per sample from the prediction
    # (iSAM2) or relinearizes once more (chain): 1e-5 of the sensors' ~1e-3 accuracy
    pos, ang = pose_errors(f_c, f_i)
    assert pos.max() < 3e-5 and ang.max() < 5e-5, (pos.max(), ang.max())
    pos, ang = pose_errors(s_c, s_i)  # fixed-lag (still in the window)
    assert pos.max() < 1e-6 and ang.max() < 1e-6, (pos.max(), ang.max())
    np.testing.assert_allclose(v_c, v_i, atol=1e-4)
    np.testing.assert_allclose(std_c, std_i, rtol=1e-3)
    # offline, q from the data, marginals: the chain's defaults against iSAM2 relinearizing
    # everything (with its defaults iSAM2 stays up to 6e-5 m / 2e-4 rad from that answer, the
    # chain within 1e-6 m / 5e-6 rad)
    a = run_window(robot, t, Z, 0.5, initial=noisy.truth[0], engine="isam2", relinearize_threshold=1e-6,
                   relinearize_skip=1, relinearize_tol=1e-7)
    b = run_window(robot, t, Z, 0.5, initial=noisy.truth[0])
    assert "0 restart" in b.stop_reason and [str(s) for s in a.status] == [str(s) for s in b.status]
    pos, ang = pose_errors(b.xyz_rpy, a.xyz_rpy)
    assert pos.max() < 1e-5 and ang.max() < 2e-5, (pos.max(), ang.max())
    sa = np.sqrt(np.diagonal(a.covariance, axis1=1, axis2=2))
    sb = np.sqrt(np.diagonal(b.covariance, axis1=1, axis2=2))
    np.testing.assert_allclose(sb, sa, rtol=0.01)


def test_chain_marginalization_is_the_schur_complement(robot, noisy):
    """A window shorter than the log gives, for the states still in it, the poses and marginals
    of the whole-log linear system (the dense prior left on the oldest state is exact)."""
    from cablepose.smoothing.window_chain import ChainFixedLag

    n = 120
    prior = MotionPrior(psd_rot=1e-3, psd_trans=1e-4)
    short = SlidingWindow(robot, 0.3, initial=noisy.truth[0], prior=prior, relinearize_tol=1e9)
    long_ = SlidingWindow(robot, 100.0, initial=noisy.truth[0], prior=prior, relinearize_tol=1e9)
    for i in range(n):
        short.add(noisy.t[i], noisy.measurements[i])
        long_.add(noisy.t[i], noisy.measurements[i])
    assert isinstance(short._smoother, ChainFixedLag) and short._smoother.n < 40 and long_._smoother.n == n
    # with no relinearization (tol 1e9) both solve the same linear system at the same points
    keys = list(short._smoother.keys())
    cs, cl = short.window_covariances(keys), long_.window_covariances(keys)
    for k in keys:
        np.testing.assert_allclose(short.estimate(k), long_.estimate(k), atol=1e-9)
        np.testing.assert_allclose(cs[k], cl[k], rtol=1e-7, atol=1e-12)


def test_sl_sensors_run_without_restarts_and_are_flagged(robot, noisy):
    """Swivels and lengths without the AHRS (issue 11: iSAM2 restarted on every sample): the chain
    engine runs through; rows whose std the sensors cannot bound are not called smoothed."""
    n = 600
    # a given q reproduced the restart loop on iSAM2 ("key already exists" on every sample)
    res = run_window(robot, noisy.t[:n], noisy.measurements[:n], 1.0, initial=noisy.truth[0], sensors="sl",
                     prior=MotionPrior(psd_rot=1e-6, psd_trans=1e-6))
    assert "0 restart" in res.stop_reason and not any("restarted" in m for m in res.message)
    assert pose_errors(res.xyz_rpy, noisy.truth[:n])[0].mean() < 0.003
    assert np.isfinite(res.xyz_rpy).all() and np.isfinite(res.covariance).all()
    std = np.sqrt(np.diagonal(res.covariance, axis1=1, axis2=2))
    err = np.array([gtsam.Pose3.Logmap(pose_from_xyz_rpy(res.xyz_rpy[i]).between(pose_from_xyz_rpy(noisy.truth[i])))
                    for i in range(n)])
    assert np.mean(np.all(np.abs(err) <= 3 * std, axis=1)) >= 0.95  # the std covers the error
    smoothed = np.array([s is Status.SMOOTHED for s in res.status])
    # a row called smoothed has its std within the limits; the others say why
    from cablepose.smoothing.statuses import DEFAULT_MAX_STD

    assert np.all(std[smoothed, 3:].max(axis=1) <= DEFAULT_MAX_STD[0] + 1e-12)
    assert all(m for m, s in zip(res.message, smoothed) if not s)
    auto = run_window(robot, noisy.t[:n], noisy.measurements[:n], 1.0, initial=noisy.truth[0], sensors="sl")
    assert "0 restart" in auto.stop_reason and np.isfinite(auto.xyz_rpy).all()


@pytest.mark.parametrize("prior", [MotionPrior(psd_rot=1e-3, psd_trans=1e-4), MotionPrior(model="random_walk")],
                         ids=["wnoa", "random_walk"])
def test_fixed_lag_output_is_the_smoother_of_the_data_seen_when_the_row_leaves(robot, noisy, prior):
    """Offline, row i is read just before the update that marginalizes it: the block of 10 that
    holds the first sample at or after t_i + lag. Its estimate is the whole-trajectory smoother's
    over the samples before that block (marginalization exact, linearization points frozen only
    below relinearize_tol). Measured: the chain within 3e-7 m; iSAM2 (tight settings) up to 5e-4 m
    off with the random walk."""
    n, lag = 400, 0.5
    t, Z = noisy.t[:n], noisy.measurements[:n]
    w = run_window(robot, t, Z, lag, initial=noisy.truth[0], prior=prior, screen=False, covariance=False)
    for i in (40, 179, 250):
        end = (i + int(round(lag * 100))) // 10 * 10
        s = smooth_trajectory(robot, t[:end], Z[:end], rel_tol=1e-12, prior=prior, gate_probability=None)
        pos, ang = pose_errors(w.xyz_rpy[i:i + 1], s.xyz_rpy[i:i + 1])
        assert pos[0] < 2e-6 and ang[0] < 1e-5, (i, pos[0], ang[0])


def test_a_jump_breaks_the_windows_motion_prior(robot):
    """A 25 cm jump: the new interval's WNOA factor is beyond the motion prior's own gate, so it
    is loosened (flag motion_break) and the window re-solved; the rows around the jump keep their
    accuracy (before: 8-14 cm off over 20 rows, 162 rows to recover)."""
    from cablepose.sim import faults as F
    from cablepose.sim.errors import load_errors
    from cablepose.sim.trajectories import Trajectory, paper_trajectory

    full = paper_trajectory(rate_hz=20.24)
    n = 800
    tr = Trajectory(full.t[:n], full.controlled[:n], full.description)
    J = F.jump(robot, tr, load_errors(robot, "table3_gaussian"), 1, n // 2, offset_m=(0.0, 0.0, 0.25))
    r = run_window(robot, J.t, J.measurements)
    assert "motion_break" in r.flags[n // 2] and "motion_break" in r.flags[n // 2 - 1]
    e = np.linalg.norm(r.xyz_rpy[:, :3] - J.truth[:, :3], axis=1)
    near = np.arange(n // 2 - 20, n // 2 + 20)
    assert np.nanmax(e[near]) < 0.01
    off = run_window(robot, J.t, J.measurements, motion_gate=False)
    e_off = np.linalg.norm(off.xyz_rpy[:, :3] - J.truth[:, :3], axis=1)
    assert np.nanmax(e_off[near]) > 0.05  # the gate is what keeps the jump sharp


def test_a_motion_break_does_not_teach_the_window_its_q(robot):
    """The window learns q from its recent poses every few seconds: a jump that the motion gate
    loosened is not motion the prior should follow, so the evidence restarts its chain there. On
    the old code one 25 cm jump raised q_trans about 6e5-fold for the next 10 s (those rows 1.8x
    worse than a window restarted at the jump); now q stays at its level before the jump."""
    from cablepose.sim import faults as F
    from cablepose.sim.errors import load_errors
    from cablepose.sim.trajectories import Trajectory, paper_trajectory

    full = paper_trajectory(rate_hz=20.24)
    n = 1000
    tr = Trajectory(full.t[:n], full.controlled[:n], full.description)
    J = F.jump(robot, tr, load_errors(robot, "realistic"), 1, n // 2, offset_m=(0.0, 0.0, 0.25))
    r = run_window(robot, J.t, J.measurements)
    tj = J.t[n // 2]
    before = [q[3:].mean() for t, q, _ in r.psd if t < tj]
    after = [q[3:].mean() for t, q, _ in r.psd if tj < t < tj + 10.0]
    assert before and after and "motion_break" in r.flags[n // 2]
    assert max(after) < 10.0 * before[-1]


@pytest.mark.parametrize("engine", ["chain", "gtsam", "isam2"])
def test_state_is_the_estimate_and_the_twist_of_a_row(robot, noisy, engine):
    """``SlidingWindow.state(k)`` (what the offline window reads of every row as it leaves) is
    exactly ``(estimate(k), twist(k))`` on every engine, for every sample still in the window."""
    n = 120
    t, Z = noisy.t[:n], noisy.measurements[:n]
    w = SlidingWindow(robot, 0.5, initial=noisy.truth[0], engine=engine)
    for i in range(n):
        w.add(t[i], Z[i])
    keys = np.flatnonzero(t > t[-1] - 0.4)  # inside the 0.5 s lag
    assert keys.size >= 35
    for k in keys:
        x, v = w.state(k)
        assert np.array_equal(x, w.estimate(k)) and np.array_equal(v, w.twist(k))
        assert x.shape == (6,) and v.shape == (6,) and np.isfinite(v).all()
