"""The ``tensions`` group's load-cell delay (issue 21, item 3): the Newton-Euler balance at the
smoother's poses times the tension stream on a swing; quasi-static samples refuse; the calibration
file's ``[tension_delay]``; the tension rows read the stream at the calibrated delay."""

import dataclasses

import numpy as np
import pandas as pd
import pytest

from cablepose.calibration import default_prior, read_calibration, self_calibrate, write_calibration
from cablepose.calibration.params import Calibration
from cablepose.calibration.tension_delay import DELAY_STD_FLOOR_S, calibrate_tension_delay
from cablepose.calibration.tension_offsets import robot_with_calibrated_tensions
from cablepose.errors import CalibrationFileError
from cablepose.models.measurements import predict
from cablepose.models.robot import default_robot_path, load_robot
from cablepose.models.rotations import rotation_from_rpy
from cablepose.models.tension_balance import tension_stream
from cablepose.sim.errors import load_errors
from cablepose.sim.statics import solve_statics
from cablepose.sim.tensions import tension_readings
from cablepose.sim.trajectories import paper_trajectory

LOADCELL = "\n[tensions]\nstd_n = 0.5\nfilter_hz = 4.0\ndelay_s = 0.0\n"


@pytest.fixture(scope="module")
def swing(tmp_path_factory):
    """A simulated 20 s free swing at 100 Hz (realistic errors) for a robot file declaring a 4 Hz
    load cell with no delay, its readings and true tensions."""
    from cablepose.cli import main
    from cablepose.io import read_log

    work = tmp_path_factory.mktemp("tdelay")
    rfile = work / "robot.toml"
    rfile.write_text(default_robot_path().read_text() + LOADCELL)
    log_path = work / "swing.parquet"
    assert main(["simulate", "--robot", str(rfile), "--trajectory", "swing", "--rate", "100", "--duration", "20",
                 "--errors", "realistic", "--seed", "0", "--quiet", "--out", str(log_path)]) == 0
    robot = load_robot(rfile)
    log = read_log(log_path, robot)
    tau = pd.read_parquet(log_path)[[f"gt_tau{i}" for i in range(1, 5)]].to_numpy()
    return robot, log, tau


def _readings(robot, log, tau, delay_s, seed):
    return tension_readings(dataclasses.replace(robot, tension_delay_s=delay_s), log.t, tau,
                            load_errors(robot, "realistic"), seed=seed)


def test_swing_recovers_a_load_cell_delay_within_three_std_and_refuses_none(swing):
    robot, log, tau = swing
    res = self_calibrate(robot, log.t, log.measurements, sensors="sli", groups="tensions",
                         tensions_n=_readings(robot, log, tau, 0.03, seed=3))
    rep = {g.group: g for g in res.groups}["tension_delay"]
    assert rep.applied, rep.reason
    td = res.calibration.info["tension_delay"]
    assert td["estimated"] == [True]
    assert td["std"][0] >= DELAY_STD_FLOOR_S
    assert abs(td["value"][0] - 0.03) <= 3.0 * td["std"][0], td
    assert "tension_delay" in res.calibration.info["applied_groups"]
    # the declared delay is the true one (0): nothing to calibrate, kept at the declared value
    none = self_calibrate(robot, log.t, log.measurements, sensors="sli", groups="tensions",
                          tensions_n=_readings(robot, log, tau, 0.0, seed=4))
    td0 = none.calibration.info["tension_delay"]
    assert td0["estimated"] == [False] and td0["value"] == [0.0]
    assert "tension_delay" in none.calibration.info["not_applied"]
    assert robot_with_calibrated_tensions(robot, none.calibration).tension_delay_s == 0.0
    assert robot_with_calibrated_tensions(robot, res.calibration).tension_delay_s == td["value"][0]


def test_quasi_static_samples_refuse_the_delay(robot):
    """Equilibria seconds apart: nothing moves between rows; the group says so and keeps the
    declared delay (and a log without tensions is refused by name)."""
    r = dataclasses.replace(robot, tension_std_n=np.full(4, 0.5), tension_delay_s=0.005)
    tr = paper_trajectory(rate_hz=1.0)
    idx = np.linspace(0, len(tr.t) - 1, 200).astype(int)
    st = solve_statics(r, tr.controlled[idx], path_spacing_m=0.005)
    t = np.asarray(tr.t, dtype=float)[idx]
    rng = np.random.default_rng(2)
    Z = predict(r, rotation_from_rpy(st.xyz_rpy[:, 3:]), st.xyz_rpy[:, :3], jacobians=False).h
    Z = Z + rng.normal(size=Z.shape) * r.channel_std
    raw = st.tensions_n + rng.normal(size=st.tensions_n.shape) * 0.5
    res = self_calibrate(r, t, Z, sensors="sli", groups="tensions", tensions_n=raw)
    rep = {g.group: g for g in res.groups}["tension_delay"]
    assert not rep.applied and "quasi-static samples" in rep.reason
    assert res.calibration.info["tension_delay"] == {"value": [0.005], "std": [0.05], "prior": [0.005],
                                                     "prior_std": [0.05], "estimated": [False]}
    out = calibrate_tension_delay(r, t, None, st.xyz_rpy)
    assert not out.applied and "no measured tensions" in out.reason


def test_quasi_static_motion_at_100_hz_refuses_the_delay(robot):
    """20 s of the eq. 18 path at 100 Hz with taut cables (tension rates about 1 N/s) and a 30 ms
    load-cell delay: the tensions hardly move, so the delay is not determined (the fit alone
    preferred 145 ms there) and the declared one is kept."""
    from cablepose.sim.simulate import simulate
    from cablepose.sim.trajectories import Trajectory

    r = dataclasses.replace(robot, tension_std_n=np.full(4, 0.5), tension_filter_hz=4.0)
    tr = paper_trajectory(rate_hz=100.0)
    seg = slice(255000, 257001)
    part = Trajectory(np.asarray(tr.t[seg], dtype=float) - float(tr.t[seg][0]), tr.controlled[seg], {})
    sim = simulate(dataclasses.replace(r, tension_std_n=None), part, load_errors(r, "realistic"), seed=1)
    assert sim.tensions_n.min() > 10.0  # taut: the refusal is not the slack rows'
    raw = tension_readings(dataclasses.replace(r, tension_delay_s=0.03), sim.t, sim.tensions_n,
                           load_errors(r, "realistic"), seed=2)
    res = self_calibrate(r, sim.t, sim.measurements, sensors="sli", groups="tensions", tensions_n=raw)
    rep = {g.group: g for g in res.groups}["tension_delay"]
    assert not rep.applied and "hardly move" in rep.reason, rep.reason
    assert res.calibration.info["tension_delay"]["estimated"] == [False]


def _cal_with_delay(robot, delay_s, estimated=True):
    n = robot.n_cables
    pr = default_prior(robot)
    info = {"tension_delay": {"value": [delay_s], "std": [0.002], "prior": [0.0], "prior_std": [0.05],
                              "estimated": [estimated]}}
    return Calibration(n, pr.prior_value.copy(), pr.prior_std.copy(), np.zeros(3 * n + 5, bool),
                       pr.prior_value.copy(), pr.prior_std.copy(), info)


def test_calibration_file_round_trips_the_tension_delay(tmp_path, robot):
    path = write_calibration(tmp_path / "cal.toml", _cal_with_delay(robot, 0.0275), robot)
    text = path.read_text()
    assert "[tension_delay]" in text and 'unit = "s"' in text
    back = read_calibration(path, robot)
    assert back.info["tension_delay"] == {"value": [0.0275], "std": [0.002], "prior": [0.0], "prior_std": [0.05],
                                          "estimated": [True]}
    assert robot_with_calibrated_tensions(robot, back).tension_delay_s == 0.0275
    assert robot_with_calibrated_tensions(robot, read_calibration(
        write_calibration(tmp_path / "no.toml", _cal_with_delay(robot, 0.0275, estimated=False), robot),
        robot)).tension_delay_s == robot.tension_delay_s
    plain = tmp_path / "plain.toml"
    plain.write_text(text.split("[tension_delay]")[0])
    assert "tension_delay" not in read_calibration(plain, robot).info
    head, table = text.split("[tension_delay]")
    bad = tmp_path / "bad.toml"
    bad.write_text(head + "[tension_delay]" + table.replace('unit = "s"', 'unit = "ms"'))
    with pytest.raises(CalibrationFileError, match=r"\[tension_delay\]\.unit"):
        read_calibration(bad, robot)
    bad.write_text(head + "[tension_delay]" + table.replace("value = [0.0275]", "value = [2.5]"))
    with pytest.raises(CalibrationFileError, match=r"\[tension_delay\]\.value: 2.5 s is out of range"):
        read_calibration(bad, robot)
    bad.write_text(head + "[tension_delay]" + table.replace("value = [0.0275]", "value = [0.01, 0.02]"))
    with pytest.raises(CalibrationFileError, match=r"\[tension_delay\]\.value: expected 1 finite"):
        read_calibration(bad, robot)


def _equilibria(robot, count):
    tr = paper_trajectory(rate_hz=1.0)
    st = solve_statics(robot, tr.controlled[2000:2000 + count], path_spacing_m=0.005)
    return st.xyz_rpy, st.tensions_n


def test_the_tension_stream_reads_a_shifted_stream_at_the_declared_delay(robot):
    """A stream delayed by 3 rows with that delay declared gives the undelayed stream's tensions
    (with a 4 Hz filter's compensation too), on every row the shifted stream reaches."""
    _, tau = _equilibria(robot, 43)
    t = 0.01 * np.arange(40)
    for fc in (0.0, 4.0):
        r = dataclasses.replace(robot, tension_std_n=np.full(4, 0.5), tension_filter_hz=fc)
        plain, s0 = tension_stream(r, t, tau[3:])
        shifted, s1 = tension_stream(dataclasses.replace(r, tension_delay_s=0.03), t, tau[:-3])
        inner = np.isfinite(shifted).all(axis=1) & np.isfinite(plain).all(axis=1)
        assert inner.sum() >= 25
        np.testing.assert_allclose(shifted[inner], plain[inner], atol=1e-9)
        np.testing.assert_array_equal(s0, s1)
        assert np.abs(tension_stream(r, t, tau[:-3])[0][inner] - plain[inner]).max() > 0.1  # the shift matters


def test_estimate_with_a_calibrated_delay_equals_the_undelayed_stream(tmp_path, robot):
    """``estimate --tensions --calibration`` with a ``[tension_delay]`` table on a log whose load
    cells lag by 3 rows gives the table of the same log with undelayed load cells, on the rows
    the shifted stream reaches; without the table it differs."""
    import cablepose
    from cablepose.io.logs import log_frame

    r = dataclasses.replace(robot, tension_std_n=np.full(4, 0.5))
    X, tau = _equilibria(r, 23)
    X = X[3:]
    rng = np.random.default_rng(5)
    Z = predict(r, rotation_from_rpy(X[:, 3:]), X[:, :3], jacobians=False).h + rng.normal(size=(len(X), 11)) * r.channel_std
    raw = tau + rng.normal(size=tau.shape) * 0.5  # the load cells' readings, in sample order
    t = 0.01 * np.arange(len(X))
    now, late = tmp_path / "now.parquet", tmp_path / "late.parquet"
    log_frame(r, t, Z, raw[3:], X).to_parquet(now)
    log_frame(r, t, Z, raw[:-3], X).to_parquet(late)  # each reading 3 rows (30 ms) late
    rfile = tmp_path / "robot.toml"
    rfile.write_text(default_robot_path().read_text() + "\n[tensions]\nstd_n = 0.5\n")
    cal = write_calibration(tmp_path / "cal.toml", _cal_with_delay(r, 0.03), r)
    kw = dict(mode="dk", sensors="sl", tensions=True, quiet=True, robot=str(rfile))
    ref = cablepose.estimate(now, **kw)
    with_cal = cablepose.estimate(late, calibration=str(cal), **kw)
    plain = cablepose.estimate(late, **kw)
    cols = ["x", "y", "z", "roll", "pitch", "yaw"]
    inner = slice(0, len(X) - 3)
    np.testing.assert_allclose(with_cal[cols].to_numpy()[inner], ref[cols].to_numpy()[inner], atol=1e-9)
    assert np.nanmax(np.abs(plain[cols].to_numpy()[inner] - ref[cols].to_numpy()[inner])) > 1e-6
