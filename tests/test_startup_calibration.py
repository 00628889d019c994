"""Start-up calibration (issue 18 item 7): relative encoders solved from simulated static poses."""

from __future__ import annotations

import tomllib

import numpy as np
import pytest

from cablepose.calibration import startup_calibration
from cablepose.calibration.params import group_slices
from cablepose.calibration.startup import row_ranges, static_dwells
from cablepose.models.robot import load_robot
from cablepose.models.rotations import wrap_angle
from cablepose.sim.errors import load_errors
from cablepose.sim.startup import startup_poses, startup_session


@pytest.fixture(scope="module")
def robot():
    return load_robot(None)


@pytest.fixture(scope="module")
def session8(robot):
    """8 static poses, 2 s dwell, 10 Hz, realistic errors, relative encoders."""
    return startup_session(robot, 8, load_errors(robot, "realistic"), seed=3)


def _truth(sim):
    tr = sim.metadata["calibration_truth"]
    return np.asarray(tr["length_offsets_m"]), np.asarray(tr["swivel_offsets_rad"])


def _guess(sim, dx=(0.09, -0.09, 0.08), yaw_deg=10.0):
    """The true first pose 15 cm and 10 deg off."""
    g = sim.truth[0].copy()
    g[:3] += np.asarray(dx)
    g[5] += np.deg2rad(yaw_deg)
    assert abs(np.linalg.norm(dx) - 0.15) < 0.002
    return g


def test_low_tension_swivels_are_left_out(robot, session8):
    """Measured tensions below 30 N (or, without them, the statics at the solved poses) take
    the dwell's swivel reading out; the count is recorded with its source."""
    from cablepose.calibration.startup import LOW_TENSION_N

    sim = session8
    dwells, _ = static_dwells(robot, sim.measurements)
    expected = int(sum((np.median(sim.tensions_n[d], axis=0) < LOW_TENSION_N).sum() for d in dwells))
    assert expected > 0  # the 8-pose box holds cables below 30 N
    g = _guess(sim)
    su = startup_calibration(robot, sim.t, sim.measurements, g, groups=("lengths", "swivels"),
                             tensions_n=sim.tensions_n).calibration.info["startup"]
    assert su["low_tension_swivels_left_out"] == expected and su["low_tension_source"] == "measured tensions"
    su = startup_calibration(robot, sim.t, sim.measurements, g, groups=("lengths", "swivels")).calibration.info["startup"]
    assert su["low_tension_source"].startswith("statics") and su["low_tension_swivels_left_out"] > 0


def test_session_is_relative_with_its_offsets_as_truth(robot):
    sim = startup_session(robot, 8, None, seed=0, dwell_s=1.0)
    n = robot.n_cables
    lo, so = _truth(sim)
    assert sim.metadata["relative_encoders"]
    # no errors: reading = model at the true pose + the true offset (lengths and swivels)
    fin = np.isfinite(sim.clean).all(axis=1)
    assert np.allclose(sim.measurements[fin, :n], sim.clean[fin, :n] + lo, atol=1e-12)
    assert np.allclose(wrap_angle(sim.measurements[fin, n:2 * n] - sim.clean[fin, n:2 * n] - so), 0.0, atol=1e-12)
    assert np.allclose(sim.measurements[0, :2 * n], 0.0, atol=1e-12)  # counters read zero at power-on
    # the AHRS stays absolute
    assert np.allclose(sim.measurements[fin, 2 * n:], sim.clean[fin, 2 * n:], atol=1e-12)
    assert startup_poses(robot, 27).shape == (27, 4) and len(np.unique(startup_poses(robot, 27), axis=0)) == 27


def test_static_dwells_and_dropped_rows_are_named(robot, session8):
    dwells, reason = static_dwells(robot, session8.measurements)
    assert len(dwells) == 8
    inside = np.concatenate(dwells)
    # every dwell row stands still (truth within a few mm of the dwell's median pose)
    for d in dwells:
        assert np.max(np.abs(session8.truth[d, :3] - np.median(session8.truth[d, :3], axis=0))) < 0.006
    assert np.all(reason[inside] == "")
    assert np.all(reason[np.setdiff1d(np.arange(len(session8)), inside)] != "")
    assert row_ranges(np.array([3, 4, 5, 9]), np.arange(10) * 0.1) == "rows 3-5 (t 0.3-0.5 s), 9 (t 0.9 s)"


def test_far_guess_recovers_offsets_and_no_delay_is_estimated(robot, session8):
    """A guess 15 cm and 10 deg off recovers the offsets within 3 std; delays asked for are
    never estimated from static poses (with the reason); the samples dropped are named."""
    sim = session8
    n = robot.n_cables
    res = startup_calibration(robot, sim.t, sim.measurements, _guess(sim),
                              groups=("lengths", "swivels", "imu", "imu_delay", "swivel_delay"))
    cal = res.calibration
    sl = group_slices(n)
    lo, so = _truth(sim)
    assert cal.estimated[sl["lengths"]].all() and cal.estimated[sl["swivels"]].all()
    assert np.all(np.abs(cal.value[sl["lengths"]] - lo) <= 3 * cal.std[sl["lengths"]])
    assert np.all(np.abs(wrap_angle(cal.value[sl["swivels"]] - so)) <= 3 * cal.std[sl["swivels"]])
    assert np.all(cal.std[sl["lengths"]] < 0.005)  # a useful answer, not a prior-sized std
    assert not cal.estimated[sl["imu_delay"]].any() and not cal.estimated[sl["swivel_delay"]].any()
    su = cal.info["startup"]
    assert set(su["not_estimated"]) == {"imu_delay", "swivel_delay"}
    assert "static poses carry no latency information" in su["not_estimated"]["imu_delay"]
    assert "imu_delay" not in cal.info["groups"] and "swivel_delay" not in cal.info["groups"]
    # start sensitivity: reported for every estimated offset, and the std is never below it
    assert su["starts"] == 9 and 1 <= su["starts_at_minimum"] <= 9
    sens = cal.info["start_sensitivity"]
    for j in np.flatnonzero(cal.estimated):
        assert cal.std[j] >= sens[cal.names[j]]
    # dropped rows: by reason, with their row ranges; the rest carry the dwell's pose
    assert any(k.startswith("moving") for k in su["dropped"])
    assert all(" rows " in v for v in su["dropped"].values())
    assert res.used.sum() == cal.info["samples_used"] < len(sim)
    assert np.isnan(res.xyz_rpy[~res.used]).all()
    assert np.max(np.abs(res.xyz_rpy[res.used, :3] - sim.truth[res.used, :3])) < 0.03


def test_a_single_start_at_the_far_guess_is_what_the_multistart_improves_on(robot, session8):
    """The multi-start's winner has a cost no higher than the single start from the guess."""
    sim = session8
    g = _guess(sim)
    one = startup_calibration(robot, sim.t, sim.measurements, g, groups=("lengths", "swivels"), spread_m=0.0,
                              spread_deg=0.0)
    many = startup_calibration(robot, sim.t, sim.measurements, g, groups=("lengths", "swivels"))
    assert one.calibration.info["startup"]["starts"] == 1
    assert many.calibration.info["startup"]["starts"] == 9
    assert many.cost <= one.cost + 1e-6


def test_a_held_group_is_held_and_written_as_solved(robot, session8, tmp_path):
    """The AHRS mounting that the dwells do not determine is held at its prior in the solve:
    the file's offsets are the solve's values, and solving without the group gives the same."""
    from cablepose.calibration import read_calibration, write_calibration

    sim = session8
    g = _guess(sim)
    T = sim.tensions_n  # measured tensions: the same low-tension swivel readings left out in both solves
    res = startup_calibration(robot, sim.t, sim.measurements, g, groups=("lengths", "swivels", "imu"), tensions_n=T)
    cal = res.calibration
    sl = group_slices(robot.n_cables)
    held = cal.info["held_at_prior_groups"] or []
    assert held == ["imu"]  # 8 nearly level poses: the mounting is not determined
    assert not cal.estimated[sl["imu"]].any()
    assert np.array_equal(cal.value[sl["imu"]], cal.prior_value[sl["imu"]])
    assert np.array_equal(res.solved_value[sl["imu"]], cal.prior_value[sl["imu"]])  # held in the solve too
    for grp in ("lengths", "swivels"):
        assert np.array_equal(cal.value[sl[grp]], res.solved_value[sl[grp]])
    alone = startup_calibration(robot, sim.t, sim.measurements, g, groups=("lengths", "swivels"),
                                tensions_n=T).calibration
    assert np.allclose(alone.value, cal.value, atol=1e-9, rtol=0)
    path = tmp_path / "cal.toml"
    write_calibration(path, cal, robot)
    back = read_calibration(path, robot)
    assert np.allclose(back.value, cal.value, rtol=0, atol=1e-12)
    doc = tomllib.loads(path.read_text())
    assert doc["calibration"]["held_at_prior_groups"] == ["imu"]
    assert not any(doc["imu_mounting"]["estimated"])


def test_one_pose_is_refused(robot, session8):
    from cablepose.errors import LogFormatError

    sim = session8
    dwells, _ = static_dwells(robot, sim.measurements)
    d = dwells[0]
    with pytest.raises(LogFormatError, match="static dwell"):
        startup_calibration(robot, sim.t[d], sim.measurements[d], _guess(sim))


def test_cli_calibrate_startup_then_estimate_keeps_every_row(robot, session8, tmp_path, capsys):
    """``calibrate --startup`` on the relative log, then ``estimate --calibration``: every row
    out, none range-flagged from the raw relative readings (the range check runs on the
    calibrated readings); a cell out of range after the calibration is still flagged."""
    import pandas as pd

    from cablepose.cli import main
    from cablepose.sim.simulate import save_simulation, simulation_frame
    from cablepose.io.logs import write_log

    sim = session8
    log = tmp_path / "startup.parquet"
    save_simulation(robot, sim, log)
    cal = tmp_path / "cal.toml"
    g = _guess(sim)
    argv = ["calibrate", str(log), "--startup", "--start-xyz-m", *map(str, g[:3]),
            "--start-rpy-deg", *map(str, np.rad2deg(g[3:])), "--out", str(cal)]
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "dropped moving" in text and "start sensitivity" in text and "imu_delay: not estimated" in text
    out = tmp_path / "est.parquet"
    assert main(["estimate", str(log), "--calibration", str(cal), "--mode", "batch", "--quiet", "--out", str(out)]) in (0, 3)
    frame = pd.read_parquet(out)
    assert len(frame) == len(sim)
    assert not frame["flags"].astype(str).str.contains("range:").any()
    assert frame["solved"].mean() > 0.95
    # a 30 m length cell (relative 30 m + a -1.9 m offset: out of the 0-10 m range once calibrated)
    f = simulation_frame(robot, sim)
    f.loc[100, "l2"] = 30.0
    bad = tmp_path / "spiked.parquet"
    write_log(bad, f, sim.metadata)
    out2 = tmp_path / "est2.parquet"
    assert main(["estimate", str(bad), "--calibration", str(cal), "--mode", "batch", "--quiet", "--out", str(out2)]) in (0, 3)
    flags = pd.read_parquet(out2)["flags"].astype(str)
    assert flags.str.contains("range:l2").sum() == 1 and "range:l2" in flags.iloc[100]
    # one static pose: refused (exit 2, one line naming the log), no file written
    one = tmp_path / "one.parquet"
    write_log(one, f.iloc[:20].reset_index(drop=True), sim.metadata)
    cal2 = tmp_path / "cal2.toml"
    assert main(["calibrate", str(one), "--startup", "--start-xyz-m", "0", "0", "0.45", "--out", str(cal2)]) == 2
    assert not cal2.exists()


def test_cli_simulate_startup_session(tmp_path):
    from cablepose.cli import main
    from cablepose.io.logs import read_log

    out = tmp_path / "s.parquet"
    assert main(["simulate", "--startup-poses", "8", "--rate", "10", "--dwell-s", "1", "--errors", "none",
                 "--quiet", "--out", str(out)]) == 0
    robot = load_robot(None)
    log = read_log(out, robot, check=False)
    tr = log.metadata["calibration_truth"]
    assert log.metadata["relative_encoders"] and len(tr["length_offsets_m"]) == 4
    assert np.allclose(log.measurements[0, :8], 0.0) and np.all(np.asarray(tr["length_offsets_m"]) < -1.0)
    assert main(["simulate", "--startup-poses", "8", "--dynamics", "--out", str(tmp_path / "x.parquet")]) == 2
