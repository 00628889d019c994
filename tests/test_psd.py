"""WNOA power spectral density by maximum likelihood (smoothing/psd.py)."""

import numpy as np
import pytest

from cablepose.models.lie import so3_exp
from cablepose.models.rotations import rpy_from_rotation
from cablepose.smoothing.psd import (
    _Windows,
    estimate_wnoa_psd,
    wnoa_linear_smooth,
    wnoa_loglik,
    world_coordinates,
)


def _wnoa_paths(rng, t, q, C):
    """Exact samples of the linear WNOA model (C axes, PSD q, or q (N-1,) per step) at times t."""
    N = t.size
    q = np.broadcast_to(np.asarray(q, dtype=float), (N - 1,))
    p, v = np.zeros((N, C)), np.zeros((N, C))
    for k in range(1, N):
        h = t[k] - t[k - 1]
        L = np.linalg.cholesky(np.array([[h**3 / 3, h**2 / 2], [h**2 / 2, h]]))
        w = np.sqrt(q[k - 1]) * (rng.normal(size=(C, 2)) @ L.T)
        p[k] = p[k - 1] + h * v[k - 1] + w[:, 0]
        v[k] = v[k - 1] + w[:, 1]
    return p


def _poses(rng, t, q_rot, q_trans, s_rot=1e-3, s_trans=1e-3):
    """DK-like outputs: world rotation increments and positions from WNOA paths, plus noise."""
    phi = _wnoa_paths(rng, t, q_rot, 3)
    p = _wnoa_paths(rng, t, q_trans, 3) + np.array([0.0, 0.0, 0.5])
    inc = so3_exp(np.diff(phi, axis=0))
    R = np.empty((t.size, 3, 3))
    R[0] = np.eye(3)
    for k in range(1, t.size):
        R[k] = inc[k - 1] @ R[k - 1]
    Rm = so3_exp(rng.normal(size=(t.size, 3)) * s_rot) @ R
    X = np.column_stack([p + rng.normal(size=(t.size, 3)) * s_trans, rpy_from_rotation(Rm)])
    cov = np.zeros((t.size, 6, 6))
    cov[:, :3, :3] = np.eye(3) * s_rot**2
    cov[:, 3:, 3:] = np.eye(3) * s_trans**2
    return X, cov


def _kalman_loglik(t, y, r, q, kappa=1e8):
    """Textbook Kalman filter log-likelihood with a wide Gaussian start N(0, kappa I)."""
    ll, m, P = 0.0, np.zeros(2), np.eye(2) * kappa
    for k in range(t.size):
        if k:
            h = t[k] - t[k - 1]
            F = np.array([[1.0, h], [0.0, 1.0]])
            m, P = F @ m, F @ P @ F.T + q * np.array([[h**3 / 3, h**2 / 2], [h**2 / 2, h]])
        if np.isfinite(y[k]):
            S = P[0, 0] + r[k]
            e = y[k] - m[0]
            ll -= 0.5 * (np.log(2 * np.pi * S) + e * e / S)
            K = P[:, 0] / S
            m, P = m + K * e, P - np.outer(K, P[0])
    return ll


@pytest.fixture(scope="module")
def irregular():
    rng = np.random.default_rng(3)
    t = np.cumsum(rng.uniform(0.005, 0.015, 300))
    y = _wnoa_paths(rng, t, 0.5, 1) + rng.normal(size=(300, 1)) * 1e-2
    y[40:55] = np.nan
    return t, y, np.full_like(y, 1e-4)


def test_evidence_equals_a_kalman_filter(irregular):
    t, y, r = irregular
    # the diffuse evidence differs from a wide-start filter by a constant (log kappa) only
    d_band = wnoa_loglik(t, y, r, [0.05]) - wnoa_loglik(t, y, r, [5.0])
    d_kf = _kalman_loglik(t, y[:, 0], r[:, 0], 0.05) - _kalman_loglik(t, y[:, 0], r[:, 0], 5.0)
    assert d_band == pytest.approx(d_kf, rel=1e-6, abs=1e-4)
    assert wnoa_loglik(t, y, r, [0.5]) - _kalman_loglik(t, y[:, 0], r[:, 0], 0.5) == pytest.approx(np.log(1e8), abs=1e-4)
    # the estimator's vectorized forward pass (one chain) gives the same number as the band Cholesky
    win = _Windows(t, y, r, t.size)
    for q in (0.05, 0.5, 5.0):
        assert -0.5 * win.neg2(np.array([[q]])).sum() == pytest.approx(wnoa_loglik(t, y, r, [q]), abs=1e-5)


def test_windows_are_independent_chains(irregular):
    t, y, r = irregular
    win = _Windows(t, y, r, 100)
    per = win.neg2(np.array([[0.5]]))[0]
    for w in range(3):
        s = slice(100 * w, 100 * (w + 1))
        assert -0.5 * per[w] == pytest.approx(wnoa_loglik(t[s], y[s], r[s], [0.5]), abs=1e-5)


@pytest.mark.parametrize("q_rot, q_trans", [(1e-2, 1e-4), (1.0, 0.1)], ids=["slow", "fast"])
def test_ml_recovers_a_known_psd(q_rot, q_trans):
    rng = np.random.default_rng(11)
    t = np.cumsum(rng.uniform(0.008, 0.012, 20000))  # irregular sampling around 100 Hz
    X, cov = _poses(rng, t, q_rot, q_trans)
    X[500:700] = np.nan  # unsolved DK samples
    cov[900:950] = np.nan
    est = estimate_wnoa_psd(t, X, cov, confidence=None, segments="single")
    assert est.q_rot == pytest.approx(q_rot, rel=0.2)
    assert est.q_trans == pytest.approx(q_trans, rel=0.2)
    assert est.samples_used == 20000 - 250
    assert np.array_equal(est.q, estimate_wnoa_psd(t, X, cov, confidence=None, segments="single").q)  # deterministic
    auto = estimate_wnoa_psd(t, X, cov, confidence=None)
    assert len(auto.segments) == 1  # motion of one character: no change point
    assert "q_rot" in est.describe() and "m^2/s^3" in est.describe()


def test_motion_that_changes_character_gets_segments():
    rng = np.random.default_rng(5)
    t = np.arange(12000) * 0.01  # 60 s quasi-static, then 60 s fast
    step = np.arange(t.size - 1) < 6000
    X, cov = _poses(rng, t, np.where(step, 1e-4, 1.0), np.where(step, 1e-6, 0.1))
    est = estimate_wnoa_psd(t, X, cov, confidence=None)
    assert len(est.segments) == 2
    assert abs(est.segments[1].t_start_s - 60.0) < 5.0
    slow, fast = est.segments
    assert slow.q[3] == pytest.approx(1e-6, rel=0.5) and fast.q[3] == pytest.approx(0.1, rel=0.3)
    assert fast.q[0] == pytest.approx(1.0, rel=0.3)
    assert est.segmented_log_likelihood > est.log_likelihood
    q = est.q_intervals(t)
    assert q.shape == (t.size - 1, 6) and q[100, 3] == slow.q[3] and q[-1, 3] == fast.q[3]
    single = estimate_wnoa_psd(t, X, cov, confidence=None, segments="single")
    assert len(single.segments) == 1 and single.segments[0].samples == t.size


def test_world_coordinates_unroll_a_rotation_about_a_fixed_axis():
    ang = np.linspace(0.0, 3 * np.pi, 400)  # beyond pi: the running sum does not wrap
    axis = np.array([1.0, 2.0, 2.0]) / 3.0
    R = so3_exp(ang[:, None] * axis)
    X = np.column_stack([np.zeros((400, 3)), rpy_from_rotation(R)])
    y, r = world_coordinates(X, measurement_std=np.full(6, 1e-3))
    np.testing.assert_allclose(y[:, :3], ang[:, None] * axis, atol=1e-9)
    np.testing.assert_allclose(r, 1e-6)
    with pytest.raises(ValueError, match="covariance"):
        world_coordinates(X)


def test_linear_smoother_beats_the_raw_samples():
    rng = np.random.default_rng(2)
    t = np.arange(3000) * 0.01
    p = _wnoa_paths(rng, t, 1e-3, 2)
    y = p + rng.normal(size=p.shape) * 1e-3
    y[1000:1010] = np.nan
    sm = wnoa_linear_smooth(t, y, np.full_like(y, 1e-6), np.full((t.size - 1, 2), 1e-3))
    ok = np.isfinite(y[:, 0])
    assert np.abs(sm - p).mean() < 0.5 * np.abs(y[ok] - p[ok]).mean()
    assert np.isfinite(sm).all()


def test_bad_input_is_named():
    t = np.arange(10) * 0.01
    X = np.zeros((10, 6))
    with pytest.raises(ValueError, match="usable rows"):
        estimate_wnoa_psd(t, np.full((10, 6), np.nan), measurement_std=np.ones(6))
    with pytest.raises(ValueError, match="xyz_rpy"):
        estimate_wnoa_psd(t, X[:5], measurement_std=np.ones(6))
    with pytest.raises(ValueError, match="segments"):
        estimate_wnoa_psd(t, X, measurement_std=np.ones(6), segments="many")
    with pytest.raises(ValueError, match="bounds"):
        estimate_wnoa_psd(t, X, measurement_std=np.ones(6), bounds=(1.0, 0.1))
    X0 = X.copy()
    estimate_wnoa_psd(t, X, measurement_std=np.full(6, 1e-3))
    np.testing.assert_array_equal(X, X0)


def test_heavy_tailed_dk_errors_do_not_pass_for_motion():
    """3% of the rows 20x off their covariance (spikes, a stuck swivel): the Gaussian evidence
    explains them as motion (q 1000x too large); the Student-t reweighting recovers q."""
    t = np.arange(6000) * 0.01
    for q_rot, q_trans in [(1e-2, 1e-4), (1.0, 0.1)]:
        rng = np.random.default_rng(21)
        X, cov = _poses(rng, t, q_rot, q_trans)
        bad = rng.random(t.size) < 0.03
        X[bad, :3] += rng.normal(size=(int(bad.sum()), 3)) * 20e-3
        gauss = estimate_wnoa_psd(t, X, cov, confidence=None, segments="single", robust=None)
        assert gauss.q_trans > 100 * q_trans  # the failure the reweighting is for
        est = estimate_wnoa_psd(t, X, cov, confidence=None, segments="single")
        assert est.q_trans == pytest.approx(q_trans, rel=0.2)
        assert est.q_rot == pytest.approx(q_rot, rel=0.2)  # the clean group is left alone
    with pytest.raises(ValueError, match="robust"):
        estimate_wnoa_psd(t, X, cov, confidence=None, robust=0.0)


def test_robust_default_does_not_bias_clean_data():
    t = np.arange(6000) * 0.01
    rng = np.random.default_rng(22)
    X, cov = _poses(rng, t, 1.0, 0.1)
    est, gauss = estimate_wnoa_psd(t, X, cov, confidence=None, segments="single"), estimate_wnoa_psd(t, X, cov, confidence=None, segments="single", robust=None)
    assert est.q_rot == pytest.approx(gauss.q_rot, rel=0.1) and est.q_trans == pytest.approx(gauss.q_trans, rel=0.1)


def test_degree_level_rotation_noise_neither_walks_nor_breaks_the_pass():
    """Rotation noise of 3 deg (DK with sensors sl): the coordinates stay within the noise of a
    static rotation (the running sum of increments walked 4x further), and q_rot is recovered
    (the information pass, evaluated below its numerical floor, returned the lower bound)."""
    rng = np.random.default_rng(5)
    R = so3_exp(rng.normal(size=(20000, 3)) * 0.05) @ so3_exp(np.array([[0.3, -0.2, 1.0]]))
    X = np.column_stack([np.zeros((20000, 3)), rpy_from_rotation(R)])
    y, _ = world_coordinates(X, measurement_std=np.full(6, 0.05))
    assert np.std(y[:, :3]) < 0.07 and np.abs(y[:, :3] - y[:, :3].mean(axis=0)).max() < 0.3
    t = np.arange(6000) * 0.01
    X, cov = _poses(np.random.default_rng(23), t, 1e-2, 1e-4, s_rot=0.05)
    est = estimate_wnoa_psd(t, X, cov, confidence=None, segments="single")
    assert est.q_rot == pytest.approx(1e-2, rel=0.2)


def test_window_evidence_matches_the_band_cholesky_down_to_the_floor():
    rng = np.random.default_rng(1)
    t = np.arange(256) * 0.01
    y = rng.normal(size=(256, 1)) * 0.05 + 0.3 * t[:, None]
    r = np.full_like(y, 0.05**2)
    win = _Windows(t, y, r, 256)
    floor = win.q_floor[0]
    assert floor == pytest.approx(12 * 1e-10 * 0.05**2 / 0.01**3)
    for q in (floor, 10 * floor, 1e-3, 1.0):
        assert win.neg2(np.array([[q]]))[0, 0] == pytest.approx(-2 * wnoa_loglik(t, y, r, [q]), abs=0.05)
    # below the floor: the value at the floor (the exact evidence is flat there)
    assert win.neg2(np.array([[floor * 1e-4]]))[0, 0] == win.neg2(np.array([[floor]]))[0, 0]


def test_converged_dk_has_independent_errors(robot):
    """Batch DK with the 3-sigma early stop keeps part of the previous row's error on slow
    motion; to convergence the errors are independent (what the estimate assumes)."""
    from cablepose.sim.errors import load_errors
    from cablepose.sim.simulate import simulate
    from cablepose.sim.trajectories import Trajectory, paper_trajectory
    from cablepose.solvers.batch import solve_batch
    from cablepose.solvers.termination import paper_setting
    from cablepose.smoothing.psd import converged_dk

    full = paper_trajectory(rate_hz=100.0)
    sim = simulate(robot, Trajectory(full.t[:800], full.controlled[:800], full.description),
                   load_errors(robot, "table3_gaussian"), seed=2)
    early = solve_batch(robot, sim.measurements, paper_setting("B-3sigma", robot), faults=None)
    X, C = converged_dk(robot, sim.measurements, early.xyz_rpy)
    assert X.shape == (800, 6) and C.shape == (800, 6, 6) and np.isfinite(X).all()

    def lag10(Xe):
        e = Xe[:, :3] - sim.truth[:, :3]
        return np.mean([np.corrcoef(e[10:, a], e[:-10, a])[0, 1] for a in range(3)])

    assert lag10(np.asarray(early.xyz_rpy)) > 0.3 and abs(lag10(X)) < 0.15
    q_early = estimate_wnoa_psd(sim.t, early.xyz_rpy, early.covariance, segments="single").q_trans
    q_conv = estimate_wnoa_psd(sim.t, X, C, segments="single").q_trans
    assert q_conv < q_early / 100
    Xn = np.asarray(early.xyz_rpy).copy()
    Xn[5] = np.nan  # a row without a pose stays without one
    assert np.isnan(converged_dk(robot, sim.measurements, Xn)[0][5]).all()


def test_the_default_q_is_an_upper_confidence_bound():
    """The default q is the 95% upper confidence bound of the profile likelihood: above the
    maximum-likelihood value by the small factor that a few thousand samples leave."""
    t = np.arange(3000) * 0.01
    for seed in range(3):
        X, cov = _poses(np.random.default_rng(100 + seed), t, 1e-2, 1e-4)
        ml = estimate_wnoa_psd(t, X, cov, segments="single", confidence=None)
        ub = estimate_wnoa_psd(t, X, cov, segments="single")
        looser = estimate_wnoa_psd(t, X, cov, segments="single", confidence=0.999)
        for a, b, c in ((ml.q_rot, ub.q_rot, looser.q_rot), (ml.q_trans, ub.q_trans, looser.q_trans)):
            assert 1.0 < b / a < 1.5 and c > b
    with pytest.raises(ValueError, match="confidence"):
        estimate_wnoa_psd(t, X, cov, confidence=1.0)


def test_a_constant_velocity_segment_gets_the_stiffest_prior_the_data_support():
    """Constant velocity (true q = 0): the maximum likelihood sits at the lower bound of the
    search; the upper confidence bound is above it."""
    t = np.arange(3000) * 0.1
    X, cov = _poses(np.random.default_rng(3), t, 1e-12, 1e-14)
    ml = estimate_wnoa_psd(t, X, cov, segments="single", confidence=None)
    ub = estimate_wnoa_psd(t, X, cov, segments="single")
    assert ml.segments[0].at_bound
    assert ub.q_trans > ml.q_trans and ub.q_rot > ml.q_rot


def test_long_gaps_get_at_least_the_kinematic_q_and_short_ones_keep_theirs():
    from cablepose.smoothing.psd import loosen_long_gaps, peak_speeds

    t = np.arange(400) * 0.1
    X = np.zeros((400, 6))
    X[:, 0] = 0.01 * t  # 1 cm/s along x
    X[:, 5] = 0.02 * t  # 0.02 rad/s of yaw
    det = np.ones(400, dtype=bool)
    det[100:103] = False  # 0.4 s: short
    det[200:300] = False  # 10 s: long
    w_max, v_max = peak_speeds(t, X, np.flatnonzero(det))
    assert v_max == pytest.approx(0.01, rel=1e-6) and w_max == pytest.approx(0.02, rel=1e-6)
    q = np.full((399, 6), 1e-9)
    Q, gaps = loosen_long_gaps(t, q, det, (w_max, v_max))
    assert gaps == [(200, 299, pytest.approx(10.1))]
    assert np.all(Q[199:300, 3:] == pytest.approx((2 * 0.01) ** 2 / 10.1)) and np.all(Q[199:300, :3] > 1e-9)
    assert np.array_equal(Q[:199], q[:199]) and np.array_equal(Q[300:], q[300:])  # short gap untouched
    assert np.array_equal(loosen_long_gaps(t, np.full((399, 6), 1.0), det, (w_max, v_max))[0], np.ones((399, 6)))


def test_compiled_evidence_pass_equals_the_numpy_pass():
    from cablepose.smoothing import psd

    if psd._neg2_kernel is None:
        pytest.skip("numba is a base dependency; without it only the numpy pass exists")
    t = np.cumsum(np.random.default_rng(4).uniform(0.008, 0.012, 3000))
    X, cov = _poses(np.random.default_rng(2), t, 1e-2, 1e-4)
    X[400:420] = np.nan
    y, r = psd.world_coordinates(X, cov)
    win = psd._Windows(t, y, r, 256, None, None)
    q = np.exp(np.linspace(np.log(1e-12), np.log(1e3), 7))[:, None, None] * np.ones((1, win.C, win.W))
    a, b = win.neg2(q, kernel="numpy"), win.neg2(q, kernel="numba")
    assert np.array_equal(np.isfinite(a), np.isfinite(b))
    fin = np.isfinite(a)
    assert np.allclose(a[fin], b[fin], rtol=1e-12, atol=1e-9)


def test_one_long_time_step_is_a_long_gap():
    from cablepose.smoothing.psd import loosen_long_gaps

    t = np.r_[np.arange(100) * 0.1, 60.0 + np.arange(100) * 0.1]  # 50 s between rows 99 and 100
    Q, gaps = loosen_long_gaps(t, np.full((199, 6), 1e-9), np.ones(200, dtype=bool), (0.02, 0.01))
    assert gaps == [(100, 99, pytest.approx(50.1))]
    assert Q[99, 3] == pytest.approx(4e-4 / 50.1) and np.all(Q[:99] == 1e-9) and np.all(Q[100:] == 1e-9)


def test_a_long_log_is_decimated_not_cut_so_a_burst_of_motion_is_not_missed():
    """Above max_samples rows the evidence uses every k-th row, so every part of the log counts.
    Evenly spread windows of consecutive rows (still the fallback when the rows may not be
    thinned: here max_gap_s = one time step) skip a 30 s burst of fast motion between them, and
    the straight-line q is then chosen across it."""
    rng = np.random.default_rng(7)
    t = np.arange(12000) * 0.05  # 600 s at 20 Hz
    burst = (np.arange(t.size - 1) >= 5700) & (np.arange(t.size - 1) < 6300)  # 285-315 s
    X, cov = _poses(rng, t, np.where(burst, 1e-2, 1e-6), np.where(burst, 1e-3, 1e-8))
    kw = dict(max_samples=4096, chain_samples=256, confidence=None, robust=None)
    seen = estimate_wnoa_psd(t, X, cov, **kw)
    assert seen.q_at(300.0)[3] > 100 * seen.q_at(100.0)[3]
    assert seen.samples_used <= 4096
    cut = estimate_wnoa_psd(t, X, cov, max_gap_s=0.055, **kw)  # no thinning possible: windows are skipped
    assert cut.q_at(300.0)[3] < 10 * cut.q_at(100.0)[3]


def test_a_jump_is_left_out_of_q_and_not_smoothed_across():
    """The platform jumps 25 cm between two rows (a knock): the evidence explained the step as
    motion, q_trans 1e5x too large on the whole log and on the segment holding it (fault matrix
    jump_25cm: the smoother 1.33x worse than on the log cut at the jump). The jump is found
    (the step test at the log's own q), the chains restart there, each side gets the q it gets
    on its own, and the motion factor across the jump gets the loosest q."""
    rng = np.random.default_rng(31)
    t = np.arange(8000) * 0.05  # 20 Hz, the fault matrix's rate
    X, cov = _poses(rng, t, 1e-6, 1e-8)
    jumped = X.copy()
    jumped[4000:, 2] += 0.25
    old = estimate_wnoa_psd(t, jumped, cov, jump_chi2=None)
    assert old.q_trans > 1e4 * 1e-8 and old.jumps_s == ()  # the failure
    est = estimate_wnoa_psd(t, jumped, cov)
    assert est.jumps_s == ((t[3999], t[4000]),)
    assert "1 jump(s)" in est.describe()
    halves = [estimate_wnoa_psd(t[s], X[s], cov[s]) for s in (slice(0, 4000), slice(4000, None))]
    q = est.q_intervals(t)
    for h in halves:  # each side's q as the side alone gets it
        rows = (t[:-1] >= h.segments[0].t_start_s) & (t[1:] <= h.segments[-1].t_end_s)
        np.testing.assert_allclose(q[rows], h.q_intervals(t[(t >= h.segments[0].t_start_s)
                                                            & (t <= h.segments[-1].t_end_s)]), rtol=1e-12)
    np.testing.assert_array_equal(q[3999], np.full(6, est.bounds[1]))
    # the whole-log value (the chains restarted at the jump, not cut) is no longer the jump's
    assert est.q_trans < 1e-2 * old.q_trans


def test_healthy_motion_has_no_jump():
    """No jump on smooth motion of any speed (the WNOA paths of the other tests, quasi-static to
    fast), nor on DK rows with heavy-tailed errors: q is the same with the step test off."""
    t = np.arange(6000) * 0.01
    for q_rot, q_trans, spikes in [(1e-6, 1e-8, False), (1e-2, 1e-4, True), (1.0, 0.1, True), (1.0, 0.1, False)]:
        rng = np.random.default_rng(23)
        X, cov = _poses(rng, t, q_rot, q_trans)
        if spikes:
            bad = rng.random(t.size) < 0.03
            X[bad, :3] += rng.normal(size=(int(bad.sum()), 3)) * 20e-3
        est = estimate_wnoa_psd(t, X, cov)
        assert est.jumps_s == ()
        np.testing.assert_array_equal(est.q_intervals(t), estimate_wnoa_psd(t, X, cov, jump_chi2=None).q_intervals(t))


def test_rows_that_lost_a_usual_channel_weigh_less_in_q(robot):
    """converged_dk(incomplete_scale=): a row without a reading of a channel most rows read (a
    dead or stuck stretch, a NaN run) gets its covariance scaled; a sparse channel (read on fewer
    than USUAL_CHANNEL_SHARE of the rows) does not count."""
    from cablepose.sim.errors import load_errors
    from cablepose.sim.simulate import simulate
    from cablepose.sim.trajectories import Trajectory, paper_trajectory
    from cablepose.smoothing.psd import INCOMPLETE_COV_SCALE, converged_dk

    full = paper_trajectory(rate_hz=20.24)
    sim = simulate(robot, Trajectory(full.t[:120], full.controlled[:120], full.description),
                   load_errors(robot, "table3_gaussian"), seed=3)
    Z = sim.measurements.copy()
    Z[10:20, 0] = np.nan  # l1 dead on 10 rows
    Z[::2, -1] = np.nan  # yaw read on every other row only: sparse
    X0, C0 = converged_dk(robot, Z, sim.truth)
    X, C = converged_dk(robot, Z, sim.truth, incomplete_scale=INCOMPLETE_COV_SCALE)
    np.testing.assert_array_equal(X, X0)
    np.testing.assert_allclose(C[10:20], INCOMPLETE_COV_SCALE * C0[10:20], rtol=1e-12)
    rest = np.r_[0:10, 20:120]
    np.testing.assert_array_equal(C[rest], C0[rest])
