"""Whole-trajectory and sliding-window smoothers."""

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
    # noise-free yaw is exactly constant on this path while roll and pitch move: where the fault
    # detectors call it frozen and drop it, the attitude is a little less well determined
    yaw_dropped = any("frozen:yaw" in f for f in s.flags)
    assert pos < 1e-5 and ang < (1e-4 if yaw_dropped else 1e-5)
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


# --- whole-trajectory smoother: honest statuses and uncertainty, outliers, prior, twist ------
def _path(robot, rate_hz, n, errors="table3_gaussian", seed=2):
    full = paper_trajectory(rate_hz=rate_hz)
    tr = Trajectory(full.t[:n], full.controlled[:n], full.description)
    return simulate(robot, tr, load_errors(robot, errors), seed=seed)


def _within_3_std(res, rows, truth):
    from cablepose.solvers.uncertainty import pose_std_from_covariance

    std = pose_std_from_covariance(res.xyz_rpy[rows], res.covariance[rows])
    e = np.abs(res.xyz_rpy[rows] - truth[rows])
    e[:, 3:] = np.abs((e[:, 3:] + np.pi) % (2 * np.pi) - np.pi)
    return (e <= 3 * std).all(axis=1).mean()


def test_a_long_gap_is_bridged_with_an_honest_std(robot):
    sim = _path(robot, 10.0, 1200)
    Z = sim.measurements.copy()
    Z[300:800] = np.nan  # 50 s without any measurement
    s = smooth_trajectory(robot, sim.t, Z, marginals=True)
    gap = np.arange(300, 800)
    assert all(s.status[i] is Status.BRIDGED for i in gap)
    assert _within_3_std(s, gap, sim.truth) >= 0.95
    assert s.psd is not None and np.all(s.prior.q > 0)  # q chosen from the data and recorded


def _corner_gap_start(truth, t, duration_s):
    """Start row of a gap centred on the first corner of the path with room for it."""
    d = np.diff(truth[:, :3], axis=0)
    u = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    turn = np.flatnonzero((u[1:] * u[:-1]).sum(axis=1) < 0.7) + 1
    c = next(c for c in turn if t[c] - duration_s / 2 > t[0] + 0.1 * (t[-1] - t[0]) and t[c] + duration_s / 2 < t[-1])
    return int(np.searchsorted(t, t[c] - duration_s / 2))


def test_a_gap_over_a_corner_is_bridged_honestly_and_its_edges_keep_their_readings(robot):
    """The q learned on the straight segments must not be carried stiffly across a 50 s gap that
    holds a corner: the bridged rows stay within 3 std, and the smoothed rows next to the gap
    are not bent away from their own readings (before: roll off by 0.3-0.9 deg at 0.05 deg std)."""
    sim = _path(robot, 10.0, 2400)
    g0 = _corner_gap_start(sim.truth, sim.t, 50.0)
    gap = np.flatnonzero((sim.t >= sim.t[g0]) & (sim.t < sim.t[g0] + 50.0))
    Z = sim.measurements.copy()
    Z[gap] = np.nan
    s = smooth_trajectory(robot, sim.t, Z, marginals=True)
    assert all(s.status[i] is Status.BRIDGED for i in gap)
    assert _within_3_std(s, gap, sim.truth) >= 0.95
    edges = np.r_[np.arange(gap[0] - 10, gap[0]), np.arange(gap[-1] + 1, gap[-1] + 11)]
    assert all(s.status[i] is Status.SMOOTHED for i in edges)
    assert _within_3_std(s, edges, sim.truth) >= 0.95
    assert "raised to the kinematic level" in s.stop_reason


@pytest.mark.parametrize("sensors", ["si", "l"])
def test_samples_that_cannot_determine_their_pose_are_prior_only(robot, sensors):
    sim = _path(robot, 20.0, 300)
    s = smooth_trajectory(robot, sim.t, sim.measurements, sensors=sensors, marginals=True)
    assert all(st is Status.PRIOR_ONLY for st in s.status) and not s.ok.any()
    assert all("prior_only" in f for f in s.flags)
    why = "residuals, need at least 6" if sensors == "l" else "condition number"
    assert why in s.message[10] and "motion prior" in s.message[10]
    # the reported std covers the real error, or the rows say the solve did not converge
    if _within_3_std(s, np.arange(300), sim.truth) < 0.95:
        assert all("not_converged" in f for f in s.flags)


def test_spikes_are_dropped_and_do_not_move_their_neighbours(robot):
    sim = _path(robot, 100.0, 1500, seed=5)
    rng = np.random.default_rng(0)
    rows = rng.choice(1500, 15, replace=False)
    Z = sim.measurements.copy()
    Z[rows, 0] += 0.10  # 10 cm on l1
    Z[rows[::2], 5] += np.deg2rad(30)  # 30 deg on sigma2
    clean = smooth_trajectory(robot, sim.t, sim.measurements)
    s = smooth_trajectory(robot, sim.t, Z)
    assert all("dropped:l1" in s.flags[i] and "l1" in s.message[i] for i in rows)
    assert all("dropped:sigma2" in s.flags[i] for i in rows[::2])
    others = np.setdiff1d(np.arange(1500), rows)
    assert sum("dropped" in s.flags[i] for i in others) <= 2
    e_clean = pose_errors(clean.xyz_rpy, sim.truth)[0]
    e = pose_errors(s.xyz_rpy, sim.truth)[0]
    assert e[others].mean() <= 1.10 * e_clean[others].mean()
    assert s.status[rows[0]] is Status.SMOOTHED  # 10 channels left: still its own solution


def test_noise_free_swing_is_smoothed_back_to_the_truth(robot):
    from cablepose.sim.dynamics import simulate_regime

    sim = simulate_regime(robot, "swing", 2.0, 100.0, errors=None, seed=1)
    loose = MotionPrior(psd_rot=1e8, psd_trans=1e8)  # the prior must not fight the real motion
    s = smooth_trajectory(robot, sim.t, sim.measurements, prior=loose, rel_tol=1e-14, step_tol=1e-12)
    pos, ang = pose_errors(s.xyz_rpy, sim.truth)
    assert pos.max() < 1e-6 and ang.max() < 1e-6


def test_twist_is_the_body_velocity(robot, clean):
    s = smooth_trajectory(robot, clean.t, clean.measurements, prior=WNOA_LOOSE)
    from cablepose.models.rotations import rotation_from_rpy

    X = clean.truth
    R = rotation_from_rpy(X[:, 3:])
    v_world = np.gradient(X[:, :3], clean.t, axis=0)
    v_body = np.einsum("nji,nj->ni", R, v_world)  # R^T v
    inner = slice(5, -5)
    np.testing.assert_allclose(s.twist[inner, 3:], v_body[inner], atol=2e-4)  # 1 cm/s path
    assert np.abs(s.twist[inner, :3]).max() < 0.05


def test_given_psd_is_used_and_recorded(robot, clean):
    s = smooth_trajectory(robot, clean.t[:100], clean.measurements[:100],
                          prior=MotionPrior(psd_rot=0.2, psd_trans=0.03))
    assert s.psd is None
    np.testing.assert_array_equal(s.prior.q, [0.2] * 3 + [0.03] * 3)
    with pytest.raises(ValueError, match="no rows"):
        smooth_trajectory(robot, clean.t[:0], clean.measurements[:0])


def test_a_jump_breaks_the_motion_prior_instead_of_smearing_over_its_neighbours(robot):
    """A 25 cm platform jump: the q estimate finds it and gives the WNOA factor across it the
    loosest q (flag motion_break; with a given q the factor is beyond the motion prior's own
    chi-square gate and loosened before any channel is judged); the rows around the jump keep
    their readings and their accuracy (before: 1.56 cm off on ok rows, 15 rows to recover
    before the jump)."""
    from cablepose.sim import faults as F

    full = paper_trajectory(rate_hz=20.24)
    n = 1200
    tr = Trajectory(full.t[:n], full.controlled[:n], full.description)
    err = load_errors(robot, "table3_gaussian")
    J = F.jump(robot, tr, err, 1, n // 2, offset_m=(0.0, 0.0, 0.25))
    from cablepose.smoothing.motion import MotionPrior

    for prior in (None, MotionPrior(psd=(1e-3,) * 6)):
        s = smooth_trajectory(robot, J.t, J.measurements, marginals=True,
                              **({} if prior is None else {"prior": prior}))
        if prior is None:
            assert s.psd.jumps_s == ((J.t[n // 2 - 1], J.t[n // 2]),)
        else:
            assert "motion prior loosened" in s.stop_reason
        assert "motion_break" in s.flags[n // 2] and "motion_break" in s.flags[n // 2 - 1]
        e = np.linalg.norm(s.xyz_rpy[:, :3] - J.truth[:, :3], axis=1)
        ok = np.array([x.ok for x in s.status])
        near = np.arange(n // 2 - 20, n // 2 + 20)
        assert ok[near].mean() >= 0.9
        assert np.nanmax(np.where(ok[near], e[near], np.nan)) < 0.01
        assert sum("dropped" in f for f in s.flags[near]) <= 2


def test_smoother_gate_keeps_a_sparse_ahrs_against_time_correlated_swivel_errors(robot):
    """1 kHz encoders, a 10 Hz AHRS, and sigma1 and sigma3 held 1 deg off for 1.5 s (stiction at low
    tension: an error that does not average out over the 100 rows between two AHRS readings). The
    AHRS roll and pitch readings are right: the gate must not drop them (it dropped 15 of the
    segment's AHRS rows when it judged them against the smoothed pose alone)."""
    from dataclasses import replace

    from cablepose.sim.errors import load_errors, shipped_errors
    from cablepose.sim.simulate import simulate
    from cablepose.sim.trajectories import paper_trajectory

    n = 3000
    traj = paper_trajectory(rate_hz=1000.0)
    traj = replace(traj, t=traj.t[:n], controlled=traj.controlled[:n])
    sim = simulate(robot, traj, load_errors(robot, shipped_errors("table3_gaussian")), seed=2)
    Z = sim.measurements.copy()
    Z[np.arange(n) % 100 != 0, 8:] = np.nan
    Z[750:2250, [4, 6]] += np.deg2rad(1.0)
    res = smooth_trajectory(robot, sim.t, Z)
    assert not any(tok in f.split(";") for f in res.flags for tok in ("dropped:roll", "dropped:pitch"))
    roll_err = np.rad2deg(np.abs(res.xyz_rpy[750:2250, 3] - sim.truth[750:2250, 3]))
    assert roll_err.mean() < 3.0  # 4.9 deg when the AHRS roll was dropped


def test_smoother_gate_drops_a_spike_its_sl_row_is_too_little_redundant_to_see(robot):
    """sl (8 readings, 2 redundant): spikes of 2.5 deg on sigma3 and 2 deg on sigma1 are 9 std off
    the smoothed pose and their neighbours, but their rows keep only 1 - h = 0.10-0.16 of a fault,
    so against its own row each is about 3 std, inside the gate. The row cannot judge them; the
    jump against the same channel's neighbours does, and both are dropped (they were kept)."""
    from cablepose.solvers.faults import own_normalized_residuals

    sim = _path(robot, 100.0, 600, seed=3)
    Z = sim.measurements.copy()
    Z[:, 8:] = np.nan  # no AHRS
    spikes = {(300, 6): 2.5, (400, 4): 2.0}  # (row, channel): deg
    for (k, c), deg in spikes.items():
        Z[k, c] += np.deg2rad(deg)
    w = own_normalized_residuals(robot, Z, sim.truth)
    for k, c in spikes:
        assert w[k, c] < 4.0  # the row alone does not see the spike beyond the 4.9 std gate
    res = smooth_trajectory(robot, sim.t, Z)
    names = robot.channel_names
    for k, c in spikes:
        assert f"dropped:{names[c]}" in res.flags[k].split(";")
    dropped = [i for i, f in enumerate(res.flags) if "dropped:" in f]
    assert dropped == sorted(k for k, _ in spikes)  # and nothing else
    clean = smooth_trajectory(robot, sim.t, np.where(np.isfinite(Z), sim.measurements, np.nan))
    assert not any("dropped:" in f for f in clean.flags)


def test_smoother_gate_and_consistency_check_agree_on_a_spike_the_stiction_widening_hides(robot):
    """sigma3 with heavy tails (15% of its readings 4 std off: stiction at low tension) widens its
    gate to about 1.4 x 4.9 std (faults.gate_scale). A 6.6 std spike on it is then inside the
    widened gate, in the smoother and in its own row (6.8 std), but beyond the unwidened gate that
    the final consistency check whitens by: it was kept and its row then refused
    (``inconsistent``). The gate and the check now agree: the spike is dropped and its row is a
    solution."""
    from cablepose.solvers.faults import detect_channel_faults, own_normalized_residuals

    n, k, c = 800, 400, 6
    sim = _path(robot, 100.0, n, seed=2)
    Z = sim.measurements.copy()
    std = robot.channel_std[c]
    rng = np.random.default_rng(0)
    heavy = rng.random(n) < 0.15
    Z[heavy, c] += rng.normal(0.0, 4.0 * std, int(heavy.sum()))
    Z[k, c] += 6.6 * std
    gate = 4.89  # sqrt(chi2.isf(1e-6, 1)): the smoother's gate unwidened
    scale = detect_channel_faults(robot, sim.t, Z, xyz_rpy=sim.truth).gate_scale[c]
    w = own_normalized_residuals(robot, Z, sim.truth)[k, c]
    assert gate < w < gate * scale  # the premise: only the widening keeps the spike in its row
    res = smooth_trajectory(robot, sim.t, Z)
    flags = res.flags[k].split(";")
    assert f"dropped:{robot.channel_names[c]}" in flags and "inconsistent" not in flags
    assert res.status[k] is Status.SMOOTHED
    # no row anywhere is refused while keeping a reading that spikes beyond the unwidened gate
    refused = [i for i, f in enumerate(res.flags) if "inconsistent" in f.split(";")]
    u = res.residuals / robot.channel_std[None, :]
    for i in refused:
        kept = np.isfinite(u[i]) & (np.abs(u[i]) > gate)
        assert not (kept[c] and f"dropped:{robot.channel_names[c]}" not in res.flags[i])
