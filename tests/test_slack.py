"""Slack detection from the measured tensions (issue 21, cablepose.solvers.slack): the exact
filter inversion, its std, snaps a 4 Hz load cell smears, taut cables, sustained slack."""

import dataclasses

import numpy as np
import pytest

from cablepose.models.tension_balance import tension_stream
from cablepose.sim.tensions import tension_readings
from cablepose.solvers.dk import apply_slack
from cablepose.solvers.slack import SUSPECT_FACTOR, detect_slack, slack_tension_estimate


class _Errors:  # an error configuration with one model: tension_readings draws noise
    models = (object(),)


def _cell(robot, fc, std=0.5, delay=0.005, offsets=(0.4, -0.3, 0.2, -0.5)):
    return dataclasses.replace(robot, tension_std_n=np.full(4, std), tension_filter_hz=fc, tension_delay_s=delay,
                               tension_offsets_n=np.asarray(offsets, dtype=float))


def _snaps(rate, snap_s=(0.01, 0.02, 0.03), level=20.0, slope=1000.0, duration=6.0):
    """Cable 1 at ``level`` N with snaps to 0 of the given lengths (one every 1.5 s), reached and
    left at ``slope`` N/s (an elastic cable's tension is continuous: about 1,200 N/s on the
    simulator's swing), the others taut."""
    t = np.arange(int(duration * rate)) / rate
    T = np.tile([level, 40.0, 45.0, 50.0], (t.size, 1))
    for k, d in enumerate(snap_s):
        a = 1.0 + 1.5 * k
        gap = np.maximum(a - t, t - (a + d - 1.0 / rate))  # <= 0 inside the snap's rows
        T[:, 0] = np.minimum(T[:, 0], np.clip(slope * gap, 0.0, level))
    return t, T


@pytest.mark.parametrize("rate", [100.0, 1000.0])
def test_exact_inversion_recovers_a_noiseless_filtered_signal(robot, rate):
    """Without noise or delay the per-sample inverse of the first-order filter gives back the held
    input exactly (resolution of one sample): a snap to 0 reads 0."""
    r = _cell(robot, 4.0, std=0.0, delay=0.0, offsets=(0, 0, 0, 0))
    t, T = _snaps(rate)
    raw = tension_readings(dataclasses.replace(r, tension_std_n=np.full(4, 1e-300)), t, T, _Errors(), 0)
    est, _ = slack_tension_estimate(r, t, raw, resolution_s=1.0 / rate)
    np.testing.assert_allclose(est[1:], T[1:], atol=1e-6)


def test_std_matches_monte_carlo(robot):
    """The declared std of the estimate (telescoping differences) against the spread over noise draws."""
    r = _cell(robot, 4.0, delay=0.0)
    t = np.arange(2000) / 1000.0
    T = np.full((t.size, 4), 30.0)
    draws = np.array([slack_tension_estimate(r, t, tension_readings(r, t, T, _Errors(), s))[0][200:1800, 0]
                      for s in range(40)])
    _, std = slack_tension_estimate(r, t, tension_readings(r, t, T, _Errors(), 0))
    assert draws.std(axis=0).mean() == pytest.approx(std[0, 0], rel=0.1)


@pytest.mark.parametrize("rate", [100.0, 1000.0])
@pytest.mark.parametrize("fc", [0.0, 4.0])
def test_snaps_are_flagged_and_taut_cables_are_not(robot, rate, fc):
    """10-30 ms snaps from 20 N: every snap row flagged with an unfiltered and a 4 Hz load cell at
    100 Hz and 1 kHz (the old compensation misses most with 4 Hz), the taut cables (40-50 N) never;
    flagged rows are within 30 ms of a snap; a snap is too short to drop the readings."""
    r = _cell(robot, fc)
    t, T = _snaps(rate)
    truth = T[:, 0] <= 0
    hits = []
    for seed in range(3):
        raw = tension_readings(r, t, T, _Errors(), seed)
        det = detect_slack(r, t, raw)
        assert not det.suspected[:, 1:].any() and not det.drop.any()
        hits.append(det.suspected[truth, 0].mean())
        near = np.array([np.abs(t[truth] - q).min() <= 0.03 + 1e-9 for q in t[det.suspected[:, 0]]])
        assert near.all()
        if fc > 0:
            old = tension_stream(r, t, raw)[0][:, 0] < r.slack_tension_n
            assert old[truth].mean() < 0.6
    assert min(hits) >= 0.95


def test_sustained_slack_drops_the_readings(robot):
    """A cable slack for 0.5 s read by a 4 Hz load cell at 100 Hz: its readings dropped inside the
    stretch (flags slack:l1;slack:sigma1), only flagged at its edges, never outside."""
    r = _cell(robot, 4.0)
    t = np.arange(300) / 100.0
    T = np.tile([30.0, 40.0, 45.0, 50.0], (t.size, 1))
    T[100:150, 0] = 0.0
    raw = tension_readings(r, t, T, _Errors(), 3)
    det = detect_slack(r, t, raw)
    assert det.drop[110:140, 0].all() and not det.drop[:95, 0].any() and not det.drop[155:, 0].any()
    Z = np.ones((t.size, robot.n_channels))
    Z2, flags = apply_slack(r, Z, raw, t)
    assert np.isnan(Z2[120, [0, 4]]).all() and np.isfinite(Z2[120, [1, 5]]).all() and np.isfinite(Z).all()
    assert {"slack:cable1", "slack:l1", "slack:sigma1"} <= set(flags[120].split(";"))
    assert 50 not in flags and 250 not in flags


def test_threshold_and_missing_readings(robot):
    """The suspect level is SUSPECT_FACTOR x slack_tension_n; NaN readings are never slack; one
    row (the serve path) drops at once when confident."""
    r = _cell(robot, 0.0, delay=0.0, offsets=(0, 0, 0, 0))
    thr = r.slack_tension_n
    T = np.array([[SUSPECT_FACTOR * thr - 0.1, SUSPECT_FACTOR * thr + 0.1, np.nan, 0.0]])
    det = detect_slack(r, None, T, sustained_s=0.0)
    assert det.suspected[0].tolist() == [True, False, False, True]
    assert det.drop[0].tolist() == [False, False, False, True]


def test_tension_offsets_from_quasi_static_rows(robot):
    """Load-cell offsets pinned by the wrench balance at known (noisy) poses of the eq. 18 path,
    with the estimator's mass 2% and centre of mass 5 mm off: offsets within 3 std and 0.5 N,
    accepted by the held-out fold; no offsets: refused."""
    from cablepose.calibration.tension_offsets import estimate_tension_offsets
    from cablepose.sim.statics import solve_statics
    from cablepose.sim.trajectories import paper_trajectory

    r = dataclasses.replace(robot, tension_std_n=np.full(4, 0.5))
    tr = paper_trajectory(rate_hz=1.0)
    idx = np.linspace(0, len(tr.t) - 1, 300).astype(int)
    st = solve_statics(r, tr.controlled[idx], path_spacing_m=0.005)
    keep = st.converged & (st.tensions_n > 10).all(axis=1)
    X, tau, t = st.xyz_rpy[keep], st.tensions_n[keep], np.asarray(tr.t, dtype=float)[idx][keep]
    pert = dataclasses.replace(r, mass_kg=1.02 * r.mass_kg, center_of_mass_m=r.center_of_mass_m + [0.003, 0.004, 0.0])
    rng = np.random.default_rng(5)
    Xn = X + rng.normal(size=X.shape) * np.r_[0.003, 0.003, 0.003, np.deg2rad([0.3, 0.3, 0.3])]
    true = np.array([3.0, -2.0, 1.5, -2.5])
    raw = tau + true + rng.normal(size=tau.shape) * 0.5
    res = estimate_tension_offsets(pert, t, raw, Xn, block_s=200.0)
    assert res.accepted, res.note
    assert (np.abs(res.offsets_n - true) < np.minimum(0.5, 3 * res.std_n)).all()
    assert res.mass_correction_kg == pytest.approx(-0.02 * r.mass_kg, rel=0.3)
    none = estimate_tension_offsets(pert, t, tau + rng.normal(size=tau.shape) * 0.5, Xn, block_s=200.0)
    assert not none.accepted and "refused" in none.note
    # poses tilted about 1 deg per row, like per-sample DK's on a realistic log (mean 1.07 deg with sli)
    tilted = Xn + np.c_[np.zeros((len(X), 3)), rng.normal(size=(len(X), 3)) * np.deg2rad(1.0)]
    bad = estimate_tension_offsets(pert, t, raw, tilted, block_s=200.0)
    assert not bad.accepted and "not consistent" in bad.note
