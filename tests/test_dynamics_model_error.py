"""Model errors that are one bias over many rows, in the smoother with the dynamics factor (issue
21): a cable whose least-squares tension stays below zero for longer than
DYNAMICS_PENALTY_STRETCH_S counts, over that stretch, as that long a stretch's information; the
statics rows of a log faster than 100 Hz share the Newton-Euler rows' correlation time."""

import numpy as np

from cablepose.smoothing.physics import (DYNAMICS_CORRELATION_S, DYNAMICS_PENALTY_STRETCH_S, penalty_stretch_scale,
                                         statics_correlation_scale)


def test_stretch_scale_widens_only_long_runs():
    dt = np.full(300, 0.01)
    tau = np.full((300, 2), 50.0)
    tau[10:20, 0] = -1.0  # 0.1 s: short, kept
    tau[100:250, 0] = -0.5  # 1.5 s: long
    tau[140, 0] = np.nan  # a NaN ends a run: 100-140 (0.4 s, kept) and 141-250 (1.09 s)
    tau[:, 1] = -2.0  # the whole log, 3 s
    s = penalty_stretch_scale(tau, dt, stretch_s=0.5)
    assert (s[:141, 0] == 1.0).all()
    np.testing.assert_allclose(s[141:250, 0], np.sqrt(1.09 / 0.5))
    assert (s[250:, 0] == 1.0).all()
    np.testing.assert_allclose(s[:, 1], np.sqrt(3.0 / 0.5))
    # a floor above zero: the run is the tension below the floor
    s2 = penalty_stretch_scale(np.full((300, 1), 5.0), dt, tension_floor_n=10.0, stretch_s=0.5)
    np.testing.assert_allclose(s2, np.sqrt(3.0 / 0.5))
    assert (penalty_stretch_scale(tau, dt, stretch_s=np.inf) == 1.0).all()
    assert DYNAMICS_PENALTY_STRETCH_S > 0.15  # longer than the swing's runs (at most 0.15 s, measured)


def test_statics_correlation_scale():
    assert DYNAMICS_CORRELATION_S == 0.01
    np.testing.assert_allclose(statics_correlation_scale(np.arange(50) * 0.01), 1.0)  # 100 Hz: unchanged
    np.testing.assert_allclose(statics_correlation_scale(np.arange(50) * 0.02), 1.0)  # slower: never below 1
    np.testing.assert_allclose(statics_correlation_scale(np.arange(50) * 0.001), np.sqrt(10.0))
    t = np.concatenate([np.arange(10) * 0.001, 0.009 + 0.01 * np.arange(1, 6)])  # 1 kHz, then 100 Hz
    s = statics_correlation_scale(t)
    np.testing.assert_allclose(s[:9], np.sqrt(10.0))
    np.testing.assert_allclose(s[9], np.sqrt(0.01 / 0.0055))  # the mean of its two intervals
    np.testing.assert_allclose(s[10:], 1.0)
    assert statics_correlation_scale(np.array([0.0])).tolist() == [1.0]


def _quasi_static(robot, errors, seconds=10.0, rate_hz=100.0, slack=True):
    from cablepose.sim.errors import load_errors, shipped_errors
    from cablepose.sim.simulate import simulate
    from cablepose.sim.trajectories import paper_trajectory

    return simulate(robot, paper_trajectory(rate_hz=rate_hz, duration_s=seconds),
                    load_errors(robot, shipped_errors(errors)), seed=2, slack=slack)


def test_a_cable_below_zero_for_seconds_does_not_pull_the_attitude(robot, monkeypatch):
    """Quasi-static path, Table 3 Gaussian errors, li, with the commanded equilibrium as the truth
    (``slack=False``): cable 4 pushes up to 2.5 N on most rows, a force the estimators' model lacks
    (the simulator's default lets that cable hang slack). Its penalty counted per interval pulled the yaw off (rotation
    1.11x the smoother's without the dynamics on 20 s); counted as one stretch the dynamics is no
    worse than without it (rotation 0.81x; 1.11x with the rule off)."""
    import cablepose.smoothing.physics as ph
    from cablepose.evaluation import ape
    from cablepose.smoothing.smoother import smooth_trajectory

    sim = _quasi_static(robot, "table3_gaussian", 20.0, slack=False)
    plain = ape(smooth_trajectory(robot, sim.t, sim.measurements, sensors="li").xyz_rpy, sim.truth)
    dyn = ape(smooth_trajectory(robot, sim.t, sim.measurements, sensors="li", dynamics=True).xyz_rpy, sim.truth)
    monkeypatch.setattr(ph, "DYNAMICS_PENALTY_STRETCH_S", np.inf)
    white = ape(smooth_trajectory(robot, sim.t, sim.measurements, sensors="li", dynamics=True).xyz_rpy, sim.truth)
    assert dyn[1].mean() <= 1.03 * plain[1].mean() and dyn[0].mean() <= 1.03 * plain[0].mean()
    assert white[1].mean() > 1.03 * plain[1].mean()


def test_statics_rows_at_1khz_do_not_outweigh_the_rest(robot, monkeypatch):
    """Quasi-static path at 1 kHz (``realistic`` errors), sl (no AHRS): with the statics rows
    counted per sample in the dynamics smoother, the dynamics was worse than the smoother without
    it (1.04-1.06x on 20 s; on these 8 s 4.7 cm / 15 deg against 0.8 mm); sharing the Newton-Euler
    rows' correlation time it is better (0.64 mm) than the smoother without physics (statics
    rows off). Against the default smoother, whose statics rows widen the swivels held by
    stiction (fixed file centre of mass), the dynamics smoother (estimated offset) is worse on this
    log with the right file (0.36 mm): docs/physics.md."""
    import cablepose.smoothing.smoother as sm
    from cablepose.evaluation import ape

    sim = _quasi_static(robot, "realistic", SECONDS_1K, rate_hz=1000.0)

    def err(**kw):
        # the default statics rows of sl (statics "auto": with each row's motion in its noise)
        e = ape(sm.smooth_trajectory(robot, sim.t, sim.measurements, sensors="sl", statics=True, statics_motion=True,
                                     **kw).xyz_rpy, sim.truth)
        return e[0].mean(), e[1].mean()

    nophys = ape(sm.smooth_trajectory(robot, sim.t, sim.measurements, sensors="sl", statics=False).xyz_rpy,
                 sim.truth)
    plain = nophys[0].mean(), nophys[1].mean()
    shared = err(dynamics=True)
    monkeypatch.setattr(sm, "statics_correlation_scale", lambda t: np.ones(len(t)))
    per_sample = err(dynamics=True)
    assert shared[0] <= 1.03 * plain[0] and shared[1] <= 1.03 * plain[1]
    assert per_sample[0] > shared[0] * 1.03


SECONDS_1K = 8.0
