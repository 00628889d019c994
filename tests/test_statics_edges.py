"""The statics rows' motion fits at the edges of what a log shows (issue 19's fault matrix with
``statics="auto"``): gaps in a channel's readings, rows inside a logger gap, isolated spikes
(models.statics.channel_accelerations, statics_motion_sigmas, reading_spikes)."""

import numpy as np

from cablepose.models.statics import (
    MOTION_OUTLIER_K,
    channel_accelerations,
    motion_segments,
    reading_spikes,
    statics_motion_sigmas,
    statics_rows_worth,
)


def _log(robot, N=1201, dt=0.05, seed=5):
    """A slow, noisy path at 20 Hz (the fault matrix's rate): lengths and swivels on ramps and a
    slow turn, readings with the robot's declared noise, the attitude nearly constant."""
    rng = np.random.default_rng(seed)
    t = dt * np.arange(N)
    n = robot.n_cables
    Z = np.empty((N, robot.n_channels))
    for i in range(n):
        Z[:, i] = 1.5 + 0.002 * (i + 1) * t + 0.03 * np.sin(0.05 * t + i)
        Z[:, n + i] = 0.2 + 0.01 * np.cos(0.04 * t + i)
    Z[:, 2 * n:] = np.array([0.01, -0.02, 0.3])
    return t, Z + robot.channel_std * rng.standard_normal(Z.shape)


def test_rows_inside_a_logger_gap_have_no_statics_rows(robot):
    """Every reading NaN for 20 s (the fault matrix's gap): nothing shows the motion there, so
    those rows get no statics rows (infinite std). They took the std of the gap's edges: the
    smoother's statics rows then set the tilt inside a 50 s gap, 3.74 -> 5.40 cm mean error."""
    t, Z = _log(robot)
    Z[400:800] = np.nan
    S = statics_motion_sigmas(robot, t, Z)
    assert np.isinf(S[403:797]).all()
    assert np.isfinite(S[:400]).all() and np.isfinite(S[800:]).all()
    assert not statics_rows_worth(robot, S[403:797]).any()


def test_no_fit_reaches_across_a_gap_in_a_channel(robot):
    """A length accelerating at 0.5 m/s^2 until a 5 s NaN run, then at rest: each side's fitted
    second derivative is its own stretch's; a fit reaching across the run (readings 5 s apart,
    the path's turn in between unseen) mixed the two. Away from the run's edges the values are
    those of the log cut there; next to them, those of the nearest whole window (below). Rows
    inside the run take the larger of its edges' values."""
    t = 0.05 * np.arange(601)
    Z = np.tile(np.r_[np.full(robot.n_cables, 1.5), np.full(robot.n_cables, 0.2), 0.01, -0.02, 0.3], (t.size, 1))
    Z[:300, 1] = 1.2 + 0.25 * t[:300] ** 2
    Z[300:400, 1] = np.nan
    acc = channel_accelerations(robot, t, Z)
    before = channel_accelerations(robot, t[:300], Z[:300])
    after = channel_accelerations(robot, t[400:], Z[400:])
    edge = int(round(1.0 / 0.05))  # the widest fit's half-width in rows
    np.testing.assert_allclose(acc[:300 - edge, 1], before[:-edge, 1], rtol=1e-12)
    np.testing.assert_allclose(acc[400 + edge:, 1], after[edge:, 1], rtol=1e-12)
    np.testing.assert_allclose(acc[300 - edge:300, 1], 0.5, rtol=1e-6)
    np.testing.assert_allclose(acc[:300, 1], 0.5, rtol=1e-6)
    assert (acc[400:, 1] < 0.05).all()
    # inside the run the channel shows nothing: no less motion than at its edges
    np.testing.assert_allclose(acc[303:397, 1], max(acc[299, 1], acc[400, 1]), rtol=1e-12)
    assert np.isfinite(statics_motion_sigmas(robot, t, Z)).all()  # the other channels still show the motion


def test_an_isolated_spike_is_left_out_of_the_motion_fits(robot):
    """A 10 cm spike on one length reading (the fault gate drops it later) is a missing reading
    for the motion fits: every row's statics std is that of the log without that reading. Read as
    a reading it was a 400 m/s^2 acceleration, and the rows within 1.5 s lost their statics rows
    (per-sample DK's rows around the spike were then up to 1.9 mm worse)."""
    t, Z = _log(robot)
    spiked, missing = Z.copy(), Z.copy()
    spiked[600, 0] += 0.10
    missing[600, 0] = np.nan
    S = statics_motion_sigmas(robot, t, spiked)
    np.testing.assert_allclose(S, statics_motion_sigmas(robot, t, missing), rtol=1e-12)
    # a 30 deg swivel spike and a 1 m spike likewise
    for j, dz in ((robot.n_cables + 1, np.deg2rad(30.0)), (0, 1.0)):
        spiked, missing = Z.copy(), Z.copy()
        spiked[300, j] += dz
        missing[300, j] = np.nan
        np.testing.assert_allclose(statics_motion_sigmas(robot, t, spiked), statics_motion_sigmas(robot, t, missing),
                                   rtol=1e-12)


def test_healthy_readings_steps_and_turns_are_no_spikes(robot):
    """Noise at the declared std, a 2 cm step (a slip), a fast smooth swing at 20 Hz (its start a
    fast ramp at the stretch's first readings): no reading is taken for a spike; a spike 2
    readings from the stretch's end is, one at its last reading is not judged."""
    t, Z = _log(robot, N=4001)
    std = robot.channel_std
    for j in range(robot.n_channels):
        assert not reading_spikes(Z[:, j], motion_segments(t, 1.0), MOTION_OUTLIER_K * std[j]).any()
    step = np.where(t < 30.0, 1.5, 1.52) + std[2] * np.random.default_rng(1).standard_normal(t.size)
    assert not reading_spikes(step, motion_segments(t, 1.0), MOTION_OUTLIER_K * std[2]).any()
    swing = np.deg2rad(35.0) * np.sin(2 * np.pi * 1.0 * t[:200])  # 1 Hz, +-35 deg at 20 Hz
    assert not reading_spikes(swing, motion_segments(t[:200], 1.0), MOTION_OUTLIER_K * std[4]).any()
    z = Z[:50, 0].copy()
    z[47] += 0.1
    z[49] += 0.1
    assert np.flatnonzero(reading_spikes(z, motion_segments(t[:50], 1.0), MOTION_OUTLIER_K * std[0])).tolist() == [47]


def test_motion_segments_split_at_long_spacings_only(robot):
    t = np.r_[0.0, 0.01, 0.02, 0.5, 0.51, 0.52, 0.53]
    assert motion_segments(t, 0.1).tolist() == [0, 3, 7]
    assert motion_segments(t, 1.0).tolist() == [0, 7]


def test_a_bursty_attitude_stream_is_one_stretch(robot):
    """AHRS readings in bursts of 3 every 30 ms on a 1 kHz log (SPEC section 10): its spacing
    median is 1 ms, but 28 ms is shorter than the shortest fit half-width, so no gap."""
    t = 0.001 * np.arange(3000)
    Z = np.tile(np.r_[np.full(robot.n_cables, 1.5), np.full(robot.n_cables, 0.2), 0.01, -0.02, 0.3], (t.size, 1))
    att = slice(2 * robot.n_cables, None)
    Z[(np.arange(t.size) % 30) >= 3, att] = np.nan
    acc = channel_accelerations(robot, t, Z)
    assert np.isfinite(acc[:, att]).all()


def test_the_motion_priors_loosening_leaves_the_channel_gate_its_rounds(robot):
    """A 25 cm jump (the motion prior is loosened over it, up to max_gate_rounds times) and a 10 cm
    length spike far from it: the channel gate still runs and drops the spike (with one gate round
    here: the loosening takes its own). When the loosening used the gate's rounds the spike stayed (fault matrix jump_25cm: a sigma3 spike's row refused
    ``inconsistent`` with the statics rows on)."""
    from cablepose.sim import faults as F
    from cablepose.sim.errors import load_errors
    from cablepose.sim.trajectories import Trajectory, paper_trajectory
    from cablepose.smoothing.motion import MotionPrior
    from cablepose.smoothing.smoother import smooth_trajectory

    J_q = [1e-3] * 6  # a loose q, given: the motion gate loosens the jump's intervals
    full = paper_trajectory(rate_hz=20.24)
    n = 1200
    tr = Trajectory(full.t[:n], full.controlled[:n], full.description)
    J = F.jump(robot, tr, load_errors(robot, "table3_gaussian"), 1, n // 2, offset_m=(0.0, 0.0, 0.25))
    Z = J.measurements.copy()
    Z[200, 1] += 0.10
    # q given (not estimated: the estimate finds the jump and sets its interval loose itself)
    prior = MotionPrior(psd=tuple(J_q))
    s = smooth_trajectory(robot, J.t, Z, marginals=False, max_gate_rounds=1, prior=prior)  # one round: the loosening's
    assert s.stop_reason.count("motion prior loosened") == 1
    assert "dropped:l2" in s.flags[200]
    assert s.status[200].ok
    # q estimated: the jump is left out of it and not smoothed across, no loosening is needed
    e = smooth_trajectory(robot, J.t, Z, marginals=False, max_gate_rounds=1)
    assert "1 jump(s)" in e.psd.describe() and e.psd.jumps_s[0][1] == J.t[n // 2]
    assert e.stop_reason.count("motion prior loosened") == 0
    assert "dropped:l2" in e.flags[200]
    assert e.status[200].ok


def test_no_fit_reaches_across_a_jump(robot):
    """The platform jumps (a 25 cm step of every length at row 300): with the jump's time as a
    cut (the smoother passes the WNOA estimate's jumps), each side's second derivatives are its
    own stretch's, as if the log were cut there; without it the fits around the step read it as
    tens of m/s^2 and the statics rows within a second of it were dropped (fault matrix
    jump_25cm smooth: 4.4 mm after the jump against 0.7 mm on the log cut in two)."""
    t, Z = _log(robot)
    n = robot.n_cables
    Z[300:, :n] += 0.25
    cut = [t[300]]
    acc = channel_accelerations(robot, t, Z, cuts_s=cut)
    for sl in (slice(0, 300), slice(300, None)):
        np.testing.assert_allclose(acc[sl], channel_accelerations(robot, t[sl], Z[sl]), rtol=1e-12)
    assert channel_accelerations(robot, t, Z)[290:310, :n].max() > 10.0  # the failure: the step read as motion
    S, S0 = statics_motion_sigmas(robot, t, Z, cuts_s=cut), statics_motion_sigmas(robot, t, Z)
    near = slice(280, 320)
    assert statics_rows_worth(robot, S[near]).all() and not statics_rows_worth(robot, S0[290:310]).any()
    assert (S[near] <= 2.0 * S[np.r_[0:280, 320:t.size]].max(axis=0)).all()  # as on the rest of the log
    np.testing.assert_array_equal(motion_segments(t, 1.0, cut), [0, 300, t.size])
    np.testing.assert_array_equal(motion_segments(t, 1.0, [t[0], t[-1] + 1]), [0, t.size])


def test_rows_next_to_a_short_nan_run_keep_their_std(robot):
    """A channel's 2.5 s NaN run (the fault matrix's nan_runs): the rows next to it keep the
    statics std they have on the log without the run, where the fits' windows moved off the run
    keep their length (a window cut at the run has fewer readings and a larger std: 177 rows the
    run did not touch got another std, dk's untouched ratio 1.000 -> 1.001). The log's own ends
    keep their one-sided windows."""
    t, Z = _log(robot)
    clean = statics_motion_sigmas(robot, t, Z)
    Zr = Z.copy()
    Zr[500:550, 2] = np.nan
    S = statics_motion_sigmas(robot, t, Zr)
    A, A0 = channel_accelerations(robot, t, Zr), channel_accelerations(robot, t, Z)
    near = np.r_[470:500, 550:580]
    np.testing.assert_allclose(S[near], clean[near], rtol=1e-12)
    # the run's channel next to the run: the nearest whole window's fit (its std the clean one's)
    np.testing.assert_allclose(A[480:500, 2], A[479, 2], rtol=1e-12)
    assert np.isclose(A[near, 2], A0[near, 2], rtol=1e-12).mean() > 0.9  # mostly the floor, the clean one
    # a cut (a jump) is a log's end: one-sided windows there, as on the log cut in two
    cut = channel_accelerations(robot, t, Z, cuts_s=[t[500]])
    np.testing.assert_allclose(cut[:500], channel_accelerations(robot, t[:500], Z[:500]), rtol=1e-12)
