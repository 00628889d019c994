"""Fault injection (cablepose.sim.faults): each fault changes exactly what it says, never its input."""

import numpy as np
import pytest

from cablepose.models.robot import load_robot
from cablepose.sim import faults as F
from cablepose.sim.errors import load_errors
from cablepose.sim.simulate import simulate
from cablepose.sim.trajectories import Trajectory, paper_trajectory


@pytest.fixture(scope="module")
def robot():
    return load_robot()


@pytest.fixture(scope="module")
def log(robot):
    rng = np.random.default_rng(3)
    N = 1000
    t = np.arange(N) * 0.05
    Z = np.empty((N, robot.n_channels))
    Z[:, :robot.n_cables] = 1.8 + 0.1 * rng.random((N, robot.n_cables))
    Z[:, robot.n_cables:] = rng.uniform(-1.0, 1.0, (N, robot.n_channels - robot.n_cables))
    Z[7, 2] = np.nan
    return t, Z


def _unchanged_outside(robot, Z, fault, channel):
    ch = robot.channel_names.index(channel)
    other = np.ones(robot.n_channels, bool)
    other[ch] = False
    np.testing.assert_array_equal(fault.measurements[:, other], Z[:, other])
    np.testing.assert_array_equal(fault.measurements[~fault.rows, ch], Z[~fault.rows, ch])


def test_spikes_hit_one_percent_of_rows_by_the_magnitude(robot, log):
    t, Z = log
    Z0 = Z.copy()
    f = F.spikes(robot, t, Z, "l2", fraction=0.01, magnitude_m=0.10, seed=5)
    np.testing.assert_array_equal(Z, Z0)  # input untouched
    assert f.rows.sum() == 10 and len(f.events) == 10
    d = f.measurements[f.rows, 1] - Z[f.rows, 1]
    np.testing.assert_allclose(np.abs(d), 0.10, atol=1e-12)
    assert (d > 0).any() and (d < 0).any()
    _unchanged_outside(robot, Z, f, "l2")
    rows = np.flatnonzero(f.rows)
    assert np.diff(rows).min() >= 10  # separate events
    again = F.spikes(robot, t, Z, "l2", fraction=0.01, magnitude_m=0.10, seed=5)
    np.testing.assert_array_equal(again.measurements, f.measurements)


def test_swivel_spikes_are_in_degrees_and_need_the_right_unit(robot, log):
    t, Z = log
    f = F.spikes(robot, t, Z, "sigma2", magnitude_deg=30.0, seed=1)
    ch = robot.channel_names.index("sigma2")
    np.testing.assert_allclose(np.abs(f.measurements[f.rows, ch] - Z[f.rows, ch]), np.deg2rad(30.0), atol=1e-12)
    with pytest.raises(ValueError, match="magnitude_deg"):
        F.spikes(robot, t, Z, "sigma2", magnitude_m=0.1)
    with pytest.raises(ValueError, match="magnitude_m"):
        F.spike(robot, t, Z, "l1", 3, magnitude_deg=1.0)
    with pytest.raises(ValueError, match="channel 'l9'"):
        F.spike(robot, t, Z, "l9", 3, magnitude_m=1.0)


def test_single_spike(robot, log):
    t, Z = log
    f = F.spike(robot, t, Z, "l1", 500, magnitude_m=1.0)
    assert np.flatnonzero(f.rows).tolist() == [500] and f.events == [(500, 501)]
    assert f.measurements[500, 0] == pytest.approx(Z[500, 0] + 1.0)
    _unchanged_outside(robot, Z, f, "l1")
    with pytest.raises(ValueError, match="outside the log"):
        F.spike(robot, t, Z, "l1", 1000, magnitude_m=1.0)


def test_stuck_holds_the_last_finite_reading(robot, log):
    t, Z = log
    f = F.stuck(robot, t, Z, "l3", 8, 100)  # row 7 of l3 is NaN: holds row 6
    np.testing.assert_array_equal(f.measurements[8:108, 2], Z[6, 2])
    assert f.rows.sum() == 100 and f.events == [(8, 108)]
    _unchanged_outside(robot, Z, f, "l3")
    with pytest.raises(ValueError, match="do not fit"):
        F.stuck(robot, t, Z, "l3", 950, 100)


def test_dead_encoder_reads_zero(robot, log):
    t, Z = log
    f = F.dead(robot, t, Z, "l1", 200, 500)
    assert (f.measurements[200:700, 0] == 0.0).all() and f.rows.sum() == 500
    _unchanged_outside(robot, Z, f, "l1")


def test_slip_offsets_the_rest_of_the_log(robot, log):
    t, Z = log
    f = F.slip(robot, t, Z, "l3", 600, offset_m=0.02)
    np.testing.assert_allclose(f.measurements[600:, 2] - Z[600:, 2], 0.02, atol=1e-12)
    np.testing.assert_array_equal(f.measurements[:600], Z[:600])
    assert f.rows.sum() == 400
    with pytest.raises(ValueError, match="not a cable length"):
        F.slip(robot, t, Z, "sigma1", 600)


def test_nan_runs_do_not_overlap(robot, log):
    t, Z = log
    f = F.nan_runs(robot, t, Z, ["l1", "yaw"], runs=5, length=20, seed=2)
    assert f.rows.sum() == 100 and len(f.events) == 5
    added = np.isnan(f.measurements) & ~np.isnan(Z)
    assert added.sum() == 100  # no two runs on the same readings
    assert set(np.flatnonzero(added.any(axis=0))) <= {0, robot.channel_names.index("yaw")}
    np.testing.assert_array_equal(added.any(axis=1), f.rows)


def test_gap_as_nan_rows_and_as_missing_rows(robot, log):
    t, Z = log
    f = F.gap(robot, t, Z, 100, duration_s=10.0)  # 0.05 s spacing: 200 rows
    assert f.rows.sum() == 200 and np.isnan(f.measurements[100:300]).all()
    np.testing.assert_array_equal(f.measurements[300:], Z[300:])
    d = F.gap(robot, t, Z, 100, duration_s=10.0, drop=True)
    assert d.t.size == 800 and d.keep.size == 800
    assert d.t[100] - d.t[99] == pytest.approx(10.05)
    np.testing.assert_array_equal(d.measurements, Z[d.keep])
    assert np.flatnonzero(d.rows).tolist() == [100]
    with pytest.raises(ValueError, match="end of the log"):
        F.gap(robot, t, Z, 900, duration_s=10.0)


def test_wrong_units(robot, log):
    t, Z = log
    n = robot.n_cables
    mm = F.wrong_units(robot, t, Z, lengths="mm")
    np.testing.assert_allclose(mm.measurements[:, :n], Z[:, :n] * 1000)
    np.testing.assert_array_equal(mm.measurements[:, n:], Z[:, n:])
    deg = F.wrong_units(robot, t, Z, angles="deg")
    np.testing.assert_allclose(deg.measurements[:, n:], np.rad2deg(Z[:, n:]))
    np.testing.assert_array_equal(deg.measurements[:, :n], Z[:, :n])
    ms = F.wrong_units(robot, t, Z, time="ms")
    np.testing.assert_allclose(ms.t, t * 1000)
    np.testing.assert_array_equal(ms.measurements, Z)
    with pytest.raises(ValueError, match="unknown unit"):
        F.wrong_units(robot, t, Z, lengths="inch")
    with pytest.raises(ValueError, match="give lengths"):
        F.wrong_units(robot, t, Z)


def test_jump_resimulates_truth_and_readings(robot):
    full = paper_trajectory(rate_hz=20.0)
    tr = Trajectory(full.t[:40], full.controlled[:40], full.description)
    errors = load_errors(robot, "none")
    base = simulate(robot, tr, errors, seed=0)
    f = F.jump(robot, tr, errors, 0, 20, offset_m=(0.0, 0.0, 0.25))
    np.testing.assert_allclose(f.truth[:20], base.truth[:20], atol=1e-9)
    np.testing.assert_allclose(f.truth[20:, 2] - base.truth[20:, 2], 0.25, atol=1e-9)
    np.testing.assert_allclose(f.measurements[:20], base.measurements[:20], atol=1e-9)
    assert np.abs(f.measurements[20:, :robot.n_cables] - base.measurements[20:, :robot.n_cables]).min() > 0.05
    assert np.flatnonzero(f.rows).tolist() == [20]
    np.testing.assert_array_equal(tr.controlled, full.controlled[:40])  # input untouched


def test_shape_checks(robot, log):
    t, Z = log
    with pytest.raises(ValueError, match="expected shape"):
        F.spike(robot, t, Z[:, :5], "l1", 1, magnitude_m=1.0)
    with pytest.raises(ValueError, match="t: expected"):
        F.spike(robot, t[:10], Z, "l1", 1, magnitude_m=1.0)
