"""Sensor streams (issue 8 item 1, issue 9 item 6): rates and their NaN pattern, latency, the
AHRS mounting rotation, the simulated truth in the metadata, and the simulate CLI options."""

import json

import gtsam
import numpy as np
import pytest

from cablepose.cli import main
from cablepose.io.logs import read_log
from cablepose.models.measurements import predict
from cablepose.models.rotations import rotation_angle_between, rotation_from_rpy
from cablepose.sim.dynamics import simulate_swing
from cablepose.sim.errors import errors_from_dict
from cablepose.sim.simulate import save_simulation, simulate
from cablepose.sim.streams import Stream, StreamConfig, apply_rates, report_rows
from cablepose.sim.trajectories import paper_trajectory

LOG_HZ = 1000.0


@pytest.fixture(scope="module")
def swing(robot):
    """0.6 s of a swing at 1 kHz, no sensor errors: swivels 5 ms late, the AHRS 10 ms late at
    100 Hz and mounted with a rotation."""
    streams = StreamConfig(swivels=Stream(500.0, 0.005), attitude=Stream(100.0, 0.010),
                           ahrs_mounting_rpy_rad=(np.deg2rad(-0.6), np.deg2rad(0.3), np.deg2rad(1.0)))
    plain = simulate_swing(robot, 0.6, LOG_HZ, pushes=((0.0, (20.0, 20.0, 5.0)),))
    delayed = simulate_swing(robot, 0.6, LOG_HZ, streams=streams, pushes=((0.0, (20.0, 20.0, 5.0)),))
    return plain, delayed, streams


def test_report_rows_exact():
    t = np.arange(1000) / LOG_HZ
    assert report_rows(t, None).all()
    np.testing.assert_array_equal(np.flatnonzero(report_rows(t, 100.0)), np.arange(0, 1000, 10))
    np.testing.assert_array_equal(np.flatnonzero(report_rows(t, LOG_HZ)), np.arange(1000))
    # a rate that does not divide the log rate: the first row at or after every j / 300 s
    j = np.arange(300)
    expected = np.unique(np.ceil(j * LOG_HZ / 300.0 - 1e-9).astype(int))
    np.testing.assert_array_equal(np.flatnonzero(report_rows(t, 300.0)), expected[expected < 1000])
    # rows start at any time
    np.testing.assert_array_equal(report_rows(t + 12.3456, 100.0), report_rows(t, 100.0))


def test_rates_give_the_exact_nan_pattern(robot, swing):
    plain, delayed, streams = swing
    Z = delayed.measurements
    n = robot.n_cables
    k = np.arange(Z.shape[0])
    assert np.isfinite(Z[:, :n]).all()  # lengths on every row, no latency
    sw_rows = (k % 2 == 0) & (k >= 5)  # 500 Hz, and nothing before 5 ms of latency has passed
    np.testing.assert_array_equal(np.isfinite(Z[:, n:2 * n]).all(axis=1), sw_rows)
    np.testing.assert_array_equal(np.isnan(Z[:, n:2 * n]).all(axis=1), ~sw_rows)
    att_rows = (k % 10 == 0) & (k >= 10)
    np.testing.assert_array_equal(np.isfinite(Z[:, 2 * n:]).all(axis=1), att_rows)
    np.testing.assert_array_equal(np.isnan(Z[:, 2 * n:]).all(axis=1), ~att_rows)
    # apply_rates leaves the input alone and touches nothing else
    R = np.arange(20.0 * robot.n_channels).reshape(20, -1)
    out = apply_rates(robot, np.arange(20) / LOG_HZ, R, streams)
    assert np.isfinite(R).all()
    np.testing.assert_array_equal(out[np.isfinite(out)], R[np.isfinite(out)])


def test_latency_reports_the_truth_of_t_minus_d(robot, swing):
    plain, delayed, _ = swing
    n = robot.n_cables
    np.testing.assert_array_equal(plain.truth, delayed.truth)  # streams do not change the motion
    np.testing.assert_array_equal(delayed.measurements[:, :n], plain.clean[:, :n])
    rows = np.flatnonzero(np.isfinite(delayed.measurements[:, n]))
    # swivels 5 ms = 5 rows late: row k holds the true swivel angles of row k - 5
    np.testing.assert_allclose(delayed.measurements[rows, n:2 * n], plain.clean[rows - 5, n:2 * n], atol=1e-12)
    assert np.abs(np.diff(plain.clean[:, n:2 * n], axis=0)).max() > 1e-4  # the shift is visible
    assert np.abs(delayed.measurements[rows, n:2 * n] - plain.clean[rows, n:2 * n]).max() > 1e-3


def test_ahrs_reports_the_mounted_frame(robot, swing):
    plain, delayed, streams = swing
    n = robot.n_cables
    rows = np.flatnonzero(np.isfinite(delayed.measurements[:, 2 * n]))
    R_ahrs = rotation_from_rpy(delayed.measurements[rows, 2 * n:])
    R_true = rotation_from_rpy(plain.truth[rows - 10, 3:])  # 10 ms late
    M = rotation_from_rpy(np.array(streams.ahrs_mounting_rpy_rad))
    np.testing.assert_allclose(R_ahrs, R_true @ M, atol=1e-12)
    ang = rotation_angle_between(R_true, R_ahrs)
    np.testing.assert_allclose(ang, rotation_angle_between(np.eye(3), M), atol=1e-12)


def test_metadata_records_the_truth_of_every_parameter(robot, swing, tmp_path):
    _, delayed, streams = swing
    md = delayed.metadata
    assert md["streams"]["attitude"] == {"rate_hz": 100.0, "latency_s": 0.010}
    assert md["streams"]["swivels"] == {"rate_hz": 500.0, "latency_s": 0.005}
    assert md["streams"]["lengths"] == {"rate_hz": None, "latency_s": 0.0}
    cal = md["calibration_truth"]
    assert cal["ahrs_mounting_rpy_rad"] == list(streams.ahrs_mounting_rpy_rad)
    M = gtsam.Rot3.Expmap(np.array(cal["ahrs_mounting_rotvec_rad"])).matrix()
    np.testing.assert_allclose(M, rotation_from_rpy(np.array(streams.ahrs_mounting_rpy_rad)), atol=1e-14)
    assert cal["time_offsets_s"]["attitude_minus_lengths"] == pytest.approx(0.010)
    log = read_log(save_simulation(robot, delayed, tmp_path / "d.parquet"), robot)
    assert log.metadata["calibration_truth"] == json.loads(json.dumps(cal))


def test_realized_offsets_are_recorded(robot):
    errs = errors_from_dict(robot, {"errors": [
        {"kind": "scale", "channels": "lengths", "ratio_error": 0.01, "ratio_random_std": 0.02},
        {"kind": "offset", "channels": "lengths", "random_std_m": 0.02},
        {"kind": "offset", "channels": "swivels", "value_deg": 1.0, "random_std_deg": 2.0},
        {"kind": "offset", "channels": ["roll"], "value_deg": -0.6},
    ]})
    tr = paper_trajectory(rate_hz=1.0)
    tr = type(tr)(tr.t[:50], tr.controlled[:50], tr.description)
    sim = simulate(robot, tr, errs, seed=4)
    n = robot.n_cables
    cal = sim.metadata["calibration_truth"]
    diff = sim.measurements - sim.clean
    e, o = np.array(cal["length_scale_errors"]), np.array(cal["length_offsets_m"])
    np.testing.assert_allclose(sim.measurements[:, :n], (1 + e) * sim.clean[:, :n] + o, rtol=0, atol=1e-12)
    assert np.std(e) > 1e-3 and np.all(np.abs(e) < 0.1)
    np.testing.assert_allclose(diff[:, n:2 * n], np.broadcast_to(cal["swivel_offsets_rad"], (50, n)), atol=1e-12)
    np.testing.assert_allclose(cal["attitude_offsets_rad"], [np.deg2rad(-0.6), 0.0, 0.0], atol=1e-15)
    assert np.std(cal["length_offsets_m"]) > 1e-3  # drawn, not zero


def test_quasi_static_latency(robot):
    tr = paper_trajectory(rate_hz=10.0, speed_mps=0.05)
    tr = type(tr)(tr.t[:60], tr.controlled[:60], tr.description)
    plain = simulate(robot, tr, None)
    late = simulate(robot, tr, None, streams=StreamConfig(lengths=Stream(None, 0.3)))
    n = robot.n_cables
    assert np.isnan(late.measurements[:3, :n]).all()
    np.testing.assert_allclose(late.measurements[3:, :n], plain.clean[:-3, :n], atol=1e-9)
    np.testing.assert_array_equal(late.measurements[:, n:], plain.clean[:, n:])
    h = predict(robot, rotation_from_rpy(plain.truth[:, 3:]), plain.truth[:, :3], jacobians=False).h
    slack = plain.statics.slack_cables  # the raster's first corner: cable 4 slack, its paid-out length read
    assert slack[:, 3].any()
    h[:, :n] = np.where(slack, plain.statics.paid_out_m, h[:, :n])
    np.testing.assert_array_equal(plain.measurements, h)
    mount = (0.01, -0.02, 0.03)
    mounted = simulate(robot, tr, None, streams=StreamConfig(ahrs_mounting_rpy_rad=mount))
    np.testing.assert_array_equal(mounted.measurements[:, :2 * n], plain.clean[:, :2 * n])
    np.testing.assert_allclose(rotation_from_rpy(mounted.measurements[:, 2 * n:]),
                               rotation_from_rpy(plain.truth[:, 3:]) @ rotation_from_rpy(np.array(mount)), atol=1e-14)


def test_stream_settings_are_validated():
    for bad in (dict(rate_hz=0.0), dict(rate_hz=float("nan")), dict(latency_s=-0.001), dict(latency_s=float("inf"))):
        with pytest.raises(ValueError, match="rate_hz|latency_s"):
            Stream(**bad)
    with pytest.raises(ValueError, match="ahrs_mounting_rpy_rad"):
        StreamConfig(ahrs_mounting_rpy_rad=(0.0, 0.1))


def test_cli_swing_with_streams(robot, tmp_path, capsys):
    out = tmp_path / "swing.parquet"
    rc = main(["simulate", "--trajectory", "swing", "--duration", "0.3", "--rate", "1000", "--encoder-rate", "1000",
               "--ahrs-rate", "100", "--ahrs-latency-ms", "10", "--ahrs-mounting-deg", "-0.6", "0", "0",
               "--errors", "none", "--quiet", "--out", str(out)])
    assert rc == 0
    assert capsys.readouterr().out == ""
    log = read_log(out, robot)
    md = log.metadata
    assert md["simulator"] == "dynamic" and md["trajectory"]["kind"] == "swing"
    assert md["streams"]["attitude"]["latency_s"] == pytest.approx(0.010)
    assert md["calibration_truth"]["ahrs_mounting_rpy_rad"][0] == pytest.approx(np.deg2rad(-0.6))
    assert md["dynamics"]["rtol"] == 1e-8 and "command" in md
    att = np.isfinite(log.measurements[:, -1])
    np.testing.assert_array_equal(np.flatnonzero(att), np.arange(10, 301, 10))


@pytest.mark.parametrize("argv, message", [
    (["--errors", "nope"], "table3_gaussian"),
    (["--trajectory", "swing", "--samples", "10"], "--samples"),
    (["--ahrs-rate", "200"], "exceeds the log rate"),
    (["--rtol", "1e-8"], "dynamic simulations only"),
    (["--ahrs-latency-ms", "-1"], "must be >= 0"),
    (["--trajectory", "swing", "--center-xyz-m", "0.6", "-0.6", "0.25", "--duration", "1"],
     "not in the static workspace"),
])
def test_cli_refuses_bad_options(tmp_path, capsys, argv, message):
    out = tmp_path / "x.csv"
    assert main(["simulate", *argv, "--out", str(out)]) == 2
    assert message in capsys.readouterr().err
    assert not out.exists()
