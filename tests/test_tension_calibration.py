"""The ``tensions`` calibration group (issue 21): load-cell offsets from the wrench balance at
per-sample poses, under the self-calibration's rules; the calibration file's
``[tension_offset]``; ``estimate --calibration`` applies it; a bad group name is named."""

import dataclasses

import numpy as np
import pytest

from cablepose.calibration import default_prior, read_calibration, self_calibrate, write_calibration
from cablepose.calibration.params import Calibration
from cablepose.calibration.tension_offsets import calibrate_tension_offsets
from cablepose.errors import CalibrationFileError, OptionError
from cablepose.models.calibration_groups import parse_groups, vector_groups
from cablepose.models.measurements import predict
from cablepose.models.rotations import rotation_from_rpy
from cablepose.sim.statics import solve_statics
from cablepose.sim.trajectories import paper_trajectory

TRUE_OFFSETS_N = np.array([3.0, -2.0, 1.5, -2.5])


@pytest.fixture(scope="module")
def raster(robot):
    """300 taut equilibria spread over the eq. 18 path (quasi-static samples seconds apart), their
    readings with the declared white noise, an AHRS attitude with a 0.2 deg bias (what per-sample
    poses carry on a real log), and the true tensions."""
    r = dataclasses.replace(robot, tension_std_n=np.full(4, 0.5))
    tr = paper_trajectory(rate_hz=1.0)
    idx = np.linspace(0, len(tr.t) - 1, 320).astype(int)
    st = solve_statics(r, tr.controlled[idx], path_spacing_m=0.005)
    keep = st.converged & (st.tensions_n > 10).all(axis=1)
    X, tau, t = st.xyz_rpy[keep], st.tensions_n[keep], np.asarray(tr.t, dtype=float)[idx][keep]
    rng = np.random.default_rng(21)
    Z = predict(r, rotation_from_rpy(X[:, 3:]), X[:, :3], jacobians=False).h
    Z = Z + rng.normal(size=Z.shape) * r.channel_std
    Z[:, 2 * r.n_cables:] += np.deg2rad([0.2, -0.15, 0.0])
    return r, t, Z, tau, rng


def test_group_recovers_offsets_and_refuses_where_there_are_none(raster):
    r, t, Z, tau, rng = raster
    raw = tau + TRUE_OFFSETS_N + rng.normal(size=tau.shape) * 0.5
    res = self_calibrate(r, t, Z, sensors="sli", groups="tensions", tensions_n=raw)
    rep = {g.group: g for g in res.groups}["tensions"]
    assert rep.applied, rep.reason
    assert "tensions" in res.applied
    to = res.calibration.info["tension_offsets"]
    value, std = np.asarray(to["value"]), np.asarray(to["std"])
    assert all(to["estimated"])
    assert (np.abs(value - TRUE_OFFSETS_N) <= np.minimum(0.6, 3 * std)).all(), (value, std)
    assert rep.heldout_gain > 0
    # no offsets: the held-out or the prior test refuses, and the prior (0) is what is kept
    none = self_calibrate(r, t, Z, sensors="sli", groups="tensions", tensions_n=tau + rng.normal(size=tau.shape) * 0.5)
    rep0 = {g.group: g for g in none.groups}["tensions"]
    assert not rep0.applied
    assert "tensions" in none.calibration.info["not_applied"]
    assert none.calibration.info["tension_offsets"]["value"] == [0.0] * 4
    assert not any(none.calibration.info["tension_offsets"]["estimated"])


def test_group_refuses_without_tensions_or_rows(raster):
    r, t, Z, tau, _ = raster
    out = calibrate_tension_offsets(r, t, None, np.zeros((t.size, 6)), Z)
    assert not out.applied and "no measured tensions" in out.reason
    few = calibrate_tension_offsets(r, t[:10], tau[:10], np.zeros((10, 6)), Z[:10])
    assert not few.applied and "too few quasi-static rows" in few.reason


def test_group_names_and_the_vector():
    assert parse_groups("imu,tensions") == ("imu", "tensions")
    assert vector_groups(parse_groups("tensions,lengths")) == ("lengths",)
    assert "tensions" not in parse_groups("all")  # asked by name
    with pytest.raises(OptionError, match="unknown group 'tension'.*tensions"):
        parse_groups("imu,tension")


def _cal_with_tensions(robot, value, estimated=True):
    n = robot.n_cables
    pr = default_prior(robot)
    info = {"tension_offsets": {"value": list(value), "std": [0.2] * n, "prior": [0.0] * n, "prior_std": [10.0] * n,
                                "estimated": [estimated] * n}}
    return Calibration(n, pr.prior_value.copy(), pr.prior_std.copy(), np.zeros(3 * n + 5, bool),
                       pr.prior_value.copy(), pr.prior_std.copy(), info)


def test_calibration_file_round_trips_the_tension_offsets(tmp_path, robot):
    path = write_calibration(tmp_path / "cal.toml", _cal_with_tensions(robot, [1.25, -0.5, 2.0, 0.0]), robot)
    text = path.read_text()
    assert "[tension_offset]" in text and 'unit = "N"' in text
    back = read_calibration(path, robot)
    to = back.info["tension_offsets"]
    assert to["value"] == [1.25, -0.5, 2.0, 0.0] and to["std"] == [0.2] * 4 and all(to["estimated"])
    # a file without the table (every earlier file) reads without it
    plain = write_calibration(tmp_path / "plain.toml", _cal_with_tensions(robot, [0.0] * 4), robot)
    stripped = plain.read_text().split("[tension_offset]")[0]
    plain.write_text(stripped)
    assert "tension_offsets" not in read_calibration(plain, robot).info
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace('unit = "N"', 'unit = "kN"'))
    with pytest.raises(CalibrationFileError, match=r"\[tension_offset\]\.unit"):
        read_calibration(bad, robot)
    bad.write_text(text.replace("value = [1.25, -0.5, 2.0, 0.0]", "value = [1.25, -0.5, 2.0]"))
    with pytest.raises(CalibrationFileError, match=r"\[tension_offset\]\.value"):
        read_calibration(bad, robot)


def test_estimate_calibration_applies_the_offsets_to_the_tension_rows(tmp_path, robot):
    """``estimate --calibration`` with a ``[tension_offset]`` table: the run's robot has those
    offsets (tension rows and slack rule), so the estimate equals that of a robot file declaring
    them, and differs from one without; a table not estimated changes nothing."""
    import cablepose
    from cablepose.io.logs import log_frame
    from cablepose.pipeline import tensions_after_calibration

    r = dataclasses.replace(robot, tension_std_n=np.full(4, 0.5))
    off = [2.5, -2.0, 1.5, -3.0]
    assert tensions_after_calibration(r, _cal_with_tensions(r, off)).tension_offsets_n.tolist() == off
    assert tensions_after_calibration(r, _cal_with_tensions(r, off, estimated=False)) is r
    assert tensions_after_calibration(r, None) is r
    tr = paper_trajectory(rate_hz=1.0)
    idx = np.arange(2000, 2012)
    st = solve_statics(r, tr.controlled[idx], path_spacing_m=0.005)
    X, tau = st.xyz_rpy, st.tensions_n
    rng = np.random.default_rng(4)
    Z = predict(r, rotation_from_rpy(X[:, 3:]), X[:, :3], jacobians=False).h + rng.normal(size=(len(X), 11)) * r.channel_std
    raw = tau + np.asarray(off) + rng.normal(size=tau.shape) * 0.5
    log = tmp_path / "log.parquet"
    log_frame(r, 0.01 * np.arange(len(X)), Z, raw, X).to_parquet(log)
    rfile = tmp_path / "robot.toml"
    from cablepose.models.robot import default_robot_path

    rfile.write_text(default_robot_path().read_text() + "\n[tensions]\nstd_n = 0.5\n")
    cal = write_calibration(tmp_path / "cal.toml", _cal_with_tensions(r, off), r)
    kw = dict(mode="dk", sensors="sl", tensions=True, quiet=True)
    with_cal = cablepose.estimate(log, robot=str(rfile), calibration=str(cal), **kw)
    declared = cablepose.estimate(log, robot=dataclasses.replace(r, tension_offsets_n=np.asarray(off)), **kw)
    plain = cablepose.estimate(log, robot=str(rfile), **kw)
    cols = ["x", "y", "z", "roll", "pitch", "yaw"]
    np.testing.assert_allclose(with_cal[cols].to_numpy(), declared[cols].to_numpy(), atol=1e-9)
    assert np.nanmax(np.abs(with_cal[cols].to_numpy() - plain[cols].to_numpy())) > 1e-6


def test_cli_bad_group_name_is_a_usage_error_naming_it(tmp_path, capsys):
    from cablepose.cli import main

    assert main(["estimate", str(tmp_path / "missing.parquet"), "--self-calibrate", "--calib-groups",
                 "imu,tensionz"]) == 2
    err = capsys.readouterr().err
    assert "tensionz" in err and "tensions" in err
