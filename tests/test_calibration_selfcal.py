"""Issue 18: the validated, staged self-calibration, sparse streams and calibration-file checks."""

from __future__ import annotations

import numpy as np
import pytest

from cablepose.calibration import Calibration, apply_calibration, calibrate, miscalibrated_measurements
from cablepose.calibration.files import CalibrationFileError, read_calibration, write_calibration
from cablepose.calibration.model import shift_delayed_streams
from cablepose.calibration.params import default_prior, group_slices
from cablepose.calibration.selfcal import (
    MIN_GAIN_T,
    default_self_calibration,
    delay_search,
    heldout_folds,
    self_calibrate,
)
from cablepose.models.measurements import predict
from cablepose.models.rotations import rotation_from_rpy, wrap_angle

from conftest import drifting_swing, noisy_readings

N_CAB = 4


def fast_swing(N: int, rate_hz: float = 100.0, seed: int = 0):
    """A two-axis swing of 20 deg at 1.3-1.7 Hz (up to 200 deg/s) drifting through the workspace."""
    return drifting_swing(N, rate_hz, seed, 20, 1.3, 1.7)


def noisy(robot, Z, seed):
    return noisy_readings(robot, Z, seed)


def calib(**groups) -> np.ndarray:
    c = np.zeros(3 * N_CAB + 5)
    sl = group_slices(N_CAB)
    for g, v in groups.items():
        c[sl[g]] = v
    return c


def as_cal(c):
    return Calibration(N_CAB, c, np.ones_like(c), np.ones(c.size, bool), np.zeros_like(c), np.ones_like(c))


# ------------------------------------------------------------------------------ sparse streams


def sparse_attitude(t, Z, pattern: str):
    """Z with the AHRS columns kept only on the rows a sparse stream reports."""
    k = np.arange(t.size)
    if pattern == "100":
        rows = k % 10 == 0
    elif pattern == "10":
        rows = k % 100 == 0
    else:  # bursty: 3 readings (consecutive rows) every 30 ms
        rows = (k % 30) < 3
    out = Z.copy()
    out[~rows, 2 * N_CAB:] = np.nan
    return out, rows


@pytest.mark.parametrize("pattern", ["100", "10", "bursty"])
def test_delayed_sparse_stream_keeps_all_its_readings(robot, pattern):
    """A 1 kHz log with the AHRS at 100 Hz, 10 Hz or in bursts: re-timing by a 10 ms latency keeps
    every reading (none spread to NaN rows, none lost but those whose time leaves the log) and
    puts each on the row of its reading time, with its value to interpolation accuracy."""
    t, X = fast_swing(3000, rate_hz=1000.0)
    c = calib(imu_delay=0.010)
    Z, rows = sparse_attitude(t, miscalibrated_measurements(robot, t, X, c), pattern)
    before = np.isfinite(Z[:, 2 * N_CAB:]).all(axis=1)
    fixed = apply_calibration(robot, t, Z, as_cal(c))
    after = np.isfinite(fixed[:, 2 * N_CAB:]).all(axis=1)
    # a reading logged on row i (true time t_i - 10 ms) sits on row i - 10 afterwards
    lost = before & (np.arange(t.size) < 10)  # true time before the log's first row
    assert after.sum() == before.sum() - lost.sum()
    np.testing.assert_array_equal(np.flatnonzero(after), np.flatnonzero(before & ~lost) - 10)
    assert np.isnan(fixed[~after, 2 * N_CAB:]).all()  # rows without a reading stay without one
    nominal = predict(robot, rotation_from_rpy(X[:, 3:]), X[:, :3], jacobians=False).h
    err = wrap_angle(fixed[after, 2 * N_CAB:] - nominal[after, 2 * N_CAB:])
    assert np.abs(err).max() < np.deg2rad(0.01)
    # the lengths and swivels (every row) are untouched
    np.testing.assert_allclose(fixed[:, :2 * N_CAB], Z[:, :2 * N_CAB])


def test_retiming_a_fractional_delay_interpolates_on_the_streams_own_readings(robot):
    """9.3 ms at 1 kHz with the AHRS at 100 Hz: each reading moves 9 rows and its value is
    interpolated between its own neighbours (10 ms apart), never through the NaN rows."""
    t, X = fast_swing(2000, rate_hz=1000.0)
    c = calib(imu_delay=0.0093)
    Z, _ = sparse_attitude(t, miscalibrated_measurements(robot, t, X, c), "100")
    Zs, _ = shift_delayed_streams(robot, t, Z, c)
    ok = np.isfinite(Zs[:, 2 * N_CAB:]).all(axis=1)
    assert ok.sum() >= np.isfinite(Z[:, 2 * N_CAB:]).all(axis=1).sum() - 1
    nominal = predict(robot, rotation_from_rpy(X[:, 3:]), X[:, :3], jacobians=False).h
    err = wrap_angle(Zs[ok, 2 * N_CAB:] - nominal[ok, 2 * N_CAB:])
    assert np.abs(err).max() < np.deg2rad(0.02)  # 0.3 ms of a 200 deg/s swing is 0.06 deg uncorrected


def test_interpolated_readings_carry_their_own_noise_factor(robot):
    """The noise factor of a re-timed reading is its noise std over a reading's: 1 where it
    keeps its value, sqrt((1 - w)^2 + w^2) where interpolated at weight w (0.707 half-way)."""
    t = np.arange(200) * 0.01
    Z = np.zeros((t.size, robot.n_channels))
    for d, w in ((0.005, 0.5), (0.0125, 0.25), (0.010, 0.0)):
        _, _, F = shift_delayed_streams(robot, t, Z, calib(imu_delay=d), noise=True)
        inner = F[5:-5, 2 * N_CAB:]
        np.testing.assert_allclose(inner, np.sqrt((1 - w) ** 2 + w ** 2), rtol=1e-9)
        np.testing.assert_array_equal(F[:, :2 * N_CAB], 1.0)  # lengths and undelayed swivels


def test_stuck_swivel_readings_are_the_repeated_ones(robot):
    from cablepose.calibration.selfcal import stuck_swivels

    Z = np.zeros((6, robot.n_channels))
    Z[:, N_CAB] = [0.1, 0.2, 0.2, 0.2, 0.3, np.nan]  # held for two rows, then a NaN
    Z[:, N_CAB + 1:2 * N_CAB] = np.arange(6)[:, None] * 0.01
    stuck = stuck_swivels(robot, Z)
    assert stuck[:, 0].tolist() == [False, False, True, True, False, False]
    assert not stuck[:, 1:].any()


def test_search_grid_is_the_sparse_streams_own_rows():
    """An AHRS at 100 Hz in a 30 s log at 1 kHz (phase 3): the global stages' grid is every
    10th row on the AHRS's rows; a stream on every row: a uniform grid within the budget."""
    from cablepose.calibration.selfcal import search_grid

    N = 30001
    att = (np.arange(N) % 10) == 3
    step, grid = search_grid(att, N, 6000)
    assert step == 10 and np.all(att[grid]) and grid.size == att.sum()
    step, grid = search_grid(np.ones(N, bool), N, 6000)
    assert grid.size <= 6000 and np.all(np.diff(grid) == step)


# ------------------------------------------------------------------------------ the delay search


def test_delay_search_recovers_10_ms_from_a_wrong_start_of_zero(robot):
    """The global search needs no start: a 10 ms AHRS latency at 100 Hz against a reference
    with 3 deg of noise (per-sample DK on lengths and swivels) and a constant offset (the
    mounting), found within 1 ms; at 1 kHz with the AHRS at 100 Hz as well."""
    rng = np.random.default_rng(3)
    for rate, sparse in ((100.0, None), (1000.0, "100")):
        t, X = fast_swing(int(30 * rate), rate_hz=rate)
        c = calib(imu_delay=0.010, imu=np.deg2rad([-0.6, 0.1, 0.1]))
        Z = noisy(robot, miscalibrated_measurements(robot, t, X, c), 5)
        if sparse:
            Z, _ = sparse_attitude(t, Z, sparse)
        ref = X[:, 3:] + rng.normal(0.0, np.deg2rad(3.0), (t.size, 3))
        d, lags, cost = delay_search(t, Z[:, 2 * N_CAB:], ref, np.ones(t.size, bool))
        assert abs(d - 0.010) < 0.001, (rate, d)
        assert lags[0] <= -0.05 + 1e-9 and lags[-1] >= 0.05 - 1e-9  # the whole +-50 ms was searched
        if sparse:  # the lags on the AHRS's own rows only: every 10th row, the reference there only
            grid = np.zeros(t.size, bool)
            grid[::10] = True
            d10, _, _ = delay_search(t, Z[:, 2 * N_CAB:], np.where(grid[:, None], ref, np.nan), grid, step=10)
            assert abs(d10 - 0.010) < 0.001, d10


def test_delay_search_refuses_a_minimum_at_the_edge_of_its_range(robot):
    """A latency beyond +-50 ms (80 ms) has its least cost at the edge: no minimum, NaN (the
    refinement then starts at the prior), not 50 ms."""
    t, X = fast_swing(3000)
    Z = noisy(robot, miscalibrated_measurements(robot, t, X, calib(imu_delay=0.080)), 5)
    d, _, _ = delay_search(t, Z[:, 2 * N_CAB:], X[:, 3:], np.ones(t.size, bool))
    assert np.isnan(d), d


def test_self_calibration_finds_latency_and_mounting_that_the_joint_solve_misses(robot):
    """Issue 18: from zero, the joint solve of every group on a fast swing lets the swivel
    offsets absorb the AHRS latency. The staged, validated self-calibration applies the
    latency (within 1 ms) and mounting (within 0.15 deg) and reports a held-out gain for each."""
    t, X = fast_swing(4000)
    truth = calib(imu_delay=0.010, imu=np.deg2rad([-0.6, 0.1, 0.1]))
    Z = noisy(robot, miscalibrated_measurements(robot, t, X, truth), 7)
    res = self_calibrate(robot, t, Z)
    sl = group_slices(N_CAB)
    cal = res.calibration
    rep = {g.group: g for g in res.groups}
    assert rep["imu_delay"].applied and rep["imu"].applied, res.lines()
    assert abs(cal.value[sl["imu_delay"]][0] - 0.010) < 0.001
    assert np.all(np.abs(np.rad2deg(cal.value[sl["imu"]] - truth[sl["imu"]])) < 0.15)
    assert rep["imu_delay"].heldout_gain > 0 and rep["imu"].heldout_gain > 0
    assert cal.info["heldout_gain"]["imu_delay"] == rep["imu_delay"].heldout_gain
    # an applied parameter is within 3 of its reported std of the truth
    est = cal.estimated
    assert np.all(np.abs(cal.value[est] - truth[est]) <= 3.0 * cal.std[est])
    # the groups with nothing to find are not applied and stay at their prior
    for g in ("swivels", "lengths"):
        if not rep[g].applied:
            np.testing.assert_array_equal(cal.value[sl[g]], 0.0)
            assert not cal.estimated[sl[g]].any()


# ------------------------------------------------------------------------------ the held-out check


def test_heldout_check_refuses_a_calibration_that_worsens_the_fit(robot):
    """A swivel error that flips sign between the interleaved blocks (+2 deg in fold A, -2 deg
    in fold B): what one fold fits makes the other fold's fit worse, so the group is refused
    and stays at its prior. The same error made constant passes the check (it can pass)."""
    t, X = fast_swing(4000)
    Z0 = noisy(robot, miscalibrated_measurements(robot, t, X, np.zeros(3 * N_CAB + 5)), 9)
    block = 2.5
    fold = heldout_folds(t, block)
    for flip in (True, False):
        Z = Z0.copy()
        sign = np.where(fold == 0, 1.0, -1.0) if flip else np.ones(t.size)
        Z[:, N_CAB] += sign * np.deg2rad(2.0)
        res = self_calibrate(robot, t, Z, groups="swivels", block_s=block)
        g = res.groups[0]
        assert g.group == "swivels"
        if flip:
            assert not g.applied, res.lines()
            assert min(g.heldout_gain_folds) < 0
            np.testing.assert_array_equal(res.calibration.value, 0.0)
        else:
            assert g.applied, res.lines()
            assert abs(np.rad2deg(res.calibration.value[group_slices(N_CAB)["swivels"]][0]) - 2.0) < 0.1


def test_a_heldout_gain_from_one_stretch_of_the_log_is_not_significant(robot):
    """A swivel error of 1 deg in the first two blocks only (one per fold), none elsewhere:
    each fold's offset lowers the other fold's cost in total (both folds' gains > 0, far above
    the group's 4 parameters), but from one block, against small losses in the others. The
    gain's t over the held-out blocks is below the threshold, so it is refused; the error
    made constant passes (test above)."""
    t, X = fast_swing(4000)
    Z = noisy(robot, miscalibrated_measurements(robot, t, X, np.zeros(3 * N_CAB + 5)), 9)
    block = 2.5
    b = np.floor((t - t[0]) / block).astype(int)
    Z[b <= 1, N_CAB] += np.deg2rad(1.0)
    res = self_calibrate(robot, t, Z, groups="swivels", block_s=block)
    g = res.groups[0]
    assert not g.applied, res.lines()
    assert min(g.heldout_gain_folds) > 0 and sum(g.heldout_gain_folds) > 4
    assert "not significant" in g.reason
    assert res.info["heldout_gain_t"]["swivels"] < MIN_GAIN_T
    np.testing.assert_array_equal(res.calibration.value, 0.0)


def test_a_drifting_ahrs_bias_widens_the_mountings_std(robot):
    """An AHRS yaw bias drifting by 2 deg through the log: the interleaved folds share it, the
    halves of the log do not. The mounting's yaw std is at least what the halves disagree on,
    so the bias at the start and at the end of the log are both within 3 std (with the
    bias-level floor of 0.35 deg alone the end is not). Without the drift that term is small."""
    t, X = fast_swing(4000)
    sl = group_slices(N_CAB)
    c = calib(imu=np.deg2rad([-0.6, 0.1, 0.1]))
    Z = noisy(robot, miscalibrated_measurements(robot, t, X, c), 7)
    for drift_deg in (0.0, 2.0):
        Zd = Z.copy()
        Zd[:, 2 * N_CAB + 2] += np.deg2rad(drift_deg) * (t - t[0]) / (t[-1] - t[0])
        res = self_calibrate(robot, t, Zd, groups=("imu",))
        assert res.applied == ("imu",), res.lines()
        yaw, std = res.calibration.value[sl["imu"]][2], res.calibration.std[sl["imu"]][2]
        halves_yaw = np.deg2rad(res.info["mounting_halves_spread_deg"][2])
        assert std >= halves_yaw
        for bias in (0.1, 0.1 + drift_deg):  # the truth at the start and at the end of the log
            assert abs(yaw - np.deg2rad(bias)) <= 3.0 * std
        if drift_deg == 0.0:
            assert halves_yaw < np.deg2rad(0.1)
        else:
            assert 3.0 * 0.35 < np.rad2deg(abs(yaw - np.deg2rad(0.1 + drift_deg)))


def test_nothing_to_calibrate_applies_nothing(robot):
    """Clean readings (white noise only): no group lowers the held-out cost enough."""
    t, X = fast_swing(3000)
    Z = noisy(robot, miscalibrated_measurements(robot, t, X, np.zeros(3 * N_CAB + 5)), 11)
    res = self_calibrate(robot, t, Z)
    assert res.applied == (), res.lines()
    np.testing.assert_array_equal(res.calibration.value, 0.0)
    assert not res.calibration.estimated.any()


def test_short_log_is_not_calibrated(robot):
    t, X = fast_swing(30)
    Z = miscalibrated_measurements(robot, t, X, np.zeros(3 * N_CAB + 5))
    res = self_calibrate(robot, t, Z)
    assert res.applied == () and not res.converged and "too short" in res.stop_reason


def test_iteration_limit_is_never_estimated(robot):
    """A solve that stops at its iteration limit is not converged: nothing estimated."""
    t, X = fast_swing(1500)
    c = calib(lengths=[0.01, -0.01, 0.015, 0.0], swivels=np.deg2rad([1.0, -1.0, 0.5, 0.0]))
    Z = noisy(robot, miscalibrated_measurements(robot, t, X, c), 2)
    res = calibrate(robot, t, Z, groups="lengths,swivels", max_iterations=1)
    assert res.stop_reason.startswith("iteration limit")
    assert not res.calibration.estimated.any() and res.calibration.info["converged"] is False
    np.testing.assert_array_equal(res.calibration.value, 0.0)
    ok = calibrate(robot, t, Z, groups="lengths,swivels", method="lm")
    assert ok.stop_reason.startswith("converged") and ok.calibration.estimated[:2 * N_CAB].all()


def test_default_self_calibration_rule():
    t = np.arange(0, 30, 0.01)
    assert default_self_calibration(t, "sli", "smooth")[0]
    assert default_self_calibration(t, "sli", "window")[0]
    assert not default_self_calibration(t, "sli", "dk")[0]
    assert not default_self_calibration(t[:1000], "sli", "smooth")[0]  # 10 s
    assert not default_self_calibration(t, "sl", "smooth")[0]
    assert not default_self_calibration(np.linspace(0.0, 3650.0, 300), "sli", "smooth")[0]  # 300 rows
    # it needs motion: a swing of 20 deg at 1.5 Hz (190 deg/s peak) yes, a still AHRS no
    swing = np.deg2rad(20.0) * np.sin(2 * np.pi * 1.5 * t)
    att = np.column_stack([swing, 0 * t, 0 * t])
    assert default_self_calibration(t, "sli", "smooth", att)[0]
    on, why = default_self_calibration(t, "sli", "smooth", 0.01 * att)
    assert not on and "deg/s" in why


# ------------------------------------------------------------------------------ calibration files


def _written(robot, tmp_path):
    p = default_prior(robot)
    cal = Calibration(N_CAB, p.value.copy(), p.std.copy(), np.zeros(p.value.size, bool), p.prior_value,
                      p.prior_std, {"groups": ["imu"], "heldout_gain": {"imu": 12.5, "lengths": -3.0},
                                    "not_applied": {"lengths": "unobservable"}})
    path = tmp_path / "cal.toml"
    write_calibration(path, cal, robot)
    return path


def test_file_keeps_heldout_gains(robot, tmp_path):
    import tomllib

    path = _written(robot, tmp_path)
    doc = tomllib.loads(path.read_text())
    assert doc["calibration"]["heldout_gain"] == {"imu": 12.5, "lengths": -3.0}
    assert doc["calibration"]["not_applied"]["lengths"] == "unobservable"
    assert read_calibration(path, robot).info["heldout_gain"]["imu"] == 12.5


@pytest.mark.parametrize("edit, match", [
    (("[imu_delay]\nunit = \"s\"\nvalue = [0.0]", "[imu_delay]\nunit = \"s\"\nvalue = [1000000000.0]"),
     r"\[imu_delay\]\.value: 1e\+09 s is out of range"),
    (("[length_offset]\nunit = \"m\"\nvalue = [0.0, 0.0, 0.0, 0.0]",
      "[length_offset]\nunit = \"m\"\nvalue = [25.0, 0.0, 0.0, 0.0]"), r"\[length_offset\]\.value: 25 m is out of range"),
    (("[swivel_offset]\nunit = \"deg\"\nvalue = [0.0, 0.0, 0.0, 0.0]",
      "[swivel_offset]\nunit = \"deg\"\nvalue = [0.0, 200.0, 0.0, 0.0]"), r"swivel_offset\]\.value: 200 deg"),
    (("n_cables = 4", "n_cables = 4\nsamples_usd = 3"), r"unknown key 'samples_usd'; did you mean 'samples_used'"),
    (("[imu_delay]\nunit = \"s\"", "[imu_delay]\nunits = \"s\"\nunit = \"s\""), r"\[imu_delay\]: unknown key 'units'"),
    (("[swivel_delay]", "[swivel_dealy]\nx = 1\n[swivel_delay]"), r"unknown key 'swivel_dealy'; did you mean"),
    (("[calibration.heldout_gain]\nimu = 12.5\nlengths = -3.0", "[calibration.heldout_gain]"),
     None),  # an empty table is fine
])
def test_file_validation(robot, tmp_path, edit, match):
    path = _written(robot, tmp_path)
    text = path.read_text()
    assert edit[0] in text
    path.write_text(text.replace(edit[0], edit[1], 1))
    if match is None:
        read_calibration(path, robot)
        return
    with pytest.raises(CalibrationFileError, match=match):
        read_calibration(path, robot)


def test_file_table_replaced_by_scalar(robot, tmp_path):
    path = _written(robot, tmp_path)
    text = path.read_text()
    start = text.index("[imu_mounting]")
    end = text.index("[imu_delay]")
    path.write_text(text[:start] + text[end:].replace("[calibration]", "[calibration]", 1)
                    .replace("[imu_delay]", "[imu_delay]", 1))
    doc = path.read_text()
    # the table as a scalar key of the top level
    path.write_text("imu_mounting = 3\n" + doc)
    with pytest.raises(CalibrationFileError, match=r"\[imu_mounting\]: expected a table, got 3"):
        read_calibration(path, robot)


def test_cli_startup_estimates_no_delay_and_holds_what_it_cannot_determine(robot, tmp_path):
    """Item 7: static poses carry no latency information: the start-up calibration with the
    default groups never estimates a delay; a group it cannot determine (the AHRS mounting
    on a few nearly level poses) is held at its prior in the solve, not solved free and then
    written as its prior."""
    import tomllib

    from cablepose.cli import main
    from cablepose.io.logs import log_frame, write_log

    poses = np.array([[0.0, 0.0, 0.6, 0, 0, 0], [0.4, 0.3, 0.5, 0.02, -0.03, 0.3], [-0.4, 0.2, 0.8, -0.03, 0.02, -0.4],
                      [0.2, -0.4, 0.4, 0.0, 0.04, 0.1]])
    X = np.repeat(poses, 50, axis=0)
    t = np.arange(X.shape[0]) / 100.0
    clean = miscalibrated_measurements(robot, t, X, np.zeros(3 * N_CAB + 5))
    Z = noisy(robot, clean, 4)
    Z[:, :2 * N_CAB] -= clean[0, :2 * N_CAB]
    log = tmp_path / "startup.parquet"
    write_log(log, log_frame(robot, t, Z, None, X), {})
    cal = tmp_path / "cal.toml"
    assert main(["calibrate", str(log), "--startup", "--start-xyz-m", "0.04", "-0.03", "0.62", "--out", str(cal)]) == 0
    doc = tomllib.loads(cal.read_text())
    assert not any(doc["imu_delay"]["estimated"]) and not any(doc["swivel_delay"]["estimated"])
    assert "imu_delay" not in doc["calibration"]["groups"] and "swivel_delay" not in doc["calibration"]["groups"]
    held = doc["calibration"].get("held_at_prior_groups", [])
    for g, table in (("imu", "imu_mounting"), ("lengths", "length_offset"), ("swivels", "swivel_offset")):
        if g in held:
            assert not any(doc[table]["estimated"])
    assert all(doc["length_offset"]["estimated"])  # the offsets are determined by the poses
    got = np.array(doc["length_offset"]["value"])
    std = np.array(doc["length_offset"]["std"])
    assert np.max(np.abs(got + clean[0, :N_CAB]) / std) < 3.5


# ------------------------------------------------------------------------------ the pipeline's default


def _log(t, Z):
    from cablepose.io.logs import Log

    return Log(t=t, measurements=Z, present=np.ones(Z.shape[1], bool), tensions_n=None, ground_truth=None)


def test_smoother_self_calibrates_by_default_and_the_flag_turns_it_off(robot):
    """Mode smooth on a 25 s log with a 10 ms AHRS latency and -0.6 deg of mounting: the default
    run self-calibrates, records that it ran by default and what it applied, and its poses are
    closer to the truth than with --no-self-calibrate (which applies no calibration)."""
    from cablepose.api import estimate_result
    from cablepose.errors import OptionError

    t, X = fast_swing(2500)
    c = calib(imu_delay=0.010, imu=np.deg2rad([-0.6, 0.1, 0.1]))
    Z = noisy(robot, miscalibrated_measurements(robot, t, X, c), 5)
    on = estimate_result(_log(t, Z), robot, "smooth")
    off = estimate_result(_log(t, Z), robot, "smooth", no_self_calibrate=True)
    assert off.calibration is None
    info = on.calibration.info
    assert info["self_calibration_run"].startswith("by default")
    assert "imu_delay" in info["applied_groups"], info.get("not_applied")

    def err(est):
        P = est.frame[["x", "y", "z"]].to_numpy(float)
        return float(np.nanmean(np.linalg.norm(P - X[:, :3], axis=1)))

    assert err(on) < 0.8 * err(off), (err(on), err(off))
    with pytest.raises(OptionError, match="no-self-calibrate"):
        estimate_result(_log(t, Z), robot, "smooth", self_calibrate=True, no_self_calibrate=True)


def test_joint_start_reaches_the_minimum_of_the_staged_rounds(robot):
    """calibrate(joint_start=True) (the self-calibration's refinements: the delay starts at the
    global search's value) skips the round with the delay held and reaches the same joint
    minimum as the default rounds, in fewer iterations."""
    t, X = fast_swing(1500)
    truth = calib(imu_delay=0.010, imu=np.deg2rad([-0.6, 0.1, 0.1]))
    Z = noisy(robot, miscalibrated_measurements(robot, t, X, truth), 5)
    start = truth.copy()
    start[group_slices(N_CAB)["imu_delay"]] = 0.0085  # a global search's value, 1.5 ms off
    kw = dict(groups=("imu", "imu_delay"), initial_value=start, method="lm")
    staged = calibrate(robot, t, Z, **kw)
    joint = calibrate(robot, t, Z, joint_start=True, **kw)
    assert staged.calibration.info["converged"] and joint.calibration.info["converged"]
    np.testing.assert_array_equal(joint.calibration.estimated, staged.calibration.estimated)
    assert joint.calibration.estimated[group_slices(N_CAB)["imu_delay"]].all()
    # the same minimum: within a hundredth of the reported std
    d = np.abs(joint.calibration.value - staged.calibration.value)
    assert np.all(d <= 0.01 * staged.calibration.std + 1e-12), d / staged.calibration.std
    assert joint.iterations < staged.iterations
