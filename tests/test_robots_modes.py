"""Any cable robot through the command line (issue 23): every shipped robot simulated with
``cablepose simulate --trajectory workspace`` and estimated with ``cablepose estimate`` in every
mode; the default sensor set follows the robot; the swing and driven regimes simulate on every
robot (the swing capped where six or more taut cables hold the platform)."""

from __future__ import annotations

import glob
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import cablepose
from cablepose.cli import main
from cablepose.config import Config
from cablepose.errors import OptionError
from cablepose.io.provenance import read_provenance
from cablepose.models.observability import observability
from cablepose.models.robot import default_robot_path, load_robot
from cablepose.models.rotations import rotation_from_rpy
from cablepose.pipeline import sensors_for

ROBOT_DIR = default_robot_path().parent
ROBOT_FILES = sorted(glob.glob(str(ROBOT_DIR / "*.toml")))
IDS = [Path(f).stem for f in ROBOT_FILES]
MODES = ("dk", "batch", "smooth", "window")
GT = ["gt_x", "gt_y", "gt_z", "gt_roll", "gt_pitch", "gt_yaw"]


def _pose_errors(table: pd.DataFrame, truth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    X = table[["x", "y", "z", "roll", "pitch", "yaw"]].to_numpy(dtype=float)
    ep = np.linalg.norm(X[:, :3] - truth[:, :3], axis=1)
    Rd = np.einsum("nji,njk->nik", rotation_from_rpy(np.nan_to_num(X[:, 3:])), rotation_from_rpy(truth[:, 3:]))
    eo = np.degrees(np.arccos(np.clip((np.trace(Rd, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    return ep, eo


@pytest.fixture(scope="module", params=ROBOT_FILES, ids=IDS)
def logged(request, tmp_path_factory):
    """A short noisy quasi-static log of each robot, made by the simulate command."""
    path = request.param
    log = tmp_path_factory.mktemp(Path(path).stem) / "log.parquet"
    assert main(["simulate", "--robot", path, "--trajectory", "workspace", "--rate", "10", "--duration", "11.9",
                 "--errors", "table3_gaussian", "--seed", "4", "--out", str(log), "--quiet"]) == 0
    return path, load_robot(path), log


# ---------------------------------------------------------------- item 3: the default sensor set


@pytest.mark.parametrize("path", ROBOT_FILES, ids=IDS)
def test_default_sensor_set_is_what_the_robot_has(path):
    robot = load_robot(path)
    assert Config().input.sensors is None  # resolved against the robot, not a fixed "sli"
    assert sensors_for(robot, None) == ("sli" if robot.has_swivels else "li")
    assert sensors_for(robot, "li") == "li"
    if robot.has_swivels:
        assert sensors_for(robot, "sl") == "sl"
    else:
        with pytest.raises(OptionError, match=rf"{robot.name[:12]}.*cables 1-{robot.n_cables} are plain anchors"):
            sensors_for(robot, "sl")


def test_estimate_without_sensors_uses_the_robots_set_and_s_is_refused_naming_the_robot(logged, tmp_path, capsys):
    path, robot, log = logged
    want = "sli" if robot.has_swivels else "li"
    out = tmp_path / "est.parquet"
    assert main(["estimate", str(log), "--robot", path, "--out", str(out), "--quiet"]) == 0
    meta = read_provenance(out)
    assert meta["sensors"] == want and meta["config"]["sensors"] == want  # the provenance records the set that ran
    api = cablepose.estimate(str(log), path)  # the API: the same rule
    table = pd.read_parquet(out)
    assert np.allclose(api[["x", "y", "z"]].to_numpy(), table[["x", "y", "z"]].to_numpy(), equal_nan=True)
    if not robot.has_swivels:
        capsys.readouterr()
        assert main(["estimate", str(log), "--robot", path, "--sensors", "sli", "--out", str(tmp_path / "x.parquet"),
                     "--quiet"]) == 2
        err = capsys.readouterr().err
        assert robot.name in err and f"cables 1-{robot.n_cables}" in err and "no swivel pulleys" in err
        with pytest.raises(OptionError, match="no swivel pulleys"):
            cablepose.estimate(str(log), path, sensors="sl")


def test_calibrate_default_sensors_follow_the_robot(tmp_path):
    """calibrate without --sensors on a robot without pulleys: its own set, not an error."""
    path = str(ROBOT_DIR / "nist_robocrane_6cable.toml")
    log = tmp_path / "log.parquet"
    assert main(["simulate", "--robot", path, "--trajectory", "workspace", "--rate", "10", "--duration", "9.9",
                 "--out", str(log), "--quiet"]) == 0
    assert main(["calibrate", str(log), "--robot", path, "--groups", "lengths", "--out", str(tmp_path / "c.toml")]) == 0
    assert main(["calibrate", str(log), "--robot", path, "--sensors", "sl", "--out", str(tmp_path / "d.toml")]) == 2


def test_simulate_writes_no_swivel_readings_for_plain_anchors(logged):
    path, robot, log = logged
    frame = pd.read_parquet(log)
    sig = frame[[f"sigma{i + 1}" for i in range(robot.n_cables)]].to_numpy()
    assert np.isnan(sig[:, ~robot.swivel_cables]).all() and np.isfinite(sig[:, robot.swivel_cables]).all()


# ---------------------------------------------------------------- item 4: every mode, every robot


@pytest.mark.parametrize("mode", MODES)
def test_every_mode_round_trip_through_the_cli(logged, mode, tmp_path):
    """The robot's own sensor set determines every shipped robot's pose: >= 99% of rows solved,
    mean error within 1.2x the Cramer-Rao bound (the smoothers do better), no solved row more
    than 5 cm / 5 deg off."""
    path, robot, log = logged
    out = tmp_path / f"{mode}.parquet"
    assert main(["estimate", str(log), "--robot", path, "--mode", mode, "--out", str(out), "--quiet"]) == 0
    table = pd.read_parquet(out)
    truth = pd.read_parquet(log)[GT].to_numpy(dtype=float)
    assert len(table) == len(truth)
    ok = table["solved"].to_numpy(dtype=bool)
    ep, eo = _pose_errors(table, truth)
    assert ok.mean() >= 0.99, (mode, table["status"].value_counts().to_dict())
    assert ep[ok].max() < 0.05 and eo[ok].max() < 5.0, (mode, ep[ok].max(), eo[ok].max())
    crb = np.mean(observability(robot, truth, sensors_for(robot, None)).position_bound_m)
    assert ep[ok].mean() <= 1.2 * crb, (mode, ep[ok].mean(), crb)


def test_lengths_alone_solve_where_they_determine_the_pose_and_are_reported_elsewhere(logged, tmp_path):
    """Lengths only (dk): fewer than six cables cannot give a per-sample pose (no row solved);
    with six or more, rows are ok where the bound is tight (RoboCrane, CoGiRo) and flagged
    ``imprecise`` where it is not (IPAnema 1's 12 cm platform: orientation bound about 2 deg)."""
    path, robot, log = logged
    out = tmp_path / "l.parquet"
    assert main(["estimate", str(log), "--robot", path, "--sensors", "l", "--out", str(out), "--quiet"]) in (0, 3)
    table = pd.read_parquet(out)
    solved = table["solved"].to_numpy(dtype=bool)
    if robot.n_cables < 6:
        assert not solved.any()
        return
    truth = pd.read_parquet(log)[GT].to_numpy(dtype=float)
    obs = observability(robot, truth, "l")
    imprecise = table["flags"].fillna("").str.contains("imprecise").to_numpy()
    ep, eo = _pose_errors(table, truth)
    ok = solved & ~imprecise
    assert ep[ok].max(initial=0) < 0.05 and eo[ok].max(initial=0) < 5.0
    if np.degrees(np.median(obs.orientation_bound_rad)) < 1.0:
        assert ok.mean() >= 0.99, table["status"].value_counts().to_dict()
    else:
        assert not ok.any() and (table["status"] == "poorly_determined").all()


# ---------------------------------------------------------------- item 2: dynamic regimes on every robot


@pytest.mark.parametrize("path", ROBOT_FILES, ids=IDS)
def test_swing_and_driven_regimes_simulate_on_every_robot_with_taut_cables(path):
    from cablepose.sim.dynamics import simulate_regime

    robot = load_robot(path)
    swing = simulate_regime(robot, "swing", 1.5, 50.0, paths="workspace")
    assert (swing.tensions_n > 0).all()  # the cables stay taut: the swing is capped where they hold the platform
    assert np.degrees(np.ptp(swing.truth[:, 3:5], axis=0)).max() > 0.1  # and it does rotate
    desc = swing.metadata["trajectory"]
    assert len(desc["taut_amplitude_deg"]) == 3 and 0 < desc["push_scale"] <= 1
    if robot.n_cables < 6:  # the locked winches leave it free to swing: the default swing is not capped
        assert desc["push_scale"] == 1.0 and min(desc["taut_amplitude_deg"][:2]) > 30
    driven = simulate_regime(robot, "driven", 1.5, 50.0, paths="workspace")
    assert np.isfinite(driven.truth).all() and (driven.tensions_n >= 0).all()


def test_swing_modes_skip_a_mode_that_does_not_rotate():
    """The RoboCrane's lowest mode is the vertical bounce: the swing modes are the rotating ones."""
    from cablepose.sim.dynamics import _locked_at, cable_parameters, swing_mode_axes, swing_modes
    from cablepose.sim.trajectories import workspace_center

    robot = load_robot(ROBOT_DIR / "nist_robocrane_6cable.toml")
    params = cable_parameters(robot)
    X, rest, _ = _locked_at(robot, (*workspace_center(robot), 0.0), params)
    freqs, shapes = swing_modes(robot, X, rest, params)
    axes = swing_mode_axes(freqs, shapes)
    assert np.abs(shapes[0][3:6]).max() < 0.01 and 0 not in axes.values()  # mode 0: translation only
    assert sorted(axes) == [0, 1, 2]
    for axis, k in axes.items():
        assert int(np.argmax(np.abs(shapes[k][3:6]))) == axis


def test_every_command_refuses_a_bad_robot_file_naming_the_field(tmp_path, capsys):
    """A wrong shape, an exit point inside the workspace (the loader tests: tests/test_robots.py): estimate, simulate and
    calibrate exit 2 with the field in the one-line message, before reading or writing anything."""
    base = (ROBOT_DIR / "ipanema1_8cable.toml").read_text()
    first = base.index("entry_point_m = ")
    line = base[first:base.index("\n", first)]
    bad = {
        "wrong shape": (base.replace(line, "entry_point_m = [1.0, 2.0]", 1), r"cables[0] (cable 1).entry_point_m"),
        "inside": (base.replace(line, "entry_point_m = [0.0, 0.0, 1.0]", 1), "inside the workspace box"),
    }
    log = tmp_path / "log.parquet"
    assert main(["simulate", "--robot", str(ROBOT_DIR / "ipanema1_8cable.toml"), "--trajectory", "workspace",
                 "--rate", "10", "--duration", "2", "--out", str(log), "--quiet"]) == 0
    for what, (text, field) in bad.items():
        robot = tmp_path / f"{what.replace(' ', '_')}.toml"
        robot.write_text(text)
        out = tmp_path / "out.parquet"
        for argv in (["estimate", str(log), "--robot", str(robot), "--out", str(out), "--quiet"],
                     ["simulate", "--robot", str(robot), "--trajectory", "workspace", "--duration", "1", "--out",
                      str(out), "--quiet"],
                     ["calibrate", str(log), "--robot", str(robot), "--out", str(tmp_path / "c.toml")]):
            capsys.readouterr()
            assert main(argv) == 2, (what, argv[0])
            err = capsys.readouterr().err.strip().splitlines()
            assert len(err) == 1 and field in err[0], (what, argv[0], err)
            assert not out.exists()


def test_simulate_command_swings_and_drives_the_robocrane(tmp_path):
    """The RoboCrane's swing was refused (its lowest mode, the bounce, does not rotate); through
    the command line it now swings at its workspace centre, capped to keep every cable taut, and
    its winches drive the workspace raster."""
    from cablepose.sim.trajectories import workspace_center

    path = str(ROBOT_DIR / "nist_robocrane_6cable.toml")
    robot = load_robot(path)
    out = tmp_path / "swing.parquet"
    assert main(["simulate", "--robot", path, "--trajectory", "swing", "--duration", "1", "--rate", "50",
                 "--out", str(out), "--quiet"]) == 0
    meta = read_provenance(out)
    assert np.allclose(meta["trajectory"]["center_xyz_yaw"][:3], workspace_center(robot))
    assert meta["trajectory"]["push_scale"] < 0.2 and meta["slack_samples"] == 0
    drive = tmp_path / "driven.parquet"
    assert main(["simulate", "--robot", path, "--trajectory", "workspace", "--dynamics", "--duration", "1",
                 "--rate", "50", "--out", str(drive), "--quiet"]) == 0
    assert read_provenance(drive)["trajectory"]["winches"] == "driven"


def test_the_few_solved_hint_names_the_robots_own_sensors():
    from cablepose.pipeline import run_summary

    frame = pd.DataFrame({"status": ["poorly_determined", "diverged", "converged"], "solved": [False, False, True]})
    frame["flags"] = ""
    _, generic = run_summary(frame, "log")
    _, li = run_summary(frame, "log", "li")
    assert "--sensors li" in li[0] and "--sensors sli" not in li[0] and "sli" not in generic[0]
