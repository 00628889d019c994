"""Per-channel fault detection: range, frozen, slip detectors and the per-sample gate."""

import numpy as np
import pytest

from cablepose.sim import faults as inject
from cablepose.sim.errors import load_errors, shipped_errors
from cablepose.sim.simulate import simulate
from cablepose.sim.trajectories import paper_trajectory
from cablepose.solvers.batch import solve_batch
from cablepose.solvers.dk import solve_trajectory
from cablepose.solvers.faults import (
    FaultSettings,
    detect_channel_faults,
    frozen_mask,
    gate_order,
    length_ranges,
    range_mask,
    slip_mask,
)
from cablepose.solvers.termination import set_b


@pytest.fixture(scope="module")
def log(robot):
    """1,500 samples (15 s at 100 Hz) of the paper path, Table 3 Gaussian errors."""
    traj = paper_trajectory(rate_hz=100.0)
    sl = slice(0, 1500)
    from dataclasses import replace

    traj = replace(traj, t=traj.t[sl], controlled=traj.controlled[sl])
    sim = simulate(robot, traj, load_errors(robot, shipped_errors("table3_gaussian")), seed=4)
    return sim.t, sim.measurements, sim.truth


def _detect(robot, t, Z, **kw):
    """The detectors on batch DK poses of the rows without range faults (as batch DK runs them)."""
    Zr = np.where(range_mask(robot, Z), np.nan, Z)
    X = solve_batch(robot, Zr, set_b(robot, 3.0), covariance=False, faults=None, loss="none").xyz_rpy
    return detect_channel_faults(robot, t, Z, xyz_rpy=X, **kw)


def _pos_err(X, G):
    return np.linalg.norm(X[:, :3] - G[:, :3], axis=1)


def test_clean_log_has_no_faults(robot, log):
    t, Z, _ = log
    rep = _detect(robot, t, Z)
    assert not rep.mask.any() and all(f == "" for f in rep.flags)


def test_length_ranges_cover_the_workspace_and_reject_zero(robot, log):
    t, Z, _ = log
    lim = length_ranges(robot)
    assert (Z[:, :4] > lim[:, 0]).all() and (Z[:, :4] < lim[:, 1]).all()
    bad = Z[:3].copy()
    bad[0, 1] = 0.0
    bad[1, 2] = 50.0
    bad[2, 3] = np.inf  # non-finite is a status of its own, not a range fault
    m = range_mask(robot, bad)
    assert m[0, 1] and m[1, 2] and not m[2].any() and m.sum() == 2


def test_dead_and_stuck_encoders_are_flagged_and_dropped(robot, log):
    t, Z, G = log
    dead = inject.dead(robot, t, Z, "l1", 300, 400)
    # l3 moves 16 mm (16 std) over the 3 s it is stuck: frozen; a swivel that would move 2 std
    # in that time is not distinguishable from noise (the gate handles its readings)
    stuck = inject.stuck(robot, t, dead.measurements, "l3", 900, 300)
    rep = _detect(robot, t, stuck.measurements)
    l1, s3 = robot.channel_names.index("l1"), robot.channel_names.index("l3")
    assert rep.range[dead.rows, l1].all() and rep.mask[dead.rows, l1].mean() >= 0.95
    assert rep.frozen[stuck.rows, s3].mean() >= 0.95
    assert rep.mask.sum() <= rep.mask[dead.rows, l1].sum() + rep.mask[stuck.rows, s3].sum() + 5
    assert "range:l1" in rep.flags[350] and "frozen:l3" in rep.flags[1000]
    term = set_b(robot, 3.0)
    for traj in (solve_batch(robot, stuck.measurements, term, t=t),
                 solve_trajectory(robot, stuck.measurements[250:1250], term, G[250], t=t[250:1250])):
        off = 0 if traj.xyz_rpy.shape[0] == len(t) else 250
        ok = traj.ok
        rows = np.arange(traj.xyz_rpy.shape[0]) + off
        assert ok.mean() > 0.99
        assert _pos_err(traj.xyz_rpy[ok], G[rows[ok]]).max() < 0.02
        assert "l1" in traj.message[350 - off] and "range:l1" in traj.flags[350 - off]
        assert "frozen:l3" in traj.flags[1000 - off]


def test_platform_at_rest_is_not_frozen(robot, log):
    t, Z, G = log
    Zr = np.tile(Z[0], (50, 1))  # every reading constant: the poses agree, nothing moved
    X = np.tile(G[0], (50, 1))
    assert not frozen_mask(robot, t[:50], Zr, X).any()


def test_a_stuck_channel_is_frozen_at_any_rate(robot):
    """The same stuck swivel on the same motion, logged at 20, 100 and 1000 Hz: its run is
    frozen at every rate (the rule counts motion, not rows); the other channels are not."""
    from dataclasses import replace

    for rate in (20.0, 100.0, 1000.0):
        n = int(20 * rate)
        tr = paper_trajectory(rate_hz=rate)
        tr = replace(tr, t=tr.t[:n], controlled=tr.controlled[:n])
        sim = simulate(robot, tr, load_errors(robot, shipped_errors("table3_gaussian")), seed=3)
        f = inject.stuck(robot, sim.t, sim.measurements, "l2", n // 4, n // 2)
        rep = _detect(robot, sim.t, f.measurements)
        c = robot.channel_names.index("l2")
        assert rep.frozen[f.rows, c].mean() >= 0.95, rate
        assert not np.delete(rep.frozen, c, axis=1).any(), rate


def test_locked_winches_and_18_bit_swivels_are_healthy(robot):
    """A free swing with locked winches (lengths constant but for cable stretch, 10 um steps)
    and 18-bit swivels that hold one count at every turning point, at 1 kHz with a 100 Hz AHRS:
    no reading is frozen (the old row-count rule flagged several % of these rows)."""
    from cablepose.sim.dynamics import simulate_swing
    from cablepose.sim.errors import errors_from_dict
    from cablepose.sim.streams import Stream, StreamConfig

    errors = errors_from_dict(robot, {"errors": [
        {"kind": "gaussian", "channels": "attitude"},
        {"kind": "quantization", "channels": "swivels", "step_deg": 360.0 / 2**18},
        {"kind": "quantization", "channels": "lengths", "step_m": 1e-5}]})
    sim = simulate_swing(robot, 8.0, 1000.0, errors, seed=5, streams=StreamConfig(attitude=Stream(rate_hz=100.0)))
    Z = sim.measurements
    held = (np.diff(Z[:, 4:8], axis=0) == 0).mean()
    assert held > 0.05  # the swivels do hold counts
    rep = _detect(robot, sim.t, Z)
    assert not rep.frozen.any()
    # a stuck swivel in the same swing, at 5.5-7.5 s where sigma1 swings by 12-18 of its std: frozen
    f = inject.stuck(robot, sim.t, Z, "sigma1", 5500, 2000)
    rep = _detect(robot, sim.t, f.measurements)
    assert rep.frozen[f.rows, 4].mean() >= 0.95 and not np.delete(rep.frozen, 4, axis=1).any()


@pytest.mark.parametrize("rate", [10.0, 100.0, 1000.0])
def test_slip_mask_at_every_length_around_two_windows(robot, rate):
    """slip_mask on logs of 2w - 1, 2w and 2w + 1 rows (w the window in rows): no crash, no slip."""
    from cablepose.solvers.faults import _window_rows

    t = np.arange(3000) / rate
    w = _window_rows(t, FaultSettings().slip_window_s, FaultSettings().slip_min_window)
    sim_t = np.arange(2 * w + 1) / rate
    X = np.tile([0.0, 0.0, 0.5, 0.0, 0.0, 0.0], (2 * w + 1, 1))
    from cablepose.models.measurements import predict
    from cablepose.models.rotations import rotation_from_rpy

    Z = predict(robot, rotation_from_rpy(X[:, 3:]), X[:, :3]).h
    for n in (2 * w - 1, 2 * w, 2 * w + 1):
        m = slip_mask(robot, sim_t[:n], Z[:n], X[:n])
        assert m.shape == (n, robot.n_channels) and not m.any()


def test_slip_is_flagged_within_one_second(robot, log):
    t, Z, G = log
    f = inject.slip(robot, t, Z, "l3", 700, 0.02)
    rep = _detect(robot, t, f.measurements)
    l3 = robot.channel_names.index("l3")
    first = np.flatnonzero(rep.slip[:, l3])
    assert first.size and 700 <= first[0] <= 700 + 100  # within 1 s at 100 Hz
    assert rep.slip[first[0]:, l3].all() and not rep.slip[:700].any()
    assert not np.delete(rep.slip, l3, axis=1).any()
    tr = solve_batch(robot, f.measurements, set_b(robot, 3.0), t=t)
    ok = tr.ok
    late = np.zeros(len(t), dtype=bool)
    late[700 : first[0]] = True  # the rows before the detection still carry the offset
    assert _pos_err(tr.xyz_rpy[ok & ~late], G[ok & ~late]).max() < 0.02
    assert _pos_err(tr.xyz_rpy[ok], G[ok]).max() < 0.05
    assert "slip:l3" in tr.flags[900]


@pytest.mark.parametrize("cable", ["l1", "l2", "l3", "l4"])
def test_slip_of_each_cable_is_attributed_to_it(robot, log, cable):
    t, Z, G = log
    f = inject.slip(robot, t, Z, cable, 700, 0.02)
    sol = solve_batch(robot, f.measurements, set_b(robot, 3.0), faults=None, covariance=False)
    m = slip_mask(robot, t, f.measurements, sol.xyz_rpy)
    c = robot.channel_names.index(cable)
    first = np.flatnonzero(m[:, c])
    assert first.size and 700 <= first[0] <= 700 + 100  # flagged within 1 s (100 Hz)
    assert m[first[0]:, c].all() and m.sum() == m[first[0]:, c].sum()
    # the same readings with the platform itself displaced (truth and readings agree): no slip
    clean = solve_batch(robot, Z, set_b(robot, 3.0), faults=None, covariance=False)
    assert not slip_mask(robot, t, Z, clean.xyz_rpy).any()


def test_gate_order_picks_the_worst_channel_only_with_redundancy(robot):
    std = robot.channel_std
    r = np.tile(0.5 * std, (3, 1))
    r[0, 2] = 10 * std[2]
    r[1, 2] = 10 * std[2]
    r[1, 6] = 20 * std[6]
    r[2, :5] = np.nan  # 6 residuals left: no redundancy
    r[2, 7] = 10 * std[7]
    np.testing.assert_array_equal(gate_order(r, std, 4.0), [2, 6, -1])
    np.testing.assert_array_equal(gate_order(r, std, None), [-1, -1, -1])


def test_gate_decide_keeps_the_lowest_cost_only_when_it_is_distinguishable():
    from cablepose.solvers.faults import INCONSISTENT, gate_decide

    C = np.array([[0, 4, 8]] * 5)
    inf = np.inf
    costs = np.array([
        [30.0, 5.0, 40.0],  # l5 (index 4) clearly best: chosen although the linear ranking put l1 first
        [5.0, 9.0, 40.0],  # best two within the margin (9): two explanations alike likely
        [inf, 3.0, inf],  # only one removal solves: it is the explanation
        [inf, inf, inf],  # no removal solves
        [1.0, 30.0, 40.0],  # clear, but 7 readings: every removal fits alike
    ])
    n = np.array([11, 11, 11, 11, 7])
    choice, pick, best = gate_decide(C, costs, n, margin=9.0)
    np.testing.assert_array_equal(choice, [4, INCONSISTENT, 4, INCONSISTENT, INCONSISTENT])
    np.testing.assert_array_equal(pick, [1, -1, 1, -1, -1])
    np.testing.assert_array_equal(best, [4, 0, 4, 0, -1])  # the suspect named on refused rows
    # a row whose excess is within its noise (cost 20 with 5 dof, p = 1e-3) is kept whole (-1); one
    # far beyond it (cost 400) is refused; a clear choice is made whatever the cost
    choice, _, _ = gate_decide(C[:3], costs[:3], n[:3], margin=9.0, full_cost=np.array([20.0, 20.0, 400.0]))
    np.testing.assert_array_equal(choice, [4, -1, 4])
    choice, _, _ = gate_decide(C[1:2], costs[1:2], n[1:2], margin=9.0, full_cost=np.array([400.0]))
    np.testing.assert_array_equal(choice, [INCONSISTENT])


def test_gate_candidates_rank_the_high_leverage_reading_that_pulled_the_pose():
    """NIST RoboCrane, li (9 channels): a 10 cm error on l1 pulls the pose so that roll and pitch
    carry the largest residuals; the leave-one-out drop ranks l1 first."""
    from cablepose.models.robot import default_robot_path, load_robot
    from cablepose.solvers.faults import gate_candidates

    robot = load_robot(default_robot_path().parent / "nist_robocrane_6cable.toml")
    X = np.array([[0.05, -0.03, 1.5, 0.02, -0.01, 0.3]])
    from cablepose.models.measurements import predict
    from cablepose.models.rotations import rotation_from_rpy

    z = predict(robot, rotation_from_rpy(X[:, 3:]), X[:, :3]).h.copy()
    z[:, robot.channel_slices()["s"]] = np.nan
    z[0, 0] += 0.10
    sol = solve_batch(robot, z, set_b(robot, 3.0), X, faults=None, plausibility=None)
    e = np.abs(sol.residuals[0] / robot.channel_std)
    assert np.nanargmax(e) != 0  # the largest residual is not l1's
    assert gate_candidates(robot, z, sol.xyz_rpy)[0, 0] == 0


def test_own_normalized_residuals_judge_a_reading_against_its_row_alone(robot, log):
    from cablepose.solvers.faults import own_normalized_residuals

    t, Z, G = log
    z = Z[:50].copy()
    z[10, 1] += 0.05  # 5 cm on l2: 19 std
    w = own_normalized_residuals(robot, z, G[:50])
    assert w[10, 1] > 8 and np.nanmedian(w[np.arange(50) != 10]) < 1.5
    assert np.isnan(w[~np.isfinite(z)]).all()  # a missing reading is not judged
    z6 = z.copy()
    z6[:, 6:] = np.nan  # 6 readings: the row cannot judge any of them
    assert np.isnan(own_normalized_residuals(robot, z6, G[:50])).all()


def test_own_residuals_q_is_the_share_of_a_fault_its_row_keeps(robot, log):
    """A fault of f std on reading c of an otherwise exact row moves w_c by f sqrt(q_c) (q = 1 - h):
    with sl (no AHRS) a swivel's q is small, so its row sees a large fault as a small w."""
    from cablepose.models.measurements import predict
    from cablepose.models.rotations import rotation_from_rpy
    from cablepose.solvers.faults import own_residuals

    t, Z, G = log
    X = G[:20]
    z = predict(robot, rotation_from_rpy(X[:, 3:]), X[:, :3]).h.copy()
    z[:, 8:] = np.nan  # sl
    w0, q = own_residuals(robot, z, X)
    assert np.nanmax(w0) < 1e-6 and np.isnan(q[:, 8:]).all()
    assert ((q[:, :8] > 0) & (q[:, :8] < 1)).all() and np.allclose(q[:, :8].sum(axis=1), 2.0)  # trace(I - H) = 8 - 6
    for c in range(8):
        f = 10.0  # std
        zf = z.copy()
        zf[:, c] += f * robot.channel_std[c]
        w, _ = own_residuals(robot, zf, X)
        np.testing.assert_allclose(w[:, c], f * np.sqrt(q[:, c]), rtol=0.05)


def test_spikes_are_dropped_by_the_gate(robot, log):
    t, Z, G = log
    f1 = inject.spikes(robot, t, Z, "l1", fraction=0.01, magnitude_m=0.10, seed=1)
    f2 = inject.spikes(robot, t, f1.measurements, "sigma2", fraction=0.01, magnitude_deg=30.0, seed=2)
    term = set_b(robot, 3.0)
    tr = solve_batch(robot, f2.measurements, term, t=t)
    for f, name in ((f1, "l1"), (f2, "sigma2")):
        hit = np.array([f"dropped:{name}" in fl for fl in tr.flags])
        assert hit[f.rows].mean() >= 0.95
        assert all(name in m for m in tr.message[f.rows & hit])
    ok = tr.ok
    assert _pos_err(tr.xyz_rpy[ok], G[ok]).max() < 0.02
    off = solve_batch(robot, f2.measurements, term, t=t, faults=None)
    assert _pos_err(off.xyz_rpy[f1.rows], G[f1.rows]).mean() > 3 * _pos_err(tr.xyz_rpy[f1.rows], G[f1.rows]).mean()
    # per-sample DK gives the same verdicts on a stretch with spikes
    rows = slice(0, 400)
    dk = solve_trajectory(robot, f2.measurements[rows], term, G[0], t=t[rows])
    same = solve_batch(robot, f2.measurements[rows], term, t=t[rows])  # the gate's scale is the log's own
    np.testing.assert_array_equal(dk.flags, same.flags)
    assert _pos_err(dk.xyz_rpy[dk.ok], G[rows][dk.ok]).max() < 0.02  # set B: both stop inside 3 sigma


def test_gate_scale_follows_heavy_tails_within_bounds(robot):
    from cablepose.solvers.faults import gate_scale

    rng = np.random.default_rng(0)
    q = np.full((5000, 3), 0.5)
    rw = rng.standard_normal((5000, 3)) * np.sqrt(0.5)
    rw[:, 1] *= 1.45  # a channel scattered 1.45 x its std
    rw[:, 2] *= 10.0  # a channel far off (a wrong sign): capped
    s = gate_scale((rw, q))
    assert 0.95 <= s[0] <= 1.1 and 1.35 < s[1] <= 1.5 and s[2] == 1.5
    assert (gate_scale((rw[:50], q[:50])) == 1.0).all()  # too few rows for a tail quantile


def test_fault_settings_off_keeps_readings(robot, log):
    t, Z, _ = log
    f = inject.dead(robot, t, Z, "l2", 100, 50)
    tr = solve_batch(robot, f.measurements[:300], set_b(robot, 3.0), faults=None)
    assert all("range" not in fl for fl in tr.flags)
    assert FaultSettings().gate == 4.0


@pytest.fixture(scope="module")
def faulty_realistic(robot):
    """1,500 samples at 100 Hz with ``realistic`` errors (quantized, biased sensors) and a stuck
    l1, a dead l2, NaN runs, spikes on sigma2 and a slip of l3 injected."""
    traj = paper_trajectory(rate_hz=100.0)
    from dataclasses import replace

    traj = replace(traj, t=traj.t[:1500], controlled=traj.controlled[:1500])
    sim = simulate(robot, traj, load_errors(robot, shipped_errors("realistic")), seed=2)
    t, Z = sim.t, sim.measurements
    Z = inject.stuck(robot, t, Z, "l1", 200, 150).measurements
    Z = inject.dead(robot, t, Z, "l2", 500, 100).measurements
    Z = inject.nan_runs(robot, t, Z, robot.channel_names, runs=6, length=30, seed=3).measurements
    Z = inject.spikes(robot, t, Z, "sigma2", fraction=0.02, magnitude_deg=30.0, seed=4).measurements
    Z = inject.slip(robot, t, Z, "l3", 1000, offset_m=0.02).measurements
    return t, Z


def test_compiled_residual_projection_equals_numpy_on_faulty_rows(robot, faulty_realistic):
    pytest.importorskip("numba")
    from cablepose.solvers.faults import _residual_projection

    t, Z = faulty_realistic
    X = solve_batch(robot, Z, set_b(robot, 3.0), covariance=False, faults=None).xyz_rpy
    Z = Z.copy()
    Z[10, :6] = np.nan  # 5 readings: singular normal matrix (the reference's cond test rejects it)
    Z[11, [0, 1, 2, 3, 4, 5]] = np.nan  # 5 again, other channels
    X[12] = np.nan  # no pose
    rw0, q0 = _residual_projection(robot, Z, X, kernel="numpy")
    rw1, q1 = _residual_projection(robot, Z, X, kernel="numba")
    np.testing.assert_array_equal(np.isnan(rw1), np.isnan(rw0))
    np.testing.assert_array_equal(np.isnan(q1), np.isnan(q0))
    assert np.isnan(rw0[10:13]).all() and np.isfinite(rw0[20]).sum() > 6
    np.testing.assert_allclose(rw1, rw0, rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(q1, q0, rtol=1e-9, atol=1e-10)


def test_flag_strings_equal_a_row_by_row_join(robot, faulty_realistic):
    from cablepose.solvers.faults import flag_strings

    t, Z = faulty_realistic
    rep = _detect(robot, t, Z)
    slip = rep.slip.copy()
    slip[1000:, 2] = True  # a slip of l3 to the end, overlapping a range and a frozen row
    slip[[510, 250], 3] = True
    frozen = rep.frozen.copy()
    frozen[200:350, 0] = True  # the stuck l1 (it moves 4 std while stuck: too little to be called frozen)
    masks = {"range": rep.range, "frozen": frozen, "slip": slip}
    names = robot.channel_names
    expected = ["" if not any(mk[i].any() for mk in masks.values()) else
                ";".join(f"{k}:{names[j]}" for k, mk in masks.items() for j in np.flatnonzero(mk[i]))
                for i in range(len(Z))]
    got = flag_strings(names, masks)
    assert list(got) == expected
    assert {"frozen:l1", "range:l2", "slip:l3", "range:l2;slip:l4", "frozen:l1;slip:l4"} <= set(got)


def test_compiled_slip_scan_equals_numpy_and_gives_the_same_slip_mask(robot, faulty_realistic, log):
    """The compiled window statistics of the slip detector (leverage.slip_scan_rows) equal the
    numpy reference (the same operations: best channel, |T| and T bit for bit; the energy to
    rounding, its sum runs in another order), and the detector's mask is the same with both."""
    pytest.importorskip("numba")
    from cablepose.solvers.faults import FaultSettings, _residual_projection, _slip_scan, range_mask, slip_mask

    t, Z = faulty_realistic
    Zc = np.where(range_mask(robot, Z), np.nan, Z)
    X = solve_batch(robot, Zc, set_b(robot, 3.0), covariance=False, faults=None).xyz_rpy
    rw, q = _residual_projection(robot, Zc, X)
    rw[::37] = np.nan  # spike rows left out, as slip_mask does
    fin = np.isfinite(rw)
    w = 50
    steady = np.ones(rw.shape[0] - 2 * w + 1, dtype=bool)
    steady[300:420] = False  # channels in use changed across the windows
    s = FaultSettings()
    a = _slip_scan(rw, q, fin, w, steady, s, kernel="numpy")
    b = _slip_scan(rw, q, fin, w, steady, s, kernel="numba")
    for x, y in zip(a[:3], b[:3]):
        np.testing.assert_array_equal(x, y)
    np.testing.assert_allclose(b[3], a[3], rtol=1e-12, atol=0)
    assert (a[1] > s.slip_sigma).sum() > 10 and (a[3][300:420] == 0).all()  # the slip is in the scan
    m0 = slip_mask(robot, t, Zc, X, kernel="numpy")
    m1 = slip_mask(robot, t, Zc, X, kernel="numba")
    np.testing.assert_array_equal(m1, m0)
    # a log where the detector finds a slip (Gaussian errors, 2 cm on l3 from row 700): same mask
    t, Z, _ = log
    Z = inject.slip(robot, t, Z, "l3", 700, 0.02).measurements
    X = solve_batch(robot, Z, set_b(robot, 3.0), covariance=False, faults=None).xyz_rpy
    m0 = slip_mask(robot, t, Z, X, kernel="numpy")
    assert m0[800:, 2].all() and m0.sum() == m0[:, 2].sum()
    np.testing.assert_array_equal(slip_mask(robot, t, Z, X, kernel="numba"), m0)
